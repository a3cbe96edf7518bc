//! `ac3 calibrate`: fits the MPC's `accel_gain` [m/s² per unit command] from open-loop plant
//! runs on rigid ground (T0). See `plant::calibration` and `docs/plant.md`.

use serde::Serialize;

use super::{CliError, Context};
use crate::plant::{
    self,
    calibration::{self, CalibrationSettings},
    terrain::TerrainCatalog,
};

/// Arguments of `ac3 calibrate`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Terrain preset to calibrate on (the MPC's model is meant for rigid ground).
    #[arg(long, default_value = "T0")]
    pub terrain: String,
    /// Lowest initial speed of the band [m/s].
    #[arg(long = "speed-min-mps", default_value_t = 2.0)]
    pub speed_min_mps: f64,
    /// Highest initial speed of the band [m/s].
    #[arg(long = "speed-max-mps", default_value_t = 12.0)]
    pub speed_max_mps: f64,
    /// Number of commands u = k/N, k = 1..N.
    #[arg(long, default_value_t = 10)]
    pub commands: usize,
    /// Number of initial speeds over the band.
    #[arg(long, default_value_t = 6)]
    pub speeds: usize,
    /// Print JSON (gain, residual and every sample).
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct Report<'a> {
    terrain: &'a str,
    settings: CalibrationSettings,
    #[serde(flatten)]
    result: calibration::Calibration,
}

/// Runs `ac3 calibrate`.
pub fn run(args: &Args, ctx: &Context) -> Result<(), CliError> {
    let ok_speed = |v: f64| v.is_finite() && (0.0..=40.0).contains(&v);
    if !(ok_speed(args.speed_min_mps)
        && ok_speed(args.speed_max_mps)
        && args.speed_min_mps < args.speed_max_mps)
    {
        return Err(CliError::Usage(format!(
            "speed band [{}, {}] m/s must satisfy 0 <= min < max <= 40",
            args.speed_min_mps, args.speed_max_mps
        )));
    }
    if !(1..=100).contains(&args.commands) || !(2..=100).contains(&args.speeds) {
        return Err(CliError::Usage(
            "--commands must be in [1, 100] and --speeds in [2, 100]".into(),
        ));
    }
    let vehicle = plant::config::load_vehicle(&ctx.config_file("vehicle.toml"))?;
    let plant_cfg = plant::config::load_plant(&ctx.config_file("plant.toml"))?;
    let catalog = TerrainCatalog::load(&ctx.config_file("terrains.toml"))?;
    let profile = catalog.profile(&args.terrain).ok_or_else(|| {
        CliError::Usage(format!(
            "unknown terrain `{}`; presets: {}",
            args.terrain,
            catalog.names().join(", ")
        ))
    })?;
    let settings = CalibrationSettings {
        commands: args.commands,
        speed_min_mps: args.speed_min_mps,
        speed_max_mps: args.speed_max_mps,
        speeds: args.speeds,
        control_period_s: plant_cfg.control_period_s,
        ..CalibrationSettings::default()
    };
    let result = calibration::calibrate(&vehicle, &profile, plant_cfg.settings(), &settings)?;
    if args.json {
        let report = Report {
            terrain: &args.terrain,
            settings,
            result,
        };
        let text = serde_json::to_string_pretty(&report)?;
        outln!("{text}")?;
    } else {
        outln!(
            "terrain {}: {} commands x {} speeds over [{}, {}] m/s",
            args.terrain,
            settings.commands,
            settings.speeds,
            settings.speed_min_mps,
            settings.speed_max_mps
        )?;
        outln!("  u      mean accel over the band [m/s^2]")?;
        for k in 0..settings.commands {
            let row = &result.samples[k * settings.speeds..(k + 1) * settings.speeds];
            let mean = row.iter().map(|s| s.accel_mps2).sum::<f64>() / row.len() as f64;
            outln!("  {:.2}   {:7.3}", row[0].command, mean)?;
        }
        outln!(
            "accel_gain = {:.4} m/s^2 per unit command",
            result.accel_gain
        )?;
        outln!(
            "residual (RMS of a - gain*u) = {:.4} m/s^2",
            result.residual_rms_mps2
        )?;
        outln!(
            "put it in configs/mpc.toml:  accel_gain = {:.4}",
            result.accel_gain
        )?;
    }
    Ok(())
}
