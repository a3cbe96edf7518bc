//! Why a latency run could not produce its report ([`BenchError`]).

use std::path::PathBuf;

use hdrhistogram::serialization::V2DeflateSerializeError;
use hdrhistogram::serialization::interval_log::IntervalLogWriterError;

/// Why the latency harness failed after its services or its in-process loop had started.
/// Exit 1.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// The plant's deadline-miss windows of an episode could not be read.
    #[error("{}: the plant's deadline-miss windows of episode {episode}: {source}", path.display())]
    MissWindows {
        path: PathBuf,
        episode: u64,
        #[source]
        source: std::io::Error,
    },
    /// The plant's latency histograms of an episode could not be read.
    #[error("{}: the plant's latency histograms of episode {episode}: {source}", path.display())]
    Histograms {
        path: PathBuf,
        episode: u64,
        #[source]
        source: std::io::Error,
    },
    /// An episode ended without a single step (nothing to measure).
    #[error("episode {episode} ran no steps")]
    NoSteps { episode: u64 },
    /// An interval log could not be started.
    #[error("interval log: {0}")]
    IntervalLogStart(#[source] std::io::Error),
    /// A histogram could not be written to an interval log.
    #[error("interval log: {0}")]
    IntervalLogWrite(#[source] IntervalLogWriterError<V2DeflateSerializeError>),
    /// A thread of the OS wake-up probe did not report that it runs.
    #[error("os probe: a probe thread did not start")]
    ProbeThreadSilent,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::RuntimeError;
    use std::error::Error;

    #[test]
    fn a_histogram_read_error_keeps_its_cause_and_names_the_file() {
        let e = RuntimeError::from(BenchError::Histograms {
            path: "/tmp/hdr/episode-3.hist".into(),
            episode: 3,
            source: std::io::Error::new(std::io::ErrorKind::InvalidData, "bad magic"),
        });
        assert_eq!(
            e.to_string(),
            "/tmp/hdr/episode-3.hist: the plant's latency histograms of episode 3: bad magic"
        );
        let chain: Vec<String> = std::iter::successors(e.source(), |e| (*e).source())
            .map(|e| e.to_string())
            .collect();
        assert_eq!(chain.last().map(String::as_str), Some("bad magic"));
        assert_eq!(e.exit_code(), 1);
    }
}
