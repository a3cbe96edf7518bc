//! `ac3 terrain`: the wheel–soil quantities for one wheel of the configured vehicle.

use serde::Serialize;

use super::{CliError, Context};
use crate::plant::{
    self, GRAVITY_MPS2,
    terrain::{Soil, TerrainCatalog, bekker},
};

/// Arguments of `ac3 terrain`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Soil name: a row of soils.csv or a custom soil of terrains.toml.
    #[arg(long)]
    pub soil: String,
    /// Normal load on the wheel [N] (default: a quarter of the vehicle's weight).
    #[arg(long)]
    pub load: Option<f64>,
    /// Longitudinal slip in [-1, 1] (negative: braking).
    #[arg(long, default_value_t = 0.2, allow_negative_numbers = true)]
    pub slip: f64,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct NamedSoil<'a> {
    name: &'a str,
    #[serde(flatten)]
    soil: Soil,
}

#[derive(Serialize)]
struct Wheel {
    radius_m: f64,
    width_m: f64,
}

#[derive(Serialize)]
struct Report<'a> {
    soil: NamedSoil<'a>,
    wheel: Wheel,
    load_n: f64,
    slip: f64,
    sinkage_m: f64,
    compaction_resistance_n: f64,
    contact_length_m: f64,
    traction_n: f64,
    drawbar_pull_n: f64,
}

/// Runs `ac3 terrain`.
pub fn run(args: &Args, ctx: &Context) -> Result<(), CliError> {
    let vehicle = plant::config::load_vehicle(&ctx.config_file("vehicle.toml"))?;
    let catalog = TerrainCatalog::load(&ctx.config_file("terrains.toml"))?;
    let soil = catalog.soil(&args.soil).ok_or_else(|| {
        CliError::Usage(format!(
            "unknown soil `{}`; known soils: {}",
            args.soil,
            catalog.soil_names().join(", ")
        ))
    })?;
    let load = args
        .load
        .unwrap_or(0.25 * vehicle.chassis.mass_kg * GRAVITY_MPS2);
    if !(load.is_finite() && (0.0..=1.0e6).contains(&load)) {
        return Err(CliError::Usage(format!(
            "--load {load} must be in [0, 1e6] N"
        )));
    }
    if !(args.slip.is_finite() && (-1.0..=1.0).contains(&args.slip)) {
        return Err(CliError::Usage(format!(
            "--slip {} must be in [-1, 1]",
            args.slip
        )));
    }
    let (r, b) = (vehicle.wheel.radius_m, vehicle.wheel.width_m);
    let z0 = bekker::bekker_sinkage(&soil, r, b, load);
    let r_c = bekker::compaction_resistance(&soil, b, z0);
    let l = bekker::contact_length(r, z0);
    let h = bekker::janosi_traction(&soil, b, l, load, args.slip);
    let report = Report {
        soil: NamedSoil {
            name: &args.soil,
            soil,
        },
        wheel: Wheel {
            radius_m: r,
            width_m: b,
        },
        load_n: load,
        slip: args.slip,
        sinkage_m: z0,
        compaction_resistance_n: r_c,
        contact_length_m: l,
        traction_n: h,
        drawbar_pull_n: h - r_c,
    };
    if args.json {
        let text = serde_json::to_string_pretty(&report)?;
        outln!("{text}")?;
    } else {
        outln!(
            "soil {} (n {}, k_c {} N/m^(n+1), k_phi {} N/m^(n+2), c {} Pa, phi {} deg, K {} m)",
            args.soil,
            soil.n,
            soil.k_c,
            soil.k_phi,
            soil.c_pa,
            soil.phi_deg,
            soil.k_shear_m
        )?;
        outln!(
            "wheel r = {r} m, b = {b} m, load {load:.1} N, slip {}",
            args.slip
        )?;
        outln!("  sinkage               {:10.5} m", z0)?;
        outln!("  compaction resistance {:10.2} N", r_c)?;
        outln!("  contact length        {:10.5} m", l)?;
        outln!("  gross traction        {:10.2} N", h)?;
        outln!("  drawbar pull          {:10.2} N", h - r_c)?;
    }
    Ok(())
}
