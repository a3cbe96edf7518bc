//! `ac3-bridge` between two iceoryx2 domains standing in for two hosts: the plant and `ac3 run`
//! in domain A, `ac3-mpc` and `ac3-agent` in domain B, one bridge per domain, connected over
//! Zenoh on 127.0.0.1 with explicit endpoints (no scouting). Lockstep trajectories through the
//! bridges equal the in-process ones; a bridge killed with SIGKILL mid-episode is a silent peer
//! (the plant's controller-loss fallback fires and is counted) and its restart resumes the
//! episode; malformed network samples are dropped and counted; over the shipped mutual-TLS
//! configs the trajectories are the same and a peer without the site CA's certificate is
//! refused; nothing is left in /dev/shm.
//!
//! Needs the `bridge` feature: `cargo test --release --features bridge --test bridge`.

mod common;

use std::io::{BufRead, BufReader};
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock, RwLockReadGuard, RwLockWriteGuard};
use std::time::{Duration, Instant};

use ac3mpc::control::ControllerKind;
use ac3mpc::episode::{Setup, closed_loop};
use ac3mpc::ipc::{
    AgentAction, Command as CommandMsg, EpisodeControl, InstanceName, IpcNode, IpcSettings,
    MpcPlan, PlantState, Subscriber, WaitMode, WaitSettings,
};
use ac3mpc::rl::checkpoint::Checkpoint;

const AC3: &str = env!("CARGO_BIN_EXE_ac3");
const PLANT: &str = env!("CARGO_BIN_EXE_ac3-plant");
const MPC: &str = env!("CARGO_BIN_EXE_ac3-mpc");
const AGENT: &str = env!("CARGO_BIN_EXE_ac3-agent");
const BRIDGE: &str = env!("CARGO_BIN_EXE_ac3-bridge");
const SCENARIO: &str = "T3_V";
const TEST_LIMIT: Duration = Duration::from_secs(60);

/// The 10 Hz run measures deadlines: it runs alone; the other tests of this file run side by
/// side (`cargo test` runs tests in parallel threads).
static MACHINE: RwLock<()> = RwLock::new(());

fn alone() -> RwLockWriteGuard<'static, ()> {
    MACHINE.write().unwrap_or_else(|e| e.into_inner())
}

fn shared() -> RwLockReadGuard<'static, ()> {
    MACHINE.read().unwrap_or_else(|e| e.into_inner())
}

/// A port nobody listens on now (the OS's pick, released at once).
fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// One private config directory, one instance, two domains and two Zenoh ports.
struct TwoHosts {
    dir: tempfile::TempDir,
    instance: String,
    prefix_a: String,
    prefix_b: String,
    /// Where bridge A listens.
    port_a: u16,
}

/// The shipped Zenoh configs of the plant's and the controllers' bridge.
const PLAIN: [&str; 2] = ["zenoh-plant.json5", "zenoh-controllers.json5"];
/// Their mutual-TLS versions.
const TLS: [&str; 2] = ["zenoh-plant-tls.json5", "zenoh-controllers-tls.json5"];
/// Where the TLS configs read their certificates (replaced by the test's own directory).
const SHIPPED_TLS_DIR: &str = "/etc/ac3mpc/tls/";

impl TwoHosts {
    /// Shipped configs with T3_V's course set to `course_m` (time limit 1 s per m), realtime at
    /// 20 Hz, and the shipped bridge and plain Zenoh configs with free ports in place of
    /// 7447/7448.
    fn new(tag: &str, course_m: f64) -> Self {
        Self::with_zenoh(tag, course_m, PLAIN)
    }

    /// [`TwoHosts::new`] with the Zenoh configs `zenoh` (plant's, controllers'), their
    /// certificate directory moved into the test's own.
    fn with_zenoh(tag: &str, course_m: f64, zenoh: [&str; 2]) -> Self {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let pid = std::process::id();
        let dir = common::shipped_config_copy();
        common::t3v_course(dir.path(), course_m);
        common::realtime_at_20_hz(dir.path());
        let (port_a, port_b) = (free_port(), free_port());
        let patch = |from: &str, to: &str, edit: &dyn Fn(String) -> String| {
            let text = std::fs::read_to_string(dir.path().join(from)).unwrap();
            std::fs::write(dir.path().join(to), edit(text)).unwrap();
        };
        let tls_dir = format!("{}/tls/", dir.path().display());
        let ports = |text: String| {
            assert!(text.contains("127.0.0.1:7447") && text.contains("127.0.0.1:7448"));
            text.replace("127.0.0.1:7447", &format!("127.0.0.1:{port_a}"))
                .replace("127.0.0.1:7448", &format!("127.0.0.1:{port_b}"))
                .replace(SHIPPED_TLS_DIR, &tls_dir)
        };
        patch(zenoh[0], "zenoh-a.json5", &ports);
        patch(zenoh[1], "zenoh-b.json5", &ports);
        patch("bridge.toml", "bridge-a.toml", &|t| {
            t.replace("\"zenoh-plant.json5\"", "\"zenoh-a.json5\"")
        });
        patch("bridge-controllers.toml", "bridge-b.toml", &|t| {
            t.replace("\"zenoh-controllers.json5\"", "\"zenoh-b.json5\"")
        });
        Self {
            dir,
            instance: format!("{tag}-{pid}-{n}"),
            prefix_a: format!("ac3ba{pid}x{n}_"),
            prefix_b: format!("ac3bb{pid}x{n}_"),
            port_a,
        }
    }

    /// Certificates made by the shipped `configs/tls/make-certs.sh`: in `tls/`, the site CA
    /// and `plant`, `controllers` and `observer` signed by it; in `tls-rogue/`, another CA and
    /// `rogue` signed by that one. All for 127.0.0.1.
    fn make_certificates(&self) {
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/tls/make-certs.sh");
        let san = "=IP:127.0.0.1";
        for (sub, names) in [
            ("tls", &["plant", "controllers", "observer"][..]),
            ("tls-rogue", &["rogue"][..]),
        ] {
            let out = Command::new("sh")
                .arg(&script)
                .arg(self.config().join(sub))
                .args(names.iter().map(|n| format!("{n}{san}")))
                .output()
                .unwrap();
            assert!(out.status.success(), "make-certs.sh: {out:?}");
        }
    }

    /// A Zenoh session of domain A's config that only connects (to bridge B), presenting
    /// `name`'s certificate from `sub`, and trusting `sub`'s CA.
    fn tls_observer(&self, sub: &str, name: &str) -> zenoh::Session {
        use zenoh::Wait;
        let text = std::fs::read_to_string(self.config().join("zenoh-a.json5")).unwrap();
        let own = format!("{}/tls/", self.config().display());
        let listen = format!("\"tls/127.0.0.1:{}\"", self.port_a);
        assert!(text.contains(&listen) && text.contains(&own));
        let text = text
            .replace(&listen, "")
            .replace(&format!("{own}plant."), &format!("{own}{name}."))
            .replace(&own, &format!("{}/{sub}/", self.config().display()));
        let path = self.config().join(format!("zenoh-{name}.json5"));
        std::fs::write(&path, text).unwrap();
        zenoh::open(zenoh::Config::from_file(&path).unwrap())
            .wait()
            .unwrap()
    }

    fn config(&self) -> &Path {
        self.dir.path()
    }

    /// The shipped `services.toml` again: realtime at the control rate (10 Hz) with the
    /// shipped budgets, instead of the 20 Hz of [`TwoHosts::new`].
    fn at_control_rate(&self) {
        let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/services.toml");
        std::fs::copy(shipped, self.config().join("services.toml")).unwrap();
    }

    fn setup(&self) -> Setup {
        Setup::load(self.config()).unwrap()
    }

    fn node(&self, prefix: &str) -> IpcNode {
        ac3mpc::ipc::init_iceoryx2_logging();
        let settings = IpcSettings::new(InstanceName::new(&self.instance).unwrap(), "ac3-test")
            .with_resource_prefix(prefix)
            .unwrap();
        IpcNode::open(&settings).unwrap()
    }

    /// A controller service in domain B.
    fn spawn_controller(&self, bin: &str, mode: &str, extra: &[&str]) -> Child {
        Command::new(bin)
            .arg("--config")
            .arg(self.config())
            .args(["--instance", &self.instance, "--iox-prefix", &self.prefix_b])
            .args(["--mode", mode])
            .args(extra)
            .env("RAYON_NUM_THREADS", "1")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap()
    }

    /// The bridge of domain A (`a`) or B, its stderr collected line by line.
    fn spawn_bridge(&self, a: bool) -> Bridge {
        let (prefix, settings) = if a {
            (&self.prefix_a, "bridge-a.toml")
        } else {
            (&self.prefix_b, "bridge-b.toml")
        };
        let mut child = Command::new(BRIDGE)
            .arg("--config")
            .arg(self.config())
            .args(["--instance", &self.instance, "--iox-prefix", prefix])
            .arg("--settings")
            .arg(self.config().join(settings))
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let lines = Arc::new(Mutex::new(Vec::new()));
        let sink = lines.clone();
        let stderr = child.stderr.take().unwrap();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                eprintln!("[bridge] {line}");
                sink.lock().unwrap().push(line);
            }
        });
        Bridge { child, lines }
    }

    /// `ac3 run` in domain A with the MPC and the agent remote, stdout and stderr captured.
    fn spawn_run(&self, extra: &[&str]) -> Child {
        Command::new(AC3)
            .arg("--config")
            .arg(self.config())
            .args([
                "run",
                "--scenario",
                SCENARIO,
                "--json",
                "--remote",
                "mpc,agent",
            ])
            .args(["--instance", &self.instance, "--iox-prefix", &self.prefix_a])
            .args(extra)
            .env("RAYON_NUM_THREADS", "1")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    }

    fn run_json(&self, extra: &[&str]) -> serde_json::Value {
        let mut run = self.spawn_run(extra);
        common::summary_json(&mut run, TEST_LIMIT).0
    }

    /// Waits until the MPC and the agent of domain B have subscribed to what they read.
    fn wait_for_controllers(&self, mpc: &Child, agent: Option<&Child>) {
        let node = self.node(&self.prefix_b);
        let mode = WaitMode::Events;
        let episode = node.monitor::<EpisodeControl>(mode).unwrap();
        let states = node.monitor::<PlantState>(mode).unwrap();
        let actions = node.monitor::<AgentAction>(mode).unwrap();
        let plans = node.monitor::<MpcPlan>(mode).unwrap();
        let commands = node.monitor::<CommandMsg>(mode).unwrap();
        let deadline = Instant::now() + TEST_LIMIT;
        loop {
            let mpc_up = episode.has_subscriber_of(mpc.id())
                && states.has_subscriber_of(mpc.id())
                && actions.has_subscriber_of(mpc.id());
            let agent_up = agent.is_none_or(|a| {
                episode.has_subscriber_of(a.id())
                    && states.has_subscriber_of(a.id())
                    && plans.has_subscriber_of(a.id())
                    && commands.has_subscriber_of(a.id())
            });
            if mpc_up && agent_up {
                return;
            }
            assert!(
                Instant::now() < deadline,
                "the controllers did not subscribe"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn assert_clean(&self) {
        common::assert_domain_clean(&self.prefix_a);
        common::assert_domain_clean(&self.prefix_b);
    }
}

/// A running bridge and what it printed.
struct Bridge {
    child: Child,
    lines: Arc<Mutex<Vec<String>>>,
}

impl Bridge {
    /// Waits for its "ready" line (every topic's ports open, every export matched).
    fn wait_ready(&self) {
        let deadline = Instant::now() + TEST_LIMIT;
        while !self.printed("ac3-bridge: ready:") {
            assert!(
                Instant::now() < deadline,
                "bridge not ready: {:?}",
                self.lines
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn printed(&self, text: &str) -> bool {
        self.lines.lock().unwrap().iter().any(|l| l.contains(text))
    }

    fn kill9(&mut self) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }

    /// SIGTERM, then the counter line of `topic` (as printed at exit).
    fn stop(mut self, topic: &str) -> String {
        terminate(&mut self.child);
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            if let Some(line) = self
                .lines
                .lock()
                .unwrap()
                .iter()
                .find(|l| l.starts_with(&format!("ac3-bridge: {topic} ")))
            {
                return line.clone();
            }
            assert!(Instant::now() < deadline, "no counters: {:?}", self.lines);
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Bridge {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// SIGTERM to a child this test started, and waits for it (exit 0 expected).
fn terminate(child: &mut Child) -> ExitStatus {
    // SAFETY: kill(2) on a child of this test that has not been waited for.
    unsafe {
        libc::kill(child.id() as i32, libc::SIGTERM);
    }
    let status = child.wait().unwrap();
    assert!(status.success(), "{status:?}");
    status
}

fn shipped_checkpoint(kind: ControllerKind) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("checkpoints")
        .join(kind.name())
        .join("final.safetensors")
}

/// The in-process lockstep loop on the same config and scenario: (trajectory hash, steps).
fn in_process_hash(setup: &Setup, kind: ControllerKind) -> (u64, u64) {
    let scenario = setup.scenarios.get(SCENARIO).unwrap();
    let policy = kind.uses_agent().then(|| {
        Checkpoint::load(&shipped_checkpoint(kind))
            .unwrap()
            .policy()
            .unwrap()
    });
    let result = closed_loop::run_episode(setup, kind, scenario, policy).unwrap();
    (result.hash.value(), result.steps)
}

fn hash_of(v: &serde_json::Value) -> u64 {
    u64::from_str_radix(v["trajectory_hash"].as_str().unwrap(), 16).unwrap()
}

/// `ac3 run` of `kind` across the bridges (`extra`: its `--controller` and `--checkpoint`),
/// checked against the in-process loop: the same trajectory hash and steps. `over` names the
/// transport in the failure message. Returns the run's summary and its steps.
fn bridged_run_equals_in_process(
    f: &TwoHosts,
    setup: &Setup,
    kind: ControllerKind,
    extra: &[&str],
    over: &str,
) -> (serde_json::Value, u64) {
    let v = f.run_json(extra);
    let (hash, steps) = in_process_hash(setup, kind);
    assert_eq!(
        hash_of(&v),
        hash,
        "{kind}: {over} {v} vs in-process {hash:016x}"
    );
    assert_eq!(v["steps"].as_u64().unwrap(), steps, "{kind}");
    (v, steps)
}

/// The counters of a bridge's exit line: (forwarded, dropped, length, layout, invalid).
fn counters(line: &str) -> [u64; 5] {
    let words: Vec<&str> = line
        .split(|c: char| c.is_whitespace() || c == ',' || c == '(' || c == ')')
        .filter(|w| !w.is_empty())
        .collect();
    let after = |key: &str| -> u64 {
        let i = words.iter().position(|w| *w == key).unwrap();
        words[i + 1].parse().unwrap()
    };
    [
        after("forwarded"),
        after("dropped"),
        after("length"),
        after("layout"),
        after("invalid"),
    ]
}

#[test]
fn lockstep_through_two_bridges_equals_the_in_process_loop_for_every_controller() {
    let _machine = shared();
    let f = TwoHosts::new("ls", 20.0);
    let setup = f.setup();
    let mut mpc = f.spawn_controller(MPC, "lockstep", &[]);
    let bridge_b = f.spawn_bridge(false);
    let bridge_a = f.spawn_bridge(true);
    bridge_b.wait_ready();
    bridge_a.wait_ready();
    let mut last_commands = 0;
    for kind in [
        ControllerKind::Mpc,
        ControllerKind::Ac3Mpc,
        ControllerKind::Ac2Mpc,
        ControllerKind::Ac,
    ] {
        // The agent holds one policy: one agent process per learnt controller.
        let ckpt = shipped_checkpoint(kind);
        let mut agent = kind.uses_agent().then(|| {
            f.spawn_controller(AGENT, "lockstep", &["--checkpoint", ckpt.to_str().unwrap()])
        });
        f.wait_for_controllers(&mpc, agent.as_ref());
        let mut extra = vec!["--controller", kind.name()];
        if kind.uses_agent() {
            extra.extend(["--checkpoint", ckpt.to_str().unwrap()]);
        }
        // Each run is a new launcher: a new episode-control publisher over there, which the
        // importing bridge must pass on as a new publisher here (its sequence starts again).
        let (v, steps) = bridged_run_equals_in_process(&f, &setup, kind, &extra, "bridged");
        for counted in ["agent", "mpc", "safe_stop"] {
            assert_eq!(v["fallbacks"][counted], 0, "{kind}: {v}");
        }
        assert_eq!(v["rejected_messages"], 0, "{kind}: {v}");
        assert_eq!(v["sequence_errors"], 0, "{kind}: {v}");
        assert!(steps > 10);
        last_commands += steps;
        if let Some(agent) = agent.as_mut() {
            terminate(agent);
        }
    }
    // The last launcher has left: the controllers' domain keeps none of its episode control
    // (a service that starts now must not replay that run's Reset and Start).
    let node = f.node(&f.prefix_b);
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let late: Subscriber<EpisodeControl> = node
            .subscriber(WaitSettings::new(WaitMode::Events))
            .unwrap();
        let replayed = late.wait_for(Duration::from_millis(200)).unwrap();
        if replayed.is_none() {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the last run's episode control is still replayed: {replayed:?}"
        );
    }
    drop(node);
    // Every command crossed the bridge once (one per step, the terminal state has none).
    let line = bridge_a.stop("command");
    let [forwarded, dropped, ..] = counters(&line);
    assert!(forwarded >= last_commands - 4, "{line}");
    assert_eq!(dropped, 0, "{line}");
    let line = bridge_b.stop("plant_state");
    assert_eq!(counters(&line)[1], 0, "{line}");
    terminate(&mut mpc);
    f.assert_clean();
}

/// With the MPC and the agent on another host, the launcher here sees the bridge's ports, not
/// the services: only their announcements, handed on by the bridges, show that they run. A
/// missing remote service is named at start-up (it used to be taken for running, and the
/// episode waited for a command that never came), and the agent is needed only by a
/// controller that uses it.
#[test]
fn a_remote_controller_that_does_not_run_is_named_at_start_up() {
    let _machine = shared();
    let f = TwoHosts::new("absent", 20.0);
    let services_toml = f.config().join("services.toml");
    let text = std::fs::read_to_string(&services_toml).unwrap();
    let short = text.replace("startup_timeout_s = 20.0 ", "startup_timeout_s = 3.0 ");
    assert_ne!(short, text, "services.toml has no startup_timeout_s = 20.0");
    std::fs::write(&services_toml, short).unwrap();
    let bridge_b = f.spawn_bridge(false);
    let bridge_a = f.spawn_bridge(true);
    bridge_b.wait_ready();
    bridge_a.wait_ready();
    let refused = |extra: &[&str], service: &str| {
        let started = Instant::now();
        let out = f.spawn_run(extra).wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{err}");
        let named = format!(
            "the remote {service} of instance {} (start it and ac3-bridge on the \
             controllers' host first) has not reported",
            f.instance
        );
        assert!(err.contains(&named), "{err}");
        assert!(started.elapsed() < TEST_LIMIT, "{err}");
    };
    refused(&["--controller", "mpc"], "ac3-mpc");
    let mut mpc = f.spawn_controller(MPC, "lockstep", &[]);
    refused(&["--controller", "ac3mpc"], "ac3-agent");
    // The MPC alone is enough for a controller without an agent.
    let v = f.run_json(&["--controller", "mpc"]);
    assert_eq!(v["status"], "completed", "{v}");
    assert_eq!(v["fallbacks"]["safe_stop"], 0, "{v}");
    terminate(&mut mpc);
    bridge_a.stop("command");
    bridge_b.stop("plant_state");
    f.assert_clean();
}

/// The plant as a unit of the vehicle's host (started by hand in domain A), the MPC and the
/// agent as units of the controllers' host (domain B): `ac3 run --attach --remote mpc,agent`
/// drives them through the bridges, client after client, each run equal to the in-process
/// loop and numbered after the services' last episode (the remote MPC and agent refuse a
/// repeated id; their reports come back through the bridges).
#[test]
fn attached_to_a_plant_and_remote_controllers_equals_the_in_process_loop() {
    let _machine = shared();
    let f = TwoHosts::new("attach", 20.0);
    let setup = f.setup();
    let kind = ControllerKind::Ac3Mpc;
    let ckpt = shipped_checkpoint(kind);
    let mut mpc = f.spawn_controller(MPC, "lockstep", &[]);
    let mut agent =
        f.spawn_controller(AGENT, "lockstep", &["--checkpoint", ckpt.to_str().unwrap()]);
    f.wait_for_controllers(&mpc, Some(&agent));
    let bridge_b = f.spawn_bridge(false);
    let bridge_a = f.spawn_bridge(true);
    bridge_b.wait_ready();
    bridge_a.wait_ready();
    let mut plant = Command::new(PLANT)
        .arg("--config")
        .arg(f.config())
        .args(["--instance", &f.instance, "--iox-prefix", &f.prefix_a])
        .args(["--mode", "lockstep"])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let (hash, steps) = in_process_hash(&setup, kind);
    for (client, episodes) in [(1, "2"), (2, "1")] {
        let mut run = Command::new(AC3)
            .arg("--config")
            .arg(f.config())
            .args(["run", "--scenario", SCENARIO, "--json", "--attach"])
            .args(["--remote", "mpc,agent", "--mode", "lockstep"])
            .args(["--episodes", episodes])
            .args(["--instance", &f.instance, "--iox-prefix", &f.prefix_a])
            .env("RAYON_NUM_THREADS", "1")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let deadline = Instant::now() + TEST_LIMIT;
        while run.try_wait().unwrap().is_none() {
            assert!(Instant::now() < deadline, "client {client} hung");
            std::thread::sleep(Duration::from_millis(20));
        }
        let out = run.wait_with_output().unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "client {client}: {stdout} {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let ids: Vec<u64> = stdout
            .lines()
            .map(|line| {
                let v: serde_json::Value = serde_json::from_str(line).unwrap();
                assert_eq!(hash_of(&v), hash, "client {client}: {v} vs {hash:016x}");
                assert_eq!(v["steps"].as_u64().unwrap(), steps, "client {client}: {v}");
                assert_eq!(v["sequence_errors"], 0, "client {client}: {v}");
                assert_eq!(v["deadline_misses"], 0, "client {client}: {v}");
                v["episode_id"].as_u64().unwrap()
            })
            .collect();
        let expected: &[u64] = if client == 1 { &[1, 2] } else { &[3] };
        assert_eq!(ids, expected, "client {client}");
    }
    assert!(
        plant.try_wait().unwrap().is_none(),
        "a client stopped the plant"
    );
    terminate(&mut plant);
    let line = bridge_a.stop("command");
    assert_eq!(counters(&line)[1], 0, "{line}");
    let line = bridge_b.stop("plant_state");
    assert_eq!(counters(&line)[1], 0, "{line}");
    terminate(&mut agent);
    terminate(&mut mpc);
    f.assert_clean();
}

#[test]
fn realtime_at_10_hz_for_60_s_through_two_bridges_misses_no_deadline_and_reports_every_stage() {
    let _machine = alone();
    // T3_V with a 330 m course: about 630 steps, 63 s at the control rate of 10 Hz, AC³MPC so
    // that every stage (agent and MPC) runs across the bridges.
    let f = TwoHosts::new("rt10", 330.0);
    f.at_control_rate();
    let kind = ControllerKind::Ac3Mpc;
    let ckpt = shipped_checkpoint(kind);
    let ckpt = ckpt.to_str().unwrap();
    let mut mpc = f.spawn_controller(MPC, "realtime", &[]);
    let mut agent = f.spawn_controller(AGENT, "realtime", &["--checkpoint", ckpt]);
    f.wait_for_controllers(&mpc, Some(&agent));
    let bridge_b = f.spawn_bridge(false);
    let bridge_a = f.spawn_bridge(true);
    bridge_b.wait_ready();
    bridge_a.wait_ready();
    let mut run = f.spawn_run(&[
        "--controller",
        kind.name(),
        "--checkpoint",
        ckpt,
        "--mode",
        "realtime",
    ]);
    // The episode lasts about 63 s; the rest is start-up on a loaded machine.
    let (v, out) = common::summary_json(&mut run, Duration::from_secs(240));
    assert_eq!(v["status"], "completed", "{out}");
    assert_eq!(v["mode"], "realtime", "{v}");
    let steps = v["steps"].as_u64().unwrap();
    assert!(steps >= 600, "{steps} steps: not 60 s at 10 Hz: {v}");
    assert_eq!(v["deadline_misses"], 0, "{v}");
    for counted in ["agent", "mpc", "safe_stop"] {
        assert_eq!(v["fallbacks"][counted], 0, "{counted}: {v}");
    }
    assert_eq!(v["rejected_messages"], 0, "{v}");
    assert_eq!(v["sequence_errors"], 0, "{v}");
    // Every stage, with a figure for (nearly) every step: the remote services' own stages
    // (agent_compute, mpc_solve, agent_to_mpc) reach the plant's report across the bridges.
    for stage in common::STAGE_NAMES {
        let s = &v["stages"][stage];
        let count = s["count"].as_u64().unwrap_or(0);
        assert!(count + 2 >= steps, "{stage}: {count} of {steps} steps: {v}");
        assert!(s["p50_us"].as_f64().unwrap() > 0.0, "{stage}: {v}");
    }
    // Every command crossed once, nothing was dropped on the way.
    let line = bridge_a.stop("command");
    let [forwarded, dropped, ..] = counters(&line);
    assert!(forwarded + 2 >= steps, "{line}");
    assert_eq!(dropped, 0, "{line}");
    let line = bridge_b.stop("plant_state");
    let [forwarded, dropped, ..] = counters(&line);
    assert!(forwarded >= steps, "{line}");
    assert_eq!(dropped, 0, "{line}");
    terminate(&mut agent);
    terminate(&mut mpc);
    f.assert_clean();
}

/// What the test saw of the plant in domain A.
struct Watcher {
    states: Subscriber<PlantState>,
    /// (episode, seq, flags) of every state received.
    seen: Vec<(u64, u64, u32)>,
}

impl Watcher {
    fn new(node: &IpcNode) -> Self {
        Self {
            states: node
                .subscriber(WaitSettings::new(WaitMode::Events))
                .unwrap(),
            seen: Vec::new(),
        }
    }

    fn poll(&mut self) -> Option<PlantState> {
        let mut latest = None;
        let first = self.states.wait_for(Duration::from_millis(50)).unwrap();
        for s in first
            .into_iter()
            .chain(std::iter::from_fn(|| self.states.try_receive().unwrap()))
        {
            self.seen.push((s.episode_id, s.seq, s.flags));
            latest = Some(s);
        }
        latest
    }

    /// Polls until a state of step `at_least` or later.
    fn until_seq(&mut self, run: &mut Child, at_least: u64) -> PlantState {
        let deadline = Instant::now() + TEST_LIMIT;
        loop {
            if let Some(s) = self.poll()
                && s.seq >= at_least
            {
                return s;
            }
            assert!(
                run.try_wait().unwrap().is_none(),
                "{}",
                common::finish(run, TEST_LIMIT).1
            );
            assert!(Instant::now() < deadline, "no step {at_least} in time");
        }
    }

    /// Polls for `d`.
    fn watch_for(&mut self, d: Duration) {
        let end = Instant::now() + d;
        while Instant::now() < end {
            self.poll();
        }
    }

    /// Polls until `run` exits.
    fn until_exit(&mut self, run: &mut Child) {
        let deadline = Instant::now() + TEST_LIMIT;
        while run.try_wait().unwrap().is_none() {
            self.poll();
            assert!(Instant::now() < deadline, "ac3 run did not finish in time");
        }
    }
}

#[test]
fn a_killed_bridge_is_a_silent_peer_and_its_restart_resumes_the_episode() {
    let _machine = shared();
    // Realtime at 20 Hz: 5 ticks (250 ms) without a command and the plant declares the
    // controller lost; each bridge is restarted 1 s after its death.
    let f = TwoHosts::new("kill", 40.0);
    let mut mpc = f.spawn_controller(MPC, "realtime", &[]);
    f.wait_for_controllers(&mpc, None);
    let mut bridges = [f.spawn_bridge(true), f.spawn_bridge(false)];
    for b in &bridges {
        b.wait_ready();
    }
    let node = f.node(&f.prefix_a);
    for (victim, name) in [(0, "plant's"), (1, "controllers'")] {
        let mut watcher = Watcher::new(&node);
        let mut run = f.spawn_run(&["--controller", "mpc", "--mode", "realtime"]);
        let at_kill = watcher.until_seq(&mut run, 15);
        bridges[victim].kill9();
        watcher.watch_for(Duration::from_secs(1));
        bridges[victim] = f.spawn_bridge(victim == 0);
        watcher.until_exit(&mut run);
        let (v, out) = common::summary_json(&mut run, TEST_LIMIT);
        assert_eq!(v["status"], "completed", "{name} bridge: {out}");
        // The controller loss while the bridge was gone, counted and released.
        assert!(
            v["fallbacks"]["safe_stop"].as_u64().unwrap() >= 1,
            "{name} bridge: {out}"
        );
        assert!(v["deadline_misses"].as_u64().unwrap() >= 5, "{name}: {out}");
        let states: Vec<_> = watcher
            .seen
            .iter()
            .filter(|s| s.0 == at_kill.episode_id)
            .collect();
        let held = PlantState::FLAG_AWAITING_CONTROLLER;
        let first_hold = states
            .iter()
            .position(|s| s.2 & held != 0)
            .unwrap_or_else(|| panic!("{name} bridge: the plant never held: {states:?}"));
        assert!(states[first_hold].1 > at_kill.seq);
        let after = &states[first_hold..];
        assert!(after.iter().any(|s| s.2 & held == 0), "{name}: {states:?}");
        let last = states.last().unwrap();
        assert!(last.2 & PlantState::FLAG_TERMINAL != 0, "{last:?}");
        assert!(last.2 & PlantState::FLAG_SAFE_STOP == 0, "{last:?}");
        bridges[victim].wait_ready();
    }
    drop(node);
    let [a, b] = bridges;
    let line = a.stop("command");
    assert!(counters(&line)[0] > 10, "{line}");
    let line = b.stop("plant_state");
    assert!(counters(&line)[0] > 10, "{line}");
    terminate(&mut mpc);
    f.assert_clean();
}

#[test]
fn malformed_network_samples_are_dropped_counted_and_never_forwarded() {
    let _machine = shared();
    use zenoh::Wait;
    use zenoh::bytes::Encoding;

    let f = TwoHosts::new("bad", 20.0);
    // Only the controllers' bridge: the test's own Zenoh session plays the plant's host.
    let bridge_b = f.spawn_bridge(false);
    let config_a = f.config().join("zenoh-a.json5");
    let session = zenoh::open(zenoh::Config::from_file(&config_a).unwrap())
        .wait()
        .unwrap();
    // The bridge's command export waits for a remote subscriber before it is ready.
    let _commands = session
        .declare_subscriber(format!("ac3/{}/command", f.instance))
        .wait()
        .unwrap();
    bridge_b.wait_ready();
    let node = f.node(&f.prefix_b);
    let states: Subscriber<PlantState> = node
        .subscriber(WaitSettings::new(WaitMode::Events))
        .unwrap();
    let key = format!("ac3/{}/plant_state", f.instance);
    let tag = "ac3mpc/PlantState/v1";
    let publisher = session.declare_publisher(key.clone()).wait().unwrap();
    let mut good = PlantState {
        seq: 0,
        episode_id: 1,
        flags: PlantState::FLAG_RESET,
        ..Default::default()
    };
    good.hop.publish_ns = 42;
    let bytes = ac3mpc::bridge::wire::encode(&good).to_vec();
    let origin = ac3mpc::bridge::wire::encode_origin(7);
    let put = |payload: Vec<u8>, schema: Option<&str>, origin: Option<&[u8]>| {
        let encoding = match schema {
            Some(s) => Encoding::APPLICATION_OCTET_STREAM.with_schema(s.to_string()),
            None => Encoding::APPLICATION_OCTET_STREAM,
        };
        let mut b = publisher.put(payload).encoding(encoding);
        if let Some(o) = origin {
            b = b.attachment(o.to_vec());
        }
        b.wait().unwrap();
    };
    // The subscriber's registration reaches the bridge before the first sample does.
    std::thread::sleep(Duration::from_millis(300));
    let mut oversized = bytes.clone();
    oversized.extend([0u8; 64]);
    put(oversized, Some(tag), Some(&origin));
    put(bytes[..200].to_vec(), Some(tag), Some(&origin));
    put(bytes.clone(), Some("ac3mpc/PlantState/v0"), Some(&origin));
    put(bytes.clone(), None, Some(&origin));
    put(bytes.clone(), Some(tag), None);
    let mut nan = good;
    nan.sim_time_s = f64::NAN;
    put(
        ac3mpc::bridge::wire::encode(&nan).to_vec(),
        Some(tag),
        Some(&origin),
    );
    // Then one good sample: the only one that reaches the local subscriber, byte for byte
    // (its publish stamp is the sender's).
    put(bytes.clone(), Some(tag), Some(&origin));
    let received = states.wait_for(Duration::from_secs(5)).unwrap().unwrap();
    assert_eq!(received.hop.publish_ns, 42);
    assert_eq!((received.episode_id, received.seq), (1, 0));
    std::thread::sleep(Duration::from_millis(200));
    assert!(states.try_receive().unwrap().is_none());
    assert_eq!(states.stats().rejected, 0);
    drop(states);
    drop(node);
    let line = bridge_b.stop("plant_state");
    assert_eq!(counters(&line), [1, 6, 2, 3, 1], "{line}");
    session.close().wait().unwrap();
    f.assert_clean();
}

#[test]
fn over_mutual_tls_the_episode_is_unchanged_and_a_peer_of_another_ca_is_refused() {
    let _machine = shared();
    use zenoh::Wait;

    let f = TwoHosts::with_zenoh("tls", 20.0, TLS);
    f.make_certificates();
    let setup = f.setup();
    let mut mpc = f.spawn_controller(MPC, "lockstep", &[]);
    let bridge_b = f.spawn_bridge(false);
    let bridge_a = f.spawn_bridge(true);
    bridge_b.wait_ready();
    bridge_a.wait_ready();
    // Two more peers of bridge B, over TLS: one with a certificate of the site CA, one with a
    // certificate of another CA. Each counts the commands bridge B exports.
    let trusted = f.tls_observer("tls", "observer");
    let rogue = f.tls_observer("tls-rogue", "rogue");
    let key = format!("ac3/{}/command", f.instance);
    let counted = |session: &zenoh::Session| {
        let n = Arc::new(AtomicU64::new(0));
        let m = n.clone();
        let sub = session
            .declare_subscriber(key.clone())
            .callback(move |_| {
                m.fetch_add(1, Ordering::Relaxed);
            })
            .wait()
            .unwrap();
        (n, sub)
    };
    let (via_trusted, _sub_t) = counted(&trusted);
    let (via_rogue, _sub_r) = counted(&rogue);
    let peers = |s: &zenoh::Session| s.info().peers_zid().wait().count();
    let deadline = Instant::now() + TEST_LIMIT;
    while peers(&trusted) == 0 {
        assert!(
            Instant::now() < deadline,
            "the trusted peer never connected"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let ckpt = shipped_checkpoint(ControllerKind::Ac3Mpc);
    let mut agent = None;
    let mut steps_total = 0;
    for kind in [ControllerKind::Mpc, ControllerKind::Ac3Mpc] {
        let mut extra = vec!["--controller", kind.name()];
        if kind.uses_agent() {
            extra.extend(["--checkpoint", ckpt.to_str().unwrap()]);
            agent = Some(f.spawn_controller(AGENT, "lockstep", &extra[2..]));
        }
        f.wait_for_controllers(&mpc, agent.as_ref());
        let (v, steps) = bridged_run_equals_in_process(&f, &setup, kind, &extra, "over TLS");
        assert_eq!(v["fallbacks"]["safe_stop"], 0, "{kind}: {v}");
        steps_total += steps;
    }
    // The trusted peer saw the commands; the other CA's never got a session.
    std::thread::sleep(Duration::from_millis(200));
    let seen = via_trusted.load(Ordering::Relaxed);
    assert!(seen >= steps_total - 4, "{seen} of {steps_total} commands");
    assert_eq!(via_rogue.load(Ordering::Relaxed), 0);
    assert_eq!(peers(&rogue), 0, "a peer of another CA connected");
    trusted.close().wait().unwrap();
    rogue.close().wait().unwrap();
    terminate(agent.as_mut().unwrap());
    let line = bridge_a.stop("command");
    assert_eq!(counters(&line)[1], 0, "{line}");
    let line = bridge_b.stop("plant_state");
    assert_eq!(counters(&line)[1], 0, "{line}");
    terminate(&mut mpc);
    f.assert_clean();
}
