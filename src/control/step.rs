//! The controller's side of one control step of Algorithm 1, free of any transport and of the
//! plant: [`ControllerStep::prepare`] (what does not need the new state), then
//! [`ControllerStep::decide`] (the measured state and the agent's input → the command).
//!
//! This is the one implementation of the step. The in-process loop (`ac3 eval`, the training
//! env: `episode::closed_loop::ControlStep`) runs decide → plant step → reward → prepare; the
//! `ac3-mpc` service runs decide on each state and action it receives, publishes the plan and
//! the command, and prepares the next step while it waits for the next state. The agent's side
//! (observation → policy → action, and recording its histories) is [`crate::control::AgentStage`].
//!
//! MPC+DOB runs here too: its disturbance observer is part of the step (the `ac3-mpc` service
//! runs it, the agent idles). Each [`ControllerStep::decide`] first updates the observer with the
//! measured speed and the command u the previous decision sent (saturated, as the plant applied
//! it over the period that just ended; ignored at the first step of an episode, when no command
//! has acted yet), then hands d̂ to the augmented OCP as its a_rl state, with λ = 0.
//!
//! Why `prepare` takes no reference: the reference over the horizon depends on the distance the
//! vehicle has travelled, which arrives with the state. The RTI linearisation around the shifted
//! plan does not depend on it (the reference only enters the QP's linear term), so preparing
//! without it takes the linearisation off the critical path and leaves the result bit for bit
//! the same.

use std::time::{Duration, Instant};

use crate::config::Check;
use crate::control::agent_stage::AgentOutput;
use crate::control::command::{self, CommandParts};
use crate::control::disturbance_observer::{DisturbanceObserver, DisturbanceObserverError};
use crate::control::kind::ControllerKind;
use crate::control::mpc_stage::{MeasuredState, MpcStage};
use crate::control::settings::ControllerSettings;
use crate::mpc::{MpcError, MpcSettings, Solution, SolveStatus};
use crate::vehicle::Input;

/// The MPC's wall-clock budget per solve in lockstep runs [s]: the largest `mpc.toml` accepts,
/// three orders of magnitude above a solve (~1 ms), so only the iteration caps end a solve.
pub const LOCKSTEP_TIME_BUDGET_S: f64 = 10.0;

/// How the step is timed, which decides what a slow solve does.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Timing {
    /// Simulated time only (evaluation, training, lockstep services). Runs must be
    /// bit-identical whatever the machine's load, so the solver's wall-clock budget
    /// (`solver.time_budget_s`) is lifted to [`LOCKSTEP_TIME_BUDGET_S`]: a solve that would have
    /// run out of time on a busy machine would otherwise fall back in one run and not in
    /// another. The iteration caps still bound every solve.
    Lockstep,
    /// Wall-clock control: the solver keeps its own budget, and a solve that takes longer than
    /// `mpc_budget` is not used: the last plan is held, shifted by one more step.
    Realtime {
        /// The MPC stage's budget per step (`services.toml` `[budgets]`).
        mpc_budget: Duration,
    },
}

/// Where the MPC part of a decision came from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PlanSource {
    /// This step's solve, with its status (a failed solve is the solver's shifted previous
    /// plan: [`SolveStatus::is_fallback`]).
    Solved(SolveStatus),
    /// The solve ran over the realtime budget: the last plan acted on, shifted once more.
    HeldOverBudget,
}

/// The MPC's part of a [`Decision`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MpcOutcome {
    /// Fresh solution, solver fallback, or a held plan.
    pub source: PlanSource,
    /// Interior-point (QP) iterations of this step's solve.
    pub qp_iterations: u32,
    /// Wall-clock time of this step's solve [ns].
    pub solve_time_ns: u64,
}

impl MpcOutcome {
    /// Whether the command comes from a previous plan instead of this step's solution.
    pub fn is_fallback(&self) -> bool {
        match self.source {
            PlanSource::Solved(status) => status.is_fallback(),
            PlanSource::HeldOverBudget => true,
        }
    }
}

/// What one step decided.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decision {
    /// The command and its parts (for MPC+DOB: a_rl = 0, d̂ is in [`Decision::disturbance`]).
    pub parts: CommandParts,
    /// MPC+DOB: the observer's d̂ [unit command] this step's OCP used as its a_rl state;
    /// `None` for the other controllers.
    pub disturbance: Option<f64>,
    /// The MPC's part (`None` for AC, which has no MPC).
    pub mpc: Option<MpcOutcome>,
    /// Whether the agent's input was outside the controller's bounds and was clamped.
    pub agent_clamped: bool,
}

impl Decision {
    /// Whether the MPC fell back to a previous plan.
    pub fn mpc_fallback(&self) -> bool {
        self.mpc.is_some_and(|m| m.is_fallback())
    }
}

/// The controller of one loop: the MPC (if any), the plan it acts on and the predicted MPC
/// commands û_mpc the agent observes at the next step, all sized once. No allocation, no I/O
/// and bounded work in [`ControllerStep::prepare`] and [`ControllerStep::decide`].
#[derive(Debug)]
pub struct ControllerStep {
    kind: ControllerKind,
    settings: ControllerSettings,
    timing: Timing,
    mpc: Option<MpcStage>,
    /// û_mpc of the last plan acted on (zeros before the first solve).
    predicted: Vec<f64>,
    /// The inputs of the last plan acted on (fresh or the solver's fallback) and how many
    /// steps it has been held over budget since.
    plan: Vec<Input>,
    held: usize,
    /// Agent inputs clamped to the controller's bounds since construction.
    clamped: u64,
    /// MPC+DOB's disturbance observer (`None` for the other controllers).
    observer: Option<DisturbanceObserver>,
    /// The command u of the last decision (saturated, as sent to the plant): what acted over
    /// the period that ends with the next measurement. 0 after a reset (unused then: the first
    /// observer update of an episode only takes the speed).
    last_command: f64,
}

impl ControllerStep {
    /// The controller `kind` with its settings, timed as `timing`.
    pub fn new(
        kind: ControllerKind,
        controllers: &ControllerSettings,
        mpc: &MpcSettings,
        timing: Timing,
    ) -> Result<Self, MpcError> {
        let mut mpc_settings = mpc.clone();
        if timing == Timing::Lockstep {
            mpc_settings.solver.time_budget_s = LOCKSTEP_TIME_BUDGET_S;
        }
        // The MPC first: it validates `accel_gain` and `ts_s`, which the observer then shares.
        let stage = MpcStage::new(kind, &mpc_settings)?;
        let observer = if kind.uses_disturbance_observer() {
            Some(
                DisturbanceObserver::new(&controllers.mpc_dob, mpc.accel_gain, mpc.ts_s)
                    .map_err(observer_error)?,
            )
        } else {
            None
        };
        Ok(Self {
            kind,
            settings: controllers.clone(),
            timing,
            mpc: stage,
            predicted: vec![0.0; mpc.horizon],
            plan: vec![[0.0; 2]; mpc.horizon],
            held: 0,
            clamped: 0,
            observer,
            last_command: 0.0,
        })
    }

    /// The controller.
    pub fn kind(&self) -> ControllerKind {
        self.kind
    }

    /// The controller settings the step uses.
    pub fn settings(&self) -> &ControllerSettings {
        &self.settings
    }

    /// Whether an MPC computes (part of) the command.
    pub fn has_mpc(&self) -> bool {
        self.mpc.is_some()
    }

    /// Start of an episode: no previous plan.
    pub fn reset(&mut self) {
        if let Some(m) = &mut self.mpc {
            m.reset();
        }
        self.predicted.fill(0.0);
        self.plan.fill([0.0; 2]);
        self.held = 0;
        if let Some(o) = &mut self.observer {
            o.reset();
        }
        self.last_command = 0.0;
    }

    /// Everything of the next step that does not need its state: the RTI linearisation around
    /// the shifted plan. Run it while waiting for the state; skipping it only moves the same
    /// work into [`ControllerStep::decide`].
    pub fn prepare(&mut self) {
        if let Some(m) = &mut self.mpc {
            m.prepare();
        }
    }

    /// Step i: the measured state, the reference over the horizon (N + 1 speeds [m/s]; ignored
    /// without an MPC) and the agent's input (a_rl and λ; ignored by the MPC) → the command.
    ///
    /// The agent's input is first clamped to this controller's own bounds (action bound, λ
    /// bound; NaN becomes 0), whatever its source, and the clamping is counted. The cooperative
    /// OCP gets a_rl and λ as its augmented state; the vanilla OCP gets 0; MPC+DOB's augmented
    /// OCP gets the observer's d̂ (updated here from the measured speed and the last command
    /// sent) and λ = 0. u = a_mpc + a_rl is saturated to the actuation bounds (MPC+DOB: u =
    /// a_mpc).
    pub fn decide(
        &mut self,
        measured: &MeasuredState,
        reference_mps: &[f64],
        agent: AgentOutput,
    ) -> Decision {
        let (agent, agent_clamped) = self.bounded(agent);
        self.clamped += u64::from(agent_clamped);
        let last_command = self.last_command;
        let disturbance = self
            .observer
            .as_mut()
            .map(|o| o.update(measured[SPEED], last_command));
        let mut outcome = None;
        let (a_mpc, omega) = match &mut self.mpc {
            Some(stage) => {
                stage.reference_mut().copy_from_slice(reference_mps);
                // λ is 0 for every controller but AC³MPC (`command::clamp_lambda`).
                let a_rl = match disturbance {
                    Some(d) => d,
                    None if self.kind.cooperative() => agent.action,
                    None => 0.0,
                };
                let start = Instant::now();
                let solution = stage.solve(measured, a_rl, agent.lambda_per_s);
                let elapsed = start.elapsed();
                let late =
                    matches!(self.timing, Timing::Realtime { mpc_budget } if elapsed > mpc_budget);
                let (source, u) = if late {
                    self.held += 1;
                    let k = self.held.min(self.plan.len() - 1);
                    (PlanSource::HeldOverBudget, self.plan[k])
                } else {
                    let n = solution.u().len().min(self.plan.len());
                    self.plan[..n].copy_from_slice(&solution.u()[..n]);
                    let predicted = solution.predicted_a_mpc();
                    let n = predicted.len().min(self.predicted.len());
                    self.predicted[..n].copy_from_slice(&predicted[..n]);
                    self.held = 0;
                    (PlanSource::Solved(solution.status), solution.u0)
                };
                outcome = Some(MpcOutcome {
                    source,
                    qp_iterations: solution.qp_iterations,
                    solve_time_ns: u64::try_from(elapsed.as_nanos()).unwrap_or(u64::MAX),
                });
                (u[0], u[1])
            }
            None => (0.0, 0.0),
        };
        let parts = command::compose(self.kind, a_mpc, omega, agent.action);
        self.last_command = parts.throttle_brake;
        Decision {
            parts,
            disturbance,
            mpc: outcome,
            agent_clamped,
        }
    }

    /// The agent's input within this controller's bounds, and whether it had to be changed.
    fn bounded(&self, agent: AgentOutput) -> (AgentOutput, bool) {
        let bounded = AgentOutput {
            action: command::clamp_action(self.kind, &self.settings, agent.action),
            lambda_per_s: command::clamp_lambda(self.kind, &self.settings, agent.lambda_per_s),
        };
        // Compared bit for bit: a clamped NaN is a change, -0.0 → 0 for the MPC is not.
        let changed = bounded.action != agent.action || bounded.lambda_per_s != agent.lambda_per_s;
        (bounded, changed)
    }

    /// The predicted MPC commands û_mpc of the last plan acted on (what the agent observes at
    /// the next step; zeros before the first solve and for AC).
    pub fn predicted_a_mpc(&self) -> &[f64] {
        &self.predicted
    }

    /// The inputs `[a_mpc, ω]` of the last plan acted on (a held plan stays the one it was).
    pub fn plan_inputs(&self) -> &[Input] {
        &self.plan
    }

    /// The MPC's last solution (predicted speeds, statuses), `None` for AC.
    pub fn solution(&self) -> Option<&Solution> {
        self.mpc.as_ref().map(|m| m.mpc().solution())
    }

    /// Agent inputs clamped to the controller's bounds since construction.
    pub fn clamped_inputs(&self) -> u64 {
        self.clamped
    }

    /// MPC+DOB's disturbance observer (`None` for the other controllers).
    pub fn disturbance_observer(&self) -> Option<&DisturbanceObserver> {
        self.observer.as_ref()
    }
}

/// Index of the speed in [`MeasuredState`].
const SPEED: usize = 4;

/// An observer that cannot be built from the MPC's model: only reachable with MPC settings that
/// were not validated (the MPC checks `accel_gain` and `ts_s` first).
fn observer_error(e: DisturbanceObserverError) -> MpcError {
    let check = Check::new(std::path::Path::new("mpc.toml"));
    let (field, value) = match e {
        DisturbanceObserverError::AccelGain(g) => ("accel_gain", g),
        DisturbanceObserverError::ControlPeriod(t) => ("ts_s", t),
    };
    MpcError::Settings(check.out_of_range(
        field,
        value,
        "finite and > 0 (the disturbance observer's model)".into(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::settings;

    fn step(kind: ControllerKind, timing: Timing) -> ControllerStep {
        let mpc = MpcSettings::default();
        ControllerStep::new(kind, &settings::shipped(), &mpc, timing).unwrap()
    }

    fn measured(speed_mps: f64) -> MeasuredState {
        [0.0, 0.0, 0.0, 0.0, speed_mps]
    }

    #[test]
    fn agent_input_is_clamped_to_the_controllers_bounds_and_counted() {
        let mut s = step(ControllerKind::Ac3Mpc, Timing::Lockstep);
        let refs = vec![5.0; MpcSettings::default().horizon + 1];
        let forged = AgentOutput {
            action: 90.0,
            lambda_per_s: 1e308,
        };
        let d = s.decide(&measured(2.0), &refs, forged);
        assert!(d.agent_clamped);
        assert_eq!(d.parts.a_rl, s.settings().ac3mpc.action_bound);
        assert_eq!(s.clamped_inputs(), 1);
        let d = s.decide(&measured(2.0), &refs, AgentOutput::default());
        assert!(!d.agent_clamped && d.parts.a_rl == 0.0);
        let d = s.decide(
            &measured(2.0),
            &refs,
            AgentOutput {
                action: f64::NAN,
                lambda_per_s: 0.0,
            },
        );
        assert!(d.agent_clamped && d.parts.a_rl == 0.0);
        assert_eq!(s.clamped_inputs(), 2);
    }

    #[test]
    fn preparing_ahead_gives_the_same_plan_as_preparing_in_the_feedback() {
        let refs = vec![5.0; MpcSettings::default().horizon + 1];
        let mut ahead = step(ControllerKind::Ac3Mpc, Timing::Lockstep);
        let mut inline = step(ControllerKind::Ac3Mpc, Timing::Lockstep);
        let agent = AgentOutput {
            action: 0.1,
            lambda_per_s: 0.0,
        };
        for i in 0..10 {
            let m = measured(0.3 * f64::from(i));
            let a = ahead.decide(&m, &refs, agent);
            ahead.prepare();
            let b = inline.decide(&m, &refs, agent);
            assert_eq!(a.parts, b.parts, "step {i}");
            assert_eq!(ahead.predicted_a_mpc(), inline.predicted_a_mpc());
        }
    }

    #[test]
    fn a_solve_over_the_realtime_budget_holds_the_last_plan_shifted() {
        let refs = vec![5.0; MpcSettings::default().horizon + 1];
        let mut s = step(ControllerKind::Mpc, Timing::Lockstep);
        let first = s.decide(&measured(1.0), &refs, AgentOutput::default());
        assert!(!first.mpc_fallback());
        let plan = s.plan_inputs().to_vec();
        // A zero budget makes every solve late.
        s.timing = Timing::Realtime {
            mpc_budget: Duration::ZERO,
        };
        let held = s.decide(&measured(1.5), &refs, AgentOutput::default());
        assert_eq!(held.mpc.unwrap().source, PlanSource::HeldOverBudget);
        assert!(held.mpc_fallback());
        assert_eq!(held.parts.a_mpc, plan[1][0]);
        let again = s.decide(&measured(1.5), &refs, AgentOutput::default());
        assert_eq!(again.parts.a_mpc, plan[2][0]);
        assert_eq!(
            s.plan_inputs(),
            &plan[..],
            "a held plan stays the one it was"
        );
    }

    /// MPC+DOB: the observer inside the step sees the measured speed and the command sent at
    /// the previous step (the bounded u the plant got: the start from rest is at full
    /// throttle, the MPC's input bound active), d̂
    /// only takes the speed at an episode's first step, the agent's input is ignored, the
    /// plant gets a_mpc only, and a reset starts the observer over.
    #[test]
    fn mpc_dob_feeds_its_observer_the_previous_saturated_command() {
        let mpc = MpcSettings::default();
        let refs = vec![8.0; mpc.horizon + 1];
        let mut s = step(ControllerKind::MpcDob, Timing::Lockstep);
        assert!(s.has_mpc() && s.disturbance_observer().is_some());
        let mut reference =
            DisturbanceObserver::new(&settings::shipped().mpc_dob, mpc.accel_gain, mpc.ts_s)
                .unwrap();
        // A plant that answers u with less than the model's acceleration: d = 0.2.
        let forged = AgentOutput {
            action: 0.3,
            lambda_per_s: 0.5,
        };
        let run = |s: &mut ControllerStep, reference: &mut DisturbanceObserver| {
            let (mut v, mut previous_u, mut full_throttle) = (0.0, 0.0, false);
            for i in 0..30 {
                let expected = reference.update(v, previous_u);
                let d = s.decide(&measured(v), &refs, forged);
                assert_eq!(d.disturbance, Some(expected), "step {i}");
                assert_eq!(d.parts.a_rl, 0.0);
                assert_eq!(d.parts.throttle_brake, d.parts.a_mpc.clamp(-1.0, 1.0));
                assert!(
                    d.agent_clamped,
                    "the agent's input is not this controller's"
                );
                full_throttle |= d.parts.throttle_brake >= 1.0 - 1e-9;
                s.prepare();
                previous_u = d.parts.throttle_brake;
                v += mpc.accel_gain * mpc.ts_s * (previous_u - 0.2);
            }
            assert!(full_throttle, "the start is at full throttle");
            reference.disturbance()
        };
        let first = run(&mut s, &mut reference);
        assert!((first - 0.2).abs() < 0.05, "d̂ = {first} after 30 steps");
        // The first step of an episode: d̂ is the initial one, the command is not used.
        s.reset();
        reference.reset();
        assert_eq!(run(&mut s, &mut reference), first);
        assert!(
            step(ControllerKind::Mpc, Timing::Lockstep)
                .disturbance_observer()
                .is_none()
        );
    }

    #[test]
    fn ac_has_no_mpc_and_passes_the_action_through() {
        let mut s = step(ControllerKind::Ac, Timing::Lockstep);
        assert!(!s.has_mpc());
        let d = s.decide(
            &measured(1.0),
            &[],
            AgentOutput {
                action: -0.4,
                lambda_per_s: 0.0,
            },
        );
        assert_eq!((d.parts.throttle_brake, d.mpc), (-0.4, None));
    }
}
