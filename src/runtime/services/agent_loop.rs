//! `ac3-agent`: the PPO policy in the loop. For each `PlantState[i]` it first records step
//! i − 1 with what was applied (`Command[i−1]`: a_mpc and a_rl), reads the predicted MPC
//! commands of `MpcPlan[i−1]`, then acts and publishes `AgentAction[i]`, the same calls in the
//! same order as the in-process loop.
//!
//! With `--train` the policy learns from the live loop instead ([`crate::runtime::training`]):
//! PPO's sampler acts, every transition is recorded, updates run on a background thread and
//! the new weights are swapped in at update boundaries.

use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::control::observation::Measurement;
use crate::control::{AgentStage, Observer};
use crate::episode::Setup;
use crate::ipc::messages::INPUT_ACCEL;
use crate::ipc::messages::report_source;
use crate::ipc::{
    AgentAction, AgentReport, Command, EpisodeControl, InputFaults, MPC_HORIZON, MpcPlan,
    PlantState, Publisher, Subscriber,
};
use crate::rl::checkpoint::Checkpoint;

use crate::runtime::error::{PolicyError, RuntimeError};
use crate::runtime::services::report::{Part, Reporter};
use crate::runtime::services::{
    ControlEvent, EpisodeSpec, STOP_POLL, ServiceOptions, drain_control, wait_or_stop,
};
use crate::runtime::settings::LoopMode;
use crate::runtime::supervision::signal::{stop_flag, stop_requested};
use crate::runtime::supervision::systemd;
use crate::runtime::training::{Learner, TrainingOptions};
use crate::runtime::wire;

/// Options of the agent besides the common ones.
#[derive(Debug, Clone, Default)]
pub struct AgentOptions {
    /// The policy checkpoint (required for the learnt controllers).
    pub checkpoint: Option<PathBuf>,
    /// Training mode: learn from the live loop (`checkpoint`, if given, is continued).
    pub train: bool,
    /// Options of training mode.
    pub training: TrainingOptions,
}

/// Runs the agent service until SIGINT/SIGTERM. In training mode the final checkpoint and
/// the logs are written on the way out, also when the loop ends with an error.
pub fn run_agent(opts: &ServiceOptions, agent: &AgentOptions) -> Result<(), RuntimeError> {
    let stop = stop_flag()?;
    let setup = opts.load_setup()?;
    let checkpoint = match &agent.checkpoint {
        Some(path) => Some(load_checkpoint(path)?),
        None => None,
    };
    crate::runtime::supervision::realtime_os::apply_for_service(
        "ac3-agent",
        &opts.settings.realtime_os.agent,
    );
    let training = agent.train.then(|| TrainingSetup {
        mode: opts.mode,
        options: agent.training.clone(),
        out_dir: agent
            .training
            .out_dir
            .clone()
            .unwrap_or_else(|| PathBuf::from("runs").join(opts.instance.as_str())),
    });
    let node = opts.open_node("ac3-agent")?;
    let ports = AgentPorts {
        states: node.subscriber(opts.wait)?,
        plans: node.subscriber(opts.wait)?,
        commands: node.subscriber(opts.wait)?,
        control: node.subscriber(opts.wait)?,
        actions: node.publisher(opts.wait.mode)?,
    };
    let mut agent_loop = AgentLoop {
        active: None,
        predicted: [0.0; MPC_HORIZON],
        training,
        learner: None,
        reporter: Reporter::new(node.publisher::<AgentReport>(opts.wait.mode)?),
    };
    agent_loop.reporter.announce()?;
    systemd::watchdog();
    systemd::service_ready(
        "ac3-agent",
        &format!("waiting for plant states on ac3/{}", opts.instance),
    )?;
    let served = serve(
        &mut agent_loop,
        &ports,
        &setup,
        checkpoint.as_ref(),
        agent,
        opts.reset_wait(),
        stop,
    );
    systemd::notify_or_warn("ac3-agent", "STOPPING", systemd::notify_stopping());
    let saved = match agent_loop.learner.take() {
        Some(learner) => {
            let out_dir = learner.out_dir().to_path_buf();
            learner.shutdown().map(|s| {
                tracing::info!(
                    "ac3-agent: trained {} steps ({} episodes, {} updates, {} rollouts dropped); checkpoint {}",
                    s.steps_trained,
                    s.episodes,
                    s.updates,
                    s.dropped_rollouts,
                    out_dir.join(crate::runtime::training::FINAL_CHECKPOINT).display()
                );
            })
        }
        None => Ok(()),
    };
    served.and(saved)
}

/// The service loop: one plant state at a time, after the episode-control messages.
fn serve(
    agent_loop: &mut AgentLoop,
    ports: &AgentPorts,
    setup: &Setup,
    checkpoint: Option<&Checkpoint>,
    agent: &AgentOptions,
    reset_wait: std::time::Duration,
    stop: &std::sync::atomic::AtomicBool,
) -> Result<(), RuntimeError> {
    while !stop_requested(stop) {
        let state = wait_or_stop(&ports.states, Instant::now() + STOP_POLL, stop)?;
        // An episode's last state is taken before the control messages that may follow it
        // (the launcher's Stop, the next Reset), so training sees every episode end.
        let state = match state {
            Some(s) if s.flags & (PlantState::FLAG_TERMINAL | PlantState::FLAG_SAFE_STOP) != 0 => {
                agent_loop.step(ports, &s)?;
                if s.flags & PlantState::FLAG_TERMINAL != 0
                    && s.episode_id == agent_loop.reporter.episode_id()
                {
                    // The episode is over: its final report, before the plant's summary.
                    agent_loop.reporter.finish(ports.input_faults())?;
                }
                None
            }
            other => other,
        };
        agent_loop.handle_control(ports, setup, checkpoint, agent)?;
        match state {
            Some(state) => {
                // An episode's first state that came before its Reset (across a bridge) is
                // held until that Reset, then answered.
                crate::runtime::services::await_reset(
                    &ports.control,
                    &state,
                    agent_loop.reporter.episode_id(),
                    reset_wait,
                    stop,
                    |event| agent_loop.on_control(ports, setup, checkpoint, agent, event),
                )?;
                agent_loop.step(ports, &state)?;
            }
            None => agent_loop.reporter.update_connections_while_idle()?,
        }
        agent_loop
            .reporter
            .publish_if_changed(ports.input_faults())?;
    }
    Ok(())
}

/// Checks that `path` is a checkpoint whose policy fits controller `kind` (what the agent
/// checks at Reset), so a launcher can refuse a wrong file before starting anything.
pub fn check_checkpoint(
    setup: &Setup,
    kind: crate::control::ControllerKind,
    path: &Path,
) -> Result<(), RuntimeError> {
    let checkpoint = load_checkpoint(path)?;
    agent_stage_from_checkpoint(setup, kind, &checkpoint, path).map(|_| ())
}

/// The policy checkpoint of controller `kind`: `given`, else the shipped
/// `checkpoints/<controller>/final.safetensors`; checked against the controller (exit 2 on a
/// missing or mismatching file). `None` for a controller without an agent.
pub fn resolve_checkpoint(
    setup: &Setup,
    kind: crate::control::ControllerKind,
    given: Option<&Path>,
) -> Result<Option<PathBuf>, RuntimeError> {
    if !kind.uses_agent() {
        return Ok(None);
    }
    let path = given.map(Path::to_path_buf).unwrap_or_else(|| {
        crate::config::checkpoints_dir(None)
            .join(kind.name())
            .join("final.safetensors")
    });
    if !path.is_file() {
        return Err(RuntimeError::Usage(format!(
            "{}: checkpoint not found; controller {kind} needs a trained policy \
             (give one with --checkpoint FILE, or run `--controller mpc`)",
            path.display()
        )));
    }
    check_checkpoint(setup, kind, &path)?;
    Ok(Some(path))
}

/// Loads a checkpoint file (exit 2 on a bad one).
fn load_checkpoint(path: &Path) -> Result<Checkpoint, RuntimeError> {
    Checkpoint::load(path).map_err(RuntimeError::Checkpoint)
}

/// The agent stage of a controller from a checkpoint, after checking the checkpoint's
/// observation layout against the controller's observer.
pub fn agent_stage_from_checkpoint(
    setup: &Setup,
    spec_kind: crate::control::ControllerKind,
    checkpoint: &Checkpoint,
    path: &Path,
) -> Result<AgentStage, RuntimeError> {
    let observer = Observer::new(spec_kind, &setup.controllers, setup.mpc.accel_gain);
    let expected = observer.names();
    if checkpoint.observation.names != expected {
        return Err(RuntimeError::Usage(format!(
            "{}: observation layout mismatch: checkpoint has {} {:?}, {spec_kind} expects {} {:?}",
            path.display(),
            checkpoint.observation.names.len(),
            checkpoint.observation.names,
            expected.len(),
            expected
        )));
    }
    let policy_error = |e: PolicyError| RuntimeError::Policy {
        path: path.to_path_buf(),
        source: Box::new(e),
    };
    let policy = checkpoint.policy().map_err(|e| policy_error(e.into()))?;
    AgentStage::new(spec_kind, &setup.controllers, setup.mpc.accel_gain, policy)
        .map_err(|e| policy_error(e.into()))
}

struct AgentPorts {
    states: Subscriber<PlantState>,
    plans: Subscriber<MpcPlan>,
    commands: Subscriber<Command>,
    control: Subscriber<EpisodeControl>,
    actions: Publisher<AgentAction>,
}

struct Active {
    spec: EpisodeSpec,
    /// The frozen policy (inference), or `None` when the learner acts.
    stage: Option<AgentStage>,
    /// Step i − 1 awaiting its record: (seq, measurement).
    pending: Option<(u64, Measurement)>,
    /// The subscribers' counts at the Reset (the action reports this episode's faults).
    faults_baseline: InputFaults,
}

impl AgentPorts {
    /// Validation rejections and sequence errors of every input, over the process's lifetime.
    fn input_faults(&self) -> InputFaults {
        InputFaults::of(&self.states)
            .plus(InputFaults::of(&self.plans))
            .plus(InputFaults::of(&self.commands))
            .plus(InputFaults::of_control(&self.control))
    }
}

struct AgentLoop {
    active: Option<Active>,
    predicted: [f64; MPC_HORIZON],
    /// Training mode: how to build the learner (at the first Reset, which names the
    /// controller).
    training: Option<TrainingSetup>,
    learner: Option<Learner>,
    /// This process's figures of the last Reset's episode (served, refused or not its own).
    reporter: Reporter<{ report_source::AGENT }>,
}

/// What training mode needs to build its learner.
struct TrainingSetup {
    mode: LoopMode,
    options: TrainingOptions,
    out_dir: PathBuf,
}

impl AgentLoop {
    fn handle_control(
        &mut self,
        ports: &AgentPorts,
        setup: &Setup,
        checkpoint: Option<&Checkpoint>,
        agent: &AgentOptions,
    ) -> Result<(), RuntimeError> {
        drain_control(&ports.control, |event| {
            self.on_control(ports, setup, checkpoint, agent, event)
        })
    }

    fn on_control(
        &mut self,
        ports: &AgentPorts,
        setup: &Setup,
        checkpoint: Option<&Checkpoint>,
        agent: &AgentOptions,
        event: ControlEvent,
    ) -> Result<(), RuntimeError> {
        match event {
            ControlEvent::Reset(spec) => {
                // A Reset that repeats an episode id is refused (logged), one this
                // agent cannot serve refused and reported (the run summary's
                // AGENT_REFUSED); the agent stays up for the next one.
                let episode_id = spec.episode_id;
                if crate::runtime::services::refused_as_repeat(
                    "ac3-agent",
                    &spec,
                    &mut self.reporter,
                    ports.input_faults(),
                )? {
                    if let Some(learner) = self.learner.as_mut() {
                        learner.abandon_episode();
                    }
                    self.active = None;
                    return Ok(());
                }
                let uses_agent = spec.controller.uses_agent();
                let part = match self.prepare_reset(ports, setup, checkpoint, agent, spec) {
                    false => Part::Refused,
                    true if uses_agent => Part::Serves,
                    true => Part::Idle,
                };
                self.reporter
                    .begin(episode_id, ports.input_faults(), part)?;
            }
            ControlEvent::Stop { episode_id } => {
                if self
                    .active
                    .as_ref()
                    .is_some_and(|a| a.spec.episode_id == episode_id)
                {
                    if let Some(learner) = self.learner.as_mut() {
                        learner.abandon_episode();
                    }
                    self.active = None;
                }
                if self.reporter.episode_id() == episode_id {
                    self.reporter.finish(ports.input_faults())?;
                }
            }
            ControlEvent::Start { .. } => {}
        }
        Ok(())
    }

    /// Prepares the episode of a Reset: false when the agent refuses it. An episode whose
    /// controller has no agent is not refused: the agent only reports its input faults.
    fn prepare_reset(
        &mut self,
        ports: &AgentPorts,
        setup: &Setup,
        checkpoint: Option<&Checkpoint>,
        agent: &AgentOptions,
        spec: EpisodeSpec,
    ) -> bool {
        if !spec.controller.uses_agent() {
            if let Some(learner) = self.learner.as_mut() {
                learner.abandon_episode();
            }
            self.active = None;
            return true;
        }
        if self.training.is_some() {
            let begun = self.begin_training(setup, &spec, checkpoint, agent);
            if crate::runtime::services::served_or_refused("ac3-agent", &spec, begun).is_none() {
                self.active = None;
                return false;
            }
            self.predicted = [0.0; MPC_HORIZON];
            self.active = Some(Active {
                spec,
                stage: None,
                pending: None,
                faults_baseline: ports.input_faults(),
            });
            return true;
        }
        let stage = match (checkpoint, agent.checkpoint.as_ref()) {
            (Some(checkpoint), Some(path)) => {
                agent_stage_from_checkpoint(setup, spec.controller, checkpoint, path)
            }
            _ => Err(RuntimeError::Usage(format!(
                "controller {} needs a policy: start ac3-agent with --checkpoint FILE",
                spec.controller
            ))),
        };
        let Some(mut stage) =
            crate::runtime::services::served_or_refused("ac3-agent", &spec, stage)
        else {
            self.active = None;
            return false;
        };
        stage.reset();
        // û_mpc is zero before the first plan, as in the in-process loop.
        self.predicted = [0.0; MPC_HORIZON];
        self.active = Some(Active {
            spec,
            stage: Some(stage),
            pending: None,
            faults_baseline: ports.input_faults(),
        });
        true
    }

    /// Training mode at a Reset: the learner of the episode's controller (built at the first
    /// one, from `--checkpoint` when given), at an update boundary.
    fn begin_training(
        &mut self,
        setup: &Setup,
        spec: &EpisodeSpec,
        checkpoint: Option<&Checkpoint>,
        agent: &AgentOptions,
    ) -> Result<(), RuntimeError> {
        let training = self.training.as_ref().expect("training mode");
        match &mut self.learner {
            Some(learner) if learner.kind() != spec.controller => {
                Err(RuntimeError::Usage(format!(
                    "this agent trains {}; episode {} asks for {}",
                    learner.kind(),
                    spec.episode_id,
                    spec.controller
                )))
            }
            Some(learner) => learner.begin_episode(spec.episode_id),
            None => {
                let resume = checkpoint.zip(agent.checkpoint.as_deref());
                let mut learner = Learner::new(
                    setup,
                    spec.controller,
                    training.mode,
                    &training.options,
                    &training.out_dir,
                    resume,
                )?;
                learner.begin_episode(spec.episode_id)?;
                self.learner = Some(learner);
                Ok(())
            }
        }
    }

    fn step(&mut self, ports: &AgentPorts, state: &PlantState) -> Result<(), RuntimeError> {
        let received_ns = state.hop.receive_ns;
        let ended = state.flags & (PlantState::FLAG_TERMINAL | PlantState::FLAG_SAFE_STOP) != 0;
        let Some(active) = self.active.as_mut() else {
            // A refused episode's states are answered with fallback actions, so that the MPC
            // runs MPC-only steps at once instead of waiting out its timeout for an action
            // that never comes.
            if self.reporter.refused_episode() == Some(state.episode_id) && !ended {
                let mut fallback = AgentAction {
                    seq: state.seq,
                    episode_id: state.episode_id,
                    sim_time_s: state.sim_time_s,
                    flags: AgentAction::FLAG_FALLBACK,
                    state_hop: state.hop,
                    ..Default::default()
                };
                ports.actions.send(&mut fallback)?;
            }
            return Ok(());
        };
        // A frozen policy has nothing to do with the last state; the learner scores it.
        if state.episode_id != active.spec.episode_id || (ended && active.stage.is_some()) {
            return Ok(());
        }
        // Step i − 1: the plan and the command were published before the plant could step,
        // so they are already here when state i is.
        if let Some(plan) = ports.plans.try_receive_latest()?
            && plan.episode_id == active.spec.episode_id
            && plan.seq + 1 == state.seq
        {
            for (dst, u) in self.predicted.iter_mut().zip(plan.u_horizon.iter()) {
                *dst = u[INPUT_ACCEL];
            }
        }
        let command = ports.commands.try_receive_latest()?;
        let m = wire::measurement(state);
        let out = match active.stage.as_mut() {
            Some(stage) => {
                if let Some((seq, previous)) = active.pending.take() {
                    match command {
                        Some(c) if c.episode_id == active.spec.episode_id && c.seq == seq => {
                            stage.record(&previous, c.a_mpc_cmd, c.a_rl_cmd);
                        }
                        // Realtime: the command of the previous step was not seen; record it
                        // as an MPC-only step with no MPC command known.
                        _ => stage.record(&previous, 0.0, 0.0),
                    }
                }
                stage.act(&m, &self.predicted)
            }
            None => {
                let learner = self
                    .learner
                    .as_mut()
                    .expect("a training episode has a learner");
                let applied = match (active.pending.take(), command) {
                    (Some((seq, _)), Some(c))
                        if c.episode_id == active.spec.episode_id && c.seq == seq =>
                    {
                        Some(wire::command_parts(&c))
                    }
                    _ => None,
                };
                match learner.on_state(&m, applied, &self.predicted, ended)? {
                    Some(out) => out,
                    None => return Ok(()),
                }
            }
        };
        let mut action = AgentAction {
            seq: state.seq,
            episode_id: state.episode_id,
            sim_time_s: state.sim_time_s,
            a_rl_cmd: out.action,
            lambda_cmd_per_s: out.lambda_per_s,
            compute_time_ns: crate::ipc::elapsed_ns(received_ns, crate::ipc::monotonic_ns()),
            flags: AgentAction::FLAG_VALID,
            state_hop: state.hop,
            ..Default::default()
        };
        (action.rejected_messages, action.sequence_errors) =
            ports.input_faults().since(active.faults_baseline).to_wire();
        ports.actions.send(&mut action)?;
        active.pending = Some((state.seq, m));
        self.reporter.record_step(state.sim_time_s, 0);
        Ok(())
    }
}
