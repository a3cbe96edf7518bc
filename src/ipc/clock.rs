//! CLOCK_MONOTONIC time stamps in nanoseconds.
//!
//! Every message carries the `CLOCK_MONOTONIC` time at which it was published and (in the
//! receiver's copy) received. The clock must be the same in every process of a run so that a
//! stamp written by the plant can be subtracted from a stamp written by the MPC. `std::time::Instant`
//! reads the same clock on Linux but hides the raw value, so the clock is read with
//! `clock_gettime` directly: a vDSO call, no system call, no allocation.

/// Nanoseconds since an unspecified, system-wide starting point (boot on Linux), never
/// decreasing. Comparable across processes on the same host.
#[inline]
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC is always supported on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    debug_assert_eq!(rc, 0, "clock_gettime(CLOCK_MONOTONIC) failed");
    (ts.tv_sec as u64)
        .wrapping_mul(1_000_000_000)
        .wrapping_add(ts.tv_nsec as u64)
}

/// `later - earlier` in nanoseconds, 0 when either stamp is missing (0) or the order is
/// inverted (a message from a previous run, or a receiver that did not stamp).
#[inline]
pub fn elapsed_ns(earlier_ns: u64, later_ns: u64) -> u64 {
    if earlier_ns == 0 || later_ns == 0 {
        0
    } else {
        later_ns.saturating_sub(earlier_ns)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_clock_does_not_go_backwards() {
        let mut last = monotonic_ns();
        assert!(last > 0);
        for _ in 0..1000 {
            let now = monotonic_ns();
            assert!(now >= last);
            last = now;
        }
    }

    #[test]
    fn monotonic_clock_advances_at_least_by_a_sleep() {
        let t0 = monotonic_ns();
        std::thread::sleep(std::time::Duration::from_millis(5));
        // A sleep lasts at least its duration on CLOCK_MONOTONIC; only a lower bound is checked.
        assert!(monotonic_ns() - t0 >= 5_000_000);
    }

    #[test]
    fn elapsed_ignores_missing_or_inverted_stamps() {
        assert_eq!(elapsed_ns(0, 10), 0);
        assert_eq!(elapsed_ns(10, 0), 0);
        assert_eq!(elapsed_ns(20, 10), 0);
        assert_eq!(elapsed_ns(10, 25), 15);
    }
}
