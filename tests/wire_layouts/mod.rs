//! The Rust side of the wire layouts, and the parser of what a client's layout printer prints
//! (`clients/c/print_layout.c`, `clients/python/print_layout.py`): one line per item,
//! `message <Name> <size> <alignment> <type name>`, `field <Name> <field> <offset> <size>`,
//! `const <Name> <value>`, `name <Name> <text>`.

use std::collections::BTreeMap;
use std::mem::{align_of, offset_of, size_of, size_of_val};

use ac3mpc::ipc::channel::NOTIFY_ATTRIBUTE;
use ac3mpc::ipc::messages::{
    INPUT_ACCEL, INPUT_STEER_RATE, STATE_SPEED, STATE_STEER, STATE_X, STATE_Y, STATE_YAW,
};
use ac3mpc::ipc::names::{EVENT_SUFFIX, INSTANCE_NAME_MAX_LEN, SERVICE_ROOT};
use ac3mpc::ipc::*;
use iceoryx2::prelude::ZeroCopySend;

/// One message as a compiler laid it out.
#[derive(Debug, Default, PartialEq, Eq)]
pub struct Layout {
    pub size: usize,
    pub align: usize,
    pub type_name: String,
    /// (field, offset, size) in declaration order.
    pub fields: Vec<(String, usize, usize)>,
}

macro_rules! layout {
    ($t:ty, [$($($field:ident).+),+ $(,)?]) => {{
        let v = <$t>::default();
        Layout {
            size: size_of::<$t>(),
            align: align_of::<$t>(),
            // SAFETY: reads the type name the derive generated; no other requirement.
            type_name: unsafe { <$t as ZeroCopySend>::type_name() }.to_string(),
            fields: vec![$((
                stringify!($($field).+).replace(' ', ""),
                offset_of!($t, $($field).+),
                size_of_val(&v.$($field).+),
            )),+],
        }
    }};
}

/// The service report's fields, for either of its aliases ([`MpcReport`], [`AgentReport`]).
macro_rules! service_report_layout {
    ($t:ty) => {
        layout!(
            $t,
            [
                seq,
                episode_id,
                sim_time_s,
                steps,
                agent_fallbacks,
                mpc_fallbacks,
                safe_stops,
                rejected_messages,
                sequence_errors,
                clamped_inputs,
                pid,
                flags,
                hop.publish_ns,
                hop.receive_ns,
            ]
        )
    };
}

/// Every message as the compiler laid it out, in the order docs/messages.md documents them:
/// the one list of fields (in declaration order) that every layout test checks against.
pub fn rust_layouts_in_order() -> Vec<(&'static str, Layout)> {
    vec![
        (
            "PlantState",
            layout!(
                PlantState,
                [
                    seq,
                    episode_id,
                    sim_time_s,
                    state,
                    measured_speed_mps,
                    accel_mps2,
                    distance_m,
                    ref_speed_mps,
                    ref_speed_horizon_mps,
                    flags,
                    reserved,
                    hop.publish_ns,
                    hop.receive_ns,
                ]
            ),
        ),
        (
            "AgentAction",
            layout!(
                AgentAction,
                [
                    seq,
                    episode_id,
                    sim_time_s,
                    a_rl_cmd,
                    lambda_cmd_per_s,
                    compute_time_ns,
                    flags,
                    reserved,
                    rejected_messages,
                    sequence_errors,
                    state_hop.publish_ns,
                    state_hop.receive_ns,
                    hop.publish_ns,
                    hop.receive_ns,
                ]
            ),
        ),
        (
            "MpcPlan",
            layout!(
                MpcPlan,
                [
                    seq,
                    episode_id,
                    sim_time_s,
                    u_mpc,
                    u_horizon,
                    speed_horizon_mps,
                    solve_time_ns,
                    iterations,
                    status,
                    state_hop.publish_ns,
                    state_hop.receive_ns,
                    action_hop.publish_ns,
                    action_hop.receive_ns,
                    hop.publish_ns,
                    hop.receive_ns,
                ]
            ),
        ),
        (
            "Command",
            layout!(
                Command,
                [
                    seq,
                    episode_id,
                    sim_time_s,
                    throttle_brake,
                    steer_rate_radps,
                    a_mpc_cmd,
                    a_rl_cmd,
                    flags,
                    reserved,
                    upstream_rejected,
                    upstream_sequence_errors,
                    agent_state_hop.publish_ns,
                    agent_state_hop.receive_ns,
                    mpc_state_hop.publish_ns,
                    mpc_state_hop.receive_ns,
                    action_hop.publish_ns,
                    action_hop.receive_ns,
                    hop.publish_ns,
                    hop.receive_ns,
                ]
            ),
        ),
        (
            "EpisodeControl",
            layout!(
                EpisodeControl,
                [
                    seq,
                    episode_id,
                    command,
                    controller,
                    seed,
                    scenario,
                    hop.publish_ns,
                    hop.receive_ns,
                ]
            ),
        ),
        (
            "RunSummary",
            layout!(
                RunSummary,
                [
                    seq,
                    episode_id,
                    sim_time_s,
                    steps,
                    rms_speed_error_mps,
                    mean_abs_jerk_mps3,
                    agent_fallbacks,
                    mpc_fallbacks,
                    safe_stops,
                    deadline_misses,
                    rejected_messages,
                    sequence_errors,
                    clamped_inputs,
                    trajectory_hash,
                    controller,
                    status,
                    flags,
                    reserved,
                    scenario,
                    latency_ns,
                    latency_count,
                    hop.publish_ns,
                    hop.receive_ns,
                ]
            ),
        ),
        // One layout, two topics (`mpc_report`, `agent_report`): documented once.
        ("ServiceReport", service_report_layout!(MpcReport)),
    ]
}

/// [`rust_layouts_in_order`] by the names the clients' layout printers use: the service
/// report under each of its two aliases.
pub fn rust_layouts() -> BTreeMap<String, Layout> {
    let mut m: BTreeMap<String, Layout> = rust_layouts_in_order()
        .into_iter()
        .filter(|(name, _)| *name != "ServiceReport")
        .map(|(name, layout)| (name.to_string(), layout))
        .collect();
    m.insert("MpcReport".into(), service_report_layout!(MpcReport));
    m.insert("AgentReport".into(), service_report_layout!(AgentReport));
    m
}

pub fn rust_constants() -> BTreeMap<String, u64> {
    let mut m: BTreeMap<String, u64> = BTreeMap::new();
    let mut put = |name: &str, value: u64| {
        m.insert(name.to_string(), value);
    };
    for (name, value) in [
        ("MPC_HORIZON", MPC_HORIZON),
        ("HORIZON_POINTS", HORIZON_POINTS),
        ("STATE_DIM", STATE_DIM),
        ("INPUT_DIM", INPUT_DIM),
        ("SCENARIO_NAME_LEN", SCENARIO_NAME_LEN),
        ("STAGE_COUNT", STAGE_COUNT),
        ("PERCENTILE_COUNT", PERCENTILE_COUNT),
        ("STATE_X", STATE_X),
        ("STATE_Y", STATE_Y),
        ("STATE_YAW", STATE_YAW),
        ("STATE_STEER", STATE_STEER),
        ("STATE_SPEED", STATE_SPEED),
        ("INPUT_ACCEL", INPUT_ACCEL),
        ("INPUT_STEER_RATE", INPUT_STEER_RATE),
        ("INSTANCE_NAME_MAX_LEN", INSTANCE_NAME_MAX_LEN),
    ] {
        put(name, value as u64);
    }
    // Every enum value, named as its Debug form prints it (`ControllerKind::Ac3Mpc`).
    for c in EpisodeCommand::ALL {
        put(&format!("EpisodeCommand::{c:?}"), c.to_wire().into());
    }
    for c in ControllerKind::ALL {
        put(&format!("ControllerKind::{c:?}"), c.to_wire().into());
    }
    for c in PlanStatus::ALL {
        put(&format!("PlanStatus::{c:?}"), c.to_wire().into());
    }
    for c in RunStatus::ALL {
        put(&format!("RunStatus::{c:?}"), c.to_wire().into());
    }
    for c in Stage::ALL {
        put(&format!("Stage::{c:?}"), c.to_wire().into());
    }
    for (name, value) in [
        ("PlantState::FLAG_TERMINAL", PlantState::FLAG_TERMINAL),
        ("PlantState::FLAG_TRUNCATED", PlantState::FLAG_TRUNCATED),
        (
            "PlantState::FLAG_COMMAND_HELD",
            PlantState::FLAG_COMMAND_HELD,
        ),
        ("PlantState::FLAG_SAFE_STOP", PlantState::FLAG_SAFE_STOP),
        ("PlantState::FLAG_RESET", PlantState::FLAG_RESET),
        (
            "PlantState::FLAG_AWAITING_CONTROLLER",
            PlantState::FLAG_AWAITING_CONTROLLER,
        ),
        ("PlantState::FLAGS_KNOWN", PlantState::FLAGS_KNOWN),
        ("AgentAction::FLAG_VALID", AgentAction::FLAG_VALID),
        ("AgentAction::FLAG_FALLBACK", AgentAction::FLAG_FALLBACK),
        (
            "AgentAction::FLAG_EXPLORATION",
            AgentAction::FLAG_EXPLORATION,
        ),
        ("AgentAction::FLAGS_KNOWN", AgentAction::FLAGS_KNOWN),
        ("Command::FLAG_SATURATED", Command::FLAG_SATURATED),
        ("Command::FLAG_MPC_FALLBACK", Command::FLAG_MPC_FALLBACK),
        ("Command::FLAG_AGENT_FALLBACK", Command::FLAG_AGENT_FALLBACK),
        ("Command::FLAG_SAFE_STOP", Command::FLAG_SAFE_STOP),
        ("Command::FLAG_AGENT_ABSENT", Command::FLAG_AGENT_ABSENT),
        ("Command::FLAGS_KNOWN", Command::FLAGS_KNOWN),
        ("RunSummary::FLAG_MPC_REFUSED", RunSummary::FLAG_MPC_REFUSED),
        (
            "RunSummary::FLAG_AGENT_REFUSED",
            RunSummary::FLAG_AGENT_REFUSED,
        ),
        ("RunSummary::FLAG_PARTIAL", RunSummary::FLAG_PARTIAL),
        ("RunSummary::FLAGS_KNOWN", RunSummary::FLAGS_KNOWN),
        ("ServiceReport::FLAG_FINAL", MpcReport::FLAG_FINAL),
        ("ServiceReport::FLAG_REFUSED", MpcReport::FLAG_REFUSED),
        ("ServiceReport::FLAGS_KNOWN", MpcReport::FLAGS_KNOWN),
    ] {
        put(name, value.into());
    }
    m
}

pub fn rust_names() -> BTreeMap<String, String> {
    let mut m = BTreeMap::new();
    m.insert("SERVICE_ROOT".to_string(), SERVICE_ROOT.to_string());
    m.insert("EVENT_SUFFIX".to_string(), EVENT_SUFFIX.to_string());
    m.insert("NOTIFY_ATTRIBUTE".to_string(), NOTIFY_ATTRIBUTE.to_string());
    for topic in Topic::ALL {
        m.insert(format!("Topic::{topic:?}"), topic.suffix().to_string());
    }
    m
}

/// What the C program printed.
#[derive(Debug, Default)]
pub struct Printed {
    pub layouts: BTreeMap<String, Layout>,
    pub constants: BTreeMap<String, u64>,
    pub names: BTreeMap<String, String>,
    /// Per topic suffix: subscriber buffer, largest subscriber buffer, history, publishers,
    /// subscribers, nodes (only clients that open services print them).
    pub channels: BTreeMap<String, Vec<u64>>,
}

pub fn parse(stdout: &str) -> Printed {
    let mut p = Printed::default();
    let number = |s: &str, line: &str| -> u64 {
        s.parse()
            .unwrap_or_else(|_| panic!("not a number in `{line}`"))
    };
    for line in stdout.lines() {
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            ["message", name, size, align, type_name] => {
                let layout = p.layouts.entry(name.to_string()).or_default();
                layout.size = number(size, line) as usize;
                layout.align = number(align, line) as usize;
                layout.type_name = type_name.to_string();
            }
            ["field", name, field, offset, size] => {
                p.layouts
                    .get_mut(*name)
                    .unwrap_or_else(|| panic!("field before its message: `{line}`"))
                    .fields
                    .push((
                        field.to_string(),
                        number(offset, line) as usize,
                        number(size, line) as usize,
                    ));
            }
            ["const", name, value] => {
                let previous = p.constants.insert(name.to_string(), number(value, line));
                assert!(previous.is_none(), "printed twice: `{line}`");
            }
            ["name", name, value] => {
                p.names.insert(name.to_string(), value.to_string());
            }
            ["channel", topic, values @ ..] if values.len() == 6 => {
                let values = values.iter().map(|v| number(v, line)).collect();
                p.channels.insert(topic.to_string(), values);
            }
            _ => panic!("unexpected line from a layout printer: `{line}`"),
        }
    }
    p
}

/// The services' sizing per topic suffix, in the order of [`Printed::channels`].
pub fn rust_channels() -> BTreeMap<String, Vec<u64>> {
    Topic::ALL
        .iter()
        .map(|&topic| {
            let s = ChannelSettings::for_topic(topic);
            let values = [
                s.buffer_size,
                s.max_buffer_size,
                s.history_size,
                s.max_publishers,
                s.max_subscribers,
                s.max_nodes,
            ];
            (
                topic.suffix().to_string(),
                values.iter().map(|&v| v as u64).collect(),
            )
        })
        .collect()
}

/// Asserts that a client opens every topic's services with the Rust sizing (iceoryx2 refuses
/// to open a service with larger limits than it was created with, so a client that asks for
/// less works beside the services only while it is not the first to create a topic).
pub fn assert_channels_match_rust(client: &str, printed: &Printed) {
    assert_same(
        client,
        "channel setting",
        &printed.channels,
        &rust_channels(),
    );
}

/// Asserts that a client printed exactly the Rust layouts, constants and names.
pub fn assert_matches_rust(client: &str, printed: &Printed) {
    let rust = rust_layouts();
    assert_eq!(
        printed.layouts.keys().collect::<Vec<_>>(),
        rust.keys().collect::<Vec<_>>(),
        "{client}: messages"
    );
    for (name, layout) in &rust {
        let c = &printed.layouts[name];
        assert_eq!(c.type_name, layout.type_name, "{client}: {name}: type name");
        assert_eq!(
            (c.size, c.align),
            (layout.size, layout.align),
            "{client}: {name}: size, alignment"
        );
        assert_eq!(
            c.fields, layout.fields,
            "{client}: {name}: fields (name, offset, size)"
        );
    }
    assert_same(client, "constant", &printed.constants, &rust_constants());
    assert_same(client, "service name", &printed.names, &rust_names());
}

/// Equal maps, or a failure listing only the entries that differ.
pub fn assert_same<V: PartialEq + std::fmt::Debug>(
    client: &str,
    what: &str,
    c: &BTreeMap<String, V>,
    rust: &BTreeMap<String, V>,
) {
    let keys: std::collections::BTreeSet<&String> = c.keys().chain(rust.keys()).collect();
    let differ: Vec<String> = keys
        .into_iter()
        .filter(|k| c.get(*k) != rust.get(*k))
        .map(|k| format!("{k}: {client} {:?}, Rust {:?}", c.get(k), rust.get(k)))
        .collect();
    assert!(
        differ.is_empty(),
        "{client}: {what}s differ: {}",
        differ.join("; ")
    );
}
