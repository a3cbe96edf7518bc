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

use crate::control::{AgentOutput, ControllerStep, Decision, PlanSource, Timing};
use crate::episode::Setup;
use crate::ipc::{
    AgentAction, Command, EpisodeControl, HORIZON_POINTS, Hop, InputFaults, IpcNode, MpcPlan,
    MpcReport, PlantState, Publisher, Subscriber,
};

use crate::runtime::error::RuntimeError;
use crate::runtime::services::plant_loop::SAFE_STOP_PARTS;
use crate::runtime::services::report::{Part, Reporter};
use crate::runtime::services::{
    ControlEvent, EpisodeSpec, STOP_POLL, ServiceOptions, drain_control, wait_or_stop,
};
use crate::runtime::settings::LoopMode;
use crate::runtime::supervision::signal::{stop_flag, stop_requested};
use crate::runtime::supervision::systemd;
use crate::runtime::wire;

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
    crate::runtime::supervision::realtime_os::apply_for_service(
        "ac3-mpc",
        &opts.settings.realtime_os.mpc,
    );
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
    let reporter = Reporter::new(node.publisher::<MpcReport>(opts.wait.mode)?);
    let mut mpc_loop = MpcLoop::new(opts, &node, reporter);
    mpc_loop.reporter.announce()?;
    systemd::watchdog();
    systemd::service_ready(
        "ac3-mpc",
        &format!("waiting for plant states on ac3/{}", opts.instance),
    )?;
    while !stop_requested(stop) {
        let state = wait_or_stop(&ports.states, Instant::now() + STOP_POLL, stop)?;
        mpc_loop.handle_control(&ports, &setup)?;
        match state {
            Some(state) => {
                mpc_loop.await_reset_of(&ports, &setup, &state, stop)?;
                mpc_loop.step(&ports, &state, stop)?;
            }
            None => mpc_loop.reporter.update_connections_while_idle()?,
        }
        mpc_loop.reporter.publish_if_changed(own_faults(&ports))?;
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
            let mut command =
                wire::command_message(&state, &SAFE_STOP_PARTS, Command::FLAG_SAFE_STOP);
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
    controller: ControllerStep,
    consecutive_misses: u32,
    safe_stop: bool,
    /// This process's subscriber counts at the Reset.
    faults_baseline: InputFaults,
}

impl Active {
    /// Counts this step's misses and, after `limit` consecutive ones, latches the safe stop:
    /// the command then brakes whatever was decided.
    fn command_after_misses(
        &mut self,
        decision: &Decision,
        agent: &SettledAgent,
        limit: u32,
    ) -> (crate::control::CommandParts, u32) {
        let mut flags = wire::decision_flags(decision) | agent.flags();
        // An absent agent is a known state, not a miss: the MPC alone controls the vehicle
        // (for AC, which has no MPC, nobody does: a miss).
        let agent_miss = agent.fallback && (!agent.absent || !self.controller.has_mpc());
        if agent_miss || decision.mpc_fallback() {
            self.consecutive_misses += 1;
        } else {
            self.consecutive_misses = 0;
        }
        if self.consecutive_misses >= limit {
            self.safe_stop = true;
        }
        if self.safe_stop {
            flags = (flags & !Command::FLAG_SATURATED) | Command::FLAG_SAFE_STOP;
            (SAFE_STOP_PARTS, flags)
        } else {
            (decision.parts, flags)
        }
    }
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

/// The agent's part of a step as the MPC uses it.
#[derive(Debug, Clone, Copy, Default)]
struct SettledAgent {
    /// a_rl and λ (zeros for a fallback or a controller without an agent).
    output: AgentOutput,
    action_hop: Hop,
    state_hop: Hop,
    /// No usable action: an MPC-only step.
    fallback: bool,
    /// The agent's process is gone.
    absent: bool,
}

impl SettledAgent {
    fn flags(&self) -> u32 {
        let mut flags = 0;
        if self.fallback {
            flags |= Command::FLAG_AGENT_FALLBACK;
        }
        if self.absent {
            flags |= Command::FLAG_AGENT_ABSENT;
        }
        flags
    }
}

struct MpcLoop<'a> {
    opts: &'a ServiceOptions,
    node: &'a IpcNode,
    active: Option<Active>,
    agent: AgentLink,
    /// This process's figures of the last Reset's episode (served or refused).
    reporter: Reporter<{ crate::ipc::messages::report_source::MPC }>,
    /// The episode of the last Reset, when this MPC refused it: its states are answered
    /// with safe-stop commands, so the plant ends it at once instead of waiting for a
    /// controller (a client need not read the reports to see the episode end).
    refused: Option<u64>,
}

impl<'a> MpcLoop<'a> {
    fn new(
        opts: &'a ServiceOptions,
        node: &'a IpcNode,
        reporter: Reporter<{ crate::ipc::messages::report_source::MPC }>,
    ) -> Self {
        Self {
            opts,
            node,
            active: None,
            agent: AgentLink::new(),
            reporter,
            refused: None,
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
        drain_control(&ports.control, |event| self.on_control(ports, setup, event))
    }

    /// An episode's first state that came before its Reset (across a bridge) is held until
    /// that Reset ([`crate::runtime::services::await_reset`]), then answered as usual.
    fn await_reset_of(
        &mut self,
        ports: &MpcPorts,
        setup: &Setup,
        state: &PlantState,
        stop: &AtomicBool,
    ) -> Result<(), RuntimeError> {
        crate::runtime::services::await_reset(
            &ports.control,
            state,
            self.reporter.episode_id(),
            self.opts.reset_wait(),
            stop,
            |event| self.on_control(ports, setup, event),
        )
    }

    fn on_control(
        &mut self,
        ports: &MpcPorts,
        setup: &Setup,
        event: ControlEvent,
    ) -> Result<(), RuntimeError> {
        match event {
            ControlEvent::Reset(spec) => {
                let timing = match self.opts.mode {
                    LoopMode::Lockstep => Timing::Lockstep,
                    LoopMode::Realtime => Timing::Realtime {
                        mpc_budget: self.opts.settings.budgets.mpc(),
                    },
                };
                // A Reset that repeats an episode id is refused (logged), one this MPC
                // cannot serve refused and reported; either way the MPC stays up and
                // answers the episode's states with safe stops.
                self.refused = Some(spec.episode_id);
                if crate::runtime::services::refused_as_repeat(
                    "ac3-mpc",
                    &spec,
                    &mut self.reporter,
                    own_faults(ports),
                )? {
                    self.active = None;
                    return Ok(());
                }
                let built =
                    ControllerStep::new(spec.controller, &setup.controllers, &setup.mpc, timing)
                        .map_err(RuntimeError::from);
                let served = crate::runtime::services::served_or_refused("ac3-mpc", &spec, built);
                let part = if served.is_some() {
                    Part::Serves
                } else {
                    Part::Refused
                };
                self.reporter
                    .begin(spec.episode_id, own_faults(ports), part)?;
                let Some(controller) = served else {
                    self.active = None;
                    return Ok(());
                };
                self.refused = None;
                ports.actions.reset_sequence();
                self.agent = AgentLink::new();
                self.active = Some(Active {
                    spec,
                    controller,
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
                if self.refused == Some(episode_id) {
                    self.refused = None;
                }
                if self.reporter.episode_id() == episode_id {
                    self.reporter.finish(own_faults(ports))?;
                }
            }
            ControlEvent::Start { .. } => {}
        }
        Ok(())
    }

    /// The agent's input for `state`: its action, or a counted fallback (see the module docs).
    fn settle_agent(
        &mut self,
        ports: &MpcPorts,
        state: &PlantState,
        received: Instant,
        stop: &AtomicBool,
    ) -> Result<SettledAgent, RuntimeError> {
        let deadline = received
            + match self.opts.mode {
                LoopMode::Realtime => self.opts.settings.budgets.agent(),
                LoopMode::Lockstep => self.opts.settings.fallback.lockstep_timeout(),
            };
        Ok(match self.agent_input(ports, state, deadline, stop)? {
            AgentInput::Action(a) => SettledAgent {
                output: wire::agent_output(&a),
                action_hop: a.hop,
                state_hop: a.state_hop,
                ..SettledAgent::default()
            },
            AgentInput::Missed => SettledAgent {
                fallback: true,
                ..SettledAgent::default()
            },
            AgentInput::Absent => SettledAgent {
                fallback: true,
                absent: true,
                ..SettledAgent::default()
            },
        })
    }

    /// Step i: the agent's input, the controller's decision, the plan (first, so the agent has
    /// it before state i + 1 can exist) and the command; then the preparation of step i + 1,
    /// off the critical path, while the next state is on its way.
    fn step(
        &mut self,
        ports: &MpcPorts,
        state: &PlantState,
        stop: &AtomicBool,
    ) -> Result<(), RuntimeError> {
        let received = Instant::now();
        if state.flags & PlantState::FLAG_TERMINAL != 0
            && state.episode_id == self.reporter.episode_id()
        {
            // The episode is over: its final report, before the plant's summary.
            self.reporter.finish(own_faults(ports))?;
        }
        let Some(active) = self.active.as_ref() else {
            if self.refused == Some(state.episode_id)
                && state.flags & PlantState::FLAG_TERMINAL == 0
            {
                let mut command =
                    wire::command_message(state, &SAFE_STOP_PARTS, Command::FLAG_SAFE_STOP);
                ports.commands.send(&mut command)?;
            }
            return Ok(());
        };
        // States of another episode and terminal states are not answered. A state flagged
        // AWAITING_CONTROLLER (the plant holds the brake until a controller answers) is.
        if state.episode_id != active.spec.episode_id
            || state.flags & PlantState::FLAG_TERMINAL != 0
        {
            return Ok(());
        }
        let agent = if active.spec.controller.uses_agent() {
            self.settle_agent(ports, state, received, stop)?
        } else {
            SettledAgent::default()
        };
        let agent_faults = self.agent.carried.plus(self.agent.reported);
        let limit = self.opts.settings.fallback.consecutive_misses_to_safe_stop;
        let Some(active) = self.active.as_mut() else {
            return Ok(());
        };
        let decision = active.controller.decide(
            &wire::measured_state(state),
            &state.ref_speed_horizon_mps[..HORIZON_POINTS],
            agent.output,
        );
        let (parts, flags) = active.command_after_misses(&decision, &agent, limit);
        if let Some(mut plan) = plan_message(state, &agent, &active.controller, &decision, &parts) {
            ports.plans.send(&mut plan)?;
        }
        let mut command = wire::command_message(state, &parts, flags);
        command.agent_state_hop = agent.state_hop;
        command.action_hop = agent.action_hop;
        let upstream = own_faults(ports)
            .since(active.faults_baseline)
            .plus(agent_faults);
        (command.upstream_rejected, command.upstream_sequence_errors) = upstream.to_wire();
        ports.commands.send(&mut command)?;
        self.reporter.record_step(state.sim_time_s, flags);
        self.reporter
            .set_clamped_inputs(active.controller.clamped_inputs());
        if self.opts.settings.mpc_prepare_ahead {
            active.controller.prepare();
        }
        Ok(())
    }
}

/// The plan message of a decision (`None` for AC, which has no MPC): the inputs of the plan the
/// command came from, the predicted speeds of a fresh solve, and the MPC part of the command
/// actually sent (`parts`, a safe stop included).
fn plan_message(
    state: &PlantState,
    agent: &SettledAgent,
    controller: &ControllerStep,
    decision: &Decision,
    parts: &crate::control::CommandParts,
) -> Option<MpcPlan> {
    let mpc = decision.mpc?;
    let mut plan = MpcPlan {
        seq: state.seq,
        episode_id: state.episode_id,
        sim_time_s: state.sim_time_s,
        state_hop: state.hop,
        action_hop: agent.action_hop,
        solve_time_ns: mpc.solve_time_ns,
        iterations: mpc.qp_iterations,
        status: wire::plan_status(mpc.source).to_wire(),
        u_mpc: [parts.a_mpc, parts.steering_rate_radps],
        ..Default::default()
    };
    for (dst, src) in plan.u_horizon.iter_mut().zip(controller.plan_inputs()) {
        *dst = *src;
    }
    if let (PlanSource::Solved(_), Some(solution)) = (mpc.source, controller.solution()) {
        for (dst, src) in plan
            .speed_horizon_mps
            .iter_mut()
            .zip(solution.predicted_speed_mps())
        {
            *dst = *src;
        }
    }
    Some(plan)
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
