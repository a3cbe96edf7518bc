//! Lockstep pattern: a plant publishes `PlantState[i]` and advances only when `Command[i]`
//! arrives; an MPC stand-in answers each state with a command. Prints the round-trip latency
//! from the message stamps.
//!
//! ```text
//! # both roles in one process (two threads):
//! cargo run --release --example ipc_state_echo
//! # or across two processes (start the mpc first):
//! cargo run --release --example ipc_state_echo -- --role mpc --instance demo --wait events
//! cargo run --release --example ipc_state_echo -- --role plant --instance demo --wait events
//! ```

use std::time::Duration;

use ac3mpc::ipc::messages::STATE_SPEED;
use ac3mpc::ipc::*;

const STEPS: u64 = 1000;
const TIMEOUT: Duration = Duration::from_secs(10);

fn plant(node: &IpcNode, wait: WaitSettings) -> Result<(), IpcError> {
    let states = node.publisher::<PlantState>(wait.mode)?;
    let commands = node.subscriber::<Command>(wait)?;
    let mut e2e_ns = Vec::with_capacity(STEPS as usize);
    let mut speed_mps = 0.0;
    for seq in 0..STEPS {
        let mut state = PlantState {
            seq,
            episode_id: 1,
            sim_time_s: seq as f64 * 0.05,
            ..Default::default()
        };
        state.state[STATE_SPEED] = speed_mps;
        state.measured_speed_mps = speed_mps;
        state.ref_speed_horizon_mps = [5.0; HORIZON_POINTS];
        state.ref_speed_mps = 5.0;
        states.send_validated(&mut state)?;
        let Some(command) = commands.wait_for(TIMEOUT)? else {
            eprintln!("plant: no command for step {seq} within {TIMEOUT:?}; is the mpc running?");
            std::process::exit(1);
        };
        // A toy first-order plant: the pedal accelerates at up to 2 m/s².
        speed_mps += 2.0 * command.throttle_brake * 0.05;
        e2e_ns.push(command.stage_latency_ns(Stage::EndToEnd));
    }
    e2e_ns.sort_unstable();
    let pct = |q: f64| e2e_ns[((e2e_ns.len() - 1) as f64 * q) as usize] as f64 / 1000.0;
    println!(
        "plant: {STEPS} lockstep steps ({} wait), final speed {speed_mps:.2} m/s, round trip p50 {:.2} µs, p99 {:.2} µs, max {:.2} µs",
        wait.mode,
        pct(0.5),
        pct(0.99),
        pct(1.0)
    );
    let stats = commands.stats();
    println!(
        "plant: commands accepted {}, rejected {}, sequence errors {}",
        stats.accepted,
        stats.rejected,
        stats.sequence.errors()
    );
    Ok(())
}

fn mpc(node: &IpcNode, wait: WaitSettings, ready: impl FnOnce()) -> Result<(), IpcError> {
    let states = node.subscriber::<PlantState>(wait)?;
    let commands = node.publisher::<Command>(wait.mode)?;
    ready();
    for _ in 0..STEPS {
        let Some(state) = states.wait_for(TIMEOUT)? else {
            eprintln!("mpc: no state within {TIMEOUT:?}");
            std::process::exit(1);
        };
        // A proportional speed controller stands in for the MPC.
        let error_mps = state.ref_speed_mps - state.measured_speed_mps;
        let mut command = Command {
            seq: state.seq,
            episode_id: state.episode_id,
            sim_time_s: state.sim_time_s,
            throttle_brake: (0.5 * error_mps).clamp(-1.0, 1.0),
            mpc_state_hop: state.hop,
            ..Default::default()
        };
        commands.send_validated(&mut command)?;
    }
    Ok(())
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let value = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let instance = value("--instance").unwrap_or_else(|| format!("echo-{}", std::process::id()));
    let instance = InstanceName::new(&instance).unwrap_or_else(|e| {
        eprintln!("ipc_state_echo: error: --instance: {e}");
        std::process::exit(2);
    });
    let mode: WaitMode = value("--wait")
        .unwrap_or_else(|| "events".into())
        .parse()
        .unwrap_or_else(|e| {
            eprintln!("ipc_state_echo: error: --wait: {e}");
            std::process::exit(2);
        });
    let wait = WaitSettings::new(mode);
    let open = |name: &str| {
        IpcNode::open(&IpcSettings::new(instance.clone(), name)).unwrap_or_else(|e| {
            eprintln!("ipc_state_echo: error: {e}");
            std::process::exit(1);
        })
    };
    let result = match value("--role").as_deref() {
        Some("plant") => plant(&open("ac3-example-plant"), wait),
        Some("mpc") => mpc(&open("ac3-example-mpc"), wait, || {
            println!("mpc: ready on ac3/{instance}/plant_state")
        }),
        None => std::thread::scope(|s| {
            let (tx, rx) = std::sync::mpsc::channel();
            let mpc_thread =
                s.spawn(|| mpc(&open("ac3-example-mpc"), wait, move || tx.send(()).unwrap()));
            rx.recv().expect("mpc thread failed to start");
            let plant_result = plant(&open("ac3-example-plant"), wait);
            mpc_thread
                .join()
                .expect("mpc thread panicked")
                .and(plant_result)
        }),
        Some(other) => {
            eprintln!("ipc_state_echo: error: --role must be plant or mpc, not {other:?}");
            std::process::exit(2);
        }
    };
    if let Err(e) = result {
        eprintln!("ipc_state_echo: error: {e}");
        std::process::exit(1);
    }
}
