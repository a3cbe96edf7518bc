//! `ac3 record` beside an `ac3 run`, then `ac3 replay` of the file: identical commands; a
//! truncated or garbage file is refused with exit 2; a subscriber that never reads does not
//! hold up a publisher.
//!
//! Every test uses its own instance name, iceoryx2 resource prefix (a private domain) and a
//! copy of the shipped configs with 20 m courses.

mod common;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

const AC3: &str = env!("CARGO_BIN_EXE_ac3");

fn shipped_checkpoint() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("checkpoints/ac3mpc/final.safetensors")
}

fn replay(config: &Path, file: &Path, prefix: &str, extra: &[&str]) -> Output {
    Command::new(AC3)
        .arg("--config")
        .arg(config)
        .arg("replay")
        .arg(file)
        .args(["--iox-prefix", prefix, "--checkpoint"])
        .arg(shipped_checkpoint())
        .args(extra)
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .unwrap()
}

fn text(out: &[u8]) -> String {
    String::from_utf8_lossy(out).into_owned()
}

/// Records one realtime `ac3 run` of T3_V with AC³MPC (at the shipped 10 Hz) into `file`;
/// returns the run's steps and the recorder's report lines. Realtime, as on a rig: a lockstep
/// loop runs as fast as the CPUs allow (a step in ~100 µs with the active-set RTI backend), and
/// a recorder that keeps one sample per topic and shares two cores with three services loses
/// samples to it (counted, and a replay refuses such an episode).
fn record_one_run(config: &Path, instance: &str, prefix: &str, file: &Path) -> (u64, Vec<String>) {
    let mut recorder = Command::new(AC3)
        .arg("--config")
        .arg(config)
        .args(["record", "--instance", instance, "--iox-prefix", prefix])
        .arg("--out")
        .arg(file)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(recorder.stdout.take().unwrap()).lines();
    let ready = lines.next().unwrap().unwrap();
    assert!(ready.contains("recording ac3/"), "{ready}");

    let run = Command::new(AC3)
        .arg("--config")
        .arg(config)
        .args([
            "run",
            "--scenario",
            "T3_V",
            "--controller",
            "ac3mpc",
            "--mode",
            "realtime",
            "--json",
        ])
        .args([
            "--instance",
            instance,
            "--iox-prefix",
            prefix,
            "--checkpoint",
        ])
        .arg(shipped_checkpoint())
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", text(&run.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    let steps = summary["steps"].as_u64().unwrap();
    assert!(steps > 10, "{summary}");

    // The last samples (summary) are in flight for a moment after `ac3 run` returns.
    std::thread::sleep(Duration::from_millis(300));
    // SAFETY: kill(2) on the recorder this test spawned and has not waited for.
    unsafe { libc::kill(recorder.id() as libc::pid_t, libc::SIGTERM) };
    let deadline = Instant::now() + Duration::from_secs(20);
    let status = loop {
        if let Some(status) = recorder.try_wait().unwrap() {
            break status;
        }
        assert!(
            Instant::now() < deadline,
            "the recorder did not exit after SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    let report: Vec<String> = lines.map(Result::unwrap).collect();
    assert!(status.success(), "{status}: {report:?}");
    assert!(file.is_file(), "{report:?}");
    (steps, report)
}

/// The written, lost and rejected counts of `topic` in a recorder report.
fn row(report: &[String], topic: &str) -> Vec<u64> {
    let line = report
        .iter()
        .find(|l| l.trim_start().starts_with(topic))
        .unwrap_or_else(|| panic!("no {topic} row in {report:?}"));
    line.split_whitespace()
        .skip(1)
        .map(|x| x.parse().unwrap())
        .collect()
}

#[test]
fn a_recorded_realtime_run_replays_with_identical_commands() {
    const MAX_RECORDINGS: usize = 8;
    let pid = std::process::id();
    let dir = common::shipped_config_copy();
    common::short_courses(dir.path());
    let instance = format!("rec-{pid}");
    let prefix = format!("ac3r{pid}x0_");
    let out_dir = tempfile::tempdir().unwrap();
    let file = out_dir.path().join("run.mcap");

    // The data topics keep one sample per subscriber (latest value): a recorder descheduled
    // for longer than one stage loses a sample, which it counts and reports. Up to MAX_RECORDINGS recordings are made until one is complete (a short
    // course each: ~1 s).
    let mut attempts = Vec::new();
    let (steps, report) = loop {
        let (steps, report) = record_one_run(dir.path(), &instance, &prefix, &file);
        for topic in [
            "plant_state",
            "agent_action",
            "mpc_plan",
            "command",
            "summary",
        ] {
            let r = row(&report, topic);
            assert_eq!(r[2], 0, "{topic} rejected: {report:?}");
        }
        let lost: u64 = ["plant_state", "agent_action", "mpc_plan", "command"]
            .iter()
            .map(|t| row(&report, t)[1])
            .sum();
        attempts.push(lost);
        // Complete: nothing lost, and every state (the answered steps plus the terminal one),
        // every command and the summary written.
        let complete = lost == 0
            && row(&report, "episode")[0] >= 2
            && row(&report, "plant_state")[0] == steps + 1
            && row(&report, "command")[0] == steps
            && row(&report, "summary")[0] == 1;
        if complete {
            break (steps, report);
        }
        assert!(
            attempts.len() < MAX_RECORDINGS,
            "every recording lost samples: {attempts:?}, last {report:?}"
        );
    };
    // Every state (the answered steps plus the terminal one) and every command.
    assert_eq!(row(&report, "plant_state")[0], steps + 1, "{report:?}");
    assert_eq!(row(&report, "command")[0], steps, "{report:?}");
    assert_eq!(row(&report, "summary")[0], 1, "{report:?}");

    let replayed = replay(dir.path(), &file, &format!("ac3r{pid}x1_"), &["--per-step"]);
    let stdout = text(&replayed.stdout);
    assert!(
        replayed.status.success(),
        "{stdout}\n{}",
        text(&replayed.stderr)
    );
    assert!(
        stdout.contains(&format!("{steps} steps, {steps} identical, 0 differ")),
        "{stdout}"
    );

    // A truncated copy (as a killed recorder or a cut transfer leaves) is refused.
    let bytes = std::fs::read(&file).unwrap();
    let truncated = out_dir.path().join("truncated.mcap");
    std::fs::write(&truncated, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let refused = replay(dir.path(), &truncated, &format!("ac3r{pid}x2_"), &[]);
    assert_eq!(refused.status.code(), Some(2), "{}", text(&refused.stderr));
    let stderr = text(&refused.stderr);
    assert!(
        stderr.contains("truncated.mcap") && stderr.contains("not a complete MCAP file"),
        "{stderr}"
    );
    assert_eq!(stderr.lines().count(), 1, "{stderr}");

    let garbage = out_dir.path().join("garbage.mcap");
    std::fs::write(&garbage, b"this is not a recording").unwrap();
    let refused = replay(dir.path(), &garbage, &format!("ac3r{pid}x3_"), &[]);
    assert_eq!(refused.status.code(), Some(2), "{}", text(&refused.stderr));

    for n in 0..2 {
        common::assert_domain_clean(&format!("ac3r{pid}x{n}_"));
    }
}

#[test]
fn a_subscriber_that_never_reads_does_not_hold_up_the_publisher() {
    use ac3mpc::ipc::{InstanceName, IpcNode, IpcSettings, PlantState, WaitMode, WaitSettings};
    let pid = std::process::id();
    let prefix = format!("ac3r{pid}y_");
    {
        let settings = IpcSettings::new(InstanceName::new("stall").unwrap(), "ac3-test")
            .with_resource_prefix(&prefix)
            .unwrap();
        let node = IpcNode::open(&settings).unwrap();
        let publisher = node.publisher::<PlantState>(WaitMode::Events).unwrap();
        let stalled = node
            .subscriber::<PlantState>(WaitSettings::new(WaitMode::Events))
            .unwrap();
        let n = 10_000u64;
        for seq in 0..n {
            let mut m = PlantState {
                seq,
                episode_id: 1,
                ..Default::default()
            };
            assert_eq!(publisher.send(&mut m).unwrap(), 1);
        }
        // Latest value: the stalled subscriber finds the newest sample only.
        let got = stalled.try_receive().unwrap().unwrap();
        assert_eq!(got.seq, n - 1);
        assert!(stalled.try_receive().unwrap().is_none());
    }
    common::assert_domain_clean(&prefix);
}
