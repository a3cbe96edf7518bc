//! The paper's reward functions r1 (AC, eq. 1), r2 (AC²MPC, eq. 2) and r3 (AC³MPC, eq. 5).
//!
//! Each is a pure function of one control step's quantities so the same code scores training
//! in-process and through the services. Weights and normalisers are data (`configs/`), named as
//! in the paper: `w11` is W₁₁, `n_e` is N_e, and so on.

use serde::{Deserialize, Serialize};

use crate::config::{Check, ConfigError, Validate};

/// Population standard deviation of `values` (σ over the observed action history h_a); 0 when
/// empty. No allocation.
pub fn std_dev(values: &[f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    (values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n).sqrt()
}

/// p₁₃: 1 when the vehicle moves backwards.
fn p13(speed_mps: f64) -> f64 {
    if speed_mps < 0.0 { 1.0 } else { 0.0 }
}

/// Weights of r1 (eq. 1): r1 = −W11·|v_err|/N_e − W12·σ(a)/N_σ − W13·p13.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct R1Weights {
    pub w11: f64,
    pub w12: f64,
    pub w13: f64,
    /// Speed-error normaliser N_e [m/s].
    pub n_e: f64,
    /// Action-spread normaliser N_σ [command units].
    pub n_sigma: f64,
}

/// Weights of r2 (eq. 2): r2 = W21/(1+|v_err|) − W22·σ(a_rl)/N_σ − p13 − W23·p23.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct R2Weights {
    pub w21: f64,
    pub w22: f64,
    pub w23: f64,
    pub n_sigma: f64,
    /// p23 = 1 when the agent pushes (a_rl > 0) below this speed [m/s].
    pub v_threshold_mps: f64,
}

/// Weights of r3 (eq. 5):
/// r3 = −p_c·W31·|v_err|/N_e − (1−p_c)·W32·a_rl² − W33·p33/N_violate − W34·σ(a_rl)/N_σ
///      − W35·|Δu|/N_du − W36·(Δu/N_du)² − W37·max(|Δu| − du_free, 0)/N_du − W38·|Δa|/N_da,
/// with Δu = u_i − u_{i−1} and Δa = a_i − a_{i−1}.
///
/// The terms after W33 are not in eq. 5 (W34 … W38 = 0 by default give the paper's r3). W34 is
/// r1's and r2's action-smoothness term, available because the agent and the cooperative MPC
/// form a one-step feedback loop that can lock into a period-2 cycle; W35 … W37 score the change
/// of the applied command u = sat(a_mpc + a_rl), which drives the jerk, and W38 the change of
/// the measured acceleration the jerk metric counts (docs/controllers.md: each lowers the jerk
/// only by giving up settled tracking when learnt from the start, so the shipped `[reward]` sets
/// W35 = 0 and leaves out the rest; W38 is the reward of the fine-tuning phase,
/// `[ac3mpc.fine_tune]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct R3Weights {
    pub w31: f64,
    pub w32: f64,
    pub w33: f64,
    pub n_e: f64,
    pub n_violate: f64,
    /// ε of p_c: the MPC counts as unsaturated strictly inside [a_min + ε, a_max − ε].
    pub epsilon: f64,
    /// Weight of σ over the action history h_a (not in eq. 5; default 0).
    #[serde(default)]
    pub w34: f64,
    /// Normaliser N_σ of that spread [command units] (default 0.33, a_rl's bound).
    #[serde(default = "default_r3_n_sigma")]
    pub n_sigma: f64,
    /// Weight of |u_i − u_{i−1}|, the change of the applied command (not in eq. 5; default 0).
    #[serde(default)]
    pub w35: f64,
    /// Normaliser N_du of that change [command units] (default 0.33).
    #[serde(default = "default_r3_n_sigma")]
    pub n_du: f64,
    /// Weight of ((u_i − u_{i−1}) / N_du)², the squared change of the applied command (not in
    /// eq. 5; default 0): large steps (the MPC's ringing after the start and at gear changes)
    /// cost much, the small corrections of settled tracking little.
    #[serde(default)]
    pub w36: f64,
    /// Weight of max(|u_i − u_{i−1}| − du_free, 0) / N_du, the part of the command's change
    /// beyond a free band (not in eq. 5; default 0): the steps of the MPC's ringing cost, the
    /// corrections of settled tracking inside the band do not.
    #[serde(default)]
    pub w37: f64,
    /// The free band of W37 [command units] (default 0.05: 0.2 m/s² at the MPC's accel_gain).
    #[serde(default = "default_du_free")]
    pub du_free: f64,
    /// Weight of |a_i − a_{i−1}| / N_da, the change of the measured mean acceleration over the
    /// step (not in eq. 5; default 0): the jerk the metric counts, rocks included.
    #[serde(default)]
    pub w38: f64,
    /// Normaliser N_da of that change [m/s²] (default 1).
    #[serde(default = "default_n_da")]
    pub n_da: f64,
}

fn default_du_free() -> f64 {
    0.05
}

fn default_n_da() -> f64 {
    1.0
}

fn default_r3_n_sigma() -> f64 {
    0.33
}

/// One step's quantities the rewards are computed from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepSignals<'a> {
    /// v − v_ref [m/s].
    pub speed_error_mps: f64,
    /// Vehicle speed v [m/s].
    pub speed_mps: f64,
    /// The MPC's command a_mpc (0 for AC).
    pub a_mpc: f64,
    /// The agent's action (a_rl, or the full command for AC).
    pub a_rl: f64,
    /// The agent's recent actions, newest last (the history h_a it observes).
    pub action_history: &'a [f64],
    /// u_i − u_{i−1}: the change of the applied (saturated) command over this step.
    pub command_change: f64,
    /// a_i − a_{i−1}: the change of the measured mean acceleration over this step [m/s²].
    pub accel_change_mps2: f64,
}

/// Actuation bounds of the summed command, `[a_min, a_max]` (the paper's [−1, 1]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CommandBounds {
    pub min: f64,
    pub max: f64,
}

impl Default for CommandBounds {
    fn default() -> Self {
        Self {
            min: -1.0,
            max: 1.0,
        }
    }
}

/// r1 (eq. 1), the AC controller's reward.
pub fn r1(w: &R1Weights, s: &StepSignals<'_>) -> f64 {
    -w.w11 * s.speed_error_mps.abs() / w.n_e
        - w.w12 * std_dev(s.action_history) / w.n_sigma
        - w.w13 * p13(s.speed_mps)
}

/// r2 (eq. 2), the AC²MPC controller's reward.
pub fn r2(w: &R2Weights, s: &StepSignals<'_>) -> f64 {
    let p23 = if s.a_rl > 0.0 && s.speed_mps < w.v_threshold_mps {
        1.0
    } else {
        0.0
    };
    w.w21 / (1.0 + s.speed_error_mps.abs())
        - w.w22 * std_dev(s.action_history) / w.n_sigma
        - p13(s.speed_mps)
        - w.w23 * p23
}

/// r3 (eq. 5), the AC³MPC controller's reward. While the MPC is unsaturated (p_c = 1) the agent
/// is scored on tracking; while it sits at a bound, compensation is penalised quadratically,
/// and a summed command beyond the actuation bounds is penalised by how far it goes (p₃₃).
pub fn r3(w: &R3Weights, bounds: CommandBounds, s: &StepSignals<'_>) -> f64 {
    let unsaturated = bounds.min + w.epsilon < s.a_mpc && s.a_mpc < bounds.max - w.epsilon;
    let total = s.a_mpc + s.a_rl;
    let p33 = if total > bounds.max {
        total - bounds.max
    } else if total < bounds.min {
        bounds.min - total
    } else {
        0.0
    };
    let tracking = if unsaturated {
        -w.w31 * s.speed_error_mps.abs() / w.n_e
    } else {
        -w.w32 * s.a_rl * s.a_rl
    };
    tracking
        - w.w33 * p33 / w.n_violate
        - w.w34 * std_dev(s.action_history) / w.n_sigma
        - w.w35 * s.command_change.abs() / w.n_du
        - w.w36 * (s.command_change / w.n_du).powi(2)
        - w.w37 * (s.command_change.abs() - w.du_free).max(0.0) / w.n_du
        - w.w38 * s.accel_change_mps2.abs() / w.n_da
}

impl Validate for R1Weights {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        for (name, v) in [("w11", self.w11), ("w12", self.w12), ("w13", self.w13)] {
            check.non_negative(name, v)?;
        }
        check.positive("n_e", self.n_e)?;
        check.positive("n_sigma", self.n_sigma)
    }
}

impl Validate for R2Weights {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        for (name, v) in [("w21", self.w21), ("w22", self.w22), ("w23", self.w23)] {
            check.non_negative(name, v)?;
        }
        check.positive("n_sigma", self.n_sigma)?;
        check.non_negative("v_threshold_mps", self.v_threshold_mps)
    }
}

impl Validate for R3Weights {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        for (name, v) in [
            ("w31", self.w31),
            ("w32", self.w32),
            ("w33", self.w33),
            ("w34", self.w34),
            ("w35", self.w35),
            ("w36", self.w36),
            ("w37", self.w37),
            ("w38", self.w38),
            ("du_free", self.du_free),
        ] {
            check.non_negative(name, v)?;
        }
        check.positive("n_e", self.n_e)?;
        check.positive("n_violate", self.n_violate)?;
        check.positive("n_sigma", self.n_sigma)?;
        check.positive("n_du", self.n_du)?;
        check.positive("n_da", self.n_da)?;
        check.range("epsilon", self.epsilon, 0.0, 0.5)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn signals(err: f64, v: f64, a_mpc: f64, a_rl: f64, hist: &[f64]) -> StepSignals<'_> {
        StepSignals {
            speed_error_mps: err,
            speed_mps: v,
            a_mpc,
            a_rl,
            action_history: hist,
            command_change: 0.0,
            accel_change_mps2: 0.0,
        }
    }

    #[test]
    fn std_dev_is_the_population_spread() {
        assert_eq!(std_dev(&[]), 0.0);
        assert_eq!(std_dev(&[1.0, 1.0]), 0.0);
        assert!((std_dev(&[0.0, 2.0]) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn r1_at_a_hand_computed_point() {
        let w = R1Weights {
            w11: 1.0,
            w12: 0.5,
            w13: 2.0,
            n_e: 5.0,
            n_sigma: 0.5,
        };
        // |e|/N_e = 0.4, σ([0, 2]) / N_σ = 2, p13 = 1 → −0.4 − 1.0 − 2.0
        let r = r1(&w, &signals(-2.0, -0.1, 0.0, 0.3, &[0.0, 2.0]));
        assert!((r + 3.4).abs() < 1e-12, "{r}");
    }

    #[test]
    fn r2_penalises_pushing_at_low_speed() {
        let w = R2Weights {
            w21: 1.0,
            w22: 0.0,
            w23: 0.5,
            n_sigma: 1.0,
            v_threshold_mps: 2.0,
        };
        let slow_push = r2(&w, &signals(1.0, 1.0, 0.2, 0.1, &[]));
        assert!((slow_push - (0.5 - 0.5)).abs() < 1e-12);
        let fast_push = r2(&w, &signals(1.0, 3.0, 0.2, 0.1, &[]));
        assert!((fast_push - 0.5).abs() < 1e-12);
    }

    #[test]
    fn r3_switches_on_mpc_saturation_and_penalises_violation() {
        let w = R3Weights {
            w31: 1.0,
            w32: 2.0,
            w33: 1.0,
            n_e: 2.0,
            n_violate: 0.5,
            epsilon: 0.05,
            w34: 0.0,
            n_sigma: 0.33,
            w35: 0.0,
            w36: 0.0,
            n_du: 0.33,
            w37: 0.0,
            du_free: 0.05,
            w38: 0.0,
            n_da: 1.0,
        };
        let b = CommandBounds::default();
        // Unsaturated MPC: tracking term only.
        let r = r3(&w, b, &signals(1.0, 5.0, 0.5, 0.2, &[]));
        assert!((r + 0.5).abs() < 1e-12, "{r}");
        // Saturated MPC (a_mpc = 1): −W32·a_rl² − W33·(1.2 − 1)/N_violate.
        let r = r3(&w, b, &signals(1.0, 5.0, 1.0, 0.2, &[]));
        assert!((r - (-2.0 * 0.04 - 0.4)).abs() < 1e-12, "{r}");
        // Below the lower bound.
        let r = r3(&w, b, &signals(0.0, 5.0, -0.98, -0.1, &[]));
        assert!((r - (-2.0 * 0.01 - 1.0 * 0.08 / 0.5)).abs() < 1e-12, "{r}");
        // The optional smoothness term: σ([0.1, 0.3]) = 0.1, W34·σ/N_σ = 0.5·0.1/0.25.
        let smooth = R3Weights {
            w34: 0.5,
            n_sigma: 0.25,
            ..w
        };
        let r = r3(&smooth, b, &signals(1.0, 5.0, 0.5, 0.3, &[0.1, 0.3]));
        assert!((r - (-0.5 - 0.2)).abs() < 1e-12, "{r}");
        assert_eq!(
            r3(&w, b, &signals(1.0, 5.0, 0.5, 0.3, &[0.1, 0.3])),
            -0.5,
            "W34 = 0 is eq. 5"
        );
        // The command-rate term: W35·|Δu|/N_du = 0.4·0.05/0.2 = 0.1, whatever the sign of Δu.
        let rate = R3Weights {
            w35: 0.4,
            w36: 0.0,
            n_du: 0.2,
            ..w
        };
        for du in [0.05, -0.05] {
            let s = StepSignals {
                command_change: du,
                ..signals(1.0, 5.0, 0.5, 0.3, &[])
            };
            let r = r3(&rate, b, &s);
            assert!((r - (-0.5 - 0.1)).abs() < 1e-12, "{du}: {r}");
            assert_eq!(r3(&w, b, &s), -0.5, "W35 = 0 is eq. 5");
        }
        // The squared command-rate term: W36·(Δu/N_du)² = 0.5·(0.1/0.2)² = 0.125, either sign;
        // a step of a tenth the size costs a hundredth.
        let squared = R3Weights {
            w36: 0.5,
            n_du: 0.2,
            ..w
        };
        for (du, cost) in [(0.1, 0.125), (-0.1, 0.125), (0.01, 0.00125)] {
            let s = StepSignals {
                command_change: du,
                ..signals(1.0, 5.0, 0.5, 0.3, &[])
            };
            let r = r3(&squared, b, &s);
            assert!((r - (-0.5 - cost)).abs() < 1e-12, "{du}: {r}");
            assert_eq!(r3(&w, b, &s), -0.5, "W36 = 0 is eq. 5");
        }
        // The banded command-rate term: W37·max(|Δu| − du_free, 0)/N_du = 0.5·(0.1 − 0.05)/0.2
        // = 0.125 for a step beyond the band, nothing inside it.
        let banded = R3Weights {
            w37: 0.5,
            du_free: 0.05,
            n_du: 0.2,
            ..w
        };
        for (du, cost) in [(0.1, 0.125), (-0.1, 0.125), (0.04, 0.0), (-0.05, 0.0)] {
            let s = StepSignals {
                command_change: du,
                ..signals(1.0, 5.0, 0.5, 0.3, &[])
            };
            let r = r3(&banded, b, &s);
            assert!((r - (-0.5 - cost)).abs() < 1e-12, "{du}: {r}");
            assert_eq!(r3(&w, b, &s), -0.5, "W37 = 0 is eq. 5");
        }
        // The acceleration-change term: W38·|Δa|/N_da = 0.2·1.5/2 = 0.15, either sign.
        let jerk = R3Weights {
            w38: 0.2,
            n_da: 2.0,
            ..w
        };
        for da in [1.5, -1.5] {
            let s = StepSignals {
                accel_change_mps2: da,
                ..signals(1.0, 5.0, 0.5, 0.3, &[])
            };
            let r = r3(&jerk, b, &s);
            assert!((r - (-0.5 - 0.15)).abs() < 1e-12, "{da}: {r}");
            assert_eq!(r3(&w, b, &s), -0.5, "W38 = 0 is eq. 5");
        }
    }
}
