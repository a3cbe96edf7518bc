//! Rigid ground (terrain T0): a saturating slip–traction curve and a constant rolling
//! resistance coefficient, the figures of the reference vehicle's tyre on hard ground.
//!
//! `F = μ·W·sign(s)·(1 − e^(−|s|/s_c))`: linear through the origin with slope `μW/s_c`
//! (the longitudinal slip stiffness) and saturating at the friction limit `μW`. Rolling
//! resistance is `f_r·W`, opposing motion.

use serde::Deserialize;

use crate::config::{Check, ConfigError, Validate};

use super::bekker::SignumOrZero;

/// Parameters of rigid ground under the vehicle's tyre.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigidGround {
    /// Tyre–ground friction coefficient μ [-] (0.75 for the reference tyre).
    pub friction: f64,
    /// Rolling resistance coefficient f_r [-]: resistance `f_r·W` (0.0308 for the reference tyre).
    pub rolling_resistance_coefficient: f64,
    /// Slip at which the traction reaches `1 − 1/e` ≈ 63 % of the friction limit [-].
    pub slip_scale: f64,
}

impl Default for RigidGround {
    /// The reference vehicle's tyre on hard ground: μ = 0.75, f_r = 0.0308, s_c = 0.05.
    fn default() -> Self {
        Self {
            friction: 0.75,
            rolling_resistance_coefficient: 0.0308,
            slip_scale: 0.05,
        }
    }
}

impl Validate for RigidGround {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        check.range("friction", self.friction, 0.01, 2.0)?;
        check.range(
            "rolling_resistance_coefficient",
            self.rolling_resistance_coefficient,
            0.0,
            0.5,
        )?;
        check.range("slip_scale", self.slip_scale, 1e-3, 1.0)
    }
}

impl RigidGround {
    /// `(F, dF/ds)` [N] for a wheel with normal load `load_n` at slip `slip`.
    #[inline]
    pub fn traction(&self, load_n: f64, slip: f64) -> (f64, f64) {
        traction_curve(self.friction * load_n.max(0.0), self.slip_scale, slip)
    }

    /// Rolling resistance magnitude [N] at `load_n`.
    #[inline]
    pub fn rolling_resistance(&self, load_n: f64) -> f64 {
        self.rolling_resistance_coefficient * load_n.max(0.0)
    }
}

/// `(F, dF/ds)` of the saturating curve with friction limit `limit_n` and scale `slip_scale`.
#[inline]
pub(crate) fn traction_curve(limit_n: f64, slip_scale: f64, slip: f64) -> (f64, f64) {
    let e = (-slip.abs() / slip_scale).exp();
    (
        limit_n * (1.0 - e) * slip.signum_or_zero(),
        limit_n * e / slip_scale,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_points() {
        let g = RigidGround::default();
        // W = 3000 N: limit 2250 N; s = 0.05 → 2250·(1 − e^−1) = 1422.28 N; slope 2250·e^−1/0.05.
        let (f, df) = g.traction(3000.0, 0.05);
        assert!((f - 1422.278).abs() < 1e-2, "{f}");
        assert!((df - 16554.4).abs() < 0.5, "{df}");
        assert_eq!(g.traction(3000.0, -0.05).0, -f);
        assert_eq!(g.traction(3000.0, 0.0).0, 0.0);
        assert!((g.traction(3000.0, 1.0).0 - 2250.0).abs() < 1e-3);
        // 0.0308·3360 = 103.488 N
        assert!((g.rolling_resistance(3360.0) - 103.488).abs() < 1e-9);
        assert_eq!(g.traction(-5.0, 0.5).0, 0.0);
    }
}
