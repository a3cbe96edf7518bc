//! Why a service, the launcher or the latency harness stopped with an error.
//!
//! One variant per cause, each keeping its source (`std::error::Error::source`), so a caller can
//! walk the chain while the user still reads one line naming the file, the field or the step.

use std::path::PathBuf;

use crate::config::ConfigError;
use crate::control::MpcError;
use crate::control::agent_stage::LayoutMismatch;
use crate::episode::SetupError;
use crate::ipc::IpcError;
use crate::ipc::names::NameError;
use crate::rl::RlError;
use crate::rl::checkpoint::CheckpointError;
use crate::runtime::bench::BenchError;
use crate::runtime::supervision::LaunchError;
use crate::runtime::training::TrainingThreadError;

/// A service error, with the exit code it maps to.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// Bad input: a config file, an argument, a checkpoint (exit 2).
    #[error("{0}")]
    Config(#[from] ConfigError),
    /// Bad input that is not a file's field (exit 2).
    #[error("{0}")]
    Usage(String),
    /// A Reset repeats an episode id this long-lived service has begun before (or goes back
    /// before it): its samples could pass for the earlier episode's. The service refuses the
    /// Reset with this message and stays up (exit 2 where it ends a command).
    #[error(
        "episode id {episode_id} does not follow episode {last}, which this process began \
         before: a client of long-lived services numbers its episodes after the last one \
         (the plant's retained summary and the services' retained reports, docs/services.md)"
    )]
    RepeatedEpisode { episode_id: u64, last: u64 },
    /// The instance already has a client that drives its episodes (exit 2).
    #[error("instance {instance} is busy: another client drives its episodes ({source})")]
    Busy {
        instance: String,
        #[source]
        source: Box<IpcError>,
    },
    /// The instance name configured in services.toml is not a valid name (exit 2).
    #[error("{}: instance: {source}", file.display())]
    ConfiguredInstance {
        file: PathBuf,
        #[source]
        source: Box<NameError>,
    },
    /// A policy checkpoint cannot be read (exit 2).
    #[error("checkpoint: {0}")]
    Checkpoint(#[source] CheckpointError),
    /// A checkpoint's policy cannot drive the controller (exit 2).
    #[error("{}: {source}", path.display())]
    Policy {
        path: PathBuf,
        #[source]
        source: Box<PolicyError>,
    },
    /// iceoryx2 setup or transfer failed (exit 1).
    #[error("ipc: {0}")]
    Ipc(#[from] IpcError),
    /// A file or directory could not be read, written or created (exit 1).
    #[error("{}: cannot {action}: {source}", path.display())]
    Io {
        path: PathBuf,
        /// What was attempted: "read", "write", "create", "copy".
        action: &'static str,
        #[source]
        source: std::io::Error,
    },
    /// The MPC of an episode could not be built (exit 1).
    #[error("mpc: {0}")]
    Mpc(#[from] MpcError),
    /// The episode could not be set up from its scenario (exit 1).
    #[error("episode: {0}")]
    Setup(#[from] SetupError),
    /// Training failed (exit 1).
    #[error("training: {0}")]
    Training(#[from] RlError),
    /// The training thread of `ac3-agent --train` stopped serving the agent (exit 1).
    #[error(transparent)]
    TrainingThread(#[from] TrainingThreadError),
    /// Starting, driving or stopping the service processes failed (exit 1).
    #[error(transparent)]
    Launch(#[from] LaunchError),
    /// The latency harness could not read or write what it measured (exit 1).
    #[error(transparent)]
    Bench(#[from] BenchError),
    /// A generated instance name was refused (exit 1; a user's name is checked when parsed).
    #[error(transparent)]
    InstanceName(#[from] NameError),
    /// The bridge's Zenoh session or ports failed (exit 1).
    #[error(transparent)]
    Bridge(#[from] crate::bridge::BridgeError),
    /// systemd's READY notification could not be sent: under `Type=notify` the unit would
    /// time out starting anyway (exit 1).
    #[error("{service}: systemd READY notification: {source}")]
    Ready {
        service: String,
        #[source]
        source: std::io::Error,
    },
    /// A background thread could not be started (exit 1).
    #[error("cannot start the {what} thread: {source}")]
    Thread {
        what: &'static str,
        #[source]
        source: std::io::Error,
    },
    /// The SIGINT/SIGTERM handler could not be installed (exit 1). The installation runs once
    /// per process and every later caller gets the same answer, so the cause is kept as text.
    #[error("cannot install the SIGINT/SIGTERM handler: {reason}")]
    SignalHandler { reason: String },
    /// A stop was requested before the work was done (exit 1).
    #[error("interrupted {during}")]
    Interrupted {
        /// Where: "after 1200 steps", "during start-up", ...
        during: String,
    },
    /// Not built yet: fails loudly rather than pretending (exit 1).
    #[error("{0} is not implemented yet")]
    Unimplemented(&'static str),
}

/// Why a checkpoint's policy cannot drive a controller.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// The network could not be built from the checkpoint's weights.
    #[error(transparent)]
    Network(#[from] RlError),
    /// The policy's inputs or outputs do not fit the controller.
    #[error(transparent)]
    Layout(#[from] LayoutMismatch),
}

impl RuntimeError {
    /// The process exit code for this error.
    pub fn exit_code(&self) -> u8 {
        match self {
            RuntimeError::Config(_)
            | RuntimeError::Usage(_)
            | RuntimeError::RepeatedEpisode { .. }
            | RuntimeError::Busy { .. }
            | RuntimeError::ConfiguredInstance { .. }
            | RuntimeError::Checkpoint(_)
            | RuntimeError::Policy { .. } => 2,
            _ => 1,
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

#[cfg(test)]
mod tests {
    use super::*;
    use std::error::Error;

    #[test]
    fn wrapped_errors_keep_their_source_and_one_line() {
        let e = RuntimeError::io(
            "/x/summary.json",
            "write",
            std::io::Error::new(std::io::ErrorKind::StorageFull, "no space left on device"),
        );
        assert_eq!(
            e.to_string(),
            "/x/summary.json: cannot write: no space left on device"
        );
        assert_eq!(e.source().unwrap().to_string(), "no space left on device");
        assert_eq!(e.exit_code(), 1);
        let e = RuntimeError::Thread {
            what: "training",
            source: std::io::Error::other("resource temporarily unavailable"),
        };
        assert!(e.source().is_some() && !e.to_string().contains('\n'));
        let e = RuntimeError::Interrupted {
            during: "after 12 steps".into(),
        };
        assert_eq!(e.to_string(), "interrupted after 12 steps");
    }
}
