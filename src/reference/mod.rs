//! Reference speed profiles over travelled distance.
//!
//! The paper's scenarios are courses of fixed length with a constant (C) or varying (V) reference
//! speed, and training uses seeded random smooth profiles. All of them are a function of the
//! distance travelled along the path, `v_ref(s)`, so that a slow controller sees the same
//! reference at the same place as a fast one.
//!
//! Lookups do not allocate: [`SpeedProfile::speed_at`] is a binary search over the knots, and
//! [`SpeedProfile::fill_horizon`] writes the MPC's per-stage reference into a caller's buffer.

use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;

use crate::config::{Check, ConfigError, Validate};

/// How speeds between two knots are interpolated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Interpolation {
    /// Straight lines between knots (tables from CSV files).
    Linear,
    /// Cosine easing between knots: continuous slope (zero at each knot), so the reference has
    /// no acceleration steps.
    Smooth,
}

/// A reference speed as a function of distance travelled [m → m/s].
/// Largest |distance| of a profile knot, m: the 100 km course bound of `scenarios.toml`.
pub const PROFILE_MAX_DISTANCE_M: f64 = 100_000.0;

/// Most knots a profile may have: one every 0.1 m over the longest course.
pub const MAX_PROFILE_KNOTS: usize = 1_000_000;

#[derive(Debug, Clone, PartialEq)]
pub enum SpeedProfile {
    /// The same speed everywhere.
    Constant { speed_mps: f64 },
    /// Knots `(distance_m[i], speed_mps[i])` with strictly increasing distances; the speed is
    /// held constant before the first and after the last knot.
    Table {
        distance_m: Vec<f64>,
        speed_mps: Vec<f64>,
        interpolation: Interpolation,
    },
}

/// Settings of [`SpeedProfile::random_smooth`] (the training profiles).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RandomProfileSettings {
    /// Course length covered by knots [m].
    pub length_m: f64,
    /// Distance between knots [m].
    pub knot_spacing_m: f64,
    /// Lowest reference speed [m/s].
    pub min_speed_mps: f64,
    /// Highest reference speed [m/s].
    pub max_speed_mps: f64,
    /// Largest |dv/dt| the reference may ask for between knots, assuming it is tracked
    /// [m/s²]; keeps profiles within the vehicle's limits.
    pub max_accel_mps2: f64,
}

impl Validate for RandomProfileSettings {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        check.positive("length_m", self.length_m)?;
        check.range(
            "knot_spacing_m",
            self.knot_spacing_m,
            1.0,
            self.length_m.max(1.0),
        )?;
        check.range("min_speed_mps", self.min_speed_mps, 0.0, 40.0)?;
        check.range(
            "max_speed_mps",
            self.max_speed_mps,
            self.min_speed_mps,
            40.0,
        )?;
        check.positive("max_accel_mps2", self.max_accel_mps2)
    }
}

impl SpeedProfile {
    /// The reference speed at `distance_m` along the course.
    pub fn speed_at(&self, distance_m: f64) -> f64 {
        match self {
            SpeedProfile::Constant { speed_mps } => *speed_mps,
            SpeedProfile::Table {
                distance_m: d,
                speed_mps: v,
                interpolation,
            } => {
                let last = d.len() - 1;
                // NaN holds the first knot too: it would otherwise fall through to the knot
                // search with no knot at or below it (an index underflow).
                if distance_m.is_nan() || distance_m <= d[0] {
                    return v[0];
                }
                if distance_m >= d[last] {
                    return v[last];
                }
                // First knot strictly greater than distance_m; 1 <= hi <= last here.
                let hi = d.partition_point(|&x| x <= distance_m);
                let lo = hi - 1;
                let t = (distance_m - d[lo]) / (d[hi] - d[lo]);
                let w = match interpolation {
                    Interpolation::Linear => t,
                    Interpolation::Smooth => 0.5 - 0.5 * (std::f64::consts::PI * t).cos(),
                };
                v[lo] + w * (v[hi] - v[lo])
            }
        }
    }

    /// Fills `out[k]` with the reference at stage k of a horizon that starts at `distance_m` and
    /// advances by `ts_s` per stage at the reference speed itself (`s_{k+1} = s_k + v_ref(s_k)·ts`).
    /// Advancing at the reference rather than the measured speed keeps the horizon's reference
    /// independent of the tracking error.
    pub fn fill_horizon(&self, distance_m: f64, ts_s: f64, out: &mut [f64]) {
        let mut s = distance_m;
        for slot in out.iter_mut() {
            let v = self.speed_at(s);
            *slot = v;
            s += v * ts_s;
        }
    }

    /// The highest reference speed anywhere on the profile [m/s].
    pub fn max_speed_mps(&self) -> f64 {
        match self {
            SpeedProfile::Constant { speed_mps } => *speed_mps,
            SpeedProfile::Table { speed_mps, .. } => speed_mps.iter().copied().fold(0.0, f64::max),
        }
    }

    /// A table profile, checked: at least one knot, equal lengths, strictly increasing finite
    /// distances, finite non-negative speeds. `check` names the source in errors.
    pub fn table(
        distance_m: Vec<f64>,
        speed_mps: Vec<f64>,
        interpolation: Interpolation,
        check: &Check<'_>,
    ) -> Result<Self, ConfigError> {
        if distance_m.is_empty() {
            return Err(check.invalid("distance_m", "a profile needs at least one knot"));
        }
        if distance_m.len() > MAX_PROFILE_KNOTS {
            return Err(check.invalid(
                "distance_m",
                format!(
                    "{} knots: at most {MAX_PROFILE_KNOTS} are allowed",
                    distance_m.len()
                ),
            ));
        }
        if distance_m.len() != speed_mps.len() {
            return Err(check.invalid(
                "speed_mps",
                format!(
                    "{} speeds for {} distances: lengths must match",
                    speed_mps.len(),
                    distance_m.len()
                ),
            ));
        }
        for (i, (&d, &v)) in distance_m.iter().zip(&speed_mps).enumerate() {
            // The course bound of scenarios.toml: a profile cannot outlast any course.
            check.range(
                &format!("distance_m[{i}]"),
                d,
                -PROFILE_MAX_DISTANCE_M,
                PROFILE_MAX_DISTANCE_M,
            )?;
            check.range(&format!("speed_mps[{i}]"), v, 0.0, 40.0)?;
            if i > 0 && d <= distance_m[i - 1] {
                return Err(check.invalid(
                    &format!("distance_m[{i}]"),
                    format!(
                        "{d} must be greater than the previous knot {}",
                        distance_m[i - 1]
                    ),
                ));
            }
        }
        Ok(SpeedProfile::Table {
            distance_m,
            speed_mps,
            interpolation,
        })
    }

    /// Parses a CSV of `distance_m,speed_mps` rows (an optional header line, `#` comments) into
    /// a linearly interpolated table. Errors name `file` and the line.
    pub fn from_csv(text: &str, file: &Path) -> Result<Self, ConfigError> {
        let check = Check::new(file);
        let mut distance = Vec::new();
        let mut speed = Vec::new();
        for (index, raw) in text.lines().enumerate() {
            let line = raw.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let field = format!("line {}", index + 1);
            let mut cols = line.split(',').map(str::trim);
            let (Some(a), Some(b), None) = (cols.next(), cols.next(), cols.next()) else {
                return Err(check.invalid(&field, "expected two columns: distance_m,speed_mps"));
            };
            match (a.parse::<f64>(), b.parse::<f64>()) {
                (Ok(d), Ok(v)) => {
                    distance.push(d);
                    speed.push(v);
                }
                // A non-numeric first row is the header.
                _ if distance.is_empty() && a.parse::<f64>().is_err() => {}
                _ => return Err(check.invalid(&field, format!("`{line}` is not two numbers"))),
            }
        }
        Self::table(distance, speed, Interpolation::Linear, &check)
    }

    /// Loads a CSV profile file (see [`SpeedProfile::from_csv`]).
    pub fn load_csv(path: &Path) -> Result<Self, ConfigError> {
        let text = crate::config::read_bounded(path, crate::config::MAX_INPUT_BYTES)?;
        Self::from_csv(&text, path)
    }

    /// A seeded random smooth profile: knots every `knot_spacing_m` with speeds drawn uniformly
    /// in `[min_speed_mps, max_speed_mps]`, each limited so that reaching it from the previous
    /// knot needs at most `max_accel_mps2` (|v₁² − v₀²| ≤ 2·a·Δs), joined by cosine easing.
    pub fn random_smooth(seed: u64, settings: &RandomProfileSettings) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let knots = (settings.length_m / settings.knot_spacing_m).ceil() as usize + 1;
        let mut distance = Vec::with_capacity(knots);
        let mut speed = Vec::with_capacity(knots);
        let (lo, hi) = (settings.min_speed_mps, settings.max_speed_mps);
        let reach = 2.0 * settings.max_accel_mps2 * settings.knot_spacing_m;
        let mut v = rng.random_range(lo..=hi);
        for k in 0..knots {
            if k > 0 {
                let target: f64 = rng.random_range(lo..=hi);
                let v_up = (v * v + reach).sqrt();
                let v_down = (v * v - reach).max(0.0).sqrt();
                v = target.clamp(v_down, v_up).clamp(lo, hi);
            }
            distance.push(k as f64 * settings.knot_spacing_m);
            speed.push(v);
        }
        SpeedProfile::Table {
            distance_m: distance,
            speed_mps: speed,
            interpolation: Interpolation::Smooth,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check() -> Check<'static> {
        Check::new(Path::new("p.csv"))
    }

    #[test]
    fn profiles_beyond_the_course_bound_are_refused() {
        // Regression: a valid 3-million-knot profile bypassed the 100 km course bound.
        let e = SpeedProfile::table(
            vec![0.0, 150_000.0],
            vec![1.0, 1.0],
            Interpolation::Linear,
            &check(),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("distance_m[1] = 150000"), "{e}");
        let n = MAX_PROFILE_KNOTS + 1;
        let e = SpeedProfile::table(
            (0..n).map(|i| i as f64 * 0.05).collect(),
            vec![1.0; n],
            Interpolation::Linear,
            &check(),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("at most 1000000"), "{e}");
    }

    #[test]
    fn linear_table_interpolates_and_holds_the_ends() {
        let p = SpeedProfile::table(
            vec![0.0, 10.0, 20.0],
            vec![2.0, 4.0, 0.0],
            Interpolation::Linear,
            &check(),
        )
        .unwrap();
        assert_eq!(p.speed_at(-5.0), 2.0);
        assert_eq!(p.speed_at(5.0), 3.0);
        assert_eq!(p.speed_at(10.0), 4.0);
        assert_eq!(p.speed_at(15.0), 2.0);
        assert_eq!(p.speed_at(99.0), 0.0);
    }

    #[test]
    fn smooth_table_eases_between_knots() {
        let p = SpeedProfile::table(
            vec![0.0, 10.0],
            vec![2.0, 4.0],
            Interpolation::Smooth,
            &check(),
        )
        .unwrap();
        assert!((p.speed_at(5.0) - 3.0).abs() < 1e-12);
        // Slower than linear near the first knot: zero slope there.
        assert!(p.speed_at(1.0) < 2.2);
    }

    #[test]
    fn horizon_advances_at_the_reference_speed() {
        let p = SpeedProfile::table(
            vec![0.0, 1.0],
            vec![10.0, 10.0],
            Interpolation::Linear,
            &check(),
        )
        .unwrap();
        let mut out = [0.0; 4];
        p.fill_horizon(0.0, 0.1, &mut out);
        assert_eq!(out, [10.0; 4]);
        let ramp = SpeedProfile::table(
            vec![0.0, 100.0],
            vec![0.0, 10.0],
            Interpolation::Linear,
            &check(),
        )
        .unwrap();
        ramp.fill_horizon(50.0, 1.0, &mut out);
        assert_eq!(out[0], 5.0);
        assert_eq!(out[1], 5.5); // at 55 m
    }

    #[test]
    fn csv_parses_with_header_and_rejects_bad_rows() {
        let p = SpeedProfile::from_csv(
            "distance_m,speed_mps\n0,1\n# c\n10, 3\n",
            Path::new("p.csv"),
        )
        .unwrap();
        assert_eq!(p.speed_at(5.0), 2.0);
        let e = SpeedProfile::from_csv("0,1\n5,x\n", Path::new("p.csv"))
            .unwrap_err()
            .to_string();
        assert_eq!(e, "p.csv: line 2: `5,x` is not two numbers");
        let e = SpeedProfile::from_csv("0,1\n0,2\n", Path::new("p.csv"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("distance_m[1]") && e.contains("greater"), "{e}");
        let e = SpeedProfile::from_csv("0,-1\n", Path::new("p.csv"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("speed_mps[0] = -1 is out of range"), "{e}");
        let e = SpeedProfile::from_csv("d,v\n", Path::new("p.csv"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("at least one knot"), "{e}");
    }

    #[test]
    fn random_profiles_are_seeded_bounded_and_feasible() {
        let s = RandomProfileSettings {
            length_m: 300.0,
            knot_spacing_m: 25.0,
            min_speed_mps: 2.0,
            max_speed_mps: 12.0,
            max_accel_mps2: 1.5,
        };
        let a = SpeedProfile::random_smooth(7, &s);
        assert_eq!(a, SpeedProfile::random_smooth(7, &s));
        assert_ne!(a, SpeedProfile::random_smooth(8, &s));
        let SpeedProfile::Table {
            distance_m,
            speed_mps,
            ..
        } = &a
        else {
            panic!("table expected")
        };
        assert!(*distance_m.last().unwrap() >= 300.0);
        for w in speed_mps.windows(2) {
            assert!((w[1] * w[1] - w[0] * w[0]).abs() <= 2.0 * 1.5 * 25.0 + 1e-9);
        }
        assert!(speed_mps.iter().all(|v| (2.0..=12.0).contains(v)));
    }

    #[test]
    fn nan_distance_holds_the_first_knot() {
        // Regression: NaN compared false everywhere and underflowed the knot index (a panic).
        for n in [1usize, 2, 5] {
            let d: Vec<f64> = (0..n).map(|i| i as f64 * 10.0).collect();
            let v: Vec<f64> = (0..n).map(|i| 1.0 + i as f64).collect();
            let p = SpeedProfile::table(d, v, Interpolation::Smooth, &Check::new(Path::new("t")))
                .unwrap();
            assert_eq!(p.speed_at(f64::NAN), 1.0);
            assert_eq!(p.speed_at(f64::INFINITY), n as f64);
            assert_eq!(p.speed_at(f64::NEG_INFINITY), 1.0);
        }
    }
}
