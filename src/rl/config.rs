//! `configs/ppo.toml`: one table per environment (`[pendulum]`, later one per controller), each a
//! complete [`TrainConfig`]. Every hyper-parameter is explicit in the file, with SB3's default
//! documented next to it; nothing is silently defaulted in code.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::config::{Check, ConfigError, Validate};

/// Hidden-layer activation of both networks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    /// Hyperbolic tangent (SB3's default for PPO).
    Tanh,
    /// Rectified linear unit.
    Relu,
}

/// Learning-rate schedule over the run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    /// Constant `learning_rate`.
    Constant,
    /// Linear decay from `learning_rate` to 0 at the end of the run (SB3's `linear_schedule`).
    Linear,
}

/// Network architecture and initialisation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// Hidden layer widths, shared by actor and critic (separate networks).
    pub hidden_sizes: Vec<usize>,
    /// Hidden activation.
    pub activation: Activation,
    /// Initial value of the state-independent log standard deviation.
    pub log_std_init: f32,
    /// Orthogonal initialisation with SB3's gains (√2 hidden, 0.01 policy head, 1 value head).
    pub ortho_init: bool,
}

/// Observation and reward normalisation (SB3 `VecNormalize`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NormalizeConfig {
    /// Running observation normalisation.
    pub observations: bool,
    /// Reward scaling by the std of the discounted return.
    pub rewards: bool,
    /// Clip of normalised observations.
    pub clip_obs: f32,
    /// Clip of scaled rewards.
    pub clip_reward: f32,
    /// Variance regulariser.
    pub epsilon: f64,
}

/// Every hyper-parameter of one PPO training setup.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Parallel env instances.
    pub n_envs: usize,
    /// Steps per instance per rollout.
    pub n_steps: usize,
    /// Minibatch size.
    pub batch_size: usize,
    /// Passes over each rollout.
    pub n_epochs: usize,
    /// Discount factor.
    pub gamma: f64,
    /// GAE λ.
    pub gae_lambda: f64,
    /// Adam step size (initial value under a schedule).
    pub learning_rate: f64,
    /// Learning-rate schedule.
    pub lr_schedule: LrSchedule,
    /// Surrogate clip ε.
    pub clip_range: f64,
    /// Value clip (absent: no value clipping, SB3's `clip_range_vf=None`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clip_range_vf: Option<f64>,
    /// Entropy bonus coefficient.
    pub ent_coef: f64,
    /// Value-loss coefficient.
    pub vf_coef: f64,
    /// Global gradient-norm clip.
    pub max_grad_norm: f64,
    /// Normalise advantages per minibatch.
    pub normalize_advantage: bool,
    /// Adam β1.
    pub adam_beta1: f64,
    /// Adam β2.
    pub adam_beta2: f64,
    /// Adam ε.
    pub adam_eps: f64,
    /// Deterministic evaluation episodes at the end of a run.
    pub eval_episodes: usize,
    /// Networks.
    pub policy: PolicyConfig,
    /// Normalisation.
    pub normalize: NormalizeConfig,
}

impl TrainConfig {
    /// Env steps per rollout (`n_envs × n_steps`).
    pub fn rollout_steps(&self) -> usize {
        self.n_envs * self.n_steps
    }

    /// A stable 64-bit FNV-1a hash of the canonical JSON of this config, recorded in checkpoints
    /// to tell which settings produced a model.
    pub fn hash(&self) -> u64 {
        let text = serde_json::to_string(self).expect("config serialises");
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in text.bytes() {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
        h
    }
}

impl Validate for PolicyConfig {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        if self.hidden_sizes.is_empty() || self.hidden_sizes.len() > 8 {
            return Err(check.invalid("hidden_sizes", "must list 1 to 8 layer widths"));
        }
        for (i, &h) in self.hidden_sizes.iter().enumerate() {
            check.int_range(&format!("hidden_sizes[{i}]"), h as i64, 1, 4096)?;
        }
        check.range("log_std_init", f64::from(self.log_std_init), -5.0, 2.0)
    }
}

impl Validate for NormalizeConfig {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        check.positive("clip_obs", f64::from(self.clip_obs))?;
        check.positive("clip_reward", f64::from(self.clip_reward))?;
        check.range("epsilon", self.epsilon, 1e-12, 1e-2)
    }
}

impl Validate for TrainConfig {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        check.int_range("n_envs", self.n_envs as i64, 1, 256)?;
        check.int_range("n_steps", self.n_steps as i64, 1, 1 << 20)?;
        check.int_range("batch_size", self.batch_size as i64, 2, 1 << 20)?;
        if self.batch_size > self.rollout_steps() {
            return Err(check.out_of_range(
                "batch_size",
                self.batch_size,
                format!("<= n_envs * n_steps = {}", self.rollout_steps()),
            ));
        }
        check.int_range("n_epochs", self.n_epochs as i64, 1, 1000)?;
        check.range("gamma", self.gamma, 0.0, 1.0)?;
        check.range("gae_lambda", self.gae_lambda, 0.0, 1.0)?;
        check.range("learning_rate", self.learning_rate, 1e-8, 1.0)?;
        check.range("clip_range", self.clip_range, 1e-4, 10.0)?;
        if let Some(v) = self.clip_range_vf {
            check.range("clip_range_vf", v, 1e-6, 1e6)?;
        }
        check.range("ent_coef", self.ent_coef, 0.0, 1.0)?;
        check.range("vf_coef", self.vf_coef, 0.0, 100.0)?;
        check.positive("max_grad_norm", self.max_grad_norm)?;
        check.range("adam_beta1", self.adam_beta1, 0.0, 0.999_999)?;
        check.range("adam_beta2", self.adam_beta2, 0.0, 0.999_999_9)?;
        check.range("adam_eps", self.adam_eps, 1e-12, 1.0)?;
        check.int_range("eval_episodes", self.eval_episodes as i64, 1, 10_000)?;
        self.policy.validate(&check.nested("policy"))?;
        self.normalize.validate(&check.nested("normalize"))
    }
}

/// The whole `ppo.toml`: named sections, one per environment.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(transparent)]
pub struct PpoFile {
    /// Sections by name, in name order.
    pub sections: BTreeMap<String, TrainConfig>,
}

impl Validate for PpoFile {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        for (name, section) in &self.sections {
            section.validate(&check.nested(name))?;
        }
        Ok(())
    }
}

impl PpoFile {
    /// Loads and validates `path`.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        crate::config::load_file(path)
    }

    /// The section for `name`, or an error naming the file and the sections it has.
    pub fn section(&self, path: &Path, name: &str) -> Result<&TrainConfig, ConfigError> {
        self.sections.get(name).ok_or_else(|| ConfigError::Invalid {
            file: path.to_path_buf(),
            field: name.to_string(),
            message: format!(
                "no [{name}] section (sections present: {})",
                self.sections.keys().cloned().collect::<Vec<_>>().join(", ")
            ),
        })
    }
}
