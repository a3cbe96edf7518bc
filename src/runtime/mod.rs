//! The three long-running services (plant, MPC loop, PPO agent) over the control step of
//! [`crate::control`] and the messages of [`crate::ipc`], with what runs them.
//!
//! Each service is one function ([`run_plant`], [`run_mpc`], [`run_agent`]) so that the mains
//! in `services/` only parse arguments. The MPC service runs the same
//! [`crate::control::ControllerStep`] as the in-process loop, the agent the same
//! [`crate::control::AgentStage`], and every f64 crosses the messages unchanged
//! ([`wire`]), so a lockstep run reproduces the in-process trajectory hash bit for bit.
//!
//! One folder per concern:
//! - [`services`]: the three service loops and what they share (options, node, episode
//!   control, waits).
//! - [`training`]: the agent's training mode (rollouts from the live loop, PPO updates on a
//!   background thread through [`crate::rl::learner`]).
//! - [`bench`]: the latency harness of `ac3 bench`, the per-stage latency histograms and the OS
//!   wake-up probe.
//! - [`supervision`]: the launcher of `ac3 run`, systemd notifications and watchdog, signal
//!   handling and the real-time OS settings.
//! - [`recording`]: `ac3 record` and `ac3 replay` (an instance's topics to and from MCAP, off
//!   the real-time path).
//!
//! And four modules every concern uses: [`settings`] (typed `services.toml`), [`wire`] (every
//! wire ↔ domain conversion), [`logging`] (the `tracing` subscriber of the services and the
//! CLI) and [`error`].

pub mod bench;
pub mod error;
pub mod logging;
pub mod recording;
pub mod services;
pub mod settings;
pub mod supervision;
pub mod training;
pub mod wire;

pub use error::RuntimeError;
pub use services::agent_loop::run_agent;
pub use services::mpc_loop::run_mpc;
pub use services::plant_loop::run_plant;
pub use services::{ServiceArgs, ServiceOptions};
pub use settings::{Budgets, FallbackPolicy, LoopMode, ServicesSettings};
