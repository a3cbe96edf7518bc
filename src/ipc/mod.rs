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
//! memory, not through these ports). [`IpcNode`], [`Publisher`], [`Subscriber`], [`Waiter`]
//! and [`TopicMonitor`] take the flavour as a type parameter that defaults to [`IpcService`]:
//! a port that must move between threads is opened with iceoryx2's thread-safe flavour
//! instead (`IpcNode::<iceoryx2::service::ipc_threadsafe::Service>::open_flavour`). That
//! flavour differs only in its internals (mutex-protected instead of single-threaded), so it
//! uses the same shared-memory resources and talks to the single-threaded ports of other
//! processes, and its node and ports are `Send`. The one such port is the bridge's
//! `import_handler = "callback"` port, shared by Zenoh's receive task and the topic's thread
//! (`bridge::forward`).
//!
//! The services keep the single-threaded flavour because the other one costs on the spin
//! path: its internals are locked in every loan, send and receive. Measured with
//! `cargo bench --bench ipc --features bridge -- --samples 20000 --layer raw,ac3`, the bench
//! built once with each flavour as [`IpcService`], the two binaries run alternately (three
//! pairs, 2 cores, load average 1.5–1.7, part of it the bench's own spinning): the ac3 spin
//! hop p50 goes from 1.15–1.23 µs to 1.44–1.56 µs (×1.23 between threads, ×1.25 between
//! processes, median of the pairs; p99 ×1.30 and ×1.20), while the events hop (14 µs) moves
//! by a few per cent at most (p50 ×1.06 and ×1.02) and the raw iceoryx2 spin hop, stamped
//! after the loan, barely (×1.01, ×1.02). Four pairs at 5 000 samples gave the same picture
//! (ac3 spin ×1.34 and ×1.26, events ×1.02). The type parameter itself costs nothing
//! measurable with the default flavour (nor does the node's episode counter, two atomics that
//! a subscriber loads once per message): the same bench before and after the change, run
//! alternately (three pairs, load average 1.0–1.1), ac3 spin hop over the raw spin hop of the
//! same run 1.34–1.44 before and 1.39–1.44 after between threads, 1.39–1.65 and 1.34–1.61
//! between processes (the absolute spin p50s of both builds jump between ~0.4 and ~0.9 µs from
//! run to run, hence the ratio to the raw hop measured beside it).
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

/// The iceoryx2 service flavour of every ac3mpc service process: inter-process,
/// single-threaded ports (each port is used by one thread). The default flavour of the channel
/// types; see the module docs for the thread-safe one.
pub type IpcService = iceoryx2::service::ipc::Service;

pub use channel::{
    ChannelSettings, EPISODE_HISTORY, EpisodeEpoch, InputFaults, Publisher, RECORDER_BUFFER,
    ReceiveStats, Subscriber, TopicMonitor, Waiter,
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
