//! `ac3-mpc`: the MPC control loop service (budgets, fallbacks). A thin main over [`ac3mpc::runtime::run_mpc`].

use std::process::ExitCode;

use clap::Parser;

use ac3mpc::runtime::{ServiceArgs, ServiceOptions};

/// The mpc service of ac3mpc (see docs/services.md).
#[derive(Debug, Parser)]
#[command(name = "ac3-mpc", version, about)]
struct Args {
    #[command(flatten)]
    service: ServiceArgs,
    /// Log filter: a level (error, warn, info, debug, trace) or RUST_LOG directives
    /// (default: $RUST_LOG, else info).
    #[arg(long, value_name = "LEVEL")]
    log_level: Option<String>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    if let Err(e) = ac3mpc::runtime::logging::init(args.log_level.as_deref()) {
        eprintln!("ac3-mpc: error: {e}");
        return ExitCode::from(2);
    }
    let result =
        ServiceOptions::resolve(&args.service).and_then(|opts| ac3mpc::runtime::run_mpc(&opts));
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("ac3-mpc: error: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}
