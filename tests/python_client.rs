//! The shipped Python client (`clients/python/`) against the Rust services: its ctypes layouts
//! equal the Rust ones, and its reference plant bridge drives the unchanged `ac3-mpc` and
//! `ac3-agent` binaries, in lockstep and in realtime: every state gets its command and the
//! bridge's own vehicle tracks its reference.
//!
//! The Python with the iceoryx2 bindings is `$AC3_PYTHON`, else the virtual environment that
//! `.ci/run` creates (`target/hil-venv`). Without it these tests fail under CI (`CI=true`)
//! and are reported as not run elsewhere.
//!
//! Each test runs in its own instance and iceoryx2 domain (`--iox-prefix`), like
//! `tests/services.rs`.

mod common;
mod wire_layouts;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

const MPC: &str = env!("CARGO_BIN_EXE_ac3-mpc");
const AGENT: &str = env!("CARGO_BIN_EXE_ac3-agent");

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The Python interpreter with iceoryx2, or `None` (outside CI) after saying why.
fn python() -> Option<PathBuf> {
    let path = std::env::var_os("AC3_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| root().join("target/hil-venv/bin/python3"));
    let works = Command::new(&path)
        .args(["-c", "import iceoryx2"])
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if works {
        return Some(path);
    }
    let why = format!(
        "{}: no Python with the iceoryx2 bindings (create it with `python3 -m venv \
         target/hil-venv && target/hil-venv/bin/pip install iceoryx2==0.10.0`, as .ci/run does, \
         or set AC3_PYTHON)",
        path.display()
    );
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("{why}");
    }
    eprintln!("NOT RUN: {why}");
    None
}

/// A private config directory, instance name and iceoryx2 domain, and the services started in
/// it (terminated on drop).
struct Fixture {
    dir: tempfile::TempDir,
    instance: String,
    prefix: String,
    services: Vec<(&'static str, Child)>,
}

impl Fixture {
    fn new(tag: &str) -> Self {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let pid = std::process::id();
        Self {
            dir: common::shipped_config_copy(),
            instance: format!("{tag}-{pid}-{n}"),
            prefix: format!("ac3py{pid}x{n}_"),
            services: Vec::new(),
        }
    }

    /// Starts `ac3-mpc` and, for the learnt controllers, `ac3-agent` with the shipped
    /// checkpoint of `controller`.
    fn start_services(&mut self, controller: &str, mode: &str) {
        let mut bins = vec![("ac3-mpc", MPC)];
        if controller != "mpc" {
            bins.push(("ac3-agent", AGENT));
        }
        for (name, bin) in bins {
            let mut cmd = Command::new(bin);
            cmd.arg("--config")
                .arg(self.dir.path())
                .args(["--instance", &self.instance, "--iox-prefix", &self.prefix])
                .args(["--mode", mode])
                .env("RAYON_NUM_THREADS", "1")
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(Stdio::inherit());
            if name == "ac3-agent" {
                cmd.arg("--checkpoint").arg(
                    root()
                        .join("checkpoints")
                        .join(controller)
                        .join("final.safetensors"),
                );
            }
            self.services.push((name, cmd.spawn().unwrap()));
        }
    }

    /// Runs the bridge with `args` and returns its JSON report.
    fn bridge(&self, python: &Path, args: &[&str]) -> serde_json::Value {
        let out = Command::new(python)
            .current_dir(root().join("clients/python"))
            .arg("plant_bridge.py")
            .args(["--instance", &self.instance, "--iox-prefix", &self.prefix])
            .args(args)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "plant_bridge.py failed ({:?}): stdout {stdout} stderr {}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_str(stdout.trim()).unwrap()
    }

    /// SIGTERM to the services; each must exit successfully within 10 s. Then nothing of the
    /// domain may be left.
    fn shutdown_clean(mut self) {
        for (_, child) in &self.services {
            // SAFETY: kill(2) on a child of this process that has not been waited for.
            unsafe {
                libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
            }
        }
        let deadline = Instant::now() + Duration::from_secs(10);
        for (name, mut child) in std::mem::take(&mut self.services) {
            let status = loop {
                if let Some(status) = child.try_wait().unwrap() {
                    break status;
                }
                if Instant::now() > deadline {
                    let _ = child.kill();
                    panic!("{name} did not exit within 10 s of SIGTERM");
                }
                std::thread::sleep(Duration::from_millis(20));
            };
            assert!(status.success(), "{name} exited with {status}");
        }
        common::assert_domain_clean(&self.prefix);
    }
}

impl Drop for Fixture {
    fn drop(&mut self) {
        for (_, child) in &mut self.services {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

fn f64_of(v: &serde_json::Value, key: &str) -> f64 {
    v[key]
        .as_f64()
        .unwrap_or_else(|| panic!("{key} missing in {v}"))
}

fn u64_of(v: &serde_json::Value, key: &str) -> u64 {
    v[key]
        .as_u64()
        .unwrap_or_else(|| panic!("{key} missing in {v}"))
}

/// The tracking figures of a bridge run. The bounds are about twice what the shipped AC³MPC
/// checkpoint gave on this bridge's vehicle model (settled RMS 0.075 m/s, settled max
/// 0.134 m/s over 20 s, lockstep): a loop that is not closed (no command applied, wrong
/// units) misses the reference by metres per second.
fn assert_tracks(v: &serde_json::Value) {
    assert_eq!(v["status"], "completed", "{v}");
    assert!(
        f64_of(v, "settled_rms_speed_error_mps") < 0.2,
        "settled δV_rms: {v}"
    );
    assert!(
        f64_of(v, "settled_max_abs_speed_error_mps") < 0.3,
        "settled max |δV|: {v}"
    );
    assert!(
        (f64_of(v, "final_speed_mps") - f64_of(v, "final_ref_speed_mps")).abs() < 0.3,
        "final speed: {v}"
    );
    assert_eq!(u64_of(v, "safe_stops"), 0, "{v}");
    assert_eq!(u64_of(v, "mpc_fallbacks"), 0, "{v}");
}

#[test]
fn python_layouts_match_the_rust_messages() {
    let Some(python) = python() else { return };
    let out = Command::new(&python)
        .current_dir(root().join("clients/python"))
        .arg("print_layout.py")
        .output()
        .unwrap();
    assert!(out.status.success(), "print_layout.py: {out:?}");
    let printed = wire_layouts::parse(&String::from_utf8(out.stdout).unwrap());
    wire_layouts::assert_matches_rust("Python", &printed);
    wire_layouts::assert_channels_match_rust("Python", &printed);
}

#[test]
fn python_bridge_drives_mpc_and_agent_in_lockstep() {
    let Some(python) = python() else { return };
    let mut f = Fixture::new("py-ls");
    f.start_services("ac3mpc", "lockstep");
    // Two bridges one after another on the same services, as a rig's runs: the second
    // numbers its episode after the services' retained reports (the services refuse a
    // repeated id).
    for episode_id in [1, 2] {
        let v = f.bridge(
            &python,
            &[
                "--controller",
                "ac3mpc",
                "--mode",
                "lockstep",
                "--duration-s",
                "20",
            ],
        );
        assert_eq!(u64_of(&v, "episode_id"), episode_id, "{v}");
        // Every state got its command, in order, with the agent in the loop.
        assert_eq!(u64_of(&v, "states"), 200, "{v}");
        assert_eq!(u64_of(&v, "commands"), 200, "{v}");
        assert_eq!(u64_of(&v, "missed"), 0, "{v}");
        assert_eq!(u64_of(&v, "out_of_order"), 0, "{v}");
        assert_eq!(u64_of(&v, "agent_fallbacks"), 0, "{v}");
        assert_eq!(u64_of(&v, "safe_stops"), 0, "{v}");
        assert!(f64_of(&v, "max_abs_a_rl_cmd") > 0.0, "no compensation: {v}");
        assert_tracks(&v);
    }
    f.shutdown_clean();
}

#[test]
fn python_bridge_drives_mpc_and_agent_in_realtime() {
    let Some(python) = python() else { return };
    let mut f = Fixture::new("py-rt");
    f.start_services("ac3mpc", "realtime");
    // 10 s at the control rate (10 Hz), the services' default budgets.
    let v = f.bridge(
        &python,
        &[
            "--controller",
            "ac3mpc",
            "--mode",
            "realtime",
            "--duration-s",
            "10",
        ],
    );
    assert_eq!(u64_of(&v, "states"), 100, "{v}");
    assert_eq!(
        u64_of(&v, "commands"),
        100,
        "every state answered within the 80 ms budget: {v}"
    );
    assert_eq!(u64_of(&v, "agent_fallbacks"), 0, "{v}");
    assert!(f64_of(&v, "max_abs_a_rl_cmd") > 0.0, "no compensation: {v}");
    assert_tracks(&v);
    f.shutdown_clean();
}
