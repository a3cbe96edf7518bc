//! Inter-process messages and iceoryx2 services.
//!
//! The three services (plant, MPC loop, PPO agent) exchange fixed-layout messages
//! ([`messages`]) over iceoryx2 shared memory, on services named `ac3/<instance>/<topic>`
//! ([`names`]). A process opens one [`IpcNode`] (signal handling disabled, dead nodes cleaned),
//! creates a [`Publisher`] or [`Subscriber`] per topic, and waits for messages in one of three
//! [`WaitMode`]s. `docs/messages.md` documents the wire layout for clients in other languages.
//!
//! Ports use iceoryx2's single-threaded flavour ([`IpcService`]): they are neither `Send` nor
//! `Sync`, so each thread that talks to other processes opens its own node and ports (the
//! real-time loop owns its ports; a background training thread exchanges data with it in
//! memory, not through these ports).
//!
//! ```no_run
//! use std::time::Duration;
//! use ac3mpc::ipc::{InstanceName, IpcNode, IpcSettings, PlantState, WaitMode, WaitSettings};
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let settings = IpcSettings::new(InstanceName::new("default")?, "ac3-plant");
//! let node = IpcNode::open(&settings)?;
//! let states = node.publisher::<PlantState>(WaitMode::Events)?;
//! let mut state = PlantState::default();
//! states.send(&mut state)?;
//! let commands = node.subscriber::<ac3mpc::ipc::Command>(WaitSettings::default())?;
//! let _command = commands.wait_for(Duration::from_millis(50))?;
//! # Ok(())
//! # }
//! ```

pub mod channel;
pub mod clock;
pub mod error;
pub mod messages;
pub mod names;
pub mod node;
pub mod sequence;
pub mod ticker;
pub mod wait;

/// The iceoryx2 service flavour used by every ac3mpc process: inter-process, single-threaded
/// ports (each port is used by one thread).
pub type IpcService = iceoryx2::service::ipc::Service;

pub use channel::{
    ChannelSettings, EPISODE_HISTORY, EpisodeEpoch, InputFaults, Publisher, ReceiveStats,
    Subscriber, TopicMonitor, Waiter,
};
pub use clock::{elapsed_ns, monotonic_ns};
pub use error::{IpcError, TransferFailure};
pub use messages::{
    AgentAction, AgentReport, Command, ControllerKind, EpisodeCommand, EpisodeControl, Field,
    HORIZON_POINTS, Hop, INPUT_DIM, MPC_HORIZON, Message, MessageError, MpcPlan, MpcReport,
    PERCENTILE_COUNT, PERCENTILES, PlanStatus, PlantState, RunStatus, RunSummary,
    SCENARIO_NAME_LEN, STAGE_COUNT, STATE_DIM, ServiceReport, Stage,
};
pub use names::{InstanceName, NameError, Topic, TopicNames};
pub use node::{CleanupReport, IpcNode, IpcSettings, init_iceoryx2_logging};
pub use sequence::{SeqEvent, SeqTracker};
pub use ticker::{TickStats, run_periodic};
pub use wait::{MAX_HYBRID_SPIN_US, UnknownWaitMode, WaitMode, WaitSettings};
