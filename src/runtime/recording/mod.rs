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

use iceoryx2::waitset::{WaitSetAttachmentError, WaitSetCreateError, WaitSetRunError};

use self::codec::DecodeError;
use super::error::RuntimeError;
use crate::ipc::Topic;

/// MCAP message encoding of every channel.
pub const JSON_ENCODING: &str = "json";
/// MCAP schema encoding of every schema.
pub const SCHEMA_ENCODING: &str = "jsonschema";
/// Name of the metadata record that describes a recording.
pub const METADATA_NAME: &str = "ac3mpc.recording";

/// What was being done to a file of the recording when the operating system refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FileOp {
    Create,
    Read,
    Flush,
    Sync,
    /// Renaming the finished `.part` file into place (the path is the target).
    Rename,
}

impl std::fmt::Display for FileOp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            FileOp::Create => "cannot create",
            FileOp::Read => "cannot read",
            FileOp::Flush => "cannot flush",
            FileOp::Sync => "cannot sync",
            FileOp::Rename => "cannot rename the finished .part file to",
        })
    }
}

/// Which part of the MCAP stream could not be written or read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum McapPart {
    /// The header (`WriteOptions::create`).
    Header,
    /// The `ac3mpc.recording` metadata record.
    Metadata,
    /// The summary section and footer.
    Summary,
    /// The footer of a file read back (missing when the file is truncated).
    Footer,
    /// The records of a file read back.
    Messages,
}

impl std::fmt::Display for McapPart {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            McapPart::Header => "the MCAP header",
            McapPart::Metadata => "the recording's metadata",
            McapPart::Summary => "the MCAP summary",
            McapPart::Footer => "its footer",
            McapPart::Messages => "its messages",
        })
    }
}

/// Why recording or replaying failed: one variant per operation, each with its cause and the
/// file or topic it concerns.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// A file of the recording cannot be created, read, flushed, synced or renamed (disk
    /// full, permissions).
    #[error("{}: {op}: {source}", path.display())]
    File {
        path: PathBuf,
        op: FileOp,
        #[source]
        source: std::io::Error,
    },
    /// The output path names a directory, not a file (exit 2).
    #[error("{}: not a file path", path.display())]
    NotAFile { path: PathBuf },
    /// Writing a part of the MCAP file failed.
    #[error("{}: cannot write {part}: {source}", path.display())]
    WriteFile {
        path: PathBuf,
        part: McapPart,
        #[source]
        source: mcap::McapError,
    },
    /// Writing a topic's schema, channel or messages failed.
    #[error("cannot write topic {topic} to the recording: {source}")]
    WriteTopic {
        topic: Topic,
        #[source]
        source: mcap::McapError,
    },
    /// A part of a file read back is not valid MCAP: truncated (a killed recorder, a cut
    /// copy), corrupt or not MCAP (exit 2).
    #[error("{}: not a complete MCAP file (cannot read {part}): {source}", path.display())]
    Unreadable {
        path: PathBuf,
        part: McapPart,
        #[source]
        source: mcap::McapError,
    },
    /// A recorded message does not decode (exit 2).
    #[error("{}: message {sequence} on {channel}: {source}", path.display())]
    BadMessage {
        path: PathBuf,
        sequence: u32,
        channel: String,
        #[source]
        source: DecodeError,
    },
    /// The file is valid MCAP but not a recording this build replays, by the rule in `reason`
    /// (exit 2).
    #[error("{}: {reason}", path.display())]
    Invalid { path: PathBuf, reason: String },
    /// The recorder's wait set cannot be created.
    #[error("cannot create the recorder's wait set: {0}")]
    WaitSetCreate(#[source] WaitSetCreateError),
    /// A topic's listener cannot be attached to the wait set.
    #[error("cannot attach topic {topic} to the recorder's wait set: {source}")]
    WaitSetAttach {
        topic: Topic,
        #[source]
        source: WaitSetAttachmentError,
    },
    /// Waiting on the wait set failed.
    #[error("the recorder's wait set failed: {0}")]
    WaitSetRun(#[source] WaitSetRunError),
    /// The thread that records the episode topic cannot be started.
    #[error("cannot start the episode recording thread: {0}")]
    EpisodeThreadSpawn(#[source] std::io::Error),
    /// The thread that records the episode topic panicked.
    #[error("the episode recording thread panicked")]
    EpisodeThreadPanicked,
    /// A service-layer failure (ports, services, configs).
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
}

impl RecordError {
    /// Whether the error is the user's input (exit 2): a recording that is not one, an output
    /// path that is not a file, or a service-layer usage error.
    pub fn is_bad_input(&self) -> bool {
        match self {
            RecordError::NotAFile { .. }
            | RecordError::Unreadable { .. }
            | RecordError::BadMessage { .. }
            | RecordError::Invalid { .. } => true,
            RecordError::Runtime(e) => e.exit_code() == 2,
            _ => false,
        }
    }
}
