//! The training loop: rollouts with the allocation-free policy, PPO updates with candle,
//! progress output, the episode log and the final deterministic evaluation.
//!
//! One rollout: for `n_steps`, normalise the observations of all instances (statistics updated
//! first, as SB3's `VecNormalize`), sample actions with the plain-`f32` [`PolicyNet`] and
//! `ChaCha8Rng` Gaussian noise, step the [`VecEnv`], scale rewards, bootstrap truncated episodes
//! with the critic's value of their terminal observation, store. Then GAE, `n_epochs` of PPO
//! minibatch updates in candle, and the new weights are copied back into the plain networks.
//! Everything runs on one thread in a fixed order, so a seed determines the weights bit for bit.

use std::collections::VecDeque;
use std::io::IsTerminal;
use std::path::Path;
use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::checkpoint::Checkpoint;
use super::config::{LrSchedule, TrainConfig};
use super::env::Env;
use super::inference::{Policy, PolicyNet};
use super::normalizer::{ObsNormalizer, RewardNormalizer};
use super::policy::ActorCritic;
use super::ppo::{Ppo, UpdateStats};
use super::rollout::{RolloutBuffer, bootstrapped_reward};
use super::vec_env::{VecEnv, episode_seed};
use super::{Result, RlError};

/// Episodes averaged for the progress display (SB3's `ep_info_buffer` length).
pub const RECENT_EPISODES: usize = 100;

/// Salt that separates evaluation episode seeds from training ones.
const EVAL_SEED_SALT: u64 = 0x5EED_0E7A_1000_0000;

/// One finished training episode, as logged to CSV.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeRecord {
    /// Total env steps trained when the episode ended.
    pub steps: u64,
    /// Env instance.
    pub instance: usize,
    /// Undiscounted raw return.
    pub episode_return: f64,
    /// Episode length in steps.
    pub length: u32,
}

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

/// The PPO trainer for one environment type.
pub struct Trainer<E: Env> {
    env_name: String,
    cfg: TrainConfig,
    seed: u64,
    venv: VecEnv<E>,
    model: ActorCritic,
    net: PolicyNet,
    ppo: Ppo,
    buf: RolloutBuffer,
    obs_norm: ObsNormalizer,
    ret_norm: Option<RewardNormalizer>,
    rng: ChaCha8Rng,
    steps_trained: u64,
    episodes: Vec<EpisodeRecord>,
    recent: VecDeque<f64>,
    curve: Vec<(u64, Option<f64>)>,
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
        // Independent streams: weights init, sampling + shuffling. A resumed run draws from a
        // stream keyed by the steps already trained, so it does not replay the first episodes.
        let mut init_rng = ChaCha8Rng::seed_from_u64(seed);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(1 + steps0);
        let env_seed = episode_seed(seed, usize::MAX, steps0);
        let venv = VecEnv::new(envs, env_seed)?;
        let (od, ad) = (venv.observation_space().dim(), venv.action_space().dim());
        if let Some((c, path)) = ckpt {
            c.check_layout(path, venv.observation_space(), venv.action_space())?;
            // Only the architecture must agree; initialisation settings do not matter any more.
            let arch = |p: &super::config::PolicyConfig| (p.hidden_sizes.clone(), p.activation);
            if arch(&c.policy) != arch(&cfg.policy) {
                return Err(super::checkpoint::CheckpointError::LayoutMismatch {
                    file: path.to_path_buf(),
                    what: "network architecture".into(),
                    checkpoint: format!("{:?}", arch(&c.policy)),
                    expected: format!("{:?}", arch(&cfg.policy)),
                }
                .into());
            }
        }
        let model = ActorCritic::new(od, ad, &cfg.policy, &mut init_rng)?;
        let n = cfg.n_envs;
        let mut obs_norm = ObsNormalizer::new(
            od,
            cfg.normalize.observations,
            cfg.normalize.clip_obs,
            cfg.normalize.epsilon,
        );
        let mut ret_norm = cfg.normalize.rewards.then(|| {
            RewardNormalizer::new(
                n,
                cfg.gamma,
                cfg.normalize.clip_reward,
                cfg.normalize.epsilon,
            )
        });
        let mut ppo = Ppo::new(&model, cfg)?;
        if let Some((c, path)) = ckpt {
            model.load_params(&c.params).map_err(|e| {
                RlError::Invalid(format!("{}: cannot load parameters: {e}", path.display()))
            })?;
            ppo.sync_from(&model)?;
            if let Some(a) = &c.adam {
                ppo.adam = a.clone();
            }
            obs_norm = c.obs_norm.clone();
            if let (Some(r), Some(stats)) = (ret_norm.as_mut(), &c.ret_norm) {
                r.stats = stats.clone();
            }
        }
        obs_norm.update(venv.obs());
        let net = model.to_policy_net()?;
        Ok(Self {
            env_name: env_name.to_string(),
            cfg: cfg.clone(),
            seed,
            buf: RolloutBuffer::new(cfg.n_steps, n, od, ad),
            venv,
            model,
            net,
            ppo,
            obs_norm,
            ret_norm,
            rng,
            steps_trained: steps0,
            episodes: Vec::new(),
            recent: VecDeque::with_capacity(RECENT_EPISODES),
            curve: Vec::new(),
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
        &self.model
    }

    /// Episodes finished so far in this process.
    pub fn episodes(&self) -> &[EpisodeRecord] {
        &self.episodes
    }

    /// The episode log as CSV (`steps,instance,episode_return,length`).
    pub fn episodes_csv(&self) -> String {
        let mut s = String::from("steps,instance,episode_return,length\n");
        for e in &self.episodes {
            s.push_str(&format!(
                "{},{},{},{}\n",
                e.steps, e.instance, e.episode_return, e.length
            ));
        }
        s
    }

    /// The training curve as CSV (`steps,mean_episode_return`): after every rollout, the mean
    /// raw return of the last [`RECENT_EPISODES`] episodes (empty before the first one ends).
    pub fn curve_csv(&self) -> String {
        let mut s = String::from("steps,mean_episode_return\n");
        for (steps, m) in &self.curve {
            match m {
                Some(m) => s.push_str(&format!("{steps},{m}\n")),
                None => s.push_str(&format!("{steps},\n")),
            }
        }
        s
    }

    /// Mean return of the last [`RECENT_EPISODES`] training episodes.
    pub fn mean_recent_return(&self) -> Option<f64> {
        (!self.recent.is_empty())
            .then(|| self.recent.iter().sum::<f64>() / self.recent.len() as f64)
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
        let rollout = self.cfg.rollout_steps() as u64;
        let n_rollouts = steps.div_ceil(rollout);
        let target = begin + n_rollouts * rollout;
        for _ in 0..n_rollouts {
            if progress.should_stop() {
                break;
            }
            self.collect_rollout();
            let (h0, h1) = self.lr_horizon.unwrap_or((begin, target));
            let remaining = 1.0 - self.steps_trained.saturating_sub(h0) as f64 / (h1 - h0) as f64;
            let lr = match self.cfg.lr_schedule {
                LrSchedule::Constant => self.cfg.learning_rate,
                LrSchedule::Linear => self.cfg.learning_rate * remaining.max(0.0),
            };
            let update = self.ppo.update(&self.model, &self.buf, lr, &mut self.rng)?;
            self.net = self.model.to_policy_net()?;
            self.curve
                .push((self.steps_trained, self.mean_recent_return()));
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
        let n = self.cfg.n_envs;
        let (od, ad) = (self.buf.obs_dim, self.buf.act_dim);
        let gamma = self.cfg.gamma as f32;
        self.buf.clear();
        for _ in 0..self.cfg.n_steps {
            self.obs_norm.normalize(self.venv.obs(), &mut self.norm_obs);
            let (obs, actions, logps, values, rewards, dones) = self.buf.next_slot();
            obs.copy_from_slice(&self.norm_obs);
            for i in 0..n {
                let o = &self.norm_obs[i * od..(i + 1) * od];
                logps[i] = self
                    .net
                    .sample(o, &mut self.rng, &mut actions[i * ad..(i + 1) * ad]);
                values[i] = self.net.value(o);
            }
            self.venv.step(actions);
            self.steps_trained += n as u64;
            self.obs_norm.update(self.venv.obs());
            for i in 0..n {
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
                    if self.recent.len() == RECENT_EPISODES {
                        self.recent.pop_front();
                    }
                    self.recent.push_back(ep.episode_return);
                }
            }
            if let Some(rn) = self.ret_norm.as_mut() {
                rn.update(&self.raw_rewards, &self.done_flags);
            }
            for i in 0..n {
                let t = self.venv.transition(i);
                let r = match &self.ret_norm {
                    Some(rn) => rn.scale(t.reward),
                    None => t.reward,
                };
                let terminal_value = if t.truncated && !t.terminated {
                    self.obs_norm
                        .normalize(self.venv.terminal_obs(i), &mut self.term_obs);
                    self.net.value(&self.term_obs)
                } else {
                    0.0
                };
                rewards[i] =
                    bootstrapped_reward(r, t.truncated && !t.terminated, gamma, terminal_value);
                dones[i] = t.done();
            }
        }
        self.obs_norm.normalize(self.venv.obs(), &mut self.norm_obs);
        for i in 0..n {
            self.last_values[i] = self.net.value(&self.norm_obs[i * od..(i + 1) * od]);
        }
        self.buf
            .compute_gae(&self.last_values, gamma, self.cfg.gae_lambda as f32);
    }

    /// The deployable policy (current weights, frozen copy of the normaliser).
    pub fn policy(&self) -> Result<Policy> {
        Policy::new(
            self.net.clone(),
            self.obs_norm.clone(),
            self.venv.action_space().clone(),
        )
    }

    /// A checkpoint of the current state (model, normalisers, optimiser).
    pub fn checkpoint(&self) -> Result<Checkpoint> {
        Ok(Checkpoint {
            env: self.env_name.clone(),
            observation: self.venv.observation_space().clone(),
            action: self.venv.action_space().clone(),
            policy: self.cfg.policy.clone(),
            steps_trained: self.steps_trained,
            config_hash: self.cfg.hash(),
            seed: self.seed,
            params: self.model.named_params()?,
            obs_norm: self.obs_norm.clone(),
            ret_norm: self.ret_norm.as_ref().map(|r| r.stats.clone()),
            adam: Some(self.ppo.adam.clone()),
        })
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
