//! The in-process training loop (`ac3 train`): a [`Learner`] and its [`Sampler`] driven by a
//! [`VecEnv`], progress output, the episode log and the final deterministic evaluation.
//!
//! One rollout: for `n_steps`, normalise the observations of all instances (statistics updated
//! first, as SB3's `VecNormalize`), sample actions with the plain-`f32` policy network and
//! `ChaCha8Rng` Gaussian noise, step the [`VecEnv`], scale rewards, bootstrap truncated episodes
//! with the critic's value of their terminal observation, store. Then GAE, `n_epochs` of PPO
//! minibatch updates in candle, and the new weights are copied back into the plain networks.
//! Everything runs on one thread in a fixed order, so a seed determines the weights bit for bit.

use std::io::IsTerminal;
use std::path::Path;
use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::checkpoint::Checkpoint;
use super::config::TrainConfig;
use super::env::Env;
use super::inference::Policy;
pub use super::learner::{EPISODE_COLUMNS, EpisodeRecord, RECENT_EPISODES};
use super::learner::{Learner, Sampler};
use super::policy::ActorCritic;
use super::ppo::UpdateStats;
use super::rollout::RolloutBuffer;
use super::vec_env::{VecEnv, episode_seed};
use super::{Result, RlError};

/// Salt that separates evaluation episode seeds from training ones.
const EVAL_SEED_SALT: u64 = 0x5EED_0E7A_1000_0000;

/// What progress reporters are told after every rollout + update.
#[derive(Debug, Clone, Copy)]
pub struct ProgressReport {
    /// Steps trained so far (this run plus any resumed ones).
    pub steps: u64,
    /// Steps this run will reach.
    pub target_steps: u64,
    /// Env steps per second of this run, updates included.
    pub steps_per_s: f64,
    /// Mean return of the last [`RECENT_EPISODES`] episodes.
    pub mean_return: Option<f64>,
    /// Losses of the last update phase.
    pub update: UpdateStats,
}

/// Receives progress; see [`ConsoleProgress`].
pub trait Progress {
    /// Called after every rollout and update.
    fn report(&mut self, report: &ProgressReport);
    /// Called once at the end.
    fn finish(&mut self) {}
    /// Polled after every rollout: `true` stops [`Trainer::train`] early (e.g. on Ctrl-C), so
    /// the caller can still save what was trained.
    fn should_stop(&self) -> bool {
        false
    }
}

/// Discards progress.
#[derive(Debug, Default)]
pub struct NoProgress;

impl Progress for NoProgress {
    fn report(&mut self, _: &ProgressReport) {}
}

/// An indicatif bar on a terminal (stderr), plain lines otherwise (about every `line_every`
/// steps), so logs of non-interactive runs stay readable.
pub struct ConsoleProgress {
    bar: Option<indicatif::ProgressBar>,
    line_every: u64,
    next_line: u64,
    stop: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
}

impl ConsoleProgress {
    /// A reporter for a run of `target_steps` that starts at `start_steps`.
    pub fn new(start_steps: u64, target_steps: u64) -> Self {
        let bar = std::io::stderr().is_terminal().then(|| {
            let bar = indicatif::ProgressBar::new(target_steps);
            bar.set_position(start_steps);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "{bar:30} {pos}/{len} steps  {msg}  [{elapsed_precise}<{eta_precise}]",
                )
                .expect("static template"),
            );
            bar
        });
        let line_every = (target_steps.saturating_sub(start_steps) / 20).max(1);
        Self {
            bar,
            line_every,
            next_line: start_steps + line_every,
            stop: None,
        }
    }

    /// Stops training when `flag` becomes true (set by a signal handler).
    pub fn with_stop_flag(mut self, flag: std::sync::Arc<std::sync::atomic::AtomicBool>) -> Self {
        self.stop = Some(flag);
        self
    }
}

impl Progress for ConsoleProgress {
    fn report(&mut self, r: &ProgressReport) {
        let ret = r
            .mean_return
            .map_or_else(|| "n/a".to_string(), |m| format!("{m:.1}"));
        match &self.bar {
            Some(bar) => {
                bar.set_position(r.steps.min(r.target_steps));
                bar.set_message(format!("{:.0} steps/s  mean return {ret}", r.steps_per_s));
            }
            None => {
                if r.steps >= self.next_line || r.steps >= r.target_steps {
                    eprintln!(
                        "steps {}/{}  steps/s {:.0}  mean_return {ret}  value_loss {:.4}  entropy {:.3}",
                        r.steps,
                        r.target_steps,
                        r.steps_per_s,
                        r.update.value_loss,
                        r.update.entropy
                    );
                    while self.next_line <= r.steps {
                        self.next_line += self.line_every;
                    }
                }
            }
        }
    }

    fn finish(&mut self) {
        if let Some(bar) = self.bar.take() {
            bar.finish();
        }
    }

    fn should_stop(&self) -> bool {
        self.stop
            .as_ref()
            .is_some_and(|f| f.load(std::sync::atomic::Ordering::Relaxed))
    }
}

/// Summary of one [`Trainer::train`] call.
#[derive(Debug, Clone, Copy)]
pub struct TrainSummary {
    /// Steps trained in this call.
    pub steps_this_run: u64,
    /// Total steps trained (resumed ones included).
    pub steps_trained: u64,
    /// Wall-clock seconds of this call.
    pub seconds: f64,
    /// Env steps per second, updates included.
    pub steps_per_s: f64,
}

/// The PPO trainer for one environment type: a [`Learner`] and its [`Sampler`] on one thread
/// around a [`VecEnv`].
pub struct Trainer<E: Env> {
    n_steps: usize,
    venv: VecEnv<E>,
    learner: Learner,
    sampler: Sampler,
    buf: RolloutBuffer,
    /// Sampling and minibatch shuffling, one stream.
    rng: ChaCha8Rng,
    steps_trained: u64,
    episodes: Vec<EpisodeRecord>,
    /// Set by [`Trainer::set_lr_horizon`]; otherwise each [`Trainer::train`] call is a run.
    lr_horizon: Option<(u64, u64)>,
    norm_obs: Vec<f32>,
    term_obs: Vec<f32>,
    raw_rewards: Vec<f32>,
    done_flags: Vec<bool>,
    last_values: Vec<f32>,
}

impl<E: Env> Trainer<E> {
    /// A fresh trainer: `envs` must hold `cfg.n_envs` instances.
    pub fn new(env_name: &str, cfg: &TrainConfig, seed: u64, envs: Vec<E>) -> Result<Self> {
        Self::build(env_name, cfg, seed, envs, None)
    }

    /// Continues training from `ckpt` (read from `path`); refuses a layout mismatch.
    pub fn resume(
        env_name: &str,
        cfg: &TrainConfig,
        seed: u64,
        envs: Vec<E>,
        ckpt: &Checkpoint,
        path: &Path,
    ) -> Result<Self> {
        Self::build(env_name, cfg, seed, envs, Some((ckpt, path)))
    }

    fn build(
        env_name: &str,
        cfg: &TrainConfig,
        seed: u64,
        envs: Vec<E>,
        ckpt: Option<(&Checkpoint, &Path)>,
    ) -> Result<Self> {
        if envs.len() != cfg.n_envs {
            return Err(RlError::Invalid(format!(
                "trainer: {} envs given, config has n_envs = {}",
                envs.len(),
                cfg.n_envs
            )));
        }
        let steps0 = ckpt.map_or(0, |(c, _)| c.steps_trained);
        // Sampling + shuffling share one stream. A resumed run draws from a stream keyed by
        // the steps already trained, so it does not replay the first episodes.
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(1 + steps0);
        let env_seed = episode_seed(seed, usize::MAX, steps0);
        let venv = VecEnv::new(envs, env_seed)?;
        let (observation, action) = (venv.observation_space(), venv.action_space());
        let learner = Learner::new(env_name, cfg, seed, observation, action, ckpt)?;
        let n = cfg.n_envs;
        let mut sampler = learner.sampler(n, ckpt.map(|(c, _)| c))?;
        sampler.obs_norm.update(venv.obs());
        let od = observation.dim();
        Ok(Self {
            n_steps: cfg.n_steps,
            buf: learner.rollout_buffer(n)?,
            venv,
            learner,
            sampler,
            rng,
            steps_trained: steps0,
            episodes: Vec::new(),
            lr_horizon: None,
            norm_obs: vec![0.0; n * od],
            term_obs: vec![0.0; od],
            raw_rewards: vec![0.0; n],
            done_flags: vec![false; n],
            last_values: vec![0.0; n],
        })
    }

    /// Total env steps trained.
    pub fn steps_trained(&self) -> u64 {
        self.steps_trained
    }

    /// The candle model.
    pub fn model(&self) -> &ActorCritic {
        self.learner.model()
    }

    /// Episodes finished so far in this process.
    pub fn episodes(&self) -> &[EpisodeRecord] {
        &self.episodes
    }

    /// The episode log as CSV (`steps,instance,episode_return,length`).
    pub fn episodes_csv(&self) -> String {
        let mut s = format!("{EPISODE_COLUMNS}\n");
        for e in &self.episodes {
            e.write_csv_fields(&mut s);
            s.push('\n');
        }
        s
    }

    /// The training curve as CSV (`steps,mean_episode_return`): after every rollout, the mean
    /// raw return of the last [`RECENT_EPISODES`] episodes (empty before the first one ends).
    pub fn curve_csv(&self) -> String {
        self.learner.curve().csv()
    }

    /// Mean return of the last [`RECENT_EPISODES`] training episodes.
    pub fn mean_recent_return(&self) -> Option<f64> {
        self.learner.mean_recent_return()
    }

    /// Spreads the learning-rate schedule over total steps `begin..end` instead of over each
    /// [`Trainer::train`] call, for a run split into several calls (intermediate checkpoints):
    /// the split run is then bit-identical to one call.
    pub fn set_lr_horizon(&mut self, begin: u64, end: u64) {
        self.lr_horizon = Some((begin, end.max(begin + 1)));
    }

    /// Trains for at least `steps` more env steps (whole rollouts of `n_envs × n_steps`), or
    /// fewer if [`Progress::should_stop`] says so.
    /// Does not call [`Progress::finish`], so one reporter can follow several calls.
    pub fn train(&mut self, steps: u64, progress: &mut dyn Progress) -> Result<TrainSummary> {
        let start = Instant::now();
        let begin = self.steps_trained;
        let rollout = self.buf.capacity() as u64;
        let n_rollouts = steps.div_ceil(rollout);
        let target = begin + n_rollouts * rollout;
        let (h0, h1) = self.lr_horizon.unwrap_or((begin, target));
        self.learner.set_lr_horizon(h0, h1);
        for _ in 0..n_rollouts {
            if progress.should_stop() {
                break;
            }
            self.collect_rollout();
            let (update, net) =
                self.learner
                    .update(&self.buf, self.steps_trained, &mut self.rng)?;
            self.sampler.net = net;
            let secs = start.elapsed().as_secs_f64();
            progress.report(&ProgressReport {
                steps: self.steps_trained,
                target_steps: target,
                steps_per_s: (self.steps_trained - begin) as f64 / secs.max(1e-9),
                mean_return: self.mean_recent_return(),
                update,
            });
        }
        let seconds = start.elapsed().as_secs_f64();
        let done = self.steps_trained - begin;
        Ok(TrainSummary {
            steps_this_run: done,
            steps_trained: self.steps_trained,
            seconds,
            steps_per_s: done as f64 / seconds.max(1e-9),
        })
    }

    fn collect_rollout(&mut self) {
        let (n, od) = (self.venv.len(), self.buf.obs_dim);
        self.buf.clear();
        for _ in 0..self.n_steps {
            self.act();
            self.steps_trained += n as u64;
            self.sampler.obs_norm.update(self.venv.obs());
            self.log_finished_episodes();
            if let Some(rn) = self.sampler.ret_norm.as_mut() {
                rn.update(&self.raw_rewards, &self.done_flags);
            }
            self.store_rewards();
        }
        let s = &mut self.sampler;
        s.obs_norm.normalize(self.venv.obs(), &mut self.norm_obs);
        for i in 0..n {
            self.last_values[i] = s.net.value(&self.norm_obs[i * od..(i + 1) * od]);
        }
        s.finish_rollout(&mut self.buf, &self.last_values);
    }

    /// Samples the actions of all instances into the next buffer slot and steps the envs.
    fn act(&mut self) {
        let (od, ad) = (self.buf.obs_dim, self.buf.act_dim);
        let s = &mut self.sampler;
        s.obs_norm.normalize(self.venv.obs(), &mut self.norm_obs);
        let (obs, actions, logps, values, _, _) = self.buf.next_slot();
        obs.copy_from_slice(&self.norm_obs);
        for i in 0..self.venv.len() {
            let o = &self.norm_obs[i * od..(i + 1) * od];
            logps[i] = s
                .net
                .sample(o, &mut self.rng, &mut actions[i * ad..(i + 1) * ad]);
            values[i] = s.net.value(o);
        }
        self.venv.step(actions);
    }

    /// Reads the raw rewards and episode ends of the last step; logs finished episodes.
    fn log_finished_episodes(&mut self) {
        for i in 0..self.venv.len() {
            let t = self.venv.transition(i);
            self.raw_rewards[i] = t.reward;
            self.done_flags[i] = t.done();
            if let Some(ep) = self.venv.finished_episode(i) {
                self.episodes.push(EpisodeRecord {
                    steps: self.steps_trained,
                    instance: i,
                    episode_return: ep.episode_return,
                    length: ep.length,
                });
                self.learner.record_episode(ep.episode_return);
            }
        }
    }

    /// Stores the scaled, bootstrapped rewards and episode ends of the last step.
    fn store_rewards(&mut self) {
        let step = self.buf.filled() - 1;
        for i in 0..self.venv.len() {
            let t = self.venv.transition(i);
            let truncated = t.truncated && !t.terminated;
            let terminal_value = if truncated {
                self.sampler
                    .value_of_raw(self.venv.terminal_obs(i), &mut self.term_obs)
            } else {
                0.0
            };
            let k = step * self.venv.len() + i;
            self.buf.rewards[k] = self
                .sampler
                .stored_reward(t.reward, truncated, terminal_value);
            self.buf.dones[k] = t.done();
        }
    }

    /// The deployable policy (current weights, frozen copy of the normaliser).
    pub fn policy(&self) -> Result<Policy> {
        self.sampler.policy(self.venv.action_space())
    }

    /// A checkpoint of the current state (model, normalisers, optimiser).
    pub fn checkpoint(&self) -> Result<Checkpoint> {
        self.learner.checkpoint(
            self.steps_trained,
            &self.sampler.obs_norm,
            self.sampler.ret_stats(),
        )
    }
}

/// Mean undiscounted return of `episodes` deterministic episodes of `policy` on `env`; episode
/// `k` starts from the seed `episode_seed(seed ^ salt, 0, k)`, disjoint from training seeds.
pub fn evaluate<E: Env>(policy: &mut Policy, env: &mut E, episodes: usize, seed: u64) -> f64 {
    let od = env.observation_space().dim();
    let ad = env.action_space().dim();
    let mut obs = vec![0.0; od];
    let mut action = vec![0.0; ad];
    let mut total = 0.0;
    for k in 0..episodes {
        env.reset(episode_seed(seed ^ EVAL_SEED_SALT, 0, k as u64), &mut obs);
        loop {
            policy.act(&obs, &mut action);
            let t = env.step(&action, &mut obs);
            total += f64::from(t.reward);
            if t.done() {
                break;
            }
        }
    }
    total / episodes as f64
}
