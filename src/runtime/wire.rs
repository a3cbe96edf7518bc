//! Every conversion between the wire (`crate::ipc` messages) and the domain (`control`,
//! `plant`) in one place, so that the services and the in-process loop read and write the same
//! numbers and a layout change is made once.

use crate::control::AgentOutput;
use crate::control::command::CommandParts;
use crate::control::mpc_stage::MeasuredState;
use crate::control::observation::Measurement;
use crate::control::step::{Decision, PlanSource};
use crate::control::{QpFailure, SolveStatus};
use crate::episode::Episode;
use crate::ipc::{AgentAction, Command, PlanStatus, PlantState};

/// The MPC's measured state of a state message: position, yaw and steering angle with the
/// sensor's speed (as `episode::setup::measured_state` does in-process).
pub fn measured_state(state: &PlantState) -> MeasuredState {
    let s = &state.state;
    [s[0], s[1], s[2], s[3], state.measured_speed_mps]
}

/// The agent's measurement of a state message (as `episode::setup::measurement` does
/// in-process).
pub fn measurement(state: &PlantState) -> Measurement {
    Measurement {
        speed_mps: state.measured_speed_mps,
        ref_speed_mps: state.ref_speed_mps,
        accel_mps2: state.accel_mps2,
    }
}

/// The agent's input carried by an action message.
pub fn agent_output(action: &AgentAction) -> AgentOutput {
    AgentOutput {
        action: action.a_rl_cmd,
        lambda_per_s: action.lambda_cmd_per_s,
    }
}

/// The command parts a command message carries (what the plant applies, and what the agent
/// records of the step).
pub fn command_parts(c: &Command) -> CommandParts {
    CommandParts {
        throttle_brake: c.throttle_brake,
        steering_rate_radps: c.steer_rate_radps,
        a_mpc: c.a_mpc_cmd,
        a_rl: c.a_rl_cmd,
        saturated: c.flags & Command::FLAG_SATURATED != 0,
    }
}

/// The state message of step `seq` of `episode`'s episode `episode_id` (what the plant
/// publishes, and what a test standing in for the plant sends).
pub fn state_message(episode: &Episode, seq: u64, episode_id: u64, flags: u32) -> PlantState {
    let s = *episode.state();
    let m = episode.measurement();
    let mut msg = PlantState {
        seq,
        episode_id,
        sim_time_s: s.time_s,
        state: [s.x_m, s.y_m, s.yaw_rad, s.steer_rad, s.speed_mps],
        measured_speed_mps: s.measured_speed_mps,
        accel_mps2: s.accel_mps2,
        distance_m: s.distance_m,
        ref_speed_mps: m.ref_speed_mps,
        flags,
        ..Default::default()
    };
    episode.reference_horizon(&mut msg.ref_speed_horizon_mps);
    msg
}

/// The command message of step `state.seq`.
pub fn command_message(state: &PlantState, parts: &CommandParts, flags: u32) -> Command {
    Command {
        seq: state.seq,
        episode_id: state.episode_id,
        sim_time_s: state.sim_time_s,
        throttle_brake: parts.throttle_brake,
        steer_rate_radps: parts.steering_rate_radps,
        a_mpc_cmd: parts.a_mpc,
        a_rl_cmd: parts.a_rl,
        flags,
        mpc_state_hop: state.hop,
        ..Default::default()
    }
}

/// The command flags of a decision: saturation and the MPC's fallback (the agent's fallbacks
/// are the MPC service's to add: the decision does not know why the agent's input was 0).
pub fn decision_flags(decision: &Decision) -> u32 {
    let mut flags = 0;
    if decision.parts.saturated {
        flags |= Command::FLAG_SATURATED;
    }
    if decision.mpc_fallback() {
        flags |= Command::FLAG_MPC_FALLBACK;
    }
    flags
}

/// The wire status of where a plan came from: one value per solver outcome, plus the
/// over-budget hold.
pub fn plan_status(source: PlanSource) -> PlanStatus {
    use PlanStatus as W;
    let PlanSource::Solved(status) = source else {
        return W::ShiftedPrevious;
    };
    match status {
        SolveStatus::Solved => W::Solved,
        SolveStatus::SolvedInaccurate => W::SolvedInaccurate,
        SolveStatus::MaxSqpIterations => W::MaxIterations,
        SolveStatus::TimeBudgetExceeded => W::TimeBudgetExceeded,
        SolveStatus::QpFailed(failure) => match failure {
            QpFailure::PrimalInfeasible => W::Infeasible,
            QpFailure::DualInfeasible => W::DualInfeasible,
            QpFailure::MaxIterations => W::QpMaxIterations,
            QpFailure::MaxTime => W::QpMaxTime,
            QpFailure::Numerical => W::NumericalError,
            QpFailure::NonFinite => W::QpNonFinite,
            QpFailure::DataUpdate => W::QpDataUpdate,
        },
        SolveStatus::InvalidInput => W::InvalidInput,
        SolveStatus::Unsolved => W::Unsolved,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::{ControllerKind, command::compose};

    #[test]
    fn measured_state_uses_the_sensor_speed() {
        let state = PlantState {
            state: [1.0, 2.0, 0.3, 0.04, 5.0],
            measured_speed_mps: 5.25,
            ..Default::default()
        };
        assert_eq!(measured_state(&state), [1.0, 2.0, 0.3, 0.04, 5.25]);
    }

    #[test]
    fn every_solver_outcome_has_its_own_wire_status_with_the_same_fallback_meaning() {
        let failures = [
            QpFailure::PrimalInfeasible,
            QpFailure::DualInfeasible,
            QpFailure::MaxIterations,
            QpFailure::MaxTime,
            QpFailure::Numerical,
            QpFailure::NonFinite,
            QpFailure::DataUpdate,
        ];
        let mut statuses = vec![
            SolveStatus::Solved,
            SolveStatus::SolvedInaccurate,
            SolveStatus::MaxSqpIterations,
            SolveStatus::TimeBudgetExceeded,
            SolveStatus::InvalidInput,
            SolveStatus::Unsolved,
        ];
        statuses.extend(failures.map(SolveStatus::QpFailed));
        let mut seen = std::collections::BTreeSet::new();
        for status in statuses {
            let wire = plan_status(PlanSource::Solved(status));
            assert!(seen.insert(wire), "{status:?} shares {wire:?}");
            assert_eq!(wire.is_fallback(), status.is_fallback(), "{status:?}");
        }
        let held = plan_status(PlanSource::HeldOverBudget);
        assert!(seen.insert(held) && held.is_fallback());
        assert_eq!(
            seen.len(),
            PlanStatus::ALL.len(),
            "every wire value is used"
        );
    }

    #[test]
    fn commands_carry_the_parts_unchanged_both_ways() {
        let state = PlantState {
            seq: 4,
            episode_id: 2,
            sim_time_s: 0.4,
            ..Default::default()
        };
        let parts = compose(ControllerKind::Ac3Mpc, 0.7, 0.01, 0.5);
        let c = command_message(&state, &parts, Command::FLAG_SATURATED);
        assert_eq!((c.seq, c.episode_id), (4, 2));
        assert_eq!(c.throttle_brake, 1.0);
        assert_eq!(c.a_mpc_cmd.to_bits(), parts.a_mpc.to_bits());
        assert_eq!(c.a_rl_cmd.to_bits(), parts.a_rl.to_bits());
        assert_eq!(command_parts(&c), parts);
    }
}
