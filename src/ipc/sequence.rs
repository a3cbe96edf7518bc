//! Detection of lost, repeated, reordered and implausible messages.
//!
//! iceoryx2 delivers in order per publisher, but the latest-value channels overwrite unread
//! samples, a restarted publisher starts counting again, and a HIL bridge (or a forger on the
//! same host) may send anything. The tracker classifies each `(episode_id, seq)` it sees against
//! the last accepted one, so the services can count gaps and drop stale messages.
//!
//! One message must never be able to wedge a stream: a message that claims to be far ahead of
//! the reference (an episode more than [`MAX_EPISODE_AHEAD`] ahead, or a sequence number more
//! than [`MAX_SEQ_AHEAD`] ahead) is a [`SeqEvent::Jump`]: dropped and counted, and it does not
//! become the reference (else every later genuine message would look stale). A stream that
//! really did jump (a publisher paused for hours, a bridge that renumbers) is taken up again
//! after [`RESYNC_RUN`] consecutive in-order messages beyond the bound. At every episode Reset
//! the owner pins the tracker to the new episode ([`SeqTracker::pin_episode`]): until a message
//! of it arrives, other episodes are late leftovers (dropped, not counted), and the bound
//! applies from the Reset's episode even before the first message. It keeps a few integers: no allocation.

/// How far ahead of the reference episode a message may be. Episodes advance by one per
/// Reset (plus one per re-run after a plant restart); a message of the next episode can
/// arrive before its Reset has been read.
pub const MAX_EPISODE_AHEAD: u64 = 16;

/// How far ahead of the last accepted sequence number (same episode) a message may be:
/// 65,536 steps, 55 min at 20 Hz, far more than a realtime reader can fall behind and still
/// be in the same episode; a forged `seq + 100,000` is beyond it.
pub const MAX_SEQ_AHEAD: u64 = 1 << 16;

/// Consecutive in-order messages beyond the bound after which the tracker follows them.
pub const RESYNC_RUN: u32 = 3;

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
    /// Ahead of the reference by more than [`MAX_EPISODE_AHEAD`] episodes or
    /// [`MAX_SEQ_AHEAD`] sequence numbers: implausible, dropped and counted.
    Jump,
    /// The [`RESYNC_RUN`]-th consecutive in-order message beyond the bound: the stream really
    /// jumped, and this message becomes the reference.
    Resync,
    /// Pinned to an episode and nothing of it seen yet, a message of neither that episode nor
    /// the next (within the bound): a leftover of a finished episode (or of an earlier client
    /// that numbered higher), dropped without counting.
    Leftover,
}

impl SeqEvent {
    /// Whether the message is newer than everything seen before and may be used.
    pub fn is_fresh(self) -> bool {
        matches!(
            self,
            SeqEvent::First
                | SeqEvent::NewEpisode
                | SeqEvent::InOrder
                | SeqEvent::Gap { .. }
                | SeqEvent::Resync
        )
    }
}

/// Per-stream sequence state and counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SeqTracker {
    last: Option<(u64, u64)>,
    /// The episode of the last Reset (see [`SeqTracker::pin_episode`]).
    pinned: Option<u64>,
    /// The last rejected jump and how many in-order jumps led to it.
    jump_run: Option<(u64, u64, u32)>,
    /// Number of gaps seen.
    pub gaps: u64,
    /// Sequence numbers skipped over all gaps.
    pub missing: u64,
    /// Duplicates seen.
    pub duplicates: u64,
    /// Stale (reordered) messages seen.
    pub reordered: u64,
    /// Implausible jumps ahead seen (dropped).
    pub jumps: u64,
}

impl SeqTracker {
    /// A tracker that has seen nothing.
    pub const fn new() -> Self {
        Self {
            last: None,
            pinned: None,
            jump_run: None,
            gaps: 0,
            missing: 0,
            duplicates: 0,
            reordered: 0,
            jumps: 0,
        }
    }

    /// Classifies `(episode_id, seq)`, updates the counters and, if the message is fresh,
    /// makes it the new reference.
    pub fn observe(&mut self, episode_id: u64, seq: u64) -> SeqEvent {
        let reference_episode = self.last.map(|(e, _)| e).or(self.pinned);
        let too_far = |reference: u64| episode_id > reference.saturating_add(MAX_EPISODE_AHEAD);
        let mut event = match self.last {
            _ if reference_episode.is_some_and(too_far) => SeqEvent::Jump,
            // Pinned, nothing of the episode seen yet: its own messages, or those of the next
            // episode (its Reset not read yet); anything else is a leftover of an earlier run.
            None if self
                .pinned
                .is_some_and(|p| episode_id != p && episode_id != p.saturating_add(1)) =>
            {
                SeqEvent::Leftover
            }
            None => SeqEvent::First,
            Some((last_episode, _)) if episode_id > last_episode => SeqEvent::NewEpisode,
            Some((last_episode, _)) if episode_id < last_episode => {
                SeqEvent::Reordered { behind: 0 }
            }
            Some((_, last_seq)) if seq > last_seq.saturating_add(MAX_SEQ_AHEAD) => SeqEvent::Jump,
            Some((_, last_seq)) if seq == last_seq.wrapping_add(1) => SeqEvent::InOrder,
            Some((_, last_seq)) if seq > last_seq => SeqEvent::Gap {
                missing: seq - last_seq - 1,
            },
            Some((_, last_seq)) if seq == last_seq => SeqEvent::Duplicate,
            Some((_, last_seq)) => SeqEvent::Reordered {
                behind: last_seq - seq,
            },
        };
        if event == SeqEvent::Jump {
            let run = match self.jump_run {
                Some((e, s, n)) if e == episode_id && seq == s.wrapping_add(1) => n + 1,
                _ => 1,
            };
            if run >= RESYNC_RUN {
                event = SeqEvent::Resync;
                self.jump_run = None;
            } else {
                self.jump_run = Some((episode_id, seq, run));
            }
        } else {
            self.jump_run = None;
        }
        match event {
            // Saturating: a hostile or corrupted stream can claim gaps of up to 2^64 − 2 each.
            SeqEvent::Gap { missing } => {
                self.gaps = self.gaps.saturating_add(1);
                self.missing = self.missing.saturating_add(missing);
            }
            SeqEvent::Duplicate => self.duplicates = self.duplicates.saturating_add(1),
            SeqEvent::Reordered { .. } => self.reordered = self.reordered.saturating_add(1),
            SeqEvent::Jump => self.jumps = self.jumps.saturating_add(1),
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

    /// The episode the tracker is pinned to, if any.
    pub fn pinned_episode(&self) -> Option<u64> {
        self.pinned
    }

    /// Gaps, duplicates, reorderings and jumps seen so far.
    pub fn errors(&self) -> u64 {
        self.gaps
            .saturating_add(self.duplicates)
            .saturating_add(self.reordered)
            .saturating_add(self.jumps)
    }

    /// Forgets the reference (e.g. when a restarted publisher is expected), keeps the counters
    /// and the pinned episode.
    pub fn reset(&mut self) {
        self.last = None;
        self.jump_run = None;
    }

    /// A Reset of episode `episode_id` was accepted: the reference is forgotten, messages of
    /// older episodes are leftovers, and the jump bound counts from `episode_id`. A Reset with
    /// a lower id than before (a restarted client numbering from 1 again) is followed too.
    pub fn pin_episode(&mut self, episode_id: u64) {
        self.reset();
        self.pinned = Some(episode_id);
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
    fn implausible_jumps_are_dropped_counted_and_never_become_the_reference() {
        // Regression: one message with episode 2^64 − 2 (or seq + 100,000) became the
        // reference, and every genuine message after it was dropped as stale.
        let mut t = SeqTracker::new();
        t.observe(1, 0);
        assert_eq!(t.observe(u64::MAX - 1, 0), SeqEvent::Jump);
        assert_eq!(t.observe(1, 100_001), SeqEvent::Jump);
        assert_eq!(t.observe(1, u64::MAX), SeqEvent::Jump);
        assert_eq!(t.last(), Some((1, 0)));
        assert_eq!(t.observe(1, 1), SeqEvent::InOrder);
        assert_eq!(
            t.observe(1, 1 + MAX_SEQ_AHEAD),
            SeqEvent::Gap {
                missing: MAX_SEQ_AHEAD - 1
            }
        );
        assert_eq!(t.observe(1 + MAX_EPISODE_AHEAD, 0), SeqEvent::NewEpisode);
        assert_eq!((t.jumps, t.errors()), (3, 4));
        t.gaps = u64::MAX;
        assert_eq!(t.errors(), u64::MAX);
    }

    #[test]
    fn a_stream_that_really_jumped_is_followed_after_a_run() {
        let mut t = SeqTracker::new();
        t.observe(1, 10);
        let far = 10 + MAX_SEQ_AHEAD + 5;
        assert_eq!(t.observe(1, far), SeqEvent::Jump);
        assert_eq!(t.observe(1, far + 1), SeqEvent::Jump);
        assert_eq!(t.observe(1, far + 2), SeqEvent::Resync);
        assert_eq!(t.observe(1, far + 3), SeqEvent::InOrder);
        // Jumps that are not in order among themselves never resynchronise.
        let mut t = SeqTracker::new();
        t.observe(1, 0);
        for k in 0..10u64 {
            assert_eq!(t.observe(1, u64::MAX - 2 * k), SeqEvent::Jump);
        }
        assert_eq!(t.last(), Some((1, 0)));
    }

    #[test]
    fn a_pinned_tracker_bounds_the_first_message_and_drops_leftovers() {
        let mut t = SeqTracker::new();
        t.observe(5, 40);
        // A restarted client numbers its episodes from 1 again.
        t.pin_episode(1);
        assert_eq!(t.observe(5, 41), SeqEvent::Leftover);
        assert_eq!(t.observe(0, 3), SeqEvent::Leftover);
        assert_eq!(t.observe(u64::MAX - 1, 0), SeqEvent::Jump);
        assert_eq!(t.observe(1, 0), SeqEvent::First);
        assert_eq!(t.observe(1, 1), SeqEvent::InOrder);
        assert_eq!(t.errors(), 1);
        // The next episode may be seen before its Reset is read.
        assert_eq!(t.observe(2, 0), SeqEvent::NewEpisode);
        t.reset();
        assert_eq!(t.pinned_episode(), Some(1));
    }
}
