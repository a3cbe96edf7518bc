//! Starts `ac3-plant`, `ac3-mpc` and `ac3-agent` as child processes, runs one episode through
//! the episode-control service and returns the plant's `RunSummary` (`ac3 run`).
//!
//! The launcher never leaves children or shared memory behind: every child is terminated
//! (SIGTERM, then SIGKILL after a grace period) and waited for on every path, and on an error
//! path the resources of killed children are cleaned before returning.
//!
//! Supervision ([`Session::supervise`], `ac3 run --supervise`): a service that dies is
//! restarted, at most [`SupervisePolicy::max_restarts`] times per service, after a backoff that
//! doubles with each restart of that service. A restarted MPC or agent re-joins the running
//! episode from the episode-control history (the launcher hands it over with
//! `update_connections`); a restarted plant cannot resume the episode the dead one was running,
//! so the launcher runs the episode again under a new id. Restarts are counted
//! ([`Session::restarts`]) and reported on stderr as they happen. The killed episode is not
//! lost: before the re-run the launcher assembles its partial summary from the final reports
//! of the MPC and the agent (`RunSummary::FLAG_PARTIAL`, [`Session::killed_episodes`]).

use std::ffi::OsString;
use std::path::PathBuf;
use std::process::{Child, Command as Process, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use crate::control;
use crate::episode::Setup;
use crate::ipc::{
    AgentAction, Command, EpisodeCommand, EpisodeControl, MpcPlan, PlantState, Publisher,
    RunSummary, Topic, TopicMonitor, WaitMode, WaitSettings,
};

use crate::runtime::error::RuntimeError;
use crate::runtime::services::ServiceOptions;
use crate::runtime::services::report::EpisodeReports;
use crate::runtime::settings::LoopMode;
use crate::runtime::supervision::error::{
    LaunchError, ServiceExit, ShutdownFailure, ShutdownFailures, StartupWait,
};

/// The three service binaries, in start order.
pub const SERVICE_BINARIES: [&str; 3] = ["ac3-plant", "ac3-mpc", "ac3-agent"];

/// How long a child may take to exit after SIGTERM before it is killed.
pub const TERMINATE_GRACE: Duration = Duration::from_secs(5);

/// The same on error paths ([`Session::abort`]).
pub const ABORT_GRACE: Duration = Duration::from_secs(1);

/// How often the launcher looks at its children and hands the episode-control history to
/// services that (re)joined.
const POLL: Duration = Duration::from_millis(100);

/// How long an attached launcher waits for the retained summary and reports (four of the
/// idle services' wait slices, in which they hand them over; nothing comes from a service
/// that has begun no episode yet).
const RETAINED_EPISODE_WAIT: Duration = Duration::from_millis(200);

/// Restart policy of a supervised session.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SupervisePolicy {
    /// Restarts allowed per service over the session; the next death is an error. Default 3.
    pub max_restarts: u32,
    /// Wait before the first restart of a service, doubled for each further restart of the
    /// same service (a crash loop does not spin). Default 100 ms.
    pub initial_backoff: Duration,
    /// Upper bound of the wait. Default 5 s.
    pub max_backoff: Duration,
}

impl Default for SupervisePolicy {
    fn default() -> Self {
        Self {
            max_restarts: 3,
            initial_backoff: Duration::from_millis(100),
            max_backoff: Duration::from_secs(5),
        }
    }
}

impl SupervisePolicy {
    /// The wait before restart number `n` (0-based) of one service.
    pub fn backoff(&self, n: u32) -> Duration {
        let factor = 1u32.checked_shl(n.min(31)).unwrap_or(u32::MAX);
        self.initial_backoff
            .checked_mul(factor)
            .map_or(self.max_backoff, |d| d.min(self.max_backoff))
    }
}

/// Restarts of a supervised session.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RestartCounts {
    /// Restarts per service, in [`SERVICE_BINARIES`] order (plant, mpc, agent).
    pub services: [u32; 3],
    /// Episodes run again because the plant died while running them.
    pub episodes: u32,
}

impl RestartCounts {
    /// Restarts of the plant.
    pub fn plant(&self) -> u32 {
        self.services[0]
    }
    /// Restarts of the MPC.
    pub fn mpc(&self) -> u32 {
        self.services[1]
    }
    /// Restarts of the agent.
    pub fn agent(&self) -> u32 {
        self.services[2]
    }
}

/// What one attempt at an episode ended with.
enum Attempt {
    Finished(Box<RunSummary>),
    /// The plant died and was restarted: the episode must run again.
    PlantRestarted,
}

/// One episode to run on the services.
#[derive(Debug, Clone)]
pub struct LaunchSpec {
    /// Resolved service options (config dir, instance, mode, wait, iceoryx2 prefix).
    pub options: ServiceOptions,
    pub scenario: String,
    pub controller: control::ControllerKind,
    /// Seed of the episode (default: the scenario's).
    pub seed: Option<u64>,
    /// Policy checkpoint for the learnt controllers.
    pub checkpoint: Option<PathBuf>,
    /// Where the service binaries are.
    pub bin_dir: PathBuf,
    /// Further arguments of each service, in [`SERVICE_BINARIES`] order (e.g. the agent's
    /// training options, the plant's latency-log directory).
    pub extra_args: [Vec<OsString>; 3],
    /// Services, in [`SERVICE_BINARIES`] order, that this launcher does not start: they run on
    /// another host and are reached through `ac3-bridge` (docs/deployment.md, "Two hosts").
    /// The start-up handshake then waits for the bridge instead (see [`Session::start`]).
    pub remote: [bool; 3],
    /// The three services already run on this host (systemd units, or started by hand):
    /// this launcher starts none, stops none and only drives their episodes (`ac3 run
    /// --attach`). The handshake finds each by the publisher of the topic it alone publishes
    /// ([`DataTopics::missing_attached`]).
    pub attached: bool,
}

impl LaunchSpec {
    /// Whether service `index` of [`SERVICE_BINARIES`] is started here.
    pub fn spawns(&self, index: usize) -> bool {
        !self.attached && !self.remote[index]
    }

    /// The episode-control subscribers a Reset must reach: one per service started here or
    /// attached to, plus the bridge that forwards episode control to the remote ones.
    pub fn control_receivers(&self) -> usize {
        let local = self.remote.iter().filter(|r| !**r).count();
        local + usize::from(self.remote.iter().any(|r| *r))
    }

    /// Whether some service outlives this launcher (attached or remote): it may have served
    /// other clients' episodes, after which this launcher numbers its own.
    pub fn has_long_lived_services(&self) -> bool {
        self.attached || self.remote.iter().any(|r| *r)
    }
}

/// The directory of the running executable, where the service binaries are installed.
pub fn sibling_bin_dir() -> Result<PathBuf, RuntimeError> {
    let exe = std::env::current_exe().map_err(LaunchError::LocateExecutable)?;
    match exe.parent() {
        Some(dir) => Ok(dir.to_path_buf()),
        None => Err(LaunchError::NoBinDir { path: exe }.into()),
    }
}

/// Runs one episode on freshly started services and returns its summary. `setup` is the
/// loaded config directory (already validated by the caller, who also resolved the scenario and
/// checked the checkpoint).
pub fn run_episode(spec: &LaunchSpec, setup: &Setup) -> Result<RunSummary, RuntimeError> {
    let mut session = Session::start(spec, setup)?;
    let result = session.run_episode(&spec.scenario, spec.seed);
    match result {
        Ok(summary) => session.shutdown().map(|()| summary),
        Err(e) => {
            session.abort();
            Err(e)
        }
    }
}

/// The three services running as children of this process, driven episode after episode
/// through the episode-control service (`ac3 run` runs one; soak runs, the latency harness
/// and training through the services run many on the same processes).
///
/// Dropping a session kills its children; [`Session::shutdown`] stops them in order.
pub struct Session<'a> {
    spec: &'a LaunchSpec,
    setup: &'a Setup,
    node: crate::ipc::IpcNode,
    control: Publisher<EpisodeControl>,
    summaries: crate::ipc::Subscriber<RunSummary>,
    /// The data topics, to see that every service has subscribed before an episode starts.
    data_topics: DataTopics,
    children: Children,
    /// Control-message sequence number (the last one sent).
    seq: u64,
    /// The last episode id used.
    episode_id: u64,
    /// Restart policy; `None`: a service that dies is an error.
    supervise: Option<SupervisePolicy>,
    restarts: RestartCounts,
    /// The MPC's and the agent's reports: a refused Reset ends the episode at once, and
    /// they make the summary of an episode whose plant died.
    reports: ServiceReports,
    /// What the MPC and the agent reported of the current episode so far.
    tally: EpisodeReports,
    /// Partial summaries of the episodes whose plant died, in order.
    killed: Vec<RunSummary>,
}

impl<'a> Session<'a> {
    /// Starts the three service binaries and waits (up to `startup_timeout_s`) until all of
    /// them have subscribed to the episode-control service.
    pub fn start(spec: &'a LaunchSpec, setup: &'a Setup) -> Result<Self, RuntimeError> {
        let opts = &spec.options;
        let local = SERVICE_BINARIES
            .into_iter()
            .enumerate()
            .filter(|(i, _)| spec.spawns(*i));
        for (_, bin) in local {
            let path = spec.bin_dir.join(bin);
            if !path.is_file() {
                return Err(LaunchError::BinaryMissing { path }.into());
            }
        }
        let node = opts.open_node(&format!("ac3-run-{}", std::process::id()))?;
        let wait = opts.wait;
        // One launcher per instance: the episode topic has one publisher slot. A second
        // `ac3 run` on a busy instance is refused (exit 2) before it starts anything.
        let control = node
            .publisher::<EpisodeControl>(wait.mode)
            .map_err(|e| match e {
                crate::ipc::IpcError::PublisherTaken { .. } => RuntimeError::Busy {
                    instance: opts.instance.to_string(),
                    source: Box::new(e),
                },
                e => e.into(),
            })?;
        let summaries = node.subscriber::<RunSummary>(WaitSettings::new(wait.mode))?;
        let reports = ServiceReports::open(&node, wait.mode)?;
        let data_topics = DataTopics::open(&node, wait.mode)?;
        let children = Children::spawn(spec)?;
        let mut session = Self {
            spec,
            setup,
            node,
            control,
            summaries,
            data_topics,
            children,
            seq: 0,
            episode_id: 0,
            supervise: None,
            restarts: RestartCounts::default(),
            reports,
            tally: EpisodeReports::default(),
            killed: Vec::new(),
        };
        if spec.has_long_lived_services() {
            session.episode_id = session.last_retained_episode();
        }
        if let Err(e) = session.wait_for_services() {
            session.abort();
            return Err(e);
        }
        Ok(session)
    }

    /// Attached or remote services may have served other clients before this one: the id
    /// of the last episode any of them began, or 0. The plant's summary topic retains its
    /// last summary, the MPC's and the agent's report topics their last report (idle
    /// services, and a bridge's imported topics, hand them to a new subscriber within
    /// [`STOP_POLL`]); the reports also cover a plant restarted since, which retains nothing,
    /// and a plant started by this launcher. It waits until both reports are there (services
    /// that have run no episode retain nothing: then the whole wait). This launcher's probes
    /// are Stops of that episode and its first Reset the next id: the MPC and the agent
    /// refuse a Reset that repeats an id they began (its samples could pass for the earlier
    /// episode's, still in the services' latest-value slots), and the sequence trackers see
    /// a newer episode.
    fn last_retained_episode(&mut self) -> u64 {
        use crate::runtime::services::STOP_POLL;
        let deadline = Instant::now() + RETAINED_EPISODE_WAIT;
        let mut summary = 0;
        while Instant::now() < deadline {
            // A receive error leaves the count at what was seen (0: number from 1).
            while let Ok(Some(s)) = self.summaries.try_receive() {
                summary = summary.max(s.episode_id);
            }
            self.reports.take_retained();
            if self.reports.heard(1) && self.reports.heard(2) {
                break;
            }
            std::thread::sleep(STOP_POLL / 5);
        }
        summary.max(self.reports.newest_episode())
    }

    /// With a remote MPC or agent (the agent only for a controller that uses it; it idles
    /// otherwise): the first one not heard of yet. The bridge's ports stand in for a remote
    /// service here, so only its announcement (or a report of an earlier episode), handed on
    /// by the bridges, shows that it runs. A report that comes later than
    /// [`Session::last_retained_episode`] waited still moves this launcher's numbering.
    fn missing_remote_report(&mut self, instance: &str) -> Option<StartupWait> {
        let needed = [false, true, self.spec.controller.uses_agent()];
        let unheard = |reports: &ServiceReports| {
            (1..SERVICE_BINARIES.len()).find(|&service| {
                self.spec.remote[service] && needed[service] && !reports.heard(service)
            })
        };
        unheard(&self.reports)?;
        self.reports.take_retained();
        self.episode_id = self.episode_id.max(self.reports.newest_episode());
        unheard(&self.reports).map(|service| StartupWait::RemoteReport {
            service: SERVICE_BINARIES[service],
            instance: instance.to_string(),
            topic: [Topic::MpcReport, Topic::AgentReport][service - 1],
        })
    }

    /// Restarts services that die from now on, as `policy` says (see the module docs).
    pub fn supervise(&mut self, policy: SupervisePolicy) {
        self.supervise = Some(policy);
    }

    /// Restarts so far.
    pub fn restarts(&self) -> RestartCounts {
        self.restarts
    }

    /// The partial summaries (`RunSummary::FLAG_PARTIAL`) of the episodes whose plant died,
    /// in order, each taken before its episode was run again.
    pub fn killed_episodes(&self) -> &[RunSummary] {
        &self.killed
    }

    /// Looks at every child: without supervision a dead one is an error; with it, a dead one is
    /// restarted (after its backoff) unless it has used up its restarts. Returns whether the
    /// plant was restarted.
    fn check_services(&mut self) -> Result<bool, RuntimeError> {
        let Some(policy) = self.supervise else {
            self.children.check_alive()?;
            return Ok(false);
        };
        let mut plant_restarted = false;
        for (index, name) in SERVICE_BINARIES.into_iter().enumerate() {
            if !self.spec.spawns(index) {
                continue;
            }
            let Some(status) = self.children.exited(name)? else {
                continue;
            };
            let used = self.restarts.services[index];
            if used >= policy.max_restarts {
                return Err(LaunchError::RestartsUsedUp {
                    service: name,
                    exit: ServiceExit(status),
                    restarts: used,
                    limit: policy.max_restarts,
                }
                .into());
            }
            let backoff = policy.backoff(used);
            tracing::warn!(
                "ac3 run: {name} exited ({}); restart {} of {} in {} ms",
                ServiceExit(status),
                used + 1,
                policy.max_restarts,
                backoff.as_millis()
            );
            self.sleep_unless_stopped(backoff)?;
            // The dead process's shared memory goes first, so that the new one starts clean
            // (it cleans too, at start) and the control publisher stops counting its ports.
            self.node.cleanup_dead_nodes();
            self.children.respawn(index, self.spec)?;
            self.restarts.services[index] += 1;
            plant_restarted |= index == 0;
        }
        Ok(plant_restarted)
    }

    fn sleep_unless_stopped(&self, total: Duration) -> Result<(), RuntimeError> {
        let stop = crate::runtime::supervision::signal::stop_flag()?;
        let end = Instant::now() + total;
        loop {
            if crate::runtime::supervision::signal::stop_requested(stop) {
                return Err(RuntimeError::Interrupted {
                    during: "during a restart".into(),
                });
            }
            let now = Instant::now();
            if now >= end {
                return Ok(());
            }
            std::thread::sleep((end - now).min(Duration::from_millis(20)));
        }
    }

    /// The episode-control message `command` for the current episode.
    fn message(
        &mut self,
        command: EpisodeCommand,
        scenario: &str,
        seed: u64,
    ) -> Result<EpisodeControl, RuntimeError> {
        self.seq += 1;
        let controller = self.spec.controller;
        EpisodeControl::new(
            self.seq,
            self.episode_id,
            command,
            controller,
            seed,
            scenario,
        )
        .map_err(|e| RuntimeError::Usage(format!("scenario `{scenario}`: {e}")))
    }

    /// Start-up handshake: a subscriber count is only known to the publisher on delivery, so
    /// a harmless Stop of episode 0 (no episode has that id) is sent until all three services
    /// receive it, and until every service's own control and data subscribers exist, looked
    /// up by process id ([`DataTopics::missing`]): an episode started before a service's
    /// control subscriber existed would never reach it, one started before its data
    /// subscribers would lose its first state, and the plant would wait for a command that
    /// never comes. With remote services, the bridge stands in for them: it must receive the
    /// probe, and subscribe to every local topic a remote service reads (a bridge subscribes
    /// only once its peer on the other host does, see `bridge::settings`).
    fn wait_for_services(&mut self) -> Result<(), RuntimeError> {
        let opts = &self.spec.options;
        let startup_deadline =
            Instant::now() + Duration::from_secs_f64(opts.settings.startup_timeout_s);
        let stop = crate::runtime::supervision::signal::stop_flag()?;
        let instance = opts.instance.to_string();
        loop {
            if crate::runtime::supervision::signal::stop_requested(stop) {
                return Err(RuntimeError::Interrupted {
                    during: "during start-up".into(),
                });
            }
            self.check_services()?;
            let mut probe = self.message(EpisodeCommand::Stop, &self.spec.scenario.clone(), 0)?;
            let delivered = self.control.send(&mut probe)?;
            let missing = if self.spec.attached {
                self.data_topics.missing_attached(self.spec, &instance)
            } else {
                self.data_topics
                    .missing(&self.children)
                    .or_else(|| self.data_topics.missing_bridge(self.spec, &self.children))
                    .map(|(service, topic)| StartupWait::DataTopic {
                        service,
                        instance: instance.clone(),
                        topic,
                    })
            };
            let missing = match missing {
                None => self.missing_remote_report(&instance),
                some => some,
            };
            let receivers = self.spec.control_receivers();
            if delivered >= receivers && missing.is_none() {
                return Ok(());
            }
            if Instant::now() >= startup_deadline {
                let waiting_for = match missing {
                    Some(wait) if delivered >= receivers => wait,
                    Some(wait @ StartupWait::Attached { .. }) => wait,
                    _ => StartupWait::Control {
                        delivered,
                        of: receivers,
                        instance,
                    },
                };
                return Err(LaunchError::StartupTimeout {
                    waiting_for,
                    timeout_s: opts.settings.startup_timeout_s,
                }
                .into());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Runs one episode of `scenario` (seed: the scenario's unless given) and returns the
    /// plant's summary. Each call uses the next episode id (and, supervised, each run again
    /// after a plant restart).
    pub fn run_episode(
        &mut self,
        scenario_name: &str,
        seed: Option<u64>,
    ) -> Result<RunSummary, RuntimeError> {
        loop {
            match self.attempt_episode(scenario_name, seed)? {
                Attempt::Finished(summary) => return Ok(*summary),
                Attempt::PlantRestarted => {
                    // The new plant must have subscribed before the episode is reset again.
                    // Its start-up probes are Stops of the killed episode: the MPC and the
                    // agent answer them with their final reports.
                    self.wait_for_services()?;
                    let killed = self.killed_episode_summary(scenario_name, seed);
                    self.killed.push(killed);
                    self.restarts.episodes += 1;
                }
            }
        }
    }

    /// The partial summary of the episode whose plant died, from the MPC's and the agent's
    /// final reports (waited for at most `FINAL_REPORT_WAIT`; a dead MPC or agent leaves its
    /// last report, or none). Reported on stderr at once, before the episode runs again.
    fn killed_episode_summary(&mut self, scenario: &str, seed: Option<u64>) -> RunSummary {
        use crate::runtime::services::plant_loop::FINAL_REPORT_WAIT;
        let episode_id = self.episode_id;
        let mut reports = self.tally;
        let deadline = Instant::now() + FINAL_REPORT_WAIT;
        loop {
            // A receive error leaves what was heard: the summary is partial anyway.
            let _ = reports.mpc.drain(&self.reports.mpc);
            let _ = reports.agent.drain(&self.reports.agent);
            let done = (reports.mpc.is_final() || self.reports.mpc.publisher_count() == 0)
                && (reports.agent.is_final() || self.reports.agent.publisher_count() == 0);
            if done || Instant::now() >= deadline {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        let mpc = reports.mpc.total();
        let mut summary = RunSummary {
            episode_id,
            sim_time_s: mpc.sim_time_s,
            steps: mpc.steps,
            agent_fallbacks: mpc.agent_fallbacks,
            mpc_fallbacks: mpc.mpc_fallbacks,
            safe_stops: mpc.safe_stops,
            controller: self.spec.controller.to_wire(),
            status: crate::ipc::RunStatus::Failed.to_wire(),
            flags: RunSummary::FLAG_PARTIAL,
            scenario: crate::ipc::messages::scenario_name_bytes(scenario).unwrap_or_default(),
            ..Default::default()
        };
        reports.fill_summary(&mut summary);
        tracing::warn!(
            "ac3 run: episode {episode_id} ({scenario}, seed {}) lost its plant after {} steps \
             ({:.1} s simulated; as the MPC saw it): fallbacks agent {}, mpc {}, safe stops {}; \
             rejected {}, sequence errors {}, clamped {}{}; running it again",
            seed.map_or_else(|| "of the scenario".to_string(), |s| s.to_string()),
            summary.steps,
            summary.sim_time_s,
            summary.agent_fallbacks,
            summary.mpc_fallbacks,
            summary.safe_stops,
            summary.rejected_messages,
            summary.sequence_errors,
            summary.clamped_inputs,
            if reports.mpc.heard() && reports.agent.heard() {
                ""
            } else {
                " (a service sent no report)"
            }
        );
        summary
    }

    fn attempt_episode(
        &mut self,
        scenario_name: &str,
        seed: Option<u64>,
    ) -> Result<Attempt, RuntimeError> {
        let setup = self.setup;
        let opts = &self.spec.options;
        let scenario = crate::runtime::services::scenario_named(
            setup,
            self.spec.controller,
            scenario_name,
            seed.unwrap_or(0),
        )?;
        let seed = seed.unwrap_or(scenario.spec.seed);
        self.episode_id += 1;
        let episode_id = self.episode_id;
        self.tally = EpisodeReports::new(episode_id);
        let delivered = {
            let mut reset = self.message(EpisodeCommand::Reset, scenario_name, seed)?;
            self.control.send(&mut reset)?
        };
        let receivers = self.spec.control_receivers();
        if delivered < receivers {
            if self.check_services()? {
                return Ok(Attempt::PlantRestarted);
            }
            return Err(LaunchError::ResetNotDelivered {
                episode: episode_id,
                delivered,
                of: receivers,
            }
            .into());
        }
        let mut start = self.message(EpisodeCommand::Start, scenario_name, seed)?;
        self.control.send(&mut start)?;

        let ts = setup.control_period_s();
        let max_steps = (scenario.spec.max_duration_s / ts).ceil()
            + f64::from(opts.settings.fallback.max_safe_stop_steps);
        let per_step = match opts.mode {
            LoopMode::Realtime => opts.settings.tick_period(ts).as_secs_f64(),
            LoopMode::Lockstep => 0.5,
        };
        let run_deadline = Instant::now()
            + Duration::from_secs_f64(max_steps * per_step)
            + opts.settings.fallback.lockstep_timeout()
            + Duration::from_secs(60);
        let stop = crate::runtime::supervision::signal::stop_flag()?;
        let mut stop_sent: Option<Instant> = None;
        loop {
            if stop_sent.is_none() && crate::runtime::supervision::signal::stop_requested(stop) {
                // SIGINT/SIGTERM: ask the plant to end the episode (it brakes to standstill
                // and publishes a summary with status Stopped), then shut the services down.
                let mut m = self.message(EpisodeCommand::Stop, scenario_name, seed)?;
                self.control.send(&mut m)?;
                stop_sent = Some(Instant::now());
            }
            // A service that refused the Reset (a checkpoint that does not fit the
            // controller, a bad MPC config) cannot serve the episode: it ends now, with the
            // refusal in its summary, rather than in a safe stop after every step's timeout.
            let _ = self.tally.mpc.drain(&self.reports.mpc);
            let _ = self.tally.agent.drain(&self.reports.agent);
            if stop_sent.is_none() && (self.tally.mpc.refused() || self.tally.agent.refused()) {
                let mut m = self.message(EpisodeCommand::Stop, scenario_name, seed)?;
                self.control.send(&mut m)?;
                stop_sent = Some(Instant::now());
            }
            if stop_sent.is_some_and(|t| t.elapsed() > Duration::from_secs(5)) {
                return Err(LaunchError::NoSummaryAfterStop.into());
            }
            if self.check_services()? {
                return Ok(Attempt::PlantRestarted);
            }
            // A restarted MPC or agent receives the last Reset and Start from the history.
            self.control.update_connections()?;
            if let Some(summary) =
                crate::runtime::services::interruptible(self.summaries.wait_for(POLL))?
                && summary.episode_id == episode_id
            {
                let mut m = self.message(EpisodeCommand::Stop, scenario_name, seed)?;
                let _ = self.control.send(&mut m);
                return Ok(Attempt::Finished(Box::new(summary)));
            }
            if Instant::now() >= run_deadline {
                return Err(LaunchError::NoSummary {
                    instance: opts.instance.to_string(),
                }
                .into());
            }
        }
    }

    /// Process ids of the running services, in [`SERVICE_BINARIES`] order (for RSS sampling
    /// and fault injection).
    pub fn pids(&self) -> Vec<(&'static str, u32)> {
        self.children
            .procs
            .iter()
            .map(|(name, child)| (*name, child.id()))
            .collect()
    }

    /// SIGTERM to every service, waits for each (killing one that overstays its grace
    /// period) and cleans the resources of any that died. An error if one exited unsuccessfully.
    pub fn shutdown(mut self) -> Result<(), RuntimeError> {
        let result = self.children.terminate();
        self.cleanup_after_children();
        result
    }

    /// Stops every service and cleans their resources (error paths): SIGTERM first, SIGKILL
    /// after [`ABORT_GRACE`]. A service killed outright in the middle of its own dead-node
    /// cleanup (the MPC checks for a dead agent that way) would leave that node's monitor
    /// files behind for good.
    pub fn abort(mut self) {
        let _ = self.children.terminate_within(ABORT_GRACE);
        self.cleanup_after_children();
    }

    /// Removes the resources of every dead node, waiting for a node another process had
    /// started to clean (a child killed in the middle of its own dead-node cleanup leaves
    /// that cleanup to be finished here).
    fn cleanup_after_children(&self) {
        self.node
            .iceoryx2_node()
            .blocking_cleanup_dead_nodes(crate::ipc::node::DEFAULT_CLEANUP_TIMEOUT);
        self.node.cleanup_dead_nodes();
    }
}

/// The launcher's subscribers of the MPC's and the agent's reports.
struct ServiceReports {
    mpc: crate::ipc::Subscriber<crate::ipc::MpcReport>,
    agent: crate::ipc::Subscriber<crate::ipc::AgentReport>,
    /// The newest episode each of the MPC and the agent reported before this launcher's
    /// first episode (0: the announcement of a service that has run none); `None` while
    /// nothing of it was heard.
    retained: [Option<u64>; 2],
}

impl ServiceReports {
    fn open(node: &crate::ipc::IpcNode, mode: WaitMode) -> Result<Self, RuntimeError> {
        Ok(Self {
            mpc: node.subscriber(WaitSettings::new(mode))?,
            agent: node.subscriber(WaitSettings::new(mode))?,
            retained: [None, None],
        })
    }

    /// Takes the reports retained for this launcher (before its first episode only: later
    /// reports are the episode tally's). A receive error leaves what was heard.
    fn take_retained(&mut self) {
        let [mpc, agent] = &mut self.retained;
        while let Ok(Some(r)) = self.mpc.try_receive() {
            *mpc = Some(mpc.unwrap_or(0).max(r.episode_id));
        }
        while let Ok(Some(r)) = self.agent.try_receive() {
            *agent = Some(agent.unwrap_or(0).max(r.episode_id));
        }
    }

    /// Whether `service` (1: the MPC, 2: the agent, as in [`SERVICE_BINARIES`]) was heard.
    fn heard(&self, service: usize) -> bool {
        self.retained[service - 1].is_some()
    }

    /// The newest episode the MPC or the agent reported (0: none).
    fn newest_episode(&self) -> u64 {
        self.retained.iter().flatten().copied().max().unwrap_or(0)
    }
}

/// Port-less views of the data topics and of the episode-control topic, and which service
/// subscribes to which (the launcher's and the replayer's start-up handshakes).
pub(crate) struct DataTopics {
    states: TopicMonitor<PlantState>,
    actions: TopicMonitor<AgentAction>,
    plans: TopicMonitor<MpcPlan>,
    commands: TopicMonitor<Command>,
    control: TopicMonitor<EpisodeControl>,
}

impl DataTopics {
    pub(crate) fn open(node: &crate::ipc::IpcNode, mode: WaitMode) -> Result<Self, RuntimeError> {
        Ok(Self {
            states: node.monitor(mode)?,
            actions: node.monitor(mode)?,
            plans: node.monitor(mode)?,
            commands: node.monitor(mode)?,
            control: node.monitor(mode)?,
        })
    }

    /// The first (service, topic) whose subscriber does not exist yet, in
    /// [`SERVICE_BINARIES`] order: every service reads the episode topic; the plant reads
    /// commands; the MPC states and actions; the agent states, plans and commands. Looked up
    /// by process id: a count of the episode topic's subscribers would include a recorder's
    /// (`ac3 record` stays subscribed between runs) or a test's, and a Reset sent while a
    /// service's own subscriber did not exist yet never reached it.
    fn missing(&self, children: &Children) -> Option<(&'static str, Topic)> {
        self.missing_of(&children.procs)
    }

    /// [`DataTopics::missing`] for the services `procs` (named as in [`SERVICE_BINARIES`]).
    pub(crate) fn missing_of(
        &self,
        procs: &[(&'static str, Child)],
    ) -> Option<(&'static str, Topic)> {
        self.missing_of_pids(procs.iter().map(|(name, child)| (*name, child.id())))
    }

    /// Attached services ([`LaunchSpec::attached`]): each is the process of the one
    /// publisher of the topic that service alone publishes (the plant's states, the MPC's
    /// commands, the agent's actions), then looked up as [`DataTopics::missing_of`] does.
    /// A topic with no publisher (the service is not running) or with more than one (a
    /// topic created with spare slots by another process: which one is the service is not
    /// known) is what the start-up waits for.
    fn missing_attached(&self, spec: &LaunchSpec, instance: &str) -> Option<StartupWait> {
        let publishers = [
            (Topic::PlantState, self.states.publisher_pids()),
            (Topic::Command, self.commands.publisher_pids()),
            (Topic::AgentAction, self.actions.publisher_pids()),
        ];
        let mut procs = Vec::with_capacity(SERVICE_BINARIES.len());
        for (index, (service, (topic, pids))) in
            SERVICE_BINARIES.into_iter().zip(publishers).enumerate()
        {
            // A remote service's topics here are the bridge's (below).
            if spec.remote[index] {
                continue;
            }
            match pids[..] {
                [pid] => procs.push((service, pid)),
                _ => {
                    return Some(StartupWait::Attached {
                        service,
                        instance: instance.to_string(),
                        topic,
                        publishers: pids.len(),
                    });
                }
            }
        }
        let local: Vec<u32> = procs.iter().map(|(_, pid)| *pid).collect();
        self.missing_of_pids(procs)
            .or_else(|| self.missing_bridge_of(spec, &local))
            .map(|(service, topic)| StartupWait::DataTopic {
                service,
                instance: instance.to_string(),
                topic,
            })
    }

    /// [`DataTopics::missing_of`] for (service, process id) pairs.
    fn missing_of_pids(
        &self,
        procs: impl IntoIterator<Item = (&'static str, u32)>,
    ) -> Option<(&'static str, Topic)> {
        for (name, pid) in procs {
            if !self.control.has_subscriber_of(pid) {
                return Some((name, Topic::Episode));
            }
            let needs: &[(Topic, bool)] = match name {
                "ac3-plant" => &[(Topic::Command, self.commands.has_subscriber_of(pid))],
                "ac3-mpc" => &[
                    (Topic::PlantState, self.states.has_subscriber_of(pid)),
                    (Topic::AgentAction, self.actions.has_subscriber_of(pid)),
                ],
                _ => &[
                    (Topic::PlantState, self.states.has_subscriber_of(pid)),
                    (Topic::MpcPlan, self.plans.has_subscriber_of(pid)),
                    (Topic::Command, self.commands.has_subscriber_of(pid)),
                ],
            };
            if let Some((topic, _)) = needs.iter().find(|(_, present)| !present) {
                return Some((name, *topic));
            }
        }
        None
    }

    /// With remote services: the first (remote service, topic) that a local service publishes
    /// and that no bridge (a subscriber of another process than the local services) reads yet.
    fn missing_bridge(
        &self,
        spec: &LaunchSpec,
        children: &Children,
    ) -> Option<(&'static str, Topic)> {
        let local: Vec<u32> = children.procs.iter().map(|(_, c)| c.id()).collect();
        self.missing_bridge_of(spec, &local)
    }

    /// [`DataTopics::missing_bridge`] with the local services' process ids `local`.
    fn missing_bridge_of(&self, spec: &LaunchSpec, local: &[u32]) -> Option<(&'static str, Topic)> {
        // (reader, topic, its publisher) of every data topic, by service index.
        const READS: [(usize, Topic, usize); 6] = [
            (0, Topic::Command, 1),
            (1, Topic::PlantState, 0),
            (1, Topic::AgentAction, 2),
            (2, Topic::PlantState, 0),
            (2, Topic::MpcPlan, 1),
            (2, Topic::Command, 1),
        ];
        for (reader, topic, publisher) in READS {
            // A local reader, or a remote publisher: nothing to bridge from here.
            if !spec.remote[reader] || spec.remote[publisher] {
                continue;
            }
            let bridged = match topic {
                Topic::PlantState => self.states.has_subscriber_except(local),
                Topic::AgentAction => self.actions.has_subscriber_except(local),
                Topic::MpcPlan => self.plans.has_subscriber_except(local),
                _ => self.commands.has_subscriber_except(local),
            };
            if !bridged {
                return Some((SERVICE_BINARIES[reader], topic));
            }
        }
        None
    }
}

/// The service processes of one run.
struct Children {
    procs: Vec<(&'static str, Child)>,
}

impl Children {
    fn spawn(spec: &LaunchSpec) -> Result<Self, RuntimeError> {
        let mut children = Self { procs: Vec::new() };
        for (index, name) in SERVICE_BINARIES.into_iter().enumerate() {
            if !spec.spawns(index) {
                continue;
            }
            match spawn_service(spec, index) {
                Ok(child) => children.procs.push((name, child)),
                Err(e) => {
                    children.kill_all();
                    return Err(e);
                }
            }
        }
        Ok(children)
    }

    /// The exit status of service `name` if it has exited (and has been reaped); `None` also
    /// for a service not started here.
    fn exited(&mut self, name: &str) -> Result<Option<ExitStatus>, RuntimeError> {
        let Some((name, child)) = self.procs.iter_mut().find(|(n, _)| *n == name) else {
            return Ok(None);
        };
        let service: &'static str = name;
        child
            .try_wait()
            .map_err(|source| LaunchError::Wait { service, source }.into())
    }

    /// Starts service `index` of [`SERVICE_BINARIES`] again in place of its exited process.
    fn respawn(&mut self, index: usize, spec: &LaunchSpec) -> Result<(), RuntimeError> {
        let name = SERVICE_BINARIES[index];
        let child = spawn_service(spec, index)?;
        if let Some(slot) = self.procs.iter_mut().find(|(n, _)| *n == name) {
            slot.1 = child;
        }
        Ok(())
    }

    /// An error if any service has exited.
    fn check_alive(&mut self) -> Result<(), RuntimeError> {
        for (name, child) in &mut self.procs {
            let exited = child.try_wait().map_err(|source| LaunchError::Wait {
                service: name,
                source,
            })?;
            if let Some(status) = exited {
                return Err(LaunchError::ExitedEarly {
                    service: name,
                    exit: ServiceExit(status),
                }
                .into());
            }
        }
        Ok(())
    }

    /// SIGTERM to every child, then waits; a child that does not exit within the grace
    /// period is killed. An error if any exited unsuccessfully.
    fn terminate(&mut self) -> Result<(), RuntimeError> {
        self.terminate_within(TERMINATE_GRACE)
    }

    /// [`Children::terminate`] with a grace period of `grace`.
    fn terminate_within(&mut self, grace: Duration) -> Result<(), RuntimeError> {
        terminate_within(self.procs.drain(..).collect(), grace).map_err(RuntimeError::from)
    }

    fn kill_all(&mut self) {
        for (_, mut child) in self.procs.drain(..) {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

impl Drop for Children {
    fn drop(&mut self) {
        self.kill_all();
    }
}

/// SIGTERM to every child of `procs` (named by service), then waits; a child that does not
/// exit within `grace` is killed. Every child is reaped on return. An error lists each that
/// exited unsuccessfully or had to be killed.
pub fn terminate_within(
    mut procs: Vec<(&'static str, Child)>,
    grace: Duration,
) -> Result<(), LaunchError> {
    for (_, child) in &mut procs {
        // A child already reaped (it died, supervision noticed) must not be signalled: its
        // pid may belong to another process by now.
        if matches!(child.try_wait(), Ok(None)) {
            send_sigterm(child);
        }
    }
    let deadline = Instant::now() + grace;
    let mut failures = Vec::new();
    for (service, mut child) in procs {
        let status = loop {
            match child.try_wait() {
                Ok(Some(status)) => break Some(status),
                Ok(None) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(10));
                }
                _ => {
                    let _ = child.kill();
                    let _ = child.wait();
                    break None;
                }
            }
        };
        match status {
            Some(s) if s.success() => {}
            Some(s) => failures.push(ShutdownFailure::Exited {
                service,
                exit: ServiceExit(s),
            }),
            None => failures.push(ShutdownFailure::Killed { service, grace }),
        }
    }
    if failures.is_empty() {
        Ok(())
    } else {
        Err(LaunchError::Shutdown(ShutdownFailures(failures)))
    }
}

/// Sends SIGTERM (the services' orderly shutdown) to a child.
pub fn send_sigterm(child: &Child) {
    if let Ok(pid) = libc::pid_t::try_from(child.id()) {
        // SAFETY: kill(2) with a pid this process spawned and has not yet waited for, so the
        // pid cannot have been reused.
        unsafe {
            libc::kill(pid, libc::SIGTERM);
        }
    }
}

/// A child gets SIGTERM (its orderly shutdown: the episode ends in a safe stop, its shared
/// memory is removed) when the launcher dies, even by `kill -9`: no orphaned services keep an
/// instance busy. Linux's parent-death signal is tied to the thread that spawned the child,
/// so sessions spawn and respawn their services from the thread that owns them.
fn die_with_launcher(cmd: &mut Process) {
    use std::os::unix::process::CommandExt;
    let launcher = libc::pid_t::try_from(std::process::id()).unwrap_or(0);
    // SAFETY: prctl and getppid are async-signal-safe; nothing is allocated between fork and
    // exec.
    unsafe {
        cmd.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM as libc::c_ulong) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // The launcher died before the signal was armed.
            if libc::getppid() != launcher {
                return Err(std::io::Error::other("the launcher exited"));
            }
            Ok(())
        });
    }
}

/// Starts service `index` of [`SERVICE_BINARIES`] with the launch options.
pub fn spawn_service(spec: &LaunchSpec, index: usize) -> Result<Child, RuntimeError> {
    let opts = &spec.options;
    let bin = SERVICE_BINARIES[index];
    let extra = &spec.extra_args[index];
    let mut cmd = Process::new(spec.bin_dir.join(bin));
    cmd.arg("--config")
        .arg(&opts.config_dir)
        .args(["--instance", opts.instance.as_str()])
        .args(["--mode", opts.mode.as_str()])
        .args(["--wait", opts.wait.mode.as_str()])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        // The children of `ac3 run` are not the unit's main process: if `ac3 run`
        // itself runs under systemd, they must not report to its notify socket.
        .env_remove("NOTIFY_SOCKET")
        .env_remove("WATCHDOG_USEC")
        .env_remove("WATCHDOG_PID");
    if let Some(prefix) = &opts.iox_prefix {
        cmd.args(["--iox-prefix", prefix]);
    }
    if bin == "ac3-agent"
        && let Some(path) = &spec.checkpoint
    {
        cmd.arg("--checkpoint").arg(path);
    }
    cmd.args(extra);
    die_with_launcher(&mut cmd);
    cmd.spawn().map_err(|source| {
        LaunchError::Spawn {
            path: spec.bin_dir.join(bin),
            source,
        }
        .into()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_per_restart_up_to_the_bound() {
        let p = SupervisePolicy::default();
        let ms = |n| p.backoff(n).as_millis();
        assert_eq!((ms(0), ms(1), ms(2), ms(5)), (100, 200, 400, 3200));
        assert_eq!(p.backoff(6), p.max_backoff);
        assert_eq!(p.backoff(u32::MAX), p.max_backoff);
        let zero = SupervisePolicy {
            initial_backoff: Duration::ZERO,
            ..p
        };
        assert_eq!(zero.backoff(3), Duration::ZERO);
    }

    #[test]
    fn restart_counts_name_the_services_in_start_order() {
        let c = RestartCounts {
            services: [1, 2, 3],
            episodes: 1,
        };
        assert_eq!((c.plant(), c.mpc(), c.agent()), (1, 2, 3));
        assert_eq!(SERVICE_BINARIES, ["ac3-plant", "ac3-mpc", "ac3-agent"]);
    }
}
