//! Why a bridge stopped: the Zenoh session or one of its per-topic ports failed, or a topic's
//! thread died. Always built (no zenoh types: Zenoh's errors are boxed `std::error::Error`s),
//! so that [`crate::runtime::RuntimeError`] has one variant for it with or without the feature.

/// Zenoh's error type, as it reaches the bridge.
pub type NetworkError = Box<dyn std::error::Error + Send + Sync>;

/// A bridge error (exit 1: the network or a peer, not the user's input).
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// The Zenoh session could not be opened (the config's endpoints, a port in use, ...).
    #[error("zenoh: cannot open the session: {source}")]
    Session {
        #[source]
        source: NetworkError,
    },
    /// A Zenoh publisher, subscriber or matching listener of one key expression failed.
    #[error("zenoh: {what} {key}: {source}")]
    Port {
        /// What was attempted: "cannot declare the publisher of", "subscriber of", ...
        what: &'static str,
        /// The key expression, `ac3/<instance>/<topic>`.
        key: String,
        #[source]
        source: NetworkError,
    },
    /// A topic's forwarding thread panicked.
    #[error("the {topic} thread panicked")]
    ThreadPanicked { topic: &'static str },
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::error::Error;

    #[test]
    fn a_port_error_keeps_its_cause_and_one_line() {
        let e = BridgeError::Port {
            what: "cannot declare the subscriber of",
            key: "ac3/car1/command".into(),
            source: "address in use".into(),
        };
        assert_eq!(
            e.to_string(),
            "zenoh: cannot declare the subscriber of ac3/car1/command: address in use"
        );
        assert_eq!(e.source().unwrap().to_string(), "address in use");
    }
}
