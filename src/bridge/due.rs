//! When the next sample of a periodic topic is due, from the intervals between the last few.
//!
//! An export of a data topic (one sample per control step) knows roughly when the next sample
//! comes: a control period after the last. It blocks on the topic's event until shortly
//! before that time and polls through a short window around it
//! ([`crate::ipc::Waiter::wait_in_window`]), so that the sample is taken without an event
//! wake-up, which on a loaded 2-core machine is most of a bridged hop's cost beyond Zenoh's
//! own, while the CPU is spent only in the window: 2 × `export_spin_window_us` per period.
//!
//! The period is the median of the last [`INTERVALS`] intervals, so that a pause between
//! episodes or a burst after a stall does not move it; a loop that slows down is followed
//! after five samples, one that speeds up after four. In lockstep there is no period (the next state comes
//! when the controllers have answered), and the median of those intervals serves the same way.

use std::time::{Duration, Instant};

/// Intervals the period is the median of.
pub const INTERVALS: usize = 8;

/// Intervals needed before a due time is predicted.
pub const MIN_INTERVALS: usize = 3;

/// The arrivals of one topic's samples (no allocation: a fixed ring of intervals).
#[derive(Debug, Clone)]
pub struct DuePredictor {
    last: Option<Instant>,
    intervals: [Duration; INTERVALS],
    /// Intervals recorded so far, at most [`INTERVALS`].
    count: usize,
    /// Where the next interval goes.
    next: usize,
}

impl DuePredictor {
    pub fn new() -> Self {
        Self {
            last: None,
            intervals: [Duration::ZERO; INTERVALS],
            count: 0,
            next: 0,
        }
    }

    /// Records a sample taken at `at`.
    pub fn arrived(&mut self, at: Instant) {
        if let Some(last) = self.last {
            self.intervals[self.next] = at.saturating_duration_since(last);
            self.next = (self.next + 1) % INTERVALS;
            self.count = (self.count + 1).min(INTERVALS);
        }
        self.last = Some(at);
    }

    /// The median interval (the lower one of an even count), once [`MIN_INTERVALS`] are known.
    pub fn period(&self) -> Option<Duration> {
        if self.count < MIN_INTERVALS {
            return None;
        }
        let mut sorted = self.intervals;
        let known = &mut sorted[..self.count];
        known.sort_unstable();
        Some(known[(self.count - 1) / 2])
    }

    /// When the next sample is due: the last arrival plus the period.
    pub fn due(&self) -> Option<Instant> {
        self.last?.checked_add(self.period()?)
    }

    /// The polling window `[due − half, due + half]`, if the next sample is due and the window
    /// has not passed by `now`.
    pub fn window(&self, now: Instant, half: Duration) -> Option<(Instant, Instant)> {
        if half.is_zero() {
            return None;
        }
        let due = self.due()?;
        let end = due.checked_add(half)?;
        (end > now).then(|| (due.checked_sub(half).unwrap_or(now).max(now), end))
    }
}

impl Default for DuePredictor {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(n: u64) -> Duration {
        Duration::from_millis(n)
    }

    #[test]
    fn a_steady_period_predicts_the_next_sample() {
        let t0 = Instant::now();
        let mut p = DuePredictor::new();
        assert_eq!(p.due(), None);
        for k in 0..3 {
            p.arrived(t0 + ms(10 * k));
        }
        // Two intervals are not enough.
        assert_eq!(p.period(), None);
        p.arrived(t0 + ms(30));
        assert_eq!(p.period(), Some(ms(10)));
        assert_eq!(p.due(), Some(t0 + ms(40)));
        let half = Duration::from_micros(300);
        let (from, end) = p.window(t0 + ms(31), half).unwrap();
        assert_eq!((from, end), (t0 + ms(40) - half, t0 + ms(40) + half));
        // Inside the window it starts now; after it, there is none.
        assert_eq!(p.window(t0 + ms(40), half).unwrap().0, t0 + ms(40));
        assert_eq!(p.window(t0 + ms(41), half), None);
        assert_eq!(p.window(t0 + ms(31), Duration::ZERO), None);
    }

    #[test]
    fn a_pause_or_a_burst_does_not_move_the_period() {
        let t0 = Instant::now();
        let mut p = DuePredictor::new();
        let mut t = t0;
        for _ in 0..6 {
            t += ms(10);
            p.arrived(t);
        }
        // A pause between episodes, then two samples at once after a stall.
        t += ms(2_000);
        p.arrived(t);
        p.arrived(t);
        assert_eq!(p.period(), Some(ms(10)));
        t += ms(10);
        p.arrived(t);
        assert_eq!(p.due(), Some(t + ms(10)));
    }

    #[test]
    fn a_faster_rate_is_followed_after_half_the_intervals() {
        let t0 = Instant::now();
        let mut p = DuePredictor::new();
        let mut t = t0;
        for _ in 0..=INTERVALS {
            t += ms(100);
            p.arrived(t);
        }
        assert_eq!(p.period(), Some(ms(100)));
        for _ in 0..INTERVALS / 2 {
            t += ms(10);
            p.arrived(t);
        }
        assert_eq!(p.period(), Some(ms(10)));
    }
}
