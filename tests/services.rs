//! The three services as real processes: determinism of lockstep runs, equality with the
//! in-process step, realtime runs, side-by-side instances and orderly shutdown.
//!
//! Every test uses its own instance name and its own iceoryx2 resource prefix (a private
//! domain), and a copy of the shipped configs with 20 m courses so that runs stay short.

mod common;
use common::leftovers;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use ac3mpc::control::{ControllerKind, Observer};
use ac3mpc::episode::{Setup, closed_loop};
use ac3mpc::rl::checkpoint::Checkpoint;
use ac3mpc::rl::config::{Activation, PolicyConfig};
use ac3mpc::rl::env::Space;
use ac3mpc::rl::normalizer::ObsNormalizer;
use ac3mpc::rl::policy::ActorCritic;

const AC3: &str = env!("CARGO_BIN_EXE_ac3");
const PLANT: &str = env!("CARGO_BIN_EXE_ac3-plant");
const MPC: &str = env!("CARGO_BIN_EXE_ac3-mpc");
const AGENT: &str = env!("CARGO_BIN_EXE_ac3-agent");
const SCENARIO: &str = "T3_V";

/// A private config directory, instance name and iceoryx2 domain.
struct Fixture {
    dir: tempfile::TempDir,
    instance: String,
    prefix: String,
}

impl Fixture {
    fn new(tag: &str) -> Self {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let pid = std::process::id();
        let dir = common::shipped_config_copy();
        common::short_courses(dir.path());
        common::realtime_at_20_hz(dir.path());
        Self {
            dir,
            instance: format!("{tag}-{pid}-{n}"),
            prefix: format!("ac3s{pid}x{n}_"),
        }
    }

    fn config(&self) -> &Path {
        self.dir.path()
    }

    fn setup(&self) -> Setup {
        Setup::load(self.config()).unwrap()
    }

    /// `ac3 run` with this fixture's config, `instance` and domain, plus `extra`.
    fn run_command(&self, instance: &str, extra: &[&str]) -> Command {
        let mut run = Command::new(AC3);
        run.arg("--config")
            .arg(self.config())
            .args(["run", "--scenario", SCENARIO, "--json"])
            .args(["--instance", instance, "--iox-prefix", &self.prefix])
            .args(extra)
            .env("RAYON_NUM_THREADS", "1");
        run
    }

    /// [`Fixture::run_command`], run to its end.
    fn run(&self, instance: &str, extra: &[&str]) -> Output {
        self.run_command(instance, extra).output().unwrap()
    }

    /// [`Fixture::run_command`] of this fixture's instance, started with stdout and stderr
    /// piped.
    fn spawn_run(&self, extra: &[&str]) -> Child {
        self.run_command(&self.instance, extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    }

    fn run_json(&self, extra: &[&str]) -> serde_json::Value {
        let out = self.run(&self.instance, extra);
        parse_run(&out)
    }

    /// Removes iceoryx2's persistent node counter of this private domain, then checks that
    /// nothing else of the domain is left.
    fn assert_clean(&self) {
        common::assert_domain_clean(&self.prefix);
    }

    /// Writes a checkpoint of a freshly initialised (seeded) policy for `kind`.
    fn checkpoint(&self, kind: ControllerKind) -> PathBuf {
        let setup = self.setup();
        let names = Observer::new(kind, &setup.controllers, setup.mpc.accel_gain).names();
        let dim = names.len();
        let cfg = PolicyConfig {
            hidden_sizes: vec![16, 16],
            activation: Activation::Tanh,
            log_std_init: -0.5,
            ortho_init: true,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let model = ActorCritic::new(dim, 1, &cfg, &mut rng).unwrap();
        let bound = setup.controllers.ac3mpc.action_bound as f32;
        let checkpoint = Checkpoint {
            env: kind.name().into(),
            observation: Space::new(names, vec![-10.0; dim], vec![10.0; dim]).unwrap(),
            action: Space::new(vec!["a_rl".into()], vec![-bound], vec![bound]).unwrap(),
            policy: cfg,
            steps_trained: 0,
            config_hash: 0,
            seed: 7,
            params: model.named_params().unwrap(),
            obs_norm: ObsNormalizer::new(dim, false, 10.0, 1e-8),
            ret_norm: None,
            adam: None,
        };
        let path = self.dir.path().join(format!("{}.safetensors", kind.name()));
        checkpoint.save(&path).unwrap();
        path
    }
}

fn parse_run(out: &Output) -> serde_json::Value {
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "ac3 run failed ({:?}): stdout {stdout} stderr {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(stdout.trim()).unwrap()
}

/// The in-process lockstep loop (`ac3 eval`'s) on the same config and scenario:
/// (trajectory hash, steps).
fn in_process_hash(setup: &Setup, kind: ControllerKind, checkpoint: Option<&Path>) -> (u64, u64) {
    let scenario = setup.scenarios.get(SCENARIO).unwrap();
    let policy = checkpoint.map(|path| Checkpoint::load(path).unwrap().policy().unwrap());
    let result = closed_loop::run_episode(setup, kind, scenario, policy).unwrap();
    (result.hash.value(), result.steps)
}

/// The shipped checkpoint of a controller.
fn shipped_checkpoint(kind: ControllerKind) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("checkpoints")
        .join(kind.name())
        .join("final.safetensors")
}

fn hash_of(v: &serde_json::Value) -> u64 {
    u64::from_str_radix(v["trajectory_hash"].as_str().unwrap(), 16).unwrap()
}

fn assert_clean_run(v: &serde_json::Value) {
    assert_eq!(v["fallbacks"]["agent"], 0, "{v}");
    assert_eq!(v["fallbacks"]["mpc"], 0, "{v}");
    assert_eq!(v["fallbacks"]["safe_stop"], 0, "{v}");
    assert_eq!(v["deadline_misses"], 0, "{v}");
    assert!(v["steps"].as_u64().unwrap() > 10, "{v}");
}

#[test]
fn mpc_lockstep_runs_are_identical_and_equal_the_in_process_step() {
    let f = Fixture::new("mpc-ls");
    let a = f.run_json(&["--controller", "mpc"]);
    let b = f.run_json(&["--controller", "mpc"]);
    assert_clean_run(&a);
    assert_eq!(a["mode"], "lockstep");
    assert_eq!(a["controller"], "mpc");
    assert_eq!(a["trajectory_hash"], b["trajectory_hash"]);
    assert_eq!(a["rms_mps"], b["rms_mps"]);
    let (hash, steps) = in_process_hash(&f.setup(), ControllerKind::Mpc, None);
    assert_eq!(hash_of(&a), hash, "services {a} vs in-process {hash:016x}");
    assert_eq!(a["steps"].as_u64().unwrap(), steps);
    assert!(a["stages"]["e2e"]["p50_us"].as_f64().unwrap() > 0.0);
    for stage in ["mpc_solve", "mpc_to_plant"] {
        assert!(
            a["stages"][stage]["count"].as_u64().unwrap() > 0,
            "{stage}: {a}"
        );
    }
    f.assert_clean();
}

#[test]
fn episodes_back_to_back_on_the_same_services_are_identical() {
    let f = Fixture::new("episodes");
    let ckpt = f.checkpoint(ControllerKind::Ac3Mpc);
    let out = f.run(
        &f.instance,
        &[
            "--controller",
            "ac3mpc",
            "--episodes",
            "3",
            "--checkpoint",
            ckpt.to_str().unwrap(),
        ],
    );
    assert!(out.status.success(), "{out:?}");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let runs: Vec<serde_json::Value> = stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(runs.len(), 3, "{stdout}");
    let (hash, _) = in_process_hash(&f.setup(), ControllerKind::Ac3Mpc, Some(&ckpt));
    for run in &runs {
        assert_clean_run(run);
        assert_eq!(hash_of(run), hash, "{run}");
    }
    f.assert_clean();
}

#[test]
fn ac3mpc_lockstep_through_the_agent_equals_the_in_process_step() {
    let f = Fixture::new("ac3-ls");
    let ckpt = f.checkpoint(ControllerKind::Ac3Mpc);
    let ckpt_arg = ckpt.to_str().unwrap();
    let a = f.run_json(&["--controller", "ac3mpc", "--checkpoint", ckpt_arg]);
    let b = f.run_json(&["--controller", "ac3mpc", "--checkpoint", ckpt_arg]);
    assert_clean_run(&a);
    assert_eq!(a["trajectory_hash"], b["trajectory_hash"]);
    let (hash, steps) = in_process_hash(&f.setup(), ControllerKind::Ac3Mpc, Some(&ckpt));
    assert_eq!(hash_of(&a), hash, "services {a} vs in-process {hash:016x}");
    assert_eq!(a["steps"].as_u64().unwrap(), steps);
    // A different controller on the same scenario is a different trajectory.
    let mpc = f.run_json(&["--controller", "mpc"]);
    assert_ne!(a["trajectory_hash"], mpc["trajectory_hash"]);
    f.assert_clean();
}

/// MPC+DOB on the services: the MPC service runs the disturbance observer inside its
/// `ControllerStep`, the agent idles (no checkpoint), and the trajectory is the in-process one.
#[test]
fn mpc_dob_lockstep_runs_equal_the_in_process_step() {
    let f = Fixture::new("dob-ls");
    let a = f.run_json(&["--controller", "mpc_dob"]);
    let b = f.run_json(&["--controller", "mpc_dob"]);
    assert_clean_run(&a);
    assert_eq!(a["controller"], "mpc_dob");
    assert_eq!(a["trajectory_hash"], b["trajectory_hash"]);
    let (hash, steps) = in_process_hash(&f.setup(), ControllerKind::MpcDob, None);
    assert_eq!(hash_of(&a), hash, "services {a} vs in-process {hash:016x}");
    assert_eq!(a["steps"].as_u64().unwrap(), steps);
    // The observer changes the trajectory: not the plain MPC's.
    let (mpc_hash, _) = in_process_hash(&f.setup(), ControllerKind::Mpc, None);
    assert_ne!(hash, mpc_hash);
    f.assert_clean();
}

#[test]
fn shipped_checkpoints_through_the_services_equal_the_in_process_loop() {
    let f = Fixture::new("shipped");
    for kind in [
        ControllerKind::Ac3Mpc,
        ControllerKind::Ac2Mpc,
        ControllerKind::Ac,
    ] {
        let ckpt = shipped_checkpoint(kind);
        let v = f.run_json(&[
            "--controller",
            kind.name(),
            "--checkpoint",
            ckpt.to_str().unwrap(),
        ]);
        assert_clean_run(&v);
        let (hash, steps) = in_process_hash(&f.setup(), kind, Some(&ckpt));
        assert_eq!(
            hash_of(&v),
            hash,
            "{kind}: services {v} vs in-process {hash:016x}"
        );
        assert_eq!(v["steps"].as_u64().unwrap(), steps, "{kind}");
    }
    // The default controller and checkpoint of `ac3 run` (relative to the working directory).
    let out = Command::new(AC3)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .arg("--config")
        .arg(f.config())
        .args(["run", "--json", "--iox-prefix", &f.prefix])
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .unwrap();
    let v = parse_run(&out);
    assert_eq!(v["controller"], "ac3mpc");
    assert_eq!(v["scenario"], "T3_V");
    let (hash, _) = in_process_hash(
        &f.setup(),
        ControllerKind::Ac3Mpc,
        Some(&shipped_checkpoint(ControllerKind::Ac3Mpc)),
    );
    assert_eq!(hash_of(&v), hash);
    f.assert_clean();
}

#[test]
fn realtime_run_at_20_hz_completes_without_deadline_misses() {
    let f = Fixture::new("rt");
    let v = f.run_json(&["--controller", "mpc", "--mode", "realtime"]);
    assert_eq!(v["mode"], "realtime");
    assert_clean_run(&v);
    f.assert_clean();
}

#[test]
fn two_instances_side_by_side_do_not_interfere() {
    let f = Fixture::new("pair");
    let ckpt = f.checkpoint(ControllerKind::Ac3Mpc);
    let ckpt_arg = ckpt.to_str().unwrap().to_string();
    let (first, second) = (format!("{}-a", f.instance), format!("{}-b", f.instance));
    let (a, b) = std::thread::scope(|s| {
        let a = s.spawn(|| f.run(&first, &["--controller", "mpc"]));
        let b = s.spawn(|| {
            f.run(
                &second,
                &["--controller", "ac3mpc", "--checkpoint", &ckpt_arg],
            )
        });
        (a.join().unwrap(), b.join().unwrap())
    });
    let (a, b) = (parse_run(&a), parse_run(&b));
    assert_clean_run(&a);
    assert_clean_run(&b);
    let (mpc_hash, _) = in_process_hash(&f.setup(), ControllerKind::Mpc, None);
    let (ac3_hash, _) = in_process_hash(&f.setup(), ControllerKind::Ac3Mpc, Some(&ckpt));
    assert_eq!(hash_of(&a), mpc_hash);
    assert_eq!(hash_of(&b), ac3_hash);
    f.assert_clean();
}

/// An agent that is late every step: the MPC runs counted MPC-only steps and, after
/// `consecutive_misses_to_safe_stop` (5) in a row, a safe stop. The agent is held with SIGSTOP
/// once it has announced itself (its ports exist, so the episode still starts), and continued
/// once the MPC commands the safe stop. (A 1 µs agent budget made it late only by timing: on a
/// loaded machine the MPC woke after the agent had answered, and the episode completed.)
#[test]
fn a_late_agent_gives_counted_mpc_only_steps_then_a_safe_stop() {
    use ac3mpc::ipc::{AgentReport, Command as CommandMsg, Subscriber, WaitMode, WaitSettings};
    let f = Fixture::new("late");
    let node = test_node(&f, "ac3-late-test");
    let wait = WaitSettings::new(WaitMode::Events);
    let reports: Subscriber<AgentReport> = node.subscriber(wait).unwrap();
    let commands: Subscriber<CommandMsg> = node.subscriber(wait).unwrap();
    let ckpt = f.checkpoint(ControllerKind::Ac3Mpc);
    let mut run = f.spawn_run(&[
        "--controller",
        "ac3mpc",
        "--mode",
        "realtime",
        "--checkpoint",
        ckpt.to_str().unwrap(),
    ]);
    let deadline = Instant::now() + Duration::from_secs(60);
    let agent = loop {
        assert!(
            Instant::now() < deadline,
            "the agent did not announce itself"
        );
        if let Some(r) = reports.wait_for(Duration::from_millis(20)).unwrap()
            && r.episode_id == 0
        {
            break r.pid as libc::pid_t;
        }
    };
    // SAFETY: kill(2) on the agent process that `ac3 run` started for this test.
    assert_eq!(unsafe { libc::kill(agent, libc::SIGSTOP) }, 0);
    loop {
        assert!(Instant::now() < deadline, "the MPC commanded no safe stop");
        if let Some(c) = commands.wait_for(Duration::from_millis(20)).unwrap()
            && c.flags & CommandMsg::FLAG_SAFE_STOP != 0
        {
            break;
        }
    }
    // SAFETY: as above.
    assert_eq!(unsafe { libc::kill(agent, libc::SIGCONT) }, 0);
    let (status, out) = common::finish(&mut run, Duration::from_secs(60));
    assert_eq!(status.code(), Some(1), "{out}");
    assert!(out.contains("did not complete: safe stop"), "{out}");
    let v: serde_json::Value = serde_json::from_str(out.lines().next().unwrap()).unwrap();
    assert_eq!(v["status"], "safe stop", "{v}");
    // services.toml: consecutive_misses_to_safe_stop = 5.
    assert!(v["fallbacks"]["agent"].as_u64().unwrap() >= 5, "{v}");
    assert_eq!(v["fallbacks"]["mpc"], 0, "{v}");
    assert_eq!(v["fallbacks"]["safe_stop"], 1, "{v}");
    drop((reports, commands, node));
    f.assert_clean();
}

fn spawn_service(f: &Fixture, bin: &str, mode: &str) -> Child {
    Command::new(bin)
        .arg("--config")
        .arg(f.config())
        .args(["--instance", &f.instance, "--iox-prefix", &f.prefix])
        .args(["--mode", mode])
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap()
}

fn sigterm(child: &Child) {
    // SAFETY: kill(2) on a child this test spawned and has not waited for.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
    }
}

fn wait_exit(child: &mut Child, within: Duration) -> std::process::ExitStatus {
    let deadline = Instant::now() + within;
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("process did not exit within {within:?} of SIGTERM");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn sigterm_stops_each_service_with_exit_0_and_no_shared_memory_left() {
    let f = Fixture::new("term");
    let mut children: Vec<Child> = [PLANT, MPC, AGENT]
        .iter()
        .map(|bin| spawn_service(&f, bin, "lockstep"))
        .collect();
    // Let them open their nodes and ports (and, for a slow start, block in a wait).
    std::thread::sleep(Duration::from_millis(800));
    stop_all(&mut children);
    f.assert_clean();
}

/// SIGTERM to every service, then each must exit 0 within 5 s.
fn stop_all(services: &mut [Child]) {
    for service in services.iter() {
        sigterm(service);
    }
    for service in services.iter_mut() {
        let status = wait_exit(service, Duration::from_secs(5));
        assert!(status.success(), "{status:?}");
    }
}

#[test]
fn a_run_after_a_killed_service_cleans_its_leftovers() {
    let f = Fixture::new("kill9");
    let mut children: Vec<Child> = [PLANT, MPC]
        .iter()
        .map(|bin| spawn_service(&f, bin, "lockstep"))
        .collect();
    std::thread::sleep(Duration::from_millis(800));
    for child in &mut children {
        child.kill().unwrap();
        child.wait().unwrap();
    }
    assert!(
        !leftovers(&f.prefix).is_empty(),
        "kill -9 should leave resources"
    );
    // Same instance and domain: the new services remove the dead nodes' resources at start.
    let v = f.run_json(&["--controller", "mpc"]);
    assert_clean_run(&v);
    f.assert_clean();
}

#[test]
fn sigterm_to_ac3_run_mid_episode_stops_the_services_cleanly() {
    let f = Fixture::new("runterm");
    let mut run = f.spawn_run(&["--controller", "mpc", "--mode", "realtime"]);
    // The 20 m course takes about 2.5 s at 20 Hz: stop it in the middle.
    std::thread::sleep(Duration::from_millis(1500));
    sigterm(&run);
    let status = wait_exit(&mut run, Duration::from_secs(15));
    let out = run.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    // An interrupted episode is not a completed one: exit 1 with the reason.
    assert_eq!(status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("did not complete: stopped"), "{stderr}");
    let v: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).trim()).unwrap();
    assert_eq!(v["status"], "stopped");
    f.assert_clean();
}

/// `ac3 run … | head -1`: the reader goes away after the first report. The run ends at the
/// next report with exit 0 and its services shut down (`println!` panicked there, exit 101).
#[test]
fn a_reader_that_goes_away_ends_ac3_run_cleanly() {
    use std::io::{BufRead, BufReader};
    let f = Fixture::new("runpipe");
    let mut run = f.spawn_run(&[
        "--controller",
        "mpc",
        "--mode",
        "lockstep",
        "--episodes",
        "50",
    ]);
    let mut first = String::new();
    {
        let mut reader = BufReader::new(run.stdout.take().unwrap());
        reader.read_line(&mut first).unwrap();
    }
    let v: serde_json::Value = serde_json::from_str(first.trim()).unwrap();
    assert_eq!(v["status"], "completed", "{first}");
    let status = wait_exit(&mut run, Duration::from_secs(60));
    let out = run.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(status.success(), "{status}: {stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    f.assert_clean();
}

/// `ac3 run` of the fixture's instance with `extra`, killed (and the test failed) if it has
/// not ended within `limit`.
fn run_within(f: &Fixture, extra: &[&str], limit: Duration) -> Output {
    let mut run = f.spawn_run(extra);
    let deadline = Instant::now() + limit;
    while run.try_wait().unwrap().is_none() {
        if Instant::now() > deadline {
            let _ = run.kill();
            let out = run.wait_with_output().unwrap();
            panic!(
                "ac3 run {extra:?} did not end within {limit:?}: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    run.wait_with_output().unwrap()
}

/// The agent as a systemd unit starts it: with a checkpoint of its own.
fn spawn_agent(f: &Fixture, checkpoint: &Path) -> Child {
    Command::new(AGENT)
        .arg("--config")
        .arg(f.config())
        .args(["--instance", &f.instance, "--iox-prefix", &f.prefix])
        .args(["--mode", "lockstep", "--checkpoint"])
        .arg(checkpoint)
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap()
}

/// `ac3 run --attach` drives services that run on their own (as systemd runs its units) and
/// leaves them running. Client after client, every run equals the in-process loop: clients
/// used to number their episodes from 1 on long-lived services, and from the second client
/// on the agent met the earlier client's last samples as its own (a 10 s stall; from the
/// third client, two sequence errors per step and another trajectory). A Reset the agent's
/// checkpoint does not fit ends at once with exit 2, and the next client is not disturbed
/// by it (it was: the MPC still waited out its timeout for the refused episode's action).
#[test]
fn attached_clients_one_after_another_equal_the_in_process_step() {
    let f = Fixture::new("attach");
    short_lockstep_timeout(&f);
    let checkpoint = shipped_checkpoint(ControllerKind::Ac3Mpc);
    let mut services = vec![
        spawn_service(&f, PLANT, "lockstep"),
        spawn_service(&f, MPC, "lockstep"),
        spawn_agent(&f, &checkpoint),
    ];
    let (hash, steps) = in_process_hash(&f.setup(), ControllerKind::Ac3Mpc, Some(&checkpoint));
    let attach = ["--attach", "--mode", "lockstep"];
    let assert_equal = |v: &serde_json::Value, client: &str| {
        assert_clean_run(v);
        assert_eq!(v["sequence_errors"], 0, "{client}: {v}");
        assert_eq!(v["rejected_messages"], 0, "{client}: {v}");
        assert_eq!(hash_of(v), hash, "{client}: {v} vs in-process {hash:016x}");
        assert_eq!(v["steps"].as_u64().unwrap(), steps, "{client}: {v}");
    };
    // Each client's lockstep run takes well under a second here; a minute is a hang.
    let limit = Duration::from_secs(60);
    for client in ["first", "second", "third"] {
        assert_equal(&parse_run(&run_within(&f, &attach, limit)), client);
    }
    let refused = run_within(
        &f,
        &["--attach", "--mode", "lockstep", "--controller", "ac2mpc"],
        limit,
    );
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert_eq!(refused.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("episode 1 was refused by ac3-agent"),
        "{stderr}"
    );
    let out = run_within(
        &f,
        &["--attach", "--mode", "lockstep", "--episodes", "2"],
        limit,
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for line in stdout.lines() {
        assert_equal(
            &serde_json::from_str(line).unwrap(),
            "after the refused one",
        );
    }
    assert_eq!(stdout.lines().count(), 2, "{stdout}");
    for service in &mut services {
        assert!(
            service.try_wait().unwrap().is_none(),
            "a client stopped a service"
        );
    }
    stop_all(&mut services);
    f.assert_clean();
}

/// A stall on a missed message then costs 1 s, not the shipped 10 s: a regression fails a
/// test's comparisons instead of holding it up.
fn short_lockstep_timeout(f: &Fixture) {
    let services_toml = f.config().join("services.toml");
    let text = std::fs::read_to_string(&services_toml).unwrap();
    let short = text.replace(
        "lockstep_timeout_ms = 10000 ",
        "lockstep_timeout_ms = 1000 ",
    );
    assert_ne!(
        short, text,
        "services.toml has no lockstep_timeout_ms = 10000"
    );
    std::fs::write(&services_toml, short).unwrap();
}

/// A client of the fixture's domain that the test drives itself (node `name`), with its
/// episode-control publisher.
fn test_client(
    f: &Fixture,
    name: &str,
) -> (
    ac3mpc::ipc::IpcNode,
    ac3mpc::ipc::Publisher<ac3mpc::ipc::EpisodeControl>,
) {
    let node = test_node(f, name);
    let control = node.publisher(ac3mpc::ipc::WaitMode::Events).unwrap();
    (node, control)
}

/// A node of the fixture's domain for the test itself (named `name`).
fn test_node(f: &Fixture, name: &str) -> ac3mpc::ipc::IpcNode {
    use ac3mpc::ipc::{InstanceName, IpcNode, IpcSettings};
    ac3mpc::ipc::init_iceoryx2_logging();
    let settings = IpcSettings::new(InstanceName::new(&f.instance).unwrap(), name)
        .with_resource_prefix(&f.prefix)
        .unwrap();
    IpcNode::open(&settings).unwrap()
}

/// An AC³MPC episode-control message of [`SCENARIO`], seed 1.
fn control_message(
    seq: u64,
    episode_id: u64,
    command: ac3mpc::ipc::EpisodeCommand,
) -> ac3mpc::ipc::EpisodeControl {
    ac3mpc::ipc::EpisodeControl::new(
        seq,
        episode_id,
        command,
        ControllerKind::Ac3Mpc,
        1,
        SCENARIO,
    )
    .unwrap()
}

/// Probes with Stops of episode 0 (`seq` counts the control messages sent) until `receivers`
/// services take them and `ready()` holds, within `deadline`.
fn probe_until_subscribed(
    control: &ac3mpc::ipc::Publisher<ac3mpc::ipc::EpisodeControl>,
    seq: &mut u64,
    receivers: usize,
    deadline: Instant,
    ready: impl Fn() -> bool,
) {
    loop {
        *seq += 1;
        let probe = &mut control_message(*seq, 0, ac3mpc::ipc::EpisodeCommand::Stop);
        if control.send(probe).unwrap() >= receivers && ready() {
            return;
        }
        assert!(Instant::now() < deadline, "the services did not subscribe");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Episode ids only grow on long-lived services. After the plant restarted (it retains no
/// summary then), `ac3 run --attach` numbers after the MPC's and the agent's retained reports:
/// before they were retained it numbered from 1 again and stalled on the lockstep timeout. A
/// client that numbers from 1 anyway is refused by both (their logs say why) and its episode
/// ends at once in a safe stop, instead of the earlier episodes' last samples passing for its
/// own; the services serve the next client.
#[test]
fn episode_ids_only_grow_on_long_lived_services() {
    use ac3mpc::ipc::{EpisodeCommand, PlantState, Subscriber, WaitMode, WaitSettings};
    use std::io::Read;
    let f = Fixture::new("ids");
    short_lockstep_timeout(&f);
    let checkpoint = shipped_checkpoint(ControllerKind::Ac3Mpc);
    let logged = |mut command: Command| {
        command
            .arg("--config")
            .arg(f.config())
            .args(["--instance", &f.instance, "--iox-prefix", &f.prefix])
            .args(["--mode", "lockstep"])
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let mut agent_command = Command::new(AGENT);
    agent_command.arg("--checkpoint").arg(&checkpoint);
    let mut services = vec![
        spawn_service(&f, PLANT, "lockstep"),
        logged(Command::new(MPC)),
        logged(agent_command),
    ];
    let (hash, steps) = in_process_hash(&f.setup(), ControllerKind::Ac3Mpc, Some(&checkpoint));
    let limit = Duration::from_secs(60);
    let attach = |episodes: &str| {
        let out = run_within(
            &f,
            &["--attach", "--mode", "lockstep", "--episodes", episodes],
            limit,
        );
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let runs: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        for v in &runs {
            assert_clean_run(v);
            assert_eq!(v["sequence_errors"], 0, "{v}");
            assert_eq!(hash_of(v), hash, "{v} vs in-process {hash:016x}");
            assert_eq!(v["steps"].as_u64().unwrap(), steps, "{v}");
        }
        runs.iter()
            .map(|v| v["episode_id"].as_u64().unwrap())
            .collect::<Vec<_>>()
    };
    assert_eq!(attach("2"), [1, 2]);
    sigterm(&services[0]);
    assert!(wait_exit(&mut services[0], Duration::from_secs(5)).success());
    services[0] = spawn_service(&f, PLANT, "lockstep");
    assert_eq!(attach("1"), [3], "numbered after the services' reports");

    // A client of its own that numbers from 1 again.
    let (node, control) = test_client(&f, "ac3-ids-test");
    let states: Subscriber<PlantState> = node
        .subscriber(WaitSettings::new(WaitMode::Events))
        .unwrap();
    let deadline = Instant::now() + limit;
    // Until all three services have subscribed (a probe of episode 0 reaches each).
    let mut seq = 0;
    probe_until_subscribed(&control, &mut seq, 3, deadline, || true);
    for command in [EpisodeCommand::Reset, EpisodeCommand::Start] {
        seq += 1;
        control.send(&mut control_message(seq, 1, command)).unwrap();
    }
    // The MPC answers the refused episode's states with safe stops: the plant, at rest,
    // ends it at once.
    let last = loop {
        assert!(
            Instant::now() < deadline,
            "the repeated episode did not end"
        );
        if let Some(s) = states.wait_for(Duration::from_millis(20)).unwrap()
            && s.episode_id == 1
            && s.flags & PlantState::FLAG_TERMINAL != 0
        {
            break s;
        }
    };
    assert_ne!(last.flags & PlantState::FLAG_SAFE_STOP, 0, "{last:?}");
    assert!(last.seq < 5, "{last:?}");
    drop((control, states, node));
    // The services stay up, and the next client numbers after the newest episode.
    assert_eq!(attach("1"), [4]);
    for service in &mut services {
        assert!(service.try_wait().unwrap().is_none(), "a service exited");
    }
    stop_all(&mut services);
    for (service, name) in services[1..].iter_mut().zip(["ac3-mpc", "ac3-agent"]) {
        let mut err = String::new();
        service
            .stderr
            .take()
            .unwrap()
            .read_to_string(&mut err)
            .unwrap();
        let refusal = format!(
            "{name}: episode 1 refused (T3_V ac3mpc): episode id 1 does not follow episode 3, \
             which this process began before"
        );
        assert!(err.contains(&refusal), "{err}");
        assert_eq!(err.matches("refused").count(), 1, "{err}");
    }
    f.assert_clean();
}

/// Across a bridge an episode's first state can come before its Reset (they travel on
/// different Zenoh keys). The MPC and the agent hold that state until the Reset arrives and
/// then answer it as usual; they used to drop it, and the plant waited for a command until
/// its controller-loss hold. Here the test is the plant and the launcher, and publishes
/// state 0 of episode 1 a while before the Reset.
#[test]
fn an_episodes_first_state_that_overtakes_its_reset_is_answered() {
    use ac3mpc::ipc::{
        AgentAction, Command as CommandMsg, EpisodeCommand, PlantState, Subscriber, WaitMode,
        WaitSettings,
    };
    let f = Fixture::new("overtake");
    let checkpoint = shipped_checkpoint(ControllerKind::Ac3Mpc);
    let mut services = vec![
        spawn_service(&f, MPC, "lockstep"),
        spawn_agent(&f, &checkpoint),
    ];
    let (node, control) = test_client(&f, "ac3-overtake");
    let states = node.publisher::<PlantState>(WaitMode::Events).unwrap();
    let wait = WaitSettings::new(WaitMode::Events);
    let commands: Subscriber<CommandMsg> = node.subscriber(wait).unwrap();
    let actions: Subscriber<AgentAction> = node.subscriber(wait).unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    // Until both services have subscribed to control (a probe of episode 0 reaches each)
    // and to the states (each creates its state subscriber last).
    let mut seq = 0;
    probe_until_subscribed(&control, &mut seq, 2, deadline, || {
        states.update_connections().unwrap();
        states.subscriber_count() >= 2
    });
    // State 0 of episode 1, as the plant publishes it.
    let setup = f.setup();
    let episode = setup
        .episode(setup.scenarios.get(SCENARIO).unwrap())
        .unwrap();
    let mut state = ac3mpc::runtime::wire::state_message(&episode, 0, 1, PlantState::FLAG_RESET);
    assert_eq!(states.send(&mut state).unwrap(), 2);
    // Both services have received the state and looked for a Reset before it comes.
    std::thread::sleep(Duration::from_millis(300));
    assert!(
        commands.try_receive().unwrap().is_none(),
        "answered before its Reset"
    );
    for command in [EpisodeCommand::Reset, EpisodeCommand::Start] {
        seq += 1;
        control.send(&mut control_message(seq, 1, command)).unwrap();
    }
    let answer = |what: &str| {
        assert!(
            Instant::now() < deadline,
            "state 0 was not answered: no {what}"
        );
    };
    let action = loop {
        answer("action");
        if let Some(a) = actions.wait_for(Duration::from_millis(20)).unwrap() {
            break a;
        }
    };
    assert_eq!((action.episode_id, action.seq), (1, 0), "{action:?}");
    assert_ne!(action.flags & AgentAction::FLAG_VALID, 0, "{action:?}");
    let command = loop {
        answer("command");
        if let Some(c) = commands.wait_for(Duration::from_millis(20)).unwrap() {
            break c;
        }
    };
    assert_eq!((command.episode_id, command.seq), (1, 0), "{command:?}");
    let fallback = CommandMsg::FLAG_SAFE_STOP
        | CommandMsg::FLAG_AGENT_FALLBACK
        | CommandMsg::FLAG_MPC_FALLBACK;
    assert_eq!(command.flags & fallback, 0, "{command:?}");
    assert_eq!(command.a_rl_cmd, action.a_rl_cmd, "{command:?} {action:?}");
    seq += 1;
    control
        .send(&mut control_message(seq, 1, EpisodeCommand::Stop))
        .unwrap();
    drop((control, states, commands, actions, node));
    for service in &mut services {
        assert!(service.try_wait().unwrap().is_none(), "a service exited");
    }
    stop_all(&mut services);
    f.assert_clean();
}

/// `--attach` names the instance and its mode, takes no policy of its own and says which
/// service is missing when nothing runs.
#[test]
fn attach_without_its_arguments_or_services_says_what_is_missing() {
    let f = Fixture::new("attach-bad");
    let ac3 = |args: &[&str]| {
        let out = Command::new(AC3)
            .arg("--config")
            .arg(f.config())
            .arg("run")
            .args(["--iox-prefix", &f.prefix])
            .args(args)
            .output()
            .unwrap();
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let (code, err) = ac3(&["--attach", "--mode", "lockstep"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("--attach needs --instance NAME"), "{err}");
    let (code, err) = ac3(&["--attach", "--instance", &f.instance]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("--attach needs --mode"), "{err}");
    let (code, err) = ac3(&[
        "--attach",
        "--instance",
        &f.instance,
        "--mode",
        "lockstep",
        "--checkpoint",
        "x.safetensors",
    ]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("'--attach' cannot be used with '--checkpoint"),
        "{err}"
    );
    let services = f.config().join("services.toml");
    let text = std::fs::read_to_string(&services).unwrap();
    let short = text.replace("startup_timeout_s = 20.0", "startup_timeout_s = 0.5");
    assert_ne!(short, text, "services.toml has no startup_timeout_s = 20.0");
    std::fs::write(&services, short).unwrap();
    let (code, err) = ac3(&["--attach", "--instance", &f.instance, "--mode", "lockstep"]);
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains(&format!("no ac3-plant runs on instance {}", f.instance)),
        "{err}"
    );
    f.assert_clean();
}

#[test]
fn bad_services_config_exits_2_naming_the_field() {
    let f = Fixture::new("badcfg");
    let services = f.config().join("services.toml");
    let text = std::fs::read_to_string(&services).unwrap();
    std::fs::write(&services, text.replace("mpc_us = 40000 ", "mpc_us = 0 ")).unwrap();
    let out = f.run(&f.instance, &["--controller", "mpc"]);
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("services.toml") && stderr.contains("budgets.mpc_us"),
        "{stderr}"
    );
    let out = Command::new(PLANT)
        .arg("--config")
        .arg(f.config())
        .args(["--instance", &f.instance, "--iox-prefix", &f.prefix])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.starts_with("ac3-plant: error: ") && stderr.contains("budgets.mpc_us"),
        "{stderr}"
    );
    f.assert_clean();
}

#[test]
fn missing_checkpoint_and_bad_names_exit_2() {
    let f = Fixture::new("bad");
    let out = f.run(
        &f.instance,
        &[
            "--controller",
            "ac3mpc",
            "--checkpoint",
            "/nonexistent.safetensors",
        ],
    );
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("checkpoint not found"), "{stderr}");
    // A policy trained for another controller's observation layout is refused up front.
    let ac3 = f.checkpoint(ControllerKind::Ac3Mpc);
    let out = f.run(
        &f.instance,
        &[
            "--controller",
            "ac2mpc",
            "--checkpoint",
            ac3.to_str().unwrap(),
        ],
    );
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("observation layout mismatch"), "{stderr}");
    let out = Command::new(AC3)
        .arg("--config")
        .arg(f.config())
        .args(["run", "--scenario", "nope", "--controller", "mpc"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown scenario `nope`"));
    let out = Command::new(AGENT)
        .args(["--config"])
        .arg(f.config())
        .args([
            "--instance",
            &f.instance,
            "--iox-prefix",
            &f.prefix,
            "--train-out",
            "/nonexistent",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--train"));
    f.assert_clean();
}
