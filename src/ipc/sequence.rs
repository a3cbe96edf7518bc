//! Detection of lost, repeated and reordered messages.
//!
//! iceoryx2 delivers in order per publisher, but the latest-value channels overwrite unread
//! samples, a restarted publisher starts counting again, and a HIL bridge may be anything. The
//! tracker classifies each `(episode_id, seq)` it sees against the last accepted one, so the
//! services can count gaps and drop stale messages. It keeps two integers: no allocation.

/// How a message relates to the previous one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeqEvent {
    /// The first message seen (or the first after [`SeqTracker::reset`]).
    First,
    /// The first message of a newer episode.
    NewEpisode,
    /// Exactly the next sequence number.
    InOrder,
    /// Newer, but `missing` sequence numbers were skipped.
    Gap { missing: u64 },
    /// The same `(episode, seq)` again.
    Duplicate,
    /// Older than the last accepted message by `behind` sequence numbers (or of an older
    /// episode, `behind` = 0): stale, must not be used.
    Reordered { behind: u64 },
}

impl SeqEvent {
    /// Whether the message is newer than everything seen before and may be used.
    pub fn is_fresh(self) -> bool {
        matches!(
            self,
            SeqEvent::First | SeqEvent::NewEpisode | SeqEvent::InOrder | SeqEvent::Gap { .. }
        )
    }
}

/// Per-stream sequence state and counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SeqTracker {
    last: Option<(u64, u64)>,
    /// Number of gaps seen.
    pub gaps: u64,
    /// Sequence numbers skipped over all gaps.
    pub missing: u64,
    /// Duplicates seen.
    pub duplicates: u64,
    /// Stale (reordered) messages seen.
    pub reordered: u64,
}

impl SeqTracker {
    /// A tracker that has seen nothing.
    pub const fn new() -> Self {
        Self {
            last: None,
            gaps: 0,
            missing: 0,
            duplicates: 0,
            reordered: 0,
        }
    }

    /// Classifies `(episode_id, seq)`, updates the counters and, if the message is fresh,
    /// makes it the new reference.
    pub fn observe(&mut self, episode_id: u64, seq: u64) -> SeqEvent {
        let event = match self.last {
            None => SeqEvent::First,
            Some((last_episode, _)) if episode_id > last_episode => SeqEvent::NewEpisode,
            Some((last_episode, _)) if episode_id < last_episode => {
                SeqEvent::Reordered { behind: 0 }
            }
            Some((_, last_seq)) if seq == last_seq.wrapping_add(1) => SeqEvent::InOrder,
            Some((_, last_seq)) if seq > last_seq => SeqEvent::Gap {
                missing: seq - last_seq - 1,
            },
            Some((_, last_seq)) if seq == last_seq => SeqEvent::Duplicate,
            Some((_, last_seq)) => SeqEvent::Reordered {
                behind: last_seq - seq,
            },
        };
        match event {
            // Saturating: a hostile or corrupted stream can claim gaps of up to 2^64 − 2 each.
            SeqEvent::Gap { missing } => {
                self.gaps = self.gaps.saturating_add(1);
                self.missing = self.missing.saturating_add(missing);
            }
            SeqEvent::Duplicate => self.duplicates = self.duplicates.saturating_add(1),
            SeqEvent::Reordered { .. } => self.reordered = self.reordered.saturating_add(1),
            _ => {}
        }
        if event.is_fresh() {
            self.last = Some((episode_id, seq));
        }
        event
    }

    /// The last accepted `(episode_id, seq)`.
    pub fn last(&self) -> Option<(u64, u64)> {
        self.last
    }

    /// Gaps, duplicates and reorderings seen so far.
    pub fn errors(&self) -> u64 {
        self.gaps
            .saturating_add(self.duplicates)
            .saturating_add(self.reordered)
    }

    /// Forgets the reference (e.g. when a restarted publisher is expected), keeps the counters.
    pub fn reset(&mut self) {
        self.last = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classifies_a_stream() {
        let mut t = SeqTracker::new();
        assert_eq!(t.observe(1, 0), SeqEvent::First);
        assert_eq!(t.observe(1, 1), SeqEvent::InOrder);
        assert_eq!(t.observe(1, 4), SeqEvent::Gap { missing: 2 });
        assert_eq!(t.observe(1, 4), SeqEvent::Duplicate);
        assert_eq!(t.observe(1, 2), SeqEvent::Reordered { behind: 2 });
        assert_eq!(t.observe(1, 5), SeqEvent::InOrder);
        assert_eq!(t.observe(2, 0), SeqEvent::NewEpisode);
        assert_eq!(t.observe(1, 9), SeqEvent::Reordered { behind: 0 });
        assert_eq!(t.last(), Some((2, 0)));
        assert_eq!((t.gaps, t.missing, t.duplicates, t.reordered), (1, 2, 1, 2));
        assert_eq!(t.errors(), 4);
        t.reset();
        assert_eq!(t.observe(1, 0), SeqEvent::First);
    }

    #[test]
    fn huge_gaps_saturate_the_counters() {
        // Regression: two gaps of 2^64 − 2 overflowed `missing` (a panic with overflow checks).
        let mut t = SeqTracker::new();
        t.observe(1, 0);
        assert_eq!(
            t.observe(1, u64::MAX),
            SeqEvent::Gap {
                missing: u64::MAX - 1
            }
        );
        t.observe(2, 0);
        t.observe(2, u64::MAX);
        assert_eq!((t.gaps, t.missing), (2, u64::MAX));
        t.gaps = u64::MAX;
        assert_eq!(t.errors(), u64::MAX);
    }
}
