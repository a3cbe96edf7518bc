//! The paper's four controllers (MPC, AC, AC²MPC, AC³MPC) as pieces of one control step.
//!
//! Algorithm 1, step i, and the piece that does each part:
//! 1. the plant's state i and the reference → [`observation::Measurement`];
//! 2. agent: [`observation::Observer::observe`] (state, histories, the last plan's predicted
//!    inputs) → policy → [`command::agent_action`] (clipped a_rl) and [`command::lambda`];
//! 3. MPC: [`mpc_stage::MpcStage::solve`] with the state and a_rl → plan, u_mpc;
//! 4. [`command::compose`]: u = u_mpc + u_rl, saturated; [`observation::Observer::record`];
//!    [`command::reward`] once state i + 1 is known.
//!
//! The in-process loop and the three services call these same functions, so both produce the
//! same trajectory bit for bit.

pub mod agent_stage;
pub mod closed_loop;
pub mod command;
pub mod disturbance_observer;
pub mod env;
pub mod history;
pub mod kind;
pub mod mpc_stage;
pub mod observation;
pub mod reward;
pub mod settings;
pub mod setup;

pub use agent_stage::{AgentOutput, AgentStage};
pub use command::CommandParts;
pub use kind::ControllerKind;
pub use mpc_stage::MpcStage;
pub use observation::{Measurement, Observer};
pub use settings::ControllerSettings;
pub use setup::{Episode, EpisodeEnd, Setup};
