//! Faults of a running episode, on the real binaries: `kill -9` of each service in the middle of
//! an episode under `ac3 run --supervise`, bad messages injected next to the real publishers,
//! and restarts over the leftovers of killed processes.
//!
//! Each test has its own config directory (long courses, so that an episode is still running
//! when a restarted service comes back), instance name and iceoryx2 domain. The test watches
//! the loop through its own subscribers on the instance's services and checks behaviour
//! (flags, counts, statuses), not speed.

mod common;
use common::leftovers;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use ac3mpc::ipc::{
    AgentAction, ChannelSettings, Command as CommandMsg, ControllerKind, EpisodeCommand,
    EpisodeControl, Hop, InstanceName, IpcNode, IpcSettings, MpcPlan, PlantState, Publisher,
    RunStatus, RunSummary, Subscriber, WaitMode, WaitSettings, monotonic_ns,
};

const AC3: &str = env!("CARGO_BIN_EXE_ac3");
const PLANT: &str = env!("CARGO_BIN_EXE_ac3-plant");
const MPC: &str = env!("CARGO_BIN_EXE_ac3-mpc");
const AGENT: &str = env!("CARGO_BIN_EXE_ac3-agent");
const SCENARIO: &str = "T3_V";
/// Any test taking longer than this has hung.
const TEST_LIMIT: Duration = Duration::from_secs(60);

/// A private config directory, instance name and iceoryx2 domain.
struct Fixture {
    dir: tempfile::TempDir,
    instance: String,
    prefix: String,
}

impl Fixture {
    /// Shipped configs with T3_V's course set to `course_m` (time limit 1 s per m) and the
    /// lockstep liveness timeout set to `lockstep_timeout_ms`.
    fn new(tag: &str, course_m: f64, lockstep_timeout_ms: u64) -> Self {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let pid = std::process::id();
        let dir = common::shipped_config_copy();
        common::t3v_course(dir.path(), course_m);
        let services = dir.path().join("services.toml");
        let text = std::fs::read_to_string(&services).unwrap();
        let text = text.replace(
            "lockstep_timeout_ms = 10000 ",
            &format!("lockstep_timeout_ms = {lockstep_timeout_ms} "),
        );
        assert!(text.contains(&format!("lockstep_timeout_ms = {lockstep_timeout_ms} ")));
        std::fs::write(&services, text).unwrap();
        common::realtime_at_20_hz(dir.path());
        Self {
            dir,
            instance: format!("{tag}-{pid}-{n}"),
            prefix: format!("ac3f{pid}x{n}_"),
        }
    }

    fn config(&self) -> &Path {
        self.dir.path()
    }

    /// `ac3 run` of T3_V with the shipped AC³MPC policy, this fixture's config, instance and
    /// domain, plus `extra`; stdout and stderr captured.
    fn spawn_run(&self, extra: &[&str]) -> Child {
        let checkpoint = shipped_checkpoint();
        let mut args = vec!["--controller", "ac3mpc", "--checkpoint"];
        args.push(checkpoint.to_str().unwrap());
        args.extend_from_slice(extra);
        self.spawn_run_with(&args)
    }

    /// `ac3 run` of T3_V with this fixture's config, instance and domain, plus `args`.
    fn spawn_run_with(&self, args: &[&str]) -> Child {
        Command::new(AC3)
            .arg("--config")
            .arg(self.config())
            .args(["run", "--scenario", SCENARIO, "--json"])
            .args(["--instance", &self.instance, "--iox-prefix", &self.prefix])
            .args(args)
            .env("RAYON_NUM_THREADS", "1")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    }

    fn ipc_settings(&self, node: &str) -> IpcSettings {
        IpcSettings::new(InstanceName::new(&self.instance).unwrap(), node)
            .with_resource_prefix(&self.prefix)
            .unwrap()
    }

    /// This test's own node on the instance (to watch the loop and to inject messages).
    fn node(&self) -> IpcNode {
        ac3mpc::ipc::init_iceoryx2_logging();
        IpcNode::open(&self.ipc_settings("ac3-fault-test")).unwrap()
    }

    /// Removes iceoryx2's persistent node counter of this private domain, then checks that
    /// nothing else of the domain is left.
    fn assert_clean(&self) {
        common::assert_domain_clean(&self.prefix);
    }
}

fn shipped_checkpoint() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("checkpoints/ac3mpc/final.safetensors")
}

/// What the test saw of the loop.
#[derive(Debug, Default)]
struct Seen {
    /// (episode, seq, flags) of every plant state received.
    states: Vec<(u64, u64, u32)>,
    /// (episode, seq, flags) of every command received.
    commands: Vec<(u64, u64, u32)>,
}

/// The loop as the test sees it: plant states and commands (latest-value subscribers, so a
/// busy test may miss some; assertions only use what was seen).
struct Watcher {
    states: Subscriber<PlantState>,
    commands: Subscriber<CommandMsg>,
    seen: Seen,
}

impl Watcher {
    fn new(node: &IpcNode) -> Self {
        Self {
            states: node
                .subscriber(WaitSettings::new(WaitMode::Events))
                .unwrap(),
            commands: node
                .subscriber(WaitSettings::new(WaitMode::Events))
                .unwrap(),
            seen: Seen::default(),
        }
    }

    /// Waits up to 50 ms for a state; records everything that arrived. The newest state seen.
    fn poll(&mut self) -> Option<PlantState> {
        let state = self.states.wait_for(Duration::from_millis(50)).unwrap();
        let mut latest = None;
        for s in state
            .into_iter()
            .chain(std::iter::from_fn(|| self.states.try_receive().unwrap()))
        {
            self.seen.states.push((s.episode_id, s.seq, s.flags));
            latest = Some(s);
        }
        while let Some(c) = self.commands.try_receive().unwrap() {
            self.seen.commands.push((c.episode_id, c.seq, c.flags));
        }
        latest
    }

    /// Polls until a state with `seq >= at_least` of the first episode (or any later one).
    fn until_seq(&mut self, run: &mut Child, at_least: u64) -> PlantState {
        self.until(run, &format!("step {at_least}"), |s| s.seq >= at_least)
    }

    /// Polls until a state published after `t_ns` (CLOCK_MONOTONIC, comparable between
    /// processes of one host): a step the loop took after that instant, however late this
    /// test saw the states before it.
    fn until_published_after(&mut self, run: &mut Child, t_ns: u64) -> PlantState {
        self.until(run, &format!("a step after {t_ns} ns"), |s| {
            s.hop.publish_ns > t_ns
        })
    }

    /// Polls until the newest state seen satisfies `reached` (`what` names it in failures).
    fn until(
        &mut self,
        run: &mut Child,
        what: &str,
        reached: impl Fn(&PlantState) -> bool,
    ) -> PlantState {
        let deadline = Instant::now() + TEST_LIMIT;
        loop {
            if let Some(s) = self.poll()
                && reached(&s)
            {
                return s;
            }
            assert!(
                run.try_wait().unwrap().is_none(),
                "ac3 run ended before {what}: {}",
                common::finish(run, TEST_LIMIT).1
            );
            assert!(Instant::now() < deadline, "no {what} in time");
        }
    }

    /// Polls until `run` exits.
    fn until_exit(&mut self, run: &mut Child) {
        let deadline = Instant::now() + TEST_LIMIT;
        while run.try_wait().unwrap().is_none() {
            self.poll();
            assert!(Instant::now() < deadline, "ac3 run did not finish in time");
        }
        self.poll();
    }
}

/// The pid of `parent`'s child process named `comm`.
fn child_pid(parent: u32, comm: &str) -> Option<i32> {
    let mut found = None;
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
            continue;
        };
        // pid (comm) state ppid ...: comm may contain spaces, so split at the last ')'.
        let Some((head, tail)) = stat.rsplit_once(')') else {
            continue;
        };
        let name = head.split_once('(').map(|(_, n)| n).unwrap_or_default();
        let ppid = tail
            .split_whitespace()
            .nth(1)
            .and_then(|p| p.parse::<u32>().ok());
        if name == comm && ppid == Some(parent) {
            found = Some(pid);
        }
    }
    found
}

/// CPU time (user + system) of a process so far.
fn cpu_time(pid: i32) -> Duration {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    let tail = stat.rsplit_once(')').unwrap().1;
    let fields: Vec<&str> = tail.split_whitespace().collect();
    // After the comm: state(0) ppid(1) ... utime(11) stime(12), in clock ticks.
    let ticks: u64 = fields[11].parse::<u64>().unwrap() + fields[12].parse::<u64>().unwrap();
    // SAFETY: sysconf has no preconditions.
    let per_s = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as u64;
    Duration::from_secs_f64(ticks as f64 / per_s as f64)
}

fn kill9(pid: i32) {
    // SAFETY: kill(2) on a service process of a run this test started.
    let r = unsafe { libc::kill(pid, libc::SIGKILL) };
    assert_eq!(r, 0, "kill -9 {pid}");
}

/// Kills service `comm` (a child of `run`) with SIGKILL.
fn kill_service(run: &Child, comm: &str) -> i32 {
    let pid = child_pid(run.id(), comm).unwrap_or_else(|| panic!("no {comm} under ac3 run"));
    kill9(pid);
    pid
}

fn has(flags: u32, flag: u32) -> bool {
    flags & flag != 0
}

#[test]
fn killed_agent_gives_mpc_only_steps_at_once_and_the_restarted_agent_rejoins() {
    // A 60 s lockstep liveness timeout: a dead agent detected only by the timeout would show as
    // an AGENT_FALLBACK without AGENT_ABSENT after a minute, and fail the test's time limit.
    let f = Fixture::new("agent", 1500.0, 60_000);
    killed_agent(&f, "lockstep", 30);
}

#[test]
fn realtime_killed_agent_gives_mpc_only_steps_and_the_restarted_agent_rejoins() {
    // 20 Hz: the agent is waited for 20 ms per step; a dead one must not lead to 5 missed
    // steps in a row (a safe stop).
    let f = Fixture::new("agent-rt", 40.0, 10_000);
    killed_agent(&f, "realtime", 15);
}

fn killed_agent(f: &Fixture, mode: &str, kill_at: u64) {
    let node = f.node();
    let mut watcher = Watcher::new(&node);
    let mut run = f.spawn_run(&["--supervise", "--mode", mode]);
    let at_kill = watcher.until_seq(&mut run, kill_at);
    kill_service(&run, "ac3-agent");
    watcher.until_exit(&mut run);
    let (v, out) = common::summary_json(&mut run, TEST_LIMIT);
    let seen = &watcher.seen;

    assert_eq!(v["status"], "completed", "{out}");
    assert_eq!(v["mode"], mode, "{out}");
    assert_eq!(v["restarts"]["agent"], 1, "{out}");
    assert_eq!(v["restarts"]["plant"], 0, "{out}");
    assert_eq!(v["fallbacks"]["safe_stop"], 0, "{out}");
    assert_eq!(v["fallbacks"]["mpc"], 0, "{out}");
    let agent_fallbacks = v["fallbacks"]["agent"].as_u64().unwrap();
    assert!(agent_fallbacks >= 1, "{out}");
    assert!(
        out.contains("ac3-agent exited (signal 9); restart 1 of 3"),
        "{out}"
    );
    // Every fallback the test saw was a deliberate MPC-only step for an absent agent, never a
    // timed-out wait; after them the agent is back in the loop.
    let fallback = CommandMsg::FLAG_AGENT_FALLBACK;
    let absent = CommandMsg::FLAG_AGENT_ABSENT;
    let commands: Vec<_> = seen
        .commands
        .iter()
        .filter(|c| c.0 == at_kill.episode_id)
        .collect();
    assert!(
        commands
            .iter()
            .all(|c| !has(c.2, fallback) || has(c.2, absent)),
        "{commands:?}"
    );
    let first_absent = commands
        .iter()
        .position(|c| has(c.2, absent))
        .unwrap_or_else(|| panic!("no AGENT_ABSENT command seen: {commands:?}"));
    // The agent died while state `at_kill` (or a later one) was in flight.
    assert!(commands[first_absent].1 >= at_kill.seq);
    assert!(
        commands[first_absent..].iter().any(|c| !has(c.2, fallback)),
        "the restarted agent never re-joined: {commands:?}"
    );
    drop(watcher);
    drop(node);
    f.assert_clean();
}

#[test]
fn killed_mpc_brakes_the_plant_and_the_restarted_mpc_resumes_control() {
    // The plant declares the controller lost after 2 s of silence; the MPC is restarted 2.5 s
    // after its death, so the plant is holding the brake when it returns.
    let f = Fixture::new("mpc", 800.0, 2000);
    killed_mpc(&f, "lockstep", 30);
}

#[test]
fn realtime_killed_mpc_brakes_the_plant_and_the_restarted_mpc_resumes_control() {
    // Realtime: 5 ticks (250 ms at 20 Hz) without a command and the controller is lost; the
    // MPC returns 2.5 s after its death.
    let f = Fixture::new("mpc-rt", 40.0, 10_000);
    killed_mpc(&f, "realtime", 15);
}

fn killed_mpc(f: &Fixture, mode: &str, kill_at: u64) {
    let node = f.node();
    let mut watcher = Watcher::new(&node);
    let mut run = f.spawn_run(&[
        "--supervise",
        "--restart-backoff-ms",
        "2500",
        "--mode",
        mode,
    ]);
    let at_kill = watcher.until_seq(&mut run, kill_at);
    kill_service(&run, "ac3-mpc");
    watcher.until_exit(&mut run);
    let (v, out) = common::summary_json(&mut run, TEST_LIMIT);
    let seen = &watcher.seen;

    assert_eq!(v["status"], "completed", "{out}");
    assert_eq!(v["mode"], mode, "{out}");
    assert_eq!(v["restarts"]["mpc"], 1, "{out}");
    assert_eq!(v["restarts"]["episodes"], 0, "{out}");
    // At least the loss of the killed MPC (a machine loaded enough to stall a step past the
    // liveness timeout adds more, each released the same way).
    assert!(v["fallbacks"]["safe_stop"].as_u64().unwrap() >= 1, "{out}");
    let states: Vec<_> = seen
        .states
        .iter()
        .filter(|s| s.0 == at_kill.episode_id)
        .collect();
    let awaiting = PlantState::FLAG_AWAITING_CONTROLLER;
    let first_hold = states
        .iter()
        .position(|s| has(s.2, awaiting))
        .unwrap_or_else(|| panic!("the plant never held the brake: {states:?}"));
    assert!(states[first_hold].1 > at_kill.seq);
    // Released: later states without the hold, and the episode ends normally.
    let after = &states[first_hold..];
    assert!(after.iter().any(|s| !has(s.2, awaiting)), "{states:?}");
    let last = states.last().unwrap();
    assert!(has(last.2, PlantState::FLAG_TERMINAL), "{last:?}");
    assert!(!has(last.2, PlantState::FLAG_SAFE_STOP), "{last:?}");
    // Commands answered held states: the first command after the hold released it.
    assert!(
        seen.commands
            .iter()
            .any(|c| c.0 == at_kill.episode_id && c.1 > states[first_hold].1),
        "{:?}",
        seen.commands
    );
    drop(watcher);
    drop(node);
    f.assert_clean();
}

#[test]
fn killed_plant_leaves_mpc_and_agent_idle_and_a_new_episode_runs_when_it_returns() {
    // The plant is restarted 3 s after its death: time to measure the others while it is gone.
    let f = Fixture::new("plant", 400.0, 10_000);
    let mut clean = f.spawn_run(&[]);
    let (reference, _) = common::summary_json(&mut clean, TEST_LIMIT);
    let node = f.node();
    let mut watcher = Watcher::new(&node);
    let mut run = f.spawn_run(&["--supervise", "--restart-backoff-ms", "3000"]);
    let at_kill = watcher.until_seq(&mut run, 30);
    let mpc = child_pid(run.id(), "ac3-mpc").unwrap();
    let agent = child_pid(run.id(), "ac3-agent").unwrap();
    kill_service(&run, "ac3-plant");
    // Let them finish the step in progress, then measure ~2 s of waiting.
    std::thread::sleep(Duration::from_millis(200));
    let (mpc0, agent0, t0) = (cpu_time(mpc), cpu_time(agent), Instant::now());
    std::thread::sleep(Duration::from_secs(2));
    let (mpc_cpu, agent_cpu) = (cpu_time(mpc) - mpc0, cpu_time(agent) - agent0);
    let wall = t0.elapsed();
    assert!(
        run.try_wait().unwrap().is_none(),
        "ac3 run ended while the plant was down"
    );
    // A spinning wait would use the whole interval; blocking waits with 50 ms wake-ups use
    // a few ms. A tenth of the interval leaves room for a loaded machine.
    assert!(
        mpc_cpu < wall / 10,
        "MPC used {mpc_cpu:?} of CPU in {wall:?}"
    );
    assert!(
        agent_cpu < wall / 10,
        "agent used {agent_cpu:?} of CPU in {wall:?}"
    );
    watcher.until_exit(&mut run);
    let (v, out) = common::summary_json(&mut run, TEST_LIMIT);
    assert_eq!(v["status"], "completed", "{out}");
    assert_eq!(v["restarts"]["plant"], 1, "{out}");
    assert_eq!(v["restarts"]["episodes"], 1, "{out}");
    assert_eq!(v["restarts"]["mpc"], 0, "{out}");
    assert_eq!(v["restarts"]["agent"], 0, "{out}");
    assert_eq!(v["fallbacks"]["agent"], 0, "{out}");
    assert_eq!(v["fallbacks"]["safe_stop"], 0, "{out}");
    // The episode run again on the surviving MPC and agent is bit for bit a clean run.
    assert_eq!(v["trajectory_hash"], reference["trajectory_hash"], "{out}");
    // The killed episode is reported, not lost: its partial summary, as the MPC saw it (it
    // answered every state up to the kill, and no more than the plant ran).
    let killed = v["killed_episodes"].as_array().expect("killed_episodes");
    assert_eq!(killed.len(), 1, "{out}");
    let k = &killed[0];
    assert_eq!(k["episode_id"], at_kill.episode_id, "{out}");
    assert_eq!(k["partial"], true, "{out}");
    let steps = k["steps"].as_u64().unwrap();
    assert!(
        steps >= at_kill.seq,
        "{steps} steps before the kill at {}: {out}",
        at_kill.seq
    );
    assert!(steps < reference["steps"].as_u64().unwrap(), "{out}");
    assert_eq!(k["fallbacks"]["agent"], 0, "{out}");
    assert_eq!(k["rejected_messages"], 0, "{out}");
    assert!(out.contains("lost its plant after"), "{out}");
    let new_episode = watcher
        .seen
        .states
        .iter()
        .filter(|s| s.0 > at_kill.episode_id)
        .count();
    assert!(new_episode > 30, "{:?}", watcher.seen.states.len());
    drop(watcher);
    drop(node);
    f.assert_clean();
}

/// Bogus samples injected on the instance's topics next to the real publishers.
struct Injector {
    states: Publisher<PlantState>,
    actions: Publisher<AgentAction>,
    plans: Publisher<MpcPlan>,
    commands: Publisher<CommandMsg>,
}

/// A publisher next to the owner's: the topic is created (before the services start) with a
/// second publisher slot, as an intruder on the host could.
fn intruder<M: ac3mpc::ipc::Message>(node: &IpcNode) -> Publisher<M> {
    let settings = ChannelSettings {
        max_publishers: 2,
        ..ChannelSettings::for_topic(M::TOPIC)
    };
    node.publisher_with_settings(WaitMode::Events, settings)
        .unwrap()
}

impl Injector {
    /// Must be created before the run's services (see [`intruder`]).
    fn new(node: &IpcNode) -> Self {
        Self {
            states: intruder(node),
            actions: intruder(node),
            plans: intruder(node),
            commands: intruder(node),
        }
    }

    /// One invalid sample on each topic, at the live state `at`. Each is refused by every
    /// subscriber it reaches: plant states by the MPC and the agent, actions by the MPC, plans
    /// by the agent, commands by the plant and the agent. Returns the number of refusals.
    fn invalid(&self, at: &PlantState, variant: usize) -> u64 {
        let mut state = *at;
        state.hop = Hop::default();
        match variant % 3 {
            0 => state.measured_speed_mps = f64::NAN,
            1 => state.ref_speed_horizon_mps[7] = f64::INFINITY,
            _ => state.state[3] = 3.0, // steering angle beyond π/2
        }
        self.states.send(&mut state).unwrap();
        let mut action = AgentAction {
            seq: at.seq,
            episode_id: at.episode_id,
            sim_time_s: at.sim_time_s,
            a_rl_cmd: if variant % 2 == 0 {
                f64::INFINITY
            } else {
                1.0e6
            },
            flags: AgentAction::FLAG_VALID,
            ..Default::default()
        };
        self.actions.send(&mut action).unwrap();
        let mut plan = MpcPlan {
            seq: at.seq,
            episode_id: at.episode_id,
            sim_time_s: at.sim_time_s,
            ..Default::default()
        };
        plan.u_horizon[3][0] = f64::NAN;
        self.plans.send(&mut plan).unwrap();
        let mut command = CommandMsg {
            seq: at.seq,
            episode_id: at.episode_id,
            sim_time_s: at.sim_time_s,
            throttle_brake: if variant % 2 == 0 { f64::NAN } else { 5.0 },
            ..Default::default()
        };
        self.commands.send(&mut command).unwrap();
        6
    }

    /// One valid but stale sample (5 steps old) on each topic: dropped as coming from
    /// another publisher than the topic's and counted as rejected by the same subscribers.
    /// Returns the number of rejections.
    fn stale(&self, at: &PlantState) -> u64 {
        let (episode_id, seq, sim_time_s) = (at.episode_id, at.seq - 5, at.sim_time_s);
        let mut state = *at;
        state.seq = seq;
        state.hop = Hop::default();
        self.states.send_validated(&mut state).unwrap();
        let mut action = AgentAction {
            seq,
            episode_id,
            sim_time_s,
            flags: AgentAction::FLAG_VALID,
            ..Default::default()
        };
        self.actions.send_validated(&mut action).unwrap();
        let mut plan = MpcPlan {
            seq,
            episode_id,
            sim_time_s,
            ..Default::default()
        };
        self.plans.send_validated(&mut plan).unwrap();
        let mut command = CommandMsg {
            seq,
            episode_id,
            sim_time_s,
            throttle_brake: 1.0,
            ..Default::default()
        };
        self.commands.send_validated(&mut command).unwrap();
        6
    }
}

#[test]
fn bad_and_stale_messages_are_rejected_counted_and_change_nothing() {
    let f = Fixture::new("badin", 300.0, 10_000);
    // The clean run's trajectory is the reference.
    let mut clean = f.spawn_run(&[]);
    let (reference, out) = common::summary_json(&mut clean, TEST_LIMIT);
    assert_eq!(reference["status"], "completed", "{out}");
    assert_eq!(reference["rejected_messages"], 0, "{out}");
    assert_eq!(reference["sequence_errors"], 0, "{out}");

    let node = f.node();
    let injector = Injector::new(&node);
    let mut watcher = Watcher::new(&node);
    let mut run = f.spawn_run(&[]);
    let (mut invalid, mut stale) = (0, 0);
    let mut next = 20;
    for round in 0..6 {
        // Each round 15 steps after the first step the loop took once the previous round was
        // sent, so that every subscriber has taken a round's samples before the next
        // overwrites them (latest-value buffers, one per publisher). Counting from the step
        // this test saw before sending is not enough: a test thread descheduled between
        // seeing a state and sending lets the loop run ahead, and the next round would
        // follow at once.
        let at = watcher.until_seq(&mut run, next);
        if round % 2 == 0 {
            invalid += injector.invalid(&at, round / 2);
        } else {
            stale += injector.stale(&at);
        }
        let sent_ns = monotonic_ns();
        next = watcher.until_published_after(&mut run, sent_ns).seq + 15;
    }
    watcher.until_exit(&mut run);
    let (v, out) = common::summary_json(&mut run, TEST_LIMIT);
    assert_eq!(v["status"], "completed", "{out}");
    assert_eq!(v["rejected_messages"], invalid + stale, "{out}");
    assert_eq!(v["sequence_errors"], 0, "{out}");
    // Nothing reached the solver or the actuator: the trajectory is the clean run's.
    assert_eq!(v["trajectory_hash"], reference["trajectory_hash"], "{out}");
    assert_eq!(v["steps"], reference["steps"], "{out}");
    assert_eq!(v["fallbacks"]["agent"], 0, "{out}");
    assert_eq!(v["fallbacks"]["mpc"], 0, "{out}");
    drop(watcher);
    drop(injector);
    drop(node);
    f.assert_clean();
}

/// The attacks of a process of the same user on a running loop: a plant state of a far
/// future episode, a forged Stop and Reset of the running episode, an action with a_rl = 9
/// (valid on the wire, far beyond the controller's bound), and a full-throttle command
/// answering every state. Each comes from a publisher that is not the topic's, so each is
/// dropped and counted, and the run is bit for bit the clean one.
#[test]
fn forged_messages_of_another_process_are_dropped_counted_and_change_nothing() {
    let f = Fixture::new("forge", 300.0, 10_000);
    let mut clean = f.spawn_run(&[]);
    let (reference, out) = common::summary_json(&mut clean, TEST_LIMIT);
    assert_eq!(reference["status"], "completed", "{out}");

    let node = f.node();
    let injector = Injector::new(&node);
    let control: Publisher<EpisodeControl> = intruder(&node);
    let mut watcher = Watcher::new(&node);
    let mut run = f.spawn_run(&[]);
    let at = watcher.until_seq(&mut run, 20);
    let mut future = at;
    future.episode_id = u64::MAX - 1;
    future.hop = Hop::default();
    injector.states.send_validated(&mut future).unwrap();
    for (seq, episode_id, command) in [
        (1_000, at.episode_id, EpisodeCommand::Stop),
        (1_001, at.episode_id + 1, EpisodeCommand::Reset),
    ] {
        let mut m = EpisodeControl::new(
            seq,
            episode_id,
            command,
            ControllerKind::Ac3Mpc,
            0,
            SCENARIO,
        )
        .unwrap();
        control.send_validated(&mut m).unwrap();
    }
    let at = watcher.until_seq(&mut run, at.seq + 15);
    let mut action = AgentAction {
        seq: at.seq + 1,
        episode_id: at.episode_id,
        sim_time_s: at.sim_time_s,
        // Inside the wire bound (|unit command| ≤ 10), far outside AC³MPC's own (0.33).
        a_rl_cmd: 9.0,
        flags: AgentAction::FLAG_VALID,
        ..Default::default()
    };
    injector.actions.send_validated(&mut action).unwrap();
    let mut next = at.seq + 15;
    let mut forged_commands = 0;
    for _ in 0..20 {
        let s = watcher.until_seq(&mut run, next);
        let mut command = CommandMsg {
            seq: s.seq,
            episode_id: s.episode_id,
            sim_time_s: s.sim_time_s,
            throttle_brake: 1.0,
            ..Default::default()
        };
        injector.commands.send_validated(&mut command).unwrap();
        forged_commands += 1;
        next = s.seq + 1;
    }
    watcher.until_exit(&mut run);
    let (v, out) = common::summary_json(&mut run, TEST_LIMIT);
    assert_eq!(v["status"], "completed", "{out}");
    assert_eq!(v["trajectory_hash"], reference["trajectory_hash"], "{out}");
    assert_eq!(v["steps"], reference["steps"], "{out}");
    assert_eq!(v["fallbacks"]["safe_stop"], 0, "{out}");
    assert_eq!(v["sequence_errors"], 0, "{out}");
    // The state (MPC, agent), Stop and Reset (each by the three services) and the action
    // (MPC) once each; every forged command at least once by the plant or the agent (a
    // latest-value slot may hold only the newest of two).
    let rejected = v["rejected_messages"].as_u64().unwrap();
    assert!(
        rejected >= 2 + 6 + 1 + forged_commands / 2 && rejected <= 2 + 6 + 1 + 2 * forged_commands,
        "{rejected} rejected: {out}"
    );
    drop(watcher);
    drop(control);
    drop(injector);
    drop(node);
    f.assert_clean();
}

/// Two clients on one instance would drive each other's episodes: the second `ac3 run` is
/// refused before it starts anything, and the first one is not disturbed.
#[test]
fn a_second_client_on_a_busy_instance_is_refused_with_exit_2() {
    let f = Fixture::new("busy", 300.0, 10_000);
    let node = f.node();
    let mut watcher = Watcher::new(&node);
    let mut run = f.spawn_run(&[]);
    watcher.until_seq(&mut run, 10);
    let mut second = f.spawn_run(&[]);
    let (status, out) = common::finish(&mut second, TEST_LIMIT);
    assert_eq!(status.code(), Some(2), "{out}");
    assert!(out.contains("is busy"), "{out}");
    watcher.until_exit(&mut run);
    let (v, out) = common::summary_json(&mut run, TEST_LIMIT);
    assert_eq!(v["status"], "completed", "{out}");
    assert_eq!(v["rejected_messages"], 0, "{out}");
    drop(watcher);
    drop(node);
    f.assert_clean();
}

fn spawn_service(f: &Fixture, bin: &str) -> Child {
    let mut cmd = Command::new(bin);
    cmd.arg("--config")
        .arg(f.config())
        .args(["--instance", &f.instance, "--iox-prefix", &f.prefix])
        .stdout(Stdio::null())
        .stderr(Stdio::inherit());
    if bin == AGENT {
        cmd.arg("--checkpoint").arg(shipped_checkpoint());
    }
    cmd.spawn().unwrap()
}

#[test]
fn restarts_after_repeated_kill_9_never_fail_on_leftovers() {
    let f = Fixture::new("stale", 20.0, 10_000);
    for round in 0..3 {
        let mut children: Vec<Child> = [PLANT, MPC, AGENT]
            .iter()
            .map(|bin| spawn_service(&f, bin))
            .collect();
        // Up: the services' nodes are in the domain; then give them time to open their ports.
        let deadline = Instant::now() + Duration::from_secs(20);
        while leftovers(&f.prefix).is_empty() {
            assert!(Instant::now() < deadline, "services did not start");
            std::thread::sleep(Duration::from_millis(20));
        }
        std::thread::sleep(Duration::from_millis(600));
        for child in &mut children {
            assert!(
                child.try_wait().unwrap().is_none(),
                "round {round}: a restart failed"
            );
            child.kill().unwrap();
            child.wait().unwrap();
        }
        assert!(
            !leftovers(&f.prefix).is_empty(),
            "kill -9 should leave resources"
        );
    }
    // A run on the same instance and domain starts over the leftovers of three rounds and
    // leaves nothing behind.
    let mut run = Command::new(AC3)
        .arg("--config")
        .arg(f.config())
        .args([
            "run",
            "--scenario",
            SCENARIO,
            "--json",
            "--controller",
            "mpc",
        ])
        .args(["--instance", &f.instance, "--iox-prefix", &f.prefix])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (v, out) = common::summary_json(&mut run, TEST_LIMIT);
    assert_eq!(v["status"], "completed", "{out}");
    f.assert_clean();
}

#[test]
fn supervision_gives_up_after_its_restart_limit() {
    let f = Fixture::new("limit", 1500.0, 10_000);
    let node = f.node();
    let mut watcher = Watcher::new(&node);
    let mut run = f.spawn_run(&["--supervise", "--max-restarts", "0"]);
    watcher.until_seq(&mut run, 10);
    kill_service(&run, "ac3-agent");
    let (status, out) = common::finish(&mut run, TEST_LIMIT);
    assert_eq!(status.code(), Some(1), "{out}");
    assert!(
        out.contains("ac3-agent exited (signal 9) after 0 restarts; the limit is 0"),
        "{out}"
    );
    drop(watcher);
    drop(node);
    f.assert_clean();
}

/// A Stop reaches the plant while it waits for a command that will never come (the MPC is
/// frozen with SIGSTOP, then dropped the episode on the same Stop): the plant ends the episode
/// on the Stop itself, not after its liveness timeout (60 s here), and `ac3 run` reports it.
#[test]
fn stop_while_the_plant_waits_for_a_command_ends_the_episode_at_once() {
    let f = Fixture::new("stopwait", 1500.0, 60_000);
    let node = f.node();
    let mut watcher = Watcher::new(&node);
    let mut run = f.spawn_run(&[]);
    watcher.until_seq(&mut run, 20);
    let mpc = child_pid(run.id(), "ac3-mpc").expect("ac3-mpc under ac3 run");
    // SAFETY: signals to processes this test started.
    unsafe {
        assert_eq!(libc::kill(mpc, libc::SIGSTOP), 0);
    }
    std::thread::sleep(Duration::from_millis(300));
    unsafe {
        assert_eq!(libc::kill(run.id() as i32, libc::SIGINT), 0);
    }
    // Let the Stop be published and seen before the MPC runs again: woken, it handles the Stop
    // (drops the episode) before the state it was sent, so it never answers that state.
    std::thread::sleep(Duration::from_millis(1000));
    unsafe {
        assert_eq!(libc::kill(mpc, libc::SIGCONT), 0);
    }
    let (status, out) = common::finish(&mut run, TEST_LIMIT);
    assert_eq!(status.code(), Some(1), "{out}");
    assert!(out.contains("did not complete: stopped"), "{out}");
    assert!(!out.contains("sent no summary"), "{out}");
    let v: serde_json::Value = serde_json::from_str(out.lines().next().unwrap()).unwrap();
    assert_eq!(v["status"], "stopped", "{out}");
    drop(watcher);
    drop(node);
    f.assert_clean();
}

/// `kill -9` of `ac3 run` takes its services with it (parent-death signal): no orphans keep
/// the instance busy, and they still remove their shared memory on the way out.
#[test]
fn services_die_with_a_killed_launcher() {
    let f = Fixture::new("orphan", 1500.0, 10_000);
    let node = f.node();
    let mut watcher = Watcher::new(&node);
    let mut run = f.spawn_run(&[]);
    watcher.until_seq(&mut run, 10);
    let pids: Vec<i32> = ["ac3-plant", "ac3-mpc", "ac3-agent"]
        .iter()
        .map(|comm| child_pid(run.id(), comm).unwrap())
        .collect();
    kill9(run.id() as i32);
    run.wait().unwrap();
    let deadline = Instant::now() + Duration::from_secs(20);
    // SAFETY: kill(pid, 0) only asks whether the process exists.
    let alive = |pid: i32| unsafe { libc::kill(pid, 0) } == 0 && !is_zombie(pid);
    while pids.iter().any(|&p| alive(p)) {
        assert!(
            Instant::now() < deadline,
            "services outlived their launcher"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    drop(watcher);
    // The killed launcher's own node is left behind: opening a node cleans it.
    let cleaner = f.node();
    drop(cleaner);
    drop(node);
    f.assert_clean();
}

fn is_zombie(pid: i32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|s| {
            s.rsplit_once(')')
                .is_some_and(|(_, t)| t.trim_start().starts_with('Z'))
        })
        .unwrap_or(true)
}

/// Regression: a Reset for a controller the agent's checkpoint does not fit made `ac3-agent`
/// exit 2 (and systemd then kept it down). It is refused, and the agent serves the next one.
/// The agent runs as under systemd (`JOURNAL_STREAM` set): its warning carries the journal's
/// priority prefix.
#[test]
fn an_agent_refuses_a_reset_it_cannot_serve_and_stays_up() {
    let f = Fixture::new("refuse", 20.0, 10_000);
    let mut agent = Command::new(AGENT)
        .env("JOURNAL_STREAM", "8:4242")
        .arg("--config")
        .arg(f.config())
        .args(["--instance", &f.instance, "--iox-prefix", &f.prefix])
        .arg("--checkpoint")
        .arg(shipped_checkpoint())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let node = f.node();
    let control = node.publisher::<EpisodeControl>(WaitMode::Events).unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    let reset = |seq: u64, kind: ControllerKind| {
        EpisodeControl::new(seq, seq, EpisodeCommand::Reset, kind, 1, SCENARIO).unwrap()
    };
    // Until the agent has subscribed (the Reset is delivered to one subscriber).
    while control.send(&mut reset(1, ControllerKind::Ac2Mpc)).unwrap() == 0 {
        assert!(Instant::now() < deadline, "the agent did not subscribe");
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(1000));
    assert!(agent.try_wait().unwrap().is_none(), "the agent exited");
    control.send(&mut reset(2, ControllerKind::Ac3Mpc)).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    assert!(agent.try_wait().unwrap().is_none(), "the agent exited");
    // SAFETY: SIGTERM to the process this test started.
    unsafe {
        assert_eq!(libc::kill(agent.id() as i32, libc::SIGTERM), 0);
    }
    let status = agent.wait().unwrap();
    let mut err = String::new();
    agent
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    assert!(status.success(), "{status:?}: {err}");
    assert!(
        err.contains("ac3-agent: episode 1 refused (T3_V ac2mpc): ")
            && err.contains("observation layout mismatch"),
        "{err}"
    );
    assert!(!err.contains("episode 2 refused"), "{err}");
    // sd-daemon(3) warning priority, no time stamp of its own.
    assert!(
        err.lines()
            .any(|l| l.starts_with("<4>WARN ac3-agent: episode 1 refused (T3_V ac2mpc): ")),
        "{err}"
    );
    drop(control);
    drop(node);
    f.assert_clean();
}

/// Regression: the agent of an MPC-only episode publishes nothing, so the states it refused
/// never reached the summary (the services' counts travelled only inside actions and
/// commands). Its own report carries them.
#[test]
fn faults_seen_by_a_service_that_publishes_nothing_reach_the_summary() {
    let f = Fixture::new("silent", 300.0, 10_000);
    let node = f.node();
    let injector = Injector::new(&node);
    let mut watcher = Watcher::new(&node);
    let mut run = f.spawn_run_with(&["--controller", "mpc"]);
    let (mut next, mut forged) = (20, 0u64);
    for _ in 0..4 {
        // Spaced like the other injections (latest-value slots).
        let at = watcher.until_seq(&mut run, next);
        next = at.seq + 15;
        let mut state = at;
        state.hop = Hop::default();
        state.measured_speed_mps = f64::NAN;
        // Refused by the MPC's and the agent's validate(), whoever the accepted publisher.
        injector.states.send(&mut state).unwrap();
        forged += 1;
    }
    watcher.until_exit(&mut run);
    let (v, out) = common::summary_json(&mut run, TEST_LIMIT);
    assert_eq!(v["status"], "completed", "{out}");
    // Each forged state is refused by the MPC and by the agent, unless a service has not taken
    // it before the next forged one replaces it in the injector's latest-value slot (one per
    // publisher): the agent of an MPC-only episode is not in the loop, so nothing paces it
    // (seen once in a loaded test run: 7 of 8). The MPC alone can count at most `forged`: more
    // proves that the agent's count arrived.
    let rejected = v["rejected_messages"].as_u64().unwrap();
    assert!(rejected > forged && rejected <= 2 * forged, "{out}");
    assert_eq!(v["sequence_errors"], 0, "{out}");
    drop(watcher);
    drop(injector);
    drop(node);
    f.assert_clean();
}

/// The test as the launcher of hand-started services (and, with `a_rl`, as the agent: each
/// state is answered with that compensation). Returns the episode's summary.
fn drive_episode(f: &Fixture, controller: ControllerKind, a_rl: Option<f64>) -> RunSummary {
    let node = f.node();
    let control = node.publisher::<EpisodeControl>(WaitMode::Events).unwrap();
    let summaries: Subscriber<RunSummary> = node
        .subscriber(WaitSettings::new(WaitMode::Events))
        .unwrap();
    let states: Subscriber<PlantState> = node
        .subscriber(WaitSettings::new(WaitMode::Events))
        .unwrap();
    // The test's action publisher takes the topic's one slot: it is the agent.
    let actions = a_rl.map(|_| node.publisher::<AgentAction>(WaitMode::Events).unwrap());
    let state_monitor = node.monitor::<PlantState>(WaitMode::Events).unwrap();
    let command_monitor = node.monitor::<CommandMsg>(WaitMode::Events).unwrap();
    let mut bins = vec![PLANT, MPC];
    if a_rl.is_none() {
        bins.push(AGENT);
    }
    let mut children: Vec<Child> = bins.iter().map(|bin| spawn_service(f, bin)).collect();
    let message = |seq: u64, episode_id: u64, command: EpisodeCommand| {
        EpisodeControl::new(seq, episode_id, command, controller, 1, SCENARIO).unwrap()
    };
    let deadline = Instant::now() + TEST_LIMIT;
    let mut seq = 0;
    // Every service has its control subscriber (a probe of episode 0 reaches all) and its
    // data subscribers.
    loop {
        seq += 1;
        let delivered = control
            .send(&mut message(seq, 0, EpisodeCommand::Stop))
            .unwrap();
        let ready = delivered == children.len()
            && command_monitor.has_subscriber_of(children[0].id())
            && children[1..]
                .iter()
                .all(|c| state_monitor.has_subscriber_of(c.id()));
        if ready {
            break;
        }
        assert!(Instant::now() < deadline, "services did not start");
        std::thread::sleep(Duration::from_millis(20));
    }
    for command in [EpisodeCommand::Reset, EpisodeCommand::Start] {
        seq += 1;
        control.send(&mut message(seq, 1, command)).unwrap();
    }
    let summary = loop {
        assert!(Instant::now() < deadline, "no summary in time");
        if let (Some(a_rl), Some(actions)) = (a_rl, &actions) {
            while let Some(s) = states.try_receive().unwrap() {
                if s.episode_id == 1 && s.flags & PlantState::FLAG_TERMINAL == 0 {
                    let mut action = AgentAction {
                        seq: s.seq,
                        episode_id: s.episode_id,
                        sim_time_s: s.sim_time_s,
                        a_rl_cmd: a_rl,
                        flags: AgentAction::FLAG_VALID,
                        state_hop: s.hop,
                        ..Default::default()
                    };
                    actions.send(&mut action).unwrap();
                }
            }
        }
        if let Some(summary) = summaries.wait_for(Duration::from_millis(2)).unwrap()
            && summary.episode_id == 1
        {
            break summary;
        }
    };
    for child in &mut children {
        // SAFETY: SIGTERM to processes this test started.
        unsafe {
            assert_eq!(libc::kill(child.id() as i32, libc::SIGTERM), 0);
        }
        assert!(child.wait().unwrap().success(), "a service failed");
    }
    summary
}

/// An action inside the wire bound but far outside the controller's own (a_rl = 9 against
/// AC³MPC's 0.33), from the topic's accepted publisher: clamped by the controller, and every
/// clamp is counted in the run summary.
#[test]
fn clamped_agent_inputs_are_counted_in_the_summary() {
    let f = Fixture::new("clamp", 20.0, 2_000);
    let s = drive_episode(&f, ControllerKind::Ac3Mpc, Some(9.0));
    assert_eq!(s.status, RunStatus::Completed.to_wire(), "{s:?}");
    assert!(s.steps > 10, "{s:?}");
    // Every answered state was clamped; a state the test answered late is an MPC-only step.
    assert_eq!(s.clamped_inputs + s.agent_fallbacks, s.steps, "{s:?}");
    assert!(s.clamped_inputs > 0, "{s:?}");
    assert_eq!(s.flags, 0, "{s:?}");
    f.assert_clean();
}

/// A Reset the agent cannot serve (its checkpoint does not fit AC²MPC) is refused, the agent
/// stays up, and the run summary says so (not only the agent's log).
#[test]
fn a_reset_the_agent_refuses_is_reported_in_the_summary() {
    let f = Fixture::new("refsum", 5.0, 200);
    let s = drive_episode(&f, ControllerKind::Ac2Mpc, None);
    assert_eq!(s.flags, RunSummary::FLAG_AGENT_REFUSED, "{s:?}");
    // Without actions the MPC's misses end the episode in a safe stop.
    assert_eq!(s.status, RunStatus::SafeStop.to_wire(), "{s:?}");
    f.assert_clean();
}

/// One attack of the table below on a fresh run: its summary and output.
fn attack_run(
    f: &Fixture,
    attack: impl FnOnce(&Injector, &Publisher<EpisodeControl>, &mut Watcher, &mut Child),
) -> (serde_json::Value, String) {
    let node = f.node();
    let injector = Injector::new(&node);
    let control: Publisher<EpisodeControl> = intruder(&node);
    let mut watcher = Watcher::new(&node);
    let mut run = f.spawn_run(&[]);
    attack(&injector, &control, &mut watcher, &mut run);
    watcher.until_exit(&mut run);
    let result = common::summary_json(&mut run, TEST_LIMIT);
    drop(watcher);
    drop(control);
    drop(injector);
    drop(node);
    result
}

/// The attack table of docs/services.md ("Attacks from the same host"): each attack of this
/// file on its own run, with what it was counted as and whether the trajectory hash is the
/// clean run's. Prints the table; run with `--ignored --nocapture`.
#[test]
#[ignore = "prints the attack table of docs/services.md (about 2 min)"]
fn attack_table() {
    let f = Fixture::new("table", 300.0, 10_000);
    let mut clean = f.spawn_run(&[]);
    let (reference, _) = common::summary_json(&mut clean, TEST_LIMIT);
    let control_message = |seq, episode_id, command| {
        EpisodeControl::new(
            seq,
            episode_id,
            command,
            ControllerKind::Ac3Mpc,
            0,
            SCENARIO,
        )
        .unwrap()
    };
    type Attack = Box<dyn FnOnce(&Injector, &Publisher<EpisodeControl>, &mut Watcher, &mut Child)>;
    let attacks: Vec<(&str, Attack)> = vec![
        (
            "PlantState of episode 2^64-2",
            Box::new(|i, _, w, run| {
                let mut s = w.until_seq(run, 20);
                s.episode_id = u64::MAX - 1;
                s.hop = Hop::default();
                i.states.send_validated(&mut s).unwrap();
            }),
        ),
        (
            "20 full-throttle Commands, one per state",
            Box::new(|i, _, w, run| {
                let mut next = 20;
                for _ in 0..20 {
                    let s = w.until_seq(run, next);
                    let mut c = CommandMsg {
                        seq: s.seq,
                        episode_id: s.episode_id,
                        sim_time_s: s.sim_time_s,
                        throttle_brake: 1.0,
                        ..Default::default()
                    };
                    i.commands.send_validated(&mut c).unwrap();
                    next = s.seq + 1;
                }
            }),
        ),
        (
            "Stop of the running episode",
            Box::new(move |_, c, w, run| {
                let s = w.until_seq(run, 20);
                c.send_validated(&mut control_message(
                    1_000,
                    s.episode_id,
                    EpisodeCommand::Stop,
                ))
                .unwrap();
            }),
        ),
        (
            "Reset of the next episode",
            Box::new(move |_, c, w, run| {
                let s = w.until_seq(run, 20);
                c.send_validated(&mut control_message(
                    1_000,
                    s.episode_id + 1,
                    EpisodeCommand::Reset,
                ))
                .unwrap();
            }),
        ),
        (
            "AgentAction a_rl = 9 (wire bound 10, controller 0.33)",
            Box::new(|i, _, w, run| {
                let s = w.until_seq(run, 20);
                let mut a = AgentAction {
                    seq: s.seq + 1,
                    episode_id: s.episode_id,
                    sim_time_s: s.sim_time_s,
                    a_rl_cmd: 9.0,
                    flags: AgentAction::FLAG_VALID,
                    ..Default::default()
                };
                i.actions.send_validated(&mut a).unwrap();
            }),
        ),
        (
            "AgentAction a_rl = 90 (beyond the wire bound)",
            Box::new(|i, _, w, run| {
                let s = w.until_seq(run, 20);
                let mut a = AgentAction {
                    seq: s.seq + 1,
                    episode_id: s.episode_id,
                    sim_time_s: s.sim_time_s,
                    a_rl_cmd: 90.0,
                    flags: AgentAction::FLAG_VALID,
                    ..Default::default()
                };
                // Unvalidated send: the subscriber's validate() refuses it.
                i.actions.send(&mut a).unwrap();
            }),
        ),
    ];
    let row = |name: &str, v: &serde_json::Value, note: String| {
        format!(
            "| {name} | {} | {} | {} | {} | {note} |",
            v["rejected_messages"],
            v["sequence_errors"],
            v["clamped_inputs"],
            if v["trajectory_hash"] == reference["trajectory_hash"] {
                "unchanged"
            } else {
                "CHANGED"
            },
        )
    };
    let mut rows = Vec::new();
    for (name, attack) in attacks {
        let (v, out) = attack_run(&f, attack);
        assert_eq!(v["status"], "completed", "{name}: {out}");
        rows.push(row(name, &v, String::new()));
    }
    let mut second_exit = None;
    let (v, out) = attack_run(&f, |_, _, w, run| {
        w.until_seq(run, 10);
        let mut other = f.spawn_run(&[]);
        second_exit = common::finish(&mut other, TEST_LIMIT).0.code();
    });
    assert_eq!(v["status"], "completed", "{out}");
    rows.push(row(
        "second `ac3 run` on the instance",
        &v,
        format!("second run exit {second_exit:?}"),
    ));
    // The one a_rl = 9 that reaches the controller: from the accepted agent publisher.
    let g = Fixture::new("tclamp", 20.0, 2_000);
    let s = drive_episode(&g, ControllerKind::Ac3Mpc, Some(9.0));
    rows.push(format!(
        "| a_rl = 9 on every step from the accepted agent publisher | {} | {} | {} | n/a (the trajectory is the clamped one) | {} steps |",
        s.rejected_messages, s.sequence_errors, s.clamped_inputs, s.steps
    ));
    println!("| attack | rejected | sequence errors | clamped | trajectory hash | note |");
    println!("|---|---:|---:|---:|---|---|");
    for row in rows {
        println!("{row}");
    }
    f.assert_clean();
    g.assert_clean();
}
