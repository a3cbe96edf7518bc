//! Why a service or the launcher stopped with an error.

use crate::config::ConfigError;
use crate::ipc::IpcError;

/// A service error, with the exit code it maps to.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// Bad input: a config file, an argument, a checkpoint (exit 2).
    #[error("{0}")]
    Config(#[from] ConfigError),
    /// Bad input that is not a file's field (exit 2).
    #[error("{0}")]
    Usage(String),
    /// iceoryx2 setup or transfer failed (exit 1).
    #[error("ipc: {0}")]
    Ipc(#[from] IpcError),
    /// The run failed (exit 1).
    #[error("{0}")]
    Failed(String),
    /// Not built yet: fails loudly rather than pretending (exit 1).
    #[error("{0} is not implemented yet")]
    Unimplemented(&'static str),
}

impl RuntimeError {
    /// The process exit code for this error.
    pub fn exit_code(&self) -> u8 {
        match self {
            RuntimeError::Config(_) | RuntimeError::Usage(_) => 2,
            _ => 1,
        }
    }
}
