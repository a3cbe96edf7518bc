//! Integration tests of the IPC layer: wire layout against docs/messages.md, validation,
//! sequence tracking, round trips across threads and processes, instance isolation, cleanup
//! after `kill -9`, no allocation per message, and no shared memory left behind.
//!
//! Cross-process tests re-execute this test binary with `AC3_IPC_TEST_CHILD` set; the
//! `child_process_entry` test then plays the child's role and exits.

mod common;
// Also compiled by the client tests, which use the rest of it.
#[allow(dead_code)]
mod wire_layouts;
use common::leftovers;
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::io::{BufRead, BufReader};
use std::mem::{offset_of, size_of};
use std::process::{Child, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use ac3mpc::ipc::messages::{STATE_SPEED, limits, scenario_name_bytes};
use ac3mpc::ipc::*;

// ---------------------------------------------------------------------------------------------
// Allocation counting (per thread, so parallel tests do not disturb each other).

struct CountingAllocator;

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

fn count_allocation() {
    let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
}

unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count_allocation();
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count_allocation();
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count_allocation();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

fn allocations() -> u64 {
    ALLOCATIONS.with(|c| c.get())
}

// ---------------------------------------------------------------------------------------------
// Test fixtures: unique instance names and iceoryx2 resource prefixes.

const CHILD_ROLE: &str = "AC3_IPC_TEST_CHILD";
const CHILD_INSTANCE: &str = "AC3_IPC_TEST_INSTANCE";
const CHILD_PREFIX: &str = "AC3_IPC_TEST_PREFIX";
const CHILD_MODE: &str = "AC3_IPC_TEST_MODE";
const TIMEOUT: Duration = Duration::from_secs(10);

struct Fixture {
    instance: InstanceName,
    prefix: String,
}

impl Fixture {
    fn new(tag: &str) -> Self {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let pid = std::process::id();
        Self {
            instance: InstanceName::new(&format!("{tag}-{pid}-{n}")).unwrap(),
            prefix: format!("ac3t{pid}x{n}_"),
        }
    }

    fn settings(&self, node_name: &str) -> IpcSettings {
        IpcSettings::new(self.instance.clone(), node_name)
            .with_resource_prefix(&self.prefix)
            .unwrap()
    }

    fn node(&self, node_name: &str) -> IpcNode {
        IpcNode::open(&self.settings(node_name)).unwrap()
    }

    /// Removes iceoryx2's persistent per-domain node counter of this test's private domain,
    /// then checks that nothing else of the domain is left.
    fn finish(self) {
        let config = self.settings("ac3-test").config.unwrap();
        // SAFETY: the domain (resource prefix) is unique to this test and its children, which
        // have all exited or been dropped.
        let removed =
            unsafe { iceoryx2::testing::remove_global_mgmt_segment::<IpcService>(&config) };
        assert!(removed.is_ok(), "{removed:?}");
        assert_no_leftovers(&self.prefix);
    }

    fn spawn_child(&self, role: &str, mode: WaitMode) -> Child {
        std::process::Command::new(std::env::current_exe().unwrap())
            .args([
                "--exact",
                "child_process_entry",
                "--nocapture",
                "--test-threads=1",
            ])
            .env(CHILD_ROLE, role)
            .env(CHILD_INSTANCE, self.instance.as_str())
            .env(CHILD_PREFIX, &self.prefix)
            .env(CHILD_MODE, mode.as_str())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap()
    }
}

fn assert_no_leftovers(prefix: &str) {
    let files = leftovers(prefix);
    assert!(
        files.is_empty(),
        "iceoryx2 resources left behind: {files:?}"
    );
}

fn wait_for_line(child: &mut Child, expected: &str) -> BufReader<std::process::ChildStdout> {
    let mut reader = BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    loop {
        line.clear();
        let n = reader.read_line(&mut line).unwrap();
        assert!(n > 0, "child exited before printing {expected:?}");
        if line.trim_end().ends_with(expected) {
            return reader;
        }
    }
}

fn valid_state(seq: u64) -> PlantState {
    PlantState {
        seq,
        episode_id: 1,
        sim_time_s: seq as f64 * 0.05,
        state: [1.0, 2.0, 0.1, 0.05, 3.0],
        measured_speed_mps: 3.0,
        accel_mps2: 0.2,
        distance_m: 10.0,
        ref_speed_mps: 3.5,
        ref_speed_horizon_mps: [3.5; HORIZON_POINTS],
        ..Default::default()
    }
}

/// The MPC's answer to `state`: echoes seq and episode, forwards the state hop.
fn answer(state: &PlantState) -> Command {
    Command {
        seq: state.seq,
        episode_id: state.episode_id,
        sim_time_s: state.sim_time_s,
        throttle_brake: 0.25,
        mpc_state_hop: state.hop,
        ..Default::default()
    }
}

/// The echo role: answers `count` PlantStates with Commands, then returns.
fn echo(node: &IpcNode, mode: WaitMode, count: u64, ready: impl FnOnce()) {
    let states = node
        .subscriber::<PlantState>(WaitSettings::new(mode))
        .unwrap();
    let commands = node.publisher::<Command>(mode).unwrap();
    ready();
    for _ in 0..count {
        let state = states
            .wait_for(TIMEOUT)
            .unwrap()
            .expect("no PlantState within the timeout");
        commands.send(&mut answer(&state)).unwrap();
    }
}

/// The plant side of a round trip: publishes `count` states and checks each answer.
fn drive(node: &IpcNode, mode: WaitMode, count: u64) {
    let states = node.publisher::<PlantState>(mode).unwrap();
    let commands = node.subscriber::<Command>(WaitSettings::new(mode)).unwrap();
    for seq in 0..count {
        let mut state = valid_state(seq);
        states.send(&mut state).unwrap();
        let command = commands
            .wait_for(TIMEOUT)
            .unwrap()
            .expect("no Command within the timeout");
        assert_eq!(command.seq, seq);
        assert_eq!(command.mpc_state_hop.publish_ns, state.hop.publish_ns);
        assert!(command.mpc_state_hop.receive_ns >= state.hop.publish_ns);
        assert!(command.hop.receive_ns >= command.hop.publish_ns);
        assert!(command.stage_latency_ns(Stage::EndToEnd) > 0);
    }
    let stats = commands.stats();
    assert_eq!(stats.accepted, count);
    assert_eq!(stats.rejected, 0);
}

// ---------------------------------------------------------------------------------------------
// Child roles.

#[test]
fn child_process_entry() {
    let Ok(role) = std::env::var(CHILD_ROLE) else {
        return; // A normal test run: nothing to do.
    };
    let fixture = Fixture {
        instance: InstanceName::new(&std::env::var(CHILD_INSTANCE).unwrap()).unwrap(),
        prefix: std::env::var(CHILD_PREFIX).unwrap(),
    };
    let mode: WaitMode = std::env::var(CHILD_MODE).unwrap().parse().unwrap();
    let node = fixture.node("ac3-test-child");
    match role.as_str() {
        "echo" => {
            let count: u64 = 50;
            echo(&node, mode, count, || println!("READY"));
        }
        "hold" => {
            // Create every topic's endpoints, publish once, then wait to be killed.
            let states = node.publisher::<PlantState>(mode).unwrap();
            let _commands = node.subscriber::<Command>(WaitSettings::new(mode)).unwrap();
            let _episode = node.publisher::<EpisodeControl>(mode).unwrap();
            states.send(&mut valid_state(0)).unwrap();
            println!("READY");
            std::thread::sleep(Duration::from_secs(60));
            panic!("hold child was not killed");
        }
        "publish" => {
            // Publish a state every millisecond until killed.
            let states = node.publisher::<PlantState>(mode).unwrap();
            for seq in 0..30_000 {
                states.send(&mut valid_state(seq)).unwrap();
                if seq == 0 {
                    println!("READY");
                }
                std::thread::sleep(Duration::from_millis(1));
            }
            panic!("publish child was not killed");
        }
        other => panic!("unknown child role {other}"),
    }
}

// ---------------------------------------------------------------------------------------------
// Layout: docs/messages.md against the Rust definitions.

#[derive(Debug, PartialEq, Eq, Clone)]
struct Row {
    field: String,
    offset: usize,
    size: usize,
}

/// The messages of the code, in order, from the one field table of `wire_layouts`.
fn code_layouts() -> Vec<(&'static str, usize, usize, Vec<Row>)> {
    wire_layouts::rust_layouts_in_order()
        .into_iter()
        .map(|(name, layout)| {
            let rows = layout
                .fields
                .into_iter()
                .map(|(field, offset, size)| Row {
                    field,
                    offset,
                    size,
                })
                .collect();
            (name, layout.size, layout.align, rows)
        })
        .collect()
}

/// Parses the `### <Message>` sections of docs/messages.md: size, alignment and field rows.
fn doc_layouts() -> Vec<(String, usize, usize, Vec<Row>)> {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/messages.md"))
        .expect("docs/messages.md");
    let mut out: Vec<(String, usize, usize, Vec<Row>)> = Vec::new();
    let mut in_layouts = false;
    for line in text.lines() {
        if line.starts_with("## ") {
            in_layouts = line.trim() == "## Layouts";
            continue;
        }
        if !in_layouts {
            continue;
        }
        if let Some(name) = line.strip_prefix("### ") {
            out.push((name.trim().to_string(), 0, 0, Vec::new()));
        } else if let Some(rest) = line.split("Size: ").nth(1) {
            let last = out.last_mut().expect("Size line before a section");
            let number = |s: &str| -> usize {
                s.chars()
                    .take_while(|c| c.is_ascii_digit())
                    .collect::<String>()
                    .parse()
                    .unwrap()
            };
            last.1 = number(rest);
            last.2 = number(rest.split("alignment: ").nth(1).expect("alignment"));
        } else if line.starts_with('|') {
            let cells: Vec<&str> = line.split('|').map(str::trim).collect();
            if let (Ok(offset), Ok(size)) = (cells[1].parse(), cells[2].parse()) {
                out.last_mut().expect("row before a section").3.push(Row {
                    field: cells[3].trim_matches('`').to_string(),
                    offset,
                    size,
                });
            }
        }
    }
    out
}

#[test]
fn documented_layout_matches_the_code() {
    let code = code_layouts();
    let docs = doc_layouts();
    assert_eq!(
        docs.iter().map(|d| d.0.as_str()).collect::<Vec<_>>(),
        code.iter().map(|c| c.0).collect::<Vec<_>>(),
        "message sections of docs/messages.md"
    );
    for ((name, size, align, rows), (_, doc_size, doc_align, doc_rows)) in code.iter().zip(&docs) {
        assert_eq!(doc_size, size, "{name}: documented size");
        assert_eq!(doc_align, align, "{name}: documented alignment");
        assert_eq!(doc_rows, rows, "{name}: documented fields");
        // No implicit padding: the fields tile the struct exactly.
        let mut end = 0;
        for row in rows {
            assert_eq!(
                row.offset, end,
                "{name}.{}: gap before the field",
                row.field
            );
            end = row.offset + row.size;
        }
        assert_eq!(end, *size, "{name}: trailing padding");
    }
}

#[test]
fn layout_offsets_are_fixed() {
    // Spot checks independent of the docs, so that an accidental reordering that is also
    // copied into the docs still fails here.
    assert_eq!(size_of::<PlantState>(), 288);
    assert_eq!(offset_of!(PlantState, ref_speed_horizon_mps), 96);
    assert_eq!(offset_of!(PlantState, hop.publish_ns), 272);
    assert_eq!(size_of::<AgentAction>(), 96);
    assert_eq!(offset_of!(AgentAction, a_rl_cmd), 24);
    assert_eq!(size_of::<MpcPlan>(), 592);
    assert_eq!(offset_of!(MpcPlan, u_horizon), 40);
    assert_eq!(offset_of!(MpcPlan, speed_horizon_mps), 360);
    assert_eq!(size_of::<Command>(), 136);
    assert_eq!(offset_of!(Command, throttle_brake), 24);
    assert_eq!(offset_of!(Command, upstream_rejected), 64);
    assert_eq!(offset_of!(Command, hop.receive_ns), 128);
    assert_eq!(size_of::<EpisodeControl>(), 80);
    assert_eq!(offset_of!(EpisodeControl, scenario), 32);
    assert_eq!(size_of::<RunSummary>(), 512);
    assert_eq!(offset_of!(RunSummary, clamped_inputs), 96);
    assert_eq!(offset_of!(RunSummary, flags), 120);
    assert_eq!(offset_of!(RunSummary, latency_ns), 160);
    assert_eq!(size_of::<MpcReport>(), 104);
    assert_eq!(size_of::<AgentReport>(), 104);
    assert_eq!(offset_of!(MpcReport, pid), 80);
    for align in [
        align_of::<PlantState>(),
        align_of::<AgentAction>(),
        align_of::<MpcPlan>(),
        align_of::<Command>(),
        align_of::<EpisodeControl>(),
        align_of::<RunSummary>(),
    ] {
        assert_eq!(align, 8);
    }
    assert_eq!(MPC_HORIZON, 20);
    assert_eq!(HORIZON_POINTS, 21);
}

#[test]
fn documented_type_names_match_the_code() {
    use iceoryx2::prelude::ZeroCopySend;
    fn name<T: ZeroCopySend>() -> &'static str {
        // SAFETY: reads the type name the derive generated; no other requirement.
        unsafe { <T as ZeroCopySend>::type_name() }
    }
    let code = [
        ("PlantState", name::<PlantState>()),
        ("AgentAction", name::<AgentAction>()),
        ("MpcPlan", name::<MpcPlan>()),
        ("Command", name::<Command>()),
        ("EpisodeControl", name::<EpisodeControl>()),
        ("RunSummary", name::<RunSummary>()),
        ("ServiceReport", name::<MpcReport>()),
        ("ServiceReport", name::<AgentReport>()),
    ];
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/messages.md"))
        .expect("docs/messages.md");
    for (message, type_name) in code {
        let line = format!("### {message}\n\nType name `{type_name}`.");
        assert!(
            text.contains(&line),
            "docs/messages.md must document {message} as `{type_name}`"
        );
    }
}

// ---------------------------------------------------------------------------------------------
// Validation.

fn valid_action() -> AgentAction {
    AgentAction {
        seq: 3,
        episode_id: 1,
        sim_time_s: 0.15,
        a_rl_cmd: -0.4,
        lambda_cmd_per_s: 1.0,
        compute_time_ns: 30_000,
        flags: AgentAction::FLAG_VALID,
        ..Default::default()
    }
}

fn valid_plan() -> MpcPlan {
    MpcPlan {
        seq: 3,
        episode_id: 1,
        sim_time_s: 0.15,
        u_mpc: [0.5, -0.1],
        u_horizon: [[0.5, -0.1]; MPC_HORIZON],
        speed_horizon_mps: [3.0; HORIZON_POINTS],
        solve_time_ns: 200_000,
        iterations: 8,
        status: PlanStatus::Solved.to_wire(),
        ..Default::default()
    }
}

fn valid_command() -> Command {
    Command {
        seq: 3,
        episode_id: 1,
        sim_time_s: 0.15,
        throttle_brake: -0.3,
        steer_rate_radps: 0.2,
        a_mpc_cmd: 0.5,
        a_rl_cmd: -0.4,
        flags: Command::FLAG_SATURATED,
        ..Default::default()
    }
}

fn valid_episode() -> EpisodeControl {
    EpisodeControl::new(
        1,
        1,
        EpisodeCommand::Reset,
        ControllerKind::Ac3Mpc,
        42,
        "T3_V",
    )
    .unwrap()
}

fn valid_summary() -> RunSummary {
    RunSummary {
        seq: 1,
        episode_id: 1,
        sim_time_s: 60.0,
        steps: 1200,
        rms_speed_error_mps: 0.3,
        mean_abs_jerk_mps3: 1.2,
        agent_fallbacks: 2,
        controller: ControllerKind::Ac3Mpc.to_wire(),
        status: RunStatus::Completed.to_wire(),
        scenario: scenario_name_bytes("T3_V").unwrap(),
        latency_ns: [[10, 20, 30, 40, 50, 60]; STAGE_COUNT],
        latency_count: [1200; STAGE_COUNT],
        ..Default::default()
    }
}

/// Asserts that `mutate(valid)` is rejected with an error naming `field` (and `index`).
fn assert_rejects<M: Message>(valid: M, field: &str, index: Option<u16>, mutate: impl Fn(&mut M)) {
    valid.validate().expect("the baseline message is valid");
    let mut bad = valid;
    mutate(&mut bad);
    let err = bad
        .validate()
        .expect_err(&format!("a bad {field} must be rejected"));
    assert_eq!(err.field().name, field, "{err}");
    assert_eq!(err.field().index, index, "{err}");
    assert!(err.to_string().contains(field), "{err}");
}

macro_rules! rejects_non_finite_and_out_of_range {
    ($valid:expr, $($field:ident $([$i:expr])? => $too_big:expr),+ $(,)?) => {$(
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, $too_big] {
            let index: Option<u16> = None $(.or(Some($i as u16)))?;
            assert_rejects($valid, stringify!($field), index, |m| m.$field $([$i])? = bad);
        }
    )+};
}

#[test]
fn plant_state_validation() {
    let v = valid_state(3);
    rejects_non_finite_and_out_of_range!(v,
        sim_time_s => -1.0,
        measured_speed_mps => 2.0 * limits::SPEED_MAX_MPS,
        accel_mps2 => -2.0 * limits::ACCEL_MAX_MPS2,
        distance_m => -1.0,
        ref_speed_mps => -0.5,
    );
    rejects_non_finite_and_out_of_range!(v,
        state[0] => 2.0 * limits::POSITION_MAX_M,
        state[3] => 2.0,
        state[4] => 101.0,
        ref_speed_horizon_mps[20] => 1.0e3,
    );
    assert_rejects(v, "flags", None, |m| m.flags = 1 << 31);
    assert_rejects(v, "reserved", None, |m| m.reserved = 7);
    assert_rejects(v, "hop", None, |m| {
        m.hop = Hop {
            publish_ns: 10,
            receive_ns: 5,
        }
    });
    let mut ok = v;
    ok.flags = PlantState::FLAG_TERMINAL | PlantState::FLAG_RESET;
    ok.validate().unwrap();
}

#[test]
fn agent_action_validation() {
    let v = valid_action();
    rejects_non_finite_and_out_of_range!(v,
        sim_time_s => -0.1,
        a_rl_cmd => 1.0e3,
        lambda_cmd_per_s => -1.0e5,
    );
    assert_rejects(v, "compute_time_ns", None, |m| m.compute_time_ns = u64::MAX);
    assert_rejects(v, "flags", None, |m| m.flags = 0x100);
    assert_rejects(v, "flags", None, |m| {
        m.flags = AgentAction::FLAG_VALID | AgentAction::FLAG_FALLBACK
    });
    assert_rejects(v, "state_hop", None, |m| {
        m.state_hop = Hop {
            publish_ns: 9,
            receive_ns: 1,
        }
    });
}

#[test]
fn mpc_plan_validation() {
    let v = valid_plan();
    rejects_non_finite_and_out_of_range!(v,
        sim_time_s => -5.0,
        u_mpc[0] => 500.0,
        u_mpc[1] => -50.0,
        speed_horizon_mps[7] => 1.0e3,
    );
    for bad in [f64::NAN, f64::INFINITY, 1.0e3] {
        assert_rejects(v, "u_horizon", Some(2 * 19), |m| m.u_horizon[19][0] = bad);
        assert_rejects(v, "u_horizon", Some(2 * 4 + 1), |m| m.u_horizon[4][1] = bad);
    }
    assert_rejects(v, "status", None, |m| m.status = 99);
    assert_rejects(v, "iterations", None, |m| m.iterations = u32::MAX);
    assert_rejects(v, "solve_time_ns", None, |m| m.solve_time_ns = u64::MAX);
}

#[test]
fn command_validation() {
    let v = valid_command();
    rejects_non_finite_and_out_of_range!(v,
        sim_time_s => -1.0,
        throttle_brake => 1.5,
        steer_rate_radps => 11.0,
        a_mpc_cmd => 101.0,
        a_rl_cmd => -101.0,
    );
    assert_rejects(v, "flags", None, |m| m.flags = 0x20);
    assert_rejects(v, "flags", None, |m| m.flags = Command::FLAG_AGENT_ABSENT);
    assert_rejects(v, "reserved", None, |m| m.reserved = 1);
    let mut absent = v;
    absent.flags = Command::FLAG_AGENT_FALLBACK | Command::FLAG_AGENT_ABSENT;
    absent.validate().unwrap();
    let mut edge = v;
    edge.throttle_brake = -1.0;
    edge.validate().unwrap();
}

#[test]
fn episode_control_validation() {
    let v = valid_episode();
    assert_eq!(v.scenario_name(), Ok("T3_V"));
    assert_rejects(v, "command", None, |m| m.command = 0);
    assert_rejects(v, "command", None, |m| m.command = 9);
    assert_rejects(v, "controller", None, |m| m.controller = 5);
    let mut dob = v;
    dob.controller = ControllerKind::MpcDob.to_wire();
    dob.validate().unwrap();
    assert_eq!(dob.controller_kind(), Ok(ControllerKind::MpcDob));
    assert_rejects(v, "scenario", None, |m| m.scenario = [0; SCENARIO_NAME_LEN]);
    assert_rejects(v, "scenario", None, |m| m.scenario[2] = b' ');
    assert_rejects(v, "scenario", None, |m| {
        m.scenario = [b'a'; SCENARIO_NAME_LEN]
    });
    // Start and Stop do not need a scenario.
    let mut stop = v;
    stop.command = EpisodeCommand::Stop.to_wire();
    stop.scenario = [0; SCENARIO_NAME_LEN];
    stop.validate().unwrap();
    assert!(
        EpisodeControl::new(1, 1, EpisodeCommand::Reset, ControllerKind::Mpc, 0, "a b").is_err()
    );
}

#[test]
fn run_summary_validation() {
    let v = valid_summary();
    rejects_non_finite_and_out_of_range!(v,
        sim_time_s => -1.0,
        rms_speed_error_mps => -0.1,
        mean_abs_jerk_mps3 => -1.0,
    );
    assert_rejects(v, "agent_fallbacks", None, |m| {
        m.agent_fallbacks = m.steps + 1
    });
    assert_rejects(v, "deadline_misses", None, |m| {
        m.deadline_misses = m.steps + 1
    });
    assert_rejects(v, "status", None, |m| m.status = 17);
    assert_rejects(v, "latency_ns", Some(3), |m| {
        m.latency_ns[3] = [5, 4, 6, 7, 8, 9]
    });
    assert_rejects(v, "scenario", None, |m| m.scenario = [0; SCENARIO_NAME_LEN]);
}

#[test]
fn zeroed_messages_are_rejected_where_zero_is_meaningless() {
    // A zeroed EpisodeControl (command 0) must never start anything.
    assert!(EpisodeControl::default().validate().is_err());
    // Zeroed data messages are physically valid (vehicle at rest at the origin).
    PlantState::default().validate().unwrap();
    Command::default().validate().unwrap();
}

// ---------------------------------------------------------------------------------------------
// Channels.

#[test]
fn subscriber_detects_gaps_drops_stale_and_rejects_invalid() {
    let fixture = Fixture::new("seq");
    {
        let node = fixture.node("ac3-test");
        let publisher = node.publisher::<PlantState>(WaitMode::Events).unwrap();
        let subscriber = node
            .subscriber::<PlantState>(WaitSettings::default())
            .unwrap();
        let expect = |seq: u64, accepted: bool| {
            publisher.send(&mut valid_state(seq)).unwrap();
            let got = subscriber.try_receive().unwrap();
            assert_eq!(got.map(|s| s.seq), accepted.then_some(seq), "seq {seq}");
        };
        expect(0, true);
        expect(1, true);
        expect(4, true); // gap of 2, still used
        expect(4, false); // duplicate
        expect(2, false); // reordered
        expect(5, true);
        let mut bad = valid_state(6);
        bad.state[STATE_SPEED] = f64::NAN;
        publisher.send(&mut bad).unwrap();
        assert_eq!(subscriber.try_receive().unwrap(), None);
        // A validated send refuses to publish the same message at all.
        assert!(matches!(
            publisher.send_validated(&mut bad),
            Err(IpcError::Invalid(_))
        ));
        let stats = subscriber.stats();
        assert_eq!(stats.accepted, 4);
        assert_eq!(stats.rejected, 1);
        assert_eq!(stats.last_rejection.unwrap().field().name, "state");
        assert_eq!(stats.sequence.gaps, 1);
        assert_eq!(stats.sequence.missing, 2);
        assert_eq!(stats.sequence.duplicates, 1);
        assert_eq!(stats.sequence.reordered, 1);
        // After a reset (publisher restart), counting starts over.
        subscriber.reset_sequence();
        expect(0, true);
    }
    fixture.finish();
}

/// A state of episode `episode_id`, step `seq`.
fn state_of(episode_id: u64, seq: u64) -> PlantState {
    PlantState {
        episode_id,
        ..valid_state(seq)
    }
}

fn control(seq: u64, episode_id: u64, command: EpisodeCommand) -> EpisodeControl {
    EpisodeControl::new(seq, episode_id, command, ControllerKind::Mpc, 1, "T3_V").unwrap()
}

#[test]
fn one_forged_future_message_cannot_wedge_a_stream() {
    // Regression: one state with episode 2^64 − 2 became the tracker's reference and every
    // genuine state after it was dropped as stale, uncounted as an error.
    let fixture = Fixture::new("wedge");
    {
        let node = fixture.node("ac3-test");
        let publisher = node.publisher::<PlantState>(WaitMode::Events).unwrap();
        let subscriber = node
            .subscriber::<PlantState>(WaitSettings::default())
            .unwrap();
        let send = |episode: u64, seq: u64| {
            publisher.send(&mut state_of(episode, seq)).unwrap();
            subscriber
                .try_receive()
                .unwrap()
                .map(|s| (s.episode_id, s.seq))
        };
        assert_eq!(send(1, 0), Some((1, 0)));
        assert_eq!(send(u64::MAX - 1, 0), None);
        assert_eq!(send(1, 100_001), None);
        assert_eq!(send(1, 1), Some((1, 1)));
        assert_eq!(send(2, 0), Some((2, 0)));
        assert_eq!(subscriber.stats().sequence.jumps, 2);
        assert_eq!(InputFaults::of(&subscriber).sequence_errors, 2);
    }
    fixture.finish();
}

#[test]
fn an_accepted_reset_restarts_every_data_stream_also_for_a_restarted_client() {
    let fixture = Fixture::new("reset");
    {
        let service = fixture.node("ac3-test-service");
        let control_sub = service
            .subscriber::<EpisodeControl>(WaitSettings::default())
            .unwrap();
        let states = service
            .subscriber::<PlantState>(WaitSettings::default())
            .unwrap();
        let plant = fixture.node("ac3-test-plant");
        let state_pub = plant.publisher::<PlantState>(WaitMode::Events).unwrap();
        let send_state = |episode: u64, seq: u64| {
            state_pub.send(&mut state_of(episode, seq)).unwrap();
            states.try_receive().unwrap().map(|s| (s.episode_id, s.seq))
        };
        let receive_control = || {
            control_sub
                .try_receive()
                .unwrap()
                .map(|c| (c.episode_id, c.episode_command().unwrap()))
        };
        {
            // The first client ran up to episode 5.
            let client = fixture.node("ac3-test-client-1");
            let control_pub = client
                .publisher::<EpisodeControl>(WaitMode::Events)
                .unwrap();
            control_pub
                .send(&mut control(40, 5, EpisodeCommand::Reset))
                .unwrap();
            assert_eq!(receive_control(), Some((5, EpisodeCommand::Reset)));
            assert_eq!(send_state(5, 0), Some((5, 0)));
            assert_eq!(send_state(5, 1), Some((5, 1)));
        }
        // A restarted client numbers its control messages and episodes from 1 again.
        let client = fixture.node("ac3-test-client-2");
        let control_pub = client
            .publisher::<EpisodeControl>(WaitMode::Events)
            .unwrap();
        control_pub
            .send(&mut control(1, 0, EpisodeCommand::Stop))
            .unwrap();
        assert_eq!(receive_control(), Some((0, EpisodeCommand::Stop)));
        control_pub
            .send(&mut control(2, 1, EpisodeCommand::Reset))
            .unwrap();
        assert_eq!(receive_control(), Some((1, EpisodeCommand::Reset)));
        // The state subscriber follows the Reset it never saw itself: episode 1 starts over,
        // a late state of episode 5 is a leftover (dropped, not an error), and the jump bound
        // counts from the Reset's episode.
        assert_eq!(send_state(5, 8), None);
        assert_eq!(send_state(u64::MAX - 1, 0), None);
        assert_eq!(send_state(1, 0), Some((1, 0)));
        assert_eq!(send_state(1, 1), Some((1, 1)));
        let faults = InputFaults::of(&states);
        assert_eq!(faults.sequence_errors, 1, "{:?}", states.stats());
        assert_eq!(
            InputFaults::of(&control_sub),
            InputFaults::default(),
            "{:?}",
            control_sub.stats()
        );
    }
    fixture.finish();
}

#[test]
fn a_topic_has_one_publisher_and_its_subscribers_drop_any_other() {
    let fixture = Fixture::new("ident");
    {
        let owner_node = fixture.node("ac3-test-owner");
        let intruder_node = fixture.node("ac3-test-intruder");
        // With the shipped sizing a second publisher cannot even join.
        let owner = owner_node.publisher::<Command>(WaitMode::Events).unwrap();
        assert!(matches!(
            intruder_node.publisher::<Command>(WaitMode::Events),
            Err(IpcError::PublisherTaken { .. })
        ));
        drop(owner);
        // A topic created by someone else with a spare slot.
        let settings = ChannelSettings {
            max_publishers: 2,
            ..ChannelSettings::for_topic(Topic::Command)
        };
        let intruder = intruder_node
            .publisher_with_settings::<Command>(WaitMode::Events, settings)
            .unwrap();
        let owner = owner_node.publisher::<Command>(WaitMode::Events).unwrap();
        let subscriber = owner_node
            .subscriber::<Command>(WaitSettings::default())
            .unwrap();
        let command = |seq: u64| Command {
            seq,
            episode_id: 1,
            ..Default::default()
        };
        owner.send(&mut command(0)).unwrap();
        assert_eq!(subscriber.try_receive().unwrap().map(|c| c.seq), Some(0));
        // Forged answers, in order or far ahead, are dropped while the owner is there.
        intruder.send(&mut command(1)).unwrap();
        intruder.send(&mut command(100_000)).unwrap();
        owner.send(&mut command(1)).unwrap();
        let mut got = Vec::new();
        while let Some(c) = subscriber.try_receive().unwrap() {
            got.push(c.seq);
        }
        assert_eq!(got, [1]);
        let stats = subscriber.stats();
        assert!(
            stats.foreign >= 1 && stats.rejected == stats.foreign,
            "{stats:?}"
        );
        assert_eq!(InputFaults::of(&subscriber).sequence_errors, 0);
        // The owner leaves (a restarted process): its successor is accepted, counting afresh.
        drop(owner);
        intruder.send(&mut command(0)).unwrap();
        assert_eq!(subscriber.try_receive().unwrap().map(|c| c.seq), Some(0));
    }
    fixture.finish();
}

#[test]
fn latest_value_channel_keeps_only_the_newest_sample() {
    let fixture = Fixture::new("latest");
    {
        let node = fixture.node("ac3-test");
        let publisher = node.publisher::<Command>(WaitMode::Events).unwrap();
        let subscriber = node.subscriber::<Command>(WaitSettings::default()).unwrap();
        for seq in 0..5 {
            publisher
                .send(&mut Command {
                    seq,
                    ..valid_command()
                })
                .unwrap();
        }
        let latest = subscriber.try_receive_latest().unwrap().unwrap();
        assert_eq!(latest.seq, 4);
        assert_eq!(subscriber.try_receive().unwrap(), None);
    }
    fixture.finish();
}

#[test]
fn round_trip_across_two_threads_in_every_wait_mode() {
    for mode in WaitMode::ALL {
        let fixture = Fixture::new("threads");
        std::thread::scope(|s| {
            let (ready_tx, ready_rx) = std::sync::mpsc::channel();
            let echo_fixture = &fixture;
            s.spawn(move || {
                let node = echo_fixture.node("ac3-test-echo");
                echo(&node, mode, 100, || ready_tx.send(()).unwrap());
            });
            ready_rx.recv_timeout(TIMEOUT).unwrap();
            let node = fixture.node("ac3-test-drive");
            drive(&node, mode, 100);
        });
        fixture.finish();
    }
}

#[test]
fn wait_returns_none_at_the_deadline() {
    let fixture = Fixture::new("deadline");
    {
        let node = fixture.node("ac3-test");
        for mode in WaitMode::ALL {
            let subscriber = node
                .subscriber::<AgentAction>(WaitSettings::new(mode))
                .unwrap();
            let started = Instant::now();
            assert_eq!(
                subscriber.wait_for(Duration::from_millis(20)).unwrap(),
                None
            );
            assert!(started.elapsed() >= Duration::from_millis(20), "{mode}");
            drop(subscriber);
        }
    }
    fixture.finish();
}

/// `Waiter::wait_in_window` (the bridge's export of a periodic topic): it blocks on the event
/// before the window, polls only inside it, blocks again after it, and returns at the deadline.
/// Only lower bounds on time are asserted (a stalled vCPU delays, never hastens, a wake-up).
#[test]
fn wait_in_window_polls_only_inside_its_window_and_wakes_on_an_event_outside_it() {
    let fixture = Fixture::new("window");
    {
        let node = fixture.node("ac3-test");
        let subscriber = node
            .subscriber::<AgentAction>(WaitSettings::new(WaitMode::Events))
            .unwrap();
        // Nothing is sent: polls at the start, in [spin_from, spin_end], at the deadline.
        let start = Instant::now();
        let (spin_from, spin_end, deadline) = (
            start + Duration::from_millis(50),
            start + Duration::from_millis(250),
            start + Duration::from_millis(300),
        );
        let mut polls = Vec::with_capacity(1 << 16);
        let got = subscriber
            .waiter()
            .wait_in_window(spin_from, spin_end, deadline, || {
                if polls.len() < polls.capacity() {
                    polls.push(Instant::now());
                }
                subscriber.try_receive()
            })
            .unwrap();
        assert_eq!(got, None);
        assert!(Instant::now() >= deadline);
        assert!(polls.len() >= 3, "{} polls", polls.len());
        // No poll between the first one and the window: the wait blocked on the event.
        assert!(
            polls[1] >= spin_from,
            "polled {:?} before the window",
            polls[1] - start
        );
        let in_window = polls
            .iter()
            .filter(|&&t| t >= spin_from && t <= spin_end)
            .count();
        assert!(in_window >= 2, "{in_window} polls in the window");
        // After the window (allowing a poll that had begun in it) only the one at the deadline.
        let after = spin_end + Duration::from_millis(20);
        assert!(
            polls.iter().all(|&t| t <= after || t >= deadline),
            "polled between the window and the deadline"
        );

        // A sample sent before the window is taken on its event, long before the window opens.
        // (The sender's ports live until the sample was taken: a departed publisher's samples
        // go with it.)
        let start = Instant::now();
        std::thread::scope(|s| {
            let sender_fixture = &fixture;
            let (taken_tx, taken_rx) = std::sync::mpsc::channel::<()>();
            let sender = s.spawn(move || {
                let node = sender_fixture.node("ac3-test-sender");
                let publisher = node.publisher::<AgentAction>(WaitMode::Events).unwrap();
                std::thread::sleep(Duration::from_millis(20));
                publisher.send(&mut valid_action()).unwrap();
                let _ = taken_rx.recv_timeout(TIMEOUT);
            });
            let got = subscriber
                .waiter()
                .wait_in_window(
                    start + Duration::from_millis(2_000),
                    start + Duration::from_millis(2_100),
                    start + Duration::from_millis(3_000),
                    || subscriber.try_receive(),
                )
                .unwrap();
            let waited = start.elapsed();
            taken_tx.send(()).unwrap();
            sender.join().unwrap();
            assert!(got.is_some(), "{:?}", subscriber.stats());
            assert!(
                waited >= Duration::from_millis(20) && waited < Duration::from_millis(2_000),
                "{waited:?}"
            );
        });

        // Without a listener (spin mode) it is `wait_until`: None at the deadline.
        let spinning = node
            .subscriber::<Command>(WaitSettings::new(WaitMode::Spin))
            .unwrap();
        let start = Instant::now();
        let deadline = start + Duration::from_millis(30);
        let got = spinning
            .waiter()
            .wait_in_window(start, start, deadline, || spinning.try_receive())
            .unwrap();
        assert_eq!(got, None);
        assert!(Instant::now() >= deadline);
    }
    fixture.finish();
}

#[test]
fn spin_endpoints_cannot_be_mixed_with_notifying_ones() {
    let fixture = Fixture::new("mixed");
    {
        let node = fixture.node("ac3-test");
        let _subscriber = node
            .subscriber::<PlantState>(WaitSettings::new(WaitMode::Events))
            .unwrap();
        let err = node
            .publisher::<PlantState>(WaitMode::Spin)
            .expect_err("spin publisher next to an events subscriber");
        let text = err.to_string();
        assert!(text.contains("incompatible"), "{text}");
        assert!(text.contains("plant_state/event"), "{text}");
        // events and hybrid mix.
        node.publisher::<PlantState>(WaitMode::Hybrid).unwrap();
    }
    fixture.finish();
}

#[test]
fn two_instances_do_not_interfere() {
    let a = Fixture::new("a");
    let b = Fixture {
        instance: InstanceName::new(&format!("b{}", &a.instance.as_str()[1..])).unwrap(),
        prefix: a.prefix.clone(), // the same iceoryx2 resources root: only the names differ
    };
    {
        let node_a = a.node("ac3-test-a");
        let node_b = b.node("ac3-test-b");
        let pub_a = node_a.publisher::<PlantState>(WaitMode::Events).unwrap();
        let pub_b = node_b.publisher::<PlantState>(WaitMode::Events).unwrap();
        let sub_a = node_a
            .subscriber::<PlantState>(WaitSettings::default())
            .unwrap();
        let sub_b = node_b
            .subscriber::<PlantState>(WaitSettings::default())
            .unwrap();
        assert_ne!(pub_a.names().data.as_str(), pub_b.names().data.as_str());
        let mut sa = valid_state(1);
        sa.distance_m = 111.0;
        let mut sb = valid_state(2);
        sb.distance_m = 222.0;
        pub_a.send(&mut sa).unwrap();
        pub_b.send(&mut sb).unwrap();
        let got_a = sub_a.wait_for(TIMEOUT).unwrap().unwrap();
        let got_b = sub_b.wait_for(TIMEOUT).unwrap().unwrap();
        assert_eq!((got_a.seq, got_a.distance_m), (1, 111.0));
        assert_eq!((got_b.seq, got_b.distance_m), (2, 222.0));
        assert_eq!(sub_a.try_receive().unwrap(), None);
        assert_eq!(sub_b.try_receive().unwrap(), None);
        // a's event does not wake b.
        pub_a.send(&mut valid_state(3)).unwrap();
        assert_eq!(sub_b.wait_for(Duration::from_millis(20)).unwrap(), None);
        assert_eq!(sub_a.wait_for(TIMEOUT).unwrap().unwrap().seq, 3);
    }
    a.finish();
}

#[test]
fn round_trip_across_two_processes() {
    for mode in [WaitMode::Events, WaitMode::Hybrid] {
        let fixture = Fixture::new("procs");
        {
            let mut child = fixture.spawn_child("echo", mode);
            let _stdout = wait_for_line(&mut child, "READY");
            let node = fixture.node("ac3-test-drive");
            drive(&node, mode, 50);
            let status = child.wait().unwrap();
            assert!(status.success(), "echo child failed: {status}");
        }
        fixture.finish();
    }
}

#[test]
fn stale_resources_of_a_killed_process_are_cleaned_and_a_restart_succeeds() {
    let fixture = Fixture::new("kill");
    {
        let mut child = fixture.spawn_child("hold", WaitMode::Events);
        let _stdout = wait_for_line(&mut child, "READY");
        assert!(
            !leftovers(&fixture.prefix).is_empty(),
            "the child should have created iceoryx2 resources"
        );
        child.kill().unwrap(); // SIGKILL: no destructor runs in the child
        child.wait().unwrap();

        // A restarted process cleans up the dead node at start ...
        let node = fixture.node("ac3-test-restart");
        assert!(
            node.startup_cleanup().cleaned >= 1,
            "{:?}",
            node.startup_cleanup()
        );
        assert_eq!(node.startup_cleanup().failed, 0);
        // ... after which the dead process's services are gone: creating them anew (not
        // opening) succeeds ...
        let raw = node.iceoryx2_node();
        let names = TopicNames::new(&fixture.instance, Topic::PlantState).unwrap();
        raw.service_builder(&names.data)
            .publish_subscribe::<PlantState>()
            .create()
            .unwrap_or_else(|e| panic!("plant_state service still exists: {e:?}"));
        for topic in [Topic::PlantState, Topic::Command, Topic::Episode] {
            let names = TopicNames::new(&fixture.instance, topic).unwrap();
            raw.service_builder(&names.event)
                .event()
                .create()
                .unwrap_or_else(|e| panic!("{topic} event service still exists: {e:?}"));
        }
        // ... and the full set of endpoints works again.
        let states = node.publisher::<PlantState>(WaitMode::Events).unwrap();
        let commands = node
            .subscriber::<PlantState>(WaitSettings::default())
            .unwrap();
        states.send(&mut valid_state(0)).unwrap();
        assert_eq!(commands.wait_for(TIMEOUT).unwrap().unwrap().seq, 0);
    }
    fixture.finish();
}

// ---------------------------------------------------------------------------------------------
// No allocation per message.

/// Receiving and waiting allocate nothing. Sending allocates nothing in this crate; iceoryx2
/// 0.10 itself allocates one small block per loaned sample (the `Arc` of its
/// `ChunkMutSharedState`, created in `Publisher::loan_uninit` and freed on send), so the
/// test allows at most one allocation per send and fails on any other.
#[test]
fn per_message_operations_do_not_allocate_beyond_iceoryx2s_loan() {
    const HOPS: u64 = 1000;
    let fixture = Fixture::new("alloc");
    {
        let node = fixture.node("ac3-test");
        for mode in WaitMode::ALL {
            let publisher = node.publisher::<MpcPlan>(mode).unwrap();
            let subscriber = node.subscriber::<MpcPlan>(WaitSettings::new(mode)).unwrap();
            let mut plan = valid_plan();
            // Warm-up: the first send connects the subscriber.
            for seq in 0..10 {
                plan.seq = seq;
                publisher.send(&mut plan).unwrap();
                subscriber.wait_for(TIMEOUT).unwrap().unwrap();
            }
            let (mut in_send, mut in_receive) = (0, 0);
            for seq in 10..10 + HOPS {
                plan.seq = seq;
                let before = allocations();
                publisher.send(&mut plan).unwrap();
                let sent = allocations();
                let got = subscriber.wait_for(TIMEOUT).unwrap().unwrap();
                assert_eq!(got.seq, seq);
                assert_eq!(subscriber.try_receive().unwrap(), None);
                in_send += sent - before;
                in_receive += allocations() - sent;
            }
            // A timed-out wait must not allocate either.
            let before = allocations();
            assert_eq!(subscriber.wait_for(Duration::from_millis(1)).unwrap(), None);
            in_receive += allocations() - before;
            assert_eq!(
                in_receive, 0,
                "{mode}: {in_receive} allocations receiving {HOPS} hops"
            );
            assert!(
                in_send <= HOPS,
                "{mode}: {in_send} allocations sending {HOPS} hops (iceoryx2 accounts for {HOPS})"
            );
        }
    }
    fixture.finish();
}

#[test]
fn periodic_ticks_do_not_allocate() {
    let stop = std::sync::atomic::AtomicBool::new(false);
    let mut first = 0;
    let stats = run_periodic(Duration::from_micros(500), &stop, |tick| {
        if tick == 3 {
            first = allocations();
        }
        if tick == 50 {
            std::ops::ControlFlow::Break(())
        } else {
            std::ops::ControlFlow::Continue(())
        }
    })
    .unwrap();
    assert_eq!(stats.ticks, 50);
    let allocated = allocations() - first;
    assert_eq!(allocated, 0, "{allocated} allocations in 47 ticks");
}

#[test]
fn validation_is_allocation_free() {
    let plan = valid_plan();
    let mut bad = valid_plan();
    bad.speed_horizon_mps[3] = f64::NAN;
    let before = allocations();
    for _ in 0..100 {
        assert!(plan.validate().is_ok());
        assert!(bad.validate().is_err());
    }
    assert_eq!(allocations() - before, 0);
}

#[test]
fn a_subscriber_survives_the_kill_of_its_publisher_and_receives_from_the_replacement() {
    let fixture = Fixture::new("restart");
    {
        let node = fixture.node("ac3-test-mpc");
        let states = node
            .subscriber::<PlantState>(WaitSettings::default())
            .unwrap();
        let mut last_seq = 0;
        for round in 0..2 {
            let mut child = fixture.spawn_child("publish", WaitMode::Events);
            let _stdout = wait_for_line(&mut child, "READY");
            // The replacement starts counting at 0 again: forget the old sequence.
            states.reset_sequence();
            let mut received = 0;
            while received < 5 {
                let state = states
                    .wait_for(TIMEOUT)
                    .unwrap()
                    .unwrap_or_else(|| panic!("round {round}: no state from the publisher"));
                if received > 0 {
                    assert!(
                        state.seq > last_seq,
                        "round {round}: {} after {last_seq}",
                        state.seq
                    );
                }
                last_seq = state.seq;
                received += 1;
            }
            child.kill().unwrap();
            child.wait().unwrap();
            // The dead publisher's resources are removed (by the next process at its start,
            // or here explicitly); the subscriber stays usable.
            node.cleanup_dead_nodes();
            // A sample the dead publisher delivered before the kill may still be buffered;
            // a service drops it on reset, as here.
            let _ = states.try_receive_latest().unwrap();
        }
        assert_eq!(states.stats().rejected, 0);
    }
    fixture.finish();
}

// ---------------------------------------------------------------------------------------------
// Fuzzing: validation of arbitrary bytes never panics.

/// Reads a payload from raw bytes, as a receiver would see a corrupted or hostile sample.
/// Sound for these payloads: they consist of integers and floats only, for which every bit
/// pattern is a valid value.
fn from_bytes<M: Message>(bytes: &[u8]) -> M {
    assert!(bytes.len() >= size_of::<M>());
    // SAFETY: length checked; `read_unaligned` has no alignment requirement; every bit pattern
    // is a valid `M` (see above).
    unsafe { std::ptr::read_unaligned(bytes.as_ptr().cast::<M>()) }
}

fn validate_bytes<M: Message>(bytes: &[u8]) -> bool {
    let msg: M = from_bytes(bytes);
    let result = msg.validate();
    if let Err(e) = result {
        // The error always renders and names a field of this message.
        assert!(!e.to_string().is_empty());
        assert!(!e.field().name.is_empty());
    }
    result.is_ok()
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(2000))]

    #[test]
    fn validation_of_arbitrary_bytes_never_panics(
        bytes in proptest::collection::vec(proptest::prelude::any::<u8>(), size_of::<MpcPlan>())
    ) {
        validate_bytes::<PlantState>(&bytes);
        validate_bytes::<AgentAction>(&bytes);
        validate_bytes::<MpcPlan>(&bytes);
        validate_bytes::<Command>(&bytes);
        validate_bytes::<EpisodeControl>(&bytes);
        validate_bytes::<RunSummary>(&bytes);
        let mut name = [0u8; SCENARIO_NAME_LEN];
        name.copy_from_slice(&bytes[..SCENARIO_NAME_LEN]);
        let _ = ac3mpc::ipc::messages::scenario_name_str(&name);
    }

    #[test]
    fn a_non_finite_value_anywhere_in_a_plant_state_is_rejected(
        slot in 0usize..(STATE_DIM + 4 + HORIZON_POINTS),
        bad in proptest::prop_oneof![
            proptest::strategy::Just(f64::NAN),
            proptest::strategy::Just(f64::INFINITY),
            proptest::strategy::Just(f64::NEG_INFINITY),
        ],
    ) {
        let mut state = valid_state(1);
        match slot {
            s if s < STATE_DIM => state.state[s] = bad,
            s if s == STATE_DIM => state.measured_speed_mps = bad,
            s if s == STATE_DIM + 1 => state.accel_mps2 = bad,
            s if s == STATE_DIM + 2 => state.distance_m = bad,
            s if s == STATE_DIM + 3 => state.ref_speed_mps = bad,
            s => state.ref_speed_horizon_mps[s - STATE_DIM - 4] = bad,
        }
        let rejected = matches!(state.validate(), Err(MessageError::NotFinite { .. }));
        proptest::prop_assert!(rejected);
    }
}
