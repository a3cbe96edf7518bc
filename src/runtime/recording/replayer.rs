//! `ac3 replay`: the recorded PlantStates of a file, fed in lockstep into freshly started,
//! unchanged `ac3-mpc` and `ac3-agent`, and the commands they give now compared with the
//! recorded ones.
//!
//! The replayer plays the plant and the launcher: it starts the two services (the launcher's
//! [`spawn_service`]), runs the start-up handshake, sends each recorded episode's Reset and
//! Start, publishes state i and waits for Command i before it publishes state i + 1, exactly as
//! the lockstep plant does. A recording of a lockstep run made by the same build with the same
//! checkpoint therefore replays with zero difference at every step; a realtime recording
//! differs where the realtime loop held a command or a time budget cut in.
//!
//! An episode can be replayed only when its recording is complete from its first state (the
//! Reset state, seq 0) without a gap: the MPC warm start and the agent's observation carry
//! history, so a missing state changes every later command. Incomplete episodes are skipped
//! and reported.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Child;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use crate::control::ControllerKind;
use crate::ipc::names::{SERVICE_ROOT, Topic};
use crate::ipc::{
    Command, EpisodeCommand, EpisodeControl, Message, PlantState, Publisher, Subscriber,
    WaitSettings,
};

use super::codec::Recordable;
use super::{FileOp, JSON_ENCODING, McapPart, RecordError};
use crate::runtime::RuntimeError;
use crate::runtime::ServiceOptions;
use crate::runtime::services::interruptible;
use crate::runtime::supervision::error::{LaunchError, ServiceExit, StartupWait};
use crate::runtime::supervision::launcher::{self, DataTopics, LaunchSpec, TERMINATE_GRACE};
use crate::runtime::supervision::signal::stop_requested;

/// One recorded episode.
#[derive(Debug, Clone)]
pub struct RecordedEpisode {
    /// Which launcher session of the instance it belongs to, counted from 0 in recording
    /// order: every `ac3 run` numbers its episodes from 1, so a recorder left running across
    /// several runs sees the same episode ids again (see [`RunCounter`]).
    pub run: u32,
    pub episode_id: u64,
    /// The Reset that started it (scenario, controller, seed).
    pub reset: Option<EpisodeControl>,
    /// Its PlantStates in seq order (duplicates dropped).
    pub states: Vec<PlantState>,
    /// Its Commands by seq.
    pub commands: BTreeMap<u64, Command>,
}

impl RecordedEpisode {
    /// Why the episode cannot be replayed identically, if it cannot.
    pub fn incomplete(&self) -> Option<String> {
        let Some(reset) = &self.reset else {
            return Some("its Reset was not recorded".into());
        };
        if reset.controller_kind().is_err() || reset.scenario_name().is_err() {
            return Some("its Reset names no known controller or scenario".into());
        }
        match self.states.first() {
            None => return Some("no PlantState was recorded".into()),
            Some(s) if s.seq != 0 => {
                return Some(format!(
                    "the recording starts at step {}, not at the Reset state",
                    s.seq
                ));
            }
            Some(_) => {}
        }
        for (i, s) in self.states.iter().enumerate() {
            if s.seq != i as u64 {
                return Some(format!(
                    "the recording lost PlantState {i} (next recorded: {})",
                    s.seq
                ));
            }
        }
        None
    }
}

/// A recording read back: the episodes of one instance.
#[derive(Debug, Clone)]
pub struct Recording {
    pub path: PathBuf,
    pub instance: String,
    pub episodes: Vec<RecordedEpisode>,
}

fn invalid(path: &Path, reason: impl Into<String>) -> RecordError {
    RecordError::Invalid {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// `ac3/<instance>/<topic>` → (instance, topic).
fn parse_channel(topic: &str) -> Option<(&str, Topic)> {
    let rest = topic.strip_prefix(SERVICE_ROOT)?.strip_prefix('/')?;
    let (instance, suffix) = rest.split_once('/')?;
    let topic = Topic::ALL.into_iter().find(|t| t.suffix() == suffix)?;
    Some((instance, topic))
}

fn decode<M: Recordable>(path: &Path, msg: &mcap::Message) -> Result<M, RecordError> {
    let schema = msg.channel.schema.as_ref().map(|s| s.name.as_str());
    if schema != Some(M::wire_type_name()) || msg.channel.message_encoding != JSON_ENCODING {
        return Err(invalid(
            path,
            format!(
                "channel {} carries schema {:?} encoded as {:?}; this build reads {} as {JSON_ENCODING}",
                msg.channel.topic,
                schema.unwrap_or("none"),
                msg.channel.message_encoding,
                M::wire_type_name()
            ),
        ));
    }
    M::decode(&msg.data).map_err(|source| RecordError::BadMessage {
        path: path.to_path_buf(),
        sequence: msg.sequence,
        channel: msg.channel.topic.clone(),
        source,
    })
}

impl Recording {
    /// Reads `path`: a complete MCAP file written by `ac3 record`. `instance` picks one
    /// instance when the file holds several.
    pub fn load(path: &Path, instance: Option<&str>) -> Result<Self, RecordError> {
        let bytes = std::fs::read(path).map_err(|source| RecordError::File {
            path: path.to_path_buf(),
            op: FileOp::Read,
            source,
        })?;
        // The footer and summary come last: a truncated file (a killed recorder, a cut copy)
        // is refused here rather than replayed in part.
        let unreadable = |part: McapPart| {
            move |source| RecordError::Unreadable {
                path: path.to_path_buf(),
                part,
                source,
            }
        };
        mcap::read::footer(&bytes).map_err(unreadable(McapPart::Footer))?;
        let stream = mcap::MessageStream::new(&bytes).map_err(unreadable(McapPart::Messages))?;
        let mut instances = std::collections::BTreeSet::new();
        let mut episodes = Episodes::new();
        let mut runs: BTreeMap<(String, Topic), RunCounter> = BTreeMap::new();
        let mut run_of = |inst: &str, topic: Topic, episode_id: u64, seq: u64| {
            runs.entry((inst.to_string(), topic))
                .or_default()
                .run_of(episode_id, seq)
        };
        for msg in stream {
            let msg = msg.map_err(unreadable(McapPart::Messages))?;
            let Some((inst, topic)) = parse_channel(&msg.channel.topic) else {
                continue;
            };
            if instance.is_some_and(|want| want != inst) {
                instances.insert(inst.to_string());
                continue;
            }
            instances.insert(inst.to_string());
            match topic {
                Topic::PlantState => {
                    let s: PlantState = decode(path, &msg)?;
                    let run = run_of(inst, topic, s.episode_id, s.seq);
                    entry(&mut episodes, inst, run, s.episode_id).states.push(s);
                }
                Topic::Command => {
                    let c: Command = decode(path, &msg)?;
                    let run = run_of(inst, topic, c.episode_id, c.seq);
                    entry(&mut episodes, inst, run, c.episode_id)
                        .commands
                        .insert(c.seq, c);
                }
                Topic::Episode => {
                    let m: EpisodeControl = decode(path, &msg)?;
                    if m.episode_command() == Ok(EpisodeCommand::Reset) && m.episode_id != 0 {
                        // Resets only: each starts its episode at seq 0 of its run.
                        let run = run_of(inst, topic, m.episode_id, 0);
                        entry(&mut episodes, inst, run, m.episode_id).reset = Some(m);
                    }
                }
                _ => {}
            }
        }
        let chosen = match instance {
            Some(want) => {
                if !episodes.keys().any(|(i, _, _)| i == want) {
                    return Err(invalid(
                        path,
                        format!(
                            "no recorded episode of instance `{want}`; the file has: {}",
                            names(&instances)
                        ),
                    ));
                }
                want.to_string()
            }
            None => {
                let with_data: std::collections::BTreeSet<&String> =
                    episodes.keys().map(|(i, _, _)| i).collect();
                match with_data.len() {
                    0 => return Err(invalid(path, "no recorded episode")),
                    1 => with_data.into_iter().next().unwrap().clone(),
                    _ => {
                        return Err(invalid(
                            path,
                            format!(
                                "several instances recorded ({}); pick one with --instance",
                                names(&instances)
                            ),
                        ));
                    }
                }
            }
        };
        let episodes = episodes
            .into_iter()
            .filter(|((i, _, id), _)| *i == chosen && *id != 0)
            .map(|(_, mut e)| {
                e.states.sort_by_key(|s| s.seq);
                e.states.dedup_by_key(|s| s.seq);
                e
            })
            .collect();
        Ok(Self {
            path: path.to_path_buf(),
            instance: chosen,
            episodes,
        })
    }
}

/// Episodes by instance, run and id: in recording order.
type Episodes = BTreeMap<(String, u32, u64), RecordedEpisode>;

fn entry<'m>(
    episodes: &'m mut Episodes,
    instance: &str,
    run: u32,
    id: u64,
) -> &'m mut RecordedEpisode {
    episodes
        .entry((instance.to_string(), run, id))
        .or_insert_with(|| RecordedEpisode {
            run,
            episode_id: id,
            reset: None,
            states: Vec::new(),
            commands: BTreeMap::new(),
        })
}

/// Tells the launcher sessions of one topic's recorded stream apart. Within a session a
/// stream only moves forward: episode ids grow, and seq grows within an episode (the
/// subscriber already dropped duplicates and reordered samples). A message that goes back,
/// to an earlier episode id or to an earlier seq of the same episode, therefore starts the
/// next session: a new `ac3 run` (or launcher) numbering its episodes from 1 again. Resets
/// are counted with seq 0, so that a repeated Reset of one id is a new session too.
#[derive(Debug, Default, Clone, Copy)]
struct RunCounter {
    last: Option<(u64, u64)>,
    run: u32,
}

impl RunCounter {
    fn run_of(&mut self, episode_id: u64, seq: u64) -> u32 {
        if self.last.is_some_and(|last| (episode_id, seq) <= last) {
            self.run += 1;
        }
        self.last = Some((episode_id, seq));
        self.run
    }
}

fn names(set: &std::collections::BTreeSet<String>) -> String {
    if set.is_empty() {
        "none".into()
    } else {
        set.iter().cloned().collect::<Vec<_>>().join(", ")
    }
}

/// The recorded and the replayed command of one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepComparison {
    pub seq: u64,
    pub recorded: Option<Command>,
    pub replayed: Option<Command>,
}

impl StepComparison {
    /// |Δ| of throttle_brake, steer_rate_radps, a_mpc_cmd, a_rl_cmd (replayed − recorded);
    /// `None` when either command is missing.
    pub fn differences(&self) -> Option<[f64; 4]> {
        let (a, b) = (self.recorded?, self.replayed?);
        Some([
            (b.throttle_brake - a.throttle_brake).abs(),
            (b.steer_rate_radps - a.steer_rate_radps).abs(),
            (b.a_mpc_cmd - a.a_mpc_cmd).abs(),
            (b.a_rl_cmd - a.a_rl_cmd).abs(),
        ])
    }

    /// Both commands present, bit-identical in every commanded value and in their flags.
    pub fn identical(&self) -> bool {
        match (self.recorded, self.replayed) {
            (Some(a), Some(b)) => {
                a.throttle_brake.to_bits() == b.throttle_brake.to_bits()
                    && a.steer_rate_radps.to_bits() == b.steer_rate_radps.to_bits()
                    && a.a_mpc_cmd.to_bits() == b.a_mpc_cmd.to_bits()
                    && a.a_rl_cmd.to_bits() == b.a_rl_cmd.to_bits()
                    && a.flags == b.flags
            }
            _ => false,
        }
    }
}

/// What replaying one episode gave.
#[derive(Debug, Clone)]
pub struct EpisodeReplay {
    /// The recorded episode's session and id ([`RecordedEpisode`]).
    pub run: u32,
    pub episode_id: u64,
    pub scenario: String,
    pub controller: Option<ControllerKind>,
    /// Why it was not replayed; then `steps` is empty.
    pub skipped: Option<String>,
    /// One entry per recorded state that has a recorded command or was answered now.
    pub steps: Vec<StepComparison>,
}

/// Replays every complete episode of `recording` of the first recorded controller into
/// `ac3-mpc` and `ac3-agent` started from `bin_dir` with `opts` (lockstep).
pub fn replay(
    recording: &Recording,
    opts: &ServiceOptions,
    checkpoint: Option<PathBuf>,
    bin_dir: PathBuf,
    stop: &AtomicBool,
) -> Result<Vec<EpisodeReplay>, RecordError> {
    let mut results: Vec<EpisodeReplay> = recording
        .episodes
        .iter()
        .map(|e| EpisodeReplay {
            run: e.run,
            episode_id: e.episode_id,
            scenario: e
                .reset
                .as_ref()
                .and_then(|r| r.scenario_name().ok().map(str::to_string))
                .unwrap_or_default(),
            controller: e.reset.as_ref().and_then(|r| r.controller_kind().ok()),
            skipped: e.incomplete(),
            steps: Vec::new(),
        })
        .collect();
    let Some(controller) = results
        .iter()
        .find(|r| r.skipped.is_none())
        .and_then(|r| r.controller)
    else {
        return Ok(results);
    };
    for r in &mut results {
        if r.skipped.is_none() && r.controller != Some(controller) {
            r.skipped = Some(format!(
                "controller {} differs from the first replayed one ({}); replay it separately",
                r.controller.map_or("?", |c| c.name()),
                controller.name()
            ));
        }
    }
    let spec = LaunchSpec {
        options: opts.clone(),
        scenario: String::new(),
        controller,
        seed: None,
        checkpoint,
        bin_dir,
        extra_args: Default::default(),
        remote: [false; 3],
        attached: false,
    };
    let mut lockstep = Lockstep::start(&spec)?;
    let outcome: Result<(), RecordError> = (|| {
        lockstep.wait_for_services(stop)?;
        for (episode, result) in recording.episodes.iter().zip(results.iter_mut()) {
            if result.skipped.is_some() {
                continue;
            }
            result.steps = lockstep.run_episode(episode, stop)?;
        }
        Ok(())
    })();
    let shutdown = lockstep.shutdown();
    outcome?;
    shutdown?;
    Ok(results)
}

/// The replayer's ports and the two service processes.
struct Lockstep<'a> {
    spec: &'a LaunchSpec,
    node: crate::ipc::IpcNode,
    control: Publisher<EpisodeControl>,
    states: Publisher<PlantState>,
    commands: Subscriber<Command>,
    /// To see that both services have subscribed to their data topics before an episode.
    data_topics: DataTopics,
    children: Vec<(&'static str, Child)>,
    control_seq: u64,
    /// Episodes replayed so far (the id of the last one).
    episodes: u64,
}

impl<'a> Lockstep<'a> {
    fn start(spec: &'a LaunchSpec) -> Result<Self, RecordError> {
        let opts = &spec.options;
        let node = opts.open_node(&format!("ac3-replay-{}", std::process::id()))?;
        let mode = opts.wait.mode;
        let control = node
            .publisher::<EpisodeControl>(mode)
            .map_err(RuntimeError::from)?;
        let states = node
            .publisher::<PlantState>(mode)
            .map_err(RuntimeError::from)?;
        let commands = node
            .subscriber::<Command>(WaitSettings::new(mode))
            .map_err(RuntimeError::from)?;
        let data_topics = DataTopics::open(&node, mode)?;
        let mut lockstep = Self {
            spec,
            node,
            control,
            states,
            commands,
            data_topics,
            children: Vec::new(),
            control_seq: 0,
            episodes: 0,
        };
        // Indices 1 and 2 of the launcher's services: ac3-mpc and ac3-agent.
        for index in [1, 2] {
            let child = launcher::spawn_service(spec, index)?;
            lockstep
                .children
                .push((launcher::SERVICE_BINARIES[index], child));
        }
        Ok(lockstep)
    }

    fn message(
        &mut self,
        command: EpisodeCommand,
        episode_id: u64,
        reset: &EpisodeControl,
    ) -> Result<EpisodeControl, RecordError> {
        self.control_seq += 1;
        let scenario = reset.scenario_name().unwrap_or("");
        EpisodeControl::new(
            self.control_seq,
            episode_id,
            command,
            self.spec.controller,
            reset.seed,
            scenario,
        )
        .map_err(|e| RecordError::Runtime(RuntimeError::Usage(format!("scenario: {e}"))))
    }

    fn check_alive(&mut self) -> Result<(), RecordError> {
        for (name, child) in &mut self.children {
            if let Ok(Some(status)) = child.try_wait() {
                return Err(RuntimeError::from(LaunchError::ExitedEarly {
                    service: name,
                    exit: ServiceExit(status),
                })
                .into());
            }
        }
        Ok(())
    }

    /// The launcher's handshake: a harmless Stop of episode 0 until both services receive it,
    /// and until each has subscribed to its data topics (a service subscribes to them after
    /// the episode topic: a state sent in between would be lost to it).
    fn wait_for_services(&mut self, stop: &AtomicBool) -> Result<(), RecordError> {
        let opts = &self.spec.options;
        let deadline = Instant::now() + Duration::from_secs_f64(opts.settings.startup_timeout_s);
        let probe_reset = EpisodeControl::default();
        loop {
            if stop_requested(stop) {
                return Err(RuntimeError::Interrupted {
                    during: "during start-up".into(),
                }
                .into());
            }
            self.check_alive()?;
            let mut probe = self.message(EpisodeCommand::Stop, 0, &probe_reset)?;
            let delivered = self.control.send(&mut probe).map_err(RuntimeError::from)?;
            let missing = self.data_topics.missing_of(&self.children);
            if delivered >= self.children.len() && missing.is_none() {
                return Ok(());
            }
            if Instant::now() >= deadline {
                let instance = opts.instance.to_string();
                let waiting_for = match missing {
                    Some((service, topic)) if delivered >= self.children.len() => {
                        StartupWait::DataTopic {
                            service,
                            instance,
                            topic,
                        }
                    }
                    _ => StartupWait::Control {
                        delivered,
                        of: self.children.len(),
                        instance,
                    },
                };
                return Err(RuntimeError::from(LaunchError::StartupTimeout {
                    waiting_for,
                    timeout_s: opts.settings.startup_timeout_s,
                })
                .into());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn run_episode(
        &mut self,
        episode: &RecordedEpisode,
        stop: &AtomicBool,
    ) -> Result<Vec<StepComparison>, RecordError> {
        let reset = episode.reset.expect("complete episodes have a Reset");
        // The services see the replayed episodes numbered 1, 2, ... whatever their recorded
        // ids: a recording of several runs repeats ids, and the services' sequence trackers
        // would drop an episode whose id is not above the last one's.
        self.episodes += 1;
        let id = self.episodes;
        let mut m = self.message(EpisodeCommand::Reset, id, &reset)?;
        let delivered = self.control.send(&mut m).map_err(RuntimeError::from)?;
        if delivered < self.children.len() {
            return Err(RuntimeError::from(LaunchError::ResetNotDelivered {
                episode: id,
                delivered,
                of: self.children.len(),
            })
            .into());
        }
        let mut m = self.message(EpisodeCommand::Start, id, &reset)?;
        self.control.send(&mut m).map_err(RuntimeError::from)?;
        self.commands.reset_sequence();
        let timeout = self.spec.options.settings.fallback.lockstep_timeout();
        let mut steps = Vec::with_capacity(episode.states.len());
        for state in &episode.states {
            if stop_requested(stop) {
                return Err(RuntimeError::Interrupted {
                    during: format!("during episode {id}"),
                }
                .into());
            }
            let recorded = episode.commands.get(&state.seq).copied();
            let mut msg = PlantState {
                episode_id: id,
                ..*state
            };
            self.states.send(&mut msg).map_err(RuntimeError::from)?;
            let terminal = state.flags & PlantState::FLAG_TERMINAL != 0;
            if terminal && recorded.is_none() {
                continue;
            }
            let replayed = self.wait_command(id, state.seq, timeout, stop)?;
            if replayed.is_none() {
                self.check_alive()?;
            }
            steps.push(StepComparison {
                seq: state.seq,
                recorded,
                replayed,
            });
        }
        let mut m = self.message(EpisodeCommand::Stop, id, &reset)?;
        self.control.send(&mut m).map_err(RuntimeError::from)?;
        Ok(steps)
    }

    fn wait_command(
        &self,
        episode_id: u64,
        seq: u64,
        timeout: Duration,
        stop: &AtomicBool,
    ) -> Result<Option<Command>, RecordError> {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline && !stop_requested(stop) {
            let slice = (Instant::now() + Duration::from_millis(50)).min(deadline);
            if let Some(c) =
                interruptible(self.commands.wait_until(slice)).map_err(RuntimeError::from)?
                && c.episode_id() == episode_id
                && c.seq() == seq
            {
                return Ok(Some(c));
            }
        }
        Ok(None)
    }

    /// SIGTERM to both services, waits (killing one that overstays), cleans dead nodes.
    fn shutdown(mut self) -> Result<(), RecordError> {
        let children = std::mem::take(&mut self.children);
        let result = launcher::terminate_within(children, TERMINATE_GRACE);
        self.node
            .iceoryx2_node()
            .blocking_cleanup_dead_nodes(crate::ipc::node::DEFAULT_CLEANUP_TIMEOUT);
        self.node.cleanup_dead_nodes();
        result.map_err(|e| RuntimeError::from(e).into())
    }
}

impl Drop for Lockstep<'_> {
    fn drop(&mut self) {
        for (_, mut child) in self.children.drain(..) {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channel_names_map_to_instance_and_topic() {
        assert_eq!(
            parse_channel("ac3/run-1/plant_state"),
            Some(("run-1", Topic::PlantState))
        );
        assert_eq!(parse_channel("ac3/x/command"), Some(("x", Topic::Command)));
        assert_eq!(parse_channel("ac3/x/nope"), None);
        assert_eq!(parse_channel("/other/x/command"), None);
    }

    #[test]
    fn an_episode_with_a_lost_state_is_not_replayable() {
        let reset =
            EpisodeControl::new(1, 1, EpisodeCommand::Reset, ControllerKind::Mpc, 0, "T3_V")
                .unwrap();
        let state = |seq| PlantState {
            seq,
            episode_id: 1,
            ..Default::default()
        };
        let mut e = RecordedEpisode {
            run: 0,
            episode_id: 1,
            reset: Some(reset),
            states: vec![state(0), state(1), state(2)],
            commands: BTreeMap::new(),
        };
        assert_eq!(e.incomplete(), None);
        e.states.remove(1);
        assert!(e.incomplete().unwrap().contains("lost PlantState 1"));
        e.states.remove(0);
        assert!(e.incomplete().unwrap().contains("starts at step 2"));
        e.reset = None;
        assert!(e.incomplete().unwrap().contains("Reset"));
    }

    #[test]
    fn a_stream_that_goes_back_starts_the_next_run() {
        let mut c = RunCounter::default();
        // Run 0: episodes 1 and 2; run 1 starts over at episode 1; run 2 repeats its id 1
        // from seq 0 (a third `ac3 run` of one episode).
        let runs: Vec<u32> = [
            (1, 0),
            (1, 1),
            (1, 5),
            (2, 0),
            (2, 3),
            (1, 0),
            (1, 1),
            (1, 0),
        ]
        .into_iter()
        .map(|(e, s)| c.run_of(e, s))
        .collect();
        assert_eq!(runs, [0, 0, 0, 0, 0, 1, 1, 2]);
        // Resets (seq 0): 1, 2, then 1 again.
        let mut r = RunCounter::default();
        let runs: Vec<u32> = [1, 2, 1, 1].into_iter().map(|e| r.run_of(e, 0)).collect();
        assert_eq!(runs, [0, 0, 1, 2]);
    }
}
