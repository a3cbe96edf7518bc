//! The MPC's and the agent's own figures of an episode ([`ServiceReport`]), and how the plant
//! and the launcher add them up.
//!
//! Each service counts its own input faults (rejections, sequence errors) and, for the MPC,
//! its decisions (steps, fallbacks, safe stops, clamped inputs). [`Reporter`] publishes them
//! on the service's report topic when a fault count changes (never on a fault-free step) and
//! once more, flagged final, when the episode is over for the service: its terminal state, a
//! Stop, or the next Reset. So the counts reach the run summary whether or not the service
//! ever published a data message, and a launcher whose plant died still has the MPC's and
//! the agent's view of the episode. [`ReportTally`] keeps the newest report of each process
//! of one episode (a restarted service is a new process with its own counts) and sums them.

use crate::ipc::messages::ServiceReport;
use crate::ipc::{Command, InputFaults, Publisher, RunSummary, Subscriber};
use crate::runtime::error::RuntimeError;

/// The figures of one report that decide whether it is worth sending: faults and flags.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct Trigger {
    faults: InputFaults,
    clamped_inputs: u64,
    flags: u32,
}

/// How a service takes part in the episode of a Reset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Part {
    /// It serves the episode.
    Serves,
    /// It has nothing to do in it (the agent in an episode without an agent): it reports the
    /// messages it refused, not the gaps of streams it does not consume (it reads states only
    /// to drop them, and a latest-value reader that falls behind sees gaps).
    Idle,
    /// It refused the Reset (reported at once, flag REFUSED); otherwise as `Idle`.
    Refused,
}

/// One service's report of its current episode, published on its topic.
pub struct Reporter<const SOURCE: u32> {
    publisher: Publisher<ServiceReport<SOURCE>>,
    seq: u64,
    /// The report of the last Reset's episode (episode 0: none yet, nothing is reported).
    report: ServiceReport<SOURCE>,
    /// This process's input faults at that Reset.
    baseline: InputFaults,
    /// Whether its sequence errors count (it consumes the streams).
    consumes: bool,
    /// What the last published report said.
    sent: Option<Trigger>,
}

impl<const SOURCE: u32> Reporter<SOURCE> {
    pub fn new(publisher: Publisher<ServiceReport<SOURCE>>) -> Self {
        Self {
            publisher,
            seq: 0,
            report: ServiceReport::default(),
            baseline: InputFaults::default(),
            consumes: true,
            sent: None,
        }
    }

    /// Announces this process before its first Reset: a final report of episode 0 (no
    /// episode has that id), which the topic retains. A launcher whose MPC and agent run on
    /// another host sees the bridge's ports, not the services; the announcement, handed on by
    /// the bridges, tells it that each service runs (a service creates its subscribers before
    /// its report publisher). Every episode's tally ignores it (another episode).
    pub fn announce(&mut self) -> Result<(), RuntimeError> {
        self.report = ServiceReport {
            pid: std::process::id(),
            flags: ServiceReport::<SOURCE>::FLAG_FINAL,
            ..Default::default()
        };
        self.publish(InputFaults::default())
    }

    /// The episode being reported (0 before the first Reset).
    pub fn episode_id(&self) -> u64 {
        self.report.episode_id
    }

    /// The last Reset's episode, when this process refused it.
    pub fn refused_episode(&self) -> Option<u64> {
        (self.report.flags & ServiceReport::<SOURCE>::FLAG_REFUSED != 0)
            .then_some(self.report.episode_id)
    }

    /// The newest episode this process began, when a Reset of `episode_id` would repeat it
    /// (once it has ended) or go back before it; a second Reset of the episode still running
    /// is not a repeat. Episode ids only grow on long-lived services: the last samples of an
    /// earlier episode stay in the latest-value slots, and under the same id (or under the
    /// next one, which a tracker pinned to the repeated id accepts too) they would pass for
    /// the new episode's. Such a Reset is refused without a report of its own: every report
    /// subscriber's sequence tracking drops a report of an older episode than one it has
    /// seen, and the topic keeps retaining the newest episode's report, after which a client
    /// numbers.
    pub fn repeated_by(&self, episode_id: u64) -> Option<u64> {
        let last = self.report.episode_id;
        let ended = self.report.flags & ServiceReport::<SOURCE>::FLAG_FINAL != 0;
        repeats_episode(last, ended, episode_id).then_some(last)
    }

    /// Hands the last report to subscribers that joined since (the topic's history of 1),
    /// while no episode runs for this service (none begun, or its final report sent): a
    /// client of long-lived services numbers its episodes after it, also when the plant
    /// (and its retained summary) was restarted. Never during an episode, so the step path
    /// does not connect ports.
    pub fn update_connections_while_idle(&self) -> Result<(), RuntimeError> {
        if self.report.episode_id == 0
            || self.report.flags & ServiceReport::<SOURCE>::FLAG_FINAL != 0
        {
            self.publisher.update_connections()?;
        }
        Ok(())
    }

    /// A Reset of `episode_id` was accepted. The previous episode's report is finished
    /// first; a refusal is published at once, so that the plant and the launcher learn it
    /// before the episode's end.
    pub fn begin(
        &mut self,
        episode_id: u64,
        faults: InputFaults,
        part: Part,
    ) -> Result<(), RuntimeError> {
        self.finish(faults)?;
        let refused = part == Part::Refused;
        self.consumes = part == Part::Serves;
        self.report = ServiceReport {
            episode_id,
            pid: std::process::id(),
            flags: if refused {
                ServiceReport::<SOURCE>::FLAG_REFUSED
            } else {
                0
            },
            ..Default::default()
        };
        self.baseline = faults;
        self.sent = None;
        if refused {
            self.publish(faults)?;
        }
        Ok(())
    }

    /// One state of the episode answered (the MPC's command flags; 0 for the agent).
    pub fn record_step(&mut self, sim_time_s: f64, command_flags: u32) {
        let r = &mut self.report;
        r.steps += 1;
        r.sim_time_s = sim_time_s;
        r.agent_fallbacks += u64::from(command_flags & Command::FLAG_AGENT_FALLBACK != 0);
        r.mpc_fallbacks += u64::from(command_flags & Command::FLAG_MPC_FALLBACK != 0);
        r.safe_stops += u64::from(command_flags & Command::FLAG_SAFE_STOP != 0);
    }

    /// The controller's clamp count of this episode (MPC).
    pub fn set_clamped_inputs(&mut self, clamped: u64) {
        self.report.clamped_inputs = clamped;
    }

    /// Publishes the report if a fault count or a flag changed since the last one (a
    /// comparison on the fault-free path).
    pub fn publish_if_changed(&mut self, faults: InputFaults) -> Result<(), RuntimeError> {
        if self.report.episode_id == 0 {
            return Ok(());
        }
        // Nothing sent yet: a report is due once anything differs from a fault-free start.
        if self.trigger(faults) != self.sent.unwrap_or_default() {
            self.publish(faults)?;
        }
        Ok(())
    }

    /// The episode is over for this service: the final report (once; later changes are
    /// published by [`Reporter::publish_if_changed`] as before).
    pub fn finish(&mut self, faults: InputFaults) -> Result<(), RuntimeError> {
        let final_flag = ServiceReport::<SOURCE>::FLAG_FINAL;
        if self.report.episode_id == 0 || self.report.flags & final_flag != 0 {
            return Ok(());
        }
        self.report.flags |= final_flag;
        self.publish(faults)
    }

    fn trigger(&self, faults: InputFaults) -> Trigger {
        let mut faults = faults.since(self.baseline);
        if !self.consumes {
            faults.sequence_errors = 0;
        }
        Trigger {
            faults,
            clamped_inputs: self.report.clamped_inputs,
            flags: self.report.flags,
        }
    }

    fn publish(&mut self, faults: InputFaults) -> Result<(), RuntimeError> {
        let trigger = self.trigger(faults);
        self.seq += 1;
        let mut msg = ServiceReport {
            seq: self.seq,
            rejected_messages: trigger.faults.rejected,
            sequence_errors: trigger.faults.sequence_errors,
            ..self.report
        };
        self.publisher.send(&mut msg)?;
        self.sent = Some(trigger);
        Ok(())
    }
}

/// Whether a Reset of `episode_id` repeats (or goes back before) `last`, the episode a
/// process began last (0: none), which has `last_ended` (see [`Reporter::repeated_by`]).
fn repeats_episode(last: u64, last_ended: bool, episode_id: u64) -> bool {
    last != 0 && (episode_id < last || (episode_id == last && last_ended))
}

/// The reports of one service for one episode: the newest of the current process, and the
/// sum of the processes before it (restarts).
#[derive(Debug, Clone, Copy, Default)]
pub struct ReportTally<const SOURCE: u32> {
    episode_id: u64,
    current: Option<ServiceReport<SOURCE>>,
    carried: ServiceReport<SOURCE>,
}

impl<const SOURCE: u32> ReportTally<SOURCE> {
    /// An empty tally of `episode_id`.
    pub fn new(episode_id: u64) -> Self {
        Self {
            episode_id,
            ..Default::default()
        }
    }

    /// Takes every pending report (those of other episodes are skipped).
    pub fn drain(&mut self, sub: &Subscriber<ServiceReport<SOURCE>>) -> Result<(), RuntimeError> {
        while let Some(r) = sub.try_receive()? {
            self.take(&r);
        }
        Ok(())
    }

    /// Takes one report.
    pub fn take(&mut self, r: &ServiceReport<SOURCE>) {
        if r.episode_id != self.episode_id {
            return;
        }
        if let Some(previous) = self.current
            && previous.pid != r.pid
        {
            self.carried = sum(&self.carried, &previous);
        }
        self.current = Some(*r);
    }

    /// Whether the current process has sent its final report.
    pub fn is_final(&self) -> bool {
        self.current
            .is_some_and(|r| r.flags & ServiceReport::<SOURCE>::FLAG_FINAL != 0)
    }

    /// Whether the current process refused the episode.
    pub fn refused(&self) -> bool {
        self.current
            .is_some_and(|r| r.flags & ServiceReport::<SOURCE>::FLAG_REFUSED != 0)
    }

    /// Whether any report of the episode arrived.
    pub fn heard(&self) -> bool {
        self.current.is_some()
    }

    /// The figures of every process of the episode, summed.
    pub fn total(&self) -> ServiceReport<SOURCE> {
        match &self.current {
            Some(current) => sum(&self.carried, current),
            None => self.carried,
        }
    }

    /// The input faults of every process of the episode.
    pub fn faults(&self) -> InputFaults {
        let t = self.total();
        InputFaults {
            rejected: t.rejected_messages,
            sequence_errors: t.sequence_errors,
        }
    }
}

fn sum<const S: u32>(a: &ServiceReport<S>, b: &ServiceReport<S>) -> ServiceReport<S> {
    ServiceReport {
        steps: a.steps.saturating_add(b.steps),
        agent_fallbacks: a.agent_fallbacks.saturating_add(b.agent_fallbacks),
        mpc_fallbacks: a.mpc_fallbacks.saturating_add(b.mpc_fallbacks),
        safe_stops: a.safe_stops.saturating_add(b.safe_stops),
        rejected_messages: a.rejected_messages.saturating_add(b.rejected_messages),
        sequence_errors: a.sequence_errors.saturating_add(b.sequence_errors),
        clamped_inputs: a.clamped_inputs.saturating_add(b.clamped_inputs),
        sim_time_s: a.sim_time_s.max(b.sim_time_s),
        ..*b
    }
}

/// The MPC's and the agent's reports of one episode.
#[derive(Debug, Clone, Copy, Default)]
pub struct EpisodeReports {
    pub mpc: ReportTally<{ crate::ipc::messages::report_source::MPC }>,
    pub agent: ReportTally<{ crate::ipc::messages::report_source::AGENT }>,
}

impl EpisodeReports {
    pub fn new(episode_id: u64) -> Self {
        Self {
            mpc: ReportTally::new(episode_id),
            agent: ReportTally::new(episode_id),
        }
    }

    /// The faults both services reported.
    pub fn faults(&self) -> InputFaults {
        self.mpc.faults().plus(self.agent.faults())
    }

    /// Adds the services' faults, clamps and refusals to a summary.
    pub fn fill_summary(&self, summary: &mut RunSummary) {
        let faults = self.faults();
        summary.rejected_messages = summary.rejected_messages.saturating_add(faults.rejected);
        summary.sequence_errors = summary
            .sequence_errors
            .saturating_add(faults.sequence_errors);
        summary.clamped_inputs = self.mpc.total().clamped_inputs;
        if self.mpc.refused() {
            summary.flags |= RunSummary::FLAG_MPC_REFUSED;
        }
        if self.agent.refused() {
            summary.flags |= RunSummary::FLAG_AGENT_REFUSED;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ipc::MpcReport;

    fn report(pid: u32, rejected: u64, flags: u32) -> MpcReport {
        MpcReport {
            episode_id: 3,
            pid,
            rejected_messages: rejected,
            steps: 10,
            flags,
            ..Default::default()
        }
    }

    #[test]
    fn a_reset_that_repeats_or_goes_back_before_the_last_episode_is_a_repeat() {
        assert!(!repeats_episode(0, false, 1), "nothing begun yet");
        assert!(
            !repeats_episode(3, false, 3),
            "a second Reset of the running episode"
        );
        assert!(!repeats_episode(3, false, 4) && !repeats_episode(3, true, 4));
        assert!(
            repeats_episode(3, false, 2),
            "back before the running episode"
        );
        assert!(repeats_episode(3, true, 3), "the ended episode's id again");
        assert!(repeats_episode(3, true, 1));
    }

    #[test]
    fn a_tally_keeps_the_newest_report_per_process_and_sums_the_processes() {
        let mut t = ReportTally::new(3);
        t.take(&report(7, 1, 0));
        t.take(&report(7, 2, 0));
        assert_eq!(t.faults().rejected, 2, "cumulative: the newest replaces");
        t.take(&report(8, 5, MpcReport::FLAG_FINAL));
        assert_eq!(t.faults().rejected, 7, "a restarted process adds its own");
        assert_eq!(t.total().steps, 20);
        assert!(t.is_final() && !t.refused());
        t.take(&MpcReport {
            episode_id: 4,
            ..report(9, 100, 0)
        });
        assert_eq!(
            t.faults().rejected,
            7,
            "another episode's report is skipped"
        );
    }
}
