//! `ac3-mpc`: the control loop's owner. For each `PlantState[i]` it waits for the agent's
//! `AgentAction[i]` (budgeted), solves the OCP with a_rl and λ, composes u = u_mpc + u_rl and
//! publishes `MpcPlan[i]` (first, so the agent has it before state i + 1 can exist) and
//! `Command[i]`.
//!
//! Fallbacks (counted through the command's flags): the agent late or invalid → MPC-only step
//! (a_rl = λ = 0); the solve failed (the solver returns its shifted previous plan) or, in
//! realtime, over its budget → the shifted previous plan; N consecutive fallbacks → safe stop.
//! For AC (no MPC) the command is the agent's action; for MPC the agent is not waited for.
//!
//! A dead agent is not a late one. While the MPC waits for an action it looks, every
//! [`LIVENESS_SLICE`] (and after every missed budget), whether the agent's process is still
//! there: the publisher count of `ac3/<instance>/agent_action` after removing the resources of
//! dead nodes. Once the agent is gone the MPC runs MPC-only steps without waiting (flags
//! AGENT_FALLBACK | AGENT_ABSENT, counted as agent fallbacks, not as misses that lead to a safe
//! stop), until an action of the running episode arrives again from a restarted agent.

use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use crate::control::closed_loop::LOCKSTEP_TIME_BUDGET_S;
use crate::control::command::{CommandParts, compose};
use crate::control::mpc_stage::MeasuredState;
use crate::control::{ControllerKind, MpcStage, Setup};
use crate::ipc::{
    AgentAction, Command, EpisodeControl, HORIZON_POINTS, Hop, INPUT_DIM, InputFaults, IpcNode,
    MPC_HORIZON, MpcPlan, PlantState, Publisher, Subscriber,
};
use crate::mpc::{QpFailure, SolveStatus};

use super::error::RuntimeError;
use super::plant_loop::SAFE_STOP_PARTS;
use super::service::{
    ControlEvent, EpisodeSpec, STOP_POLL, ServiceOptions, drain_control, wait_or_stop,
};
use super::settings::LoopMode;
use super::signal::{stop_flag, stop_requested};
use super::systemd;

/// How long a stopping MPC waits for the next state to answer it with a safe stop.
const SAFE_STOP_ANSWER_WAIT: Duration = Duration::from_millis(500);

/// While waiting for the agent's action, how often the MPC checks that the agent's process is
/// still there. A dead agent is detected within this (plus a dead-node scan), not after the
/// lockstep liveness timeout.
pub const LIVENESS_SLICE: Duration = Duration::from_millis(50);

/// Runs the MPC service until SIGINT/SIGTERM.
pub fn run_mpc(opts: &ServiceOptions) -> Result<(), RuntimeError> {
    let stop = stop_flag()?;
    let setup = opts.load_setup()?;
    super::realtime_os::apply_for_service("ac3-mpc", &opts.settings.realtime_os.mpc);
    let node = opts.open_node("ac3-mpc")?;
    // The state subscriber is created last: every state this MPC receives was published after
    // its action and control subscribers existed, so a restarted MPC never misses the agent's
    // answer to a state it is given, nor the episode-control history.
    let actions = node.subscriber(opts.wait)?;
    let control = node.subscriber(opts.wait)?;
    let ports = MpcPorts {
        states: node.subscriber(opts.wait)?,
        actions,
        control,
        plans: node.publisher(opts.wait.mode)?,
        commands: node.publisher(opts.wait.mode)?,
    };
    let mut mpc_loop = MpcLoop::new(opts, &node);
    systemd::watchdog();
    systemd::service_ready(
        "ac3-mpc",
        &format!("waiting for plant states on ac3/{}", opts.instance),
    )?;
    while !stop_requested(stop) {
        let state = wait_or_stop(&ports.states, Instant::now() + STOP_POLL, stop)?;
        mpc_loop.handle_control(&ports, &setup)?;
        if let Some(state) = state {
            mpc_loop.step(&ports, &state, stop)?;
        }
    }
    systemd::notify_or_warn("ac3-mpc", "STOPPING", systemd::notify_stopping());
    // Finish: answer the next state of a running episode with a safe stop, so the plant
    // brakes instead of waiting for a controller that is gone.
    if mpc_loop.active.is_some() {
        let never = AtomicBool::new(false);
        if let Some(state) = wait_or_stop(
            &ports.states,
            Instant::now() + SAFE_STOP_ANSWER_WAIT,
            &never,
        )? && state.flags & PlantState::FLAG_TERMINAL == 0
        {
            let mut command = command_message(&state, &SAFE_STOP_PARTS, Command::FLAG_SAFE_STOP);
            ports.commands.send(&mut command)?;
        }
    }
    Ok(())
}

struct MpcPorts {
    states: Subscriber<PlantState>,
    actions: Subscriber<AgentAction>,
    control: Subscriber<EpisodeControl>,
    plans: Publisher<MpcPlan>,
    commands: Publisher<Command>,
}

/// The episode being controlled.
struct Active {
    spec: EpisodeSpec,
    stage: Option<MpcStage>,
    /// The last fresh plan's inputs and how many steps it has been shifted since.
    plan_u: [[f64; INPUT_DIM]; MPC_HORIZON],
    plan_shift: usize,
    consecutive_misses: u32,
    safe_stop: bool,
    /// This process's subscriber counts at the Reset.
    faults_baseline: InputFaults,
}

/// What the MPC knows about the agent's process.
#[derive(Debug, Clone, Copy)]
struct AgentLink {
    /// False once the agent is known to be gone; true again when an action of the running
    /// episode arrives.
    present: bool,
    /// Earliest time of the next dead-node scan (rate limit on the fault path).
    next_scan: Instant,
    /// The agent's input faults of this episode as reported in its last action.
    reported: InputFaults,
    /// Faults reported by agent processes of this episode that have since died.
    carried: InputFaults,
}

impl AgentLink {
    fn new() -> Self {
        Self {
            present: true,
            next_scan: Instant::now(),
            reported: InputFaults::default(),
            carried: InputFaults::default(),
        }
    }
}

/// How the agent's part of a step was settled.
#[derive(Debug, Clone, Copy, PartialEq)]
enum AgentInput {
    /// The action of this state.
    Action(AgentAction),
    /// No usable action in time (late, invalid, or a stop request): a counted miss.
    Missed,
    /// The agent's process is gone: a deliberate MPC-only step.
    Absent,
}

struct MpcLoop<'a> {
    opts: &'a ServiceOptions,
    node: &'a IpcNode,
    active: Option<Active>,
    agent: AgentLink,
}

impl<'a> MpcLoop<'a> {
    fn new(opts: &'a ServiceOptions, node: &'a IpcNode) -> Self {
        Self {
            opts,
            node,
            active: None,
            agent: AgentLink::new(),
        }
    }

    /// Whether the agent's process still publishes actions. A killed agent's publisher stays
    /// registered until its dead node is cleaned, so a non-zero count is confirmed by a
    /// dead-node scan (at most once per [`LIVENESS_SLICE`]: directory reads, fault path only).
    fn agent_alive(&mut self, actions: &Subscriber<AgentAction>) -> bool {
        if actions.publisher_count() == 0 {
            return false;
        }
        let now = Instant::now();
        if now < self.agent.next_scan {
            return true;
        }
        self.agent.next_scan = now + LIVENESS_SLICE;
        if self.node.cleanup_dead_nodes().cleaned == 0 {
            return true;
        }
        actions.publisher_count() > 0
    }

    /// Marks the agent as gone: its counts so far are kept, the sequence restarts with the
    /// next agent process.
    fn agent_lost(&mut self, actions: &Subscriber<AgentAction>) {
        self.agent.present = false;
        self.agent.carried = self.agent.carried.plus(self.agent.reported);
        self.agent.reported = InputFaults::default();
        actions.reset_sequence();
    }

    /// The agent's action for `state`, a miss, or absence (see the module docs).
    fn agent_input(
        &mut self,
        ports: &MpcPorts,
        state: &PlantState,
        deadline: Instant,
        stop: &AtomicBool,
    ) -> Result<AgentInput, RuntimeError> {
        let episode_id = state.episode_id;
        if !self.agent.present {
            // A restarted agent answers states from the moment it has re-joined the episode:
            // any action of this episode marks it present, and this state's action is used.
            let mut this_step = None;
            while let Some(a) = ports.actions.try_receive()? {
                if a.episode_id == episode_id {
                    self.agent.present = true;
                    self.agent.reported =
                        InputFaults::from_wire(a.rejected_messages, a.sequence_errors);
                    if a.seq == state.seq {
                        this_step = Some(a);
                    }
                }
            }
            if !self.agent.present {
                return Ok(AgentInput::Absent);
            }
            if let Some(a) = this_step {
                return Ok(usable(a));
            }
        }
        loop {
            let slice = (Instant::now() + LIVENESS_SLICE).min(deadline);
            if let Some(a) = wait_action(&ports.actions, state, slice, stop)? {
                self.agent.reported =
                    InputFaults::from_wire(a.rejected_messages, a.sequence_errors);
                return Ok(usable(a));
            }
            if stop_requested(stop) {
                return Ok(AgentInput::Missed);
            }
            if !self.agent_alive(&ports.actions) {
                self.agent_lost(&ports.actions);
                return Ok(AgentInput::Absent);
            }
            if Instant::now() >= deadline {
                return Ok(AgentInput::Missed);
            }
        }
    }

    fn handle_control(&mut self, ports: &MpcPorts, setup: &Setup) -> Result<(), RuntimeError> {
        drain_control(&ports.control, |event| {
            match event {
                ControlEvent::Reset(spec) => {
                    // Lockstep runs lift the solver's wall-clock budget exactly as the
                    // in-process loop does, so that the machine's load cannot change a
                    // trajectory; realtime keeps it.
                    let mut settings = setup.mpc.clone();
                    if self.opts.mode == LoopMode::Lockstep {
                        settings.solver.time_budget_s = LOCKSTEP_TIME_BUDGET_S;
                    }
                    let stage = MpcStage::new(spec.controller, &settings)
                        .map_err(|e| RuntimeError::Failed(format!("mpc: {e}")))?;
                    ports.actions.reset_sequence();
                    self.agent = AgentLink::new();
                    self.active = Some(Active {
                        spec,
                        stage,
                        plan_u: [[0.0; INPUT_DIM]; MPC_HORIZON],
                        plan_shift: 0,
                        consecutive_misses: 0,
                        safe_stop: false,
                        faults_baseline: own_faults(ports),
                    });
                }
                ControlEvent::Stop { episode_id } => {
                    if self
                        .active
                        .as_ref()
                        .is_some_and(|a| a.spec.episode_id == episode_id)
                    {
                        self.active = None;
                    }
                }
                ControlEvent::Start { .. } => {}
            }
            Ok(())
        })
    }

    fn step(
        &mut self,
        ports: &MpcPorts,
        state: &PlantState,
        stop: &AtomicBool,
    ) -> Result<(), RuntimeError> {
        let received = Instant::now();
        let opts = self.opts;
        let Some(active) = self.active.as_ref() else {
            return Ok(());
        };
        // States of another episode and terminal states are not answered. A state flagged
        // AWAITING_CONTROLLER (the plant holds the brake until a controller answers) is.
        if state.episode_id != active.spec.episode_id
            || state.flags & PlantState::FLAG_TERMINAL != 0
        {
            return Ok(());
        }
        let realtime = opts.mode == LoopMode::Realtime;
        let kind = active.spec.controller;

        // Agent: a_rl and λ of this step, or an MPC-only step.
        let mut action_hop = Hop::default();
        let mut agent_state_hop = Hop::default();
        let mut agent_fallback = false;
        let mut agent_absent = false;
        let (action, lambda) = if kind.uses_agent() {
            let deadline = received
                + if realtime {
                    opts.settings.budgets.agent()
                } else {
                    opts.settings.fallback.lockstep_timeout()
                };
            match self.agent_input(ports, state, deadline, stop)? {
                AgentInput::Action(a) => {
                    action_hop = a.hop;
                    agent_state_hop = a.state_hop;
                    (a.a_rl_mps2, a.lambda_mps3)
                }
                AgentInput::Missed => {
                    agent_fallback = true;
                    (0.0, 0.0)
                }
                AgentInput::Absent => {
                    agent_fallback = true;
                    agent_absent = true;
                    (0.0, 0.0)
                }
            }
        } else {
            (0.0, 0.0)
        };
        let agent_faults = self.agent.carried.plus(self.agent.reported);
        let Some(active) = self.active.as_mut() else {
            return Ok(());
        };

        // MPC: solve, or the shifted previous plan.
        let mut plan = MpcPlan {
            seq: state.seq,
            episode_id: state.episode_id,
            sim_time_s: state.sim_time_s,
            state_hop: state.hop,
            action_hop,
            ..Default::default()
        };
        let mut mpc_fallback = false;
        let (a_mpc, omega) = match active.stage.as_mut() {
            Some(stage) => {
                stage
                    .reference_mut()
                    .copy_from_slice(&state.ref_speed_horizon_mps[..HORIZON_POINTS]);
                let measured = measured_state(state);
                let solve_start = Instant::now();
                let solution = stage.solve(&measured, action_rl(kind, action), lambda);
                let solve_time = solve_start.elapsed();
                plan.solve_time_ns = solve_time.as_nanos() as u64;
                plan.iterations = solution.qp_iterations;
                let late = realtime && solve_time > opts.settings.budgets.mpc();
                if late {
                    // Over budget: keep to the previous plan, shifted by one more step.
                    active.plan_shift += 1;
                    mpc_fallback = true;
                    plan.status = crate::ipc::SolveStatus::ShiftedPrevious.to_wire();
                    let k = active.plan_shift.min(MPC_HORIZON - 1);
                    plan.u_horizon = active.plan_u;
                    let u = active.plan_u[k];
                    plan.u_mpc = u;
                    (u[0], u[1])
                } else {
                    mpc_fallback = solution.status.is_fallback();
                    plan.status = wire_status(solution.status).to_wire();
                    for (dst, src) in plan.u_horizon.iter_mut().zip(solution.u()) {
                        *dst = *src;
                    }
                    for (dst, src) in plan
                        .speed_horizon_mps
                        .iter_mut()
                        .zip(solution.predicted_speed_mps())
                    {
                        *dst = *src;
                    }
                    active.plan_u = plan.u_horizon;
                    active.plan_shift = 0;
                    (solution.u0[0], solution.u0[1])
                }
            }
            None => (0.0, 0.0),
        };

        let mut parts = compose(kind, a_mpc, omega, action);
        let mut flags = if parts.saturated {
            Command::FLAG_SATURATED
        } else {
            0
        };
        if agent_fallback {
            flags |= Command::FLAG_AGENT_FALLBACK;
        }
        if agent_absent {
            flags |= Command::FLAG_AGENT_ABSENT;
        }
        if mpc_fallback {
            flags |= Command::FLAG_MPC_FALLBACK;
        }
        // An absent agent is a known state, not a miss: the MPC alone controls the vehicle
        // (for AC, which has no MPC, nobody does: a miss).
        let agent_miss = agent_fallback && (!agent_absent || active.stage.is_none());
        if agent_miss || mpc_fallback {
            active.consecutive_misses += 1;
        } else {
            active.consecutive_misses = 0;
        }
        if active.consecutive_misses >= opts.settings.fallback.consecutive_misses_to_safe_stop {
            active.safe_stop = true;
        }
        if active.safe_stop {
            parts = SAFE_STOP_PARTS;
            flags = (flags & !Command::FLAG_SATURATED) | Command::FLAG_SAFE_STOP;
        }
        plan.u_mpc = [parts.a_mpc, parts.steering_rate_radps];
        if active.stage.is_some() {
            ports.plans.send(&mut plan)?;
        }
        let mut command = command_message(state, &parts, flags);
        command.agent_state_hop = agent_state_hop;
        command.action_hop = action_hop;
        let upstream = own_faults(ports)
            .since(active.faults_baseline)
            .plus(agent_faults);
        (command.upstream_rejected, command.upstream_sequence_errors) = upstream.to_wire();
        ports.commands.send(&mut command)?;
        Ok(())
    }
}

/// The MPC's own input faults (states and actions), over the process's lifetime.
fn own_faults(ports: &MpcPorts) -> InputFaults {
    InputFaults::of(&ports.states)
        .plus(InputFaults::of(&ports.actions))
        .plus(InputFaults::of_control(&ports.control))
}

/// An action of this state: used if the agent marked it valid, a miss otherwise.
fn usable(a: AgentAction) -> AgentInput {
    if a.flags & AgentAction::FLAG_VALID != 0 {
        AgentInput::Action(a)
    } else {
        AgentInput::Missed
    }
}

/// The a_rl entering the MPC's augmented state: the agent's compensation for the cooperative
/// OCP (AC³MPC), 0 otherwise, as in `control::closed_loop::ControlStep::step`.
fn action_rl(kind: ControllerKind, action: f64) -> f64 {
    if kind.cooperative() { action } else { 0.0 }
}

/// Waits for the agent's action on this state; older actions are stale and skipped.
fn wait_action(
    actions: &Subscriber<AgentAction>,
    state: &PlantState,
    deadline: Instant,
    stop: &AtomicBool,
) -> Result<Option<AgentAction>, RuntimeError> {
    loop {
        match wait_or_stop(actions, deadline, stop)? {
            None => return Ok(None),
            Some(a) if a.episode_id == state.episode_id && a.seq == state.seq => {
                return Ok(Some(a));
            }
            Some(_) => continue,
        }
    }
}

/// The command message of step `state.seq`.
fn command_message(state: &PlantState, parts: &CommandParts, flags: u32) -> Command {
    Command {
        seq: state.seq,
        episode_id: state.episode_id,
        sim_time_s: state.sim_time_s,
        throttle_brake: parts.throttle_brake,
        steer_rate_radps: parts.steering_rate_radps,
        a_mpc_mps2: parts.a_mpc,
        a_rl_mps2: parts.a_rl,
        flags,
        mpc_state_hop: state.hop,
        ..Default::default()
    }
}

/// The wire status of a solve.
fn wire_status(status: SolveStatus) -> crate::ipc::SolveStatus {
    use crate::ipc::SolveStatus as W;
    match status {
        SolveStatus::Solved => W::Solved,
        SolveStatus::SolvedInaccurate => W::SolvedInaccurate,
        SolveStatus::MaxSqpIterations | SolveStatus::TimeBudgetExceeded => W::MaxIterations,
        SolveStatus::QpFailed(QpFailure::PrimalInfeasible | QpFailure::DualInfeasible) => {
            W::Infeasible
        }
        SolveStatus::Unsolved | SolveStatus::QpFailed(_) | SolveStatus::InvalidInput => {
            W::NumericalError
        }
    }
}

/// The MPC's measured state of a state message: position, yaw and steering angle with the
/// sensor's speed (as `control::setup::measured_state` does in-process).
fn measured_state(state: &PlantState) -> MeasuredState {
    let s = &state.state;
    [s[0], s[1], s[2], s[3], state.measured_speed_mps]
}

#[cfg(test)]
mod tests {
    use super::*;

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
        assert_eq!(wire_status(SolveStatus::Solved), W::Solved);
        assert_eq!(
            wire_status(SolveStatus::QpFailed(QpFailure::PrimalInfeasible)),
            W::Infeasible
        );
        assert_eq!(
            wire_status(SolveStatus::QpFailed(QpFailure::Numerical)),
            W::NumericalError
        );
        assert_eq!(
            wire_status(SolveStatus::TimeBudgetExceeded),
            W::MaxIterations
        );
    }

    #[test]
    fn commands_carry_the_parts_unchanged() {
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
        assert_eq!(c.a_mpc_mps2.to_bits(), parts.a_mpc.to_bits());
        assert_eq!(c.a_rl_mps2.to_bits(), parts.a_rl.to_bits());
        assert_eq!(action_rl(ControllerKind::Mpc, 0.5), 0.0);
        assert_eq!(action_rl(ControllerKind::Ac2Mpc, 0.5), 0.0);
        assert_eq!(action_rl(ControllerKind::Ac3Mpc, 0.5), 0.5);
    }
}
