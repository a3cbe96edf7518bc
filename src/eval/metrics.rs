//! The paper's metrics and the settled-tracking metrics, accumulated step by step without
//! allocation.
//!
//! With e_i = v_i − v_ref,i the speed error after control step i (i = 0 … n − 1):
//! - δV_rms = sqrt(mean_i e_i²) over the control steps of the whole course [m/s] (the paper's).
//! - Average jerk = mean_i |a_i − a_{i−1}| / Ts [m/s³], with a_i the vehicle's mean longitudinal
//!   acceleration over control step i (so the first step contributes no jerk sample) (the
//!   paper's).
//! - Start i₀: the first step with |e_i| ≤ [`SETTLED_TOLERANCE_MPS`]; none if that never
//!   happens.
//! - Settled δV_rms = sqrt(mean e_i²) and settled bias = mean e_i over i₀ ≤ i < n, or over the
//!   whole course when there is no i₀ [m/s]. Every controller here starts from rest at full
//!   throttle, and that start fixes the whole-course δV_rms of any of them to within about 1 %;
//!   the settled figures measure the tracking a compensation can change. The bias's sign tells a
//!   lag (< 0: slower than the reference) from an overshoot (> 0).

/// |v − v_ref| at or below which the start is over [m/s].
pub const SETTLED_TOLERANCE_MPS: f64 = 0.5;

/// Running whole-course and settled metrics of one episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackingMetrics {
    control_period_s: f64,
    steps: u64,
    sum_sq_error: f64,
    sum_error: f64,
    jerk_samples: u64,
    sum_abs_jerk: f64,
    last_accel_mps2: Option<f64>,
    /// i₀, once reached.
    start_step: Option<u64>,
    /// Σ e², Σ e over the steps from i₀ on.
    settled_sum_sq_error: f64,
    settled_sum_error: f64,
}

impl TrackingMetrics {
    /// Metrics for a loop with control period `control_period_s` [s].
    pub fn new(control_period_s: f64) -> Self {
        Self {
            control_period_s,
            steps: 0,
            sum_sq_error: 0.0,
            sum_error: 0.0,
            jerk_samples: 0,
            sum_abs_jerk: 0.0,
            last_accel_mps2: None,
            start_step: None,
            settled_sum_sq_error: 0.0,
            settled_sum_error: 0.0,
        }
    }

    /// Adds control step i: speed v_i and reference v_ref,i [m/s], mean acceleration a_i [m/s²].
    pub fn push(&mut self, speed_mps: f64, reference_mps: f64, accel_mps2: f64) {
        let e = speed_mps - reference_mps;
        if self.start_step.is_none() && e.abs() <= SETTLED_TOLERANCE_MPS {
            self.start_step = Some(self.steps);
        }
        if self.start_step.is_some() {
            self.settled_sum_sq_error += e * e;
            self.settled_sum_error += e;
        }
        self.sum_sq_error += e * e;
        self.sum_error += e;
        self.steps += 1;
        if let Some(prev) = self.last_accel_mps2 {
            self.sum_abs_jerk += (accel_mps2 - prev).abs() / self.control_period_s;
            self.jerk_samples += 1;
        }
        self.last_accel_mps2 = Some(accel_mps2);
    }

    /// Control steps pushed so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// δV_rms [m/s]; 0 before any step.
    pub fn rms_mps(&self) -> f64 {
        if self.steps == 0 {
            0.0
        } else {
            (self.sum_sq_error / self.steps as f64).sqrt()
        }
    }

    /// Average jerk [m/s³]; 0 before two steps.
    pub fn jerk_mps3(&self) -> f64 {
        if self.jerk_samples == 0 {
            0.0
        } else {
            self.sum_abs_jerk / self.jerk_samples as f64
        }
    }

    /// i₀: the steps before the first one within [`SETTLED_TOLERANCE_MPS`] of the reference
    /// (0: the first step already was); `None` while (or if) no step has been.
    pub fn start_steps(&self) -> Option<u64> {
        self.start_step
    }

    /// Steps the settled figures average over: from i₀ on, or all of them without an i₀.
    pub fn settled_steps(&self) -> u64 {
        match self.start_step {
            Some(i0) => self.steps - i0,
            None => self.steps,
        }
    }

    /// (Σ e², Σ e) over the settled steps.
    fn settled_sums(&self) -> (f64, f64) {
        match self.start_step {
            Some(_) => (self.settled_sum_sq_error, self.settled_sum_error),
            None => (self.sum_sq_error, self.sum_error),
        }
    }

    /// Settled δV_rms [m/s]: the RMS of v − v_ref from i₀ on (the whole course without an i₀);
    /// 0 before any step.
    pub fn settled_rms_mps(&self) -> f64 {
        let n = self.settled_steps();
        if n == 0 {
            0.0
        } else {
            (self.settled_sums().0 / n as f64).sqrt()
        }
    }

    /// Settled bias [m/s]: the mean of v − v_ref over the same steps as
    /// [`Self::settled_rms_mps`] (< 0: lag, > 0: overshoot); 0 before any step.
    pub fn settled_bias_mps(&self) -> f64 {
        let n = self.settled_steps();
        if n == 0 {
            0.0
        } else {
            self.settled_sums().1 / n as f64
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn metrics_match_hand_computation() {
        let mut m = TrackingMetrics::new(0.1);
        m.push(1.0, 2.0, 0.0); // e = -1
        m.push(2.0, 2.0, 0.5); // e = 0, jerk 5
        m.push(5.0, 2.0, 0.3); // e = 3, jerk 2
        assert_eq!(m.steps(), 3);
        assert!(close(m.rms_mps(), (10.0f64 / 3.0).sqrt()));
        assert!(close(m.jerk_mps3(), 3.5));
        // i0 = 1 (e = 0); settled over e = 0, 3.
        assert_eq!(m.start_steps(), Some(1));
        assert_eq!(m.settled_steps(), 2);
        assert!(close(m.settled_rms_mps(), (9.0f64 / 2.0).sqrt()));
        assert!(close(m.settled_bias_mps(), 1.5));
    }

    #[test]
    fn empty_metrics_are_zero() {
        let m = TrackingMetrics::new(0.1);
        assert_eq!((m.rms_mps(), m.jerk_mps3()), (0.0, 0.0));
        assert_eq!((m.settled_rms_mps(), m.settled_bias_mps()), (0.0, 0.0));
        assert_eq!((m.start_steps(), m.settled_steps()), (None, 0));
    }

    /// A start from rest against 8 m/s that never comes within 0.5 m/s: the settled figures are
    /// the whole course's.
    #[test]
    fn start_never_reached_settles_over_the_whole_course() {
        let mut m = TrackingMetrics::new(0.1);
        let speeds = [0.0, 2.0, 4.0, 6.0, 7.0, 7.4, 7.49];
        for v in speeds {
            m.push(v, 8.0, 1.0);
        }
        assert_eq!(m.start_steps(), None);
        assert_eq!(m.settled_steps(), speeds.len() as u64);
        assert_eq!(m.settled_rms_mps(), m.rms_mps());
        let mean: f64 = speeds.iter().map(|v| v - 8.0).sum::<f64>() / speeds.len() as f64;
        assert!(close(m.settled_bias_mps(), mean));
        assert!(m.settled_bias_mps() < 0.0);
    }

    /// Within the tolerance from the first step (the bound itself counts as reached): the
    /// settled figures are the whole course's, and i0 = 0 tells it apart from "never".
    #[test]
    fn start_reached_at_once_settles_from_step_zero() {
        let mut m = TrackingMetrics::new(0.1);
        for (v, r) in [(7.5, 8.0), (8.2, 8.0), (9.0, 8.0), (8.0, 8.0)] {
            m.push(v, r, 0.0);
        }
        assert_eq!(m.start_steps(), Some(0));
        assert_eq!(m.settled_steps(), 4);
        assert!(close(m.settled_rms_mps(), m.rms_mps()));
        assert!(close(
            m.settled_rms_mps(),
            ((0.25f64 + 0.04 + 1.0) / 4.0).sqrt()
        ));
        assert!(close(m.settled_bias_mps(), (-0.5 + 0.2 + 1.0) / 4.0));
    }

    /// The start is excluded from the settled figures, and leaving the tolerance again later
    /// still counts (i0 is the first entry, not the last).
    #[test]
    fn settled_figures_start_at_the_first_entry() {
        let mut m = TrackingMetrics::new(0.1);
        for v in [0.0, 4.0, 7.6, 8.1, 9.0, 8.0] {
            m.push(v, 8.0, 0.0);
        }
        assert_eq!(m.start_steps(), Some(2));
        let settled = [-0.4f64, 0.1, 1.0, 0.0];
        let rms = (settled.iter().map(|e| e * e).sum::<f64>() / 4.0).sqrt();
        assert!(close(m.settled_rms_mps(), rms));
        assert!(close(m.settled_bias_mps(), 0.7 / 4.0));
        assert!(m.settled_rms_mps() < m.rms_mps());
    }

    /// Lag gives a negative bias, overshoot a positive one, the same settled RMS.
    #[test]
    fn bias_sign_tells_lag_from_overshoot() {
        let run = |offset: f64| {
            let mut m = TrackingMetrics::new(0.1);
            m.push(0.0, 8.0, 3.0); // the start, excluded
            for i in 0..50 {
                let r = 8.0 + 0.01 * i as f64;
                m.push(r + offset, r, 0.0);
            }
            m
        };
        let lag = run(-0.2);
        let over = run(0.2);
        assert_eq!((lag.start_steps(), over.start_steps()), (Some(1), Some(1)));
        assert!((lag.settled_bias_mps() + 0.2).abs() < 1e-9);
        assert!((over.settled_bias_mps() - 0.2).abs() < 1e-9);
        assert!((lag.settled_rms_mps() - 0.2).abs() < 1e-9);
        assert!((over.settled_rms_mps() - 0.2).abs() < 1e-9);
    }
}
