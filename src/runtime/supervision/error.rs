//! Why starting, driving or stopping the service processes failed: one small enum for the
//! launcher's operations ([`LaunchError`]), with the exit of a child ([`ServiceExit`]) and the
//! failures of an orderly shutdown ([`ShutdownFailures`]) as values a caller can inspect.

use std::fmt;
use std::path::PathBuf;
use std::process::ExitStatus;
use std::time::Duration;

use crate::ipc::Topic;

/// How a child process ended: its exit code or the signal that killed it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServiceExit(pub ExitStatus);

impl fmt::Display for ServiceExit {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use std::os::unix::process::ExitStatusExt;
        match (self.0.code(), self.0.signal()) {
            (Some(code), _) => write!(f, "exit code {code}"),
            (None, Some(sig)) => write!(f, "signal {sig}"),
            _ => write!(f, "{}", self.0),
        }
    }
}

/// One service that did not stop cleanly after SIGTERM.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ShutdownFailure {
    /// It exited, but unsuccessfully.
    Exited {
        service: &'static str,
        exit: ServiceExit,
    },
    /// It did not exit within the grace period and was killed.
    Killed {
        service: &'static str,
        grace: Duration,
    },
}

impl fmt::Display for ShutdownFailure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ShutdownFailure::Exited { service, exit } => write!(f, "{service} exited with {exit}"),
            ShutdownFailure::Killed { service, grace } => write!(
                f,
                "{service} did not exit within {grace:?} of SIGTERM and was killed"
            ),
        }
    }
}

/// Every service that did not stop cleanly, shown on one line separated by `; `.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ShutdownFailures(pub Vec<ShutdownFailure>);

impl fmt::Display for ShutdownFailures {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, failure) in self.0.iter().enumerate() {
            if i > 0 {
                f.write_str("; ")?;
            }
            write!(f, "{failure}")?;
        }
        Ok(())
    }
}

/// What the start-up handshake was still waiting for when its time ran out.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StartupWait {
    /// Not every service had subscribed to the episode-control topic.
    Control {
        delivered: usize,
        of: usize,
        instance: String,
    },
    /// A service had not yet subscribed to one of its data topics.
    DataTopic {
        service: &'static str,
        instance: String,
        topic: Topic,
    },
    /// A remote `service` (behind `ac3-bridge`) had not reported: neither its announcement
    /// nor a report of an earlier episode came back through the bridges.
    RemoteReport {
        service: &'static str,
        instance: String,
        topic: Topic,
    },
    /// `ac3 run --attach`: the topic that `service` alone publishes had `publishers`
    /// publishers, not one (0: the service is not running).
    Attached {
        service: &'static str,
        instance: String,
        topic: Topic,
        publishers: usize,
    },
}

impl fmt::Display for StartupWait {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            StartupWait::Control {
                delivered,
                of,
                instance,
            } => write!(
                f,
                "only {delivered} of {of} services subscribed to ac3/{instance}/episode"
            ),
            StartupWait::DataTopic {
                service,
                instance,
                topic,
            } => write!(f, "{service} has not subscribed to ac3/{instance}/{topic}"),
            StartupWait::RemoteReport {
                service,
                instance,
                topic,
            } => write!(
                f,
                "the remote {service} of instance {instance} (start it and ac3-bridge on \
                 the controllers' host first) has not reported on ac3/{instance}/{topic} \
                 through ac3-bridge"
            ),
            StartupWait::Attached {
                service,
                instance,
                topic,
                publishers: 0,
            } => write!(
                f,
                "no {service} runs on instance {instance} (nothing publishes \
                 ac3/{instance}/{topic}); start the instance's services first, e.g. \
                 `systemctl start ac3@{instance}.target`, with the same iceoryx2 root and prefix"
            ),
            StartupWait::Attached {
                service,
                instance,
                topic,
                publishers,
            } => write!(
                f,
                "ac3/{instance}/{topic} has {publishers} publishers, where only {service} \
                 should publish: another process created the topic with spare slots"
            ),
        }
    }
}

/// Why the launcher (or the replayer, which starts services the same way) failed. Exit 1.
#[derive(Debug, thiserror::Error)]
pub enum LaunchError {
    /// The path of the running executable, next to which the services are installed, is
    /// unknown.
    #[error("cannot locate the running executable: {0}")]
    LocateExecutable(#[source] std::io::Error),
    /// The running executable's path has no directory.
    #[error("{}: no parent directory", path.display())]
    NoBinDir { path: PathBuf },
    /// A service binary is not where the launcher looks for it.
    #[error(
        "{}: service binary not found (build with `cargo build --release --bins`)",
        path.display()
    )]
    BinaryMissing { path: PathBuf },
    /// A service binary could not be started.
    #[error("cannot start {}: {source}", path.display())]
    Spawn {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The state of a child could not be queried.
    #[error("{service}: {source}")]
    Wait {
        service: &'static str,
        #[source]
        source: std::io::Error,
    },
    /// A service exited while it was needed (unsupervised).
    #[error("{service} exited early ({exit})")]
    ExitedEarly {
        service: &'static str,
        exit: ServiceExit,
    },
    /// A supervised service exited once more than its restarts allow.
    #[error("{service} exited ({exit}) after {restarts} restarts; the limit is {limit}")]
    RestartsUsedUp {
        service: &'static str,
        exit: ServiceExit,
        restarts: u32,
        limit: u32,
    },
    /// The services did not all subscribe within the start-up timeout.
    #[error("{waiting_for} within {timeout_s} s")]
    StartupTimeout {
        waiting_for: StartupWait,
        timeout_s: f64,
    },
    /// Not every service took the Reset of an episode.
    #[error("episode {episode}: only {delivered} of {of} services received the reset")]
    ResetNotDelivered {
        episode: u64,
        delivered: usize,
        of: usize,
    },
    /// The plant published no summary of the running episode within the run's time limit.
    #[error("no run summary on ac3/{instance}/summary before the run's time limit")]
    NoSummary { instance: String },
    /// A stop was requested and the plant did not answer it with a summary.
    #[error("interrupted, and the plant sent no summary")]
    NoSummaryAfterStop,
    /// Services did not stop cleanly.
    #[error("{0}")]
    Shutdown(ShutdownFailures),
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::RuntimeError;
    use std::error::Error;
    use std::os::unix::process::ExitStatusExt;

    #[test]
    fn launch_errors_are_one_line_and_keep_their_source() {
        let e = RuntimeError::from(LaunchError::Spawn {
            path: "/opt/ac3/ac3-mpc".into(),
            source: std::io::Error::from(std::io::ErrorKind::PermissionDenied),
        });
        let text = e.to_string();
        assert!(
            text.starts_with("cannot start /opt/ac3/ac3-mpc: ") && !text.contains('\n'),
            "{text}"
        );
        // The wrapper is transparent: its message is the launch error's, and the chain goes
        // on with the launch error's cause, the io::Error, so no line is said twice.
        assert!(matches!(e, RuntimeError::Launch(LaunchError::Spawn { .. })));
        let io = e.source().expect("the io error");
        assert_eq!(
            io.downcast_ref::<std::io::Error>().map(|e| e.kind()),
            Some(std::io::ErrorKind::PermissionDenied)
        );
        assert!(io.source().is_none());
        assert_eq!(e.exit_code(), 1);
    }

    #[test]
    fn exits_and_shutdown_failures_name_the_service() {
        let e = LaunchError::RestartsUsedUp {
            service: "ac3-agent",
            exit: ServiceExit(ExitStatus::from_raw(9)),
            restarts: 3,
            limit: 3,
        };
        assert_eq!(
            e.to_string(),
            "ac3-agent exited (signal 9) after 3 restarts; the limit is 3"
        );
        let e = LaunchError::Shutdown(ShutdownFailures(vec![
            ShutdownFailure::Exited {
                service: "ac3-plant",
                exit: ServiceExit(ExitStatus::from_raw(1 << 8)),
            },
            ShutdownFailure::Killed {
                service: "ac3-mpc",
                grace: Duration::from_secs(1),
            },
        ]));
        assert_eq!(
            e.to_string(),
            "ac3-plant exited with exit code 1; ac3-mpc did not exit within 1s of SIGTERM and was killed"
        );
        let e = LaunchError::StartupTimeout {
            waiting_for: StartupWait::DataTopic {
                service: "ac3-mpc",
                instance: "x".into(),
                topic: Topic::AgentAction,
            },
            timeout_s: 10.0,
        };
        assert!(
            e.to_string()
                .starts_with("ac3-mpc has not subscribed to ac3/x/")
        );
        assert!(e.to_string().ends_with(" within 10 s"), "{e}");
        let e = LaunchError::StartupTimeout {
            waiting_for: StartupWait::RemoteReport {
                service: "ac3-agent",
                instance: "car1".into(),
                topic: Topic::AgentReport,
            },
            timeout_s: 20.0,
        };
        assert_eq!(
            e.to_string(),
            "the remote ac3-agent of instance car1 (start it and ac3-bridge on the controllers' \
             host first) has not reported on ac3/car1/agent_report through ac3-bridge within 20 s"
        );
    }
}
