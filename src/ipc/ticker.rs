//! A fixed-rate loop on an iceoryx2 WaitSet interval, for the realtime plant.
//!
//! The WaitSet sleeps in `epoll_wait` until the next tick, so a 100 Hz loop burns no CPU
//! between steps. Signal handling is disabled in the WaitSet: a SIGINT/SIGTERM interrupts the
//! wait, and the loop checks the caller's stop flag (set by the ctrlc handler) before waiting
//! again, so a step in progress always finishes.

use std::ops::ControlFlow;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::prelude::{CallbackProgression, SignalHandlingMode, WaitSetBuilder};

use super::IpcService;
use super::error::IpcError;

/// What a periodic loop did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TickStats {
    /// Steps run.
    pub ticks: u64,
    /// Steps that took longer than the period.
    pub overruns: u64,
    /// Longest step, ns.
    pub max_step_ns: u64,
}

/// Calls `step(tick)` (tick = 1, 2, ...) every `period` until it breaks or `stop` is set.
pub fn run_periodic<F>(
    period: Duration,
    stop: &AtomicBool,
    mut step: F,
) -> Result<TickStats, IpcError>
where
    F: FnMut(u64) -> ControlFlow<()>,
{
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<IpcService>()
        .map_err(|e| IpcError::WaitSet(format!("create: {e:?}")))?;
    let guard = waitset
        .attach_interval(period)
        .map_err(|e| IpcError::WaitSet(format!("attach interval {period:?}: {e:?}")))?;
    let mut stats = TickStats::default();
    let mut finished = false;
    while !finished && !stop.load(Ordering::Relaxed) {
        waitset
            .wait_and_process_once(|id| {
                if !id.has_event_from(&guard) {
                    return CallbackProgression::Continue;
                }
                stats.ticks += 1;
                let started = Instant::now();
                let flow = step(stats.ticks);
                let took = started.elapsed();
                stats.max_step_ns = stats.max_step_ns.max(took.as_nanos() as u64);
                if took > period {
                    stats.overruns += 1;
                }
                if flow.is_break() {
                    finished = true;
                    CallbackProgression::Stop
                } else {
                    CallbackProgression::Continue
                }
            })
            .map_err(|e| IpcError::WaitSet(format!("wait: {e:?}")))?;
    }
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn runs_until_the_step_breaks() {
        let stop = AtomicBool::new(false);
        let mut seen = Vec::new();
        let stats = run_periodic(Duration::from_millis(1), &stop, |tick| {
            seen.push(tick);
            if tick == 5 {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        })
        .unwrap();
        assert_eq!(stats.ticks, 5);
        assert_eq!(seen, vec![1, 2, 3, 4, 5]);
    }

    #[test]
    fn stops_on_the_flag() {
        let stop = AtomicBool::new(false);
        let stats = run_periodic(Duration::from_millis(1), &stop, |tick| {
            if tick == 3 {
                stop.store(true, Ordering::Relaxed);
            }
            ControlFlow::Continue(())
        })
        .unwrap();
        assert_eq!(stats.ticks, 3);
    }
}
