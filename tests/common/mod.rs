//! Helpers shared by the integration tests that start iceoryx2 services.

use std::path::{Path, PathBuf};

/// Files with `prefix` that iceoryx2 created (shared memory, sockets, node and service files).
pub fn leftovers(prefix: &str) -> Vec<PathBuf> {
    fn walk(dir: &Path, prefix: &str, out: &mut Vec<PathBuf>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for entry in entries.flatten() {
            let path = entry.path();
            if entry.file_name().to_string_lossy().starts_with(prefix) {
                out.push(path.clone());
            }
            if entry.file_type().is_ok_and(|t| t.is_dir()) {
                walk(&path, prefix, out);
            }
        }
    }
    let mut out = Vec::new();
    walk(Path::new("/dev/shm"), prefix, &mut out);
    walk(Path::new("/tmp/iceoryx2"), prefix, &mut out);
    out
}

/// A private copy of the shipped config directory (every file of `configs/`, not the
/// subdirectories), for a test to patch.
#[allow(dead_code)]
pub fn shipped_config_copy() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    for entry in std::fs::read_dir(&shipped).unwrap() {
        let entry = entry.unwrap();
        if entry.path().is_file() {
            std::fs::copy(entry.path(), dir.path().join(entry.file_name())).unwrap();
        }
    }
    dir
}

/// Removes iceoryx2's persistent node counter of the private domain `prefix`, then checks that
/// nothing else of the domain is left.
#[allow(dead_code)]
pub fn assert_domain_clean(prefix: &str) {
    use ac3mpc::ipc::{InstanceName, IpcService, IpcSettings};
    let settings = IpcSettings::new(InstanceName::new("x").unwrap(), "ac3-test")
        .with_resource_prefix(prefix)
        .unwrap();
    let config = settings.config.unwrap();
    // SAFETY: the domain is private to the calling test, whose processes have all exited.
    let removed = unsafe { iceoryx2::testing::remove_global_mgmt_segment::<IpcService>(&config) };
    assert!(removed.is_ok(), "{removed:?}");
    let left = leftovers(prefix);
    assert!(left.is_empty(), "iceoryx2 resources left behind: {left:?}");
}

/// Patches `services.toml` in `dir` for realtime runs at 20 Hz (twice real time for
/// Ts = 0.1 s), with an end-to-end budget that fits the tick.
#[allow(dead_code)]
pub fn realtime_at_20_hz(dir: &Path) {
    let services = dir.join("services.toml");
    let text = std::fs::read_to_string(&services).unwrap();
    let text = text
        .replace("rate_hz = 0.0 ", "rate_hz = 20.0 ")
        .replace("e2e_us = 80000 ", "e2e_us = 40000 ");
    assert!(text.contains("rate_hz = 20.0") && text.contains("e2e_us = 40000"));
    std::fs::write(&services, text).unwrap();
}

/// Patches `scenarios.toml` in `dir` so that every 200 m course is 20 m (episodes of a few
/// seconds).
#[allow(dead_code)]
pub fn short_courses(dir: &Path) {
    let scenarios = dir.join("scenarios.toml");
    let text = std::fs::read_to_string(&scenarios).unwrap();
    std::fs::write(
        &scenarios,
        text.replace("course_length_m = 200.0", "course_length_m = 20.0"),
    )
    .unwrap();
}

/// Waits at most `limit` for `run` (killing it then) and returns (exit status, stdout + stderr).
#[allow(dead_code)]
pub fn finish(
    run: &mut std::process::Child,
    limit: std::time::Duration,
) -> (std::process::ExitStatus, String) {
    use std::io::Read;
    let deadline = std::time::Instant::now() + limit;
    let status = loop {
        if let Some(s) = run.try_wait().unwrap() {
            break s;
        }
        if std::time::Instant::now() > deadline {
            let _ = run.kill();
            break run.wait().unwrap();
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    let mut out = String::new();
    run.stdout.take().unwrap().read_to_string(&mut out).unwrap();
    out.push_str("\n--- stderr ---\n");
    run.stderr.take().unwrap().read_to_string(&mut out).unwrap();
    (status, out)
}

/// The JSON line of a successful `ac3 run --json` (see [`finish`]), and its whole output.
#[allow(dead_code)]
pub fn summary_json(
    run: &mut std::process::Child,
    limit: std::time::Duration,
) -> (serde_json::Value, String) {
    let (status, out) = finish(run, limit);
    assert!(status.success(), "ac3 run failed ({status:?}): {out}");
    let line = out.lines().next().unwrap_or_default();
    (serde_json::from_str(line).unwrap(), out)
}

/// The latency stages of every report (`docs/json.md`), in report order: the test's own copy
/// of the names a user's scripts read, so that a renamed stage fails here.
#[allow(dead_code)]
pub const STAGE_NAMES: [&str; 6] = [
    "plant_to_agent",
    "agent_compute",
    "agent_to_mpc",
    "mpc_solve",
    "mpc_to_plant",
    "e2e",
];

/// Patches `scenarios.toml` in `dir` so that T3_V's course is `course_m` long with a time
/// limit of 1 s per m.
#[allow(dead_code)]
pub fn t3v_course(dir: &Path, course_m: f64) {
    let scenarios = dir.join("scenarios.toml");
    let text = std::fs::read_to_string(&scenarios).unwrap();
    let t3v = "name = \"T3_V\"\nterrain = \"T3\"\nreference = \"varying\"\n\
               course_length_m = 200.0\nmax_duration_s = 120.0\n";
    assert!(text.contains(t3v), "scenarios.toml changed shape");
    let text = text.replace(
        t3v,
        &format!(
            "name = \"T3_V\"\nterrain = \"T3\"\nreference = \"varying\"\n\
             course_length_m = {course_m:.1}\nmax_duration_s = {course_m:.1}\n"
        ),
    );
    std::fs::write(&scenarios, text).unwrap();
}
