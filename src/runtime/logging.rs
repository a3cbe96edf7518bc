//! Diagnostics through `tracing`: one line per event on stderr, filtered by `--log-level` or
//! `RUST_LOG` (default `info`).
//!
//! Journald-friendly: no ANSI colours unless stderr is a terminal, and no time stamp of our own
//! when stderr is connected to the journal (`JOURNAL_STREAM` is set by systemd), which stamps
//! every line itself. Reports (stdout) and the final one-line `error:` of a failed command are
//! not log events and stay as they are.
//!
//! Logging is for set-up, shutdown and rare fault paths only: nothing on the per-step path of
//! the services logs, so the loops never format or allocate for it.

use std::io::IsTerminal;

use tracing_subscriber::EnvFilter;

/// Default filter when neither `--log-level` nor `RUST_LOG` is given.
pub const DEFAULT_FILTER: &str = "info";

/// Installs the process's log subscriber. `level` (the `--log-level` flag) is a level
/// (`error`, `warn`, `info`, `debug`, `trace`) or a full `RUST_LOG`-style directive list, and
/// takes precedence over `RUST_LOG`. A bad filter is an error naming it.
pub fn init(level: Option<&str>) -> Result<(), String> {
    let filter = match level {
        Some(l) => EnvFilter::try_new(l).map_err(|e| format!("--log-level {l:?}: {e}"))?,
        None => match std::env::var("RUST_LOG") {
            Ok(v) if !v.trim().is_empty() => {
                EnvFilter::try_new(&v).map_err(|e| format!("RUST_LOG={v:?}: {e}"))?
            }
            _ => EnvFilter::new(DEFAULT_FILTER),
        },
    };
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_target(false);
    // A second call (tests, a library user with its own subscriber) keeps the first one.
    let _ = if std::env::var_os("JOURNAL_STREAM").is_some() {
        builder.without_time().try_init()
    } else {
        builder.try_init()
    };
    Ok(())
}
