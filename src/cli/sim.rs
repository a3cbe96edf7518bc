//! `ac3 sim`: an open-loop plant run with a constant command.
//!
//! Every flag has a default, so plain `ac3 sim` runs the default scenario: terrain T1,
//! u = 0.5, 20 s, the control period of `plant.toml`.

use std::fmt::Write as _;
use std::path::PathBuf;

use serde::Serialize;

use super::{CliError, Context, write_atomic};
use crate::plant::{self, Plant, PlantCommand, open_loop, terrain::TerrainCatalog};

/// Arguments of `ac3 sim`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Terrain preset of terrains.toml (T0..T3, ...), or "rigid", or a soil name.
    #[arg(long, default_value = "T1")]
    pub terrain: String,
    /// Constant command u in [-1, 1]: u >= 0 throttle, u < 0 brake.
    #[arg(long, default_value_t = 0.5, allow_negative_numbers = true)]
    pub command: f64,
    /// Simulated duration [s].
    #[arg(long = "duration-s", default_value_t = 20.0)]
    pub duration_s: f64,
    /// Initial speed [m/s] (default: at rest).
    #[arg(
        long = "initial-speed-mps",
        default_value_t = 0.0,
        allow_negative_numbers = true
    )]
    pub initial_speed_mps: f64,
    /// Control period [s] (default: control_period_s of plant.toml).
    #[arg(long = "control-period-s")]
    pub control_period_s: Option<f64>,
    /// Sensor-noise seed (default: seed of plant.toml).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
    /// Write a CSV trace, one row per control step.
    #[arg(long, value_name = "FILE")]
    pub csv: Option<PathBuf>,
}

#[derive(Serialize)]
struct Report<'a> {
    terrain: &'a str,
    #[serde(flatten)]
    summary: open_loop::OpenLoopSummary,
}

const CSV_HEADER: &str = "time_s,x_m,y_m,yaw_rad,steer_rad,speed_mps,measured_speed_mps,accel_mps2,distance_m,mean_slip,mean_sinkage_m,applied_u,engine_rpm,gear,pitch_rad,wheel_radps\n";

/// Runs `ac3 sim`.
pub fn run(args: &Args, ctx: &Context) -> Result<(), CliError> {
    if !(args.command.is_finite() && (-1.0..=1.0).contains(&args.command)) {
        return Err(CliError::Usage(format!(
            "--command {} must be in [-1, 1]",
            args.command
        )));
    }
    if !(args.duration_s.is_finite() && args.duration_s > 0.0 && args.duration_s <= 1.0e5) {
        return Err(CliError::Usage(format!(
            "--duration-s {} must be in (0, 1e5] s",
            args.duration_s
        )));
    }
    if !(args.initial_speed_mps.is_finite() && args.initial_speed_mps.abs() <= 40.0) {
        return Err(CliError::Usage(format!(
            "--initial-speed-mps {} must be in [-40, 40] m/s",
            args.initial_speed_mps
        )));
    }
    let vehicle = plant::config::load_vehicle(&ctx.config_file("vehicle.toml"))?;
    let plant_cfg = plant::config::load_plant(&ctx.config_file("plant.toml"))?;
    let catalog = TerrainCatalog::load(&ctx.config_file("terrains.toml"))?;
    let period = args.control_period_s.unwrap_or(plant_cfg.control_period_s);
    if !(period.is_finite() && period >= plant_cfg.physics_dt_s && period <= 10.0) {
        return Err(CliError::Usage(format!(
            "--control-period-s {period} must be in [physics_dt_s = {}, 10] s",
            plant_cfg.physics_dt_s
        )));
    }
    let profile = catalog.profile(&args.terrain).ok_or_else(|| {
        CliError::Usage(format!(
            "unknown terrain `{}`; presets: {}; or \"rigid\" or a soil: {}",
            args.terrain,
            catalog.names().join(", "),
            catalog.soil_names().join(", ")
        ))
    })?;
    let mut settings = plant_cfg.settings();
    if let Some(seed) = args.seed {
        settings.seed = seed;
    }
    let mut p = Plant::new(&vehicle, profile, settings)?;
    p.reset_with_speed(settings.seed, args.initial_speed_mps);
    let cmd = PlantCommand {
        throttle_brake: args.command,
        steering_rate_radps: 0.0,
    };
    let mut csv = args.csv.as_ref().map(|_| {
        let rows = (args.duration_s / period).round() as usize + 2;
        let mut s = String::with_capacity(rows * 160);
        s.push_str(CSV_HEADER);
        s
    });
    if let Some(c) = csv.as_mut() {
        push_row(c, p.state());
    }
    let summary = open_loop::run(&mut p, cmd, period, args.duration_s, |s| {
        if let Some(c) = csv.as_mut() {
            push_row(c, s);
        }
    });
    if let (Some(path), Some(text)) = (&args.csv, &csv) {
        write_atomic(path, text.as_bytes())?;
    }
    if args.json {
        let report = Report {
            terrain: &args.terrain,
            summary,
        };
        let text = serde_json::to_string_pretty(&report)?;
        outln!("{text}")?;
    } else {
        let s = &summary;
        outln!(
            "terrain {} ({}), u = {}, {:.1} s at a {} s control period",
            args.terrain,
            catalog
                .description(&args.terrain)
                .unwrap_or("uniform ground"),
            s.command,
            s.duration_s,
            s.control_period_s
        )?;
        outln!(
            "  final speed       {:8.3} m/s (max {:.3} m/s, gear {})",
            s.final_speed_mps,
            s.max_speed_mps,
            s.final_gear
        )?;
        outln!("  distance          {:8.2} m", s.distance_m)?;
        outln!("  mean acceleration {:8.3} m/s^2", s.mean_accel_mps2)?;
        outln!("  mean slip         {:8.4}", s.mean_slip)?;
        outln!("  mean sinkage      {:8.4} m", s.mean_sinkage_m)?;
    }
    Ok(())
}

fn push_row(out: &mut String, s: &plant::VehicleState) {
    let _ = writeln!(
        out,
        "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
        s.time_s,
        s.x_m,
        s.y_m,
        s.yaw_rad,
        s.steer_rad,
        s.speed_mps,
        s.measured_speed_mps,
        s.accel_mps2,
        s.distance_m,
        s.mean_slip,
        s.mean_sinkage_m,
        s.applied_u,
        s.engine_rpm,
        s.gear,
        s.pitch_rad,
        s.wheel_radps
    );
}
