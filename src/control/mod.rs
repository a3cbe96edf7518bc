//! The paper's four controllers (MPC, AC, AC²MPC, AC³MPC) as pieces of one control step.
//!
//! Algorithm 1, step i, and the piece that does each part:
//! 1. the plant's state i and the reference → [`observation::Measurement`];
//! 2. agent: [`observation::Observer::observe`] (state, histories, the last plan's predicted
//!    inputs) → policy → [`command::agent_action`] (clipped a_rl) and [`command::lambda`];
//! 3. MPC and composition: [`step::ControllerStep::decide`] with the state, the reference and
//!    the agent's input → plan, u = u_mpc + u_rl saturated ([`command::compose`]);
//! 4. [`observation::Observer::record`]; [`command::reward`] once state i + 1 is known;
//!    [`step::ControllerStep::prepare`] for step i + 1 while its state is on its way.
//!
//! `control` decides; it never steps the plant nor knows its transport. The in-process loop
//! (the `episode` module) and the services (the `runtime` module) call these same pieces, so
//! both produce the same trajectory bit for bit; they reach the MPC only through this module
//! (the solver's statuses and errors are re-exported here).

pub mod agent_stage;
pub mod command;
pub mod disturbance_observer;
pub mod history;
pub mod kind;
pub mod mpc_stage;
pub mod observation;
pub mod reward;
pub mod settings;
pub mod step;

pub use crate::mpc::{MpcError, QpFailure, SolveStatus};
pub use agent_stage::{AgentOutput, AgentStage};
pub use command::CommandParts;
pub use kind::ControllerKind;
pub use mpc_stage::MpcStage;
pub use observation::{Measurement, Observer};
pub use settings::ControllerSettings;
pub use step::{ControllerStep, Decision, MpcOutcome, PlanSource, Timing};
