//! Realtime pattern: the plant ticks on an iceoryx2 WaitSet interval, publishes its state every
//! period and applies the latest command with zero-order hold (flagging held steps); the
//! controller waits for each state with a deadline. SIGINT/SIGTERM are owned by ctrlc
//! (iceoryx2's signal handling is disabled): the step in progress finishes, then both sides
//! stop and report.
//!
//! ```text
//! cargo run --release --example ipc_realtime_plant -- --rate-hz 100 --seconds 3
//! ```

use std::ops::ControlFlow;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use ac3mpc::ipc::*;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let value = |flag: &str, default: f64| -> f64 {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1))
            .map_or(default, |v| {
                v.parse().unwrap_or_else(|_| {
                    eprintln!("ipc_realtime_plant: error: {flag} {v}: not a number");
                    std::process::exit(2);
                })
            })
    };
    let rate_hz = value("--rate-hz", 100.0);
    let seconds = value("--seconds", 3.0);
    if !(1.0..=10_000.0).contains(&rate_hz) || !(0.0..=3600.0).contains(&seconds) {
        eprintln!(
            "ipc_realtime_plant: error: --rate-hz must be in [1, 10000], --seconds in [0, 3600]"
        );
        std::process::exit(2);
    }
    let period = Duration::from_secs_f64(1.0 / rate_hz);
    let steps = (seconds * rate_hz) as u64;

    static STOP: AtomicBool = AtomicBool::new(false);
    ctrlc::set_handler(|| STOP.store(true, Ordering::Relaxed)).expect("install the signal handler");

    let instance = InstanceName::new(&format!("rt-{}", std::process::id())).expect("instance");
    let open = |name: &str| IpcNode::open(&IpcSettings::new(instance.clone(), name)).expect("node");

    std::thread::scope(|s| {
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        // The controller: waits for each state until half a period past its expected arrival.
        let open = &open;
        let controller = s.spawn(move || {
            let node = open("ac3-example-mpc");
            let states = node
                .subscriber::<PlantState>(WaitSettings::default())
                .unwrap();
            let commands = node.publisher::<Command>(WaitMode::Events).unwrap();
            ready_tx.send(()).unwrap();
            let (mut answered, mut timeouts) = (0u64, 0u64);
            while !STOP.load(Ordering::Relaxed) {
                match states
                    .wait_until(Instant::now() + period + period / 2)
                    .unwrap()
                {
                    Some(state) if state.flags & PlantState::FLAG_TERMINAL != 0 => break,
                    Some(state) => {
                        let mut command = Command {
                            seq: state.seq,
                            episode_id: state.episode_id,
                            sim_time_s: state.sim_time_s,
                            throttle_brake: 0.1,
                            mpc_state_hop: state.hop,
                            ..Default::default()
                        };
                        commands.send(&mut command).unwrap();
                        answered += 1;
                    }
                    None => timeouts += 1,
                }
            }
            (answered, timeouts)
        });
        ready_rx.recv().expect("controller failed to start");

        // The plant.
        let node = open("ac3-example-plant");
        let states = node.publisher::<PlantState>(WaitMode::Events).unwrap();
        let commands = node.subscriber::<Command>(WaitSettings::default()).unwrap();
        let mut held = 0u64;
        let mut last_command = Command::default();
        let stats = run_periodic(period, &STOP, |tick| {
            let seq = tick - 1;
            // Zero-order hold: apply the newest command; if none answered the previous state,
            // keep the last one and say so.
            let fresh = commands.try_receive_latest().unwrap();
            let mut flags = 0;
            match fresh {
                Some(c) => last_command = c,
                None if seq > 0 => {
                    held += 1;
                    flags |= PlantState::FLAG_COMMAND_HELD;
                }
                None => {}
            }
            let done = seq + 1 >= steps;
            if done {
                flags |= PlantState::FLAG_TERMINAL;
            }
            let mut state = PlantState {
                seq,
                episode_id: 1,
                sim_time_s: seq as f64 * period.as_secs_f64(),
                flags,
                ..Default::default()
            };
            states.send(&mut state).unwrap();
            if done {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        })
        .unwrap();
        STOP.store(true, Ordering::Relaxed);
        let (answered, timeouts) = controller.join().expect("controller panicked");
        println!(
            "plant: {} ticks at {rate_hz} Hz, {} overruns, longest step {:.1} µs, {held} steps held the previous command (last seq {})",
            stats.ticks,
            stats.overruns,
            stats.max_step_ns as f64 / 1000.0,
            last_command.seq
        );
        println!("controller: {answered} states answered, {timeouts} deadline timeouts");
    });
}
