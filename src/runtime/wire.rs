//! Every conversion between the wire (`crate::ipc` messages) and the domain (`control`,
//! `plant`) in one place, so that the services and the in-process loop read and write the same
//! numbers and a layout change is made once.

use crate::control::command::CommandParts;
use crate::control::mpc_stage::MeasuredState;
use crate::control::observation::Measurement;
use crate::control::step::{Decision, PlanSource};
use crate::control::{self, AgentOutput};
use crate::ipc::{self, AgentAction, Command, PlantState};
use crate::mpc::{QpFailure, SolveStatus};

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

/// The wire status of where a plan came from.
pub fn plan_status(source: PlanSource) -> ipc::SolveStatus {
    use crate::ipc::SolveStatus as W;
    match source {
        PlanSource::HeldOverBudget => W::ShiftedPrevious,
        PlanSource::Solved(status) => match status {
            SolveStatus::Solved => W::Solved,
            SolveStatus::SolvedInaccurate => W::SolvedInaccurate,
            SolveStatus::MaxSqpIterations | SolveStatus::TimeBudgetExceeded => W::MaxIterations,
            SolveStatus::QpFailed(QpFailure::PrimalInfeasible | QpFailure::DualInfeasible) => {
                W::Infeasible
            }
            SolveStatus::Unsolved | SolveStatus::QpFailed(_) | SolveStatus::InvalidInput => {
                W::NumericalError
            }
        },
    }
}

/// The control-step controller of a wire controller value.
pub fn controller_from_wire(kind: ipc::ControllerKind) -> control::ControllerKind {
    match kind {
        ipc::ControllerKind::Mpc => control::ControllerKind::Mpc,
        ipc::ControllerKind::Ac => control::ControllerKind::Ac,
        ipc::ControllerKind::Ac2Mpc => control::ControllerKind::Ac2Mpc,
        ipc::ControllerKind::Ac3Mpc => control::ControllerKind::Ac3Mpc,
    }
}

/// The wire value of a controller.
pub fn controller_to_wire(kind: control::ControllerKind) -> ipc::ControllerKind {
    match kind {
        control::ControllerKind::Mpc => ipc::ControllerKind::Mpc,
        control::ControllerKind::Ac => ipc::ControllerKind::Ac,
        control::ControllerKind::Ac2Mpc => ipc::ControllerKind::Ac2Mpc,
        control::ControllerKind::Ac3Mpc => ipc::ControllerKind::Ac3Mpc,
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
    fn solver_statuses_map_to_the_wire() {
        use crate::ipc::SolveStatus as W;
        let solved = |s| plan_status(PlanSource::Solved(s));
        assert_eq!(solved(SolveStatus::Solved), W::Solved);
        assert_eq!(
            solved(SolveStatus::QpFailed(QpFailure::PrimalInfeasible)),
            W::Infeasible
        );
        assert_eq!(
            solved(SolveStatus::QpFailed(QpFailure::Numerical)),
            W::NumericalError
        );
        assert_eq!(solved(SolveStatus::TimeBudgetExceeded), W::MaxIterations);
        assert_eq!(plan_status(PlanSource::HeldOverBudget), W::ShiftedPrevious);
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

    #[test]
    fn controllers_round_trip_through_the_wire() {
        for k in ControllerKind::ALL {
            assert_eq!(controller_from_wire(controller_to_wire(k)), k);
        }
    }
}
