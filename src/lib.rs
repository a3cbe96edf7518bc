//! # ac3mpc
//!
//! The AC³MPC controller (actor-critic cooperative compensation to model predictive control) for
//! off-road vehicles on unknown deformable terrain, built as zero-copy shared-memory real-time
//! services. See `README.md` for the product and `docs/` for the models.
//!
//! Modules, one concept each, no cycles:
//! - [`config`]: typed TOML configs and their validation errors.
//! - [`plant`]: the vehicle on rigid or deformable terrain (the simulated plant).
//! - [`vehicle`]: the controller's kinematic bicycle model and its discretisation.
//! - [`mpc`]: the nonlinear MPC (vanilla and cooperative OCP) on clarabel.
//! - [`rl`]: environments, PPO actor-critic on candle, checkpoints, real-time inference.
//! - [`ipc`]: message layouts and iceoryx2 services shared by the three processes.
//! - [`reference`]: reference speed profiles over distance (constant, tables, seeded random).
//! - [`control`]: the control step of the four controllers (Algorithm 1), free of plant and
//!   transport.
//! - [`episode`]: scenario → plant and reference, and the in-process lockstep loop (eval,
//!   training env).
//! - [`runtime`]: the plant, MPC and agent services, their budgets, fallbacks and launcher.
//! - [`eval`]: the paper's metrics (δV_rms, average jerk) and the trajectory hash.
//! - [`cli`]: the `ac3` command line.

pub mod bridge;
pub mod cli;
pub mod config;
pub mod control;
pub mod episode;
pub mod eval;
pub mod ipc;
pub mod mpc;
pub mod plant;
pub mod reference;
pub mod rl;
pub mod runtime;
pub mod vehicle;
