//! Diagnostics through `tracing`: one line per event on stderr, filtered by `--log-level` or
//! `RUST_LOG` (default `info`).
//!
//! Journald-friendly: no ANSI colours unless stderr is a terminal, and, when stderr is
//! connected to the journal (`JOURNAL_STREAM` is set by systemd), no time stamp of our own (the
//! journal stamps every line) and a syslog priority prefix (`<3>` error, `<4>` warning, `<6>`
//! info, `<7>` debug and trace, sd-daemon(3)) that journald turns into the entry's `PRIORITY`
//! field, so `journalctl -p warning` shows the warnings and errors of a service only. Reports
//! (stdout) and the final one-line `error:` of a failed command are not log events and stay as
//! they are.
//!
//! Logging is for set-up, shutdown and rare fault paths only: nothing on the per-step path of
//! the services logs, so the loops never format or allocate for it.

use std::fmt;
use std::io::IsTerminal;

use tracing::{Event, Level, Subscriber};
use tracing_subscriber::EnvFilter;
use tracing_subscriber::fmt::format::{self, FormatEvent, FormatFields, Writer};
use tracing_subscriber::fmt::{FmtContext, MakeWriter};
use tracing_subscriber::registry::LookupSpan;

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
    let output = if std::env::var_os("JOURNAL_STREAM").is_some() {
        Output::Journal
    } else {
        Output::Stderr {
            ansi: std::io::stderr().is_terminal(),
        }
    };
    // A second call (tests, a library user with its own subscriber) keeps the first one.
    let _ = tracing::subscriber::set_global_default(subscriber(filter, output, std::io::stderr));
    Ok(())
}

/// Where the log lines go, which decides their shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Output {
    /// A terminal, a file or a pipe: time stamp, level, message; colours if `ansi`.
    Stderr { ansi: bool },
    /// systemd's journal: priority prefix, level, message; no time stamp, no colours.
    Journal,
}

/// The subscriber [`init`] installs, writing to `writer` (tests pass a buffer).
pub fn subscriber<W>(
    filter: EnvFilter,
    output: Output,
    writer: W,
) -> Box<dyn Subscriber + Send + Sync>
where
    W: for<'w> MakeWriter<'w> + Send + Sync + 'static,
{
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(writer)
        .with_target(false);
    match output {
        Output::Stderr { ansi } => Box::new(builder.with_ansi(ansi).finish()),
        Output::Journal => Box::new(
            builder
                .with_ansi(false)
                .event_format(SyslogPriority(
                    format::Format::default().without_time().with_target(false),
                ))
                .finish(),
        ),
    }
}

/// The sd-daemon(3) priority of a `tracing` level (syslog: 3 error, 4 warning, 6 info,
/// 7 debug; `tracing`'s trace is below debug and shares it).
pub fn syslog_priority(level: Level) -> u8 {
    match level {
        Level::ERROR => 3,
        Level::WARN => 4,
        Level::INFO => 6,
        Level::DEBUG | Level::TRACE => 7,
    }
}

/// Prefixes each line of the wrapped format with `<priority>`, which journald strips and
/// records as the entry's `PRIORITY` (`SyslogLevelPrefix=yes`, systemd's default).
struct SyslogPriority<F>(F);

impl<S, N, F> FormatEvent<S, N> for SyslogPriority<F>
where
    S: Subscriber + for<'a> LookupSpan<'a>,
    N: for<'a> FormatFields<'a> + 'static,
    F: FormatEvent<S, N>,
{
    fn format_event(
        &self,
        ctx: &FmtContext<'_, S, N>,
        mut writer: Writer<'_>,
        event: &Event<'_>,
    ) -> fmt::Result {
        write!(writer, "<{}>", syslog_priority(*event.metadata().level()))?;
        // The level is right-aligned (" WARN"); journald strips the prefix and would keep
        // the space at the start of the message. Logging is off the step path: a String is
        // fine here.
        let mut line = String::new();
        self.0.format_event(ctx, Writer::new(&mut line), event)?;
        writer.write_str(line.trim_start())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    /// A `MakeWriter` into a shared buffer.
    #[derive(Clone, Default)]
    struct Buffer(Arc<Mutex<Vec<u8>>>);

    impl std::io::Write for Buffer {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    impl<'w> MakeWriter<'w> for Buffer {
        type Writer = Buffer;
        fn make_writer(&'w self) -> Self::Writer {
            self.clone()
        }
    }

    fn lines(output: Output, filter: &str) -> Vec<String> {
        let buffer = Buffer::default();
        let sub = subscriber(EnvFilter::new(filter), output, buffer.clone());
        tracing::subscriber::with_default(sub, || {
            tracing::error!("plant lost");
            tracing::warn!(episode = 7, "episode refused");
            tracing::info!("ready");
            tracing::debug!("detail");
        });
        let text = String::from_utf8(buffer.0.lock().unwrap().clone()).unwrap();
        text.lines().map(str::to_string).collect()
    }

    #[test]
    fn journal_lines_carry_the_syslog_priority_and_no_time_stamp() {
        let l = lines(Output::Journal, "debug");
        assert_eq!(l.len(), 4, "{l:?}");
        assert_eq!(l[0], "<3>ERROR plant lost");
        assert_eq!(l[1], "<4>WARN episode refused episode=7");
        assert_eq!(l[2], "<6>INFO ready");
        assert_eq!(l[3], "<7>DEBUG detail");
    }

    #[test]
    fn terminal_and_file_lines_have_a_time_stamp_and_no_priority() {
        let l = lines(Output::Stderr { ansi: false }, "info");
        assert_eq!(l.len(), 3, "{l:?}");
        assert!(l.iter().all(|s| !s.starts_with('<')), "{l:?}");
        // An RFC 3339 time stamp first, then the level.
        assert!(l[1].contains("  WARN episode refused episode=7"), "{l:?}");
        assert!(l[1].as_bytes()[..4].iter().all(u8::is_ascii_digit), "{l:?}");
    }

    #[test]
    fn every_level_has_its_syslog_priority() {
        let p: Vec<u8> = [
            Level::ERROR,
            Level::WARN,
            Level::INFO,
            Level::DEBUG,
            Level::TRACE,
        ]
        .into_iter()
        .map(syslog_priority)
        .collect();
        assert_eq!(p, [3, 4, 6, 7, 7]);
    }
}
