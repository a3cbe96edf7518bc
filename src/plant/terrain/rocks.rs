//! Seeded rocks: smooth bumps along the path that change the grade under the vehicle and so
//! the axle loads (terrain T2).
//!
//! The course from `start_m` on is cut into cells of length `spacing_m`; each cell holds one
//! raised-cosine bump of length `length_m` at a random position inside the cell and a random
//! height in `[min_height_fraction, 1]·amplitude_m`. One bump per cell makes the height lookup
//! O(1) with no search, so the per-step cost does not depend on the course length. The cells
//! are generated once for `course_length_m` and repeat beyond it.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;

use crate::config::{Check, ConfigError, Validate};

/// Rock field settings (`[<preset>.rocks]` in `terrains.toml`).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RockSettings {
    /// Seed of the bump positions and heights.
    pub seed: u64,
    /// Path distance where the rock field begins [m] (flat ground before it).
    pub start_m: f64,
    /// Length of one cell, i.e. the mean distance between bumps [m].
    pub spacing_m: f64,
    /// Length of one bump along the path [m]; at most `spacing_m`.
    pub length_m: f64,
    /// Largest bump height [m].
    pub amplitude_m: f64,
    /// Smallest bump height as a fraction of `amplitude_m` [-].
    pub min_height_fraction: f64,
    /// Length of the generated field before it repeats [m].
    pub course_length_m: f64,
}

impl Validate for RockSettings {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        check.non_negative("start_m", self.start_m)?;
        check.range("spacing_m", self.spacing_m, 0.05, 1000.0)?;
        check.range("length_m", self.length_m, 0.01, self.spacing_m)?;
        check.range("amplitude_m", self.amplitude_m, 0.0, 0.5)?;
        check.range("min_height_fraction", self.min_height_fraction, 0.0, 1.0)?;
        check.range(
            "course_length_m",
            self.course_length_m,
            self.spacing_m,
            1.0e6,
        )?;
        let cells = (self.course_length_m / self.spacing_m).ceil();
        if cells > 1.0e6 {
            return Err(check.invalid(
                "course_length_m",
                format!("{cells} cells of spacing_m: at most 1e6"),
            ));
        }
        Ok(())
    }
}

/// One generated rock field.
#[derive(Debug, Clone, PartialEq)]
pub struct Rocks {
    settings: RockSettings,
    /// Bump centre offset inside each cell [m].
    centre_m: Vec<f64>,
    /// Bump height [m].
    height_m: Vec<f64>,
}

impl Rocks {
    /// Generates the field (allocates; call at construction time only).
    pub fn generate(settings: RockSettings) -> Self {
        let cells = ((settings.course_length_m / settings.spacing_m).ceil() as usize).max(1);
        let mut rng = ChaCha8Rng::seed_from_u64(settings.seed);
        let half = 0.5 * settings.length_m;
        let mut centre_m = Vec::with_capacity(cells);
        let mut height_m = Vec::with_capacity(cells);
        for _ in 0..cells {
            let free = settings.spacing_m - settings.length_m;
            centre_m.push(half + free * rng.random::<f64>());
            let f = settings.min_height_fraction
                + (1.0 - settings.min_height_fraction) * rng.random::<f64>();
            height_m.push(settings.amplitude_m * f);
        }
        Self {
            settings,
            centre_m,
            height_m,
        }
    }

    pub fn settings(&self) -> &RockSettings {
        &self.settings
    }

    /// Ground height [m] at path distance `distance_m`.
    #[inline]
    pub fn height_m(&self, distance_m: f64) -> f64 {
        let s = &self.settings;
        let rel = distance_m - s.start_m;
        // Non-finite distances (NaN, or infinity, whose offset inside a cell is NaN) are flat.
        if !rel.is_finite() || rel < 0.0 {
            return 0.0;
        }
        let cell_f = (rel / s.spacing_m).floor();
        let offset = rel - cell_f * s.spacing_m;
        let cells = self.centre_m.len();
        // `rel` is finite and non-negative, so the cast saturates at worst and the modulo keeps
        // the index in range.
        let cell = (cell_f as u64 % cells as u64) as usize;
        let u = (offset - self.centre_m[cell]) / s.length_m;
        if u.abs() >= 0.5 {
            0.0
        } else {
            self.height_m[cell] * 0.5 * (1.0 + (std::f64::consts::TAU * u).cos())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings() -> RockSettings {
        RockSettings {
            seed: 3,
            start_m: 5.0,
            spacing_m: 4.0,
            length_m: 1.0,
            amplitude_m: 0.1,
            min_height_fraction: 0.5,
            course_length_m: 400.0,
        }
    }

    #[test]
    fn non_finite_distances_are_flat() {
        // Regression: +inf gave a NaN offset inside the cell and a NaN height.
        let r = Rocks::generate(settings());
        for d in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            assert_eq!(r.height_m(d), 0.0, "{d}");
        }
    }

    #[test]
    fn flat_before_start_and_bounded_after() {
        let r = Rocks::generate(settings());
        assert_eq!(r.height_m(-3.0), 0.0);
        assert_eq!(r.height_m(4.99), 0.0);
        let mut max: f64 = 0.0;
        let mut bumps = 0;
        let mut prev = 0.0;
        for i in 0..40_000 {
            let h = r.height_m(5.0 + i as f64 * 0.01);
            assert!((0.0..=0.1).contains(&h));
            if h > 0.0 && prev == 0.0 {
                bumps += 1;
            }
            prev = h;
            max = max.max(h);
        }
        assert_eq!(bumps, 100, "one bump per 4 m cell over 400 m");
        assert!(max > 0.05);
        // periodic beyond the course
        assert!((r.height_m(7.3) - r.height_m(407.3)).abs() < 1e-12);
    }

    #[test]
    fn same_seed_same_field_other_seed_other_field() {
        let a = Rocks::generate(settings());
        let b = Rocks::generate(settings());
        assert_eq!(a, b);
        let c = Rocks::generate(RockSettings {
            seed: 4,
            ..settings()
        });
        assert_ne!(a, c);
    }

    #[test]
    fn bump_shape_is_a_raised_cosine() {
        let r = Rocks::generate(settings());
        let c = 5.0 + r.centre_m[0];
        assert!((r.height_m(c) - r.height_m[0]).abs() < 1e-12);
        assert!((r.height_m(c + 0.25) - 0.5 * r.height_m[0]).abs() < 1e-12);
        assert!(r.height_m(c + 0.5) < 1e-12);
    }
}
