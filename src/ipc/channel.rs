//! Typed publishers and subscribers of one topic, with their wake-up events.
//!
//! A topic is an iceoryx2 publish-subscribe service (the data) plus an event service (the
//! wake-ups). A [`Publisher`] writes the payload into a loaned shared-memory sample, stamps
//! `hop.publish_ns`, sends, then notifies. A [`Subscriber`] copies each sample out (payloads are
//! `Copy`), stamps `hop.receive_ns` in its copy, validates it, checks its sequence and hands
//! out only valid, fresh messages; the rest are counted in [`ReceiveStats`]. Its [`Waiter`]
//! implements the three [`WaitMode`]s.
//!
//! After setup this layer allocates nothing per message: sending is loan + write + send +
//! notify, receiving is a copy, waiting is a poll loop or a timed wait on the listener. One
//! caveat lies below this layer: iceoryx2 0.10's `Publisher::loan_uninit` heap-allocates one
//! small shared-state block per loaned sample (freed on send). `tests/ipc.rs` checks with a
//! counting allocator that receive and wait allocate nothing and send at most that one block.
//!
//! The data services keep one slot per subscriber with safe overflow ("latest value"): a slow
//! reader finds the newest sample, never a queue of stale ones. In lockstep at most one message
//! per topic is in flight, so nothing is lost; in realtime a reader that falls behind sees a
//! sequence gap, which the tracker counts. Episode control and summaries keep a small queue
//! instead, because every command counts, and a short history, so that a process that
//! (re)starts in the middle of an episode learns it (the last Reset and Start) and a launcher
//! that connects late still reads the result. iceoryx2 delivers history from the publisher's
//! side, when it next sends or calls [`Publisher::update_connections`].

use std::cell::Cell;
use std::hint;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::identifiers::{UniqueNodeId, UniquePublisherId};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::{Publisher as RawPublisher, PublisherCreateError};
use iceoryx2::port::subscriber::Subscriber as RawSubscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::{AttributeVerifier, CallbackProgression, Node, PortFactory};
use iceoryx2::service::Service;
use iceoryx2::service::attribute::{AttributeKey, AttributeValue};
use iceoryx2::service::builder::event::{EventOpenError, EventOpenOrCreateError};
use iceoryx2::service::port_factory::{event, publish_subscribe};

use super::IpcService;
use super::clock::monotonic_ns;
use super::error::{IpcError, TransferFailure};
use super::messages::{Message, MessageError};
use super::names::{InstanceName, Topic, TopicNames};
use super::sequence::SeqTracker;
use super::wait::{WaitMode, WaitSettings};

/// Attribute of a topic's event service saying whether its publishers notify.
pub const NOTIFY_ATTRIBUTE: &str = "ac3.notify";

/// Episode-control messages a late subscriber receives on connection: enough for the last
/// Reset and Start behind a few start-up probes (see `runtime::supervision::launcher`).
pub const EPISODE_HISTORY: usize = 4;

/// Samples a recorder's subscriber buffers on a data topic ([`ChannelSettings::max_buffer_size`]):
/// a recorder descheduled for up to this many steps of the loop loses nothing. 1024 steps are
/// 10 s at the realtime 100 Hz, and 0.1–0.3 s of a lockstep loop (a step in ~100–250 µs on
/// two cores), longer than the VM's 5–14 ms vCPU stalls by an order of magnitude. What it
/// costs is shared memory: each publisher holds (buffer + 1 borrowed) samples per subscriber
/// slot, 4 × 1025 × 592 bytes = 2.4 MB for the largest message (`MpcPlan`).
pub const RECORDER_BUFFER: usize = 1024;

/// Sizing of a topic's services. Every endpoint of a topic uses the same values (iceoryx2
/// refuses to open a service with smaller limits than requested).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChannelSettings {
    /// Samples buffered per consumer's subscriber; 1 = latest value (the services act on the
    /// newest state, plan or command, never on a queue of old ones).
    pub buffer_size: usize,
    /// The largest buffer a subscriber may ask for (the service's
    /// `subscriber_max_buffer_size`): [`RECORDER_BUFFER`] on the data topics, so that a
    /// recorder ([`super::IpcNode::recording_subscriber`]) queues what it has not written yet
    /// while the consumers keep their latest value; `buffer_size` elsewhere.
    pub max_buffer_size: usize,
    /// Samples a late subscriber receives on connection.
    pub history_size: usize,
    /// Publishers per topic: 1, the owner. A restarted or replacement process (a HIL
    /// bridge) takes over once the old one's resources are cleaned (the services clean dead
    /// nodes at start, the launcher before a restart). A topic created by someone else with
    /// more slots still has one accepted publisher: subscribers drop the others' samples.
    pub max_publishers: usize,
    /// Subscribers per topic: the consumers, a recorder (bench harness) and a spare.
    pub max_subscribers: usize,
    /// Nodes that may open the topic.
    pub max_nodes: usize,
}

impl ChannelSettings {
    /// The sizing of `topic`.
    pub const fn for_topic(topic: Topic) -> Self {
        match topic {
            Topic::PlantState | Topic::AgentAction | Topic::MpcPlan | Topic::Command => Self {
                buffer_size: 1,
                max_buffer_size: RECORDER_BUFFER,
                history_size: 0,
                max_publishers: 1,
                max_subscribers: 4,
                max_nodes: 8,
            },
            // The history holds at least the last Reset and Start, so that a service restarted
            // mid-episode (after a crash) re-joins the running episode.
            Topic::Episode => Self {
                buffer_size: 8,
                max_buffer_size: 8,
                history_size: EPISODE_HISTORY,
                max_publishers: 1,
                max_subscribers: 8,
                max_nodes: 8,
            },
            // One retained summary lets a launcher that connects late still read the result.
            Topic::Summary => Self {
                buffer_size: 4,
                max_buffer_size: 4,
                history_size: 1,
                max_publishers: 1,
                max_subscribers: 4,
                max_nodes: 8,
            },
            // Reports are cumulative: a reader needs the newest of each process; a short
            // queue keeps a dead process's last one behind its successor's first. The last
            // one is retained: it tells a client of long-lived services (whose plant may have
            // restarted without its summary) which episode the service began last.
            Topic::MpcReport | Topic::AgentReport => Self {
                buffer_size: 4,
                max_buffer_size: 4,
                history_size: 1,
                max_publishers: 1,
                max_subscribers: 4,
                max_nodes: 8,
            },
        }
    }
}

/// The last episode Reset a process's subscribers accepted, shared by every subscriber of
/// one [`super::IpcNode`]: the episode-control subscriber that accepts a Reset bumps the
/// generation, and each data subscriber, at its next message, pins its sequence tracker to
/// the Reset's episode ([`SeqTracker::pin_episode`]). The loops need not reset their
/// subscribers one by one, and none can be forgotten.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EpisodeEpoch {
    /// Resets accepted so far.
    pub generation: u64,
    /// The episode of the last one.
    pub episode_id: u64,
}

/// The [`EpisodeEpoch`] of one node, shared by its subscribers. Atomic so that a node of a
/// thread-safe service flavour stays `Send`; read once per message, written at a Reset. With
/// subscribers of one node on several threads a reader may pair a generation with a newer
/// episode id, and then re-pins at the next message: no Reset is lost.
#[derive(Debug, Clone, Default)]
pub(super) struct SharedEpoch(Arc<EpochCell>);

#[derive(Debug, Default)]
struct EpochCell {
    generation: AtomicU64,
    episode_id: AtomicU64,
}

impl SharedEpoch {
    fn get(&self) -> EpisodeEpoch {
        let generation = self.0.generation.load(Ordering::Acquire);
        EpisodeEpoch {
            generation,
            episode_id: self.0.episode_id.load(Ordering::Relaxed),
        }
    }

    /// A Reset of `episode_id` was accepted: the next generation.
    fn advance(&self, episode_id: u64) {
        self.0.episode_id.store(episode_id, Ordering::Relaxed);
        self.0.generation.fetch_add(1, Ordering::Release);
    }
}

/// Whether a topic's sequence restarts at every episode Reset: the data topics.
const fn follows_resets(topic: Topic) -> bool {
    matches!(
        topic,
        Topic::PlantState | Topic::AgentAction | Topic::MpcPlan | Topic::Command
    )
}

type DataFactory<M, S> = publish_subscribe::PortFactory<S, M, ()>;
type EventFactory<S> = event::PortFactory<S>;
/// A topic's names and its two services.
type OpenedTopic<M, S> = (TopicNames, DataFactory<M, S>, EventFactory<S>);

fn open_topic<M: Message, S: Service>(
    node: &Node<S>,
    instance: &InstanceName,
    mode: WaitMode,
    settings: ChannelSettings,
) -> Result<OpenedTopic<M, S>, IpcError> {
    let names = TopicNames::new(instance, M::TOPIC)?;
    let data = node
        .service_builder(&names.data)
        .publish_subscribe::<M>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(settings.max_buffer_size)
        .history_size(settings.history_size)
        .subscriber_max_borrowed_samples(1)
        .max_publishers(settings.max_publishers)
        .max_subscribers(settings.max_subscribers)
        .max_nodes(settings.max_nodes)
        .open_or_create()
        .map_err(|e| IpcError::Service {
            service: names.data.to_string(),
            reason: format!("{e:?}"),
        })?;
    let service_error = |reason: String| IpcError::Service {
        service: names.event.to_string(),
        reason,
    };
    let key = AttributeKey::try_from(NOTIFY_ATTRIBUTE)
        .map_err(|e| service_error(format!("attribute key: {e:?}")))?;
    let value = AttributeValue::try_from(if mode.notifies() { "true" } else { "false" })
        .map_err(|e| service_error(format!("attribute value: {e:?}")))?;
    let verifier = AttributeVerifier::new()
        .require(&key, &value)
        .map_err(|e| service_error(format!("{e:?}")))?;
    let event = node
        .service_builder(&names.event)
        .event()
        .max_notifiers(settings.max_publishers)
        .max_listeners(settings.max_subscribers)
        .max_nodes(settings.max_nodes)
        .open_or_create_with_attributes(&verifier)
        .map_err(|e| {
            if matches!(
                e,
                EventOpenOrCreateError::EventOpenError(EventOpenError::IncompatibleAttributes)
            ) {
                service_error(format!(
                    "wait mode {mode} is incompatible with the other endpoints of the topic \
                     (spin cannot be mixed with events or hybrid)"
                ))
            } else {
                service_error(format!("{e:?}"))
            }
        })?;
    Ok((names, data, event))
}

/// Publishes `M` on its topic and wakes the subscribers.
#[derive(Debug)]
pub struct Publisher<M: Message, S: Service = IpcService> {
    port: RawPublisher<S, M, ()>,
    notifier: Option<Notifier<S>>,
    names: TopicNames,
    _data: DataFactory<M, S>,
    _event: EventFactory<S>,
}

impl<M: Message, S: Service> Publisher<M, S> {
    pub(super) fn create(
        node: &Node<S>,
        instance: &InstanceName,
        mode: WaitMode,
        settings: ChannelSettings,
    ) -> Result<Self, IpcError> {
        let (names, data, event) = open_topic::<M, S>(node, instance, mode, settings)?;
        let port = data
            .publisher_builder()
            .max_loaned_samples(1)
            .create()
            .map_err(|e| match e {
                PublisherCreateError::ExceedsMaxSupportedPublishers => IpcError::PublisherTaken {
                    service: names.data.to_string(),
                },
                e => IpcError::Port {
                    service: names.data.to_string(),
                    port: "publisher",
                    reason: format!("{e:?}"),
                },
            })?;
        let notifier = if mode.notifies() {
            Some(
                event
                    .notifier_builder()
                    .create()
                    .map_err(|e| IpcError::Port {
                        service: names.event.to_string(),
                        port: "notifier",
                        reason: format!("{e:?}"),
                    })?,
            )
        } else {
            None
        };
        Ok(Self {
            port,
            notifier,
            names,
            _data: data,
            _event: event,
        })
    }

    /// Stamps `msg.hop` (publish = now, receive = 0), writes it into shared memory, delivers
    /// it and notifies. Returns the number of subscribers that received it.
    pub fn send(&self, msg: &mut M) -> Result<usize, IpcError> {
        let hop = msg.hop_mut();
        hop.receive_ns = 0;
        hop.publish_ns = monotonic_ns();
        self.forward(msg)
    }

    /// Writes `msg` into shared memory as it is (its hops unchanged), delivers it and notifies
    /// exactly as [`Publisher::send`] does. For a bridge that forwards a message published on
    /// another host: the stamps are the original publisher's (see `docs/deployment.md`, time
    /// across hosts). Returns the number of subscribers that received it.
    pub fn forward(&self, msg: &M) -> Result<usize, IpcError> {
        let topic = M::TOPIC;
        let sample = self.port.loan_uninit().map_err(|e| IpcError::Transfer {
            topic,
            failure: TransferFailure::Loan(e),
        })?;
        let delivered = sample
            .write_payload(*msg)
            .send()
            .map_err(|e| IpcError::Transfer {
                topic,
                failure: TransferFailure::Send(e),
            })?;
        if let Some(notifier) = &self.notifier {
            notifier.notify().map_err(|e| IpcError::Transfer {
                topic,
                failure: TransferFailure::Notify(e),
            })?;
        }
        Ok(delivered)
    }

    /// Validates `msg` first and refuses to send an invalid one.
    pub fn send_validated(&self, msg: &mut M) -> Result<usize, IpcError> {
        msg.validate().map_err(IpcError::Invalid)?;
        self.send(msg)
    }

    /// The topic's service names.
    pub fn names(&self) -> &TopicNames {
        &self.names
    }

    /// Connects subscribers that joined since the last send and hands them the topic's history
    /// (iceoryx2 delivers history from the publisher's side). A publisher that sends rarely
    /// (episode control) calls this periodically so that a restarted service re-joins.
    pub fn update_connections(&self) -> Result<(), IpcError> {
        self.port
            .update_connections()
            .map_err(|_| IpcError::Transfer {
                topic: M::TOPIC,
                failure: TransferFailure::Connection,
            })
    }

    /// Subscribers registered on the topic (of every process, including dead processes whose
    /// resources have not been cleaned yet).
    pub fn subscriber_count(&self) -> usize {
        self._data.dynamic_config().number_of_subscribers()
    }
}

/// What a subscriber has received and refused so far.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ReceiveStats {
    /// Valid, fresh messages handed out.
    pub accepted: u64,
    /// Messages refused: by `validate()`, or because they came from another publisher than
    /// the accepted one (`foreign`).
    pub rejected: u64,
    /// Valid messages from a publisher other than the topic's accepted one, dropped (also
    /// counted in `rejected`).
    pub foreign: u64,
    /// The last validation failure.
    pub last_rejection: Option<MessageError>,
    /// Sequence state: gaps, duplicates, reorderings (duplicates and reordered messages are
    /// dropped).
    pub sequence: SeqTracker,
}

/// Blocks, spins or both until a poll succeeds or a deadline passes.
#[derive(Debug)]
pub struct Waiter<S: Service = IpcService> {
    settings: WaitSettings,
    listener: Option<Listener<S>>,
    topic: Topic,
}

impl<S: Service> Waiter<S> {
    /// The wait settings.
    pub fn settings(&self) -> WaitSettings {
        self.settings
    }

    /// The topic's event listener (events and hybrid modes), so that one iceoryx2 `WaitSet`
    /// can wait on several topics at once (the recorder of `ac3 record`).
    pub fn listener(&self) -> Option<&Listener<S>> {
        self.listener.as_ref()
    }

    /// Calls `poll` until it yields a value or `deadline` passes, waiting between polls as the
    /// mode says. `poll` is called at least once, even with a past deadline.
    pub fn wait_until<T, F>(&self, deadline: Instant, mut poll: F) -> Result<Option<T>, IpcError>
    where
        F: FnMut() -> Result<Option<T>, IpcError>,
    {
        if let Some(v) = poll()? {
            return Ok(Some(v));
        }
        let spin_end = match self.settings.mode {
            WaitMode::Events => None,
            WaitMode::Spin => Some(deadline),
            WaitMode::Hybrid => Some(
                Instant::now()
                    .checked_add(self.settings.spin_budget())
                    .map_or(deadline, |end| end.min(deadline)),
            ),
        };
        if let Some(spin_end) = spin_end {
            // Hybrid yields between polls so that a peer sharing this core can run (see the
            // `wait` module); spin is for isolated cores and only hints the CPU.
            let yield_while_spinning = self.settings.mode == WaitMode::Hybrid;
            loop {
                if yield_while_spinning {
                    std::thread::yield_now();
                } else {
                    hint::spin_loop();
                }
                if let Some(v) = poll()? {
                    return Ok(Some(v));
                }
                if Instant::now() >= spin_end {
                    break;
                }
            }
        }
        self.block_until(deadline, &mut poll)
    }

    /// Like [`Waiter::wait_until`], but polls (yielding) only between `spin_from` and
    /// `spin_end`: it blocks on the topic's event until `spin_from`, polls until `spin_end`,
    /// then blocks again until `deadline`. For a receiver that knows when the next sample is
    /// due (a periodic topic): a window around that time catches the sample without an event
    /// wake-up, and the CPU is spent only in the window, not after every sample. Without a
    /// listener (`spin` mode) it is [`Waiter::wait_until`].
    pub fn wait_in_window<T, F>(
        &self,
        spin_from: Instant,
        spin_end: Instant,
        deadline: Instant,
        mut poll: F,
    ) -> Result<Option<T>, IpcError>
    where
        F: FnMut() -> Result<Option<T>, IpcError>,
    {
        if self.listener.is_none() {
            return self.wait_until(deadline, poll);
        }
        if let Some(v) = poll()? {
            return Ok(Some(v));
        }
        if let Some(v) = self.block_until(spin_from.min(deadline), &mut poll)? {
            return Ok(Some(v));
        }
        let spin_end = spin_end.min(deadline);
        while Instant::now() < spin_end {
            std::thread::yield_now();
            if let Some(v) = poll()? {
                return Ok(Some(v));
            }
        }
        self.block_until(deadline, &mut poll)
    }

    /// Blocks on the event listener until `poll` yields or `deadline` passes (`None` at once
    /// without a listener). `poll` is called after each wake-up.
    fn block_until<T, F>(&self, deadline: Instant, poll: &mut F) -> Result<Option<T>, IpcError>
    where
        F: FnMut() -> Result<Option<T>, IpcError>,
    {
        let Some(listener) = &self.listener else {
            return Ok(None);
        };
        loop {
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            // Samples are sent before the notification, so a sample that arrived after the last
            // poll has a pending notification and this wait returns at once.
            listener
                .timed_wait(|_| {}, deadline - now)
                .map_err(|e| IpcError::Transfer {
                    topic: self.topic,
                    failure: TransferFailure::Wait(e),
                })?;
            if let Some(v) = poll()? {
                return Ok(Some(v));
            }
        }
    }
}

/// Receives `M` from its topic: validated, sequence-checked, stamped copies.
#[derive(Debug)]
pub struct Subscriber<M: Message, S: Service = IpcService> {
    port: RawSubscriber<S, M, ()>,
    waiter: Waiter<S>,
    stats: Cell<ReceiveStats>,
    /// The node's episode Resets, and the generation this subscriber last followed.
    epoch: SharedEpoch,
    seen_generation: Cell<u64>,
    /// The publisher of the stream being tracked: another one starts a new sequence.
    publisher: Cell<Option<UniquePublisherId>>,
    names: TopicNames,
    _data: DataFactory<M, S>,
    _event: EventFactory<S>,
}

impl<M: Message, S: Service> Subscriber<M, S> {
    /// `buffer`: samples queued for this subscriber, at most the topic's `max_buffer_size`.
    pub(super) fn create(
        node: &Node<S>,
        instance: &InstanceName,
        wait: WaitSettings,
        epoch: SharedEpoch,
        buffer: usize,
    ) -> Result<Self, IpcError> {
        let settings = ChannelSettings::for_topic(M::TOPIC);
        let (names, data, event) = open_topic::<M, S>(node, instance, wait.mode, settings)?;
        let port = data
            .subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map_err(|e| IpcError::Port {
                service: names.data.to_string(),
                port: "subscriber",
                reason: format!("{e:?}"),
            })?;
        let listener = if wait.mode.notifies() {
            Some(
                event
                    .listener_builder()
                    .create()
                    .map_err(|e| IpcError::Port {
                        service: names.event.to_string(),
                        port: "listener",
                        reason: format!("{e:?}"),
                    })?,
            )
        } else {
            None
        };
        Ok(Self {
            port,
            waiter: Waiter {
                settings: wait,
                listener,
                topic: M::TOPIC,
            },
            stats: Cell::new(ReceiveStats::default()),
            seen_generation: Cell::new(epoch.get().generation),
            epoch,
            publisher: Cell::new(None),
            names,
            _data: data,
            _event: event,
        })
    }

    /// The next valid, fresh message, if one is buffered. Invalid, duplicate and reordered
    /// samples are counted and skipped.
    pub fn try_receive(&self) -> Result<Option<M>, IpcError> {
        loop {
            let sample = self.port.receive().map_err(|e| IpcError::Transfer {
                topic: M::TOPIC,
                failure: TransferFailure::Receive(e),
            })?;
            let Some(sample) = sample else {
                return Ok(None);
            };
            let mut msg: M = *sample;
            let from = sample.header().publisher_id();
            drop(sample);
            msg.hop_mut().receive_ns = monotonic_ns();
            if let Some(msg) = self.accept(msg, from) {
                return Ok(Some(msg));
            }
        }
    }

    /// The next buffered sample exactly as it was published, and its publisher: no receive
    /// stamp, no validation, no sequence check, not counted. For a bridge that forwards the
    /// topic to another host, where the receiving services do all of that.
    pub fn try_receive_wire(&self) -> Result<Option<(M, UniquePublisherId)>, IpcError> {
        let sample = self.port.receive().map_err(|e| IpcError::Transfer {
            topic: M::TOPIC,
            failure: TransferFailure::Receive(e),
        })?;
        Ok(sample.map(|sample| (*sample, sample.header().publisher_id())))
    }

    /// Drains the buffer and returns the newest valid, fresh message.
    pub fn try_receive_latest(&self) -> Result<Option<M>, IpcError> {
        let mut latest = None;
        while let Some(msg) = self.try_receive()? {
            latest = Some(msg);
        }
        Ok(latest)
    }

    /// Waits for the next valid, fresh message until `deadline`; `None` when it passed.
    pub fn wait_until(&self, deadline: Instant) -> Result<Option<M>, IpcError> {
        self.waiter.wait_until(deadline, || self.try_receive())
    }

    /// Waits for the next valid, fresh message for at most `timeout`.
    pub fn wait_for(&self, timeout: Duration) -> Result<Option<M>, IpcError> {
        let deadline = Instant::now()
            .checked_add(timeout)
            .unwrap_or_else(far_future);
        self.wait_until(deadline)
    }

    /// Whether a sample is buffered (valid or not).
    pub fn has_samples(&self) -> Result<bool, IpcError> {
        self.port.has_samples().map_err(|_| IpcError::Transfer {
            topic: M::TOPIC,
            failure: TransferFailure::Connection,
        })
    }

    /// Counters of accepted and refused messages.
    pub fn stats(&self) -> ReceiveStats {
        self.stats.get()
    }

    /// Publishers registered on the topic, of every process. A publisher of a process that was
    /// killed stays registered until someone removes the dead node's resources
    /// ([`super::IpcNode::cleanup_dead_nodes`]); after that cleanup, 0 means nobody publishes.
    /// Reads shared memory only: cheap enough for every step.
    pub fn publisher_count(&self) -> usize {
        self._data.dynamic_config().number_of_publishers()
    }

    /// Forgets the last sequence number (e.g. after a publisher restart or an episode reset),
    /// keeps the counters.
    pub fn reset_sequence(&self) {
        let mut stats = self.stats.get();
        stats.sequence.reset();
        self.stats.set(stats);
        self.publisher.set(None);
    }

    /// The waiter (mode and listener) of this subscriber.
    pub fn waiter(&self) -> &Waiter<S> {
        &self.waiter
    }

    /// The topic's service names.
    pub fn names(&self) -> &TopicNames {
        &self.names
    }

    /// Whether `from` is the topic's accepted publisher: the first one seen (after a Reset,
    /// for the data topics), or its successor once it has left the topic (a restarted
    /// process, a new client; its sequence starts afresh). While the accepted publisher is
    /// registered, every other one is an intruder. The registry is read only when the
    /// publisher differs (shared memory, no allocation).
    fn sent_by_accepted_publisher(
        &self,
        from: UniquePublisherId,
        stats: &mut ReceiveStats,
    ) -> bool {
        match self.publisher.get() {
            Some(accepted) if accepted == from => true,
            Some(accepted) if self.publisher_registered(accepted) => false,
            previous => {
                if previous.is_some() {
                    stats.sequence.reset();
                }
                self.publisher.set(Some(from));
                true
            }
        }
    }

    fn publisher_registered(&self, id: UniquePublisherId) -> bool {
        let mut found = false;
        self._data.dynamic_config().list_publishers(|details| {
            found = details.publisher_id == id;
            if found {
                CallbackProgression::Stop
            } else {
                CallbackProgression::Continue
            }
        });
        found
    }

    /// Whether the publisher `id` is still registered on the topic (a process that died
    /// stays registered until its resources are cleaned). For a bridge, which tells the other
    /// host when the publisher it forwarded has left (see `bridge::wire`).
    pub fn has_publisher(&self, id: UniquePublisherId) -> bool {
        self.publisher_registered(id)
    }

    /// The publisher whose samples this subscriber accepts, once one was seen.
    pub fn accepted_publisher(&self) -> Option<UniquePublisherId> {
        self.publisher.get()
    }

    fn accept(&self, msg: M, from: UniquePublisherId) -> Option<M> {
        let mut stats = self.stats.get();
        if follows_resets(M::TOPIC) {
            let epoch = self.epoch.get();
            if epoch.generation != self.seen_generation.get() {
                self.seen_generation.set(epoch.generation);
                stats.sequence.pin_episode(epoch.episode_id);
                // Each episode takes the first publisher seen after its Reset.
                self.publisher.set(None);
            }
        }
        let accepted = match msg.validate() {
            Err(e) => {
                stats.rejected += 1;
                stats.last_rejection = Some(e);
                false
            }
            Ok(()) if !self.sent_by_accepted_publisher(from, &mut stats) => {
                stats.rejected += 1;
                stats.foreign += 1;
                false
            }
            Ok(()) => {
                let event = stats.sequence.observe(msg.episode_id(), msg.seq());
                if event.is_fresh() {
                    stats.accepted += 1;
                    if msg.starts_episode() {
                        self.epoch.advance(msg.episode_id());
                    }
                }
                event.is_fresh()
            }
        };
        self.stats.set(stats);
        accepted.then_some(msg)
    }
}

/// A topic opened without ports, to see which processes are connected to it (the
/// launcher's start-up handshake: an episode starts only once every service's subscribers
/// exist, so that no first message can be missed).
#[derive(Debug)]
pub struct TopicMonitor<M: Message, S: Service = IpcService> {
    data: DataFactory<M, S>,
    _event: EventFactory<S>,
}

impl<M: Message, S: Service> TopicMonitor<M, S> {
    pub(super) fn open(
        node: &Node<S>,
        instance: &InstanceName,
        mode: WaitMode,
    ) -> Result<Self, IpcError> {
        let (_, data, event) =
            open_topic::<M, S>(node, instance, mode, ChannelSettings::for_topic(M::TOPIC))?;
        Ok(Self {
            data,
            _event: event,
        })
    }

    /// Whether the process `pid` has a subscriber on the topic.
    pub fn has_subscriber_of(&self, pid: u32) -> bool {
        let mut found = false;
        self.data.dynamic_config().list_subscribers(|details| {
            found = process_of::<S>(&details.node_id) == Some(pid);
            if found {
                CallbackProgression::Stop
            } else {
                CallbackProgression::Continue
            }
        });
        found
    }

    /// The process ids of the topic's publishers (a handshake with services this process did
    /// not start finds them so).
    pub fn publisher_pids(&self) -> Vec<u32> {
        let mut pids = Vec::new();
        self.data.dynamic_config().list_publishers(|details| {
            pids.extend(process_of::<S>(&details.node_id));
            CallbackProgression::Continue
        });
        pids
    }

    /// Whether a process other than those in `pids` has a subscriber on the topic (a bridge
    /// that forwards it to another host).
    pub fn has_subscriber_except(&self, pids: &[u32]) -> bool {
        let mut found = false;
        self.data.dynamic_config().list_subscribers(|details| {
            found = process_of::<S>(&details.node_id).is_some_and(|p| !pids.contains(&p));
            if found {
                CallbackProgression::Stop
            } else {
                CallbackProgression::Continue
            }
        });
        found
    }
}

/// The process id of a port's node (`None` when iceoryx2 cannot tell it).
fn process_of<S: Service>(node: &UniqueNodeId) -> Option<u32> {
    node.pid::<S>()
        .ok()
        .and_then(|p| u32::try_from(p.value()).ok())
}

/// Per-episode tally of what a process's subscribers refused: validation rejections and
/// sequence errors (gaps, duplicates, reorderings). Subscribers count over the process's
/// lifetime; a tally takes a baseline at the start of an episode and reports the difference.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct InputFaults {
    /// Messages refused by `validate()`.
    pub rejected: u64,
    /// Gaps, duplicates and reorderings.
    pub sequence_errors: u64,
}

impl InputFaults {
    /// The lifetime counts of one subscriber.
    pub fn of<M: Message, S: Service>(sub: &Subscriber<M, S>) -> Self {
        let stats = sub.stats();
        Self {
            rejected: stats.rejected,
            sequence_errors: stats.sequence.errors(),
        }
    }

    /// The counts of an episode-control subscriber: its rejections (invalid messages, and
    /// control from another publisher than the launcher's: a forged Stop or Reset). Its gaps
    /// are left out: a slow service may let start-up probes overflow its queue, harmlessly.
    pub fn of_control<M: Message, S: Service>(sub: &Subscriber<M, S>) -> Self {
        Self {
            rejected: sub.stats().rejected,
            sequence_errors: 0,
        }
    }

    /// The sum of two tallies (saturating).
    pub fn plus(self, other: Self) -> Self {
        Self {
            rejected: self.rejected.saturating_add(other.rejected),
            sequence_errors: self.sequence_errors.saturating_add(other.sequence_errors),
        }
    }

    /// What was added since `baseline` (saturating at 0).
    pub fn since(self, baseline: Self) -> Self {
        Self {
            rejected: self.rejected.saturating_sub(baseline.rejected),
            sequence_errors: self
                .sequence_errors
                .saturating_sub(baseline.sequence_errors),
        }
    }

    /// The counts as the u32 message fields carry them (saturating).
    pub fn to_wire(self) -> (u32, u32) {
        let narrow = |v: u64| u32::try_from(v).unwrap_or(u32::MAX);
        (narrow(self.rejected), narrow(self.sequence_errors))
    }

    /// The counts of the u32 message fields.
    pub fn from_wire(rejected: u32, sequence_errors: u32) -> Self {
        Self {
            rejected: u64::from(rejected),
            sequence_errors: u64::from(sequence_errors),
        }
    }
}

fn far_future() -> Instant {
    // About 30 years: "no deadline" without overflowing Instant arithmetic.
    Instant::now() + Duration::from_secs(1 << 30)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn input_faults_add_subtract_and_narrow_saturating() {
        let a = InputFaults {
            rejected: 5,
            sequence_errors: 2,
        };
        let b = InputFaults {
            rejected: 3,
            sequence_errors: 7,
        };
        assert_eq!(
            a.plus(b),
            InputFaults {
                rejected: 8,
                sequence_errors: 9
            }
        );
        assert_eq!(
            a.since(b),
            InputFaults {
                rejected: 2,
                sequence_errors: 0
            }
        );
        let huge = InputFaults {
            rejected: u64::MAX,
            sequence_errors: u64::from(u32::MAX) + 1,
        };
        assert_eq!(huge.plus(a).rejected, u64::MAX);
        assert_eq!(huge.to_wire(), (u32::MAX, u32::MAX));
        assert_eq!(
            InputFaults::from_wire(4, 1),
            InputFaults {
                rejected: 4,
                sequence_errors: 1
            }
        );
    }

    #[test]
    fn the_episode_topic_keeps_a_reset_and_a_start_for_late_subscribers() {
        let s = ChannelSettings::for_topic(Topic::Episode);
        assert!(s.history_size >= 2 && s.history_size <= s.buffer_size);
        assert_eq!(
            ChannelSettings::for_topic(Topic::PlantState).history_size,
            0
        );
    }

    #[test]
    fn consumers_keep_the_latest_value_and_only_data_topics_queue_for_a_recorder() {
        for topic in Topic::ALL {
            let s = ChannelSettings::for_topic(topic);
            assert!(s.buffer_size <= s.max_buffer_size, "{topic:?}");
            if follows_resets(topic) {
                assert_eq!((s.buffer_size, s.max_buffer_size), (1, RECORDER_BUFFER));
            } else {
                assert_eq!(s.buffer_size, s.max_buffer_size, "{topic:?}");
            }
        }
    }
}
