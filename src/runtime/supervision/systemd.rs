//! The systemd service protocol (`sd_notify(3)`) for the three services: READY once a service
//! has opened its ports and waits for work, STOPPING on shutdown, a free-form STATUS, and the
//! watchdog keep-alive of units with `WatchdogSec=` (see `configs/systemd/` and
//! `docs/deployment.md`).
//!
//! Everything is a no-op returning `Ok` when the process is not started by systemd
//! (`NOTIFY_SOCKET` unset), so the same binaries run by hand, from `ac3 run` and from tests.
//!
//! The watchdog is fed by a timer thread, every half watchdog interval as
//! `sd_watchdog_enabled(3)` recommends, but only while the service loop shows signs of life:
//! the loops call [`Watchdog::keep_alive`] on every wait slice and step (one clock read and
//! an atomic store, no system call on the step path), and the thread stops pinging once the
//! loop has been silent for longer than its stall limit, so a hung loop is still caught. The
//! stall limit covers the longest legitimate silence of a loop (a realtime plant at
//! `rate_hz = 0.2` sleeps 5 s between ticks, longer than `WatchdogSec=2s`): see
//! [`Watchdog::allow_silence`].

use std::io;
use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread;
use std::time::{Duration, Instant};

use sd_notify::NotifyState;

use crate::runtime::error::RuntimeError;

/// Tells systemd the service is up (ports open, waiting for episodes). `Type=notify` units are
/// "started" only after this.
pub fn notify_ready() -> io::Result<()> {
    sd_notify::notify(&[NotifyState::Ready])
}

/// Tells systemd the service is shutting down (after SIGTERM, before the last safe stop).
pub fn notify_stopping() -> io::Result<()> {
    sd_notify::notify(&[NotifyState::Stopping])
}

/// A one-line status shown by `systemctl status` (not for the per-step path: it allocates).
pub fn notify_status(status: &str) -> io::Result<()> {
    sd_notify::notify(&[NotifyState::Status(status)])
}

/// READY plus a status line for `service`, once its ports are open. A READY that cannot be
/// sent is an error: under `Type=notify` the unit would time out starting anyway.
pub fn service_ready(service: &str, status: &str) -> Result<(), RuntimeError> {
    sd_notify::notify(&[NotifyState::Ready, NotifyState::Status(status)]).map_err(|source| {
        RuntimeError::Ready {
            service: service.to_string(),
            source,
        }
    })
}

/// Sends a notification and reports a failure on stderr instead of stopping the service (for
/// STOPPING and STATUS, which only inform).
pub fn notify_or_warn(service: &str, what: &str, result: io::Result<()>) {
    if let Err(e) = result {
        tracing::warn!("{service}: warning: systemd {what} notification failed: {e}");
    }
}

/// The process's watchdog, read from the environment on first use (`WATCHDOG_USEC`,
/// `WATCHDOG_PID`). Call it once at service start so the environment is read before the loop.
/// The first call starts the pinging thread when the unit has a watchdog.
pub fn watchdog() -> &'static Watchdog {
    static WATCHDOG: OnceLock<Watchdog> = OnceLock::new();
    let mut first = false;
    let dog = WATCHDOG.get_or_init(|| {
        first = true;
        Watchdog::from_env()
    });
    if first {
        dog.start_thread();
    }
    dog
}

/// Keeps systemd's watchdog fed: at most one `WATCHDOG=1` per half interval.
#[derive(Debug)]
pub struct Watchdog {
    /// Half the watchdog interval; `None` when the unit has no watchdog.
    ping_every: Option<Duration>,
    origin: Instant,
    /// Nanoseconds since `origin` at which the next ping is due.
    next_due_ns: AtomicU64,
    /// Nanoseconds since `origin` of the loop's last sign of life.
    alive_ns: AtomicU64,
    /// Longest silence of the loop after which the pings stop, ns.
    stall_limit_ns: AtomicU64,
    warned: AtomicBool,
}

impl Watchdog {
    /// The watchdog systemd configured for this process (`sd_notify::watchdog_enabled`), or a
    /// disabled one.
    pub fn from_env() -> Self {
        Self::with_interval(sd_notify::watchdog_enabled())
    }

    /// A watchdog with the given interval (`None` or zero: disabled).
    pub fn with_interval(interval: Option<Duration>) -> Self {
        Self {
            ping_every: interval.map(|d| d / 2).filter(|d| !d.is_zero()),
            origin: Instant::now(),
            next_due_ns: AtomicU64::new(0),
            alive_ns: AtomicU64::new(0),
            // The interval itself (twice the ping period) until the service says more.
            stall_limit_ns: AtomicU64::new(interval.map_or(0, duration_ns)),
            warned: AtomicBool::new(false),
        }
    }

    /// Lets the loop be silent for up to `silence` (plus the watchdog interval) without the
    /// pings stopping: the longest wait between two [`Self::keep_alive`] calls of a healthy
    /// loop (the realtime plant's tick period).
    pub fn allow_silence(&self, silence: Duration) {
        let interval = self.ping_every.map_or(Duration::ZERO, |d| d * 2);
        self.stall_limit_ns
            .store(duration_ns(silence + interval), Ordering::Relaxed);
    }

    /// Whether the loop showed a sign of life within the stall limit.
    pub fn loop_alive(&self) -> bool {
        let now = duration_ns(self.origin.elapsed());
        now.saturating_sub(self.alive_ns.load(Ordering::Relaxed))
            <= self.stall_limit_ns.load(Ordering::Relaxed)
    }

    /// One round of the pinging thread: a ping if one is due and the loop is alive.
    pub fn tick(&self) -> io::Result<bool> {
        if !self.loop_alive() {
            return Ok(false);
        }
        self.ping_if_due()
    }

    fn start_thread(&'static self) {
        let Some(every) = self.ping_every else {
            return;
        };
        self.keep_alive();
        let spawned = thread::Builder::new()
            .name("ac3-watchdog".into())
            .spawn(move || {
                loop {
                    if let Err(e) = self.tick()
                        && !self.warned.swap(true, Ordering::Relaxed)
                    {
                        tracing::warn!("systemd watchdog ping failed: {e}");
                    }
                    // Four rounds per ping period: a ping is never more than a quarter late.
                    thread::sleep(every / 4);
                }
            });
        if let Err(e) = spawned {
            tracing::warn!("cannot start the systemd watchdog thread: {e}");
        }
    }

    /// How often a ping is sent (half the interval), `None` when disabled.
    pub fn ping_every(&self) -> Option<Duration> {
        self.ping_every
    }

    /// Sends `WATCHDOG=1` if a ping is due; `Ok(true)` if one was sent. The first call pings.
    pub fn ping_if_due(&self) -> io::Result<bool> {
        let Some(every) = self.ping_every else {
            return Ok(false);
        };
        let now_ns = duration_ns(self.origin.elapsed());
        if now_ns < self.next_due_ns.load(Ordering::Relaxed) {
            return Ok(false);
        }
        self.next_due_ns
            .store(now_ns.saturating_add(duration_ns(every)), Ordering::Relaxed);
        sd_notify::notify(&[NotifyState::Watchdog])?;
        Ok(true)
    }

    /// The loop's sign of life (the pinging thread sends the pings; a failed one is
    /// reported once on stderr, and systemd then restarts the service when the interval
    /// runs out, which is the intended outcome).
    pub fn keep_alive(&self) {
        self.alive_ns
            .store(duration_ns(self.origin.elapsed()), Ordering::Relaxed);
    }
}

fn duration_ns(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::ffi::OsString;
    use std::os::unix::net::UnixDatagram;
    use std::sync::Mutex;

    /// The environment is process-global: tests that change it run one at a time.
    static ENV_LOCK: Mutex<()> = Mutex::new(());

    const VARS: [&str; 3] = ["NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"];

    /// Sets (or removes) the systemd variables for the duration of `f`, then restores them.
    fn with_env<R>(values: [Option<&OsString>; 3], f: impl FnOnce() -> R) -> R {
        let _guard = ENV_LOCK.lock().unwrap_or_else(|e| e.into_inner());
        let saved: Vec<Option<OsString>> = VARS.iter().map(std::env::var_os).collect();
        // SAFETY: the variables are only changed under ENV_LOCK, and no other code of this
        // crate reads them concurrently.
        unsafe {
            for (name, value) in VARS.iter().zip(values) {
                match value {
                    Some(v) => std::env::set_var(name, v),
                    None => std::env::remove_var(name),
                }
            }
        }
        let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
        // SAFETY: as above.
        unsafe {
            for (name, value) in VARS.iter().zip(saved) {
                match value {
                    Some(v) => std::env::set_var(name, v),
                    None => std::env::remove_var(name),
                }
            }
        }
        result.unwrap_or_else(|p| std::panic::resume_unwind(p))
    }

    fn received(sock: &UnixDatagram) -> String {
        let mut buf = [0u8; 256];
        let n = sock.recv(&mut buf).unwrap();
        String::from_utf8_lossy(&buf[..n]).into_owned()
    }

    #[test]
    fn without_notify_socket_every_call_is_a_no_op() {
        with_env([None, None, None], || {
            notify_ready().unwrap();
            notify_stopping().unwrap();
            notify_status("waiting").unwrap();
            let dog = Watchdog::from_env();
            assert_eq!(dog.ping_every(), None);
            assert!(!dog.ping_if_due().unwrap());
            // Configured but not under systemd: the ping is due and sends nothing.
            let dog = Watchdog::with_interval(Some(Duration::from_secs(2)));
            assert!(dog.ping_if_due().unwrap());
            dog.keep_alive();
        });
    }

    #[test]
    fn ready_stopping_status_and_watchdog_reach_the_socket() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("notify.sock");
        let sock = UnixDatagram::bind(&path).unwrap();
        sock.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let socket = OsString::from(&path);
        // A long interval, so that "not due again" cannot depend on the machine's speed.
        let usec = OsString::from("600000000");
        let pid = OsString::from(std::process::id().to_string());
        with_env([Some(&socket), Some(&usec), Some(&pid)], || {
            notify_ready().unwrap();
            assert!(received(&sock).contains("READY=1"));
            notify_status("episode 3 running").unwrap();
            assert!(received(&sock).contains("STATUS=episode 3 running"));
            notify_stopping().unwrap();
            assert!(received(&sock).contains("STOPPING=1"));

            let dog = Watchdog::from_env();
            assert_eq!(dog.ping_every(), Some(Duration::from_secs(300)));
            assert!(dog.ping_if_due().unwrap());
            assert!(received(&sock).contains("WATCHDOG=1"));
            // Not due again within half the interval: nothing is sent.
            assert!(!dog.ping_if_due().unwrap());
            sock.set_nonblocking(true).unwrap();
            let mut buf = [0u8; 64];
            assert!(sock.recv(&mut buf).is_err());
        });
    }

    #[test]
    fn pings_continue_through_a_long_tick_and_stop_when_the_loop_hangs() {
        // Regression: the realtime plant pinged once per tick, so rate_hz = 0.2 left 5 s gaps
        // against WatchdogSec=2s. Now a silence within the allowed one keeps the pings.
        with_env([None, None, None], || {
            let dog = Watchdog::with_interval(Some(Duration::from_millis(200)));
            dog.keep_alive();
            assert!(dog.tick().unwrap());
            dog.allow_silence(Duration::from_millis(600));
            std::thread::sleep(Duration::from_millis(500));
            assert!(dog.loop_alive(), "0.5 s of a 0.6 s tick is not a hang");
            assert!(dog.tick().unwrap());
            // Silent for longer than the tick and the interval: a hang, no more pings.
            std::thread::sleep(Duration::from_millis(600));
            assert!(!dog.loop_alive());
            assert!(!dog.tick().unwrap());
            dog.keep_alive();
            assert!(dog.tick().unwrap());
        });
    }

    #[test]
    fn a_watchdog_for_another_pid_is_disabled() {
        let usec = OsString::from("2000000");
        let other = OsString::from((std::process::id() + 1).to_string());
        with_env([None, Some(&usec), Some(&other)], || {
            assert_eq!(Watchdog::from_env().ping_every(), None);
        });
    }
}
