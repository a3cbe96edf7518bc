//! `ac3-agent`: the PPO agent service. A thin main over [`ac3mpc::runtime::run_agent`].

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;

use ac3mpc::runtime::agent_loop::AgentOptions;
use ac3mpc::runtime::{ServiceArgs, ServiceOptions};

/// The PPO agent service of ac3mpc (see docs/services.md).
#[derive(Debug, Parser)]
#[command(name = "ac3-agent", version, about)]
struct Args {
    #[command(flatten)]
    service: ServiceArgs,
    /// Policy checkpoint (safetensors), required for the learnt controllers.
    #[arg(long, value_name = "FILE")]
    checkpoint: Option<PathBuf>,
    /// Train through the live loop (not implemented yet: refused).
    #[arg(long)]
    train: bool,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let agent = AgentOptions {
        checkpoint: args.checkpoint,
        train: args.train,
    };
    let result = ServiceOptions::resolve(&args.service)
        .and_then(|opts| ac3mpc::runtime::run_agent(&opts, &agent));
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("ac3-agent: error: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}
