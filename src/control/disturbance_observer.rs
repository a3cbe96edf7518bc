//! A disturbance observer for the offset-free MPC baseline (`mpc_dob`): a two-state Kalman
//! filter of the longitudinal model error d in the MPC's model v̇ = a_gain·(u − d).
//!
//! The MPC predicts with v̇ = a_gain·u (`accel_gain` in `mpc.toml`, fitted on rigid ground). On
//! deformable soil the plant needs more command for the same acceleration, and the MPC keeps a
//! steady lag. The classical remedy is to estimate that error as a constant input disturbance d
//! (in command units, like the agent's a_rl in the cooperative model v̇ = a_gain·(a_mpc − a_rl))
//! and let the MPC compensate it. The observer runs on what the MPC already has each control
//! period: the measured speed and the command it applied.
//!
//! Model over one control period Ts, state x = [v, d]:
//!
//! ```text
//! v_{k+1} = v_k + Ts·a_gain·(u_k − d_k) + w_v     w_v ~ N(0, q_v²)
//! d_{k+1} = d_k                         + w_d     w_d ~ N(0, q_d²)
//! y_k     = v_k + n                               n   ~ N(0, r²)
//! ```
//!
//! q_v covers what the model leaves out of the speed within one period (powertrain lag, bumps),
//! q_d how fast the disturbance itself may drift (a soil change), r the speed sensor. The ratio
//! q_d / r sets how fast d̂ follows a change; q_v / q_d how much of a speed surprise is blamed on
//! d rather than on one-period noise. The filter keeps its 2 × 2 covariance in fixed arrays:
//! [`DisturbanceObserver::update`] is a fixed number of floating-point operations, no allocation,
//! no iteration.
//!
//! This module is pure: it knows nothing of the MPC or of the control step; the caller feeds it
//! and passes d̂ on.

use serde::Deserialize;

use crate::config::{Check, ConfigError, Validate};

/// The observer's noise model (`[mpc_dob]` in `configs/controllers.toml`). Every field has a
/// default, so a file without the table (or with part of it) still loads.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DisturbanceObserverSettings {
    /// q_v: standard deviation of the unmodelled speed change per control period [m/s], in
    /// [0, 10]. Default 0.005 (tuned on T1, docs/controllers.md).
    pub speed_process_noise_mps: f64,
    /// q_d: standard deviation of the disturbance's change per control period [unit command],
    /// in [1e-6, 1]. Must be > 0, or the gain on d decays to 0 and d̂ freezes. Default 0.007
    /// (tuned on T1, docs/controllers.md).
    pub disturbance_process_noise: f64,
    /// r: standard deviation of the speed measurement [m/s], in [1e-4, 10]. A tuning value, not
    /// only the sensor's: it also stands for the plant's fast speed ripple. Default 0.05.
    pub measurement_noise_mps: f64,
    /// d̂ before the first measurement [unit command], in [−1, 1]. Default 0 (the MPC's model is
    /// right).
    pub initial_disturbance: f64,
    /// Standard deviation of the initial d̂ [unit command], in [1e-6, 10]. Default 0.3: about
    /// the largest steady model error of the shipped soils (T1's steady command at 8 m/s is
    /// about 0.3 above rigid ground's).
    pub initial_disturbance_std: f64,
}

impl Default for DisturbanceObserverSettings {
    /// The values tuned on T1 (T1_C, T1_V) for the lowest settled δV_rms of MPC+DOB
    /// (docs/controllers.md). With the shipped `accel_gain` (4.0325) and Ts = 0.1 s the
    /// steady-state filter's error decays with the poles 0.828 ± 0.134i (modulus 0.839) per
    /// period: d̂ is within 1 % of a step change of d after 28 periods (2.8 s) once the filter
    /// has settled, and its steady standard deviation is 0.0175 (unit command) if the noise
    /// model were true. Only the ratios q_v / r and q_d / r matter once the filter has settled.
    fn default() -> Self {
        Self {
            speed_process_noise_mps: 0.005,
            disturbance_process_noise: 0.007,
            measurement_noise_mps: 0.05,
            initial_disturbance: 0.0,
            initial_disturbance_std: 0.3,
        }
    }
}

impl Validate for DisturbanceObserverSettings {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        check.range(
            "speed_process_noise_mps",
            self.speed_process_noise_mps,
            0.0,
            10.0,
        )?;
        check.range(
            "disturbance_process_noise",
            self.disturbance_process_noise,
            1e-6,
            1.0,
        )?;
        check.range(
            "measurement_noise_mps",
            self.measurement_noise_mps,
            1e-4,
            10.0,
        )?;
        check.range("initial_disturbance", self.initial_disturbance, -1.0, 1.0)?;
        check.range(
            "initial_disturbance_std",
            self.initial_disturbance_std,
            1e-6,
            10.0,
        )
    }
}

/// Why an observer could not be built from its model parameters (the settings themselves are
/// checked by [`Validate`] when the file loads).
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum DisturbanceObserverError {
    #[error("disturbance observer: accel_gain = {0} m/s² per unit command must be finite and > 0")]
    AccelGain(f64),
    #[error("disturbance observer: control period = {0} s must be finite and > 0")]
    ControlPeriod(f64),
}

/// The Kalman filter of [v, d]; see the module docs.
#[derive(Debug, Clone, PartialEq)]
pub struct DisturbanceObserver {
    settings: DisturbanceObserverSettings,
    /// Ts·a_gain: the speed change per control period per unit command [m/s].
    speed_per_command_mps: f64,
    /// Estimate [v̂ (m/s), d̂ (unit command)].
    x: [f64; 2],
    /// Its covariance.
    p: [[f64; 2]; 2],
    /// Whether a measurement has initialised v̂ since the last reset.
    started: bool,
}

impl DisturbanceObserver {
    /// An observer for the model v̇ = `accel_gain_mps2`·(u − d) sampled every
    /// `control_period_s`.
    pub fn new(
        settings: &DisturbanceObserverSettings,
        accel_gain_mps2: f64,
        control_period_s: f64,
    ) -> Result<Self, DisturbanceObserverError> {
        if !(accel_gain_mps2.is_finite() && accel_gain_mps2 > 0.0) {
            return Err(DisturbanceObserverError::AccelGain(accel_gain_mps2));
        }
        if !(control_period_s.is_finite() && control_period_s > 0.0) {
            return Err(DisturbanceObserverError::ControlPeriod(control_period_s));
        }
        let mut observer = Self {
            settings: *settings,
            speed_per_command_mps: accel_gain_mps2 * control_period_s,
            x: [0.0; 2],
            p: [[0.0; 2]; 2],
            started: false,
        };
        observer.reset();
        Ok(observer)
    }

    /// Start of an episode: d̂ back to its initial value, v̂ taken from the next measurement.
    pub fn reset(&mut self) {
        let s = &self.settings;
        self.x = [0.0, s.initial_disturbance];
        self.p = [
            [s.measurement_noise_mps.powi(2), 0.0],
            [0.0, s.initial_disturbance_std.powi(2)],
        ];
        self.started = false;
    }

    /// One control period: `measured_speed_mps` is the speed measured now, `applied_command`
    /// the command u (saturated, as the plant got it) applied over the period that just ended.
    /// The first call after [`Self::reset`] only initialises v̂ (no command has acted yet) and
    /// ignores `applied_command`. Returns d̂ [unit command].
    pub fn update(&mut self, measured_speed_mps: f64, applied_command: f64) -> f64 {
        let q_v2 = self.settings.speed_process_noise_mps.powi(2);
        let q_d2 = self.settings.disturbance_process_noise.powi(2);
        let r2 = self.settings.measurement_noise_mps.powi(2);
        if !self.started {
            self.x[0] = measured_speed_mps;
            self.started = true;
            return self.x[1];
        }
        // Predict: x ← A x + B u, P ← A P Aᵀ + Q with A = [[1, −b], [0, 1]], B = [b, 0].
        let b = self.speed_per_command_mps;
        let [[p00, p01], [_, p11]] = self.p;
        self.x[0] += b * (applied_command - self.x[1]);
        let pp00 = p00 - 2.0 * b * p01 + b * b * p11 + q_v2;
        let pp01 = p01 - b * p11;
        let pp11 = p11 + q_d2;
        // Correct with y = v: K = P Cᵀ / (C P Cᵀ + r²), C = [1, 0].
        let s = pp00 + r2;
        let k0 = pp00 / s;
        let k1 = pp01 / s;
        let innovation = measured_speed_mps - self.x[0];
        self.x[0] += k0 * innovation;
        self.x[1] += k1 * innovation;
        // P ← (I − K C) P, written symmetric.
        let n01 = pp01 - k0 * pp01;
        self.p = [[pp00 - k0 * pp00, n01], [n01, pp11 - k1 * pp01]];
        self.x[1]
    }

    /// d̂: the estimated model error [unit command]; positive when the plant needs more command
    /// than the model for the same acceleration.
    pub fn disturbance(&self) -> f64 {
        self.x[1]
    }

    /// v̂: the filtered speed [m/s] (0 before the first measurement).
    pub fn speed_mps(&self) -> f64 {
        self.x[0]
    }

    /// The filter's standard deviation of d̂ [unit command].
    pub fn disturbance_std(&self) -> f64 {
        self.p[1][1].max(0.0).sqrt()
    }

    /// The settings it runs with.
    pub fn settings(&self) -> &DisturbanceObserverSettings {
        &self.settings
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, StandardNormal};
    use std::path::Path;

    /// The shipped MPC's gain and period.
    const GAIN: f64 = 4.0325;
    const TS: f64 = 0.1;

    fn observer() -> DisturbanceObserver {
        DisturbanceObserver::new(&DisturbanceObserverSettings::default(), GAIN, TS).unwrap()
    }

    /// The observer's own model as the plant: v̇ = GAIN·(u − d), plus optional sensor noise.
    /// Feeds `steps` periods of command `u(k)` and returns d̂ after each.
    fn run(
        obs: &mut DisturbanceObserver,
        d: f64,
        noise_mps: f64,
        steps: usize,
        u: impl Fn(usize) -> f64,
    ) -> Vec<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut v = 2.0;
        let mut last_u = 0.0;
        let mut out = Vec::with_capacity(steps);
        for k in 0..steps {
            let z: f64 = StandardNormal.sample(&mut rng);
            out.push(obs.update(v + noise_mps * z, last_u));
            last_u = u(k);
            v += GAIN * TS * (last_u - d);
        }
        out
    }

    /// A constant disturbance of 0.25 (about T1's steady model error) under a varying command.
    /// Tolerance 0.005 unit command = 0.02 m/s² of acceleration, a speed drift of 0.002 m/s per
    /// period: far below the 0.1 m/s the settled metrics resolve. Bound 40 periods (4 s): the
    /// steady filter (poles of modulus 0.839, see `Default`) takes an error of 0.25 below 0.005
    /// in 25 periods, and the start (large initial P) is faster.
    #[test]
    fn converges_on_a_constant_disturbance() {
        let d = 0.25;
        let mut obs = observer();
        let est = run(&mut obs, d, 0.0, 200, |k| {
            0.4 + 0.2 * (k as f64 * 0.3).sin()
        });
        let first = est.iter().position(|e| (e - d).abs() <= 0.005).unwrap();
        assert!(first <= 40, "within 0.005 after {first} periods");
        // And it stays there (no overshoot leaving the band later).
        assert!(
            est[40..].iter().all(|e| (e - d).abs() <= 0.005),
            "{:?}",
            &est[40..60]
        );
        assert!((est[199] - d).abs() < 1e-6, "{}", est[199]);
        // A negative one (the plant needs less command than the model) converges the same way.
        let mut obs = observer();
        let est = run(&mut obs, -0.1, 0.0, 200, |_| 0.2);
        assert!(est[40..].iter().all(|e| (e + 0.1).abs() <= 0.005));
    }

    /// With sensor noise of r = 0.05 m/s (the filter's own assumption): the estimate's mean
    /// over the last 300 periods is within 0.01 of d (its steady standard deviation is 0.0175
    /// with correlation time ~ 6 periods, so the mean of 300 has std ≈ 0.0175·sqrt(12/300) ≈
    /// 0.0035: 0.01 is 2.9 σ), and no single estimate is off by more than 0.12 (6.9 σ).
    #[test]
    fn converges_under_sensor_noise() {
        let d = 0.25;
        let mut obs = observer();
        let est = run(&mut obs, d, 0.05, 400, |_| 0.5);
        let tail = &est[100..];
        let mean = tail.iter().sum::<f64>() / tail.len() as f64;
        assert!((mean - d).abs() < 0.01, "mean {mean}");
        assert!(tail.iter().all(|e| (e - d).abs() < 0.12));
        assert!(
            (obs.disturbance_std() - 0.0175).abs() < 0.001,
            "{}",
            obs.disturbance_std()
        );
    }

    /// No disturbance: exactly 0 without noise (every innovation is 0), near 0 with it.
    #[test]
    fn zero_disturbance_stays_zero() {
        let mut obs = observer();
        let est = run(&mut obs, 0.0, 0.0, 300, |k| if k < 50 { 1.0 } else { 0.3 });
        assert!(est.iter().all(|e| e.abs() < 1e-12), "{:?}", &est[..10]);
        assert!((obs.speed_mps() - (2.0 + GAIN * TS * (50.0 + 0.3 * 249.0))).abs() < 1e-9);
        let mut obs = observer();
        let est = run(&mut obs, 0.0, 0.05, 400, |_| 0.3);
        let tail = &est[100..];
        let mean = tail.iter().sum::<f64>() / tail.len() as f64;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!(tail.iter().all(|e| e.abs() < 0.12));
    }

    /// The first update only takes the speed; reset starts over.
    #[test]
    fn first_update_initialises_and_reset_starts_over() {
        let mut obs = observer();
        assert_eq!(obs.update(5.0, 0.9), 0.0);
        assert_eq!(obs.speed_mps(), 5.0);
        run(&mut obs, 0.2, 0.0, 100, |_| 0.5);
        assert!(obs.disturbance() > 0.19);
        obs.reset();
        assert_eq!(obs.disturbance(), 0.0);
        assert_eq!(obs.disturbance_std(), 0.3);
        let fresh = observer();
        assert_eq!(obs, fresh);
    }

    #[test]
    fn bad_model_parameters_are_refused() {
        let s = DisturbanceObserverSettings::default();
        assert_eq!(
            DisturbanceObserver::new(&s, 0.0, TS).unwrap_err(),
            DisturbanceObserverError::AccelGain(0.0)
        );
        let e = DisturbanceObserver::new(&s, GAIN, f64::NAN).unwrap_err();
        assert!(e.to_string().contains("control period = NaN s"), "{e}");
    }

    fn parse(text: &str) -> Result<DisturbanceObserverSettings, ConfigError> {
        crate::config::parse_str(
            text,
            Path::new("controllers.toml"),
            crate::config::Format::Toml,
        )
    }

    #[test]
    fn settings_default_per_field_and_bad_ones_name_field_and_bound() {
        assert_eq!(parse("").unwrap(), DisturbanceObserverSettings::default());
        let s = parse("measurement_noise_mps = 0.1").unwrap();
        assert_eq!(s.measurement_noise_mps, 0.1);
        assert_eq!(s.disturbance_process_noise, 0.007);
        for (text, message) in [
            (
                "disturbance_process_noise = 0.0",
                "controllers.toml: disturbance_process_noise = 0 is out of range: must be in [0.000001, 1]",
            ),
            (
                "measurement_noise_mps = -1.0",
                "controllers.toml: measurement_noise_mps = -1 is out of range: must be in [0.0001, 10]",
            ),
            (
                "initial_disturbance = 1.5",
                "controllers.toml: initial_disturbance = 1.5 is out of range: must be in [-1, 1]",
            ),
            (
                "speed_process_noise_mps = nan",
                "controllers.toml: speed_process_noise_mps = NaN is out of range: must be in [0, 10]",
            ),
        ] {
            assert_eq!(parse(text).unwrap_err().to_string(), message);
        }
        let e = parse("gain = 1.0").unwrap_err().to_string();
        assert!(e.contains("gain"), "{e}");
    }
}
