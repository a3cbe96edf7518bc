//! The three long-running services (plant, MPC loop, PPO agent) over the control-step pieces
//! of [`crate::control`] and the messages of [`crate::ipc`].
//!
//! Each service is one function ([`run_plant`], [`run_mpc`], [`run_agent`]) so that the mains
//! in `services/` only parse arguments. The services call the same pieces, in the same order,
//! as the in-process loop, and carry every f64 unchanged through the messages, so a lockstep
//! run reproduces the in-process trajectory hash bit for bit.
//!
//! - [`settings`]: typed `services.toml` (mode, rate, budgets, fallback policy, wait mode).
//! - [`service`]: what every service shares: options, node, episode control, stop flag.
//! - [`latency`]: pre-sized per-stage latency histograms from the hop stamps.
//! - [`plant_loop`], [`mpc_loop`], [`agent_loop`]: the three loops.
//! - [`realtime_os`]: CPU affinity, SCHED_FIFO priority and mlockall at each service's start.
//! - [`harness`]: the latency harness of `ac3 bench` (services or in-process).
//! - [`os_probe`]: the OS wake-up latency probe of realtime `ac3 bench` runs.
//! - [`agent_training`]: the agent's training mode (rollouts from the live loop, PPO updates
//!   on a background thread).
//! - [`systemd`]: READY / STOPPING / STATUS and the watchdog keep-alive (`sd_notify`).
//! - [`launcher`]: starts the three as child processes and runs one episode (`ac3 run`).

pub mod agent_loop;
pub mod agent_training;
pub mod error;
pub mod harness;
pub mod latency;
pub mod launcher;
pub mod logging;
pub mod mpc_loop;
pub mod os_probe;
pub mod plant_loop;
pub mod realtime_os;
pub mod recording;
pub mod service;
pub mod settings;
pub mod signal;
pub mod systemd;
pub mod wire;

pub use agent_loop::run_agent;
pub use error::RuntimeError;
pub use latency::StageHistograms;
pub use mpc_loop::run_mpc;
pub use plant_loop::run_plant;
pub use service::{ServiceArgs, ServiceOptions};
pub use settings::{Budgets, FallbackPolicy, LoopMode, ServicesSettings};
