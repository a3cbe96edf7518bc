//! How the MPC's and the agent's outputs become one actuator command (Algorithm 1,
//! "Compensate"), the λ the agent hands the cooperative MPC, and the per-step reward.

use crate::control::kind::ControllerKind;
use crate::control::observation::{Measurement, Observer};
use crate::control::reward::{self, CommandBounds, StepSignals};
use crate::control::settings::{ControllerSettings, MAX_HISTORY};

/// One step's command and where it came from.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CommandParts {
    /// u ∈ [−1, 1] sent to the plant (u ≥ 0 throttle, u < 0 brake).
    pub throttle_brake: f64,
    /// Steering rate sent to the plant [rad/s] (the MPC's ω; 0 for AC).
    pub steering_rate_radps: f64,
    /// The MPC's command a_mpc (0 for AC).
    pub a_mpc: f64,
    /// The agent's action: a_rl, or for AC the whole command (0 for MPC).
    pub a_rl: f64,
    /// Whether a_mpc + a_rl was clipped to the actuation bounds.
    pub saturated: bool,
}

/// The bound of controller `kind`'s agent action: |a_rl| (or, for AC, |u|) ≤ this; 0 for the
/// MPC and MPC+DOB, which have no agent.
pub fn action_bound(kind: ControllerKind, settings: &ControllerSettings) -> f64 {
    match kind {
        ControllerKind::Mpc | ControllerKind::MpcDob => 0.0,
        ControllerKind::Ac => settings.ac.action_bound,
        ControllerKind::Ac2Mpc => settings.ac2mpc.action_bound,
        ControllerKind::Ac3Mpc => settings.ac3mpc.action_bound,
    }
}

/// An agent action clamped to the controller's action bound; NaN becomes 0, so a broken input
/// never reaches the actuator.
pub fn clamp_action(kind: ControllerKind, settings: &ControllerSettings, action: f64) -> f64 {
    if action.is_nan() {
        0.0
    } else {
        let bound = action_bound(kind, settings);
        action.clamp(-bound, bound)
    }
}

/// A λ clamped to the cooperative MPC's bound `lambda_max_per_s` (NaN becomes 0); 0 for every
/// other controller, whose OCP has no a_rl state.
pub fn clamp_lambda(kind: ControllerKind, settings: &ControllerSettings, lambda_per_s: f64) -> f64 {
    if !kind.cooperative() || lambda_per_s.is_nan() {
        return 0.0;
    }
    let max = settings.ac3mpc.lambda_max_per_s;
    lambda_per_s.clamp(-max, max)
}

/// The agent's raw policy output clipped to its action bounds (the env-side clipping of the
/// SB3 convention), as f64.
pub fn agent_action(kind: ControllerKind, settings: &ControllerSettings, raw: f32) -> f64 {
    clamp_action(kind, settings, f64::from(raw))
}

/// λ for the cooperative MPC: the agent's latest rate of change of a_rl, bounded by
/// `lambda_max_per_s` so the MPC's extrapolation of the compensation over its horizon stays
/// modest (paper § II-B: "chosen to be a small value"). 0 for every other controller.
///
/// Why the shipped bound is 0: this λ is a one-step finite difference, so it passes the
/// agent's step-to-step changes at full gain (2/Ts at the Nyquist frequency). The MPC turns
/// λ into a_mpc (its input reference and its predicted a_rl both ramp with λ), the agent
/// observes that a_mpc, and the loop agent → λ → MPC → agent then has enough gain to lock into
/// a period-2 cycle: measured on T3_C with `lambda_max_per_s` = 0.5 and 0.05, a_rl and a_mpc
/// alternate every step with λ pinned at ±bound (docs/controllers.md).
pub fn lambda(
    kind: ControllerKind,
    settings: &ControllerSettings,
    previous_a_rl: f64,
    a_rl: f64,
) -> f64 {
    clamp_lambda(
        kind,
        settings,
        (a_rl - previous_a_rl) / settings.control_period_s,
    )
}

/// u = u_mpc + u_rl, saturated to the actuation bounds [−1, 1] (AC: u = the action; MPC and
/// MPC+DOB: u = a_mpc, whose d̂ is inside a_mpc, not added to it).
pub fn compose(kind: ControllerKind, a_mpc: f64, omega_radps: f64, action: f64) -> CommandParts {
    let bounds = CommandBounds::default();
    let (a_mpc, a_rl, omega) = match kind {
        ControllerKind::Mpc | ControllerKind::MpcDob => (a_mpc, 0.0, omega_radps),
        ControllerKind::Ac => (0.0, action, 0.0),
        ControllerKind::Ac2Mpc | ControllerKind::Ac3Mpc => (a_mpc, action, omega_radps),
    };
    let sum = a_mpc + a_rl;
    let u = sum.clamp(bounds.min, bounds.max);
    CommandParts {
        throttle_brake: u,
        steering_rate_radps: omega,
        a_mpc,
        a_rl,
        saturated: u != sum,
    }
}

/// The reward of the step that applied `parts` and led to measurement `m` (r1, r2 or r3 by
/// controller; 0 for the MPC and MPC+DOB, which do not learn). `observer` must already hold this step's action
/// ([`Observer::record`]), since σ(a) covers the history including it.
pub fn reward(
    kind: ControllerKind,
    settings: &ControllerSettings,
    m: &Measurement,
    parts: &CommandParts,
    observer: &Observer,
) -> f64 {
    let hist = observer.actions().to_array();
    let n = observer.actions().len().min(MAX_HISTORY);
    let signals = StepSignals {
        speed_error_mps: m.speed_error_mps(),
        speed_mps: m.speed_mps,
        a_mpc: parts.a_mpc,
        a_rl: parts.a_rl,
        action_history: &hist[..n],
        command_change: observer.command_change(),
        accel_change_mps2: m.accel_mps2 - observer.recorded_accel_mps2(),
    };
    match kind {
        ControllerKind::Mpc | ControllerKind::MpcDob => 0.0,
        ControllerKind::Ac => reward::r1(&settings.ac.reward, &signals),
        ControllerKind::Ac2Mpc => reward::r2(&settings.ac2mpc.reward, &signals),
        ControllerKind::Ac3Mpc => {
            reward::r3(&settings.ac3mpc.reward, CommandBounds::default(), &signals)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings() -> ControllerSettings {
        crate::control::settings::shipped()
    }

    #[test]
    fn compensation_is_added_and_saturated() {
        let c = compose(ControllerKind::Ac3Mpc, 0.9, 0.1, 0.3);
        assert_eq!(
            (c.throttle_brake, c.a_mpc, c.a_rl, c.saturated),
            (1.0, 0.9, 0.3, true)
        );
        let c = compose(ControllerKind::Ac2Mpc, 0.2, 0.1, -0.1);
        assert!((c.throttle_brake - 0.1).abs() < 1e-15 && !c.saturated);
        let c = compose(ControllerKind::Ac, 0.9, 0.1, -0.4);
        assert_eq!(
            (c.throttle_brake, c.a_mpc, c.steering_rate_radps),
            (-0.4, 0.0, 0.0)
        );
        let c = compose(ControllerKind::Mpc, 0.5, 0.2, 0.3);
        assert_eq!((c.throttle_brake, c.a_rl), (0.5, 0.0));
        // MPC+DOB: the plant gets a_mpc only, saturated.
        let c = compose(ControllerKind::MpcDob, 1.2, 0.2, 0.3);
        assert_eq!((c.throttle_brake, c.a_mpc, c.a_rl), (1.0, 1.2, 0.0));
        assert!(c.saturated);
    }

    #[test]
    fn actions_and_lambda_are_bounded() {
        let s = settings();
        assert_eq!(agent_action(ControllerKind::Ac3Mpc, &s, 2.0), 0.33);
        assert_eq!(agent_action(ControllerKind::Ac, &s, -2.0), -1.0);
        assert_eq!(agent_action(ControllerKind::Ac2Mpc, &s, f32::NAN), 0.0);
        assert_eq!(agent_action(ControllerKind::MpcDob, &s, 0.2), 0.0);
        assert_eq!(clamp_lambda(ControllerKind::MpcDob, &s, 0.2), 0.0);
        // The shipped bound holds a_rl over the MPC's horizon.
        assert_eq!(s.ac3mpc.lambda_max_per_s, 0.0);
        assert_eq!(lambda(ControllerKind::Ac3Mpc, &s, 0.0, 0.33), 0.0);
        let mut s = s;
        s.ac3mpc.lambda_max_per_s = 0.5;
        let max = s.ac3mpc.lambda_max_per_s;
        assert_eq!(lambda(ControllerKind::Ac3Mpc, &s, 0.0, 0.33), max);
        assert_eq!(lambda(ControllerKind::Ac3Mpc, &s, 0.33, 0.0), -max);
        assert_eq!(lambda(ControllerKind::Ac2Mpc, &s, 0.0, 0.33), 0.0);
        let small = 0.01 * max * s.control_period_s;
        assert!((lambda(ControllerKind::Ac3Mpc, &s, 0.0, small) - 0.01 * max).abs() < 1e-12);
    }

    #[test]
    fn reward_dispatches_by_controller() {
        let s = settings();
        let m = Measurement {
            speed_mps: 4.0,
            ref_speed_mps: 6.0,
            accel_mps2: 0.0,
        };
        let parts = compose(ControllerKind::Ac3Mpc, 0.5, 0.0, 0.1);
        let mut o = Observer::new(ControllerKind::Ac3Mpc, &s, 4.0325);
        o.record(&m, parts.a_mpc, parts.a_rl);
        let r = reward(ControllerKind::Ac3Mpc, &s, &m, &parts, &o);
        // The action history h_a = 2 holds [0, 0.1] (zeros before the first pushes): σ = 0.05.
        let w = &s.ac3mpc.reward;
        let expected = -w.w31 * 2.0 / w.n_e - w.w34 * 0.05 / w.n_sigma;
        assert!((r - expected).abs() < 1e-12, "{r} vs {expected}");
        assert_eq!(reward(ControllerKind::Mpc, &s, &m, &parts, &o), 0.0);
    }

    #[test]
    fn the_acceleration_change_is_that_of_the_step_scored() {
        // W38 alone: the reward is −W38·|a_(i+1) − a_i|/N_da, a_i from the state the step was
        // decided on (recorded) and a_(i+1) from the state it led to (scored).
        let mut s = settings();
        let w = &mut s.ac3mpc.reward;
        (w.w31, w.w34, w.w38, w.n_da) = (0.0, 0.0, 0.5, 2.0);
        let at = |accel_mps2| Measurement {
            speed_mps: 4.0,
            ref_speed_mps: 4.0,
            accel_mps2,
        };
        let parts = compose(ControllerKind::Ac3Mpc, 0.5, 0.0, 0.0);
        let mut o = Observer::new(ControllerKind::Ac3Mpc, &s, 4.0325);
        o.record(&at(1.0), parts.a_mpc, parts.a_rl);
        assert_eq!(o.recorded_accel_mps2(), 1.0);
        let r = reward(ControllerKind::Ac3Mpc, &s, &at(-0.2), &parts, &o);
        assert!((r + 0.5 * 1.2 / 2.0).abs() < 1e-12, "{r}");
        o.reset();
        assert_eq!(o.recorded_accel_mps2(), 0.0);
    }
}
