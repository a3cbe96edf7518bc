//! The backend comparison of a whole run: every RTI QP the configured backend solves is solved
//! again by clarabel to a tight tolerance on the same linearisation and parameters, and the
//! largest |Δu| between the two plans is kept (`ac3 eval --compare-backends`).
//!
//! Why process-wide: the controllers of an evaluation are built deep inside the episode code,
//! and the comparison is a property of the run, not of one controller. It is off unless
//! [`enable`] is called; then every RTI feedback whose plan came from the configured backend
//! (not a fallback solve) also runs [`crate::mpc::Mpc::compare_with_clarabel`], which
//! allocates and takes an interior-point solve: verification only, never in a service. The
//! comparison does not change the controller's plan, its warm start or anything it publishes
//! (clarabel keeps no warm start; the plan is expanded before the reference solve), so a run
//! with the comparison has the trajectories of one without.
//!
//! Why 1e-12 ([`REFERENCE_TOLERANCE`]): clarabel's tolerances are relative to the data, which
//! the slack penalty ρ = 1e3 dominates, so at 1e-10 its own plans are up to ~1e-5 away from
//! its 1e-12 plans on the same QPs (measured over `ac3 eval`: 2.2e-5); such a reference cannot
//! check a 1e-6 bound.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

/// clarabel's tolerance for the reference solves (the controller's clarabel must be built
/// with `sqp_qp_tolerance` at most this, or it stops at its own, looser, tolerance).
pub const REFERENCE_TOLERANCE: f64 = 1e-12;

/// The |Δu| above which a compared QP is counted in [`BackendComparison::above_bound`]
/// (the bound the active-set backend is held to).
pub const DU_BOUND: f64 = 1e-6;

/// The running totals (atomics: the controllers of a run may be on several threads).
struct Totals {
    enabled: AtomicBool,
    tolerance_bits: AtomicU64,
    compared: AtomicU64,
    reference_failed: AtomicU64,
    above_bound: AtomicU64,
    /// The largest |Δu| so far, as `f64` bits: for nonnegative floats the bit patterns order
    /// like the values, so `fetch_max` on the bits is the maximum.
    max_du_bits: AtomicU64,
    sum_du_bits: AtomicU64,
}

impl Totals {
    const fn new() -> Self {
        Self {
            enabled: AtomicBool::new(false),
            tolerance_bits: AtomicU64::new(0),
            compared: AtomicU64::new(0),
            reference_failed: AtomicU64::new(0),
            above_bound: AtomicU64::new(0),
            max_du_bits: AtomicU64::new(0),
            sum_du_bits: AtomicU64::new(0),
        }
    }

    fn enable(&self, tolerance: f64) {
        self.tolerance_bits
            .store(tolerance.to_bits(), Ordering::Relaxed);
        for c in [
            &self.compared,
            &self.reference_failed,
            &self.above_bound,
            &self.max_du_bits,
            &self.sum_du_bits,
        ] {
            c.store(0, Ordering::Relaxed);
        }
        self.enabled.store(true, Ordering::Release);
    }

    fn armed(&self) -> Option<f64> {
        self.enabled
            .load(Ordering::Acquire)
            .then(|| f64::from_bits(self.tolerance_bits.load(Ordering::Relaxed)))
    }

    fn record(&self, du: Option<f64>) {
        let Some(du) = du else {
            self.reference_failed.fetch_add(1, Ordering::Relaxed);
            return;
        };
        // NaN is recorded as infinitely far (it must not pass as agreement).
        let du = if du.is_nan() { f64::INFINITY } else { du.abs() };
        self.compared.fetch_add(1, Ordering::Relaxed);
        if du > DU_BOUND {
            self.above_bound.fetch_add(1, Ordering::Relaxed);
        }
        self.max_du_bits.fetch_max(du.to_bits(), Ordering::Relaxed);
        let _ = self
            .sum_du_bits
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |bits| {
                Some((f64::from_bits(bits) + du).to_bits())
            });
    }

    fn totals(&self) -> Option<BackendComparison> {
        let tolerance = self.armed()?;
        let compared = self.compared.load(Ordering::Relaxed);
        let sum = f64::from_bits(self.sum_du_bits.load(Ordering::Relaxed));
        Some(BackendComparison {
            tolerance,
            compared,
            reference_failed: self.reference_failed.load(Ordering::Relaxed),
            above_bound: self.above_bound.load(Ordering::Relaxed),
            max_du: f64::from_bits(self.max_du_bits.load(Ordering::Relaxed)),
            mean_du: if compared == 0 {
                0.0
            } else {
                sum / compared as f64
            },
        })
    }
}

static TOTALS: Totals = Totals::new();

/// What a comparison run measured, over every controller of the process.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BackendComparison {
    /// clarabel's convergence tolerance for the reference solves.
    pub tolerance: f64,
    /// RTI QPs compared.
    pub compared: u64,
    /// Of those, QPs clarabel did not solve (not compared).
    pub reference_failed: u64,
    /// Compared QPs whose |Δu| exceeds [`DU_BOUND`].
    pub above_bound: u64,
    /// max over the compared QPs of max_i |u_i(backend) − u_i(reference)|.
    pub max_du: f64,
    /// The mean of the per-QP max |Δu|.
    pub mean_du: f64,
}

/// Turns the comparison on for every controller of the process, with clarabel solving to
/// `tolerance`, and clears the totals.
pub fn enable(tolerance: f64) {
    TOTALS.enable(tolerance);
}

/// The reference tolerance if the comparison is on.
pub(crate) fn armed() -> Option<f64> {
    TOTALS.armed()
}

/// Records one comparison (`None`: clarabel failed on the QP).
pub(crate) fn record(du: Option<f64>) {
    TOTALS.record(du);
}

/// The totals since [`enable`], or `None` if the comparison is off.
pub fn totals() -> Option<BackendComparison> {
    TOTALS.totals()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn totals_count_the_bound_the_failures_and_never_pass_a_nan() {
        let t = Totals::new();
        assert_eq!(t.armed(), None);
        t.record(Some(1.0));
        assert_eq!(t.totals(), None, "off until enabled");
        t.enable(1e-12);
        assert_eq!(t.armed(), Some(1e-12));
        for du in [Some(1e-9), Some(3e-7), None, Some(2e-6)] {
            t.record(du);
        }
        let c = t.totals().unwrap();
        assert_eq!((c.compared, c.reference_failed, c.above_bound), (3, 1, 1));
        assert_eq!(c.max_du, 2e-6);
        assert!((c.mean_du - (1e-9 + 3e-7 + 2e-6) / 3.0).abs() < 1e-20);
        t.record(Some(f64::NAN));
        let c = t.totals().unwrap();
        assert_eq!((c.max_du, c.above_bound), (f64::INFINITY, 2));
        // Enabling again starts from zero.
        t.enable(1e-10);
        let c = t.totals().unwrap();
        assert_eq!((c.compared, c.max_du, c.tolerance), (0, 0.0, 1e-10));
    }
}
