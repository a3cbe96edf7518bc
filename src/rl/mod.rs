//! Reinforcement learning: environments, candle actor-critic, PPO, checkpoints, allocation-free
//! inference.
//!
//! The split follows where the time goes. Rollouts are collected with [`inference::PolicyNet`], a
//! plain-`f32` copy of the networks whose forward pass does not allocate; candle (the
//! [`policy::ActorCritic`] `VarMap`) is only used for the PPO gradient updates, after which the
//! weights are copied back into the plain arrays. The same plain forward pass is what the
//! real-time loop calls, so what is evaluated is what is deployed.
//!
//! - [`env`]: the gymnasium-like [`env::Env`] trait and its [`env::Space`] boxes.
//! - [`vec_env`]: several env instances stepped in one process with auto-reset.
//! - [`pendulum`]: gymnasium's Pendulum-v1, the validation benchmark.
//! - [`normalizer`]: running mean/variance observation and return normalisation.
//! - [`ops`]: custom candle ops (fast tanh, bias add) and the tanh both paths use.
//! - [`policy`]: the candle actor (diagonal Gaussian, state-independent log-std) and critic.
//! - [`inference`]: the allocation-free forward pass.
//! - [`rollout`]: the rollout buffer and GAE.
//! - [`ppo`]: the PPO update (clipped surrogate, Adam, gradient-norm clipping).
//! - [`config`]: the schema of `configs/ppo.toml`.
//! - [`checkpoint`]: safetensors checkpoints with layout metadata.
//! - [`learner`]: the learner core every way of training composes: the sampling half
//!   (policy, normalisers, reward scaling, GAE) and the update half (model, PPO, learning-rate
//!   schedule, checkpoint assembly, training curve).
//! - [`trainer`]: the in-process training loop, evaluation, progress output and episode log.

pub mod checkpoint;
pub mod config;
pub mod env;
pub mod inference;
pub mod learner;
pub mod normalizer;
pub mod ops;
pub mod pendulum;
pub mod policy;
pub mod ppo;
pub mod rollout;
pub mod trainer;
pub mod vec_env;

/// Errors of the learning stack (candle, checkpoint files, layouts).
#[derive(Debug, thiserror::Error)]
pub enum RlError {
    /// A tensor operation failed inside candle.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// A checkpoint could not be read, written or used.
    #[error(transparent)]
    Checkpoint(#[from] checkpoint::CheckpointError),
    /// Inconsistent dimensions or settings passed through the API.
    #[error("{0}")]
    Invalid(String),
}

/// Result alias of this module.
pub type Result<T> = std::result::Result<T, RlError>;
