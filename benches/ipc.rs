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
//! With the `bridge` feature two more layers run (processes, `events` only): `zenoh`, a bare
//! Zenoh publish → subscribe hop of the same payloads between two sessions on 127.0.0.1 (each
//! listens on its own port and connects to the other's, no scouting, the bridge's QoS: express,
//! real-time priority, drop on congestion), and `bridged`, the ac3 layer between two iceoryx2
//! domains through two `ac3-bridge` processes over the same kind of endpoints: each hop is
//! iceoryx2 → bridge → Zenoh → bridge → iceoryx2, all on one host, so its stamps compare.
//! `--bridge LIST` (default `callback+window0,callback,callback+spin500+window0`) runs the bridged layer once per
//! bridge setting: `ring` or `callback` is `import_handler`, `+spinN` sets `export_spin_us = N`,
//! `+windowN` sets `export_spin_window_us = N` (otherwise the shipped defaults hold).
//!
//! ```text
//! cargo bench --bench ipc                       # everything
//! cargo bench --bench ipc --features bridge -- --layer zenoh,bridged --topology processes
//! cargo bench --bench ipc --features bridge -- --layer bridged --bridge callback,callback+spin500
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
    /// Bare Zenoh between two sessions (the `bridge` feature).
    Zenoh,
    /// The ac3 layer across two domains joined by two `ac3-bridge` processes.
    Bridged,
}

impl Layer {
    fn name(self) -> &'static str {
        match self {
            Layer::Ac3 => "ac3",
            Layer::Raw => "raw",
            Layer::Zenoh => "zenoh",
            Layer::Bridged => "bridged",
        }
    }

    fn parse(name: &str) -> Layer {
        match name {
            "ac3" => Layer::Ac3,
            "raw" => Layer::Raw,
            "zenoh" => Layer::Zenoh,
            "bridged" => Layer::Bridged,
            other => panic!("--layer raw|ac3|zenoh|bridged, not {other}"),
        }
    }

    /// Layers that cross Zenoh run between processes, in `events` mode only.
    fn networked(self) -> bool {
        matches!(self, Layer::Zenoh | Layer::Bridged)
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
    /// zenoh: the echo's Zenoh config file; bridged: the echo's iceoryx2 prefix; else `-`.
    peer: String,
}

impl Job {
    fn encode(&self) -> String {
        format!(
            "{} {} {} {} {} {} {}",
            self.instance,
            self.prefix,
            self.mode,
            self.layer.name(),
            self.count,
            self.think_us,
            self.peer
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
            layer: Layer::parse(parts[3]),
            count: parts[4].parse().unwrap(),
            think_us: parts[5].parse().unwrap(),
            peer: parts[6].to_string(),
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
        // Stamped after the loan. The channel layer (`Publisher::send`) stamps before it, so an
        // ac3 hop also contains the loan (a fraction of a µs).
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
        #[cfg(feature = "bridge")]
        Layer::Zenoh => zenoh_layer::echo(job, ready),
        // The echo of the bridged layer is the ac3 layer in the other domain.
        #[cfg(feature = "bridge")]
        Layer::Bridged => ac3_echo(
            &Job {
                prefix: job.peer.clone(),
                ..job.clone()
            },
            ready,
        ),
        #[cfg(not(feature = "bridge"))]
        Layer::Zenoh | Layer::Bridged => panic!("the zenoh layers need --features bridge"),
    }
}

fn drive(job: &Job, h: &mut Histograms) {
    match job.layer {
        Layer::Ac3 | Layer::Bridged => ac3_drive(job, h),
        Layer::Raw => raw_drive(job, h),
        #[cfg(feature = "bridge")]
        Layer::Zenoh => zenoh_layer::drive(job, h),
        #[cfg(not(feature = "bridge"))]
        Layer::Zenoh => panic!("the zenoh layers need --features bridge"),
    }
}

// ---------------------------------------------------------------------------------------------
// Bare Zenoh, and the two bridges of the bridged layer (the `bridge` feature).

#[cfg(feature = "bridge")]
mod zenoh_layer {
    use std::path::{Path, PathBuf};
    use std::process::{Child, Command as Process, Stdio};

    use zenoh::Wait;
    use zenoh::handlers::RingChannel;
    use zenoh::qos::{CongestionControl, Priority};

    use super::*;

    /// A port nobody listens on now.
    fn free_port() -> u16 {
        std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port()
    }

    fn shipped(name: &str) -> String {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("configs")
            .join(name);
        std::fs::read_to_string(path).unwrap()
    }

    /// The shipped Zenoh configs of both sides with two fresh ports in place of 7447/7448,
    /// written into `dir`: (driver's, echo's).
    pub fn configs(dir: &Path) -> (PathBuf, PathBuf) {
        let (a, b) = (free_port(), free_port());
        let ports = |text: String| {
            text.replace("127.0.0.1:7447", &format!("127.0.0.1:{a}"))
                .replace("127.0.0.1:7448", &format!("127.0.0.1:{b}"))
        };
        let driver = dir.join("zenoh-a.json5");
        let echo = dir.join("zenoh-b.json5");
        std::fs::write(&driver, ports(shipped("zenoh-plant.json5"))).unwrap();
        std::fs::write(&echo, ports(shipped("zenoh-controllers.json5"))).unwrap();
        (driver, echo)
    }

    fn session(config: &Path) -> zenoh::Session {
        zenoh::open(zenoh::Config::from_file(config).unwrap())
            .wait()
            .unwrap()
    }

    struct End<Tx: Message> {
        _session: zenoh::Session,
        publisher: zenoh::pubsub::Publisher<'static>,
        subscriber:
            zenoh::pubsub::Subscriber<zenoh::handlers::RingChannelHandler<zenoh::sample::Sample>>,
        _tx: std::marker::PhantomData<Tx>,
    }

    fn end<Tx: Message>(config: &Path, job: &Job, tx: &str, rx: &str) -> End<Tx> {
        let session = session(config);
        let publisher = session
            .declare_publisher(format!("ac3bench/{}/{tx}", job.instance))
            .congestion_control(CongestionControl::Drop)
            .priority(Priority::RealTime)
            .express(true)
            .wait()
            .unwrap();
        let subscriber = session
            .declare_subscriber(format!("ac3bench/{}/{rx}", job.instance))
            .with(RingChannel::new(16))
            .wait()
            .unwrap();
        End {
            _session: session,
            publisher,
            subscriber,
            _tx: std::marker::PhantomData,
        }
    }

    impl<Tx: Message> End<Tx> {
        /// Waits until the other side's subscriber has been declared here.
        fn wait_matched(&self) {
            while !self.publisher.matching_status().wait().unwrap().matching() {
                std::thread::sleep(Duration::from_millis(10));
            }
        }

        fn send(&self, msg: &mut Tx) {
            msg.hop_mut().publish_ns = monotonic_ns();
            self.publisher
                .put(ac3mpc::bridge::wire::encode(msg))
                .wait()
                .unwrap();
        }

        fn receive<Rx: Message>(&self) -> Rx {
            let sample = self
                .subscriber
                .recv_timeout(TIMEOUT)
                .unwrap()
                .expect("zenoh: no message within the timeout");
            let received_ns = monotonic_ns();
            let bytes = sample.payload().to_bytes();
            assert_eq!(bytes.len(), std::mem::size_of::<Rx>());
            // SAFETY: the length is Rx's; every bit pattern is a valid Rx (integers, floats).
            let mut msg: Rx = unsafe { std::ptr::read_unaligned(bytes.as_ptr().cast()) };
            msg.hop_mut().receive_ns = received_ns;
            msg
        }
    }

    pub fn echo(job: &Job, ready: impl FnOnce()) {
        let end = end::<Command>(Path::new(&job.peer), job, "command", "plant_state");
        ready();
        for n in 0..job.count {
            let state: PlantState = end.receive();
            if n == 0 {
                // The driver declared its subscriber before it sent: it is known here by now
                // or shortly.
                end.wait_matched();
            }
            job.think(state.hop.receive_ns);
            end.send(&mut Command {
                seq: state.seq,
                mpc_state_hop: state.hop,
                ..Default::default()
            });
        }
    }

    pub fn drive(job: &Job, h: &mut Histograms) {
        let config = Path::new(&job.peer).with_file_name("zenoh-a.json5");
        let end = end::<PlantState>(&config, job, "plant_state", "command");
        end.wait_matched();
        let mut state = PlantState::default();
        for seq in 0..job.count {
            state.seq = seq;
            end.send(&mut state);
            let command: Command = end.receive();
            assert_eq!(command.seq, seq);
            if seq >= WARMUP {
                h.record(&state, &command);
            }
        }
    }

    /// The two bridges of the bridged layer: the driver's domain (`job.prefix`) exports
    /// plant_state and imports command, the echo's (`job.peer`) the mirror image.
    pub struct Bridges {
        children: Vec<Child>,
        /// When both were ready, and their CPU time by then, s.
        ready_at: std::time::Instant,
        cpu_at_ready_s: f64,
    }

    /// User + system CPU time of process `pid` so far, s (`/proc/<pid>/stat`).
    fn cpu_s(pid: u32) -> f64 {
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
        // The fields after the command name (which is in parentheses).
        let fields: Vec<&str> = stat
            .rsplit_once(')')
            .map_or(vec![], |(_, rest)| rest.split_whitespace().collect());
        let ticks = |i: usize| {
            fields
                .get(i)
                .and_then(|v| v.parse::<f64>().ok())
                .unwrap_or(0.0)
        };
        // SAFETY: sysconf has no preconditions.
        let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
        // utime and stime are fields 14 and 15 of stat(5), 12 and 13 after the name.
        (ticks(11) + ticks(12)) / hz
    }

    impl Bridges {
        /// `settings`: the lines of `bridge.toml` above `[topics]` besides `zenoh_config`.
        pub fn start(job: &Job, dir: &Path, settings_lines: &str) -> Self {
            let (za, zb) = configs(dir);
            let mut children = Vec::new();
            for (prefix, zenoh, topics) in [
                (
                    &job.prefix,
                    &za,
                    "plant_state = \"export\"\ncommand = \"import\"\n",
                ),
                (
                    &job.peer,
                    &zb,
                    "plant_state = \"import\"\ncommand = \"export\"\n",
                ),
            ] {
                let settings = dir.join(format!("bridge-{prefix}.toml"));
                std::fs::write(
                    &settings,
                    format!(
                        "zenoh_config = {:?}\n{settings_lines}[topics]\n{topics}",
                        zenoh.display().to_string()
                    ),
                )
                .unwrap();
                let child = Process::new(env!("CARGO_BIN_EXE_ac3-bridge"))
                    .arg("--config")
                    .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("configs"))
                    .args(["--instance", &job.instance, "--iox-prefix", prefix])
                    .args(["--wait", job.mode.as_str(), "--settings"])
                    .arg(&settings)
                    .stdout(Stdio::null())
                    .stderr(Stdio::piped())
                    .spawn()
                    .unwrap();
                children.push(child);
            }
            // Ready once every topic's ports are open and every export matched.
            for child in &mut children {
                let mut line = String::new();
                let mut err = BufReader::new(child.stderr.take().unwrap());
                while !line.contains("ac3-bridge: ready") {
                    line.clear();
                    assert!(err.read_line(&mut line).unwrap() > 0, "bridge exited");
                }
                // The counters at exit go nowhere.
                std::thread::spawn(move || std::io::copy(&mut err, &mut std::io::sink()));
            }
            Self {
                cpu_at_ready_s: children.iter().map(|c| cpu_s(c.id())).sum(),
                ready_at: std::time::Instant::now(),
                children,
            }
        }
    }

    impl Drop for Bridges {
        fn drop(&mut self) {
            // What the bridges cost: their CPU (both processes, from ready to the end of the
            // row) per second of the row (1.0 = one core busy), on stderr next to the row.
            let wall_s = self.ready_at.elapsed().as_secs_f64();
            let cpu: f64 =
                self.children.iter().map(|c| cpu_s(c.id())).sum::<f64>() - self.cpu_at_ready_s;
            eprintln!(
                "bridges: {cpu:.2} s CPU in {wall_s:.2} s ({:.2} cores)",
                cpu / wall_s
            );
            for child in &mut self.children {
                // SAFETY: kill(2) on a child of this bench that has not been waited for.
                unsafe {
                    libc::kill(child.id() as i32, libc::SIGTERM);
                }
                let _ = child.wait();
            }
        }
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

/// One setting of the bridged layer's bridges (`--bridge`): `ring` | `callback`, then
/// optionally `+spinN` and `+windowN`.
#[derive(Debug, Clone, PartialEq, Eq)]
struct BridgeVariant(String);

impl BridgeVariant {
    /// The `bridge.toml` lines of this variant.
    #[cfg_attr(not(feature = "bridge"), allow(dead_code))]
    fn settings_lines(&self) -> String {
        let mut parts = self.0.split('+');
        let handler = parts.next().unwrap_or_default();
        assert!(
            matches!(handler, "ring" | "callback"),
            "--bridge ring|callback[+spinN][+windowN], not {}",
            self.0
        );
        let mut lines = format!("import_handler = \"{handler}\"\n");
        let usage = || -> ! { panic!("--bridge ring|callback[+spinN][+windowN], not {}", self.0) };
        for part in parts {
            let (key, n) = if let Some(n) = part.strip_prefix("spin") {
                ("export_spin_us", n)
            } else if let Some(n) = part.strip_prefix("window") {
                ("export_spin_window_us", n)
            } else {
                usage()
            };
            let us: u64 = n.parse().unwrap_or_else(|_| usage());
            lines.push_str(&format!("{key} = {us}\n"));
        }
        lines
    }
}

fn run(job: &Job, topology: Topology, bridge: &BridgeVariant) -> Histograms {
    #[cfg(not(feature = "bridge"))]
    let _ = bridge;
    let mut h = Histograms::new();
    match topology {
        Topology::Threads => std::thread::scope(|s| {
            let (tx, rx) = std::sync::mpsc::channel();
            s.spawn(|| echo(job, move || tx.send(()).unwrap()));
            rx.recv_timeout(TIMEOUT).expect("echo thread not ready");
            drive(job, &mut h);
        }),
        Topology::Processes => {
            #[cfg(feature = "bridge")]
            let dir = tempfile::tempdir().unwrap();
            #[cfg(feature = "bridge")]
            let mut job = job.clone();
            #[cfg(feature = "bridge")]
            if job.layer == Layer::Zenoh {
                job.peer = zenoh_layer::configs(dir.path())
                    .1
                    .to_string_lossy()
                    .into_owned();
            }
            #[cfg(feature = "bridge")]
            let job = &job;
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
            #[cfg(feature = "bridge")]
            let _bridges = (job.layer == Layer::Bridged)
                .then(|| zenoh_layer::Bridges::start(job, dir.path(), &bridge.settings_lines()));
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
        None if cfg!(feature = "bridge") => {
            vec![Layer::Raw, Layer::Ac3, Layer::Zenoh, Layer::Bridged]
        }
        None => vec![Layer::Raw, Layer::Ac3],
        Some(list) => list.split(',').map(Layer::parse).collect(),
    };
    let thinks: Vec<u64> = value("--think-us").map_or(vec![0], |v| {
        v.split(',')
            .map(|t| t.parse().expect("--think-us T[,T...] (µs)"))
            .collect()
    });
    let bridges: Vec<BridgeVariant> = value("--bridge")
        .unwrap_or_else(|| "callback+window0,callback,callback+spin500+window0".into())
        .split(',')
        .map(|v| BridgeVariant(v.to_string()))
        .collect();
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
                    let variants: &[BridgeVariant] = if layer == Layer::Bridged {
                        &bridges
                    } else {
                        &bridges[..1]
                    };
                    for bridge in variants {
                        if layer.networked()
                            && (topology == Topology::Threads || mode != WaitMode::Events)
                        {
                            continue;
                        }
                        n += 1;
                        let job = Job {
                            instance: format!("bench-{}-{n}", std::process::id()),
                            prefix: prefix.clone(),
                            mode,
                            layer,
                            count: samples + WARMUP,
                            think_us,
                            peer: if layer == Layer::Bridged {
                                format!("{prefix}peer_")
                            } else {
                                "-".into()
                            },
                        };
                        let h = run(&job, topology, bridge);
                        let topology = match topology {
                            Topology::Threads => "threads",
                            Topology::Processes => "processes",
                        };
                        if json {
                            let record = serde_json::json!({
                                "layer": layer.name(),
                            "bridge": (layer == Layer::Bridged).then(|| bridge.0.clone()),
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
                                if layer == Layer::Bridged {
                                    format!("bridged[{}]", bridge.0)
                                } else {
                                    layer.name().to_string()
                                },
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
    }
    remove_domain_counter(&prefix);
    remove_domain_counter(&format!("{prefix}peer_"));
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
