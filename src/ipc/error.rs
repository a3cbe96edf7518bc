//! Errors of the IPC layer.

use std::path::PathBuf;

use iceoryx2::port::listener::ListenerWaitError;
use iceoryx2::port::notifier::NotifierNotifyError;
use iceoryx2::port::{LoanError, ReceiveError, SendError};

use super::messages::MessageError;
use super::names::{NameError, Topic};

/// A failed per-message operation. `Copy`, so that it is produced without allocation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TransferFailure {
    Loan(LoanError),
    Send(SendError),
    Receive(ReceiveError),
    Notify(NotifierNotifyError),
    Wait(ListenerWaitError),
    Connection,
}

/// Everything that can go wrong in the IPC layer. Setup errors carry text; per-message errors
/// ([`IpcError::Transfer`], [`IpcError::Invalid`]) carry only `Copy` data.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    #[error(transparent)]
    Name(#[from] NameError),
    #[error("iceoryx2 config {}: {reason}", path.display())]
    Config { path: PathBuf, reason: String },
    #[error("cannot create iceoryx2 node {name:?}: {reason}")]
    Node { name: String, reason: String },
    #[error("service {service}: cannot open or create: {reason}")]
    Service { service: String, reason: String },
    /// The topic's only publisher slot is taken: another process (a running launcher, a
    /// service of the same instance) publishes there.
    #[error(
        "service {service} already has its publisher: another process of this instance publishes there"
    )]
    PublisherTaken { service: String },
    #[error("service {service}: cannot create the {port}: {reason}")]
    Port {
        service: String,
        port: &'static str,
        reason: String,
    },
    #[error("topic {topic}: {failure:?}")]
    Transfer {
        topic: Topic,
        failure: TransferFailure,
    },
    #[error("refusing to send an invalid message: {0}")]
    Invalid(MessageError),
    #[error("waitset: {0}")]
    WaitSet(String),
}
