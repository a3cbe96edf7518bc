//! The latency run of the same control step in this process, without IPC.

use super::services::empty_report;
use super::*;

/// The in-process loop's control step ([`ControlStep`]) with the agent stage in front of it and
/// stamps between the parts: agent, decide (MPC and composition), then the agent's record, the
/// plant's control period and the preparation of the next step (not timed, as in the services,
/// where preparation runs while the MPC waits for the next state). Everything is sized at
/// construction; [`TimedStep::step`] does not allocate.
pub struct TimedStep {
    agent: Option<AgentStage>,
    control: ControlStep,
}

/// What one in-process step produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepTimes {
    pub parts: CommandParts,
    pub mpc_fallback: bool,
    /// State available → agent done, ns (0 without an agent).
    pub agent_ns: u64,
    /// Agent done → command ready, ns (0 without an MPC).
    pub mpc_ns: u64,
    /// State available → command ready, ns.
    pub e2e_ns: u64,
}

impl TimedStep {
    /// The step of `kind`, timed as `timing` (lockstep lifts the MPC's wall-clock budget,
    /// realtime keeps the configured one and holds the last plan over the MPC budget, as the
    /// services do).
    pub fn new(
        setup: &Setup,
        kind: ControllerKind,
        checkpoint: Option<&Path>,
        timing: Timing,
    ) -> Result<Self, RuntimeError> {
        let agent = match (kind.uses_agent(), checkpoint) {
            (false, _) => None,
            (true, Some(path)) => {
                let c = Checkpoint::load(path)
                    .map_err(|e| RuntimeError::Usage(format!("checkpoint: {e}")))?;
                Some(
                    crate::runtime::services::agent_loop::agent_stage_from_checkpoint(
                        setup, kind, &c, path,
                    )?,
                )
            }
            (true, None) => {
                return Err(RuntimeError::Usage(format!(
                    "controller {kind} needs a policy checkpoint"
                )));
            }
        };
        let control = ControlStep::with_timing(kind, &setup.controllers, &setup.mpc, timing)?;
        Ok(Self { agent, control })
    }

    /// Start of an episode.
    pub fn reset(&mut self) {
        if let Some(a) = &mut self.agent {
            a.reset();
        }
        self.control.reset();
    }

    /// Step i: measurement → agent → decide (timed), then the rest of the step (not timed).
    pub fn step(&mut self, episode: &mut Episode) -> StepTimes {
        let t0 = ipc::monotonic_ns();
        let m = episode.measurement();
        let out = match &mut self.agent {
            Some(a) => a.act(&m, self.control.predicted_a_mpc()),
            None => AgentOutput::default(),
        };
        let t1 = ipc::monotonic_ns();
        let decision = self.control.decide(episode, out);
        let t2 = ipc::monotonic_ns();
        let observer = self.agent.as_mut().map(AgentStage::observer_mut);
        self.control.apply(episode, &m, &decision, observer);
        StepTimes {
            parts: decision.parts,
            mpc_fallback: decision.mpc_fallback(),
            agent_ns: if self.agent.is_some() { t1 - t0 } else { 0 },
            mpc_ns: if decision.mpc.is_some() { t2 - t1 } else { 0 },
            e2e_ns: t2 - t0,
        }
    }
}

/// One in-process episode in lockstep without timing output: (trajectory hash, steps). The
/// services' lockstep hash and `closed_loop::run_episode`'s must equal it.
pub fn in_process_hash(
    setup: &Setup,
    kind: ControllerKind,
    scenario: &Scenario,
    checkpoint: Option<&Path>,
) -> Result<(u64, u64), RuntimeError> {
    let mut step = TimedStep::new(setup, kind, checkpoint, Timing::Lockstep)?;
    let mut episode = setup.episode(scenario)?;
    step.reset();
    let mut hash = TrajectoryHash::default();
    let mut steps = 0;
    while episode.end().is_none() {
        let t = step.step(&mut episode);
        hash.push_step(episode.state(), &t.parts);
        steps += 1;
    }
    Ok((hash.value(), steps))
}

/// Runs the control step in this process, episode after episode until `spec.steps` are
/// recorded; realtime paces each step on the same ticker as the plant.
pub fn run_in_process(spec: &BenchSpec, prepared: &Prepared) -> Result<BenchReport, RuntimeError> {
    let setup = &prepared.setup;
    let timing = match spec.mode {
        LoopMode::Lockstep => Timing::Lockstep,
        LoopMode::Realtime => Timing::Realtime {
            mpc_budget: prepared.settings.budgets.mpc(),
        },
    };
    let mut step = TimedStep::new(
        setup,
        spec.controller,
        prepared.checkpoint.as_deref(),
        timing,
    )?;
    let stop = stop_flag()?;
    let mut report = empty_report(spec, prepared, Target::InProcess, None);
    let progress = Progress::new(spec.progress, spec.steps, "in-process");
    let e2e_budget_ns = prepared.settings.budgets.e2e_us * 1000;
    let load_start = load_average_1m();
    let started = Instant::now();
    let mut synthetic = 0;
    let mut probe = ProbeRun::start(prepared.os_probe.as_ref())?;
    let mut windows = MissWindows::new();
    while report.steps < spec.steps {
        let mut episode = setup.episode(&prepared.scenario)?;
        step.reset();
        let mut h = StageHistograms::new();
        let mut steps = 0u64;
        let mut misses = 0u64;
        let mut mpc_fallbacks = 0u64;
        windows.clear();
        let start = SystemTime::now();
        let t0 = Instant::now();
        if let Some(p) = &mut probe {
            p.begin_episode();
        }
        let mut one = |h: &mut StageHistograms| {
            let t = step.step(&mut episode);
            if t.agent_ns > 0 {
                h.record(Stage::AgentCompute, t.agent_ns);
            }
            if t.mpc_ns > 0 {
                h.record(Stage::MpcSolve, t.mpc_ns);
            }
            h.record(Stage::EndToEnd, t.e2e_ns);
            steps += 1;
            mpc_fallbacks += u64::from(t.mpc_fallback);
            if t.e2e_ns > e2e_budget_ns {
                misses += 1;
                let now = ipc::monotonic_ns();
                windows.push(now.saturating_sub(t.e2e_ns), now);
            }
            if steps % 64 == 0 {
                progress.set(report.steps + steps);
            }
            episode.end().is_none() && !stop_requested(stop)
        };
        match prepared.period {
            None => while one(&mut h) {},
            Some(period) => {
                let never = AtomicBool::new(false);
                ipc::run_periodic(period, &never, |_| {
                    h.record_tick(Instant::now());
                    if one(&mut h) {
                        std::ops::ControlFlow::Continue(())
                    } else {
                        std::ops::ControlFlow::Break(())
                    }
                })?;
                // Realtime deadlines only; lockstep enforces no budget.
                report.deadline_misses += misses;
            }
        }
        if stop_requested(stop) {
            progress.finish();
            return Err(RuntimeError::Interrupted {
                during: format!("after {} steps", report.steps + steps),
            });
        }
        let os_wakeup = probe.as_mut().map(|p| p.end_episode(&windows));
        synthetic += correct_e2e(&mut h, prepared.period);
        report.histograms.add(&h);
        report.intervals.push(Interval {
            start,
            duration: t0.elapsed(),
            histograms: h,
            os_wakeup,
        });
        report.steps += steps;
        report.episodes += 1;
        report.fallbacks.mpc += mpc_fallbacks;
        progress.set(report.steps);
    }
    progress.finish();
    report.close(started, load_start, probe, prepared.period, synthetic);
    Ok(report)
}
