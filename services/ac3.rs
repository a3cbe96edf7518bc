//! `ac3`: the command line of ac3mpc. A thin main over [`ac3mpc::cli`].

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = ac3mpc::cli::Cli::parse();
    if let Err(e) = ac3mpc::runtime::logging::init(cli.log_level.as_deref()) {
        eprintln!("ac3: error: {e}");
        return ExitCode::from(2);
    }
    if let Some(level) = &cli.log_level {
        // The services `ac3 run` starts inherit the filter. SAFETY: no other thread exists yet.
        unsafe { std::env::set_var("RUST_LOG", level) };
    }
    match ac3mpc::cli::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("ac3: error: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}
