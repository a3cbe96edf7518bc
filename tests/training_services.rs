//! Training through the services (`ac3 train --services`, `ac3-agent --train`): the reward
//! improves, lockstep training is bit-identical for a seed, the checkpoints load and drive
//! `ac3 run`, SIGTERM mid-training leaves a complete checkpoint, realtime training runs.
//!
//! Every test has its own instance, iceoryx2 domain and a copy of the shipped configs with
//! 60 m training courses and a small network (2 × 32, 500-step rollouts, constant learning
//! rate), so that a few thousand steps of training take seconds.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use ac3mpc::cli::train::{LoggedEpisode, parse_episode_log};
use ac3mpc::rl::checkpoint::Checkpoint;

const AC3: &str = env!("CARGO_BIN_EXE_ac3");

/// A private config directory, instance, iceoryx2 domain and output directory.
struct Fixture {
    dir: tempfile::TempDir,
    out: tempfile::TempDir,
    instance: String,
    prefix: String,
}

/// `text` with `from` replaced by `to` exactly once (so a changed shipped file fails loudly
/// instead of silently testing something else).
fn replace_once(text: &str, from: &str, to: &str) -> String {
    assert_eq!(text.matches(from).count(), 1, "`{from}` must occur once");
    text.replacen(from, to, 1)
}

fn edit(path: &Path, edits: &[(&str, &str)]) {
    let mut text = std::fs::read_to_string(path).unwrap();
    for (from, to) in edits {
        text = replace_once(&text, from, to);
    }
    std::fs::write(path, text).unwrap();
}

impl Fixture {
    /// `n_steps`: rollout length of the `[ac3mpc]` PPO section (one instance).
    fn new(tag: &str, n_steps: usize) -> Self {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let pid = std::process::id();
        let dir = common::shipped_config_copy();
        edit(
            &dir.path().join("controllers.toml"),
            &[
                (
                    "course_length_m = 200.0    # an episode",
                    "course_length_m = 60.0 #",
                ),
                (
                    "max_duration_s = 60.0      # ...",
                    "max_duration_s = 20.0 #",
                ),
                ("length_m = 200.0           # knots", "length_m = 60.0 #"),
            ],
        );
        // The [ac3mpc] section: one instance, shorter rollouts, a small network, constant lr.
        // Each key is set whatever its shipped value (the first line of the section with it).
        let ppo = dir.path().join("ppo.toml");
        let text = std::fs::read_to_string(&ppo).unwrap();
        let at = text.find("[ac3mpc]").unwrap();
        let (head, tail) = text.split_at(at);
        let mut lines: Vec<String> = tail.lines().map(str::to_string).collect();
        for (key, value) in [
            ("n_envs", "1".to_string()),
            ("n_steps", n_steps.to_string()),
            ("batch_size", n_steps.min(100).to_string()),
            ("n_epochs", "10".to_string()),
            ("learning_rate", "1e-3".to_string()),
            ("lr_schedule", "\"constant\"".to_string()),
            ("hidden_sizes", "[32, 32]".to_string()),
        ] {
            let line = lines
                .iter_mut()
                .find(|l| l.split('=').next().is_some_and(|k| k.trim() == key))
                .unwrap_or_else(|| panic!("ppo.toml [ac3mpc] has no {key}"));
            *line = format!("{key} = {value}");
        }
        let tail = lines.join("\n") + "\n";
        std::fs::write(&ppo, format!("{head}{tail}")).unwrap();
        // Shorter evaluation courses for `ac3 run` with the trained checkpoint.
        let scenarios = dir.path().join("scenarios.toml");
        let text = std::fs::read_to_string(&scenarios).unwrap();
        std::fs::write(
            &scenarios,
            text.replace("course_length_m = 200.0", "course_length_m = 40.0"),
        )
        .unwrap();
        // Realtime at 20 Hz (twice real time for Ts = 0.1 s); the e2e budget fits the tick.
        edit(
            &dir.path().join("services.toml"),
            &[
                ("rate_hz = 0.0 ", "rate_hz = 20.0 "),
                ("e2e_us = 80000 ", "e2e_us = 40000 "),
            ],
        );
        Self {
            dir,
            out: tempfile::tempdir().unwrap(),
            instance: format!("{tag}-{pid}-{n}"),
            prefix: format!("ac3t{pid}x{n}_"),
        }
    }

    fn config(&self) -> &Path {
        self.dir.path()
    }

    /// An output directory of this fixture.
    fn out(&self, name: &str) -> PathBuf {
        self.out.path().join(name)
    }

    /// `ac3 train --controller ac3mpc --services` with this fixture, plus `extra`.
    fn train_command(&self, out: &Path, episodes: u64, seed: u64, extra: &[&str]) -> Command {
        let mut cmd = Command::new(AC3);
        cmd.arg("--config")
            .arg(self.config())
            .args(["train", "--controller", "ac3mpc", "--services"])
            .args([
                "--episodes",
                &episodes.to_string(),
                "--seed",
                &seed.to_string(),
            ])
            .arg("--out")
            .arg(out)
            .args(["--instance", &self.instance, "--iox-prefix", &self.prefix])
            .args(extra);
        cmd
    }

    fn train(&self, out: &Path, episodes: u64, seed: u64, extra: &[&str]) -> Output {
        self.train_command(out, episodes, seed, extra)
            .output()
            .unwrap()
    }

    /// Removes iceoryx2's persistent node counter of this private domain, then checks that
    /// nothing else of the domain is left.
    fn assert_clean(&self) {
        common::assert_domain_clean(&self.prefix);
    }
}

fn assert_success(out: &Output) {
    assert!(
        out.status.success(),
        "exit {:?}\nstdout:\n{}\nstderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn episodes(out: &Path) -> Vec<LoggedEpisode> {
    let text = std::fs::read_to_string(out.join("episodes.csv")).unwrap();
    parse_episode_log(&text).unwrap()
}

fn mean_return(rows: &[LoggedEpisode]) -> f64 {
    rows.iter().map(|r| r.episode_return).sum::<f64>() / rows.len() as f64
}

#[test]
fn training_through_the_services_improves_the_reward_bit_identically() {
    let f = Fixture::new("improve", 500);
    let long = f.out("long");
    let out = f.train(
        &long,
        120,
        3,
        &["--json", "--checkpoint-every-steps", "2000"],
    );
    assert_success(&out);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(
        stdout.lines().filter(|l| l.starts_with("episode ")).count(),
        120
    );
    let json: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(json["episodes"], 120);

    let rows = episodes(&long);
    assert_eq!(rows.len(), 120);
    assert!(
        rows.iter()
            .enumerate()
            .all(|(i, r)| r.episode_id == i as u64 + 1)
    );
    let (first, last) = (mean_return(&rows[..20]), mean_return(&rows[100..]));
    eprintln!("mean return: first 20 episodes {first}, last 20 {last}");
    // Measured (seed 3): -4.90 over the first 20 episodes, -2.44 over the last 20. Deterministic,
    // so the margin only has to survive changes of the configs, not noise.
    assert!(
        last > first + 0.3 * first.abs(),
        "mean return of the first 20 episodes {first}, of the last 20 {last}"
    );
    let curve = std::fs::read_to_string(long.join("curve.csv")).unwrap();
    let steps = rows.last().unwrap().steps;
    assert_eq!(curve.lines().count() as u64, 1 + steps / 500, "{curve}");

    // The final and the periodic checkpoints load, with the steps trained.
    let ckpt = Checkpoint::load(&long.join("final.safetensors")).unwrap();
    assert_eq!(ckpt.env, "ac3mpc");
    assert_eq!(ckpt.steps_trained, steps);
    assert!(ckpt.adam.is_some());
    ckpt.policy().unwrap();
    let periodic = Checkpoint::load(&long.join("steps-2000.safetensors")).unwrap();
    assert_eq!(periodic.steps_trained, 2000);
    assert_eq!(
        ckpt.policy.hidden_sizes,
        vec![32, 32],
        "the fixture's network"
    );

    // Lockstep training is bit-identical for a seed: a shorter run (without periodic
    // checkpoints) repeats the first episodes, returns included, across several updates.
    let short = f.out("short");
    assert_success(&f.train(&short, 25, 3, &["--checkpoint-every-steps", "0"]));
    let again = episodes(&short);
    assert_eq!(again.len(), 25);
    assert!(again.last().unwrap().steps > 1500, "crosses updates");
    assert_eq!(again[..], rows[..25]);

    // The trained policy drives `ac3 run` through the services.
    let run = Command::new(AC3)
        .arg("--config")
        .arg(f.config())
        .args([
            "run",
            "--controller",
            "ac3mpc",
            "--scenario",
            "T1_C",
            "--json",
        ])
        .arg("--checkpoint")
        .arg(long.join("final.safetensors"))
        .args(["--instance", &f.instance, "--iox-prefix", &f.prefix])
        .output()
        .unwrap();
    assert_success(&run);
    let v: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&run.stdout).trim()).unwrap();
    assert_eq!(v["status"], "completed", "{v}");
    f.assert_clean();
}

#[test]
fn sigterm_mid_training_leaves_a_complete_checkpoint() {
    let f = Fixture::new("sigterm", 200);
    let out = f.out("run");
    let mut child = f
        .train_command(&out, 1_000_000, 5, &[])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Mid-training: a few episodes and several updates (1,000 steps: five 200-step rollouts)
    // done, the next episode running. Counted in steps, not episodes: the episodes' lengths
    // depend on the terrain each one draws.
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let (logged, steps) = std::fs::read_to_string(out.join("episodes.csv"))
            .ok()
            .and_then(|t| parse_episode_log(&t).ok())
            .map_or((0, 0), |rows| {
                (rows.len(), rows.last().map_or(0, |r| r.steps))
            });
        if logged >= 8 && steps > 1000 {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "no training progress within 60 s"
        );
        assert!(
            child.try_wait().unwrap().is_none(),
            "ac3 train exited early"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    // SAFETY: kill(2) on a child this test spawned and has not waited for.
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        assert!(
            Instant::now() < deadline,
            "ac3 train did not exit after SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    let stderr = std::io::read_to_string(child.stderr.take().unwrap()).unwrap();
    assert_eq!(status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("interrupted after"), "{stderr}");
    let ckpt = Checkpoint::load(&out.join("final.safetensors")).unwrap();
    let rows = episodes(&out);
    assert!(rows.len() >= 8);
    // The interrupted episode's steps count too: the checkpoint is of the moment of the stop.
    assert!(ckpt.steps_trained >= rows.last().unwrap().steps, "{stderr}");
    assert!(
        ckpt.steps_trained > 1000,
        "several updates happened before the stop"
    );
    ckpt.policy().unwrap();
    // Written atomically: no temporary file left.
    let stray: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp"))
        .collect();
    assert!(stray.is_empty(), "{stray:?}");
    f.assert_clean();
}

#[test]
fn realtime_training_updates_without_stopping_the_loop() {
    // 50-step rollouts so that updates happen while the 20 Hz loop runs.
    let f = Fixture::new("realtime", 50);
    let out = f.out("rt");
    let run = f.train(&out, 2, 7, &["--mode", "realtime", "--json"]);
    assert_success(&run);
    let rows = episodes(&out);
    assert_eq!(rows.len(), 2);
    let ckpt = Checkpoint::load(&out.join("final.safetensors")).unwrap();
    assert_eq!(ckpt.steps_trained, rows[1].steps);
    let curve = std::fs::read_to_string(out.join("curve.csv")).unwrap();
    assert!(curve.lines().count() >= 2, "at least one update: {curve}");
    f.assert_clean();
}

#[test]
fn bad_training_arguments_exit_2() {
    let f = Fixture::new("bad", 500);
    let no_episodes = Command::new(AC3)
        .args(["train", "--controller", "ac3mpc", "--services"])
        .output()
        .unwrap();
    assert_eq!(no_episodes.status.code(), Some(2));
    let resume_other = f.train(
        &f.out("x"),
        1,
        0,
        &[
            "--resume",
            concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/checkpoints/ac/final.safetensors"
            ),
        ],
    );
    assert_eq!(resume_other.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&resume_other.stderr);
    assert!(
        stderr.contains("checkpoint is for `ac`, not `ac3mpc`"),
        "{stderr}"
    );
}
