//! Friction brakes: torque `brake·T_max` per wheel, opposing the wheel's rotation.
//!
//! A brake is Coulomb friction on the wheel: it can hold a wheel at rest against any smaller
//! torque. [`apply`] integrates it exactly in that sense (stick–slip): if the brake impulse of
//! one step is enough to stop the wheel, the wheel stops at ω = 0 instead of chattering
//! around it, which an explicit `−T·sign(ω)` would do at a 1 ms step.

/// Applies a brake impulse `brake_dw` [rad/s] (brake torque·dt/inertia) to a wheel whose speed
/// without the brake would be `omega_free` [rad/s].
#[inline]
pub fn apply(omega_free: f64, brake_dw: f64) -> f64 {
    if omega_free.abs() <= brake_dw {
        0.0
    } else {
        omega_free - brake_dw.copysign(omega_free)
    }
}

/// Brake torque per wheel [N·m] at a brake command `brake` ∈ [0, 1].
#[inline]
pub fn torque_nm(max_torque_per_wheel_nm: f64, brake: f64) -> f64 {
    max_torque_per_wheel_nm * brake.clamp(0.0, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn holds_and_slows_without_reversing() {
        assert_eq!(apply(0.3, 0.5), 0.0);
        assert_eq!(apply(-0.3, 0.5), 0.0);
        assert!((apply(2.0, 0.5) - 1.5).abs() < 1e-15);
        assert!((apply(-2.0, 0.5) + 1.5).abs() < 1e-15);
        assert_eq!(apply(1.0, 0.0), 1.0);
        assert_eq!(torque_nm(820.0, 0.5), 410.0);
        assert_eq!(torque_nm(820.0, 2.0), 820.0);
    }
}
