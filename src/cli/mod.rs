//! The `ac3` command line: one module per subcommand, each with its `Args` and `run`.
//!
//! Exit codes: 0 success, 1 a run that failed, 2 bad input (arguments, configs, problem files,
//! checkpoints). Errors are one line on stderr, never a panic or a backtrace.

use std::path::{Path, PathBuf};

use clap::{Parser, Subcommand};

use crate::config::{self, ConfigError};

pub mod bench;
pub mod calibrate;
pub mod eval;
pub mod latency_json;
pub mod record;
pub mod replay;
pub mod run;
pub mod sim;
pub mod soak;
pub mod solve;
pub mod terrain;
pub mod train;

/// ac3: AC3MPC controller toolkit: plant simulator, MPC solver, PPO training and the services.
#[derive(Debug, Parser)]
#[command(name = "ac3", version, about, long_about = None)]
pub struct Cli {
    /// Directory of config files (default: $AC3_CONFIG_DIR, else ./configs, else /etc/ac3mpc,
    /// else <exe>/../share/ac3mpc/configs).
    #[arg(long, global = true, value_name = "DIR")]
    pub config: Option<PathBuf>,

    /// Log filter: a level (error, warn, info, debug, trace) or RUST_LOG directives
    /// (default: $RUST_LOG, else info). Reports on stdout are not affected.
    #[arg(long, global = true, value_name = "LEVEL")]
    pub log_level: Option<String>,

    #[command(subcommand)]
    pub command: CliCommand,
}

#[derive(Debug, Subcommand)]
pub enum CliCommand {
    /// Wheel-soil quantities (sinkage, resistance, traction) for one wheel of the vehicle.
    Terrain(terrain::Args),
    /// Open-loop plant run with a constant command.
    Sim(sim::Args),
    /// Fit the MPC's acceleration gain from open-loop runs on rigid ground (T0).
    Calibrate(calibrate::Args),
    /// Solve one MPC optimal control problem.
    Solve(solve::Args),
    /// Train a PPO agent.
    Train(train::Args),
    /// Evaluate every controller on the scenarios: the paper's Table I and figures.
    Eval(eval::Args),
    /// Run one episode on the three services (plant, MPC, agent) over shared memory.
    Run(run::Args),
    /// Latency harness: per-stage and end-to-end latency of the control step.
    Bench(bench::Args),
    /// Long realtime run on the services, sampling memory and deadline misses.
    Soak(soak::Args),
    /// Record an instance's topics to an MCAP file (until Ctrl-C / SIGTERM).
    Record(record::Args),
    /// Replay a recording's PlantStates into ac3-mpc and ac3-agent and compare the commands.
    Replay(replay::Args),
}

/// What every subcommand gets besides its own arguments.
#[derive(Debug, Clone)]
pub struct Context {
    /// Where the config files live.
    pub config_dir: PathBuf,
}

impl Context {
    /// Path of one config file, e.g. `ctx.config_file("vehicle.toml")`.
    pub fn config_file(&self, name: &str) -> PathBuf {
        self.config_dir.join(name)
    }
}

/// A failed subcommand, with the exit code it maps to.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    /// Bad input: a config, a problem file, a checkpoint or an argument value (exit 2).
    #[error("{0}")]
    Config(#[from] ConfigError),
    /// Bad input that is not a file's field: an unknown name, inconsistent arguments (exit 2).
    #[error("{0}")]
    Usage(String),
    /// A service-layer error (the launcher, the harness, training through the services), with
    /// its cause chain and its own exit code.
    #[error(transparent)]
    Runtime(#[from] crate::runtime::RuntimeError),
    /// A file or directory could not be read, written or created (exit 1).
    #[error("{}: cannot {action}: {source}", path.display())]
    Io {
        path: PathBuf,
        /// What was attempted: "read", "write", "create".
        action: &'static str,
        #[source]
        source: std::io::Error,
    },
    /// The run itself failed (exit 1).
    #[error("{0}")]
    Failed(String),
    /// Not built yet: fails loudly rather than pretending (exit 1).
    #[error("`ac3 {0}` is not implemented yet")]
    Unimplemented(&'static str),
}

impl CliError {
    /// The process exit code for this error: 2 for bad input (a config, an argument, a
    /// service-layer usage error), 1 otherwise.
    pub fn exit_code(&self) -> u8 {
        match self {
            CliError::Config(_) | CliError::Usage(_) => 2,
            CliError::Runtime(e) => e.exit_code(),
            CliError::Io { .. } | CliError::Failed(_) | CliError::Unimplemented(_) => 1,
        }
    }

    /// An I/O error on `path` while attempting `action`.
    pub fn io(path: impl Into<PathBuf>, action: &'static str, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            action,
            source,
        }
    }
}

/// Parses nothing: dispatches an already parsed command line.
pub fn run(cli: Cli) -> Result<(), CliError> {
    let ctx = Context {
        config_dir: config::config_dir(cli.config.as_deref()),
    };
    match &cli.command {
        CliCommand::Terrain(args) => terrain::run(args, &ctx),
        CliCommand::Sim(args) => sim::run(args, &ctx),
        CliCommand::Calibrate(args) => calibrate::run(args, &ctx),
        CliCommand::Solve(args) => solve::run(args, &ctx),
        CliCommand::Train(args) => train::run(args, &ctx),
        CliCommand::Eval(args) => eval::run(args, &ctx),
        CliCommand::Run(args) => run::run(args, &ctx),
        CliCommand::Bench(args) => bench::run(args, &ctx),
        CliCommand::Soak(args) => soak::run(args, &ctx),
        CliCommand::Record(args) => record::run(args, &ctx),
        CliCommand::Replay(args) => replay::run(args, &ctx),
    }
}

/// A progress bar on stderr over `len` items, or `None` when `wanted` is false or stderr is
/// not a terminal (a log file, a pipe, journald, `--json` runs).
pub fn progress_bar(len: u64, wanted: bool, unit: &str) -> Option<indicatif::ProgressBar> {
    use std::io::IsTerminal;
    if !wanted || !std::io::stderr().is_terminal() {
        return None;
    }
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{{bar:30}} {{pos}}/{{len}} {unit}  {{msg}}  [{{elapsed_precise}}, eta {{eta}}]"
        ))
        .expect("a valid template"),
    );
    Some(bar)
}

/// Writes `text` to `path` atomically (temporary file in the same directory, synced, then
/// rename and a synced directory), so an interrupted run never leaves a half-written output
/// behind.
pub fn write_atomic(path: &Path, text: &[u8]) -> Result<(), CliError> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .ok_or_else(|| CliError::Usage(format!("{}: not a file path", path.display())))?;
    let tmp = dir.join(format!(
        ".{}.tmp{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    crate::rl::checkpoint::replace_durably(&tmp, path, text).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        CliError::io(path, "write", e)
    })
}
