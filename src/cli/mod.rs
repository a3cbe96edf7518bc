//! The `ac3` command line: one module per subcommand, each with its `Args` and `run`.
//!
//! Exit codes: 0 success, 1 a run that failed, 2 bad input (arguments, configs, problem files,
//! checkpoints). Errors are one line on stderr, never a panic or a backtrace.

use std::path::{Path, PathBuf};

use clap::{Parser, Subcommand};

use crate::config::{self, ConfigError};
use crate::control::ControllerKind;
use crate::control::MpcError;
use crate::control::kind::UnknownController;
use crate::episode::SetupError;
use crate::episode::closed_loop::ClosedLoopError;
use crate::episode::env::EnvError;
use crate::eval::figures::FigureError;
use crate::plant::PlantError;
use crate::rl::RlError;
use crate::rl::checkpoint::CheckpointError;
use crate::runtime::RuntimeError;
use crate::runtime::recording::RecordError;

/// `println!` for a command's report on stdout, through [`report`]: evaluates to
/// `Result<(), CliError>`, so a call site writes `outln!(…)?`.
macro_rules! outln {
    ($($arg:tt)*) => {
        $crate::cli::report(&format!("{}\n", format_args!($($arg)*)))
    };
}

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

/// A failed subcommand, with the exit code it maps to. A variant wraps the domain error that
/// caused it (`std::error::Error::source` walks the chain); its message stays one line naming
/// the file, the field or the option and the rule.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    /// Bad input: a config, a problem file, a checkpoint or an argument value (exit 2).
    #[error("{0}")]
    Config(#[from] ConfigError),
    /// Bad input that is not a file's field: an unknown name, inconsistent arguments (exit 2).
    #[error("{0}")]
    Usage(String),
    /// A controller name that is not one of the controllers (exit 2).
    #[error(transparent)]
    Controller(#[from] UnknownController),
    /// A checkpoint given as input cannot be read or does not fit (exit 2).
    #[error(transparent)]
    Checkpoint(CheckpointError),
    /// A controller's checkpoint is missing or unreadable; says how to train one (exit 2).
    #[error("{source} (train it with `ac3 train --controller {controller} --out {dir}`)")]
    PolicyCheckpoint {
        controller: ControllerKind,
        /// Where `ac3 train` would write it.
        dir: String,
        #[source]
        source: CheckpointError,
    },
    /// The plant's settings do not make a plant (exit 2).
    #[error(transparent)]
    Plant(#[from] PlantError),
    /// `--rate-hz` makes the services' settings invalid (exit 2).
    #[error("--rate-hz {rate_hz}: {source} (in {})", file.display())]
    RateOverride {
        rate_hz: f64,
        /// The user's services.toml (not the private copy that carries the override).
        file: PathBuf,
        #[source]
        source: Box<ConfigError>,
    },
    /// A service-layer error (the launcher, the harness, training through the services), with
    /// its cause chain and its own exit code.
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    /// Recording or replaying failed (exit 2 for a file that is not a valid recording).
    #[error(transparent)]
    Record(#[from] RecordError),
    /// The report could not be written to stdout (exit 1).
    #[error("cannot write the output: {0}")]
    Stdout(#[source] std::io::Error),
    /// A JSON report could not be formatted (exit 1).
    #[error("cannot format the JSON report: {0}")]
    Json(#[from] serde_json::Error),
    /// A derived config file could not be formatted (exit 1).
    #[error("{}: cannot format as TOML: {source}", path.display())]
    Toml {
        path: PathBuf,
        #[source]
        source: toml::ser::Error,
    },
    /// The MPC could not be built or prepared (exit 1).
    #[error(transparent)]
    Mpc(#[from] MpcError),
    /// An episode could not be set up from its scenario (exit 1).
    #[error(transparent)]
    Setup(#[from] SetupError),
    /// A training environment could not be built (exit 1).
    #[error(transparent)]
    Env(#[from] EnvError),
    /// Training, a policy or a checkpoint write failed (exit 1).
    #[error(transparent)]
    Training(#[from] RlError),
    /// A checkpoint's policy could not be built (exit 1).
    #[error("{}: {source}", path.display())]
    Policy {
        path: PathBuf,
        #[source]
        source: RlError,
    },
    /// One episode of `ac3 eval` failed (exit 1).
    #[error("{scenario} {controller}: {source}")]
    Episode {
        scenario: String,
        controller: ControllerKind,
        #[source]
        source: Box<ClosedLoopError>,
    },
    /// Training through the services ended without a final checkpoint it can read (exit 1).
    #[error("the agent left no usable final checkpoint: {0}")]
    NoFinalCheckpoint(#[source] CheckpointError),
    /// The agent's episode log is not in its format (exit 1).
    #[error("{}: {problem}", path.display())]
    EpisodeLog { path: PathBuf, problem: String },
    /// The agent did not log an episode's return in time (exit 1).
    #[error("{}: the agent logged no return for episode {episode} within {timeout:?}", path.display())]
    EpisodeNotLogged {
        path: PathBuf,
        episode: u64,
        timeout: std::time::Duration,
    },
    /// Training was stopped by SIGINT/SIGTERM; what was trained is saved (exit 1).
    #[error("interrupted after {after}; checkpoint saved to {} ({next})", checkpoint.display())]
    Interrupted {
        /// "1200 steps", "3 episodes".
        after: String,
        checkpoint: PathBuf,
        /// How to go on: "continue with --resume", or how to run an unfinished phase again.
        next: String,
    },
    /// `ac3 eval` ran, and a figure could not be drawn or written (exit 1).
    #[error("figures not written to {}: {source}", dir.display())]
    Figures {
        dir: PathBuf,
        #[source]
        source: FigureError,
    },
    /// `ac3 eval --compare-backends`: the active-set backend's plans differ from clarabel's
    /// beyond the bound, or clarabel failed on QPs it was given (exit 1).
    #[error(
        "backend comparison: {above_bound} QPs above |du| {bound:e} (max {max_du:.2e}), {reference_failed} clarabel failures"
    )]
    BackendsDiffer {
        above_bound: u64,
        bound: f64,
        max_du: f64,
        reference_failed: u64,
    },
    /// An episode of `ac3 run` ended without completing (the first such episode; exit 1).
    #[error("episode {episode} did not complete: {status}")]
    EpisodeIncomplete { episode: u64, status: &'static str },
    /// A service refused an episode's Reset, which then ended at once (exit 2: the request
    /// does not fit the service, e.g. a controller its checkpoint was not trained for).
    #[error(
        "episode {episode} was refused by {services}; the service's log says why (its stderr, \
         or `journalctl -u 'ac3-*@INSTANCE.service'` for the systemd units)"
    )]
    EpisodeRefused { episode: u64, services: String },
    /// An episode's run summary carries a status this build does not know (exit 1).
    #[error("episode {episode}: run summary has unknown status {status}")]
    UnknownRunStatus { episode: u64, status: u32 },
    /// `ac3 solve`: the QP failed; the plan printed is the initial guess (exit 1).
    #[error("solve failed: {status} (the plan printed is the initial guess)")]
    SolveFailed { status: &'static str },
    /// `ac3 replay`: replayed commands differ from the recording or are missing (exit 1).
    #[error(
        "{}: {differing} replayed command(s) differ from the recording or are missing",
        file.display()
    )]
    ReplayDiffers { file: PathBuf, differing: usize },
    /// `ac3 soak`: the soak's verdict is a failure, for the reasons listed (RSS growth,
    /// deadline misses, a failed episode, a failed shutdown, whose error is the source; exit 1).
    #[error("soak failed: {}", failures.join("; "))]
    SoakFailed {
        failures: Vec<String>,
        #[source]
        shutdown: Option<Box<RuntimeError>>,
    },
    /// Not built yet: fails loudly rather than pretending (exit 1).
    #[error("`ac3 {0}` is not implemented yet")]
    Unimplemented(&'static str),
}

impl CliError {
    /// The process exit code for this error: 2 for bad input (a config, an argument, a
    /// checkpoint, a recording, a service-layer usage error), 1 otherwise.
    pub fn exit_code(&self) -> u8 {
        match self {
            CliError::Config(_)
            | CliError::Usage(_)
            | CliError::Controller(_)
            | CliError::Checkpoint(_)
            | CliError::PolicyCheckpoint { .. }
            | CliError::Plant(_)
            | CliError::RateOverride { .. }
            | CliError::EpisodeRefused { .. } => 2,
            CliError::Runtime(e) => e.exit_code(),
            CliError::Record(RecordError::Runtime(e)) => e.exit_code(),
            CliError::Record(e) if e.is_bad_input() => 2,
            CliError::Record(_) => 1,
            CliError::Stdout(_)
            | CliError::Json(_)
            | CliError::Toml { .. }
            | CliError::Mpc(_)
            | CliError::Setup(_)
            | CliError::Env(_)
            | CliError::Training(_)
            | CliError::Policy { .. }
            | CliError::Episode { .. }
            | CliError::NoFinalCheckpoint(_)
            | CliError::EpisodeLog { .. }
            | CliError::EpisodeNotLogged { .. }
            | CliError::Interrupted { .. }
            | CliError::Figures { .. }
            | CliError::BackendsDiffer { .. }
            | CliError::EpisodeIncomplete { .. }
            | CliError::UnknownRunStatus { .. }
            | CliError::SolveFailed { .. }
            | CliError::ReplayDiffers { .. }
            | CliError::SoakFailed { .. }
            | CliError::Unimplemented(_) => 1,
        }
    }

    /// An I/O error on `path` while attempting `action` ("read", "write", "create", "copy"):
    /// [`RuntimeError::Io`], one kind of file error for every layer (exit 1).
    pub fn io(path: impl Into<PathBuf>, action: &'static str, source: std::io::Error) -> Self {
        Self::Runtime(RuntimeError::io(path, action, source))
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

/// Set once stdout's reader has gone: every later report is dropped without a write.
static STDOUT_GONE: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Writes `text` to stdout, flushed. `Ok(false)` when the reader has gone (`ac3 … | head`):
/// the caller ends quietly, as a Unix filter does, where `println!` would panic. Every later
/// call returns `Ok(false)` at once.
pub(crate) fn write_stdout(text: &str) -> Result<bool, CliError> {
    use std::io::Write;
    use std::sync::atomic::Ordering;
    if STDOUT_GONE.load(Ordering::Relaxed) {
        return Ok(false);
    }
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|_| out.flush()) {
        Ok(()) => Ok(true),
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => {
            STDOUT_GONE.store(true, Ordering::Relaxed);
            Ok(false)
        }
        Err(e) => Err(CliError::Stdout(e)),
    }
}

/// Writes a report to stdout ([`write_stdout`]). A reader that went away is not an error
/// here: the command still finishes its work (files, checkpoints and recordings are written
/// in full) and exits with its own code; only the rest of the report is dropped. Any other
/// write error is [`CliError::Stdout`] (exit 1).
pub(crate) fn report(text: &str) -> Result<(), CliError> {
    write_stdout(text).map(|_| ())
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ipc::Topic;
    use crate::runtime::recording::{FileOp, McapPart};
    use crate::runtime::supervision::LaunchError;
    use iceoryx2::waitset::WaitSetAttachmentError;
    use std::error::Error;

    /// The messages of the chain below `e`, outermost first.
    fn causes(e: &dyn Error) -> Vec<String> {
        std::iter::successors(e.source(), |e| (*e).source())
            .map(|e| e.to_string())
            .collect()
    }

    #[test]
    fn a_launch_failure_keeps_its_chain_its_line_and_exit_code() {
        let e = CliError::from(RuntimeError::from(LaunchError::Spawn {
            path: "/opt/ac3/ac3-plant".into(),
            source: std::io::Error::other("exec format error"),
        }));
        assert_eq!(
            e.to_string(),
            "cannot start /opt/ac3/ac3-plant: exec format error"
        );
        // CliError and RuntimeError wrap transparently: the message is the launch error's and
        // the chain continues with its cause, the io::Error, once.
        assert!(matches!(
            &e,
            CliError::Runtime(RuntimeError::Launch(LaunchError::Spawn { .. }))
        ));
        assert_eq!(causes(&e), ["exec format error"]);
        assert!(
            e.source()
                .unwrap()
                .downcast_ref::<std::io::Error>()
                .is_some()
        );
        assert_eq!(e.exit_code(), 1);
    }

    #[test]
    fn a_missing_policy_names_the_file_and_how_to_train_it() {
        let e = CliError::PolicyCheckpoint {
            controller: ControllerKind::Ac3Mpc,
            dir: "checkpoints/ac3mpc".into(),
            source: CheckpointError::Io {
                file: "checkpoints/ac3mpc/final.safetensors".into(),
                action: "checkpoint not found",
                source: std::io::Error::from(std::io::ErrorKind::NotFound),
            },
        };
        let text = e.to_string();
        assert!(
            text.starts_with("checkpoints/ac3mpc/final.safetensors: checkpoint not found: ")
                && text.ends_with(
                    "(train it with `ac3 train --controller ac3mpc --out checkpoints/ac3mpc`)"
                )
                && !text.contains('\n'),
            "{text}"
        );
        assert!(
            e.source()
                .unwrap()
                .downcast_ref::<CheckpointError>()
                .is_some()
        );
        assert_eq!(e.exit_code(), 2);
    }

    #[test]
    fn exit_codes_follow_the_cause() {
        let config = || ConfigError::Invalid {
            file: "services.toml".into(),
            field: "budgets.mpc_us".into(),
            message: "must exceed the solve time".into(),
        };
        let e = CliError::RateOverride {
            rate_hz: 50.0,
            file: "configs/services.toml".into(),
            source: Box::new(config()),
        };
        assert_eq!(
            e.to_string(),
            "--rate-hz 50: services.toml: budgets.mpc_us: must exceed the solve time (in configs/services.toml)"
        );
        assert_eq!(e.source().unwrap().to_string(), config().to_string());
        assert_eq!(e.exit_code(), 2);
        let e = CliError::Episode {
            scenario: "T1_C".into(),
            controller: ControllerKind::Ac3Mpc,
            source: Box::new(ClosedLoopError::Setup(SetupError::Config(config()))),
        };
        assert!(
            e.to_string().starts_with("T1_C ac3mpc: services.toml: "),
            "{e}"
        );
        assert_eq!(causes(&e).len(), 2);
        assert_eq!(e.exit_code(), 1);
        let invalid = RecordError::Invalid {
            path: "x.mcap".into(),
            reason: "not a complete MCAP file".into(),
        };
        assert_eq!(CliError::from(invalid).exit_code(), 2);
        let usage = RecordError::Runtime(RuntimeError::Usage("busy".into()));
        assert_eq!(CliError::from(usage).exit_code(), 2);
        let write = CliError::from(RecordError::File {
            path: "runs/x.mcap.part".into(),
            op: FileOp::Sync,
            source: std::io::Error::other("disk full"),
        });
        assert_eq!(
            write.to_string(),
            "runs/x.mcap.part: cannot sync: disk full"
        );
        assert_eq!(causes(&write), ["disk full"]);
        assert_eq!(write.exit_code(), 1);
        let spawn = RecordError::EpisodeThreadSpawn(std::io::Error::other("no threads"));
        assert_eq!(causes(&spawn), ["no threads"]);
        assert_eq!(CliError::from(spawn).exit_code(), 1);
        let attach = RecordError::WaitSetAttach {
            topic: Topic::PlantState,
            source: WaitSetAttachmentError::InsufficientCapacity,
        };
        assert!(attach.to_string().contains("plant_state"), "{attach}");
        assert_eq!(causes(&attach).len(), 1);
        let footer = RecordError::Unreadable {
            path: "cut.mcap".into(),
            part: McapPart::Footer,
            source: mcap::McapError::BadFooter,
        };
        assert!(
            footer
                .to_string()
                .starts_with("cut.mcap: not a complete MCAP file (cannot read its footer): "),
            "{footer}"
        );
        assert_eq!(CliError::from(footer).exit_code(), 2);
        let not_a_file = RecordError::NotAFile {
            path: "runs/".into(),
        };
        assert_eq!(CliError::from(not_a_file).exit_code(), 2);
        let e = CliError::from("pid".parse::<ControllerKind>().unwrap_err());
        assert_eq!(e.exit_code(), 2);
    }

    #[test]
    fn a_failed_verdict_is_one_line_with_its_context_and_exit_1() {
        let verdicts = [
            CliError::EpisodeIncomplete {
                episode: 3,
                status: "safe stop",
            },
            CliError::UnknownRunStatus {
                episode: 2,
                status: 9,
            },
            CliError::SolveFailed {
                status: "max_iterations",
            },
            CliError::ReplayDiffers {
                file: "runs/a.mcap".into(),
                differing: 4,
            },
            CliError::BackendsDiffer {
                above_bound: 2,
                bound: 1e-6,
                max_du: 3e-6,
                reference_failed: 0,
            },
        ];
        let lines = verdicts.map(|v| {
            assert_eq!(v.exit_code(), 1, "{v}");
            v.to_string()
        });
        assert_eq!(
            lines,
            [
                "episode 3 did not complete: safe stop",
                "episode 2: run summary has unknown status 9",
                "solve failed: max_iterations (the plan printed is the initial guess)",
                "runs/a.mcap: 4 replayed command(s) differ from the recording or are missing",
                "backend comparison: 2 QPs above |du| 1e-6 (max 3.00e-6), 0 clarabel failures",
            ]
        );
        let soak = CliError::SoakFailed {
            failures: vec![
                "12 deadline misses".into(),
                "shutdown: mpc did not stop".into(),
            ],
            shutdown: Some(Box::new(RuntimeError::Usage("mpc did not stop".into()))),
        };
        assert_eq!(
            soak.to_string(),
            "soak failed: 12 deadline misses; shutdown: mpc did not stop"
        );
        assert_eq!(
            causes(&soak).first().map(String::as_str),
            Some("mpc did not stop")
        );
        assert_eq!(soak.exit_code(), 1);
        let figures = CliError::Figures {
            dir: "runs/eval".into(),
            source: FigureError::Empty {
                path: "runs/eval/fig2_rms.png".into(),
                what: "no rows".into(),
            },
        };
        assert_eq!(
            figures.to_string(),
            "figures not written to runs/eval: runs/eval/fig2_rms.png: nothing to plot: no rows"
        );
        assert_eq!(causes(&figures).len(), 1);
        assert_eq!(figures.exit_code(), 1);
    }
}
