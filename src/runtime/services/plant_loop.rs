//! `ac3-plant`: owns the simulated vehicle, the reference and the clock; publishes
//! `PlantState[i]`, applies `Command[i]`, hashes the trajectory, measures every stage's latency
//! from the command's stamps and publishes the `RunSummary` at the end of an episode.
//!
//! lockstep: the plant advances only on `Command[i]` (a liveness timeout → safe stop).
//! realtime: the plant ticks on [`crate::ipc::run_periodic`]; a command that is not there by
//! the end-to-end budget is replaced by the previous one (zero-order hold, a deadline miss);
//! repeated misses → safe stop. A HIL bridge replaces this process with the same messages.
//!
//! Two kinds of safe stop. A *latched* one (a SAFE_STOP command, or repeated fallbacks and late
//! commands) brakes to standstill and ends the episode. A *controller loss* (no command at all:
//! the lockstep liveness timeout, or N consecutive held commands in realtime) brakes to
//! standstill and then holds the brake, stepping at the control rate with states flagged
//! AWAITING_CONTROLLER, until a controller answers one of them: a restarted MPC resumes control
//! and the episode goes on. The simulated episode time keeps running while the brake is held,
//! so the episode's time limit bounds the wait (status "safe stop" if no controller returned).
//!
//! A restarted plant does not resume an episode it did not run: episode-control messages
//! published before the plant started (the topic's history) are ignored, and the client
//! starts a new episode (`ac3 run --supervise` does).

use std::ops::ControlFlow;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use crate::control::command::CommandParts;
use crate::episode::Setup;
use crate::episode::setup::{Episode, EpisodeEnd};
use crate::eval::metrics::TrackingMetrics;
use crate::eval::trajectory_hash::TrajectoryHash;
use crate::ipc::messages::scenario_name_bytes;
use crate::ipc::{
    self, AgentReport, Command, EpisodeControl, InputFaults, IpcNode, MpcReport, PlantState,
    Publisher, RunStatus, RunSummary, Subscriber,
};

use crate::runtime::bench::latency::{
    MissWindows, StageHistograms, episode_file_name, miss_file_name,
};
use crate::runtime::error::RuntimeError;
use crate::runtime::services::report::EpisodeReports;
use crate::runtime::services::{
    ControlEvent, EpisodeSpec, STOP_POLL, ServiceOptions, drain_control, interruptible,
    scenario_for, wait_matching,
};
use crate::runtime::settings::LoopMode;
use crate::runtime::supervision::signal::{stop_flag, stop_requested};
use crate::runtime::supervision::systemd;

/// The command that brakes to standstill.
pub const SAFE_STOP_PARTS: CommandParts = CommandParts {
    throttle_brake: -1.0,
    steering_rate_radps: 0.0,
    a_mpc: 0.0,
    a_rl: 0.0,
    saturated: false,
};

/// Options of the plant besides the common ones.
#[derive(Debug, Clone, Default)]
pub struct PlantOptions {
    /// Write each episode's raw per-stage latency histograms to
    /// `DIR/`[`episode_file_name`]`(episode_id)` at the episode's end, before its summary is
    /// published (the latency harness, `ac3 bench`, reads them), and the spans of its
    /// deadline-missed realtime steps to `DIR/`[`miss_file_name`]`(episode_id)`.
    pub hdr_out: Option<std::path::PathBuf>,
}

/// Runs the plant service until SIGINT/SIGTERM.
pub fn run_plant(opts: &ServiceOptions) -> Result<(), RuntimeError> {
    run_plant_with(opts, &PlantOptions::default())
}

/// [`run_plant`] with the plant's own options.
pub fn run_plant_with(opts: &ServiceOptions, plant: &PlantOptions) -> Result<(), RuntimeError> {
    let stop = stop_flag()?;
    // Control messages older than this process are history of episodes it did not run.
    let started_ns = ipc::monotonic_ns();
    let setup = opts.load_setup()?;
    crate::runtime::supervision::realtime_os::apply_for_service(
        "ac3-plant",
        &opts.settings.realtime_os.plant,
    );
    let node = opts.open_node("ac3-plant")?;
    let ports = PlantPorts::open(&node, opts)?;
    let watchdog = systemd::watchdog();
    let waiting = format!("waiting for episodes on ac3/{}", opts.instance);
    systemd::service_ready("ac3-plant", &waiting)?;
    let mut prepared: Option<(EpisodeSpec, Episode)> = None;
    let mut summary_seq = 0u64;
    while !stop_requested(stop) {
        watchdog.keep_alive();
        // A client that joins between episodes gets the last summary from the topic's
        // history (iceoryx2 hands it over from the publisher's side) and numbers its episodes
        // after it: one whose ids repeat those of an earlier client would meet that client's
        // last samples as if they were its own.
        ports.summaries.update_connections()?;
        let Some(msg) = interruptible(ports.control.wait_for(STOP_POLL))? else {
            continue;
        };
        let mut events = Vec::new();
        if msg.hop.publish_ns >= started_ns
            && let Some(e) = crate::runtime::services::decode_control(&msg)
        {
            events.push(e);
        }
        crate::runtime::services::drain_control_published_after(&ports.control, started_ns, |e| {
            events.push(e);
            Ok(())
        })?;
        for event in events {
            match event {
                ControlEvent::Reset(spec) => {
                    // A bad Reset (unknown scenario) is refused, and the service stays up for
                    // the next one.
                    prepared = match scenario_for(&setup, &spec)
                        .and_then(|scenario| setup.episode(&scenario).map_err(RuntimeError::from))
                    {
                        Ok(episode) => Some((spec, episode)),
                        Err(e) => {
                            tracing::warn!("ac3-plant: episode {} refused: {e}", spec.episode_id);
                            None
                        }
                    };
                }
                ControlEvent::Start { episode_id } => {
                    let Some((spec, episode)) = prepared.take() else {
                        continue;
                    };
                    if spec.episode_id != episode_id {
                        continue;
                    }
                    systemd::notify_or_warn(
                        "ac3-plant",
                        "STATUS",
                        systemd::notify_status(&format!(
                            "episode {} running: {} {}",
                            spec.episode_id, spec.scenario, spec.controller
                        )),
                    );
                    let mut run = PlantRun::new(&setup, opts, spec, episode);
                    let status = run.run(&ports, stop)?;
                    run.collect_final_reports(&ports)?;
                    if let Some(dir) = &plant.hdr_out {
                        // Off the step path: the episode is over, its summary not yet sent.
                        let path = dir.join(episode_file_name(run.spec.episode_id));
                        run.latency
                            .write_episode_file(&path)
                            .map_err(|e| RuntimeError::io(&path, "write", e))?;
                        let path = dir.join(miss_file_name(run.spec.episode_id));
                        run.miss_windows
                            .write_file(&path)
                            .map_err(|e| RuntimeError::io(&path, "write", e))?;
                    }
                    summary_seq += 1;
                    let mut summary = run.summary(&ports, summary_seq, status);
                    ports.summaries.send(&mut summary)?;
                    systemd::notify_or_warn(
                        "ac3-plant",
                        "STATUS",
                        systemd::notify_status(&waiting),
                    );
                }
                ControlEvent::Stop { .. } => prepared = None,
            }
        }
    }
    systemd::notify_or_warn("ac3-plant", "STOPPING", systemd::notify_stopping());
    Ok(())
}

/// The plant's ports.
struct PlantPorts {
    states: Publisher<PlantState>,
    commands: Subscriber<Command>,
    control: Subscriber<EpisodeControl>,
    summaries: Publisher<RunSummary>,
    mpc_reports: Subscriber<MpcReport>,
    agent_reports: Subscriber<AgentReport>,
}

impl PlantPorts {
    fn open(node: &IpcNode, opts: &ServiceOptions) -> Result<Self, RuntimeError> {
        // The report subscribers exist before the command subscriber, which the launcher
        // waits for: no report of an episode can precede them.
        let mpc_reports = node.subscriber(opts.wait)?;
        let agent_reports = node.subscriber(opts.wait)?;
        Ok(Self {
            states: node.publisher(opts.wait.mode)?,
            commands: node.subscriber(opts.wait)?,
            control: node.subscriber(opts.wait)?,
            summaries: node.publisher(opts.wait.mode)?,
            mpc_reports,
            agent_reports,
        })
    }

    /// Takes every pending report of the MPC and the agent (no allocation, no wait).
    fn drain_reports(&self, reports: &mut EpisodeReports) -> Result<(), RuntimeError> {
        reports.mpc.drain(&self.mpc_reports)?;
        reports.agent.drain(&self.agent_reports)
    }
}

/// How long the plant waits, at the end of an episode, for the final reports of the MPC and
/// the agent (sent when they see the terminal state: well under a millisecond on a healthy
/// host). Only a frozen or dead service makes the plant wait this long.
pub const FINAL_REPORT_WAIT: std::time::Duration = std::time::Duration::from_millis(1000);

/// Why a step loop ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum StepOutcome {
    Continue,
    Done(RunStatus),
}

/// One episode in progress.
struct PlantRun<'a> {
    opts: &'a ServiceOptions,
    spec: EpisodeSpec,
    episode: Episode,
    seq: u64,
    hash: TrajectoryHash,
    metrics: TrackingMetrics,
    latency: StageHistograms,
    /// The span of every deadline-missed realtime step (for `ac3 bench`'s OS probe).
    miss_windows: MissWindows,
    last_parts: CommandParts,
    held_last_step: bool,
    consecutive_misses: u32,
    /// Consecutive steps without any command (realtime; lockstep: the liveness timeout).
    consecutive_held: u32,
    deadline_misses: u64,
    agent_fallbacks: u64,
    mpc_fallbacks: u64,
    safe_stops: u64,
    safe_stop: bool,
    /// The controller is lost: the brake is held until a command answers (see module docs).
    awaiting_controller: bool,
    /// The command subscriber's counts at the start of the episode.
    faults_baseline: InputFaults,
    /// The MPC's and the agent's reports of this episode (their own faults and clamps).
    reports: EpisodeReports,
    /// A Stop of this episode arrived while the plant waited for a command.
    stop_received: bool,
    /// A late command of this episode (an answer to an earlier state) arrived since the last
    /// matching one.
    late_heard: bool,
}

/// What the plant does with a state no command answered.
enum Silence {
    /// Apply these parts (the brake of a lost controller, or the zero-order hold).
    Apply(CommandParts),
    /// A stop was requested: brake to standstill and end the episode.
    Stopped,
    /// The controller is lost: hold the brake until one answers.
    ControllerLost,
}

impl<'a> PlantRun<'a> {
    fn new(setup: &Setup, opts: &'a ServiceOptions, spec: EpisodeSpec, episode: Episode) -> Self {
        let reports = EpisodeReports::new(spec.episode_id);
        Self {
            opts,
            spec,
            episode,
            seq: 0,
            hash: TrajectoryHash::default(),
            metrics: TrackingMetrics::new(setup.control_period_s()),
            latency: StageHistograms::new(),
            miss_windows: MissWindows::new(),
            last_parts: CommandParts::default(),
            held_last_step: false,
            consecutive_misses: 0,
            consecutive_held: 0,
            deadline_misses: 0,
            agent_fallbacks: 0,
            mpc_fallbacks: 0,
            safe_stops: 0,
            safe_stop: false,
            awaiting_controller: false,
            faults_baseline: InputFaults::default(),
            reports,
            stop_received: false,
            late_heard: false,
        }
    }

    fn run(&mut self, ports: &PlantPorts, stop: &AtomicBool) -> Result<RunStatus, RuntimeError> {
        ports.commands.reset_sequence();
        self.faults_baseline =
            InputFaults::of(&ports.commands).plus(InputFaults::of_control(&ports.control));
        match self.opts.mode {
            LoopMode::Lockstep => loop {
                if let StepOutcome::Done(status) = self.step(ports, stop, None)? {
                    return Ok(status);
                }
            },
            LoopMode::Realtime => {
                let ts = self.episode.control_period_s;
                let period = self.opts.settings.tick_period(ts);
                let mut result = Ok(RunStatus::Stopped);
                let no_stop = AtomicBool::new(false);
                // The step itself looks at `stop` (it must finish the episode with a safe
                // stop and a terminal state), so the ticker is given a flag that never stops.
                ipc::run_periodic(period, &no_stop, |_| {
                    let tick = Instant::now();
                    self.latency.record_tick(tick);
                    match self.step(ports, stop, Some(tick)) {
                        Ok(StepOutcome::Continue) => ControlFlow::Continue(()),
                        Ok(StepOutcome::Done(status)) => {
                            result = Ok(status);
                            ControlFlow::Break(())
                        }
                        Err(e) => {
                            result = Err(e);
                            ControlFlow::Break(())
                        }
                    }
                })?;
                result
            }
        }
    }

    /// Publishes state i, obtains Command[i] (or decides without it), applies it.
    fn step(
        &mut self,
        ports: &PlantPorts,
        stop: &AtomicBool,
        tick: Option<Instant>,
    ) -> Result<StepOutcome, RuntimeError> {
        systemd::watchdog().keep_alive();
        // Reports are rare (faults only); taking them as they come keeps a killed service's
        // last one, whatever its successor sends.
        ports.drain_reports(&mut self.reports)?;
        if let Some(status) = self.end_before_step(ports, stop)? {
            return Ok(StepOutcome::Done(status));
        }
        self.publish_state(ports, self.state_flags())?;
        let deadline = self.command_deadline(tick);
        let parts = match self.wait_command(ports, deadline, stop)? {
            Some(c) => self.on_command(&c, tick),
            None => match self.on_silence(tick, stop) {
                Silence::Apply(parts) => parts,
                Silence::Stopped => {
                    self.brake_to_standstill();
                    self.publish_state(
                        ports,
                        PlantState::FLAG_TERMINAL | PlantState::FLAG_SAFE_STOP,
                    )?;
                    return Ok(StepOutcome::Done(RunStatus::Stopped));
                }
                Silence::ControllerLost => {
                    self.controller_lost();
                    return Ok(StepOutcome::Continue);
                }
            },
        };
        if self.consecutive_misses >= self.opts.settings.fallback.consecutive_misses_to_safe_stop {
            self.safe_stop = true;
        }
        if self.safe_stop {
            self.safe_stops += 1;
            // This step brakes even at standstill: every counted miss and safe stop then
            // belongs to a step (a summary with more misses than steps fails validation).
            self.apply(&SAFE_STOP_PARTS);
            self.brake_to_standstill();
            self.publish_state(
                ports,
                PlantState::FLAG_TERMINAL | PlantState::FLAG_SAFE_STOP,
            )?;
            return Ok(StepOutcome::Done(RunStatus::SafeStop));
        }
        self.apply(&parts);
        Ok(StepOutcome::Continue)
    }

    /// Ends the episode before stepping when a Stop arrived or the episode is over: publishes
    /// the terminal state and returns how the run ended.
    fn end_before_step(
        &mut self,
        ports: &PlantPorts,
        stop: &AtomicBool,
    ) -> Result<Option<RunStatus>, RuntimeError> {
        let mut stopped = stop_requested(stop);
        drain_control(&ports.control, |e| {
            if matches!(e, ControlEvent::Stop { episode_id } if episode_id == self.spec.episode_id)
            {
                stopped = true;
            }
            Ok(())
        })?;
        if stopped {
            self.brake_to_standstill();
            self.publish_state(
                ports,
                PlantState::FLAG_TERMINAL | PlantState::FLAG_SAFE_STOP,
            )?;
            return Ok(Some(RunStatus::Stopped));
        }
        let Some(end) = self.episode.end() else {
            return Ok(None);
        };
        if self.awaiting_controller {
            // The time limit came while the brake was held: no controller returned.
            self.publish_state(
                ports,
                PlantState::FLAG_TERMINAL
                    | PlantState::FLAG_SAFE_STOP
                    | PlantState::FLAG_AWAITING_CONTROLLER,
            )?;
            return Ok(Some(RunStatus::SafeStop));
        }
        let flags = match end {
            EpisodeEnd::Finished => PlantState::FLAG_TERMINAL,
            EpisodeEnd::TimedOut => PlantState::FLAG_TERMINAL | PlantState::FLAG_TRUNCATED,
        };
        self.publish_state(ports, flags)?;
        Ok(Some(RunStatus::Completed))
    }

    /// The flags of the state about to be published.
    fn state_flags(&self) -> u32 {
        let mut flags = 0;
        if self.seq == 0 {
            flags |= PlantState::FLAG_RESET;
        }
        if self.held_last_step {
            flags |= PlantState::FLAG_COMMAND_HELD;
        }
        if self.awaiting_controller {
            flags |= PlantState::FLAG_AWAITING_CONTROLLER;
        }
        flags
    }

    /// Until when the plant waits for this state's command.
    fn command_deadline(&self, tick: Option<Instant>) -> Instant {
        match tick {
            Some(t) => t + self.opts.settings.budgets.e2e(),
            // Holding the brake for a lost controller: one control period per state.
            None if self.awaiting_controller => {
                Instant::now()
                    + self
                        .opts
                        .settings
                        .tick_period(self.episode.control_period_s)
            }
            None => Instant::now() + self.opts.settings.fallback.lockstep_timeout(),
        }
    }

    /// A command of this state arrived: count its latency and fallbacks, return its parts.
    fn on_command(&mut self, c: &Command, tick: Option<Instant>) -> CommandParts {
        self.latency.record_command(c);
        self.held_last_step = false;
        self.consecutive_held = 0;
        self.late_heard = false;
        if self.awaiting_controller {
            // A controller answered: the hold is released and it has control again.
            self.awaiting_controller = false;
            self.consecutive_misses = 0;
        }
        let late = tick.is_some()
            && c.stage_latency_ns(ipc::Stage::EndToEnd) > self.opts.settings.budgets.e2e_us * 1000;
        let agent_fallback = c.flags & Command::FLAG_AGENT_FALLBACK != 0;
        let agent_absent = c.flags & Command::FLAG_AGENT_ABSENT != 0;
        let mpc_fallback = c.flags & Command::FLAG_MPC_FALLBACK != 0;
        self.agent_fallbacks += u64::from(agent_fallback);
        self.mpc_fallbacks += u64::from(mpc_fallback);
        if late {
            self.count_miss(tick);
        }
        // MPC-only steps for an absent agent are the MPC's decision, not misses (the MPC itself
        // counts them as misses for AC, which has no MPC, and then sends SAFE_STOP).
        if late || mpc_fallback || (agent_fallback && !agent_absent) {
            self.consecutive_misses += 1;
        } else {
            self.consecutive_misses = 0;
        }
        if c.flags & Command::FLAG_SAFE_STOP != 0 {
            self.safe_stop = true;
        }
        crate::runtime::wire::command_parts(c)
    }

    /// No command of this state by the deadline: what the plant does instead.
    fn on_silence(&mut self, tick: Option<Instant>, stop: &AtomicBool) -> Silence {
        if stop_requested(stop) || self.stop_received {
            return Silence::Stopped;
        }
        if self.awaiting_controller {
            // Still no controller: the brake stays on.
            self.count_miss(tick);
            self.held_last_step = true;
            return Silence::Apply(SAFE_STOP_PARTS);
        }
        // A controller that answers late is there: its misses lead to a safe stop (below), not
        // to the brake hold of a lost controller.
        if std::mem::take(&mut self.late_heard) {
            self.consecutive_held = 0;
        }
        self.consecutive_held += 1;
        self.held_last_step = true;
        // lockstep: the MPC is silent past the liveness timeout; realtime: N ticks in a row
        // without any command. Either way the controller is lost (counted as a safe stop, not
        // as a deadline miss: this state is not stepped).
        if tick.is_none()
            || self.consecutive_held >= self.opts.settings.fallback.consecutive_misses_to_safe_stop
        {
            return Silence::ControllerLost;
        }
        // Zero-order hold: the previous command stays on the actuators.
        self.count_miss(tick);
        self.consecutive_misses += 1;
        Silence::Apply(self.last_parts)
    }

    /// Counts a deadline miss and, in realtime, keeps its span (tick → now, CLOCK_MONOTONIC).
    fn count_miss(&mut self, tick: Option<Instant>) {
        self.deadline_misses += 1;
        if let Some(t) = tick {
            let now = ipc::monotonic_ns();
            let start = now.saturating_sub(t.elapsed().as_nanos() as u64);
            self.miss_windows.push(start, now);
        }
    }

    /// The controller went silent: brake to standstill, then hold the brake until a command
    /// answers (released in `step`). Counted as a safe stop.
    fn controller_lost(&mut self) {
        self.safe_stops += 1;
        self.awaiting_controller = true;
        // The misses that led here are accounted for by this safe stop; while the brake is
        // held they do not count (it is released only by a command).
        self.consecutive_misses = 0;
        self.consecutive_held = 0;
        self.brake_to_standstill();
    }

    /// One control period with `parts`, hashed and measured like the in-process loop.
    fn apply(&mut self, parts: &CommandParts) {
        let state = *self.episode.step(parts);
        self.hash.push_step(&state, parts);
        self.metrics.push(
            state.speed_mps,
            self.episode.profile.speed_at(state.distance_m),
            state.accel_mps2,
        );
        self.last_parts = *parts;
        self.seq += 1;
    }

    /// Full brake, steering held, until standstill or the step bound (simulated: the plant
    /// does not wait for commands while braking).
    fn brake_to_standstill(&mut self) {
        let f = self.opts.settings.fallback;
        for _ in 0..f.max_safe_stop_steps {
            if self.episode.state().speed_mps.abs() <= f.standstill_speed_mps {
                break;
            }
            self.apply(&SAFE_STOP_PARTS);
        }
    }

    fn wait_command(
        &mut self,
        ports: &PlantPorts,
        deadline: Instant,
        stop: &AtomicBool,
    ) -> Result<Option<Command>, RuntimeError> {
        let (episode_id, seq) = (self.spec.episode_id, self.seq);
        loop {
            // A Stop of this episode ends the wait at once: the MPC and the agent may have
            // dropped the episode before answering this state, and would never answer it.
            let mut stop_seen = false;
            drain_control(&ports.control, |e| {
                if matches!(e, ControlEvent::Stop { episode_id: id } if id == episode_id) {
                    stop_seen = true;
                }
                Ok(())
            })?;
            if stop_seen {
                self.stop_received = true;
                return Ok(None);
            }
            // A late answer to an earlier state (realtime) or another episode is stale: dropped,
            // but a late answer shows the controller is alive (misses, not a lost controller).
            // What has already arrived is looked at even when the deadline has passed.
            let mut late = false;
            let mut accept = |c: &Command| {
                late |= c.episode_id == episode_id && c.seq < seq;
                c.episode_id == episode_id && c.seq == seq
            };
            let mut received = None;
            while let Some(c) = ports.commands.try_receive()? {
                if accept(&c) {
                    received = Some(c);
                    break;
                }
            }
            if received.is_none() && Instant::now() < deadline {
                let slice = (Instant::now() + STOP_POLL).min(deadline);
                received = wait_matching(&ports.commands, slice, stop, &mut accept)?;
            }
            self.late_heard |= late;
            if let Some(c) = received {
                return Ok(Some(c));
            }
            if Instant::now() >= deadline || stop_requested(stop) {
                return Ok(None);
            }
        }
    }

    fn publish_state(&mut self, ports: &PlantPorts, flags: u32) -> Result<(), RuntimeError> {
        let mut msg = crate::runtime::wire::state_message(
            &self.episode,
            self.seq,
            self.spec.episode_id,
            flags,
        );
        ports.states.send(&mut msg)?;
        Ok(())
    }

    /// After the terminal state: waits (at most [`FINAL_REPORT_WAIT`]) until every service
    /// that is there has sent its final report of the episode.
    fn collect_final_reports(&mut self, ports: &PlantPorts) -> Result<(), RuntimeError> {
        let deadline = Instant::now() + FINAL_REPORT_WAIT;
        loop {
            ports.drain_reports(&mut self.reports)?;
            let mpc_due = ports.mpc_reports.publisher_count() > 0 && !self.reports.mpc.is_final();
            let agent_due =
                ports.agent_reports.publisher_count() > 0 && !self.reports.agent.is_final();
            let now = Instant::now();
            if !(mpc_due || agent_due) || now >= deadline {
                return Ok(());
            }
            let slice = (now + std::time::Duration::from_millis(5)).min(deadline);
            if mpc_due {
                if let Some(r) = interruptible(ports.mpc_reports.wait_until(slice))? {
                    self.reports.mpc.take(&r);
                }
            } else if let Some(r) = interruptible(ports.agent_reports.wait_until(slice))? {
                self.reports.agent.take(&r);
            }
        }
    }

    fn summary(&self, ports: &PlantPorts, seq: u64, status: RunStatus) -> RunSummary {
        // The plant's own faults; the MPC's and the agent's come from their reports.
        let faults = InputFaults::of(&ports.commands)
            .plus(InputFaults::of_control(&ports.control))
            .since(self.faults_baseline);
        let mut summary = RunSummary {
            seq,
            episode_id: self.spec.episode_id,
            sim_time_s: self.episode.state().time_s,
            steps: self.metrics.steps(),
            rms_speed_error_mps: self.metrics.rms_mps(),
            mean_abs_jerk_mps3: self.metrics.jerk_mps3(),
            agent_fallbacks: self.agent_fallbacks,
            mpc_fallbacks: self.mpc_fallbacks,
            safe_stops: self.safe_stops,
            deadline_misses: self.deadline_misses,
            rejected_messages: faults.rejected,
            sequence_errors: faults.sequence_errors,
            trajectory_hash: self.hash.value(),
            controller: self.spec.controller.to_wire(),
            status: status.to_wire(),
            scenario: scenario_name_bytes(&self.spec.scenario).unwrap_or_default(),
            ..Default::default()
        };
        self.reports.fill_summary(&mut summary);
        self.latency.fill_summary(&mut summary);
        summary
    }
}
