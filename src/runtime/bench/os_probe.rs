//! The OS wake-up latency probe of `ac3 bench` in realtime mode: how late this machine wakes a
//! sleeping thread, measured the way cyclictest measures it, while the services run.
//!
//! Why: a realtime deadline miss can be the pipeline's (a slow solve, a slow hop) or the
//! machine's (a thread that was runnable but did not run: other load, or, in a VM, a vCPU the
//! host descheduled). The control stages cannot tell the two apart, because a stall stretches
//! whatever stage it falls in. A thread that does nothing but sleep to absolute deadlines can:
//! when it wakes late by far more than a wake-up costs, the machine did not run it.
//!
//! One probe thread per CPU the process may run on (a timer wakes the thread on the CPU it
//! sleeps on, so a stalled CPU is only seen by a thread on it), each pinned to its CPU
//! (`sched_setaffinity`) and optionally at a SCHED_FIFO priority (so that real-time services do
//! not delay it). Each sleeps with `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)` to the
//! next multiple of the period and records its wake-up overshoot (woken − deadline) into a
//! pre-sized hdrhistogram; an overshoot above the stall threshold is also kept as a [`Stall`]
//! (a bounded list) with its CLOCK_MONOTONIC span, which the harness intersects with the
//! windows of the deadline-missed steps. Deadlines missed during a stall are skipped, not
//! replayed: one stall is one sample, not a run of synthetic catch-up wake-ups.
//!
//! The probe threads are not on any service's step path (they live in the `ac3 bench`
//! process) and cost one wake-up per period per CPU; recording is an allocation-free histogram
//! update under an uncontended lock.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::thread::JoinHandle;
use std::time::Duration;

use hdrhistogram::Histogram;

use crate::ipc;
use crate::runtime::bench::latency::new_histogram;
use crate::runtime::error::RuntimeError;
use crate::runtime::settings::ServiceOsSettings;
use crate::runtime::supervision::realtime_os::{self, MAX_FIFO_PRIORITY};

/// Default probe period: 1 ms (cyclictest's default interval).
pub const DEFAULT_PERIOD: Duration = Duration::from_millis(1);

/// Shortest and longest accepted probe period.
pub const PERIOD_RANGE_US: (u64, u64) = (100, 1_000_000);

/// Default stall threshold as a share of the realtime tick: an overshoot of half a tick
/// (5 ms at 100 Hz) is far above a wake-up's cost (tens of µs) and long enough to take a step
/// whose e2e is normally well under a millisecond past its budget.
pub const DEFAULT_STALL_SHARE_OF_TICK: f64 = 0.5;

/// Stalls kept per CPU (further stalls are counted in `stalls_dropped` only).
pub const MAX_STALLS_PER_CPU: usize = 16_384;

/// How the probe runs.
#[derive(Debug, Clone, PartialEq)]
pub struct ProbeSettings {
    /// Sleep period (the distance between two absolute deadlines).
    pub period: Duration,
    /// An overshoot above this is a stall.
    pub stall_threshold: Duration,
    /// SCHED_FIFO priority of the probe threads, 1..=99; 0 = the normal scheduler.
    pub fifo_priority: u32,
}

impl ProbeSettings {
    /// The defaults for a realtime tick period: 1 ms period, stalls above half the tick,
    /// normal scheduler.
    pub fn for_tick(tick: Duration) -> Self {
        Self {
            period: DEFAULT_PERIOD,
            stall_threshold: tick.mul_f64(DEFAULT_STALL_SHARE_OF_TICK),
            fifo_priority: 0,
        }
    }

    /// Checks the bounds; an error names the option.
    pub fn check(&self) -> Result<(), RuntimeError> {
        let us = self.period.as_micros() as u64;
        if !(PERIOD_RANGE_US.0..=PERIOD_RANGE_US.1).contains(&us) {
            return Err(RuntimeError::Usage(format!(
                "--os-probe-period-us {us} is out of range: must be in [{}, {}]",
                PERIOD_RANGE_US.0, PERIOD_RANGE_US.1
            )));
        }
        if self.stall_threshold.is_zero() {
            return Err(RuntimeError::Usage("--os-stall-us must be positive".into()));
        }
        if self.fifo_priority > MAX_FIFO_PRIORITY {
            return Err(RuntimeError::Usage(format!(
                "--os-probe-priority {} is out of range: must be in [0, {MAX_FIFO_PRIORITY}]",
                self.fifo_priority
            )));
        }
        Ok(())
    }
}

/// One wake-up later than the stall threshold: the thread on `cpu` should have run at
/// `deadline_ns` and ran at `woke_ns` (CLOCK_MONOTONIC, comparable with the message stamps of
/// every process on the host).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct Stall {
    pub deadline_ns: u64,
    pub woke_ns: u64,
    pub cpu: usize,
}

impl Stall {
    /// The overshoot, ns.
    pub fn overshoot_ns(&self) -> u64 {
        self.woke_ns - self.deadline_ns
    }

    /// Whether the stall and the span `[start_ns, end_ns]` share an instant.
    pub fn overlaps(&self, start_ns: u64, end_ns: u64) -> bool {
        self.deadline_ns <= end_ns && self.woke_ns >= start_ns
    }
}

/// Whether any of `stalls` (sorted by `deadline_ns`) overlaps `[start_ns, end_ns]`.
pub fn any_overlaps(stalls: &[Stall], start_ns: u64, end_ns: u64) -> bool {
    // Stalls starting after the window's end cannot overlap; of the others any may (their
    // lengths differ), and there are few.
    let candidates = stalls.partition_point(|s| s.deadline_ns <= end_ns);
    stalls[..candidates]
        .iter()
        .any(|s| s.overlaps(start_ns, end_ns))
}

/// What one probe thread records.
struct CpuRecord {
    overshoot: Histogram<u64>,
    stalls: Vec<Stall>,
    stalls_dropped: u64,
}

fn lock(record: &Mutex<CpuRecord>) -> MutexGuard<'_, CpuRecord> {
    // A probe thread cannot panic while holding the lock (recording does not panic); a
    // poisoned lock still holds consistent counts.
    record.lock().unwrap_or_else(PoisonError::into_inner)
}

/// The running probe: one thread per CPU, stopped by [`OsProbe::finish`] (or on drop).
pub struct OsProbe {
    settings: ProbeSettings,
    stop: Arc<AtomicBool>,
    records: Vec<Arc<Mutex<CpuRecord>>>,
    threads: Vec<JoinHandle<()>>,
    cpus: Vec<usize>,
    warnings: Vec<String>,
}

/// What the probe recorded over its life (see [`OsProbe::finish`]).
#[derive(Debug, Clone)]
pub struct ProbeRecord {
    pub settings: ProbeSettings,
    /// The CPUs probed, one thread each.
    pub cpus: Vec<usize>,
    /// Every stall, sorted by `deadline_ns`.
    pub stalls: Vec<Stall>,
    /// Stalls beyond [`MAX_STALLS_PER_CPU`], counted only.
    pub stalls_dropped: u64,
    /// Settings the OS refused (pinning, SCHED_FIFO), one line each.
    pub warnings: Vec<String>,
}

impl OsProbe {
    /// Starts one probe thread per CPU this process may run on.
    pub fn start(settings: &ProbeSettings) -> Result<Self, RuntimeError> {
        settings.check()?;
        let cpus = allowed_cpus();
        let stop = Arc::new(AtomicBool::new(false));
        let mut probe = Self {
            settings: settings.clone(),
            stop: stop.clone(),
            records: Vec::with_capacity(cpus.len()),
            threads: Vec::with_capacity(cpus.len()),
            cpus: cpus.clone(),
            warnings: Vec::new(),
        };
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        for &cpu in &cpus {
            let record = Arc::new(Mutex::new(CpuRecord {
                overshoot: new_histogram(),
                stalls: Vec::with_capacity(MAX_STALLS_PER_CPU),
                stalls_dropped: 0,
            }));
            probe.records.push(record.clone());
            let stop = stop.clone();
            let ready = ready_tx.clone();
            let os = ServiceOsSettings {
                cpu_affinity: vec![cpu],
                sched_fifo_priority: settings.fifo_priority,
                mlockall: false,
                cpu_wakeup_latency_us: None,
            };
            let (period, threshold) = (settings.period, settings.stall_threshold);
            let thread = std::thread::Builder::new()
                .name(format!("os-probe-{cpu}"))
                .spawn(move || {
                    let applied = realtime_os::apply(&os);
                    // The normal scheduler's default timer slack (50 µs) would be measured as
                    // overshoot; 1 ns asks for the timer as set (SCHED_FIFO threads have none).
                    // SAFETY: PR_SET_TIMERSLACK takes one integer argument; no memory is passed.
                    unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong) };
                    let _ = ready.send(applied.warnings(&format!("os probe (CPU {cpu})"), &os));
                    probe_loop(&record, &stop, cpu, period, threshold);
                })
                .map_err(|source| RuntimeError::Thread {
                    what: "os probe",
                    source,
                })?;
            probe.threads.push(thread);
        }
        drop(ready_tx);
        for _ in &cpus {
            match ready_rx.recv_timeout(Duration::from_secs(5)) {
                Ok(lines) => probe.warnings.extend(lines),
                Err(_) => {
                    return Err(crate::runtime::bench::BenchError::ProbeThreadSilent.into());
                }
            }
        }
        Ok(probe)
    }

    /// The CPUs probed.
    pub fn cpus(&self) -> &[usize] {
        &self.cpus
    }

    /// Forgets the overshoot samples recorded so far (stalls are kept): the start of an
    /// interval of the log.
    pub fn begin_interval(&self) {
        for r in &self.records {
            lock(r).overshoot.reset();
        }
    }

    /// The overshoot samples since [`OsProbe::begin_interval`] (or the start), every CPU
    /// merged, ns; the end of an interval.
    pub fn end_interval(&self) -> Histogram<u64> {
        let mut out = new_histogram();
        for r in &self.records {
            let mut r = lock(r);
            out.add(&r.overshoot)
                .expect("histograms share their bounds");
            r.overshoot.reset();
        }
        out
    }

    /// Stops and joins the probe threads and returns the stalls of the probe's whole life.
    pub fn finish(mut self) -> ProbeRecord {
        self.stop_and_join();
        let mut stalls = Vec::new();
        let mut stalls_dropped = 0;
        for r in &self.records {
            let r = lock(r);
            stalls.extend_from_slice(&r.stalls);
            stalls_dropped += r.stalls_dropped;
        }
        stalls.sort_unstable();
        ProbeRecord {
            settings: self.settings.clone(),
            cpus: self.cpus.clone(),
            stalls,
            stalls_dropped,
            warnings: std::mem::take(&mut self.warnings),
        }
    }

    fn stop_and_join(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for OsProbe {
    fn drop(&mut self) {
        self.stop_and_join();
    }
}

/// The CPUs this process may run on (`sched_getaffinity`); CPU 0 if that fails.
fn allowed_cpus() -> Vec<usize> {
    // SAFETY: cpu_set_t is a plain bit set; all-zero is the empty set.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: `set` is a valid, writable cpu_set_t of the size passed; pid 0 is this thread.
    let rc =
        unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) };
    if rc != 0 {
        return vec![0];
    }
    let cpus: Vec<usize> = (0..libc::CPU_SETSIZE as usize)
        // SAFETY: cpu < CPU_SETSIZE.
        .filter(|&cpu| unsafe { libc::CPU_ISSET(cpu, &set) })
        .collect();
    if cpus.is_empty() { vec![0] } else { cpus }
}

fn timespec_of(ns: u64) -> libc::timespec {
    libc::timespec {
        tv_sec: (ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (ns % 1_000_000_000) as libc::c_long,
    }
}

/// Sleeps until `deadline_ns` (CLOCK_MONOTONIC, absolute); retries when a signal interrupts.
fn sleep_until(deadline_ns: u64) {
    let ts = timespec_of(deadline_ns);
    loop {
        // SAFETY: `ts` is a valid timespec; the remainder pointer may be null with
        // TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        if rc != libc::EINTR {
            return;
        }
    }
}

fn probe_loop(
    record: &Mutex<CpuRecord>,
    stop: &AtomicBool,
    cpu: usize,
    period: Duration,
    threshold: Duration,
) {
    let period_ns = period.as_nanos() as u64;
    let threshold_ns = threshold.as_nanos() as u64;
    // Deadlines on the period's grid, starting one period from now.
    let mut deadline = (ipc::monotonic_ns() / period_ns + 1) * period_ns;
    while !stop.load(Ordering::Relaxed) {
        sleep_until(deadline);
        let woke = ipc::monotonic_ns();
        let overshoot = woke.saturating_sub(deadline);
        {
            let mut r = lock(record);
            r.overshoot.saturating_record(overshoot.max(1));
            if overshoot > threshold_ns {
                if r.stalls.len() < MAX_STALLS_PER_CPU {
                    r.stalls.push(Stall {
                        deadline_ns: deadline,
                        woke_ns: woke,
                        cpu,
                    });
                } else {
                    r.stalls_dropped += 1;
                }
            }
        }
        // The next grid point after the wake-up: deadlines missed during a stall are skipped.
        deadline = (woke / period_ns + 1) * period_ns;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overlap_is_sharing_an_instant() {
        let s = Stall {
            deadline_ns: 100,
            woke_ns: 200,
            cpu: 0,
        };
        assert_eq!(s.overshoot_ns(), 100);
        assert!(s.overlaps(150, 160));
        assert!(s.overlaps(50, 100));
        assert!(s.overlaps(200, 300));
        assert!(s.overlaps(0, 1000));
        assert!(!s.overlaps(201, 300));
        assert!(!s.overlaps(0, 99));
        let stalls = [
            s,
            Stall {
                deadline_ns: 500,
                woke_ns: 10_000,
                cpu: 1,
            },
        ];
        assert!(any_overlaps(&stalls, 9_000, 9_500));
        assert!(!any_overlaps(&stalls, 300, 400));
        assert!(!any_overlaps(&stalls, 20_000, 30_000));
        assert!(!any_overlaps(&[], 0, u64::MAX));
    }

    #[test]
    fn the_probe_records_one_wake_up_per_period_per_cpu() {
        let settings = ProbeSettings {
            period: Duration::from_millis(1),
            stall_threshold: Duration::from_millis(5),
            fifo_priority: 0,
        };
        let probe = OsProbe::start(&settings).unwrap();
        let cpus = probe.cpus().len() as u64;
        assert!(cpus >= 1);
        std::thread::sleep(Duration::from_millis(60));
        probe.begin_interval();
        std::thread::sleep(Duration::from_millis(100));
        let h = probe.end_interval();
        // About 100 wake-ups per CPU; a loaded machine may stall some, never add any.
        assert!(!h.is_empty());
        assert!(h.len() <= 105 * cpus, "{} wake-ups on {cpus} CPUs", h.len());
        let record = probe.finish();
        assert_eq!(record.cpus.len() as u64, cpus);
        assert!(record.stalls.windows(2).all(|w| w[0] <= w[1]));
        assert!(record.stalls.iter().all(|s| s.overshoot_ns() > 5_000_000));
    }

    #[test]
    fn bad_settings_name_the_option() {
        let mut s = ProbeSettings::for_tick(Duration::from_millis(10));
        assert_eq!(s.stall_threshold, Duration::from_millis(5));
        assert!(s.check().is_ok());
        s.period = Duration::from_micros(10);
        assert!(
            matches!(s.check(), Err(RuntimeError::Usage(m)) if m.contains("--os-probe-period-us"))
        );
        s.period = DEFAULT_PERIOD;
        s.fifo_priority = 100;
        assert!(
            matches!(s.check(), Err(RuntimeError::Usage(m)) if m.contains("--os-probe-priority"))
        );
        s.fifo_priority = 0;
        s.stall_threshold = Duration::ZERO;
        assert!(matches!(s.check(), Err(RuntimeError::Usage(m)) if m.contains("--os-stall-us")));
    }
}
