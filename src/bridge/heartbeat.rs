//! Signs of life of the bridge's forwarding threads, for its watchdog.
//!
//! systemd's watchdog is fed from the bridge's main thread, but the forwarding happens in one
//! thread per topic (and, with the callback import, in Zenoh's receive task, which takes the
//! same port lock as the topic's thread). A forwarding thread that hangs, blocked on that lock
//! or in a call that should have returned, would leave the main thread alive and the watchdog
//! fed while its topic goes silent. So every forwarding thread beats its [`Heartbeat`] on each
//! pass of its loop, which comes at least every `STOP_POLL` (50 ms) whether samples arrive or
//! not, and the main thread withholds the keep-alive while any heartbeat is older than
//! `bridge.toml`'s `thread_stall_limit_s` ([`first_stalled`]). systemd then restarts the
//! bridge; the services see a bridge that died and came back, which their fallbacks handle.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// When one thread last showed a sign of life: an atomic store per beat, no system call
/// beyond the clock read.
#[derive(Debug)]
pub struct Heartbeat {
    origin: Instant,
    /// The last beat, ns after `origin`.
    last_ns: AtomicU64,
}

impl Heartbeat {
    /// A heartbeat that beat just now.
    pub fn new() -> Self {
        Self {
            origin: Instant::now(),
            last_ns: AtomicU64::new(0),
        }
    }

    /// Records a sign of life now.
    pub fn beat(&self) {
        let ns = u64::try_from(self.origin.elapsed().as_nanos()).unwrap_or(u64::MAX);
        self.last_ns.store(ns, Ordering::Relaxed);
    }

    /// How long before `now` the last beat was (zero if `now` is earlier).
    pub fn silent_for(&self, now: Instant) -> Duration {
        let last = self.origin + Duration::from_nanos(self.last_ns.load(Ordering::Relaxed));
        now.saturating_duration_since(last)
    }
}

impl Default for Heartbeat {
    fn default() -> Self {
        Self::new()
    }
}

/// The first of `beats` (a name and its heartbeat) silent for longer than `limit` at `now`,
/// with its silence.
pub fn first_stalled<'a, T>(
    beats: impl IntoIterator<Item = (T, &'a Heartbeat)>,
    now: Instant,
    limit: Duration,
) -> Option<(T, Duration)> {
    beats
        .into_iter()
        .map(|(name, beat)| (name, beat.silent_for(now)))
        .find(|(_, silence)| *silence > limit)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_heartbeat_ages_until_it_beats_again() {
        let beat = Heartbeat::new();
        let start = Instant::now();
        assert!(beat.silent_for(start) < Duration::from_secs(1));
        let later = start + Duration::from_secs(3);
        assert!(beat.silent_for(later) >= Duration::from_secs(3));
        std::thread::sleep(Duration::from_millis(5));
        beat.beat();
        // The beat came at least 5 ms after the heartbeat was made.
        assert!(beat.silent_for(later) <= Duration::from_secs(3) - Duration::from_millis(5));
        // A `now` before the beat is no silence at all.
        assert_eq!(beat.silent_for(start), Duration::ZERO);
    }

    #[test]
    fn the_first_thread_past_the_limit_is_named() {
        let a = Heartbeat::new();
        std::thread::sleep(Duration::from_millis(300));
        // b and c beat at `t1` or later, a at least 300 ms before it.
        let t1 = Instant::now();
        let (b, c) = (Heartbeat::new(), Heartbeat::new());
        let at = t1 + Duration::from_millis(150);
        let limit = Duration::from_millis(250);
        assert_eq!(first_stalled([("b", &b), ("c", &c)], at, limit), None);
        let (name, silence) = first_stalled([("b", &b), ("a", &a), ("c", &c)], at, limit).unwrap();
        assert_eq!(name, "a");
        assert!(silence >= Duration::from_millis(450), "{silence:?}");
        // Exactly at the limit is not yet a stall.
        assert_eq!(first_stalled([("a", &a)], at, a.silent_for(at)), None);
        // A beat clears the stall (the read follows it by far less than the limit).
        a.beat();
        assert_eq!(first_stalled([("a", &a)], Instant::now(), limit), None);
    }
}
