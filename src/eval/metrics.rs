//! The paper's metrics, accumulated step by step without allocation.
//!
//! - δV_rms = sqrt(mean_i (v_i − v_ref,i)²) over the control steps of the whole course [m/s].
//! - Average jerk = mean_i |a_i − a_{i−1}| / Ts [m/s³], with a_i the vehicle's mean longitudinal
//!   acceleration over control step i (so the first step contributes no jerk sample).

/// Running δV_rms and average jerk of one episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackingMetrics {
    control_period_s: f64,
    steps: u64,
    sum_sq_error: f64,
    jerk_samples: u64,
    sum_abs_jerk: f64,
    last_accel_mps2: Option<f64>,
}

impl TrackingMetrics {
    /// Metrics for a loop with control period `control_period_s` [s].
    pub fn new(control_period_s: f64) -> Self {
        Self {
            control_period_s,
            steps: 0,
            sum_sq_error: 0.0,
            jerk_samples: 0,
            sum_abs_jerk: 0.0,
            last_accel_mps2: None,
        }
    }

    /// Adds control step i: speed v_i and reference v_ref,i [m/s], mean acceleration a_i [m/s²].
    pub fn push(&mut self, speed_mps: f64, reference_mps: f64, accel_mps2: f64) {
        let e = speed_mps - reference_mps;
        self.sum_sq_error += e * e;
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
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metrics_match_hand_computation() {
        let mut m = TrackingMetrics::new(0.1);
        m.push(1.0, 2.0, 0.0); // e = -1
        m.push(2.0, 2.0, 0.5); // e = 0, jerk 5
        m.push(5.0, 2.0, 0.3); // e = 3, jerk 2
        assert_eq!(m.steps(), 3);
        assert!((m.rms_mps() - (10.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert!((m.jerk_mps3() - 3.5).abs() < 1e-12);
    }

    #[test]
    fn empty_metrics_are_zero() {
        let m = TrackingMetrics::new(0.1);
        assert_eq!((m.rms_mps(), m.jerk_mps3()), (0.0, 0.0));
    }
}
