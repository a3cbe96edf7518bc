//! Calibration of the MPC's acceleration gain from open-loop plant runs.
//!
//! The MPC's longitudinal model is `v̇ = accel_gain·u`. On rigid ground (T0), where that model
//! is meant to be fair, the plant is started at each speed of a grid over the band the
//! scenarios use and driven with each command of a grid over (0, 1]; the mean acceleration
//! over a window after the actuator lag has settled is one sample `a(u, v)`. The gain is the
//! least-squares fit through the origin, `g = Σ u·a / Σ u²`, and the residual is the RMS of
//! `a − g·u` over the grid (what the linear model cannot explain).

use serde::Serialize;

use super::{
    Plant, PlantCommand, PlantSettings, VehicleParams, open_loop, terrain::TerrainProfile,
};

/// The sample grid and window of a calibration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CalibrationSettings {
    /// Commands `u = k/commands`, `k = 1..=commands`.
    pub commands: usize,
    /// Lowest and highest initial speed of the band [m/s].
    pub speed_min_mps: f64,
    pub speed_max_mps: f64,
    /// Initial speeds, evenly spaced over the band (at least 2).
    pub speeds: usize,
    /// Time after the start before the window opens (actuator lag, slip build-up) [s].
    pub settle_s: f64,
    /// Length of the averaging window [s].
    pub window_s: f64,
    /// Control period of the open-loop runs [s].
    pub control_period_s: f64,
}

impl Default for CalibrationSettings {
    /// 10 commands × 6 speeds over 2–12 m/s, 0.5 s settling, 1 s window, 0.1 s period.
    fn default() -> Self {
        Self {
            commands: 10,
            speed_min_mps: 2.0,
            speed_max_mps: 12.0,
            speeds: 6,
            settle_s: 0.5,
            window_s: 1.0,
            control_period_s: 0.1,
        }
    }
}

/// One grid point.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CalibrationSample {
    pub command: f64,
    pub initial_speed_mps: f64,
    pub accel_mps2: f64,
}

/// The fitted gain.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Calibration {
    /// `accel_gain` [m/s² per unit command].
    pub accel_gain: f64,
    /// RMS of `a − accel_gain·u` over the grid [m/s²].
    pub residual_rms_mps2: f64,
    pub samples: Vec<CalibrationSample>,
}

/// Runs the calibration grid on `profile` and fits the gain.
pub fn calibrate(
    vehicle: &VehicleParams,
    profile: &TerrainProfile,
    plant: PlantSettings,
    cal: &CalibrationSettings,
) -> Result<Calibration, super::PlantError> {
    let mut p = Plant::new(
        vehicle,
        profile.clone(),
        PlantSettings {
            sensor_noise_std_mps: 0.0,
            ..plant
        },
    )?;
    let speeds = cal.speeds.max(2);
    let commands = cal.commands.max(1);
    let mut samples = Vec::with_capacity(speeds * commands);
    for k in 1..=commands {
        let u = k as f64 / commands as f64;
        for j in 0..speeds {
            let v0 = cal.speed_min_mps
                + (cal.speed_max_mps - cal.speed_min_mps) * j as f64 / (speeds - 1) as f64;
            p.reset_with_speed(plant.seed, v0);
            let cmd = PlantCommand {
                throttle_brake: u,
                steering_rate_radps: 0.0,
            };
            open_loop::run(&mut p, cmd, cal.control_period_s, cal.settle_s, |_| {});
            let window = open_loop::run(&mut p, cmd, cal.control_period_s, cal.window_s, |_| {});
            samples.push(CalibrationSample {
                command: u,
                initial_speed_mps: v0,
                accel_mps2: window.mean_accel_mps2,
            });
        }
    }
    let (mut su2, mut sua) = (0.0, 0.0);
    for s in &samples {
        su2 += s.command * s.command;
        sua += s.command * s.accel_mps2;
    }
    let gain = sua / su2;
    let sq: f64 = samples
        .iter()
        .map(|s| (s.accel_mps2 - gain * s.command).powi(2))
        .sum();
    Ok(Calibration {
        accel_gain: gain,
        residual_rms_mps2: (sq / samples.len() as f64).sqrt(),
        samples,
    })
}
