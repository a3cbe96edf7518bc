//! Episode assembly and the in-process loop: a scenario (terrain, reference, course, seed)
//! becomes a plant and a reference profile ([`setup`]), and one controller drives it step by
//! step in lockstep ([`closed_loop`]), for `ac3 eval` and as the training environment
//! ([`env`]).
//!
//! This is where the controller meets the plant in one process; `control` itself never steps
//! the plant, and the services (`crate::runtime`) put the same [`crate::control::ControllerStep`]
//! between the plant and the agent over shared memory instead.

pub mod closed_loop;
pub mod env;
pub mod setup;

pub use closed_loop::{ControlStep, EpisodeResult, StepOutcome, TraceRow, run_episode};
pub use env::ControllerEnv;
pub use setup::{Episode, EpisodeEnd, Setup, SetupError};
