//! Bekker–Wong wheel–soil model for a rigid wheel on deformable soil.
//!
//! Formulas (Bekker; Wong, *Theory of Ground Vehicles*, ch. 2), for one wheel with normal load
//! `W` [N], radius `r`, diameter `D = 2r`, width `b`:
//! - static sinkage `z0 = [3W / ((3 − n)(k_c + b·k_phi)·√D)]^(2/(2n+1))`
//! - compaction resistance `R_c = b·(k_c/b + k_phi)·z0^(n+1)/(n+1)`
//! - contact length `l = r·acos(1 − z0/r)`
//! - gross traction (Janosi–Hanamoto shear with Mohr–Coulomb strength) at slip `s`:
//!   `H = (b·l·c + W·tan phi)·[1 − (K/(s·l))·(1 − e^(−s·l/K))]`, odd in `s`.
//!
//! The per-wheel constants that do not depend on the load are folded once into [`BekkerWheel`]
//! so the per-step cost is one `ln`, two `exp`, one `acos` and one `exp` for the traction.

use super::Soil;

/// Static sinkage `z0` [m] of a wheel of radius `radius_m`, width `width_m` under `load_n`.
/// Zero for a non-positive load (wheel off the ground).
pub fn bekker_sinkage(soil: &Soil, radius_m: f64, width_m: f64, load_n: f64) -> f64 {
    if load_n <= 0.0 {
        return 0.0;
    }
    let d = 2.0 * radius_m;
    let base = 3.0 * load_n / ((3.0 - soil.n) * (soil.k_c + width_m * soil.k_phi) * d.sqrt());
    base.powf(2.0 / (2.0 * soil.n + 1.0))
}

/// Compaction resistance `R_c` [N] for a static sinkage `sinkage_m`.
pub fn compaction_resistance(soil: &Soil, width_m: f64, sinkage_m: f64) -> f64 {
    if sinkage_m <= 0.0 {
        return 0.0;
    }
    width_m * (soil.k_c / width_m + soil.k_phi) * sinkage_m.powf(soil.n + 1.0) / (soil.n + 1.0)
}

/// Contact length `l = r·acos(1 − z0/r)` [m]. A sinkage deeper than the radius is clamped to
/// the radius (`l = r·π/2`): the formula has no meaning beyond it.
pub fn contact_length(radius_m: f64, sinkage_m: f64) -> f64 {
    let ratio = (sinkage_m / radius_m).clamp(0.0, 1.0);
    radius_m * (1.0 - ratio).acos()
}

/// Maximum gross traction `b·l·c + W·tan phi` [N] (the shear strength over the contact patch).
pub fn traction_limit(soil: &Soil, width_m: f64, contact_length_m: f64, load_n: f64) -> f64 {
    if load_n <= 0.0 {
        return 0.0;
    }
    width_m * contact_length_m * soil.c_pa + load_n * soil.phi_deg.to_radians().tan()
}

/// Gross traction `H` [N] at slip `slip` (Janosi–Hanamoto); odd in the slip, so braking slip
/// acts symmetrically with the opposite sign.
pub fn janosi_traction(
    soil: &Soil,
    width_m: f64,
    contact_length_m: f64,
    load_n: f64,
    slip: f64,
) -> f64 {
    let h_max = traction_limit(soil, width_m, contact_length_m, load_n);
    janosi(h_max, contact_length_m / soil.k_shear_m, slip).0
}

/// `(H, dH/ds)` for a traction limit `h_max` and `l/K` = `l_over_k`.
///
/// With `x = |s|·l/K`, `H = h_max·sign(s)·g(x)`, `g(x) = 1 − (1 − e^(−x))/x`. For small `x` the
/// series `g ≈ x/2 − x²/6` avoids the 0/0 of the closed form.
#[inline]
pub(crate) fn janosi(h_max: f64, l_over_k: f64, slip: f64) -> (f64, f64) {
    let x = slip.abs() * l_over_k;
    let (g, dg) = if x < 1e-4 {
        (x * (0.5 - x / 6.0), 0.5 - x / 3.0)
    } else {
        let e = (-x).exp();
        let one_minus_e = 1.0 - e;
        (1.0 - one_minus_e / x, (one_minus_e - x * e) / (x * x))
    };
    (h_max * g * slip.signum_or_zero(), h_max * dg * l_over_k)
}

/// Sign with `0 → 0` (`f64::signum` maps `0.0` to `1.0`).
pub(crate) trait SignumOrZero {
    fn signum_or_zero(self) -> f64;
}

impl SignumOrZero for f64 {
    #[inline]
    fn signum_or_zero(self) -> f64 {
        if self > 0.0 {
            1.0
        } else if self < 0.0 {
            -1.0
        } else {
            0.0
        }
    }
}

/// Load-independent constants of one soil under one wheel geometry.
#[derive(Debug, Clone, Copy)]
pub struct BekkerWheel {
    radius_m: f64,
    width_m: f64,
    /// `3 / ((3 − n)(k_c + b·k_phi)·√D)`: `z0 = (W·sinkage_coef)^(sinkage_exp)`.
    sinkage_coef: f64,
    /// `2 / (2n + 1)`.
    sinkage_exp: f64,
    /// `(k_c + b·k_phi)/(n + 1)`: `R_c = resistance_coef·z0^(n+1)`.
    resistance_coef: f64,
    n_plus_1: f64,
    tan_phi: f64,
    width_times_c: f64,
    inv_k_shear: f64,
}

/// What the soil does under one wheel at a given load (independent of slip).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SoilContact {
    pub sinkage_m: f64,
    pub compaction_resistance_n: f64,
    pub contact_length_m: f64,
    /// `b·l·c + W·tan phi` [N].
    pub traction_limit_n: f64,
    /// `l/K` [-], the shape of the traction curve.
    pub l_over_k: f64,
}

impl BekkerWheel {
    pub fn new(soil: &Soil, radius_m: f64, width_m: f64) -> Self {
        let d = 2.0 * radius_m;
        Self {
            radius_m,
            width_m,
            sinkage_coef: 3.0 / ((3.0 - soil.n) * (soil.k_c + width_m * soil.k_phi) * d.sqrt()),
            sinkage_exp: 2.0 / (2.0 * soil.n + 1.0),
            resistance_coef: (soil.k_c + width_m * soil.k_phi) / (soil.n + 1.0),
            n_plus_1: soil.n + 1.0,
            tan_phi: soil.phi_deg.to_radians().tan(),
            width_times_c: width_m * soil.c_pa,
            inv_k_shear: 1.0 / soil.k_shear_m,
        }
    }

    /// Sinkage, resistance, contact length and traction limit at `load_n`.
    #[inline]
    pub fn contact(&self, load_n: f64) -> SoilContact {
        if load_n <= 0.0 {
            return SoilContact::default();
        }
        let ln_base = (load_n * self.sinkage_coef).ln();
        let z0 = (self.sinkage_exp * ln_base).exp();
        let r_c = self.resistance_coef * (self.sinkage_exp * self.n_plus_1 * ln_base).exp();
        let l = contact_length(self.radius_m, z0);
        SoilContact {
            sinkage_m: z0,
            compaction_resistance_n: r_c,
            contact_length_m: l,
            traction_limit_n: self.width_times_c * l + load_n * self.tan_phi,
            l_over_k: l * self.inv_k_shear,
        }
    }

    /// The wheel width this model was built for [m].
    pub fn width_m(&self) -> f64 {
        self.width_m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mid() -> Soil {
        // chrono_scm_mid: n 1.1, k_c 0, k_phi 2e6, c 0, phi 30 deg, K 0.01 m.
        Soil {
            n: 1.1,
            k_c: 0.0,
            k_phi: 2.0e6,
            c_pa: 0.0,
            phi_deg: 30.0,
            k_shear_m: 0.01,
        }
    }

    fn gower() -> Soil {
        Soil {
            n: 0.73,
            k_c: 41.6e3,
            k_phi: 2471e3,
            c_pa: 6.1e3,
            phi_deg: 26.6,
            k_shear_m: 0.02,
        }
    }

    /// Hand computation for chrono_scm_mid, W = 3000 N, r = 0.33, b = 0.212:
    /// b·k_phi = 424 000; 3W = 9000; (3 − n) = 1.9; √0.66 = 0.812404;
    /// base = 9000 / (1.9·424000·0.812404) = 0.0137515; z0 = base^(2/3.2) = 0.0686230 m.
    /// R_c = 424000·z0^2.1/2.1 = 424000·0.00360235/2.1 = 727.33 N.
    /// l = 0.33·acos(1 − 0.0686230/0.33) = 0.33·acos(0.792051) = 0.216689 m.
    #[test]
    fn mid_soil_hand_computed_point() {
        let s = mid();
        let z0 = bekker_sinkage(&s, 0.33, 0.212, 3000.0);
        assert!((z0 - 0.0686230).abs() < 2e-6, "{z0}");
        let rc = compaction_resistance(&s, 0.212, z0);
        assert!((rc - 727.33).abs() < 0.1, "{rc}");
        let l = contact_length(0.33, z0);
        assert!((l - 0.216689).abs() < 2e-5, "{l}");
        // H at s = 0.1: h_max = 3000·tan 30° = 1732.05; x = 0.1·l/K = 2.16689;
        // g = 1 − (1 − e^−x)/x = 0.591365; H = 1024.27 N.
        let h = janosi_traction(&s, 0.212, l, 3000.0, 0.1);
        assert!((h - 1024.27).abs() < 0.1, "{h}");
        let hb = janosi_traction(&s, 0.212, l, 3000.0, -0.1);
        assert_eq!(hb, -h);
    }

    /// Hand computation for north_gower_clayey_loam_46, W = 3360 N:
    /// k_c + b·k_phi = 41600 + 523852 = 565452; (3 − n) = 2.27;
    /// base = 10080 / (2.27·565452·0.812404) = 0.00966645; z0 = base^(2/2.46) = 0.0230147 m.
    #[test]
    fn clay_loam_hand_computed_point() {
        let s = gower();
        let z0 = bekker_sinkage(&s, 0.33, 0.212, 3360.0);
        assert!((z0 - 0.0230147).abs() < 2e-6, "{z0}");
        // R_c = 565452·z0^1.73/1.73; z0^1.73 = 0.00146646 → 479.31 N.
        let rc = compaction_resistance(&s, 0.212, z0);
        assert!((rc - 479.31).abs() < 0.05, "{rc}");
        // cohesion term: b·l·c with l = 0.33·acos(1 − 0.0697415) = 0.123974 m
        let l = contact_length(0.33, z0);
        let limit = traction_limit(&s, 0.212, l, 3360.0);
        let expect = 0.212 * l * 6100.0 + 3360.0 * 26.6f64.to_radians().tan();
        assert!((limit - expect).abs() < 1e-9);
        assert!((l - 0.123974).abs() < 2e-5, "{l}");
    }

    #[test]
    fn folded_constants_match_the_formulas() {
        for s in [mid(), gower()] {
            let w = BekkerWheel::new(&s, 0.33, 0.212);
            for load in [10.0, 500.0, 2661.0, 4059.0, 9000.0] {
                let c = w.contact(load);
                let z0 = bekker_sinkage(&s, 0.33, 0.212, load);
                assert!((c.sinkage_m - z0).abs() <= 1e-12 * z0.max(1.0));
                let rc = compaction_resistance(&s, 0.212, z0);
                assert!((c.compaction_resistance_n - rc).abs() <= 1e-9 * rc.max(1.0));
                assert!((c.contact_length_m - contact_length(0.33, z0)).abs() < 1e-12);
            }
            assert_eq!(w.contact(0.0), SoilContact::default());
        }
    }

    #[test]
    fn traction_curve_is_smooth_and_bounded() {
        let (h0, d0) = janosi(1000.0, 20.0, 0.0);
        assert_eq!(h0, 0.0);
        assert!((d0 - 1000.0 * 0.5 * 20.0).abs() < 1e-9);
        let mut prev = 0.0;
        for i in 1..=1000 {
            let s = i as f64 * 1e-3;
            let (h, dh) = janosi(1000.0, 20.0, s);
            assert!(h > prev && h < 1000.0 && dh > 0.0);
            // analytic derivative against a central difference
            let eps = 1e-7;
            let fd =
                (janosi(1000.0, 20.0, s + eps).0 - janosi(1000.0, 20.0, s - eps).0) / (2.0 * eps);
            assert!(
                (fd - dh).abs() < 1e-3 * dh.max(1.0),
                "s={s} fd={fd} dh={dh}"
            );
            prev = h;
        }
        // continuity across the series/closed-form switch at x = 1e-4
        let a = janosi(1000.0, 1.0, 0.99999e-4).0;
        let b = janosi(1000.0, 1.0, 1.00001e-4).0;
        assert!((a - b).abs() < 1e-6);
    }

    #[test]
    fn sinkage_deeper_than_radius_is_clamped() {
        assert!((contact_length(0.33, 1.0) - 0.33 * std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert_eq!(bekker_sinkage(&mid(), 0.33, 0.212, 0.0), 0.0);
    }
}
