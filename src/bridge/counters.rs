//! What a bridge forwarded and refused, per topic. Shared between a topic's forwarding thread
//! (which counts, with relaxed atomic adds: no lock, no allocation) and the reporter (which
//! prints them).

use std::fmt;
use std::sync::atomic::{AtomicU64, Ordering};

use super::settings::Direction;
use super::wire::Refusal;
use crate::ipc::Topic;

/// The counters of one bridged topic.
#[derive(Debug)]
pub struct TopicCounters {
    pub topic: Topic,
    pub direction: Direction,
    forwarded: AtomicU64,
    dropped_length: AtomicU64,
    dropped_layout: AtomicU64,
    dropped_invalid: AtomicU64,
    failed: AtomicU64,
}

/// A snapshot of [`TopicCounters`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CountsSnapshot {
    /// Samples passed on (exported to Zenoh, or imported and published locally).
    pub forwarded: u64,
    /// Network samples of the wrong size for the layout (truncated, oversized).
    pub dropped_length: u64,
    /// Network samples of another layout version, untagged, or without their origin.
    pub dropped_layout: u64,
    /// Network samples of the right layout that `validate()` refused.
    pub dropped_invalid: u64,
    /// Sends that failed (iceoryx2 loan/send, Zenoh put); the sample is lost.
    pub failed: u64,
}

impl CountsSnapshot {
    /// Every network sample that was dropped as malformed.
    pub fn dropped(&self) -> u64 {
        self.dropped_length + self.dropped_layout + self.dropped_invalid
    }
}

impl TopicCounters {
    pub fn new(topic: Topic, direction: Direction) -> Self {
        Self {
            topic,
            direction,
            forwarded: AtomicU64::new(0),
            dropped_length: AtomicU64::new(0),
            dropped_layout: AtomicU64::new(0),
            dropped_invalid: AtomicU64::new(0),
            failed: AtomicU64::new(0),
        }
    }

    pub fn count_forwarded(&self) {
        self.forwarded.fetch_add(1, Ordering::Relaxed);
    }

    pub fn count_failed(&self) {
        self.failed.fetch_add(1, Ordering::Relaxed);
    }

    pub fn count_refused(&self, refusal: &Refusal) {
        let counter = match refusal {
            Refusal::Length { .. } => &self.dropped_length,
            Refusal::Layout { .. } | Refusal::Origin { .. } => &self.dropped_layout,
            Refusal::Invalid(_) => &self.dropped_invalid,
        };
        counter.fetch_add(1, Ordering::Relaxed);
    }

    pub fn snapshot(&self) -> CountsSnapshot {
        let get = |c: &AtomicU64| c.load(Ordering::Relaxed);
        CountsSnapshot {
            forwarded: get(&self.forwarded),
            dropped_length: get(&self.dropped_length),
            dropped_layout: get(&self.dropped_layout),
            dropped_invalid: get(&self.dropped_invalid),
            failed: get(&self.failed),
        }
    }
}

/// One report line: `<topic> <direction> forwarded N dropped N (length N, layout N, invalid N)
/// failed N`. Parsed by `tests/bridge.rs`; keep the words.
impl fmt::Display for TopicCounters {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let c = self.snapshot();
        write!(
            f,
            "{} {} forwarded {} dropped {} (length {}, layout {}, invalid {}) failed {}",
            self.topic,
            self.direction.as_str(),
            c.forwarded,
            c.dropped(),
            c.dropped_length,
            c.dropped_layout,
            c.dropped_invalid,
            c.failed
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refusals_are_counted_by_kind_and_reported_on_one_line() {
        let c = TopicCounters::new(Topic::Command, Direction::Import);
        c.count_forwarded();
        c.count_forwarded();
        c.count_refused(&Refusal::Length {
            len: 1,
            expected: 136,
        });
        c.count_refused(&Refusal::Layout {
            found: None,
            expected: "x",
        });
        c.count_failed();
        let s = c.snapshot();
        assert_eq!((s.forwarded, s.dropped(), s.failed), (2, 2, 1));
        assert_eq!(
            c.to_string(),
            "command import forwarded 2 dropped 2 (length 1, layout 1, invalid 0) failed 1"
        );
    }
}
