//! `ac3-plant`: the plant service (vehicle simulation, clock, run summary). A thin main over [`ac3mpc::runtime::run_plant`].

use std::process::ExitCode;

use clap::Parser;

use ac3mpc::runtime::{ServiceArgs, ServiceOptions};

/// The plant service of ac3mpc (see docs/services.md).
#[derive(Debug, Parser)]
#[command(name = "ac3-plant", version, about)]
struct Args {
    #[command(flatten)]
    service: ServiceArgs,
    /// Log filter: a level (error, warn, info, debug, trace) or RUST_LOG directives
    /// (default: $RUST_LOG, else info).
    #[arg(long, value_name = "LEVEL")]
    log_level: Option<String>,
    /// Write each episode's raw latency histograms into DIR (read by `ac3 bench`).
    #[arg(long, value_name = "DIR")]
    hdr_out: Option<std::path::PathBuf>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    if let Err(e) = ac3mpc::runtime::logging::init(args.log_level.as_deref()) {
        eprintln!("ac3-plant: error: {e}");
        return ExitCode::from(2);
    }
    let result = ServiceOptions::resolve(&args.service).and_then(|opts| {
        let plant = ac3mpc::runtime::services::plant_loop::PlantOptions {
            hdr_out: args.hdr_out.clone(),
        };
        ac3mpc::runtime::services::plant_loop::run_plant_with(&opts, &plant)
    });
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("ac3-plant: error: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}
