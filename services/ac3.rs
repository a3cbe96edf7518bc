//! `ac3`: the command line of ac3mpc. A thin main over [`ac3mpc::cli`].

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = ac3mpc::cli::Cli::parse();
    match ac3mpc::cli::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("ac3: error: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}
