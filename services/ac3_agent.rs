//! `ac3-agent`: the PPO agent service. A thin main over [`ac3mpc::runtime::run_agent`].

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;

use ac3mpc::runtime::services::agent_loop::AgentOptions;
use ac3mpc::runtime::training::TrainingOptions;
use ac3mpc::runtime::{ServiceArgs, ServiceOptions};

/// The PPO agent service of ac3mpc (see docs/services.md).
#[derive(Debug, Parser)]
#[command(name = "ac3-agent", version, about)]
struct Args {
    #[command(flatten)]
    service: ServiceArgs,
    /// Log filter: a level (error, warn, info, debug, trace) or RUST_LOG directives
    /// (default: $RUST_LOG, else info).
    #[arg(long, value_name = "LEVEL")]
    log_level: Option<String>,
    /// Policy checkpoint (safetensors), required for the learnt controllers; with --train,
    /// the checkpoint training continues from (default: fresh weights).
    #[arg(long, value_name = "FILE")]
    checkpoint: Option<PathBuf>,
    /// Train through the live loop: PPO updates on a background thread (docs/services.md).
    #[arg(long)]
    train: bool,
    /// Training output directory: checkpoints, episodes.csv, curve.csv (default runs/<instance>).
    #[arg(long, value_name = "DIR", requires = "train")]
    train_out: Option<PathBuf>,
    /// Write steps-<N>.safetensors every K trained steps (0: only final.safetensors on shutdown).
    #[arg(long, value_name = "K", default_value_t = 0, requires = "train")]
    checkpoint_every_steps: u64,
    /// Seed of the initial weights, the action noise and the minibatch order.
    #[arg(long, value_name = "S", default_value_t = 0, requires = "train")]
    train_seed: u64,
    /// Steps the linear learning-rate schedule of ppo.toml decays over (default: constant
    /// learning_rate, since the agent does not know how long it will be trained).
    #[arg(long, value_name = "N", requires = "train")]
    lr_horizon_steps: Option<u64>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    if let Err(e) = ac3mpc::runtime::logging::init(args.log_level.as_deref()) {
        eprintln!("ac3-agent: error: {e}");
        return ExitCode::from(2);
    }
    if args.train && std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // Small networks update ~3x faster on one thread (see `ac3 train`), and the update
        // thread must not compete with the loop for the cores. SAFETY: no other thread exists
        // yet (argument parsing spawns none).
        unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    }
    let agent = AgentOptions {
        checkpoint: args.checkpoint,
        train: args.train,
        training: TrainingOptions {
            out_dir: args.train_out,
            checkpoint_every_steps: args.checkpoint_every_steps,
            seed: args.train_seed,
            lr_horizon_steps: args.lr_horizon_steps,
        },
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
