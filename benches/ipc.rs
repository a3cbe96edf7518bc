//! IPC latency: one hop and one round trip (two hops) per wait mode, between two threads and
//! between two processes, through the ac3mpc channel layer (`ac3`) and through bare iceoryx2
//! (`raw`, same payloads and sizing, no validation, stamps or sequence checks) as the
//! reference the harness compares against.
//!
//! A "hop" is PlantState published → received (the *state hop*, driver → echo) or Command
//! published → received (the *command hop*, echo → driver); `hop` merges both. A "round trip"
//! is PlantState published → Command received by the sender. Latencies are taken from the
//! CLOCK_MONOTONIC stamps (valid across processes) into hdrhistogram and reported as p50 / p99
//! / p99.9 / max in µs.
//!
//! `--think-us T` (default 0; a list such as `0,500` measures each): the echo computes
//! (busy-waits) T µs between receiving a state and publishing its command, as the MPC does
//! between its inputs and its command. The driver then waits T µs + a hop for every command,
//! so with T above the hybrid spin budget (50 µs) a hybrid driver has gone to sleep and its
//! command hop is an event wake-up: the situation of the control loop's `plant_to_agent` and
//! `mpc_to_plant`, whose waiters wait a whole solve. The echo's wait for the next state stays
//! short (the driver answers at once), so the state hop is the spinning case, like
//! `agent_to_mpc`. With T = 0 both hops are the partner-replies-at-once case.
//!
//! ```text
//! cargo bench --bench ipc                       # everything
//! cargo bench --bench ipc -- --samples 50000 --mode spin --topology processes --layer raw
//! cargo bench --bench ipc -- --topology processes --layer raw --think-us 0,500
//! cargo bench --bench ipc -- --json             # one JSON object per row
//! ```
//!
//! The partner process is this bench binary re-executed with `AC3_IPC_BENCH_CHILD` set.

use std::io::{BufRead, BufReader, Write};
use std::process::{Command as Process, Stdio};
use std::time::{Duration, Instant};

use ac3mpc::ipc::*;
use hdrhistogram::Histogram;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher as RawPublisher;
use iceoryx2::port::subscriber::Subscriber as RawSubscriber;
use iceoryx2::prelude::ServiceName;

const CHILD_ENV: &str = "AC3_IPC_BENCH_CHILD";
const WARMUP: u64 = 2_000;
const TIMEOUT: Duration = Duration::from_secs(10);

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Topology {
    Threads,
    Processes,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Layer {
    Ac3,
    Raw,
}

impl Layer {
    fn name(self) -> &'static str {
        match self {
            Layer::Ac3 => "ac3",
            Layer::Raw => "raw",
        }
    }
}

/// What the partner needs to join: the instance, resource prefix, mode, sample count and the
/// echo's think time.
#[derive(Debug, Clone)]
struct Job {
    instance: String,
    prefix: String,
    mode: WaitMode,
    layer: Layer,
    count: u64,
    think_us: u64,
}

impl Job {
    fn encode(&self) -> String {
        format!(
            "{} {} {} {} {} {}",
            self.instance,
            self.prefix,
            self.mode,
            self.layer.name(),
            self.count,
            self.think_us
        )
    }

    /// The echo's computation between a state and its command: a busy wait of `think_us`
    /// (the MPC computes, it does not sleep), measured from the state's reception.
    fn think(&self, received_ns: u64) {
        if self.think_us == 0 {
            return;
        }
        let until = received_ns + self.think_us * 1000;
        while monotonic_ns() < until {
            std::hint::spin_loop();
        }
    }

    fn decode(text: &str) -> Job {
        let parts: Vec<&str> = text.split(' ').collect();
        Job {
            instance: parts[0].to_string(),
            prefix: parts[1].to_string(),
            mode: parts[2].parse().unwrap(),
            layer: if parts[3] == "raw" {
                Layer::Raw
            } else {
                Layer::Ac3
            },
            count: parts[4].parse().unwrap(),
            think_us: parts[5].parse().unwrap(),
        }
    }

    fn node(&self, name: &str) -> IpcNode {
        let settings = IpcSettings::new(InstanceName::new(&self.instance).unwrap(), name)
            .with_resource_prefix(&self.prefix)
            .unwrap();
        IpcNode::open(&settings).unwrap()
    }
}

// ---------------------------------------------------------------------------------------------
// The ac3 channel layer.

fn ac3_echo(job: &Job, ready: impl FnOnce()) {
    let node = job.node("ac3-bench-echo");
    let states = node
        .subscriber::<PlantState>(WaitSettings::new(job.mode))
        .unwrap();
    let commands = node.publisher::<Command>(job.mode).unwrap();
    ready();
    for _ in 0..job.count {
        let state = states.wait_for(TIMEOUT).unwrap().expect("echo: no state");
        job.think(state.hop.receive_ns);
        let mut command = Command {
            seq: state.seq,
            episode_id: state.episode_id,
            mpc_state_hop: state.hop,
            ..Default::default()
        };
        commands.send(&mut command).unwrap();
    }
}

fn ac3_drive(job: &Job, h: &mut Histograms) {
    let node = job.node("ac3-bench-drive");
    let states = node.publisher::<PlantState>(job.mode).unwrap();
    let commands = node
        .subscriber::<Command>(WaitSettings::new(job.mode))
        .unwrap();
    let mut state = PlantState {
        episode_id: 1,
        ..Default::default()
    };
    for seq in 0..job.count {
        state.seq = seq;
        states.send(&mut state).unwrap();
        let command = commands
            .wait_for(TIMEOUT)
            .unwrap()
            .expect("drive: no command");
        assert_eq!(command.seq, seq);
        if seq >= WARMUP {
            h.record(&state, &command);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Bare iceoryx2 with the same payloads and sizing.

type Raw = IpcService;

struct RawEnd<Tx: Message, Rx: Message> {
    publisher: RawPublisher<Raw, Tx, ()>,
    notifier: Option<Notifier<Raw>>,
    subscriber: RawSubscriber<Raw, Rx, ()>,
    listener: Option<Listener<Raw>>,
    mode: WaitMode,
}

fn raw_service_name(job: &Job, what: &str) -> ServiceName {
    ServiceName::new(&format!("ac3bench/{}/{what}", job.instance)).unwrap()
}

fn raw_end<Tx: Message, Rx: Message>(
    node: &IpcNode,
    job: &Job,
    tx: &str,
    rx: &str,
) -> RawEnd<Tx, Rx> {
    let node = node.iceoryx2_node();
    let pubsub = |name: &str| raw_service_name(job, name);
    let tx_service = node
        .service_builder(&pubsub(tx))
        .publish_subscribe::<Tx>()
        .subscriber_max_buffer_size(1)
        .history_size(0)
        .open_or_create()
        .unwrap();
    let rx_service = node
        .service_builder(&pubsub(rx))
        .publish_subscribe::<Rx>()
        .subscriber_max_buffer_size(1)
        .history_size(0)
        .open_or_create()
        .unwrap();
    let tx_event = node
        .service_builder(&pubsub(&format!("{tx}/event")))
        .event()
        .open_or_create()
        .unwrap();
    let rx_event = node
        .service_builder(&pubsub(&format!("{rx}/event")))
        .event()
        .open_or_create()
        .unwrap();
    let notifies = job.mode.notifies();
    RawEnd {
        publisher: tx_service.publisher_builder().create().unwrap(),
        notifier: notifies.then(|| tx_event.notifier_builder().create().unwrap()),
        subscriber: rx_service
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .unwrap(),
        listener: notifies.then(|| rx_event.listener_builder().create().unwrap()),
        mode: job.mode,
    }
}

impl<Tx: Message, Rx: Message> RawEnd<Tx, Rx> {
    fn send(&self, msg: &mut Tx) {
        // Stamped after the loan, as the channel layer does, so that hops compare like for like.
        let sample = self.publisher.loan_uninit().unwrap();
        msg.hop_mut().publish_ns = monotonic_ns();
        sample.write_payload(*msg).send().unwrap();
        if let Some(n) = &self.notifier {
            n.notify().unwrap();
        }
    }

    fn receive(&self) -> Rx {
        let deadline = Instant::now() + TIMEOUT;
        let spin_end = match self.mode {
            WaitMode::Events => Instant::now(),
            WaitMode::Spin => deadline,
            WaitMode::Hybrid => {
                Instant::now() + Duration::from_micros(ac3mpc::ipc::wait::DEFAULT_HYBRID_SPIN_US)
            }
        };
        loop {
            if let Some(sample) = self.subscriber.receive().unwrap() {
                let mut msg = *sample;
                msg.hop_mut().receive_ns = monotonic_ns();
                return msg;
            }
            let now = Instant::now();
            assert!(now < deadline, "raw: no message within the timeout");
            if now < spin_end {
                // The same strategy as the channel layer's Waiter: spin mode busy-polls,
                // hybrid yields between polls.
                if self.mode == WaitMode::Hybrid {
                    std::thread::yield_now();
                } else {
                    std::hint::spin_loop();
                }
            } else if let Some(l) = &self.listener {
                l.timed_wait(|_| {}, deadline - now).unwrap();
            }
        }
    }
}

fn raw_echo(job: &Job, ready: impl FnOnce()) {
    let node = job.node("ac3-bench-echo");
    let end = raw_end::<Command, PlantState>(&node, job, "command", "plant_state");
    ready();
    for _ in 0..job.count {
        let state = end.receive();
        job.think(state.hop.receive_ns);
        end.send(&mut Command {
            seq: state.seq,
            mpc_state_hop: state.hop,
            ..Default::default()
        });
    }
}

fn raw_drive(job: &Job, h: &mut Histograms) {
    let node = job.node("ac3-bench-drive");
    let end = raw_end::<PlantState, Command>(&node, job, "plant_state", "command");
    let mut state = PlantState::default();
    for seq in 0..job.count {
        state.seq = seq;
        end.send(&mut state);
        let command = end.receive();
        assert_eq!(command.seq, seq);
        if seq >= WARMUP {
            h.record(&state, &command);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Driver.

fn echo(job: &Job, ready: impl FnOnce()) {
    match job.layer {
        Layer::Ac3 => ac3_echo(job, ready),
        Layer::Raw => raw_echo(job, ready),
    }
}

fn drive(job: &Job, h: &mut Histograms) {
    match job.layer {
        Layer::Ac3 => ac3_drive(job, h),
        Layer::Raw => raw_drive(job, h),
    }
}

/// One row's histograms, ns.
struct Histograms {
    /// Both hops.
    hops: Histogram<u64>,
    /// PlantState: driver → echo (the echo waited only for the driver's turnaround).
    state_hops: Histogram<u64>,
    /// Command: echo → driver (the driver waited the think time and the state hop).
    command_hops: Histogram<u64>,
    /// PlantState published → Command received (includes the think time).
    trips: Histogram<u64>,
}

impl Histograms {
    fn new() -> Self {
        let h = Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3).unwrap();
        Self {
            hops: h.clone(),
            state_hops: h.clone(),
            command_hops: h.clone(),
            trips: h,
        }
    }

    fn record(&mut self, state: &PlantState, command: &Command) {
        let state_hop = command.mpc_state_hop.latency_ns().max(1);
        let command_hop = command.hop.latency_ns().max(1);
        self.hops.record(state_hop).unwrap();
        self.hops.record(command_hop).unwrap();
        self.state_hops.record(state_hop).unwrap();
        self.command_hops.record(command_hop).unwrap();
        self.trips
            .record(elapsed_ns(state.hop.publish_ns, command.hop.receive_ns).max(1))
            .unwrap();
    }
}

fn run(job: &Job, topology: Topology) -> Histograms {
    let mut h = Histograms::new();
    match topology {
        Topology::Threads => std::thread::scope(|s| {
            let (tx, rx) = std::sync::mpsc::channel();
            s.spawn(|| echo(job, move || tx.send(()).unwrap()));
            rx.recv_timeout(TIMEOUT).expect("echo thread not ready");
            drive(job, &mut h);
        }),
        Topology::Processes => {
            let mut child = Process::new(std::env::current_exe().unwrap())
                .env(CHILD_ENV, job.encode())
                .stdout(Stdio::piped())
                .spawn()
                .unwrap();
            let mut line = String::new();
            BufReader::new(child.stdout.take().unwrap())
                .read_line(&mut line)
                .unwrap();
            assert_eq!(line.trim(), "READY", "echo process not ready");
            drive(job, &mut h);
            assert!(child.wait().unwrap().success(), "echo process failed");
        }
    }
    h
}

fn us(ns: u64) -> f64 {
    ns as f64 / 1000.0
}

fn row(h: &Histogram<u64>) -> String {
    format!(
        "{:>8.2} {:>8.2} {:>8.2} {:>9.2}",
        us(h.value_at_quantile(0.50)),
        us(h.value_at_quantile(0.99)),
        us(h.value_at_quantile(0.999)),
        us(h.max())
    )
}

fn percentiles_json(h: &Histogram<u64>) -> serde_json::Value {
    serde_json::json!({
        "count": h.len(),
        "p50_us": us(h.value_at_quantile(0.50)),
        "p99_us": us(h.value_at_quantile(0.99)),
        "p999_us": us(h.value_at_quantile(0.999)),
        "max_us": us(h.max()),
    })
}

fn main() {
    if let Ok(job) = std::env::var(CHILD_ENV) {
        echo(&Job::decode(&job), || {
            println!("READY");
            std::io::stdout().flush().unwrap();
        });
        return;
    }
    let args: Vec<String> = std::env::args().collect();
    let value = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let samples: u64 = value("--samples").map_or(20_000, |v| v.parse().expect("--samples N"));
    let modes: Vec<WaitMode> = value("--mode").map_or(WaitMode::ALL.to_vec(), |m| {
        vec![m.parse().expect("--mode events|spin|hybrid")]
    });
    let topologies = match value("--topology").as_deref() {
        None => vec![Topology::Threads, Topology::Processes],
        Some("threads") => vec![Topology::Threads],
        Some("processes") => vec![Topology::Processes],
        Some(other) => panic!("--topology threads|processes, not {other}"),
    };
    let layers = match value("--layer").as_deref() {
        None => vec![Layer::Raw, Layer::Ac3],
        Some("raw") => vec![Layer::Raw],
        Some("ac3") => vec![Layer::Ac3],
        Some(other) => panic!("--layer raw|ac3, not {other}"),
    };
    let thinks: Vec<u64> = value("--think-us").map_or(vec![0], |v| {
        v.split(',')
            .map(|t| t.parse().expect("--think-us T[,T...] (µs)"))
            .collect()
    });
    let json = args.iter().any(|a| a == "--json");
    let prefix = format!("ac3b{}_", std::process::id());
    if !json {
        print_header(samples);
    }
    let mut n = 0;
    for &topology in &topologies {
        for &mode in &modes {
            for &think_us in &thinks {
                for &layer in &layers {
                    n += 1;
                    let job = Job {
                        instance: format!("bench-{}-{n}", std::process::id()),
                        prefix: prefix.clone(),
                        mode,
                        layer,
                        count: samples + WARMUP,
                        think_us,
                    };
                    let h = run(&job, topology);
                    let topology = match topology {
                        Topology::Threads => "threads",
                        Topology::Processes => "processes",
                    };
                    if json {
                        let record = serde_json::json!({
                            "layer": layer.name(),
                            "mode": mode.as_str(),
                            "topology": topology,
                            "think_us": think_us,
                            "hop": percentiles_json(&h.hops),
                            "state_hop": percentiles_json(&h.state_hops),
                            "command_hop": percentiles_json(&h.command_hops),
                            "round_trip": percentiles_json(&h.trips),
                        });
                        println!("{record}");
                    } else {
                        println!(
                            "{:<6} {:<7} {:<9} {:>5} | {} | {:>8.2} {:>8.2} | {}   (µs)",
                            layer.name(),
                            mode.as_str(),
                            topology,
                            think_us,
                            row(&h.hops),
                            us(h.state_hops.value_at_quantile(0.5)),
                            us(h.command_hops.value_at_quantile(0.5)),
                            row(&h.trips)
                        );
                    }
                }
            }
        }
    }
    remove_domain_counter(&prefix);
}

fn print_header(samples: u64) {
    println!(
        "ipc latency, {samples} round trips per row after {WARMUP} warm-up, {} cores online",
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    println!(
        "think: the echo's busy time per state (µs); state / command: p50 of the state hop \
         (driver -> echo) and of the command hop (echo -> driver)"
    );
    println!(
        "{:<6} {:<7} {:<9} {:>5} | {:>8} {:>8} {:>8} {:>9} | {:>8} {:>8} | {:>8} {:>8} {:>8} {:>9}",
        "layer",
        "mode",
        "topology",
        "think",
        "hop p50",
        "p99",
        "p99.9",
        "max",
        "state",
        "command",
        "rt p50",
        "p99",
        "p99.9",
        "max"
    );
}

fn remove_domain_counter(prefix: &str) {
    // The bench's private iceoryx2 domain keeps one persistent node-counter segment; remove it.
    let settings = IpcSettings::new(InstanceName::new("bench").unwrap(), "ac3-bench")
        .with_resource_prefix(prefix)
        .unwrap();
    // SAFETY: every process of this private domain (prefix) has exited.
    let _ = unsafe {
        iceoryx2::testing::remove_global_mgmt_segment::<IpcService>(
            settings.config.as_ref().unwrap(),
        )
    };
}
