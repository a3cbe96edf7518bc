//! The forwarding threads of `ac3-bridge`: one per bridged topic, each with its own iceoryx2
//! node and its own Zenoh publisher or subscriber on the shared session.
//!
//! - **export**: waits on the local topic as its other subscribers do (the `[wait]` mode of
//!   `services.toml`), except that a data topic polls through a window around its next
//!   sample's predicted time (`export_spin_window_us`, [`super::due`]) and, with
//!   `export_spin_us`, after each sample ([`export_wait`]);
//!   takes each sample exactly as published ([`Subscriber::try_receive_wire`]) and puts its
//!   bytes on `ac3/<instance>/<topic>`, tagged with the layout's type name.
//! - **import**: refuses what is not exactly one valid message of the topic's layout
//!   ([`wire::decode`], counted), and publishes the rest locally with
//!   [`crate::ipc::Publisher::forward`]: the bytes unchanged (hop stamps included), then the
//!   topic's event notification, as its own publisher would. With `import_handler =
//!   "callback"` (the default) Zenoh's receive task does this itself, the port behind a mutex
//!   that the topic's thread takes only to connect new subscribers (its node and port are of
//!   iceoryx2's thread-safe flavour, [`ThreadSafeService`], so that they may move between the
//!   two threads); with `"ring"` the receive task leaves the sample in a small ring (the
//!   newest 16) for the topic's thread.
//!
//! Per sample, the bridge itself allocates nothing: export is a copy out of shared memory and
//! a slice; import is a borrowed view of the network buffer, one copy onto the stack and an
//! iceoryx2 send (iceoryx2 0.10's loan allocates one small block, as for every publisher, see
//! `ipc::channel`). Zenoh allocates below that: `put` copies the slice into a new buffer and
//! builds the network message; the receive path allocates the sample. The bridge is not on
//! the services' real-time path (they never wait on it beyond their budgets), so that is a cost
//! in latency, measured in `cargo bench --bench ipc --features bridge`, not a risk to a step.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError, mpsc};
use std::thread;
use std::time::{Duration, Instant};

use iceoryx2::service::Service;
use zenoh::Wait;
use zenoh::bytes::Encoding;
use zenoh::handlers::RingChannel;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::{Locality, Sample};

use super::counters::TopicCounters;
use super::due::DuePredictor;
use super::error::BridgeError;
use super::heartbeat::Heartbeat;
use super::settings::{Direction, ImportHandler};
use super::wire;
use crate::ipc::{
    AgentAction, AgentReport, Command, EpisodeControl, IpcNode, IpcService, Message, MpcPlan,
    MpcReport, PlantState, Publisher, RunSummary, Topic, WaitMode, WaitSettings,
    names::topic_service_name,
};
use crate::runtime::error::RuntimeError;
use crate::runtime::services::{STOP_POLL, ServiceOptions, interruptible};

/// Samples an import keeps while its thread is busy; older ones are dropped first (the data
/// topics are latest-value anyway, and episode control comes a few messages at a time).
pub const IMPORT_RING: usize = 16;

/// The iceoryx2 flavour of the `import_handler = "callback"` port, which Zenoh's receive task
/// and the topic's thread share: [`IpcService`] with mutex-protected instead of single-threaded
/// internals, so its node and ports are `Send`. Same shared-memory resources, so it talks to
/// the services' [`IpcService`] ports as any other process does.
pub type ThreadSafeService = iceoryx2::service::ipc_threadsafe::Service;

/// What every forwarding thread shares.
#[derive(Clone)]
pub struct Forwarding {
    pub options: ServiceOptions,
    pub session: zenoh::Session,
    /// Set by the main thread to end every forwarding thread (stop request, or another
    /// thread's error).
    pub quit: Arc<AtomicBool>,
    /// How long an export waits for a remote subscriber before it opens its local port.
    pub match_timeout: Duration,
    /// `bridge.toml`'s `import_handler`.
    pub import_handler: ImportHandler,
    /// `bridge.toml`'s `export_spin_us`.
    pub export_spin: Duration,
    /// `bridge.toml`'s `export_spin_window_us`: half the polling window around a data
    /// topic's next sample.
    pub export_window_half: Duration,
}

impl Forwarding {
    fn quitting(&self) -> bool {
        self.quit.load(Ordering::Relaxed)
    }
}

/// A thread's "ports open" (or "failed before that") message to the main thread.
pub type ReadySignal = Topic;

/// A running forwarding thread.
pub struct TopicThread {
    pub counters: Arc<TopicCounters>,
    /// Beaten on every pass of the thread's loop (at least every [`STOP_POLL`]).
    pub heartbeat: Arc<Heartbeat>,
    pub handle: thread::JoinHandle<Result<(), RuntimeError>>,
}

/// Starts the thread that forwards `topic` in `direction`; `ready` gets one message once its
/// ports exist (or it failed to create them: the error is returned by the thread).
pub fn spawn(
    forwarding: &Forwarding,
    topic: Topic,
    direction: Direction,
    ready: mpsc::Sender<ReadySignal>,
) -> Result<TopicThread, RuntimeError> {
    let counters = Arc::new(TopicCounters::new(topic, direction));
    let heartbeat = Arc::new(Heartbeat::new());
    let f = forwarding.clone();
    let c = counters.clone();
    let beat = heartbeat.clone();
    let handle = thread::Builder::new()
        .name(format!("bridge-{topic}"))
        .spawn(move || {
            let result = run_topic(&f, topic, direction, c, &beat, &ready);
            // A thread that failed before it was ready still reports, so that the main thread
            // never waits for it.
            let _ = ready.send(topic);
            result
        })
        .map_err(|source| RuntimeError::Thread {
            what: topic.suffix(),
            source,
        })?;
    Ok(TopicThread {
        counters,
        heartbeat,
        handle,
    })
}

fn run_topic(
    f: &Forwarding,
    topic: Topic,
    direction: Direction,
    c: Arc<TopicCounters>,
    beat: &Heartbeat,
    ready: &mpsc::Sender<ReadySignal>,
) -> Result<(), RuntimeError> {
    macro_rules! dispatch {
        ($($variant:ident => $msg:ty),* $(,)?) => {
            match (topic, direction) {
                $(
                    (Topic::$variant, Direction::Export) => export::<$msg>(f, &c, beat, ready),
                    (Topic::$variant, Direction::Import) => match f.import_handler {
                        ImportHandler::Callback => import_callback::<$msg>(f, c, beat, ready),
                        ImportHandler::Ring => import_ring::<$msg>(f, &c, beat, ready),
                    },
                )*
            }
        };
    }
    dispatch!(
        PlantState => PlantState,
        AgentAction => AgentAction,
        MpcPlan => MpcPlan,
        Command => Command,
        Episode => EpisodeControl,
        Summary => RunSummary,
        MpcReport => MpcReport,
        AgentReport => AgentReport,
    )
}

/// The Zenoh key expression of `M`'s topic: the iceoryx2 service name, `ac3/<instance>/<topic>`.
pub fn key_expr<M: Message>(options: &ServiceOptions) -> String {
    topic_service_name(&options.instance, M::TOPIC)
}

fn zenoh_error(what: &'static str, key: &str, source: zenoh::Error) -> RuntimeError {
    BridgeError::Port {
        what,
        key: key.to_string(),
        source,
    }
    .into()
}

/// Data topics go out as real-time, express (unbatched) messages; episode control, summaries
/// and the services' reports at the default priority. Congestion drops rather than blocks: a stalled peer must
/// not stall the bridge (the receiving services count the gap).
fn priority_of(topic: Topic) -> Priority {
    if is_data(topic) {
        Priority::RealTime
    } else {
        Priority::DEFAULT
    }
}

/// The topics of the control loop, one sample per step (the others come a few per episode).
fn is_data(topic: Topic) -> bool {
    !matches!(
        topic,
        Topic::Episode | Topic::Summary | Topic::MpcReport | Topic::AgentReport
    )
}

/// How an export of `topic` waits for its local samples: as the instance's subscribers do,
/// except that a data topic with a spin budget polls (yielding) for it before it blocks
/// (`hybrid`, which mixes with `events` on a topic). A `spin` instance stays `spin`: its
/// publishers do not notify.
pub fn export_wait(instance_wait: WaitSettings, topic: Topic, spin: Duration) -> WaitSettings {
    if spin.is_zero() || !is_data(topic) || instance_wait.mode == WaitMode::Spin {
        return instance_wait;
    }
    WaitSettings {
        mode: WaitMode::Hybrid,
        hybrid_spin_us: spin.as_micros() as u64,
    }
}

/// The encoding every sample of a layout carries: octets, with the layout's type name as schema.
pub fn layout_encoding(type_name: &str) -> Encoding {
    Encoding::APPLICATION_OCTET_STREAM.with_schema(type_name)
}

fn export<M: Message>(
    f: &Forwarding,
    c: &TopicCounters,
    beat: &Heartbeat,
    ready: &mpsc::Sender<ReadySignal>,
) -> Result<(), RuntimeError> {
    let key = key_expr::<M>(&f.options);
    let publisher = f
        .session
        .declare_publisher(key.clone())
        .encoding(layout_encoding(wire::type_name::<M>()))
        .congestion_control(CongestionControl::Drop)
        .priority(priority_of(M::TOPIC))
        .express(true)
        .wait()
        .map_err(|e| zenoh_error("cannot declare the publisher of", &key, e))?;
    // The local port opens once the other side listens (see `BridgeSettings::match_timeout_s`).
    let give_up = Instant::now() + f.match_timeout;
    loop {
        let matched = publisher
            .matching_status()
            .wait()
            .map_err(|e| zenoh_error("matching status of", &key, e))?
            .matching();
        beat.beat();
        if matched || f.quitting() {
            break;
        }
        if Instant::now() >= give_up {
            eprintln!(
                "ac3-bridge: {key}: no remote subscriber within {} s; forwarding once one appears",
                f.match_timeout.as_secs_f64()
            );
            break;
        }
        thread::sleep(Duration::from_millis(20));
    }
    let node = f.options.open_node("ac3-bridge")?;
    let subscriber = node.subscriber::<M>(export_wait(f.options.wait, M::TOPIC, f.export_spin))?;
    let _ = ready.send(M::TOPIC);
    // The local publisher of the last sample forwarded, until it leaves the topic.
    let mut last_from = None;
    let mut due = DuePredictor::new();
    let window_half = if is_data(M::TOPIC) {
        f.export_window_half
    } else {
        Duration::ZERO
    };
    while !f.quitting() {
        beat.beat();
        let now = Instant::now();
        let deadline = now + STOP_POLL;
        let poll = || subscriber.try_receive_wire();
        // A signal (SIGCONT after a SIGSTOP) is a wake-up, not an error.
        let received = interruptible(match due.window(now, window_half) {
            Some((from, end)) => subscriber
                .waiter()
                .wait_in_window(from, end, deadline, poll),
            None => subscriber.waiter().wait_until(deadline, poll),
        })?;
        let Some(msg) = received else {
            // A publisher that left sends nothing: it is looked for only when nothing came.
            if let Some(from) = last_from
                && !subscriber.has_publisher(from)
            {
                last_from = None;
                let origin = wire::encode_origin(from.value());
                if publisher
                    .put(&[][..])
                    .encoding(layout_encoding(wire::ORIGIN_LEFT))
                    .attachment(&origin[..])
                    .wait()
                    .is_err()
                {
                    c.count_failed();
                }
            }
            continue;
        };
        due.arrived(Instant::now());
        let mut next = Some(msg);
        while let Some((msg, from)) = next {
            last_from = Some(from);
            let origin = wire::encode_origin(from.value());
            match publisher
                .put(wire::encode(&msg))
                .attachment(&origin[..])
                .wait()
            {
                Ok(()) => c.count_forwarded(),
                Err(_) => c.count_failed(),
            }
            next = subscriber.try_receive_wire()?;
        }
    }
    Ok(())
}

/// An import's local side: the topic's publisher and what a Zenoh sample is checked against.
struct ImportPort<M: Message, S: Service = IpcService> {
    /// Declared before `node`: dropped first.
    publisher: Option<Publisher<M, S>>,
    node: IpcNode<S>,
    mode: WaitMode,
    layout: Encoding,
    layout_name: &'static str,
    /// The encoding of the "origin left" notice ([`wire::ORIGIN_LEFT`]).
    origin_left: Encoding,
    /// The publisher on the other host whose samples the local port forwards.
    origin: Option<u128>,
}

impl<M: Message, S: Service> ImportPort<M, S> {
    fn open(f: &Forwarding) -> Result<Self, RuntimeError> {
        let node = IpcNode::<S>::open_flavour(&f.options.ipc_settings("ac3-bridge")?)?;
        let publisher = Some(node.publisher::<M>(f.options.wait.mode)?);
        let layout_name = wire::type_name::<M>();
        Ok(Self {
            publisher,
            node,
            mode: f.options.wait.mode,
            layout: layout_encoding(layout_name),
            layout_name,
            origin_left: layout_encoding(wire::ORIGIN_LEFT),
            origin: None,
        })
    }

    /// Subscribers that joined since are connected (and get the episode topic's history).
    fn update_connections(&self) -> Result<(), RuntimeError> {
        if let Some(p) = &self.publisher {
            p.update_connections()?;
        }
        Ok(())
    }

    /// Checks one Zenoh sample and publishes it locally, or drops and counts it. Errs only
    /// when the local port cannot be re-created.
    fn handle(&mut self, sample: &Sample, c: &TopicCounters) -> Result<(), RuntimeError> {
        // A borrowed view when Zenoh's buffer is contiguous (one small message always is).
        let bytes = sample.payload().to_bytes();
        // Zenoh's public API compares encodings, it does not hand out the schema bytes.
        let tag = (sample.encoding() == &self.layout).then_some(self.layout_name.as_bytes());
        let attachment = sample.attachment().map(|a| a.to_bytes());
        if sample.encoding() == &self.origin_left {
            match wire::decode_origin_left(&bytes, attachment.as_deref()) {
                // The publisher over there left its topic: this port goes too, so that a
                // service subscribing later gets none of its history (as on one host). The
                // next sample opens a new one.
                Ok(from) if self.origin == Some(from) => {
                    drop(self.publisher.take());
                    self.origin = None;
                }
                // Of a publisher this port no longer forwards.
                Ok(_) => {}
                Err(refusal) => c.count_refused(&refusal),
            }
            return Ok(());
        }
        let (msg, from) = match wire::decode::<M>(&bytes, tag, attachment.as_deref()) {
            Ok(decoded) => decoded,
            Err(refusal) => {
                c.count_refused(&refusal);
                return Ok(());
            }
        };
        if self.origin.is_some_and(|o| o != from) {
            // A new publisher over there (another launcher, a restarted service): a new one
            // here, so that the subscribers start its sequence afresh. The topic has one
            // publisher slot: the old port goes first.
            drop(self.publisher.take());
        }
        if self.publisher.is_none() {
            self.publisher = Some(self.node.publisher::<M>(self.mode)?);
        }
        self.origin = Some(from);
        if let Some(p) = &self.publisher {
            match p.forward(&msg) {
                Ok(_) => c.count_forwarded(),
                Err(_) => c.count_failed(),
            }
        }
        Ok(())
    }
}

/// An [`ImportPort`] that Zenoh's receive task may use: `Send` because its node and port are
/// of the thread-safe flavour.
struct SharedPort<M: Message> {
    port: ImportPort<M, ThreadSafeService>,
    /// The first error of the receive task (a port that could not be re-created); the topic's
    /// thread returns it, and the receive task drops samples meanwhile.
    error: Option<RuntimeError>,
}

fn lock<M: Message>(shared: &Mutex<SharedPort<M>>) -> std::sync::MutexGuard<'_, SharedPort<M>> {
    // A panic in the receive task leaves the port as it was between two samples.
    shared.lock().unwrap_or_else(PoisonError::into_inner)
}

/// `import_handler = "callback"`: Zenoh's receive task publishes each sample locally; this
/// thread connects new local subscribers every [`STOP_POLL`] and watches for quit and errors.
fn import_callback<M: Message>(
    f: &Forwarding,
    c: Arc<TopicCounters>,
    beat: &Heartbeat,
    ready: &mpsc::Sender<ReadySignal>,
) -> Result<(), RuntimeError> {
    let key = key_expr::<M>(&f.options);
    let shared = Arc::new(Mutex::new(SharedPort {
        port: ImportPort::<M, ThreadSafeService>::open(f)?,
        error: None,
    }));
    let in_task = shared.clone();
    let subscriber = f
        .session
        .declare_subscriber(key.clone())
        .allowed_origin(Locality::Remote)
        .callback(move |sample: Sample| {
            let mut s = lock(&in_task);
            if s.error.is_some() {
                c.count_failed();
                return;
            }
            if let Err(e) = s.port.handle(&sample, &c) {
                c.count_failed();
                s.error = Some(e);
            }
        })
        .wait()
        .map_err(|e| zenoh_error("cannot declare the subscriber of", &key, e))?;
    let _ = ready.send(M::TOPIC);
    let mut result = Ok(());
    while !f.quitting() {
        // Beaten after the lock: a receive task hung inside the port stalls this thread too.
        {
            let mut s = lock(&shared);
            if let Some(e) = s.error.take() {
                result = Err(e);
                break;
            }
            if let Err(e) = s.port.update_connections() {
                result = Err(e);
                break;
            }
        }
        beat.beat();
        thread::sleep(STOP_POLL);
    }
    // Undeclared first: the receive task holds no sample of this topic afterwards.
    drop(subscriber);
    result
}

/// `import_handler = "ring"`: the receive task leaves each sample in a ring of
/// [`IMPORT_RING`]; this thread takes and publishes them.
fn import_ring<M: Message>(
    f: &Forwarding,
    c: &TopicCounters,
    beat: &Heartbeat,
    ready: &mpsc::Sender<ReadySignal>,
) -> Result<(), RuntimeError> {
    let key = key_expr::<M>(&f.options);
    let mut port = ImportPort::<M, IpcService>::open(f)?;
    let subscriber = f
        .session
        .declare_subscriber(key.clone())
        .allowed_origin(Locality::Remote)
        .with(RingChannel::new(IMPORT_RING))
        .wait()
        .map_err(|e| zenoh_error("cannot declare the subscriber of", &key, e))?;
    let _ = ready.send(M::TOPIC);
    while !f.quitting() {
        beat.beat();
        port.update_connections()?;
        let sample = match subscriber.recv_timeout(STOP_POLL) {
            Ok(Some(sample)) => sample,
            Ok(None) => continue,
            Err(e) => return Err(zenoh_error("subscriber of", &key, e)),
        };
        port.handle(&sample, c)?;
    }
    Ok(())
}
