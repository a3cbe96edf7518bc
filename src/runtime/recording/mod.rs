//! Record and replay: an instance's topics to and from MCAP files (`ac3 record`,
//! `ac3 replay`).
//!
//! File format (see `docs/recording.md`): standard MCAP, uncompressed chunks with message
//! indexes and a summary section, so the `mcap` CLI and Foxglove open it. One channel per
//! recorded topic, named by its iceoryx2 service (`ac3/<instance>/plant_state`), message
//! encoding `json`; one schema per message, encoding `jsonschema`, named by the wire type name
//! (`ac3mpc/PlantState/v1`). A message's `log_time` is when the recorder received it,
//! `publish_time` its `hop.publish_ns` (both `CLOCK_MONOTONIC` ns). A metadata record
//! `ac3mpc.recording` names the instance and mode and counts what was written and lost per topic.
//!
//! - [`codec`]: the JSON form and JSON Schema of the six messages.
//! - [`recorder`]: the subscriber process of `ac3 record`.
//! - [`replayer`]: reads a recording and replays its PlantStates into `ac3-mpc` and `ac3-agent`.

pub mod codec;
pub mod recorder;
pub mod replayer;

use std::path::PathBuf;

use super::error::RuntimeError;

/// MCAP message encoding of every channel.
pub const JSON_ENCODING: &str = "json";
/// MCAP schema encoding of every schema.
pub const SCHEMA_ENCODING: &str = "jsonschema";
/// Name of the metadata record that describes a recording.
pub const METADATA_NAME: &str = "ac3mpc.recording";

/// Why recording or replaying failed.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// The recording cannot be written (disk full, permissions) or read.
    #[error("{}: {reason}", path.display())]
    File { path: PathBuf, reason: String },
    /// Writing the MCAP stream failed.
    #[error("cannot write the recording: {0}")]
    Write(String),
    /// The file is not a complete, valid recording (exit 2).
    #[error("{}: {reason}", path.display())]
    Invalid { path: PathBuf, reason: String },
    /// iceoryx2 wait-set failure.
    #[error("{0}")]
    Ipc(String),
    /// A service-layer failure (ports, services, configs).
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
}

impl RecordError {
    fn write(e: impl std::fmt::Display) -> Self {
        RecordError::Write(e.to_string())
    }
}
