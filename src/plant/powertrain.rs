//! Engine map, automatic transmission and the 4WD driveline.
//!
//! - Engine (Chrono's map-engine convention): `T = T_zero(ω)·(1 − throttle) + T_full(ω)·throttle`,
//!   maps linearly interpolated in engine speed; above the last full-throttle point the
//!   full-throttle torque falls linearly to zero at the governor speed. Engine inertia is not
//!   modelled: the engine speed follows the wheels through the gearbox (a locked-up launch
//!   device whose torque at 0 rpm is the map's 0 rpm figure).
//! - Automatic transmission: shift up above `upshift_rpm`, down below `downshift_rpm`, one gear
//!   at a time, instantaneous; validation guarantees the hysteresis so the box never hunts.
//! - Driveline: 4WD with the centre coupling locked (the reference vehicle's all-wheel drive
//!   engaged), so front and rear axles turn at one speed and the torque goes to whichever axle
//!   has the traction; left and right wheels are identical (no lateral dynamics). An open
//!   centre differential without engine inertia would let the lightly loaded front axle spin
//!   up freely at launch on soft soil, which is the opposite of what 4WD is engaged for.

use super::vehicle_params::{EngineParams, TransmissionParams};

/// rad/s → rpm.
pub const RADPS_TO_RPM: f64 = 60.0 / std::f64::consts::TAU;

/// Piecewise-linear torque maps of the engine.
#[derive(Debug, Clone, PartialEq)]
pub struct EngineMap {
    full: Vec<[f64; 2]>,
    zero: Vec<[f64; 2]>,
    governor_rpm: f64,
}

/// Linear interpolation in a table sorted by its first column, holding the end values.
#[inline]
fn interpolate(table: &[[f64; 2]], x: f64) -> f64 {
    let first = table[0];
    // also catches NaN: the first value
    if x.is_nan() || x <= first[0] {
        return first[1];
    }
    for w in table.windows(2) {
        let (a, b) = (w[0], w[1]);
        if x <= b[0] {
            return a[1] + (b[1] - a[1]) * (x - a[0]) / (b[0] - a[0]);
        }
    }
    table[table.len() - 1][1]
}

impl EngineMap {
    pub fn new(params: &EngineParams) -> Self {
        Self {
            full: params.full_throttle_torque.clone(),
            zero: params.zero_throttle_torque.clone(),
            governor_rpm: params.governor_rpm,
        }
    }

    /// Full-throttle torque [N·m] at `rpm`, with the governor fall-off.
    #[inline]
    pub fn full_torque_nm(&self, rpm: f64) -> f64 {
        let last = self.full[self.full.len() - 1];
        if rpm <= last[0] {
            interpolate(&self.full, rpm)
        } else if rpm >= self.governor_rpm {
            0.0
        } else {
            last[1] * (self.governor_rpm - rpm) / (self.governor_rpm - last[0])
        }
    }

    /// Zero-throttle (engine braking) torque [N·m] at `rpm`.
    #[inline]
    pub fn zero_torque_nm(&self, rpm: f64) -> f64 {
        interpolate(&self.zero, rpm)
    }

    /// Engine torque [N·m] at `rpm` and `throttle` ∈ [0, 1].
    #[inline]
    pub fn torque_nm(&self, rpm: f64, throttle: f64) -> f64 {
        self.zero_torque_nm(rpm) * (1.0 - throttle) + self.full_torque_nm(rpm) * throttle
    }
}

/// The automatic gearbox and final drive.
#[derive(Debug, Clone, PartialEq)]
pub struct Transmission {
    ratios: Vec<f64>,
    upshift_rpm: f64,
    downshift_rpm: f64,
    final_drive_ratio: f64,
    efficiency: f64,
    gear: usize,
}

impl Transmission {
    pub fn new(params: &TransmissionParams) -> Self {
        Self {
            ratios: params.gear_ratios.clone(),
            upshift_rpm: params.upshift_rpm,
            downshift_rpm: params.downshift_rpm,
            final_drive_ratio: params.final_drive_ratio,
            efficiency: params.efficiency,
            gear: 0,
        }
    }

    /// Back to first gear.
    pub fn reset(&mut self) {
        self.gear = 0;
    }

    /// Zero-based gear index.
    pub fn gear(&self) -> usize {
        self.gear
    }

    /// Selects the gear that suits `speed` ω_driveline [rad/s] (at the final-drive output):
    /// used when a run starts at speed, so it does not begin in first gear at 10 m/s.
    pub fn select_for(&mut self, driveline_radps: f64) {
        self.gear = 0;
        while self.gear + 1 < self.ratios.len()
            && self.engine_rpm(driveline_radps) > self.upshift_rpm
        {
            self.gear += 1;
        }
    }

    /// Overall output/input speed ratio of the current gear and final drive.
    #[inline]
    pub fn overall_ratio(&self) -> f64 {
        self.ratios[self.gear] * self.final_drive_ratio
    }

    /// Engine speed [rpm] for a driveline output (wheel) speed [rad/s]; never negative
    /// (the engine does not run backwards).
    #[inline]
    pub fn engine_rpm(&self, driveline_radps: f64) -> f64 {
        (driveline_radps / self.overall_ratio()).max(0.0) * RADPS_TO_RPM
    }

    /// One shift decision at the current engine speed; at most one gear per call.
    #[inline]
    pub fn update(&mut self, engine_rpm: f64) {
        if engine_rpm > self.upshift_rpm && self.gear + 1 < self.ratios.len() {
            self.gear += 1;
        } else if engine_rpm < self.downshift_rpm && self.gear > 0 {
            self.gear -= 1;
        }
    }

    /// Driveline output torque [N·m] (sum over all wheels) for an engine torque.
    #[inline]
    pub fn output_torque_nm(&self, engine_torque_nm: f64) -> f64 {
        engine_torque_nm * self.efficiency / self.overall_ratio()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn engine() -> EngineParams {
        EngineParams {
            full_throttle_torque: vec![
                [0.0, 185.0],
                [1000.0, 275.6],
                [1400.0, 396.6],
                [1500.0, 397.0],
                [2000.0, 358.4],
                [2500.0, 276.0],
                [2700.0, 250.0],
            ],
            zero_throttle_torque: vec![[0.0, 0.0], [2700.0, -15.0]],
            governor_rpm: 3000.0,
        }
    }

    #[test]
    fn engine_map_points() {
        let e = EngineMap::new(&engine());
        assert_eq!(e.full_torque_nm(0.0), 185.0);
        assert!((e.full_torque_nm(500.0) - 230.3).abs() < 1e-9);
        assert!((e.full_torque_nm(1750.0) - 377.7).abs() < 1e-9);
        assert_eq!(e.full_torque_nm(2700.0), 250.0);
        assert!((e.full_torque_nm(2850.0) - 125.0).abs() < 1e-9);
        assert_eq!(e.full_torque_nm(3500.0), 0.0);
        assert!((e.zero_torque_nm(1350.0) + 7.5).abs() < 1e-12);
        assert_eq!(e.zero_torque_nm(4000.0), -15.0);
        // T = T_zero(1 − u) + T_full·u at 1350 rpm, u = 0.25: −7.5·0.75 + 366.35·0.25
        let full_1350 = 275.6 + (396.6 - 275.6) * 350.0 / 400.0;
        assert!((e.torque_nm(1350.0, 0.25) - (-7.5 * 0.75 + full_1350 * 0.25)).abs() < 1e-9);
    }

    fn gearbox() -> Transmission {
        Transmission::new(&TransmissionParams {
            gear_ratios: vec![0.267, 0.5, 0.744, 1.0, 1.294, 1.577],
            upshift_rpm: 2375.0,
            downshift_rpm: 1200.0,
            final_drive_ratio: 0.127,
            efficiency: 0.9,
        })
    }

    #[test]
    fn shifts_with_hysteresis() {
        let mut t = gearbox();
        t.update(2000.0);
        assert_eq!(t.gear(), 0);
        t.update(2400.0);
        assert_eq!(t.gear(), 1);
        t.update(1300.0);
        assert_eq!(t.gear(), 1, "inside the hysteresis band");
        t.update(1100.0);
        assert_eq!(t.gear(), 0);
        t.update(1100.0);
        assert_eq!(t.gear(), 0, "no gear below first");
        for _ in 0..10 {
            t.update(3000.0);
        }
        assert_eq!(t.gear(), 5, "no gear above top");
    }

    #[test]
    fn ratios_and_torque() {
        let mut t = gearbox();
        // 1st gear: overall 0.267·0.127 = 0.033909; 10 rad/s at the wheels → 294.9 rad/s engine
        let rpm = t.engine_rpm(10.0);
        assert!((rpm - 10.0 / 0.033909 * RADPS_TO_RPM).abs() < 1e-6);
        assert_eq!(t.engine_rpm(-3.0), 0.0);
        assert!((t.output_torque_nm(100.0) - 100.0 * 0.9 / 0.033909).abs() < 1e-6);
        t.select_for(60.0); // 60 rad/s ≈ 19.8 m/s
        assert_eq!(t.gear(), 5);
        t.select_for(0.0);
        assert_eq!(t.gear(), 0);
    }
}
