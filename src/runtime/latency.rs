//! Per-stage latency histograms of a run, filled from the hop stamps of each `Command`.
//!
//! The histograms are sized once (1 ns .. 60 s, 3 significant digits) and never resize:
//! recording is a bounded, allocation-free index update, so it can sit on the plant's step.

use hdrhistogram::Histogram;

use crate::ipc::{Command, RunSummary, STAGE_COUNT, Stage};

/// Highest trackable latency, ns (values above are clamped).
pub const MAX_TRACKABLE_NS: u64 = 60_000_000_000;

/// One histogram per [`Stage`], ns.
#[derive(Debug, Clone)]
pub struct StageHistograms {
    stages: Vec<Histogram<u64>>,
}

impl Default for StageHistograms {
    fn default() -> Self {
        Self::new()
    }
}

impl StageHistograms {
    /// Empty histograms, fully allocated.
    pub fn new() -> Self {
        let stages = (0..STAGE_COUNT)
            .map(|_| {
                Histogram::new_with_bounds(1, MAX_TRACKABLE_NS, 3)
                    .expect("constant histogram bounds are valid")
            })
            .collect();
        Self { stages }
    }

    /// Forgets every sample (keeps the memory).
    pub fn reset(&mut self) {
        self.stages.iter_mut().for_each(Histogram::reset);
    }

    /// Records every stage of a received command; stages without stamps (e.g. the agent's on
    /// an MPC-only step) are skipped.
    pub fn record_command(&mut self, command: &Command) {
        for stage in Stage::ALL {
            let ns = command.stage_latency_ns(*stage);
            if ns > 0 {
                self.stages[stage.to_wire() as usize].saturating_record(ns);
            }
        }
    }

    /// The histogram of `stage`.
    pub fn stage(&self, stage: Stage) -> &Histogram<u64> {
        &self.stages[stage.to_wire() as usize]
    }

    /// Writes every stage's percentiles into the summary.
    pub fn fill_summary(&self, summary: &mut RunSummary) {
        for stage in Stage::ALL {
            summary.record_latency(*stage, self.stage(*stage));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ipc::Hop;

    #[test]
    fn records_the_stages_a_command_has() {
        let mut h = StageHistograms::new();
        let command = Command {
            mpc_state_hop: Hop {
                publish_ns: 1_000,
                receive_ns: 3_000,
            },
            hop: Hop {
                publish_ns: 10_000,
                receive_ns: 12_000,
            },
            ..Default::default()
        };
        h.record_command(&command);
        assert_eq!(h.stage(Stage::EndToEnd).len(), 1);
        assert_eq!(h.stage(Stage::MpcToPlant).len(), 1);
        assert_eq!(h.stage(Stage::PlantToAgent).len(), 0);
        let e2e = h.stage(Stage::EndToEnd).max();
        assert!(e2e.abs_diff(11_000) <= 11, "{e2e}");
        h.reset();
        assert_eq!(h.stage(Stage::EndToEnd).len(), 0);
    }
}
