//! Longitudinal dynamics: regularised slip, wheel spin, motion resistance fade-in and the
//! static plus pitch-induced load transfer.
//!
//! Per axle (two identical wheels, left and right, since lateral dynamics are not modelled):
//! `J·ω̇ = T_drive − T_brake − r·H(s)` for one wheel, and for the vehicle
//! `m·v̇ = Σ (H − R) − m·g·sin θ − ½ρ·C_dA·v|v|`, where `H` is the gross traction of the
//! contact, `R` the motion resistance (compaction resistance on soil, rolling resistance on
//! rigid ground) acting on the axle and `θ` the pitch of the chassis over the bumps.
//!
//! Stiffness: near standstill the slip reacts to ω with gain `r/floor`, so the wheel mode has
//! an eigenvalue of about `r²·(dH/ds)/(floor·J)` ≈ 10⁴ 1/s, far beyond what an explicit step of
//! 1 ms can follow. Both the wheel and the vehicle speed are therefore advanced with a
//! linearised backward-Euler step (the force derivative in the denominator), which is
//! unconditionally stable for a decreasing force–speed relation; the brake is applied as
//! exact Coulomb friction ([`super::brakes::apply`]).

use super::terrain::GroundContact;

/// Slip and its derivatives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Slip {
    /// `s = (ωr − v)/max(|ωr|, |v|, floor)`, clamped to [−1, 1].
    pub slip: f64,
    /// ∂s/∂ω [s/rad].
    pub d_omega: f64,
    /// ∂s/∂v [s/m].
    pub d_speed: f64,
}

/// The regularised longitudinal slip of a wheel of radius `radius_m` spinning at `omega_radps`
/// on a body moving at `speed_mps`. Positive when driving (wheel faster than the ground),
/// negative when braking; the floor keeps it finite and smooth at standstill.
#[inline]
pub fn regularised_slip(omega_radps: f64, radius_m: f64, speed_mps: f64, floor_mps: f64) -> Slip {
    let wr = omega_radps * radius_m;
    let (awr, av) = (wr.abs(), speed_mps.abs());
    let (den, dden_domega, dden_dv) = if awr >= av && awr > floor_mps {
        (awr, radius_m.copysign(wr), 0.0)
    } else if av > awr && av > floor_mps {
        (av, 0.0, 1.0f64.copysign(speed_mps))
    } else {
        (floor_mps, 0.0, 0.0)
    };
    let raw = (wr - speed_mps) / den;
    if raw > 1.0 {
        Slip {
            slip: 1.0,
            d_omega: 0.0,
            d_speed: 0.0,
        }
    } else if raw < -1.0 {
        Slip {
            slip: -1.0,
            d_omega: 0.0,
            d_speed: 0.0,
        }
    } else {
        Slip {
            slip: raw,
            d_omega: (radius_m - raw * dden_domega) / den,
            d_speed: (-1.0 - raw * dden_dv) / den,
        }
    }
}

/// Normal load on the front and rear axle [N]: static split by the CoG position, plus the
/// transfer `(m·a + m·g·sin θ)·h/L` to the rear from acceleration and pitch. Never negative.
#[inline]
pub fn axle_loads_n(
    weight_n: f64,
    wheelbase_m: f64,
    cog_to_rear_m: f64,
    cog_height_m: f64,
    longitudinal_force_n: f64,
    sin_pitch: f64,
    cos_pitch: f64,
) -> (f64, f64) {
    let normal = weight_n * cos_pitch;
    let transfer = (longitudinal_force_n + weight_n * sin_pitch) * cog_height_m / wheelbase_m;
    let front = (normal * cog_to_rear_m / wheelbase_m - transfer).clamp(0.0, normal.max(0.0));
    (front, normal.max(0.0) - front)
}

/// Motion resistance with its fade-in from standstill: `R·tanh(v/v_fade)` and its
/// derivative in `v`. Zero at rest, so a stopped vehicle feels no force it could creep on.
#[inline]
pub fn faded_resistance(resistance_n: f64, speed_mps: f64, fade_mps: f64) -> (f64, f64) {
    let x = speed_mps / fade_mps;
    // tanh(x) rounds to ±1 in f64 for |x| > 19.1: skip the call in the common moving case.
    if x.abs() > 20.0 {
        return (resistance_n.copysign(x), 0.0);
    }
    let t = x.tanh();
    (resistance_n * t, resistance_n * (1.0 - t * t) / fade_mps)
}

/// The driveline's wheel speed and slip after one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WheelStep {
    pub omega_radps: f64,
    /// Slip at the start of the step.
    pub slip: f64,
}

/// Advances the wheels of a locked driveline by `dt_s`: all `contacts.len()` axles of two
/// wheels turn at one speed ω, `N·J·ω̇ = T − Σ_axles 2·r·H_axle(s(ω))` with `N` wheels, solved
/// by linearised backward Euler, then the brakes as Coulomb friction (`brake_torque_nm` per
/// wheel, ≥ 0, opposing the rotation). With a single contact it is one axle.
#[inline]
#[allow(clippy::too_many_arguments)]
pub fn wheel_step(
    omega_radps: f64,
    speed_mps: f64,
    drive_torque_nm: f64,
    brake_torque_nm: f64,
    contacts: &[GroundContact],
    radius_m: f64,
    wheel_inertia_kgm2: f64,
    slip_floor_mps: f64,
    dt_s: f64,
) -> WheelStep {
    let s = regularised_slip(omega_radps, radius_m, speed_mps, slip_floor_mps);
    let mut traction_torque = 0.0;
    let mut damping = 0.0;
    for c in contacts {
        let (h, dh_ds) = c.traction(s.slip);
        traction_torque += 2.0 * radius_m * h;
        damping += 2.0 * radius_m * dh_ds * s.d_omega;
    }
    let wheels = 2.0 * contacts.len() as f64;
    let inertia = wheels * wheel_inertia_kgm2;
    let denom = 1.0 + dt_s * damping.max(0.0) / inertia;
    let free = omega_radps + dt_s * (drive_torque_nm - traction_torque) / inertia / denom;
    let brake_dw = dt_s * wheels * brake_torque_nm / inertia / denom;
    WheelStep {
        omega_radps: super::brakes::apply(free, brake_dw),
        slip: s.slip,
    }
}

#[cfg(test)]
mod tests {
    use super::super::terrain::{RigidGround, Terrain, WheelGround, soils};
    use super::*;

    #[test]
    fn slip_definition_and_derivatives() {
        let s = regularised_slip(10.0, 0.33, 3.0, 0.1);
        assert!((s.slip - (3.3 - 3.0) / 3.3).abs() < 1e-12);
        let s = regularised_slip(0.0, 0.33, 2.0, 0.1);
        assert_eq!(s.slip, -1.0, "locked wheel");
        let s = regularised_slip(0.0, 0.33, 0.05, 0.1);
        assert!(
            (s.slip + 0.5).abs() < 1e-12,
            "below the floor the slip is linear"
        );
        assert_eq!(regularised_slip(0.0, 0.33, 0.0, 0.1).slip, 0.0);
        // derivatives against finite differences at several points
        for (w, v) in [
            (10.0, 3.0),
            (3.0, 3.5),
            (0.2, 0.01),
            (-4.0, -3.0),
            (5.0, -0.05),
        ] {
            let s = regularised_slip(w, 0.33, v, 0.1);
            let e = 1e-7;
            let dw = (regularised_slip(w + e, 0.33, v, 0.1).slip
                - regularised_slip(w - e, 0.33, v, 0.1).slip)
                / (2.0 * e);
            let dv = (regularised_slip(w, 0.33, v + e, 0.1).slip
                - regularised_slip(w, 0.33, v - e, 0.1).slip)
                / (2.0 * e);
            assert!(
                (dw - s.d_omega).abs() < 1e-5,
                "({w},{v}) {dw} {}",
                s.d_omega
            );
            assert!(
                (dv - s.d_speed).abs() < 1e-5,
                "({w},{v}) {dv} {}",
                s.d_speed
            );
        }
    }

    #[test]
    fn load_transfer_hand_computed() {
        // m g = 13 435 N, L = 2.715, L_r = 1.075, h = 0.5: static front 5319.3 N, rear 8115.7 N.
        let (f, r) = axle_loads_n(13435.0, 2.715, 1.075, 0.5, 0.0, 0.0, 1.0);
        assert!((f - 13435.0 * 1.075 / 2.715).abs() < 1e-9);
        assert!((f + r - 13435.0).abs() < 1e-9);
        // 1370 kg at 2 m/s²: 2740·0.5/2.715 = 504.6 N from front to rear
        let (f2, r2) = axle_loads_n(13435.0, 2.715, 1.075, 0.5, 2740.0, 0.0, 1.0);
        assert!((f - f2 - 2740.0 * 0.5 / 2.715).abs() < 1e-9);
        assert!((r2 - r - 2740.0 * 0.5 / 2.715).abs() < 1e-9);
        // extreme: front lifts off, never negative
        let (f3, r3) = axle_loads_n(13435.0, 2.715, 1.075, 0.5, 1e6, 0.0, 1.0);
        assert_eq!(f3, 0.0);
        assert!((r3 - 13435.0).abs() < 1e-9);
    }

    #[test]
    fn fade_is_zero_at_rest_and_full_when_moving() {
        assert_eq!(faded_resistance(800.0, 0.0, 0.1).0, 0.0);
        assert!((faded_resistance(800.0, 2.0, 0.1).0 - 800.0).abs() < 1e-9);
        assert!((faded_resistance(800.0, -2.0, 0.1).0 + 800.0).abs() < 1e-9);
        // the shortcut above |v/v_fade| = 20 is exactly what tanh gives
        for v in [2.0000001, 2.5, 30.0, -2.1] {
            assert_eq!(
                faded_resistance(800.0, v, 0.1).0,
                800.0 * (v / 0.1f64).tanh()
            );
        }
        assert_eq!((19.2f64).tanh(), 1.0);
    }

    /// An axle with a drive torque on stiff ground and the vehicle held at standstill:
    /// the explicit step would diverge (eigenvalue ~1e4 1/s), the linearised implicit one
    /// settles to the torque balance T = 2·r·H without oscillating in sign.
    #[test]
    fn wheel_step_is_stable_at_1ms_on_stiff_ground() {
        for terrain in [
            Terrain::Rigid(RigidGround::default()),
            Terrain::Deformable(soils::by_name("chrono_scm_mid").unwrap()),
            Terrain::Deformable(soils::by_name("heavy_clay_25").unwrap()),
        ] {
            let contact = WheelGround::new(&terrain, 0.33, 0.212).contact(3400.0);
            let torque = 600.0;
            let mut w = 0.0;
            let mut prev = 0.0;
            for i in 0..5000 {
                w = wheel_step(w, 0.0, torque, 0.0, &[contact], 0.33, 1.34, 0.1, 1e-3).omega_radps;
                assert!(w.is_finite() && w >= 0.0);
                if i > 2000 {
                    assert!((w - prev).abs() < 1e-6, "settled");
                }
                prev = w;
            }
            let s = regularised_slip(w, 0.33, 0.0, 0.1).slip;
            let h = contact.traction(s).0;
            assert!(
                (2.0 * 0.33 * h - torque).abs() < 1e-3,
                "{terrain:?}: 2·r·H = {} vs {torque}",
                0.66 * h
            );
        }
    }

    #[test]
    fn brake_holds_a_wheel() {
        let contact =
            WheelGround::new(&Terrain::Rigid(RigidGround::default()), 0.33, 0.212).contact(3400.0);
        let mut w = 20.0;
        for _ in 0..1000 {
            w = wheel_step(
                w,
                0.0,
                0.0,
                820.0,
                &[contact, contact],
                0.33,
                1.34,
                0.1,
                1e-3,
            )
            .omega_radps;
        }
        assert_eq!(w, 0.0);
    }
}

#[cfg(test)]
mod properties {
    use super::super::terrain::{Terrain, WheelGround, soils};
    use super::*;
    use proptest::prelude::*;

    proptest! {
        /// Slip stays in [−1, 1] and has the sign of ωr − v; the traction it produces is odd
        /// in the slip and bounded by the soil's limit.
        #[test]
        fn slip_and_traction_are_bounded_and_odd(
            omega in -100.0f64..100.0,
            v in -30.0f64..30.0,
            soil_index in 0usize..18,
            load in 0.0f64..8000.0,
        ) {
            let s = regularised_slip(omega, 0.33, v, 0.1);
            prop_assert!((-1.0..=1.0).contains(&s.slip));
            let rel = omega * 0.33 - v;
            prop_assert!(s.slip * rel >= 0.0);
            let soil = soils::catalog()[soil_index].soil;
            let contact = WheelGround::new(&Terrain::Deformable(soil), 0.33, 0.212).contact(load);
            let (h, dh) = contact.traction(s.slip);
            let (hm, dhm) = contact.traction(-s.slip);
            prop_assert_eq!(h, -hm);
            prop_assert_eq!(dh, dhm);
            prop_assert!(dh >= 0.0);
            let limit = contact.traction(1.0e9).0;
            prop_assert!(h.abs() <= limit + 1e-9);
        }
    }
}
