//! The in-process lockstep loop: one controller driving one episode, step by step, in the order
//! of Algorithm 1. Used by `ac3 eval`, the latency harness's in-process mode and, through
//! [`ControlStep`], by the training env.
//!
//! [`ControlStep`] puts the plant behind [`ControllerStep`]: decide → record → plant step →
//! reward → prepare. Evaluation ([`run_episode`]) and training
//! ([`crate::episode::env::ControllerEnv`]) differ only in where the agent's raw action comes
//! from (the frozen policy's mean, or PPO's sampler), and both turn it into a_rl and λ with
//! [`AgentOutput::from_raw`].

use crate::control::agent_stage::{AgentOutput, AgentStage, LayoutMismatch};
use crate::control::command::{self, CommandParts};
use crate::control::kind::ControllerKind;
use crate::control::observation::{Measurement, Observer};
use crate::control::settings::ControllerSettings;
use crate::control::step::{ControllerStep, Decision, Timing};
use crate::episode::setup::{Episode, EpisodeEnd, Setup, SetupError};
use crate::eval::metrics::TrackingMetrics;
use crate::eval::scenario::Scenario;
use crate::eval::trajectory_hash::TrajectoryHash;
use crate::mpc::{MpcError, MpcSettings};
use crate::rl::inference::Policy;

/// What one control step produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutcome {
    /// The command applied and its parts.
    pub parts: CommandParts,
    /// The step's reward (r1, r2 or r3; 0 for the MPC), scored on the state after the step.
    pub reward: f64,
    /// Whether the MPC returned its shifted previous plan instead of a fresh solution.
    pub mpc_fallback: bool,
    /// MPC+DOB: the observer's d̂ the OCP used (`None` for the other controllers).
    pub disturbance: Option<f64>,
}

/// The controller of an in-process loop with the reference buffer it reads the episode's
/// reference into, sized once.
#[derive(Debug)]
pub struct ControlStep {
    controller: ControllerStep,
    reference: Vec<f64>,
}

impl ControlStep {
    /// Controller `kind` for lockstep runs (evaluation, training): [`Timing::Lockstep`].
    pub fn new(
        kind: ControllerKind,
        controllers: &ControllerSettings,
        mpc: &MpcSettings,
    ) -> Result<Self, MpcError> {
        Self::with_timing(kind, controllers, mpc, Timing::Lockstep)
    }

    /// Controller `kind` timed as `timing` (the latency harness's realtime in-process runs).
    pub fn with_timing(
        kind: ControllerKind,
        controllers: &ControllerSettings,
        mpc: &MpcSettings,
        timing: Timing,
    ) -> Result<Self, MpcError> {
        Ok(Self {
            controller: ControllerStep::new(kind, controllers, mpc, timing)?,
            reference: vec![0.0; mpc.horizon + 1],
        })
    }

    /// The controller.
    pub fn kind(&self) -> ControllerKind {
        self.controller.kind()
    }

    /// The controller settings the step uses.
    pub fn settings(&self) -> &ControllerSettings {
        self.controller.settings()
    }

    /// Start of an episode: no previous plan.
    pub fn reset(&mut self) {
        self.controller.reset();
    }

    /// The last plan's predicted MPC commands û_mpc (what the agent observes at this step).
    pub fn predicted_a_mpc(&self) -> &[f64] {
        self.controller.predicted_a_mpc()
    }

    /// Step i of Algorithm 1 after the agent has acted on `m` (the measurement of state i):
    /// [`ControlStep::decide`], then [`ControlStep::apply`]. No allocation, no I/O.
    pub fn step(
        &mut self,
        episode: &mut Episode,
        m: &Measurement,
        agent: AgentOutput,
        observer: Option<&mut Observer>,
    ) -> StepOutcome {
        let decision = self.decide(episode, agent);
        self.apply(episode, m, &decision, observer)
    }

    /// The controller's decision on the episode's current state and reference.
    pub fn decide(&mut self, episode: &Episode, agent: AgentOutput) -> Decision {
        if self.controller.has_mpc() {
            episode.reference_horizon(&mut self.reference);
        }
        self.controller
            .decide(&episode.measured_state(), &self.reference, agent)
    }

    /// The rest of step i once decided: `observer` records the step, the plant advances one
    /// control period, the reward is scored on state i + 1, and the controller prepares step
    /// i + 1 (as the MPC service does while it waits for the next state).
    pub fn apply(
        &mut self,
        episode: &mut Episode,
        m: &Measurement,
        decision: &Decision,
        observer: Option<&mut Observer>,
    ) -> StepOutcome {
        let parts = decision.parts;
        let kind = self.controller.kind();
        let reward = match observer {
            Some(observer) => {
                observer.record(m, parts.a_mpc, parts.a_rl);
                episode.step(&parts);
                let next = episode.measurement();
                command::reward(kind, self.controller.settings(), &next, &parts, observer)
            }
            None => {
                episode.step(&parts);
                0.0
            }
        };
        self.controller.prepare();
        StepOutcome {
            parts,
            reward,
            mpc_fallback: decision.mpc_fallback(),
            disturbance: decision.disturbance,
        }
    }
}

/// One row of an episode's trace (state i + 1 and the command of step i).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TraceRow {
    /// Simulated time after the step [s].
    pub time_s: f64,
    /// Distance travelled [m].
    pub distance_m: f64,
    /// True speed [m/s].
    pub speed_mps: f64,
    /// Reference speed at that distance [m/s].
    pub ref_speed_mps: f64,
    /// Mean longitudinal acceleration over the step [m/s²].
    pub accel_mps2: f64,
    /// Command applied, u = a_mpc + a_rl saturated [-].
    pub u: f64,
    /// The MPC's part [-].
    pub a_mpc: f64,
    /// The agent's part (the whole command for AC; 0 for MPC+DOB, whose plant gets a_mpc
    /// only) [-].
    pub a_rl: f64,
    /// MPC+DOB: the observer's d̂ the OCP used at this step [-] (`None` for the others).
    pub d_hat: Option<f64>,
}

/// The result of [`run_episode`].
#[derive(Debug, Clone)]
pub struct EpisodeResult {
    /// δV_rms and average jerk, on the true speed against the reference at the vehicle's
    /// distance.
    pub metrics: TrackingMetrics,
    /// Hash of every step's state and command.
    pub hash: TrajectoryHash,
    /// Control steps run.
    pub steps: u64,
    /// How the episode ended.
    pub end: EpisodeEnd,
    /// MPC solves that fell back to the shifted previous plan.
    pub mpc_fallbacks: u64,
    /// Sum of the step rewards (0 for the MPC).
    pub total_reward: f64,
    /// One row per step.
    pub trace: Vec<TraceRow>,
}

/// Why an episode could not run.
#[derive(Debug, thiserror::Error)]
pub enum ClosedLoopError {
    #[error(transparent)]
    Setup(#[from] SetupError),
    #[error("mpc: {0}")]
    Mpc(#[from] MpcError),
    #[error("{0}")]
    Layout(#[from] LayoutMismatch),
    #[error("controller {0} needs a policy")]
    MissingPolicy(ControllerKind),
}

/// What to drive: a scenario of the setup, or a prepared episode (custom terrain or profile).
pub enum EpisodeSource<'a> {
    Scenario(&'a Scenario),
    Episode(Box<Episode>),
}

impl<'a> From<&'a Scenario> for EpisodeSource<'a> {
    fn from(s: &'a Scenario) -> Self {
        Self::Scenario(s)
    }
}

impl From<Episode> for EpisodeSource<'_> {
    fn from(e: Episode) -> Self {
        Self::Episode(Box::new(e))
    }
}

/// Runs controller `kind` over one episode in lockstep, deterministically: the same setup,
/// episode and policy give a bit-identical [`TrajectoryHash`]. `policy` is required for the
/// learnt controllers and ignored for the MPC and MPC+DOB.
pub fn run_episode<'a>(
    setup: &Setup,
    kind: ControllerKind,
    source: impl Into<EpisodeSource<'a>>,
    policy: Option<Policy>,
) -> Result<EpisodeResult, ClosedLoopError> {
    let mut episode = match source.into() {
        EpisodeSource::Scenario(s) => setup.episode(s)?,
        EpisodeSource::Episode(e) => *e,
    };
    let mut agent = if kind.uses_agent() {
        let policy = policy.ok_or(ClosedLoopError::MissingPolicy(kind))?;
        Some(AgentStage::new(
            kind,
            &setup.controllers,
            setup.mpc.accel_gain,
            policy,
        )?)
    } else {
        None
    };
    let mut control = ControlStep::new(kind, &setup.controllers, &setup.mpc)?;
    control.reset();
    if let Some(a) = &mut agent {
        a.reset();
    }
    let ts = setup.control_period_s();
    let max_steps = (episode.max_duration_s / ts).ceil() as usize + 1;
    let mut trace = Vec::with_capacity(max_steps);
    let mut metrics = TrackingMetrics::new(ts);
    let mut hash = TrajectoryHash::default();
    let (mut steps, mut fallbacks, mut total_reward) = (0u64, 0u64, 0.0);
    let end = loop {
        if let Some(end) = episode.end() {
            break end;
        }
        let m = episode.measurement();
        let outcome = match &mut agent {
            Some(a) => {
                let out = a.act(&m, control.predicted_a_mpc());
                control.step(&mut episode, &m, out, Some(a.observer_mut()))
            }
            None => control.step(&mut episode, &m, AgentOutput::default(), None),
        };
        let s = episode.state();
        let v_ref = episode.profile.speed_at(s.distance_m);
        metrics.push(s.speed_mps, v_ref, s.accel_mps2);
        hash.push_step(s, &outcome.parts);
        steps += 1;
        fallbacks += u64::from(outcome.mpc_fallback);
        total_reward += outcome.reward;
        trace.push(TraceRow {
            time_s: s.time_s,
            distance_m: s.distance_m,
            speed_mps: s.speed_mps,
            ref_speed_mps: v_ref,
            accel_mps2: s.accel_mps2,
            u: outcome.parts.throttle_brake,
            a_mpc: outcome.parts.a_mpc,
            a_rl: outcome.parts.a_rl,
            d_hat: outcome.disturbance,
        });
    };
    Ok(EpisodeResult {
        metrics,
        hash,
        steps,
        end,
        mpc_fallbacks: fallbacks,
        total_reward,
        trace,
    })
}
