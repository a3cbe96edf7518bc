//! Training through the live loop (`ac3-agent --train`): the agent acts with PPO's sampler on
//! the states the plant publishes, records every transition into a pre-sized rollout buffer,
//! and a background thread runs the PPO update when the buffer is full.
//!
//! The step path ([`Learner::on_state`]) observes, normalises, samples and stores into buffers
//! sized at construction; it never allocates, never writes a file and never runs candle. The
//! reward is `control::command::reward`, the function the in-process training env scores with,
//! applied to the command the plant actually received (`Command[i]`) and the state it led to.
//! Rewards are scaled, truncated episodes bootstrapped, advantages computed, the PPO update
//! run and checkpoints and the training curve assembled by the learner core `ac3 train` uses
//! ([`rl::learner`](crate::rl::learner): a [`Sampler`] here, its `Learner` in the worker; same
//! `configs/ppo.toml` section as `ac3 train --controller`), with one instance
//! (`n_envs × n_steps` transitions per rollout).
//!
//! Two buffers alternate: when one is full it goes to the worker thread with the job, the
//! agent goes on filling the other. The worker updates the candle model, copies the weights
//! into a fresh plain [`PolicyNet`] and sends it back; the agent swaps it in at the next update
//! boundary (the start of an episode or the end of a rollout), so a rollout is collected by one
//! policy at a time, as in-process. The worker also owns every file: periodic checkpoints,
//! the final checkpoint, `episodes.csv` and `curve.csv`, all written atomically.
//!
//! **lockstep vs realtime.** In realtime the loop never waits for the worker: an update that
//! is not done at a boundary is picked up at a later one, and a rollout that fills up while
//! the previous update is still running is dropped (counted). In lockstep the agent waits at
//! the buffer boundary for the update it just handed over and swaps the weights at once, so
//! the swap point, and with it every later action, depends only on the seed: training runs are
//! bit-identical, at the price of pausing the (simulated-time) loop for the update. The pause
//! must stay below `fallback.lockstep_timeout_ms` (updates of the shipped networks take well
//! under a second).

use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, SyncSender, TryRecvError, TrySendError, sync_channel};
use std::thread::JoinHandle;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::control::ControllerKind;
use crate::control::agent_stage::AgentOutput;
use crate::control::command::{self, CommandParts};
use crate::control::observation::{Measurement, Observer};
use crate::control::settings::ControllerSettings;
use crate::episode::Setup;
use crate::episode::env::spaces;
use crate::rl::RlError;
use crate::rl::checkpoint::{Checkpoint, write_atomic};
use crate::rl::config::PpoFile;
use crate::rl::inference::PolicyNet;
use crate::rl::learner::{self, EpisodeRecord, Sampler};
use crate::rl::normalizer::{ObsNormalizer, RunningMeanStd};
use crate::rl::rollout::{RolloutBuffer, bootstrapped_reward};

use crate::runtime::error::RuntimeError;
use crate::runtime::settings::LoopMode;

/// The checkpoint written on shutdown (the name `ac3 train` and `ac3 eval` use).
pub const FINAL_CHECKPOINT: &str = "final.safetensors";
/// One row per finished training episode.
pub const EPISODES_FILE: &str = "episodes.csv";
/// Mean return of the last [`RECENT_EPISODES`](crate::rl::learner::RECENT_EPISODES) episodes
/// after every update.
pub const CURVE_FILE: &str = "curve.csv";
/// Header of [`EPISODES_FILE`]: `ac3 train`'s columns, then the episode id of the Reset.
pub const EPISODES_HEADER: &str = "steps,instance,episode_return,length,episode_id";

/// Jobs and reports in flight between the agent and its worker at most: one update, its
/// retired policy, one checkpoint and the episode records of the episodes ended meanwhile.
const QUEUE_CAPACITY: usize = 256;

/// The training options of `ac3-agent`.
#[derive(Debug, Clone, Default)]
pub struct TrainingOptions {
    /// Where checkpoints and logs go (default `runs/<instance>`).
    pub out_dir: Option<PathBuf>,
    /// Write `steps-<N>.safetensors` every this many trained steps (0: only on shutdown).
    pub checkpoint_every_steps: u64,
    /// Seed of the initial weights, the action noise and the minibatch shuffling.
    pub seed: u64,
    /// Total steps the linear learning-rate schedule decays over. `None`: the configured
    /// `learning_rate` throughout (the agent does not know how long it will be trained).
    pub lr_horizon_steps: Option<u64>,
}

/// The normalisers as of one step, for a checkpoint (copied into recycled storage, so taking
/// one does not allocate).
#[derive(Debug)]
struct Snapshot {
    obs_norm: ObsNormalizer,
    ret_norm: Option<RunningMeanStd>,
    steps_trained: u64,
}

/// Where a checkpoint goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum CheckpointKind {
    Periodic,
    Final,
}

/// Agent → worker.
enum Job {
    /// A full rollout (GAE done) collected up to `steps_trained`.
    Update {
        buffer: RolloutBuffer,
        steps_trained: u64,
    },
    /// An episode ended.
    Episode {
        record: EpisodeRecord,
        episode_id: u64,
    },
    /// Write a checkpoint with these normalisers and the model's current weights.
    Checkpoint {
        snapshot: Snapshot,
        kind: CheckpointKind,
    },
    /// A policy swapped out: dropped here, off the step path.
    Retire(PolicyNet),
}

/// Worker → agent. Moved by value through the pre-allocated channel: boxing the large
/// variant would make the agent free the box at the swap, on the step path.
#[allow(clippy::large_enum_variant)]
enum Report {
    Updated {
        net: PolicyNet,
        buffer: RolloutBuffer,
    },
    Saved(Snapshot),
    /// The update, a checkpoint or a log file failed; the worker takes no further jobs.
    Failed(RlError),
}

/// Why the training thread can no longer serve the agent (its own failures arrive as
/// [`RuntimeError::Training`] with their cause). Exit 1.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum TrainingThreadError {
    /// The thread panicked.
    #[error("the training thread panicked")]
    Panicked,
    /// A job was handed over after the queue was closed (the learner is shutting down).
    #[error("the training thread is stopped")]
    Closed,
    /// The thread ended without reporting why.
    #[error("the training thread stopped")]
    Stopped,
    /// The bounded job queue is full: updates take longer than the rollouts they learn from.
    #[error("the training thread is {jobs} jobs behind")]
    Behind { jobs: usize },
}

/// What the learner reports at the end of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LearnerStats {
    /// Transitions recorded (resumed ones included).
    pub steps_trained: u64,
    /// PPO updates whose weights were swapped in.
    pub updates: u64,
    /// Rollouts dropped because the previous update was still running (realtime only).
    pub dropped_rollouts: u64,
    /// Episodes ended.
    pub episodes: u64,
}

/// The training agent: sampler, normalisers, rollout buffers, and the worker thread.
pub struct Learner {
    kind: ControllerKind,
    settings: ControllerSettings,
    mode: LoopMode,
    checkpoint_every: u64,
    observer: Observer,
    /// The acting half of the learner core: policy, normalisers, reward arithmetic, GAE.
    sampler: Sampler,
    /// Action noise.
    rng: ChaCha8Rng,
    filling: RolloutBuffer,
    /// Slots of `filling` in use.
    filled: usize,
    spare: Option<RolloutBuffer>,
    ready: Option<PolicyNet>,
    snapshot: Option<Snapshot>,
    checkpoint_due: bool,
    raw_obs: Vec<f32>,
    norm_obs: Vec<f32>,
    term_obs: Vec<f32>,
    action: Vec<f32>,
    /// Step i − 1 awaiting its reward: its measurement and buffer slot.
    pending: Option<(Measurement, usize)>,
    episode_id: u64,
    episode_return: f64,
    episode_length: u32,
    stats: LearnerStats,
    jobs: Option<SyncSender<Job>>,
    reports: Receiver<Report>,
    worker: Option<JoinHandle<()>>,
    out_dir: PathBuf,
}

impl Learner {
    /// A learner for controller `kind` with the `[<kind>]` section of `ppo.toml` in the setup's
    /// config directory, fresh or continuing from `resume` (its layout and network are checked).
    pub fn new(
        setup: &Setup,
        kind: ControllerKind,
        mode: LoopMode,
        opts: &TrainingOptions,
        out_dir: &Path,
        resume: Option<(&Checkpoint, &Path)>,
    ) -> Result<Self, RuntimeError> {
        if !kind.uses_agent() {
            return Err(RuntimeError::Usage(format!("{kind} has no agent to train")));
        }
        let ppo_path = setup.dir.join("ppo.toml");
        let cfg = PpoFile::load(&ppo_path)?
            .section(&ppo_path, kind.name())?
            .clone();
        let (observation, action) = spaces(kind, &setup.controllers);
        let (od, ad) = (observation.dim(), action.dim());
        if let Some((c, path)) = resume
            && c.env != kind.name()
        {
            return Err(RuntimeError::Usage(format!(
                "{}: checkpoint is for `{}`, not `{kind}`",
                path.display(),
                c.env
            )));
        }
        let steps0 = resume.map_or(0, |(c, _)| c.steps_trained);
        let mut core =
            learner::Learner::new(kind.name(), &cfg, opts.seed, &observation, &action, resume)
                .map_err(|e| match e {
                    // A checkpoint that does not fit is the user's input.
                    RlError::Checkpoint(c) => RuntimeError::Usage(c.to_string()),
                    other => RuntimeError::Training(other),
                })?;
        if let Some(h) = opts.lr_horizon_steps {
            core.set_lr_horizon(steps0, h);
        }
        let sampler = core.sampler(1, resume.map(|(c, _)| c))?;
        // Independent streams: weights init (the core's), action noise, shuffling. A resumed
        // run draws from streams keyed by the steps already trained.
        let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
        rng.set_stream(2 * steps0 + 1);
        let mut shuffle_rng = ChaCha8Rng::seed_from_u64(opts.seed);
        shuffle_rng.set_stream(2 * steps0 + 2);
        std::fs::create_dir_all(out_dir).map_err(|e| RuntimeError::io(out_dir, "create", e))?;
        let buffer = core.rollout_buffer(1)?;
        let snapshot = Snapshot {
            obs_norm: sampler.obs_norm.clone(),
            ret_norm: sampler.ret_stats().cloned(),
            steps_trained: steps0,
        };
        let (jobs, job_rx) = sync_channel(QUEUE_CAPACITY);
        let (report_tx, reports) = sync_channel(QUEUE_CAPACITY);
        let worker = Worker {
            core,
            rng: shuffle_rng,
            out_dir: out_dir.to_path_buf(),
            episodes: Vec::new(),
            reports: report_tx,
        };
        let worker = std::thread::Builder::new()
            .name("ac3-agent-ppo".into())
            .spawn(move || worker.run(job_rx))
            .map_err(|source| RuntimeError::Thread {
                what: "training",
                source,
            })?;
        Ok(Self {
            kind,
            settings: setup.controllers.clone(),
            mode,
            checkpoint_every: opts.checkpoint_every_steps,
            observer: Observer::new(kind, &setup.controllers, setup.mpc.accel_gain),
            sampler,
            rng,
            spare: Some(buffer.clone()),
            filling: buffer,
            filled: 0,
            ready: None,
            snapshot: Some(snapshot),
            checkpoint_due: false,
            raw_obs: vec![0.0; od],
            norm_obs: vec![0.0; od],
            term_obs: vec![0.0; od],
            action: vec![0.0; ad],
            pending: None,
            episode_id: 0,
            episode_return: 0.0,
            episode_length: 0,
            stats: LearnerStats {
                steps_trained: steps0,
                ..Default::default()
            },
            jobs: Some(jobs),
            reports,
            worker: Some(worker),
            out_dir: out_dir.to_path_buf(),
        })
    }

    /// The controller being trained.
    pub fn kind(&self) -> ControllerKind {
        self.kind
    }

    /// Counters so far.
    pub fn stats(&self) -> LearnerStats {
        self.stats
    }

    /// Where the files go.
    pub fn out_dir(&self) -> &Path {
        &self.out_dir
    }

    /// A Reset of episode `episode_id`: an update boundary. An episode still open (its
    /// terminal state never arrived) is closed first.
    pub fn begin_episode(&mut self, episode_id: u64) -> Result<(), RuntimeError> {
        self.abandon_episode();
        self.observer.reset();
        self.episode_id = episode_id;
        self.episode_return = 0.0;
        self.episode_length = 0;
        self.poll_reports(false)?;
        self.swap_if_ready();
        Ok(())
    }

    /// The episode ended without a terminal state (a Stop, a Reset, a restart): the pending
    /// transition is closed as a time-limit truncation of its own state, r = γ·V(s), so GAE
    /// does not run into the next episode. The episode is not logged (it did not finish).
    pub fn abandon_episode(&mut self) {
        if let Some((_, slot)) = self.pending.take() {
            let v = self.filling.values[slot];
            self.filling.rewards[slot] = bootstrapped_reward(0.0, true, self.sampler.gamma(), v);
            self.filling.dones[slot] = true;
            if let Some(rn) = self.sampler.ret_norm.as_mut() {
                rn.returns[0] = 0.0;
            }
        }
        self.episode_length = 0;
        self.episode_return = 0.0;
    }

    /// State i of the current episode arrived: `m` its measurement, `applied` the command the
    /// plant applied at step i − 1 (`None` when it was not seen: an MPC-only step with no
    /// MPC command known, as the inference path records it), `predicted` û_mpc of
    /// `MpcPlan[i−1]`, `terminal` whether the episode ended with this state.
    ///
    /// Completes transition i − 1 (reward, done), hands a full rollout to the worker, and
    /// for a non-terminal state samples the action of step i. No allocation, no I/O.
    pub fn on_state(
        &mut self,
        m: &Measurement,
        applied: Option<CommandParts>,
        predicted: &[f64],
        terminal: bool,
    ) -> Result<Option<AgentOutput>, RuntimeError> {
        let mut completed = false;
        if let Some((previous, slot)) = self.pending.take() {
            let parts = applied.unwrap_or_default();
            self.observer.record(&previous, parts.a_mpc, parts.a_rl);
            let reward = command::reward(self.kind, &self.settings, m, &parts, &self.observer);
            let raw = reward as f32;
            self.episode_return += f64::from(raw);
            self.episode_length += 1;
            self.stats.steps_trained += 1;
            if let Some(rn) = self.sampler.ret_norm.as_mut() {
                rn.update(&[raw], &[terminal]);
            }
            // Every episode end is a truncation (the task has no terminal state), as in the
            // training env: bootstrap with the critic's value of the terminal observation.
            let terminal_value = if terminal {
                self.observer.observe(m, predicted, &mut self.raw_obs);
                self.sampler.value_of_raw(&self.raw_obs, &mut self.term_obs)
            } else {
                0.0
            };
            self.filling.rewards[slot] = self.sampler.stored_reward(raw, terminal, terminal_value);
            self.filling.dones[slot] = terminal;
            completed = true;
            if self.checkpoint_every > 0 && self.stats.steps_trained % self.checkpoint_every == 0 {
                self.checkpoint_due = true;
            }
        }
        if terminal {
            if completed {
                self.finish_episode()?;
                if self.filling.is_full() {
                    self.end_rollout(0.0)?;
                }
            }
            self.request_due_checkpoint()?;
            return Ok(None);
        }
        self.observer.observe(m, predicted, &mut self.raw_obs);
        self.sampler.obs_norm.update(&self.raw_obs);
        self.sampler
            .obs_norm
            .normalize(&self.raw_obs, &mut self.norm_obs);
        if self.filling.is_full() {
            let last_value = self.sampler.net.value(&self.norm_obs);
            self.end_rollout(last_value)?;
        }
        self.request_due_checkpoint()?;
        let slot = self.filled;
        self.filled += 1;
        let (obs, actions, logps, values, rewards, dones) = self.filling.next_slot();
        obs.copy_from_slice(&self.norm_obs);
        logps[0] = self
            .sampler
            .net
            .sample(&self.norm_obs, &mut self.rng, actions);
        values[0] = self.sampler.net.value(&self.norm_obs);
        rewards[0] = 0.0;
        dones[0] = false;
        self.action.copy_from_slice(actions);
        self.pending = Some((*m, slot));
        Ok(Some(AgentOutput::from_raw(
            self.kind,
            &self.settings,
            self.observer.last_action(),
            self.action[0],
        )))
    }

    /// Writes the final checkpoint and the logs (after any update still running), stops the
    /// worker and waits for it. The partly filled rollout is discarded.
    pub fn shutdown(mut self) -> Result<LearnerStats, RuntimeError> {
        self.abandon_episode();
        let result = self.final_checkpoint();
        // Closing the queue ends the worker after the jobs already queued.
        self.jobs = None;
        let joined = match self.worker.take() {
            Some(handle) => handle
                .join()
                .map_err(|_| RuntimeError::from(TrainingThreadError::Panicked)),
            None => Ok(()),
        };
        while let Ok(report) = self.reports.try_recv() {
            if let Report::Failed(e) = report {
                return Err(RuntimeError::Training(e));
            }
        }
        result.and(joined).map(|()| self.stats)
    }

    fn final_checkpoint(&mut self) -> Result<(), RuntimeError> {
        while self.snapshot.is_none() {
            self.poll_reports(true)?;
        }
        let snapshot = self.take_snapshot();
        self.send(Job::Checkpoint {
            snapshot,
            kind: CheckpointKind::Final,
        })
    }

    fn finish_episode(&mut self) -> Result<(), RuntimeError> {
        self.stats.episodes += 1;
        let record = EpisodeRecord {
            steps: self.stats.steps_trained,
            instance: 0,
            episode_return: self.episode_return,
            length: self.episode_length,
        };
        self.episode_return = 0.0;
        self.episode_length = 0;
        self.send(Job::Episode {
            record,
            episode_id: self.episode_id,
        })
    }

    /// The buffer is full: GAE with the critic's value of the next observation, then the
    /// buffer goes to the worker and the spare one is filled next.
    fn end_rollout(&mut self, last_value: f32) -> Result<(), RuntimeError> {
        self.sampler
            .finish_rollout(&mut self.filling, &[last_value]);
        self.poll_reports(false)?;
        self.swap_if_ready();
        let Some(spare) = self.spare.take() else {
            // realtime: the previous update is still running; this rollout is lost.
            self.stats.dropped_rollouts += 1;
            self.filling.clear();
            self.filled = 0;
            return Ok(());
        };
        let full = std::mem::replace(&mut self.filling, spare);
        self.filling.clear();
        self.filled = 0;
        self.send(Job::Update {
            buffer: full,
            steps_trained: self.stats.steps_trained,
        })?;
        if self.mode == LoopMode::Lockstep {
            // Deterministic swap point: wait for this update and use it from the next action.
            while self.ready.is_none() {
                self.poll_reports(true)?;
            }
            self.swap_if_ready();
        }
        Ok(())
    }

    fn swap_if_ready(&mut self) {
        if let Some(net) = self.ready.take() {
            let old = std::mem::replace(&mut self.sampler.net, net);
            self.stats.updates += 1;
            // Dropping the old policy frees memory: leave that to the worker. A full queue
            // (impossible with one update in flight) would only mean freeing it here.
            let _ = self.send(Job::Retire(old));
        }
    }

    fn request_due_checkpoint(&mut self) -> Result<(), RuntimeError> {
        if !self.checkpoint_due {
            return Ok(());
        }
        if self.snapshot.is_none() {
            // The previous checkpoint is still being written.
            if self.mode == LoopMode::Realtime {
                self.poll_reports(false)?;
            } else {
                while self.snapshot.is_none() {
                    self.poll_reports(true)?;
                }
            }
        }
        if self.snapshot.is_some() {
            self.checkpoint_due = false;
            let snapshot = self.take_snapshot();
            self.send(Job::Checkpoint {
                snapshot,
                kind: CheckpointKind::Periodic,
            })?;
        }
        Ok(())
    }

    /// Copies the normalisers into the recycled snapshot (no allocation).
    fn take_snapshot(&mut self) -> Snapshot {
        let mut s = self.snapshot.take().expect("caller checked");
        copy_stats(&mut s.obs_norm.stats, &self.sampler.obs_norm.stats);
        if let (Some(dst), Some(src)) = (s.ret_norm.as_mut(), self.sampler.ret_stats()) {
            copy_stats(dst, src);
        }
        s.steps_trained = self.stats.steps_trained;
        s
    }

    fn send(&mut self, job: Job) -> Result<(), RuntimeError> {
        let Some(jobs) = &self.jobs else {
            return Err(TrainingThreadError::Closed.into());
        };
        match jobs.try_send(job) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(_)) => Err(TrainingThreadError::Behind {
                jobs: QUEUE_CAPACITY,
            }
            .into()),
            Err(TrySendError::Disconnected(_)) => self.worker_gone(),
        }
    }

    /// Takes the worker's reports; `block`: wait for at least one.
    fn poll_reports(&mut self, block: bool) -> Result<(), RuntimeError> {
        let mut first = block;
        loop {
            let report = if first {
                first = false;
                match self.reports.recv() {
                    Ok(r) => r,
                    Err(_) => return self.worker_gone(),
                }
            } else {
                match self.reports.try_recv() {
                    Ok(r) => r,
                    Err(TryRecvError::Empty) => return Ok(()),
                    Err(TryRecvError::Disconnected) => return self.worker_gone(),
                }
            };
            match report {
                Report::Updated { net, buffer } => {
                    self.ready = Some(net);
                    self.spare = Some(buffer);
                }
                Report::Saved(snapshot) => self.snapshot = Some(snapshot),
                Report::Failed(e) => return Err(RuntimeError::Training(e)),
            }
        }
    }

    fn worker_gone(&mut self) -> Result<(), RuntimeError> {
        if let Some(handle) = self.worker.take() {
            let _ = handle.join();
        }
        // A failure report may have been the last thing it sent.
        while let Ok(report) = self.reports.try_recv() {
            if let Report::Failed(e) = report {
                return Err(RuntimeError::Training(e));
            }
        }
        Err(TrainingThreadError::Stopped.into())
    }
}

impl Drop for Learner {
    fn drop(&mut self) {
        self.jobs = None;
        if let Some(handle) = self.worker.take() {
            let _ = handle.join();
        }
    }
}

fn copy_stats(dst: &mut RunningMeanStd, src: &RunningMeanStd) {
    dst.mean.copy_from_slice(&src.mean);
    dst.var.copy_from_slice(&src.var);
    dst.count = src.count;
}

/// The background thread: the update half of the learner core (candle model, optimiser,
/// schedule, curve, checkpoints) and every file.
struct Worker {
    core: learner::Learner,
    /// Minibatch shuffling.
    rng: ChaCha8Rng,
    out_dir: PathBuf,
    episodes: Vec<(EpisodeRecord, u64)>,
    reports: SyncSender<Report>,
}

impl Worker {
    fn run(mut self, jobs: Receiver<Job>) {
        let mut failed = false;
        while let Ok(job) = jobs.recv() {
            if failed {
                continue;
            }
            if let Err(e) = self.handle(job) {
                failed = true;
                let _ = self.reports.send(Report::Failed(e));
            }
        }
        if !failed && let Err(e) = self.write_logs() {
            let _ = self.reports.send(Report::Failed(e));
        }
    }

    fn handle(&mut self, job: Job) -> Result<(), RlError> {
        match job {
            Job::Update {
                buffer,
                steps_trained,
            } => {
                let (stats, net) = self.core.update(&buffer, steps_trained, &mut self.rng)?;
                tracing::info!(
                    "ac3-agent: update at {steps_trained} steps: mean return {}  value_loss {:.4}  entropy {:.3}",
                    self.core
                        .mean_recent_return()
                        .map_or_else(|| "n/a".to_string(), |m| format!("{m:.3}")),
                    stats.value_loss,
                    stats.entropy
                );
                self.write_curve()?;
                let _ = self.reports.send(Report::Updated { net, buffer });
            }
            Job::Episode { record, episode_id } => {
                self.core.record_episode(record.episode_return);
                self.episodes.push((record, episode_id));
                self.write_episodes()?;
            }
            Job::Checkpoint { snapshot, kind } => {
                let file = match kind {
                    CheckpointKind::Final => FINAL_CHECKPOINT.to_string(),
                    CheckpointKind::Periodic => {
                        format!("steps-{}.safetensors", snapshot.steps_trained)
                    }
                };
                self.core
                    .checkpoint(
                        snapshot.steps_trained,
                        &snapshot.obs_norm,
                        snapshot.ret_norm.as_ref(),
                    )?
                    .save(&self.out_dir.join(file))?;
                let _ = self.reports.send(Report::Saved(snapshot));
            }
            Job::Retire(net) => drop(net),
        }
        Ok(())
    }

    fn episodes_csv(&self) -> String {
        let mut s = format!("{EPISODES_HEADER}\n");
        for (e, id) in &self.episodes {
            e.write_csv_fields(&mut s);
            s.push_str(&format!(",{id}\n"));
        }
        s
    }

    fn write_curve(&self) -> Result<(), RlError> {
        write_atomic(
            &self.out_dir.join(CURVE_FILE),
            self.core.curve().csv().as_bytes(),
        )
        .map_err(RlError::from)
    }

    fn write_episodes(&self) -> Result<(), RlError> {
        write_atomic(
            &self.out_dir.join(EPISODES_FILE),
            self.episodes_csv().as_bytes(),
        )
        .map_err(RlError::from)
    }

    fn write_logs(&self) -> Result<(), RlError> {
        self.write_episodes()?;
        self.write_curve()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::closed_loop::ControlStep;
    use crate::episode::setup::Episode;
    use crate::reference::SpeedProfile;
    use crate::rl::vec_env::episode_seed;

    fn setup() -> Setup {
        Setup::load(&PathBuf::from(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/configs"
        )))
        .unwrap()
    }

    /// Drives a learner with the in-process control step, as the services do: state i →
    /// action, MPC + plant step, the applied command goes with state i + 1. Returns the
    /// in-process rewards' sum per episode.
    fn drive(setup: &Setup, learner: &mut Learner, episodes: u64, course_m: f64) -> Vec<f64> {
        let kind = learner.kind();
        let t = &setup.controllers.training;
        let mut control = ControlStep::new(kind, &setup.controllers, &setup.mpc).unwrap();
        let mut totals = Vec::new();
        for k in 0..episodes {
            let seed = episode_seed(11, 0, k);
            let terrain = setup
                .terrains
                .profile(setup.controllers.training_terrain_for(kind, seed))
                .unwrap();
            let mut episode = Episode::new(
                setup.plant(terrain, seed).unwrap(),
                SpeedProfile::random_smooth(seed, &t.profile),
                course_m,
                t.max_duration_s,
                setup.control_period_s(),
            );
            control.reset();
            learner.begin_episode(k + 1).unwrap();
            // The reward as the in-process env scores it, with its own observer.
            let mut shadow = Observer::new(kind, &setup.controllers, setup.mpc.accel_gain);
            let (mut applied, mut total) = (None, 0.0);
            loop {
                let m = episode.measurement();
                let ended = episode.end().is_some();
                let out = learner
                    .on_state(&m, applied, control.predicted_a_mpc(), ended)
                    .unwrap();
                let Some(out) = out else {
                    assert!(ended);
                    break;
                };
                let outcome = control.step(&mut episode, &m, out, Some(&mut shadow));
                total += outcome.reward;
                applied = Some(outcome.parts);
            }
            totals.push(total);
        }
        totals
    }

    fn learner(setup: &Setup, out: &Path) -> Learner {
        let opts = TrainingOptions {
            seed: 4,
            checkpoint_every_steps: 500,
            ..Default::default()
        };
        Learner::new(
            setup,
            ControllerKind::Ac3Mpc,
            LoopMode::Lockstep,
            &opts,
            out,
            None,
        )
        .unwrap()
    }

    #[test]
    fn learner_scores_like_the_training_env_updates_and_saves_deterministically() {
        let setup = setup();
        let dirs = [tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap()];
        // One rollout of the shipped [ac3mpc] section: n_envs × n_steps transitions.
        let ppo_path = setup.dir.join("ppo.toml");
        let file = PpoFile::load(&ppo_path).unwrap();
        let cfg = file.section(&ppo_path, "ac3mpc").unwrap();
        let rollout = (cfg.n_envs * cfg.n_steps) as u64;
        let mut logs = Vec::new();
        for dir in &dirs {
            let mut l = learner(&setup, dir.path());
            let totals = drive(&setup, &mut l, 12, 60.0);
            let stats = l.shutdown().unwrap();
            assert!(stats.steps_trained > rollout.max(1000), "{stats:?}");
            assert_eq!(stats.updates, stats.steps_trained / rollout);
            assert_eq!(stats.episodes, 12);
            let text = std::fs::read_to_string(dir.path().join(EPISODES_FILE)).unwrap();
            let rows: Vec<&str> = text.lines().skip(1).collect();
            assert_eq!(rows.len(), 12);
            for (row, total) in rows.iter().zip(&totals) {
                let logged: f64 = row.split(',').nth(2).unwrap().parse().unwrap();
                // The same reward function; the learner sums the f32 rewards PPO stores.
                assert!(
                    (logged - total).abs() < 1e-4 * total.abs().max(1.0),
                    "{logged} {total}"
                );
            }
            let last_steps: u64 = rows[11].split(',').next().unwrap().parse().unwrap();
            assert_eq!(last_steps, stats.steps_trained);
            let ckpt = Checkpoint::load(&dir.path().join(FINAL_CHECKPOINT)).unwrap();
            assert_eq!(ckpt.steps_trained, stats.steps_trained);
            let periodic = Checkpoint::load(&dir.path().join("steps-1000.safetensors")).unwrap();
            assert_eq!(periodic.steps_trained, 1000);
            let curve = std::fs::read_to_string(dir.path().join(CURVE_FILE)).unwrap();
            assert_eq!(curve.lines().count() as u64, 1 + stats.updates);
            logs.push((text, ckpt.params));
        }
        assert_eq!(
            logs[0], logs[1],
            "lockstep training is bit-identical for a seed"
        );
    }

    #[test]
    fn the_episode_log_has_the_in_process_columns_then_the_episode_id() {
        assert_eq!(
            EPISODES_HEADER,
            format!("{},episode_id", learner::EPISODE_COLUMNS)
        );
    }

    #[test]
    fn an_episode_cut_short_is_closed_and_not_logged() {
        let setup = setup();
        let dir = tempfile::tempdir().unwrap();
        let mut l = learner(&setup, dir.path());
        let m = Measurement {
            speed_mps: 1.0,
            ref_speed_mps: 2.0,
            accel_mps2: 0.0,
        };
        l.begin_episode(1).unwrap();
        let predicted = [0.0; 20];
        assert!(l.on_state(&m, None, &predicted, false).unwrap().is_some());
        assert!(l.on_state(&m, None, &predicted, false).unwrap().is_some());
        // A Stop before the terminal state: the open transition is closed as a truncation.
        l.abandon_episode();
        assert_eq!(l.filled, 2);
        assert_eq!(l.filling.dones[..2], [false, true]);
        let v = l.filling.values[1];
        assert_eq!(l.filling.rewards[1], l.sampler.gamma() * v);
        l.begin_episode(2).unwrap();
        let stats = l.shutdown().unwrap();
        assert_eq!(stats.episodes, 0);
        assert_eq!(stats.steps_trained, 1);
        let text = std::fs::read_to_string(dir.path().join(EPISODES_FILE)).unwrap();
        assert_eq!(text.trim(), EPISODES_HEADER);
        assert_eq!(
            Checkpoint::load(&dir.path().join(FINAL_CHECKPOINT))
                .unwrap()
                .steps_trained,
            1
        );
    }
}
