//! The learner core every way of training composes: rollouts are collected by a [`Sampler`],
//! a [`Learner`] turns each full rollout into new weights and writes what a run leaves behind.
//!
//! The shape is candle-nn's `Optimizer`: the learner owns the candle `VarMap`
//! ([`ActorCritic`]), the PPO optimiser, the learning-rate schedule and the training curve, and
//! is handed the data of a step ([`Learner::update`] takes a full [`RolloutBuffer`]); it knows
//! nothing of where the transitions came from. The sampler is the acting half: the plain
//! [`PolicyNet`], the normalisers, γ and λ, the reward scaling and truncation bootstrap and the
//! GAE at the end of a rollout. The two halves are separate because the drivers put them in
//! different places: [`super::trainer::Trainer`] keeps both on one thread around a
//! [`super::vec_env::VecEnv`], training through the live loop keeps the sampler on the step
//! path and moves the learner to a worker thread.
//!
//! What must agree between the drivers is in here once: the weight initialisation from the
//! seed, resuming (layout, architecture, parameters, optimiser, normalisers), the rollout
//! size, the learning rate at a step count, the order of update → plain copy → curve point,
//! the checkpoint's fields and the curve's CSV. The random streams stay with the drivers:
//! which stream samples and which shuffles is part of each driver's documented seed contract.

use std::collections::VecDeque;
use std::path::Path;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::checkpoint::{Checkpoint, CheckpointError};
use super::config::{LrSchedule, PolicyConfig, TrainConfig};
use super::env::Space;
use super::inference::{Policy, PolicyNet};
use super::normalizer::{ObsNormalizer, RewardNormalizer, RunningMeanStd};
use super::policy::ActorCritic;
use super::ppo::{Ppo, UpdateStats};
use super::rollout::{RolloutBuffer, bootstrapped_reward};
use super::{Result, RlError};

/// Episodes averaged for the training curve and the progress display (SB3's `ep_info_buffer`
/// length).
pub const RECENT_EPISODES: usize = 100;

/// Header of the training curve's CSV.
pub const CURVE_HEADER: &str = "steps,mean_episode_return";

/// Columns of the episode log, one row per finished training episode.
pub const EPISODE_COLUMNS: &str = "steps,instance,episode_return,length";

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

impl EpisodeRecord {
    /// Appends the row's fields in the order of [`EPISODE_COLUMNS`] (no line end), so that a
    /// log with more columns can append its own.
    pub fn write_csv_fields(&self, out: &mut String) {
        use std::fmt::Write;
        let _ = write!(
            out,
            "{},{},{},{}",
            self.steps, self.instance, self.episode_return, self.length
        );
    }
}

/// The learning rate at a step count: `learning_rate` throughout, or under
/// [`LrSchedule::Linear`] decayed linearly to zero over total steps `begin..end` (SB3's
/// `linear_schedule`). Linear without a horizon (a run of unknown length) stays constant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LearningRate {
    initial: f64,
    schedule: LrSchedule,
    horizon: Option<(u64, u64)>,
}

impl LearningRate {
    /// The schedule of `cfg`, without a horizon yet.
    pub fn new(cfg: &TrainConfig) -> Self {
        Self {
            initial: cfg.learning_rate,
            schedule: cfg.lr_schedule,
            horizon: None,
        }
    }

    /// Decays over total steps `begin..end` (an empty range counts as one step).
    pub fn set_horizon(&mut self, begin: u64, end: u64) {
        self.horizon = Some((begin, end.max(begin + 1)));
    }

    /// The steps `begin..end` the schedule decays over, if set.
    pub fn horizon(&self) -> Option<(u64, u64)> {
        self.horizon
    }

    /// The rate for the update after `steps_trained` total steps.
    pub fn at(&self, steps_trained: u64) -> f64 {
        match (self.schedule, self.horizon) {
            (LrSchedule::Linear, Some((h0, h1))) => {
                let remaining = 1.0 - steps_trained.saturating_sub(h0) as f64 / (h1 - h0) as f64;
                self.initial * remaining.max(0.0)
            }
            _ => self.initial,
        }
    }
}

/// The training curve: after every update, the mean raw return of the last
/// [`RECENT_EPISODES`] episodes (none before the first one ends).
#[derive(Debug, Clone, Default)]
pub struct TrainingCurve {
    recent: VecDeque<f64>,
    points: Vec<(u64, Option<f64>)>,
}

impl TrainingCurve {
    /// An empty curve.
    pub fn new() -> Self {
        Self {
            recent: VecDeque::with_capacity(RECENT_EPISODES),
            points: Vec::new(),
        }
    }

    /// An episode ended with this raw return.
    pub fn record_episode(&mut self, episode_return: f64) {
        if self.recent.len() == RECENT_EPISODES {
            self.recent.pop_front();
        }
        self.recent.push_back(episode_return);
    }

    /// Mean return of the last [`RECENT_EPISODES`] episodes.
    pub fn mean_recent(&self) -> Option<f64> {
        (!self.recent.is_empty())
            .then(|| self.recent.iter().sum::<f64>() / self.recent.len() as f64)
    }

    /// Adds the point of an update at `steps` total steps.
    pub fn mark(&mut self, steps: u64) {
        self.points.push((steps, self.mean_recent()));
    }

    /// The points so far: `(steps, mean return)`.
    pub fn points(&self) -> &[(u64, Option<f64>)] {
        &self.points
    }

    /// The curve as CSV ([`CURVE_HEADER`]; an empty mean before the first episode ends).
    pub fn csv(&self) -> String {
        let mut s = format!("{CURVE_HEADER}\n");
        for (steps, m) in &self.points {
            match m {
                Some(m) => s.push_str(&format!("{steps},{m}\n")),
                None => s.push_str(&format!("{steps},\n")),
            }
        }
        s
    }
}

/// The acting half: the plain policy that samples, the normalisers, and the per-transition
/// arithmetic (reward scaling, truncation bootstrap, GAE). Owns no candle state; nothing here
/// allocates.
#[derive(Debug)]
pub struct Sampler {
    /// The plain-`f32` copy of the networks that acts (swapped after every update).
    pub net: PolicyNet,
    /// Observation normaliser (updated by the driver with every new observation).
    pub obs_norm: ObsNormalizer,
    /// Return normaliser, one running return per instance (`normalize.rewards`).
    pub ret_norm: Option<RewardNormalizer>,
    gamma: f32,
    gae_lambda: f32,
}

impl Sampler {
    /// Discount γ as stored rewards use it.
    pub fn gamma(&self) -> f32 {
        self.gamma
    }

    /// The reward to store for a transition of raw reward `raw`: scaled by the return
    /// normaliser (if any, after the driver updated it), plus γ·V(terminal observation) when
    /// the episode was cut by a time limit.
    pub fn stored_reward(&self, raw: f32, truncated: bool, terminal_value: f32) -> f32 {
        let r = match &self.ret_norm {
            Some(rn) => rn.scale(raw),
            None => raw,
        };
        bootstrapped_reward(r, truncated, self.gamma, terminal_value)
    }

    /// The critic's value of raw observation `raw`, normalised into `scratch` first.
    pub fn value_of_raw(&mut self, raw: &[f32], scratch: &mut [f32]) -> f32 {
        self.obs_norm.normalize(raw, scratch);
        self.net.value(scratch)
    }

    /// GAE(γ, λ) over the full `buf`; `last_values`: the critic's values of the observations
    /// after its last step, one per instance.
    pub fn finish_rollout(&self, buf: &mut RolloutBuffer, last_values: &[f32]) {
        buf.compute_gae(last_values, self.gamma, self.gae_lambda);
    }

    /// The return normaliser's statistics, for a checkpoint.
    pub fn ret_stats(&self) -> Option<&RunningMeanStd> {
        self.ret_norm.as_ref().map(|r| &r.stats)
    }

    /// The deployable policy: the current weights and a frozen copy of the normaliser.
    pub fn policy(&self, action: &Space) -> Result<Policy> {
        Policy::new(self.net.clone(), self.obs_norm.clone(), action.clone())
    }
}

/// The update half: the candle model, the PPO optimiser, the learning-rate schedule, the
/// training curve and what every checkpoint of the run records.
pub struct Learner {
    env: String,
    cfg: TrainConfig,
    seed: u64,
    observation: Space,
    action: Space,
    model: ActorCritic,
    ppo: Ppo,
    lr: LearningRate,
    curve: TrainingCurve,
}

impl Learner {
    /// A learner for env `env` (the `ppo.toml` section the checkpoints name) with these
    /// spaces: weights initialised from `seed`, or continued from `resume` (read from its
    /// path), whose layout and network architecture must match.
    pub fn new(
        env: &str,
        cfg: &TrainConfig,
        seed: u64,
        observation: &Space,
        action: &Space,
        resume: Option<(&Checkpoint, &Path)>,
    ) -> Result<Self> {
        if let Some((c, path)) = resume {
            check_resumable(c, path, cfg, observation, action)?;
        }
        // The weights' own stream, independent of the drivers' sampling and shuffling ones.
        let mut init_rng = ChaCha8Rng::seed_from_u64(seed);
        let model = ActorCritic::new(observation.dim(), action.dim(), &cfg.policy, &mut init_rng)?;
        let mut ppo = Ppo::new(&model, cfg)?;
        if let Some((c, path)) = resume {
            model
                .load_params(&c.params)
                .map_err(|e| CheckpointError::Format {
                    file: path.to_path_buf(),
                    message: format!("cannot load parameters: {e}"),
                })?;
            ppo.sync_from(&model)?;
            if let Some(a) = &c.adam {
                ppo.adam = a.clone();
            }
        }
        Ok(Self {
            env: env.to_string(),
            cfg: cfg.clone(),
            seed,
            observation: observation.clone(),
            action: action.clone(),
            model,
            ppo,
            lr: LearningRate::new(cfg),
            curve: TrainingCurve::new(),
        })
    }

    /// The acting half for `instances` env instances stepped side by side: the current
    /// weights, fresh normalisers or those of `resume`.
    pub fn sampler(&self, instances: usize, resume: Option<&Checkpoint>) -> Result<Sampler> {
        let n = &self.cfg.normalize;
        let mut obs_norm = ObsNormalizer::new(
            self.observation.dim(),
            n.observations,
            n.clip_obs,
            n.epsilon,
        );
        let mut ret_norm = n
            .rewards
            .then(|| RewardNormalizer::new(instances, self.cfg.gamma, n.clip_reward, n.epsilon));
        if let Some(c) = resume {
            obs_norm = c.obs_norm.clone();
            if let (Some(r), Some(stats)) = (ret_norm.as_mut(), &c.ret_norm) {
                r.stats = stats.clone();
            }
        }
        Ok(Sampler {
            net: self.model.to_policy_net()?,
            obs_norm,
            ret_norm,
            gamma: self.cfg.gamma as f32,
            gae_lambda: self.cfg.gae_lambda as f32,
        })
    }

    /// An empty rollout buffer for `instances` instances: `rollout_steps()` transitions in
    /// all, `rollout_steps() / instances` per instance.
    pub fn rollout_buffer(&self, instances: usize) -> Result<RolloutBuffer> {
        let total = self.cfg.rollout_steps();
        if instances == 0 || total % instances != 0 {
            return Err(RlError::Invalid(format!(
                "a rollout of {total} steps does not split over {instances} instances"
            )));
        }
        Ok(RolloutBuffer::new(
            total / instances,
            instances,
            self.observation.dim(),
            self.action.dim(),
        ))
    }

    /// Decays a linear schedule over total steps `begin..end`.
    pub fn set_lr_horizon(&mut self, begin: u64, end: u64) {
        self.lr.set_horizon(begin, end);
    }

    /// The learning-rate schedule.
    pub fn learning_rate(&self) -> &LearningRate {
        &self.lr
    }

    /// An episode ended with this raw return (for the training curve).
    pub fn record_episode(&mut self, episode_return: f64) {
        self.curve.record_episode(episode_return);
    }

    /// Mean return of the last [`RECENT_EPISODES`] episodes.
    pub fn mean_recent_return(&self) -> Option<f64> {
        self.curve.mean_recent()
    }

    /// The training curve so far.
    pub fn curve(&self) -> &TrainingCurve {
        &self.curve
    }

    /// One PPO update on `buf` (GAE done), collected up to `steps_trained` total steps, at the
    /// schedule's rate for that count; `rng` shuffles the minibatches. Returns the losses and
    /// the new weights as a plain network for the sampler; adds the curve's point.
    pub fn update(
        &mut self,
        buf: &RolloutBuffer,
        steps_trained: u64,
        rng: &mut ChaCha8Rng,
    ) -> Result<(UpdateStats, PolicyNet)> {
        let lr = self.lr.at(steps_trained);
        let stats = self.ppo.update(&self.model, buf, lr, rng)?;
        let net = self.model.to_policy_net()?;
        self.curve.mark(steps_trained);
        Ok((stats, net))
    }

    /// A checkpoint of the current weights and optimiser, with the sampler's normalisers as
    /// of `steps_trained` total steps.
    pub fn checkpoint(
        &self,
        steps_trained: u64,
        obs_norm: &ObsNormalizer,
        ret_norm: Option<&RunningMeanStd>,
    ) -> Result<Checkpoint> {
        Ok(Checkpoint {
            env: self.env.clone(),
            observation: self.observation.clone(),
            action: self.action.clone(),
            policy: self.cfg.policy.clone(),
            steps_trained,
            config_hash: self.cfg.hash(),
            seed: self.seed,
            params: self.model.named_params()?,
            obs_norm: obs_norm.clone(),
            ret_norm: ret_norm.cloned(),
            adam: Some(self.ppo.adam.clone()),
        })
    }

    /// The candle model.
    pub fn model(&self) -> &ActorCritic {
        &self.model
    }

    /// The training settings.
    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// Observation layout and bounds.
    pub fn observation_space(&self) -> &Space {
        &self.observation
    }

    /// Action layout and bounds.
    pub fn action_space(&self) -> &Space {
        &self.action
    }
}

/// A checkpoint to continue from must have this layout and network architecture (the
/// initialisation settings no longer matter).
fn check_resumable(
    c: &Checkpoint,
    path: &Path,
    cfg: &TrainConfig,
    observation: &Space,
    action: &Space,
) -> std::result::Result<(), CheckpointError> {
    c.check_layout(path, observation, action)?;
    let arch = |p: &PolicyConfig| (p.hidden_sizes.clone(), p.activation);
    if arch(&c.policy) != arch(&cfg.policy) {
        return Err(CheckpointError::LayoutMismatch {
            file: path.to_path_buf(),
            what: "network architecture".into(),
            checkpoint: format!("{:?}", arch(&c.policy)),
            expected: format!("{:?}", arch(&cfg.policy)),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(schedule: LrSchedule) -> TrainConfig {
        let mut c: TrainConfig = crate::rl::config::PpoFile::load(&std::path::PathBuf::from(
            concat!(env!("CARGO_MANIFEST_DIR"), "/configs/ppo.toml"),
        ))
        .unwrap()
        .section(Path::new("ppo.toml"), "pendulum")
        .unwrap()
        .clone();
        c.learning_rate = 1e-3;
        c.lr_schedule = schedule;
        c
    }

    #[test]
    fn learning_rate_decays_over_the_horizon_only_when_linear() {
        let mut lin = LearningRate::new(&cfg(LrSchedule::Linear));
        assert_eq!(lin.at(500), 1e-3, "no horizon: constant");
        lin.set_horizon(1000, 3000);
        assert_eq!(lin.at(1000), 1e-3);
        assert!((lin.at(2000) - 0.5e-3).abs() < 1e-15);
        assert_eq!(lin.at(3000), 0.0);
        assert_eq!(lin.at(4000), 0.0, "never negative");
        assert_eq!(lin.at(0), 1e-3, "steps before the horizon: full rate");
        let mut constant = LearningRate::new(&cfg(LrSchedule::Constant));
        constant.set_horizon(0, 10);
        assert_eq!(constant.at(5), 1e-3);
        let mut empty = LearningRate::new(&cfg(LrSchedule::Linear));
        empty.set_horizon(7, 7);
        assert_eq!(empty.horizon(), Some((7, 8)));
    }

    #[test]
    fn curve_averages_the_last_hundred_episodes() {
        let mut c = TrainingCurve::new();
        c.mark(10);
        for k in 0..150 {
            c.record_episode(f64::from(k));
        }
        c.mark(20);
        // Episodes 50..150: mean 99.5.
        assert_eq!(c.points(), &[(10, None), (20, Some(99.5))]);
        assert_eq!(c.csv(), "steps,mean_episode_return\n10,\n20,99.5\n");
    }

    #[test]
    fn rollout_buffer_splits_the_rollout_over_the_instances() {
        let c = cfg(LrSchedule::Constant);
        let p = crate::rl::pendulum::Pendulum::new();
        use crate::rl::env::Env;
        let l = Learner::new(
            "pendulum",
            &c,
            1,
            p.observation_space(),
            p.action_space(),
            None,
        )
        .unwrap();
        let all = l.rollout_buffer(c.n_envs).unwrap();
        assert_eq!((all.n_steps, all.n_envs), (c.n_steps, c.n_envs));
        let one = l.rollout_buffer(1).unwrap();
        assert_eq!((one.n_steps, one.n_envs), (c.rollout_steps(), 1));
        assert!(l.rollout_buffer(0).is_err());
        assert!(l.rollout_buffer(c.rollout_steps() + 1).is_err());
    }
}
