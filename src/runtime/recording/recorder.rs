//! `ac3 record`: a separate subscriber process that writes every sample of an instance's
//! topics to an MCAP file.
//!
//! The recorder only subscribes. Every topic's service is created with safe overflow, so a
//! publisher overwrites the oldest sample in a full subscriber buffer instead of waiting for it
//! (iceoryx2's `RetryUntilDelivered` back-pressure applies only without safe overflow): a slow,
//! stalled or killed recorder never delays a publisher. The consumers keep the topic
//! contract's "latest value" buffer of one sample; the recorder's subscribers queue up to
//! [`crate::ipc::RECORDER_BUFFER`] samples per data topic (`IpcNode::recording_subscriber`),
//! so a recorder descheduled for up to that many steps writes every sample when it runs
//! again, in lockstep runs (which go as fast as the CPUs allow) as in realtime loops. Past
//! that the oldest queued sample is replaced: its sequence tracker counts the loss, and the
//! report (and the file's `ac3mpc.recording` metadata) states it per topic. The recorder
//! wakes on every topic's event (one iceoryx2 WaitSet over the listeners).
//!
//! The episode-control topic is subscribed before the recorder reports ready, so a run started
//! after that has every Reset and Start recorded. The launcher's start-up handshake looks up
//! each service's own subscribers by process id, so the recorder's subscriber is never taken
//! for a service's. That subscription is served by a thread of its own (own node, own port;
//! messages handed over in memory).
//!
//! The file is written as `<out>.part` and renamed to `<out>` when the recorder closes it
//! (SIGINT, SIGTERM or the end of the stream): a file under the final name is always a
//! complete MCAP file with its summary section. A killed recorder leaves the `.part` file
//! (readable up to its last complete chunk by `mcap recover`).

use std::cell::Cell;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::{CallbackProgression, SignalHandlingMode, WaitSetBuilder};

use crate::ipc::names::topic_service_name;
use crate::ipc::{
    AgentAction, AgentReport, Command, EpisodeControl, IpcService, MpcPlan, MpcReport, PlantState,
    RunSummary, Subscriber, Topic, WaitMode, WaitSettings,
};

use super::codec::Recordable;
use super::{FileOp, JSON_ENCODING, METADATA_NAME, McapPart, RecordError, SCHEMA_ENCODING};
use crate::runtime::RuntimeError;
use crate::runtime::ServiceOptions;
use crate::runtime::services::interruptible;
use crate::runtime::supervision::signal::stop_requested;

/// How long one wait of the recorder lasts before it looks at its stop flag.
const STOP_POLL: Duration = Duration::from_millis(50);

/// Poll period in spin mode, where publishers do not notify.
const SPIN_POLL: Duration = Duration::from_micros(200);

/// What one recording wrote, per topic.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RecordReport {
    /// Per topic (in pipeline order): samples written, samples lost (sequence gaps as the
    /// recorder saw them), samples refused by validation.
    pub topics: Vec<TopicCounts>,
    /// The closed file.
    pub path: PathBuf,
}

/// Counts of one recorded topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TopicCounts {
    pub topic: Topic,
    pub written: u64,
    pub lost: u64,
    pub rejected: u64,
}

impl RecordReport {
    /// Samples lost over all topics.
    pub fn lost(&self) -> u64 {
        self.topics.iter().map(|t| t.lost).sum()
    }
}

type McapWriter = mcap::Writer<BufWriter<File>>;

/// One recorded topic: its subscriber and MCAP channel.
trait Tap {
    fn topic(&self) -> Topic;
    fn listener(&self) -> Option<&Listener<IpcService>>;
    /// Writes every buffered sample (counted in [`Tap::counts`]).
    fn drain(&self, writer: &mut McapWriter) -> Result<(), RecordError>;
    fn counts(&self) -> TopicCounts;
}

struct TopicTap<M: Recordable> {
    sub: Subscriber<M>,
    channel_id: u16,
    sequence: Cell<u32>,
    written: Cell<u64>,
}

impl<M: Recordable> Tap for TopicTap<M> {
    fn topic(&self) -> Topic {
        M::TOPIC
    }

    fn listener(&self) -> Option<&Listener<IpcService>> {
        self.sub.waiter().listener()
    }

    fn drain(&self, writer: &mut McapWriter) -> Result<(), RecordError> {
        let mut n = 0;
        while let Some(msg) = self.sub.try_receive().map_err(RuntimeError::from)? {
            let hop = *msg.hop();
            let sequence = self.sequence.get().wrapping_add(1);
            self.sequence.set(sequence);
            let header = mcap::records::MessageHeader {
                channel_id: self.channel_id,
                sequence,
                log_time: hop.receive_ns,
                publish_time: hop.publish_ns,
            };
            writer
                .write_to_known_channel(&header, &msg.encode())
                .map_err(|source| RecordError::WriteTopic {
                    topic: M::TOPIC,
                    source,
                })?;
            n += 1;
        }
        self.written.set(self.written.get() + n);
        Ok(())
    }

    fn counts(&self) -> TopicCounts {
        let stats = self.sub.stats();
        TopicCounts {
            topic: M::TOPIC,
            written: self.written.get(),
            lost: stats.sequence.missing,
            rejected: stats.rejected,
        }
    }
}

/// The recorder's node, file and taps.
struct Recorder {
    node: crate::ipc::IpcNode,
    wait: WaitSettings,
    instance: crate::ipc::InstanceName,
    writer: McapWriter,
    taps: Vec<Box<dyn Tap>>,
}

/// Adds `M`'s schema and the channel of its topic; returns the channel id.
fn add_channel<M: Recordable>(
    writer: &mut McapWriter,
    instance: &crate::ipc::InstanceName,
) -> Result<u16, RecordError> {
    let schema_id = writer
        .add_schema(M::wire_type_name(), SCHEMA_ENCODING, &M::schema_document())
        .map_err(write_topic::<M>)?;
    let metadata = BTreeMap::from([("type_name".to_string(), M::wire_type_name().to_string())]);
    writer
        .add_channel(
            schema_id,
            &topic_service_name(instance, M::TOPIC),
            JSON_ENCODING,
            &metadata,
        )
        .map_err(write_topic::<M>)
}

/// A failure to write `M`'s topic.
fn write_topic<M: Recordable>(source: mcap::McapError) -> RecordError {
    RecordError::WriteTopic {
        topic: M::TOPIC,
        source,
    }
}

fn write_message<M: Recordable>(
    writer: &mut McapWriter,
    channel_id: u16,
    sequence: u32,
    msg: &M,
) -> Result<(), RecordError> {
    let hop = *msg.hop();
    let header = mcap::records::MessageHeader {
        channel_id,
        sequence,
        log_time: hop.receive_ns,
        publish_time: hop.publish_ns,
    };
    writer
        .write_to_known_channel(&header, &msg.encode())
        .map_err(write_topic::<M>)
}

impl Recorder {
    fn add<M: Recordable>(&mut self) -> Result<(), RecordError> {
        let sub = self
            .node
            .recording_subscriber::<M>(self.wait)
            .map_err(RuntimeError::from)?;
        let channel_id = add_channel::<M>(&mut self.writer, &self.instance)?;
        self.taps.push(Box::new(TopicTap {
            sub,
            channel_id,
            sequence: Cell::new(0),
            written: Cell::new(0),
        }));
        Ok(())
    }

    fn add_topic(&mut self, topic: Topic) -> Result<(), RecordError> {
        match topic {
            Topic::PlantState => self.add::<PlantState>(),
            Topic::AgentAction => self.add::<AgentAction>(),
            Topic::MpcPlan => self.add::<MpcPlan>(),
            Topic::Command => self.add::<Command>(),
            Topic::Episode => self.add::<EpisodeControl>(),
            Topic::Summary => self.add::<RunSummary>(),
            Topic::MpcReport => self.add::<MpcReport>(),
            Topic::AgentReport => self.add::<AgentReport>(),
        }
    }

    /// Waits until a topic notifies (or [`STOP_POLL`] passes), then drains every topic and the
    /// episode thread's hand-over, until `stop` is set.
    fn run(&mut self, stop: &AtomicBool, episode: &mut EpisodeTap) -> Result<(), RecordError> {
        let waitset = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<IpcService>()
            .map_err(RecordError::WaitSetCreate)?;
        let mut guards = Vec::new();
        for tap in &self.taps {
            if let Some(listener) = tap.listener() {
                guards.push(waitset.attach_notification(listener).map_err(|source| {
                    RecordError::WaitSetAttach {
                        topic: tap.topic(),
                        source,
                    }
                })?);
            }
        }
        loop {
            if self.wait.mode == WaitMode::Spin || guards.is_empty() {
                std::thread::sleep(SPIN_POLL);
            } else {
                waitset
                    .wait_and_process_once_with_timeout(
                        |_| CallbackProgression::Continue,
                        STOP_POLL,
                    )
                    .map_err(RecordError::WaitSetRun)?;
                for tap in &self.taps {
                    if let Some(listener) = tap.listener() {
                        // Notifications only wake; the samples are drained below.
                        let _ = listener.try_wait(|_| {});
                    }
                }
            }
            drain_taps(&self.taps, &mut self.writer)?;
            episode.drain(&mut self.writer)?;
            if stop_requested(stop) {
                return Ok(());
            }
        }
    }
}

fn drain_taps(taps: &[Box<dyn Tap>], writer: &mut McapWriter) -> Result<(), RecordError> {
    for tap in taps {
        tap.drain(writer)?;
    }
    Ok(())
}

/// The episode-control topic, subscribed by a thread of its own.
struct EpisodeTap {
    channel_id: u16,
    sequence: u32,
    written: u64,
    messages: mpsc::Receiver<EpisodeControl>,
    thread: Option<std::thread::JoinHandle<Result<TopicCounts, RecordError>>>,
}

impl EpisodeTap {
    /// Starts the thread and returns once its subscriber exists (or with the error that
    /// kept it from subscribing).
    fn spawn(
        opts: &ServiceOptions,
        writer: &mut McapWriter,
        stop: &'static AtomicBool,
    ) -> Result<Self, RecordError> {
        let channel_id = add_channel::<EpisodeControl>(writer, &opts.instance)?;
        let (tx, messages) = mpsc::channel();
        let (subscribed_tx, subscribed) = mpsc::sync_channel(1);
        let opts = opts.clone();
        let thread = std::thread::Builder::new()
            .name("ac3-record-episode".into())
            .spawn(move || episode_thread(&opts, stop, &subscribed_tx, &tx))
            .map_err(RecordError::EpisodeThreadSpawn)?;
        let tap = Self {
            channel_id,
            sequence: 0,
            written: 0,
            messages,
            thread: Some(thread),
        };
        if subscribed.recv().is_err() {
            // The thread ended before it subscribed: its error (or panic) says why.
            return match tap.finish(writer) {
                Err(e) => Err(e),
                Ok(_) => unreachable!("the episode thread returns Ok only after subscribing"),
            };
        }
        Ok(tap)
    }

    /// A tap that never receives (the episode topic is not recorded).
    fn none() -> Self {
        let (_, messages) = mpsc::channel();
        Self {
            channel_id: 0,
            sequence: 0,
            written: 0,
            messages,
            thread: None,
        }
    }

    fn drain(&mut self, writer: &mut McapWriter) -> Result<(), RecordError> {
        while let Ok(msg) = self.messages.try_recv() {
            self.sequence = self.sequence.wrapping_add(1);
            write_message(writer, self.channel_id, self.sequence, &msg)?;
            self.written += 1;
        }
        Ok(())
    }

    /// Waits for the thread (the stop flag is set), writes what it handed over last.
    fn finish(mut self, writer: &mut McapWriter) -> Result<TopicCounts, RecordError> {
        let result = self
            .thread
            .take()
            .expect("joined once")
            .join()
            .map_err(|_| RecordError::EpisodeThreadPanicked)?;
        self.drain(writer)?;
        let mut counts = result?;
        counts.written = self.written;
        Ok(counts)
    }
}

fn episode_thread(
    opts: &ServiceOptions,
    stop: &AtomicBool,
    subscribed: &mpsc::SyncSender<()>,
    tx: &mpsc::Sender<EpisodeControl>,
) -> Result<TopicCounts, RecordError> {
    let mut counts = TopicCounts {
        topic: Topic::Episode,
        written: 0,
        lost: 0,
        rejected: 0,
    };
    let node = opts.open_node(&format!("ac3-record-{}-episode", std::process::id()))?;
    let sub = node
        .subscriber::<EpisodeControl>(opts.wait)
        .map_err(RuntimeError::from)?;
    tracing::debug!("subscribed to the episode-control topic");
    let _ = subscribed.send(());
    while !stop_requested(stop) {
        // A signal (SIGCONT after a SIGSTOP, a terminal's job control) is a wake-up.
        if let Some(msg) = interruptible(sub.wait_for(STOP_POLL)).map_err(RuntimeError::from)? {
            let _ = tx.send(msg);
        }
    }
    while let Some(msg) = sub.try_receive().map_err(RuntimeError::from)? {
        let _ = tx.send(msg);
    }
    let stats = sub.stats();
    counts.lost = stats.sequence.missing;
    counts.rejected = stats.rejected;
    Ok(counts)
}

/// Records `topics` of the instance in `opts` into `out` until `stop` is set, then closes the
/// file (summary, metadata) and renames it into place. `on_ready` is called with the path being
/// written once every subscriber is in place (samples published from then on are recorded).
pub fn record(
    opts: &ServiceOptions,
    topics: &[Topic],
    out: &Path,
    stop: &'static AtomicBool,
    on_ready: impl FnOnce(&Path),
) -> Result<RecordReport, RecordError> {
    let part = part_path(out)?;
    let file = File::create(&part).map_err(|source| RecordError::File {
        path: part.clone(),
        op: FileOp::Create,
        source,
    })?;
    let writer = mcap::WriteOptions::new()
        .compression(None)
        .profile("")
        .library(concat!("ac3mpc ", env!("CARGO_PKG_VERSION")))
        .create(BufWriter::new(file))
        .map_err(|source| RecordError::WriteFile {
            path: part.clone(),
            part: McapPart::Header,
            source,
        })?;
    let node = opts.open_node(&format!("ac3-record-{}", std::process::id()))?;
    let mut recorder = Recorder {
        node,
        wait: opts.wait,
        instance: opts.instance.clone(),
        writer,
        taps: Vec::new(),
    };
    let only_control = topics.iter().all(|t| {
        matches!(
            t,
            Topic::Episode | Topic::Summary | Topic::MpcReport | Topic::AgentReport
        )
    });
    let mut episode = None;
    for &topic in topics {
        if topic == Topic::Episode && !only_control {
            episode = Some(EpisodeTap::spawn(opts, &mut recorder.writer, stop)?);
        } else {
            recorder.add_topic(topic)?;
        }
    }
    tracing::info!(
        instance = %opts.instance,
        file = %part.display(),
        "recording {} topic(s)",
        topics.len()
    );
    on_ready(&part);
    let result = match &mut episode {
        Some(e) => recorder.run(stop, e),
        None => recorder.run(stop, &mut EpisodeTap::none()),
    };
    if result.is_err() {
        // The thread ends with the flag; an error path must not leave it waiting.
        stop.store(true, Ordering::Relaxed);
    }
    let episode_counts = episode.map(|e| e.finish(&mut recorder.writer));
    result?;
    drain_taps(&recorder.taps, &mut recorder.writer)?;
    let mut counts: Vec<TopicCounts> = recorder.taps.iter().map(|t| t.counts()).collect();
    if let Some(c) = episode_counts {
        counts.push(c?);
    }
    counts.sort_by_key(|c| c.topic);
    let metadata = recording_metadata(opts, &counts);
    close_recording(recorder, &metadata, &part, out)?;
    Ok(RecordReport {
        topics: counts,
        path: out.to_path_buf(),
    })
}

/// The `ac3mpc.recording` metadata record: instance, mode, wait mode, and per topic the
/// messages written, lost and rejected.
fn recording_metadata(opts: &ServiceOptions, counts: &[TopicCounts]) -> mcap::records::Metadata {
    mcap::records::Metadata {
        name: METADATA_NAME.to_string(),
        metadata: BTreeMap::from_iter(
            [
                ("instance".to_string(), opts.instance.to_string()),
                ("mode".to_string(), opts.mode.as_str().to_string()),
                ("wait".to_string(), opts.wait.mode.as_str().to_string()),
            ]
            .into_iter()
            .chain(counts.iter().flat_map(|c| {
                [
                    (format!("{}.written", c.topic), c.written.to_string()),
                    (format!("{}.lost", c.topic), c.lost.to_string()),
                    (format!("{}.rejected", c.topic), c.rejected.to_string()),
                ]
            })),
        ),
    }
}

/// Writes the metadata and the summary, flushes and syncs `part`, and renames it to `out`.
fn close_recording(
    recorder: Recorder,
    metadata: &mcap::records::Metadata,
    part: &Path,
    out: &Path,
) -> Result<(), RecordError> {
    let Recorder { mut writer, .. } = recorder;
    writer
        .write_metadata(metadata)
        .map_err(|source| RecordError::WriteFile {
            path: part.to_path_buf(),
            part: McapPart::Metadata,
            source,
        })?;
    writer.finish().map_err(|source| RecordError::WriteFile {
        path: part.to_path_buf(),
        part: McapPart::Summary,
        source,
    })?;
    let file = writer
        .into_inner()
        .into_inner()
        .map_err(|e| RecordError::File {
            path: part.to_path_buf(),
            op: FileOp::Flush,
            source: e.into_error(),
        })?;
    file.sync_all().map_err(|source| RecordError::File {
        path: part.to_path_buf(),
        op: FileOp::Sync,
        source,
    })?;
    drop(file);
    std::fs::rename(part, out).map_err(|source| RecordError::File {
        path: out.to_path_buf(),
        op: FileOp::Rename,
        source,
    })?;
    Ok(())
}

/// `<out>.part` in the same directory.
fn part_path(out: &Path) -> Result<PathBuf, RecordError> {
    let name = out.file_name().ok_or_else(|| RecordError::NotAFile {
        path: out.to_path_buf(),
    })?;
    let mut part = name.to_os_string();
    part.push(".part");
    Ok(out.with_file_name(part))
}
