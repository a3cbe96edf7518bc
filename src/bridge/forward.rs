//! The forwarding threads of `ac3-bridge`: one per bridged topic, each with its own iceoryx2
//! node (ports are single-threaded) and its own Zenoh publisher or subscriber on the shared
//! session.
//!
//! - **export**: waits on the local topic as its other subscribers do (the `[wait]` mode of
//!   `services.toml`), takes each sample exactly as published ([`Subscriber::try_receive_wire`])
//!   and puts its bytes on `ac3/<instance>/<topic>`, tagged with the layout's type name.
//! - **import**: takes each Zenoh sample from a small ring (the newest 16), refuses what is
//!   not exactly one valid message of the topic's layout ([`wire::decode`], counted), and
//!   publishes the rest locally with [`crate::ipc::Publisher::forward`]: the bytes unchanged
//!   (hop stamps included), then the topic's event notification, as its own publisher would.
//!
//! Per sample, the bridge itself allocates nothing: export is a copy out of shared memory and
//! a slice; import is a borrowed view of the network buffer, one copy onto the stack and an
//! iceoryx2 send (iceoryx2 0.10's loan allocates one small block, as for every publisher, see
//! `ipc::channel`). Zenoh allocates below that: `put` copies the slice into a new buffer and
//! builds the network message; the receive path allocates the sample. The bridge is not on
//! the services' real-time path (they never wait on it beyond their budgets), so that is a cost
//! in latency, measured in `cargo bench --bench ipc --features bridge`, not a risk to a step.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::thread;
use std::time::{Duration, Instant};

use zenoh::Wait;
use zenoh::bytes::Encoding;
use zenoh::handlers::RingChannel;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::Locality;

use super::counters::TopicCounters;
use super::error::BridgeError;
use super::settings::Direction;
use super::wire;
use crate::ipc::{
    AgentAction, AgentReport, Command, EpisodeControl, Message, MpcPlan, MpcReport, PlantState,
    RunSummary, Topic, names::topic_service_name,
};
use crate::runtime::error::RuntimeError;
use crate::runtime::services::{STOP_POLL, ServiceOptions};

/// Samples an import keeps while its thread is busy; older ones are dropped first (the data
/// topics are latest-value anyway, and episode control comes a few messages at a time).
pub const IMPORT_RING: usize = 16;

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
    let f = forwarding.clone();
    let c = counters.clone();
    let handle = thread::Builder::new()
        .name(format!("bridge-{topic}"))
        .spawn(move || {
            let result = run_topic(&f, topic, direction, &c, &ready);
            // A thread that failed before it was ready still reports, so that the main thread
            // never waits for it.
            let _ = ready.send(topic);
            result
        })
        .map_err(|source| RuntimeError::Thread {
            what: topic.suffix(),
            source,
        })?;
    Ok(TopicThread { counters, handle })
}

fn run_topic(
    f: &Forwarding,
    topic: Topic,
    direction: Direction,
    c: &TopicCounters,
    ready: &mpsc::Sender<ReadySignal>,
) -> Result<(), RuntimeError> {
    macro_rules! dispatch {
        ($($variant:ident => $msg:ty),* $(,)?) => {
            match (topic, direction) {
                $(
                    (Topic::$variant, Direction::Export) => export::<$msg>(f, c, ready),
                    (Topic::$variant, Direction::Import) => import::<$msg>(f, c, ready),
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
    match topic {
        Topic::Episode | Topic::Summary | Topic::MpcReport | Topic::AgentReport => {
            Priority::DEFAULT
        }
        _ => Priority::RealTime,
    }
}

/// The encoding every sample of a layout carries: octets, with the layout's type name as schema.
pub fn layout_encoding(type_name: &str) -> Encoding {
    Encoding::APPLICATION_OCTET_STREAM.with_schema(type_name)
}

fn export<M: Message>(
    f: &Forwarding,
    c: &TopicCounters,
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
    let subscriber = node.subscriber::<M>(f.options.wait)?;
    let _ = ready.send(M::TOPIC);
    while !f.quitting() {
        let deadline = Instant::now() + STOP_POLL;
        let received = subscriber
            .waiter()
            .wait_until(deadline, || subscriber.try_receive_wire())?;
        let Some(msg) = received else {
            continue;
        };
        let mut next = Some(msg);
        while let Some((msg, from)) = next {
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

fn import<M: Message>(
    f: &Forwarding,
    c: &TopicCounters,
    ready: &mpsc::Sender<ReadySignal>,
) -> Result<(), RuntimeError> {
    let key = key_expr::<M>(&f.options);
    let layout_name = wire::type_name::<M>();
    let layout = layout_encoding(layout_name);
    let node = f.options.open_node("ac3-bridge")?;
    let mut publisher = Some(node.publisher::<M>(f.options.wait.mode)?);
    // The publisher on the other host whose samples the local port forwards.
    let mut origin: Option<u128> = None;
    let subscriber = f
        .session
        .declare_subscriber(key.clone())
        .allowed_origin(Locality::Remote)
        .with(RingChannel::new(IMPORT_RING))
        .wait()
        .map_err(|e| zenoh_error("cannot declare the subscriber of", &key, e))?;
    let _ = ready.send(M::TOPIC);
    while !f.quitting() {
        // Subscribers that joined since are connected (and get the episode topic's history).
        if let Some(p) = &publisher {
            p.update_connections()?;
        }
        let sample = match subscriber.recv_timeout(STOP_POLL) {
            Ok(Some(sample)) => sample,
            Ok(None) => continue,
            Err(e) => return Err(zenoh_error("subscriber of", &key, e)),
        };
        let bytes = sample.payload().to_bytes();
        // Zenoh's public API compares encodings, it does not hand out the schema bytes.
        let tag = (sample.encoding() == &layout).then_some(layout_name.as_bytes());
        let attachment = sample.attachment().map(|a| a.to_bytes());
        let (msg, from) = match wire::decode::<M>(&bytes, tag, attachment.as_deref()) {
            Ok(decoded) => decoded,
            Err(refusal) => {
                c.count_refused(&refusal);
                continue;
            }
        };
        if origin.is_some_and(|o| o != from) {
            // A new publisher over there (another launcher, a restarted service): a new one
            // here, so that the subscribers start its sequence afresh. The topic has one
            // publisher slot: the old port goes first.
            drop(publisher.take());
            publisher = Some(node.publisher::<M>(f.options.wait.mode)?);
        }
        origin = Some(from);
        let Some(p) = &publisher else { continue };
        match p.forward(&msg) {
            Ok(_) => c.count_forwarded(),
            Err(_) => c.count_failed(),
        }
    }
    Ok(())
}
