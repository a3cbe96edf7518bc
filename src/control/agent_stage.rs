//! The agent's side of a control step in deployment: observation → policy → a_rl and λ.
//!
//! Training drives the [`Observer`] directly (the action comes from PPO's sampler); evaluation,
//! `ac3 run` and the `ac3-agent` service use this stage with a frozen [`Policy`]. Both call the
//! same observation and action functions, so they see the same numbers.

use crate::control::command::{agent_action, lambda};
use crate::control::kind::ControllerKind;
use crate::control::observation::{Measurement, Observer};
use crate::control::settings::ControllerSettings;
use crate::rl::inference::Policy;

/// What the agent hands the MPC for step i.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct AgentOutput {
    /// a_rl (or, for AC, the whole command), clipped to the action bounds.
    pub action: f64,
    /// λ for the cooperative MPC (0 otherwise) [1/s].
    pub lambda_per_s: f64,
}

impl AgentOutput {
    /// The policy's raw output turned into the action the MPC and the plant see: clipped to the
    /// controller's bounds ([`agent_action`]) and λ from the previous action ([`lambda`]).
    /// Shared by the frozen-policy stage and the training env, so both act alike.
    pub fn from_raw(
        kind: ControllerKind,
        settings: &ControllerSettings,
        previous_action: f64,
        raw: f32,
    ) -> Self {
        let action = agent_action(kind, settings, raw);
        Self {
            action,
            lambda_per_s: lambda(kind, settings, previous_action, action),
        }
    }
}

/// Observer + policy + the buffers they need, sized once.
#[derive(Debug, Clone)]
pub struct AgentStage {
    kind: ControllerKind,
    settings: ControllerSettings,
    observer: Observer,
    policy: Policy,
    obs: Vec<f32>,
    raw_action: [f32; 1],
}

/// The policy does not fit the controller's observation or action layout.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "policy expects {policy_obs} observations and {policy_act} actions; {kind} needs {obs} and 1"
)]
pub struct LayoutMismatch {
    pub kind: ControllerKind,
    pub policy_obs: usize,
    pub policy_act: usize,
    pub obs: usize,
}

impl AgentStage {
    /// The agent of `kind` (a learnt controller) with `policy`. The policy's widths must match
    /// the observer's layout (checkpoints are also checked by name when loaded).
    pub fn new(
        kind: ControllerKind,
        settings: &ControllerSettings,
        model_accel_gain_mps2: f64,
        policy: Policy,
    ) -> Result<Self, LayoutMismatch> {
        let observer = Observer::new(kind, settings, model_accel_gain_mps2);
        let dim = observer.dim();
        if policy.net.obs_dim() != dim || policy.net.act_dim() != 1 {
            return Err(LayoutMismatch {
                kind,
                policy_obs: policy.net.obs_dim(),
                policy_act: policy.net.act_dim(),
                obs: dim,
            });
        }
        Ok(Self {
            kind,
            settings: settings.clone(),
            observer,
            policy,
            obs: vec![0.0; dim],
            raw_action: [0.0],
        })
    }

    /// Start of an episode.
    pub fn reset(&mut self) {
        self.observer.reset();
    }

    /// Step i: the measurement and the last plan's predicted MPC commands → the action.
    /// Deterministic (the Gaussian mean), no allocation.
    pub fn act(&mut self, m: &Measurement, predicted_a_mpc: &[f64]) -> AgentOutput {
        self.observer.observe(m, predicted_a_mpc, &mut self.obs);
        self.policy.act(&self.obs, &mut self.raw_action);
        AgentOutput::from_raw(
            self.kind,
            &self.settings,
            self.observer.last_action(),
            self.raw_action[0],
        )
    }

    /// Records step i once the MPC's command a_mpc of that step is known (0 for AC).
    pub fn record(&mut self, m: &Measurement, a_mpc: f64, action: f64) {
        self.observer.record(m, a_mpc, action);
    }

    /// The observer (layout names, histories).
    pub fn observer(&self) -> &Observer {
        &self.observer
    }

    /// The observer, for the shared step to record into
    /// ([`crate::episode::closed_loop::ControlStep::step`]).
    pub fn observer_mut(&mut self) -> &mut Observer {
        &mut self.observer
    }

    /// The last observation built by [`AgentStage::act`].
    pub fn last_observation(&self) -> &[f32] {
        &self.obs
    }
}
