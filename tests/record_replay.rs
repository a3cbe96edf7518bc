//! `ac3 record` beside an `ac3 run`, then `ac3 replay` of the file: identical commands; a
//! lockstep run is recorded whole by a recorder that was stopped in it; a recording of two
//! runs replays each on its own; a truncated or garbage file is refused with exit 2; a
//! subscriber that never reads does not hold up a publisher.
//!
//! Every test uses its own instance name, iceoryx2 resource prefix (a private domain) and a
//! copy of the shipped configs (with 20 m courses where the run is realtime).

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

/// `ac3 record` of `instance` into `file`, once its subscribers are in place, and its report.
struct Recorder {
    child: std::process::Child,
    lines: std::io::Lines<BufReader<std::process::ChildStdout>>,
}

impl Recorder {
    fn start(config: &Path, instance: &str, prefix: &str, file: &Path) -> Self {
        let mut child = Command::new(AC3)
            .arg("--config")
            .arg(config)
            .args(["record", "--instance", instance, "--iox-prefix", prefix])
            .arg("--out")
            .arg(file)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap();
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        let ready = lines.next().unwrap().unwrap();
        assert!(ready.contains("recording ac3/"), "{ready}");
        Self { child, lines }
    }

    fn signal(&self, signal: libc::c_int) {
        // SAFETY: kill(2) on the recorder this test spawned and has not waited for.
        assert_eq!(
            unsafe { libc::kill(self.child.id() as libc::pid_t, signal) },
            0
        );
    }

    /// SIGTERM, then the report lines of a recorder that closed its file (exit 0).
    fn stop(mut self, file: &Path) -> Vec<String> {
        self.signal(libc::SIGTERM);
        let deadline = Instant::now() + Duration::from_secs(20);
        let status = loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                break status;
            }
            assert!(
                Instant::now() < deadline,
                "the recorder did not exit after SIGTERM"
            );
            std::thread::sleep(Duration::from_millis(20));
        };
        let report: Vec<String> = self.lines.by_ref().map(Result::unwrap).collect();
        assert!(status.success(), "{status}: {report:?}");
        assert!(file.is_file(), "{report:?}");
        report
    }
}

/// `ac3 run` of `scenario` with AC³MPC in `mode`, one JSON line per episode on stdout.
fn run_command(config: &Path, instance: &str, prefix: &str, mode: &str, scenario: &str) -> Command {
    let mut run = Command::new(AC3);
    run.arg("--config")
        .arg(config)
        .args([
            "run",
            "--scenario",
            scenario,
            "--controller",
            "ac3mpc",
            "--mode",
            mode,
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
        .env("RAYON_NUM_THREADS", "1");
    run
}

/// The steps of each episode in `ac3 run --json` output.
fn run_steps(stdout: &[u8]) -> Vec<u64> {
    let steps: Vec<u64> = text(stdout)
        .lines()
        .map(|line| {
            let summary: serde_json::Value = serde_json::from_str(line).unwrap();
            summary["steps"].as_u64().unwrap()
        })
        .collect();
    assert!(steps.iter().all(|&n| n > 10), "{steps:?}");
    steps
}

/// Runs `run` (a [`run_command`]) to its end; returns the steps of its episodes.
fn run_once(run: &mut Command) -> Vec<u64> {
    let run = run.output().unwrap();
    assert!(
        run.status.success(),
        "{}\n{}",
        text(&run.stdout),
        text(&run.stderr)
    );
    // The last samples (summary) are in flight for a moment after `ac3 run` returns.
    std::thread::sleep(Duration::from_millis(300));
    run_steps(&run.stdout)
}

/// Asserts that a recorder report has every sample of a run of episodes of `steps` steps:
/// nothing lost or rejected, every state (the answered steps plus each terminal one), every
/// command, agent action and plan, each episode's Reset and Start, and each summary.
fn assert_complete(report: &[String], steps: &[u64]) {
    let episodes = steps.len() as u64;
    let steps: u64 = steps.iter().sum();
    for topic in [
        "plant_state",
        "agent_action",
        "mpc_plan",
        "command",
        "summary",
    ] {
        let r = row(report, topic);
        assert_eq!((r[1], r[2]), (0, 0), "{topic} lost, rejected: {report:?}");
    }
    assert_eq!(
        row(report, "plant_state")[0],
        steps + episodes,
        "{report:?}"
    );
    for topic in ["agent_action", "mpc_plan", "command"] {
        assert_eq!(row(report, topic)[0], steps, "{topic}: {report:?}");
    }
    assert!(row(report, "episode")[0] >= 2 * episodes, "{report:?}");
    assert_eq!(row(report, "summary")[0], episodes, "{report:?}");
}

/// Replays `file` and asserts that every command of its episodes is identical: `runs` holds
/// each recorded `ac3 run`'s scenario and the steps of its episodes, in order.
fn assert_replays_identically(config: &Path, file: &Path, prefix: &str, runs: &[(&str, &[u64])]) {
    let replayed = replay(config, file, prefix, &["--per-step"]);
    let stdout = text(&replayed.stdout);
    assert!(
        replayed.status.success(),
        "{stdout}\n{}",
        text(&replayed.stderr)
    );
    let episodes: usize = runs.iter().map(|(_, steps)| steps.len()).sum();
    assert!(
        stdout.contains(&format!("{episodes} episode(s)")),
        "{stdout}"
    );
    for (r, (scenario, steps)) in runs.iter().enumerate() {
        // `ac3 replay` names the run only when the file holds several.
        let run = if runs.len() > 1 {
            format!("run {} ", r + 1)
        } else {
            String::new()
        };
        for (i, n) in steps.iter().enumerate() {
            let line = format!("  {run}episode {} ({scenario}, ac3mpc): ", i + 1);
            assert!(
                stdout.contains(&format!("{line}{n} steps, {n} identical, 0 differ")),
                "{stdout}"
            );
        }
    }
}

impl Drop for Recorder {
    /// A failed test does not leave its recorder running.
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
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
    let pid = std::process::id();
    let dir = common::shipped_config_copy();
    common::short_courses(dir.path());
    let instance = format!("rec-{pid}");
    let prefix = format!("ac3r{pid}x0_");
    let out_dir = tempfile::tempdir().unwrap();
    let file = out_dir.path().join("run.mcap");

    // Realtime, as on a rig (the shipped 10 Hz, a 20 m course): one recording, complete.
    let recorder = Recorder::start(dir.path(), &instance, &prefix, &file);
    let steps = run_once(&mut run_command(
        dir.path(),
        &instance,
        &prefix,
        "realtime",
        "T3_V",
    ));
    let report = recorder.stop(&file);
    assert_complete(&report, &steps);
    assert_replays_identically(
        dir.path(),
        &file,
        &format!("ac3r{pid}x1_"),
        &[("T3_V", &steps)],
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

/// A lockstep loop runs as fast as the CPUs allow (a step in ~100–250 µs on two cores). The
/// recorder is stopped (SIGSTOP) early in the second of four episodes and continued (SIGCONT)
/// 60 ms later, while the run goes on: its subscribers queue what the loop published meanwhile
/// (a few hundred samples per topic, fewer than `RECORDER_BUFFER`), so it writes every sample,
/// and the SIGCONT that wakes its waits is not an error. With the consumers' latest-value
/// buffer it lost all but one sample of each topic in that window, and the SIGCONT ended it.
#[test]
fn a_lockstep_run_is_recorded_whole_by_a_recorder_that_was_stopped_in_it() {
    use ac3mpc::ipc::{InstanceName, IpcNode, IpcSettings, PlantState, WaitSettings};
    const EPISODES: u64 = 4;
    let pid = std::process::id();
    let dir = common::shipped_config_copy();
    let instance = format!("recl-{pid}");
    let prefix = format!("ac3r{pid}z0_");
    let out_dir = tempfile::tempdir().unwrap();
    let file = out_dir.path().join("lockstep.mcap");

    let recorder = Recorder::start(dir.path(), &instance, &prefix, &file);
    {
        // This test's own view of the loop's progress (a fourth plant_state subscriber).
        let settings = IpcSettings::new(InstanceName::new(&instance).unwrap(), "ac3-test-observer")
            .with_resource_prefix(&prefix)
            .unwrap();
        let node = IpcNode::open(&settings).unwrap();
        let states = node
            .subscriber::<PlantState>(WaitSettings::default())
            .unwrap();
        let run = run_command(dir.path(), &instance, &prefix, "lockstep", "T3_V")
            .args(["--episodes", &EPISODES.to_string()])
            .stdout(Stdio::piped())
            .spawn()
            .unwrap();
        let latest = |timeout: Duration| {
            let deadline = Instant::now() + timeout;
            let mut last = None;
            while Instant::now() < deadline {
                if let Some(s) = states.try_receive_latest().unwrap() {
                    last = Some((s.episode_id, s.seq));
                    if s.episode_id >= 2 && s.seq >= 20 {
                        break;
                    }
                }
                std::thread::yield_now();
            }
            last
        };
        let second = latest(Duration::from_secs(60)).expect("the run published no state");
        assert_eq!(second.0, 2, "{second:?}");
        recorder.signal(libc::SIGSTOP);
        std::thread::sleep(Duration::from_millis(60));
        // Still running: the episode count says how far (the last episode's id is EPISODES).
        let during = states
            .try_receive_latest()
            .unwrap()
            .map(|s| (s.episode_id, s.seq));
        recorder.signal(libc::SIGCONT);
        let out = run.wait_with_output().unwrap();
        assert!(out.status.success(), "{out:?}");
        let mid_run = during.is_some_and(|(episode, _)| episode < EPISODES);
        assert!(
            mid_run,
            "the run ended before the recorder was continued: {during:?}"
        );
        let steps = run_steps(&out.stdout);
        assert_eq!(steps.len() as u64, EPISODES, "{out:?}");
        std::thread::sleep(Duration::from_millis(300));
        let report = recorder.stop(&file);
        assert_complete(&report, &steps);
        assert_replays_identically(
            dir.path(),
            &file,
            &format!("ac3r{pid}z1_"),
            &[("T3_V", &steps)],
        );
    }
    for n in 0..2 {
        common::assert_domain_clean(&format!("ac3r{pid}z{n}_"));
    }
}

/// One recorder left running across two `ac3 run`s of one instance: both number their episodes
/// from 1, and the replay keeps them apart (it used to merge the runs' episodes by id, and
/// replayed a mixture of both).
#[test]
fn a_recording_of_two_runs_replays_each_run_on_its_own() {
    let pid = std::process::id();
    let dir = common::shipped_config_copy();
    let instance = format!("recm-{pid}");
    let prefix = format!("ac3r{pid}w0_");
    let out_dir = tempfile::tempdir().unwrap();
    let file = out_dir.path().join("two-runs.mcap");

    let recorder = Recorder::start(dir.path(), &instance, &prefix, &file);
    let mut runs: Vec<(&str, Vec<u64>)> = Vec::new();
    for (scenario, episodes) in [("T3_V", "2"), ("T1_C", "1")] {
        let steps = run_once(
            run_command(dir.path(), &instance, &prefix, "lockstep", scenario)
                .args(["--episodes", episodes]),
        );
        runs.push((scenario, steps));
    }
    let report = recorder.stop(&file);
    let all: Vec<u64> = runs.iter().flat_map(|(_, s)| s.iter().copied()).collect();
    assert_complete(&report, &all);
    let runs: Vec<(&str, &[u64])> = runs.iter().map(|(s, n)| (*s, n.as_slice())).collect();
    assert_replays_identically(dir.path(), &file, &format!("ac3r{pid}w1_"), &runs);
    for n in 0..2 {
        common::assert_domain_clean(&format!("ac3r{pid}w{n}_"));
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
        let recorder = node
            .recording_subscriber::<PlantState>(WaitSettings::new(WaitMode::Events))
            .unwrap();
        // The recorder has seen the stream's first sample; then it stalls.
        let mut first = PlantState {
            seq: 0,
            episode_id: 1,
            ..Default::default()
        };
        assert_eq!(publisher.send(&mut first).unwrap(), 2);
        assert_eq!(recorder.try_receive().unwrap().map(|m| m.seq), Some(0));
        let n = 10_000u64;
        for seq in 1..n {
            let mut m = PlantState {
                seq,
                episode_id: 1,
                ..Default::default()
            };
            assert_eq!(publisher.send(&mut m).unwrap(), 2);
        }
        // Latest value: the stalled subscriber finds the newest sample only.
        let got = stalled.try_receive().unwrap().unwrap();
        assert_eq!(got.seq, n - 1);
        assert!(stalled.try_receive().unwrap().is_none());
        // A recorder's subscriber finds the newest RECORDER_BUFFER samples, in order, and
        // counts the older ones as lost.
        let queued = ac3mpc::ipc::RECORDER_BUFFER as u64;
        let mut seqs = Vec::new();
        while let Some(m) = recorder.try_receive().unwrap() {
            seqs.push(m.seq);
        }
        assert_eq!(seqs, ((n - queued)..n).collect::<Vec<_>>());
        assert_eq!(recorder.stats().sequence.missing, n - 1 - queued);
    }
    common::assert_domain_clean(&prefix);
}
