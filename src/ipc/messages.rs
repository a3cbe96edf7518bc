//! The payloads exchanged between the plant, the PPO agent and the MPC loop.
//!
//! Every payload is `#[repr(C)]`, built from `u64`/`f64`/`u32`/`u8` scalars and fixed-size
//! arrays only, and laid out without implicit padding (explicit `reserved` words fill the gaps),
//! so that a client in C, C++ or Python can mirror it byte for byte from `docs/messages.md`. The
//! iceoryx2 type name (`ac3mpc/<Type>/v<N>`) is checked by iceoryx2 when a service is opened, so a
//! client with a different layout version is refused rather than misread.
//!
//! Every message carries `seq` and the `CLOCK_MONOTONIC` stamps of its own hop ([`Hop`]), and
//! downstream messages carry copies of the upstream hops, so that the plant can attribute the
//! latency of a whole step to its stages from the `Command` alone, without extra clock reads.
//!
//! `validate()` rejects NaN, Inf, out-of-range values, unknown flag bits and unknown enum
//! values, naming the field. The bounds are physical plausibility limits (a vehicle cannot
//! drive at 100 m/s on a farm track; a steering angle cannot exceed 90°): they catch corrupted
//! or hostile messages, not violations of the vehicle's own limits, which the controllers check.

use std::fmt;

use iceoryx2::prelude::ZeroCopySend;

use super::names::Topic;
/// The controller of an episode: its wire value is the discriminant (one enum for the
/// controller and the messages).
pub use crate::control::ControllerKind;

/// MPC prediction horizon N (control intervals).
pub const MPC_HORIZON: usize = 20;
/// Points of a predicted state trajectory over the horizon: N + 1 (x_0 .. x_N).
pub const HORIZON_POINTS: usize = MPC_HORIZON + 1;
/// Components of the plant state vector: `[s_x_m, s_y_m, yaw_rad, steer_rad, speed_mps]`.
pub const STATE_DIM: usize = 5;
/// Components of the MPC input: `[a_mpc_cmd, steer_rate_radps]`.
pub const INPUT_DIM: usize = 2;
/// Bytes of a fixed scenario name, NUL padded; at most `SCENARIO_NAME_LEN - 1` are used so that
/// the field is always NUL terminated for C clients.
pub const SCENARIO_NAME_LEN: usize = 32;
/// Latency stages reported in [`RunSummary::latency_ns`], see [`Stage`].
pub const STAGE_COUNT: usize = 6;
/// Percentiles reported per stage, see [`PERCENTILES`].
pub const PERCENTILE_COUNT: usize = 6;
/// The percentiles of [`RunSummary::latency_ns`] (100.0 is the maximum).
pub const PERCENTILES: [f64; PERCENTILE_COUNT] = [50.0, 90.0, 99.0, 99.9, 99.99, 100.0];

/// Index of the `s_x_m` component of [`PlantState::state`].
pub const STATE_X: usize = 0;
/// Index of the `s_y_m` component of [`PlantState::state`].
pub const STATE_Y: usize = 1;
/// Index of the `yaw_rad` component of [`PlantState::state`].
pub const STATE_YAW: usize = 2;
/// Index of the `steer_rad` (δ) component of [`PlantState::state`].
pub const STATE_STEER: usize = 3;
/// Index of the `speed_mps` component of [`PlantState::state`].
pub const STATE_SPEED: usize = 4;
/// Index of the acceleration command (a unit command) in an MPC input `[a, ω]`.
pub const INPUT_ACCEL: usize = 0;
/// Index of the steering rate in an MPC input `[a, ω]`.
pub const INPUT_STEER_RATE: usize = 1;

/// Plausibility bounds applied by `validate()`.
pub mod limits {
    /// |position| in m (a 1000 km square).
    pub const POSITION_MAX_M: f64 = 1.0e6;
    /// |yaw| in rad; yaw is unwrapped, so many turns are allowed.
    pub const YAW_MAX_RAD: f64 = 1.0e4;
    /// |front wheel steering angle| in rad (90°).
    pub const STEER_MAX_RAD: f64 = std::f64::consts::FRAC_PI_2;
    /// |steering rate| in rad/s.
    pub const STEER_RATE_MAX_RADPS: f64 = 10.0;
    /// |speed| in m/s (360 km/h).
    pub const SPEED_MAX_MPS: f64 = 100.0;
    /// |longitudinal acceleration| in m/s² (about 10 g).
    pub const ACCEL_MAX_MPS2: f64 = 100.0;
    /// |unit command| (a_mpc, a_rl: a fraction of full throttle, +1, or full brake, −1). The
    /// actuators take [−1, 1]; the bound is ten times that, so that it catches corrupted values
    /// and never a solver's round-off at the actuation limit.
    pub const UNIT_COMMAND_MAX: f64 = 10.0;
    /// |rate of change of a unit command| in 1/s (λ).
    pub const UNIT_COMMAND_RATE_MAX_PER_S: f64 = 1.0e4;
    /// Travelled distance in m.
    pub const DISTANCE_MAX_M: f64 = 1.0e7;
    /// Simulated time in s (about 115 days).
    pub const SIM_TIME_MAX_S: f64 = 1.0e7;
    /// Compute or solve time of one step in ns (10 s).
    pub const COMPUTE_TIME_MAX_NS: u64 = 10_000_000_000;
    /// Solver iterations of one step.
    pub const ITERATIONS_MAX: u32 = 100_000;
}

/// The `CLOCK_MONOTONIC` stamps of one hop, in ns (see [`super::clock::monotonic_ns`]).
/// 0 means "not stamped". The publisher stamps `publish_ns` in `send`; the receiver stamps
/// `receive_ns` in its own copy when it takes the sample (the shared sample is read-only), so
/// `receive_ns` is always 0 on the wire for the message's own hop and set in forwarded copies.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("ac3mpc/Hop/v1")]
pub struct Hop {
    pub publish_ns: u64,
    pub receive_ns: u64,
}

impl Hop {
    /// Receive minus publish time in ns, 0 when either is missing.
    pub fn latency_ns(&self) -> u64 {
        super::clock::elapsed_ns(self.publish_ns, self.receive_ns)
    }
}

/// The field a [`MessageError`] refers to: `<Message>.<field>[<index>]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Field {
    pub message: &'static str,
    pub name: &'static str,
    pub index: Option<u16>,
}

impl fmt::Display for Field {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}.{}", self.message, self.name)?;
        if let Some(i) = self.index {
            write!(f, "[{i}]")?;
        }
        Ok(())
    }
}

/// Why a message was rejected. `Copy` and allocation-free, so that it can be produced and
/// counted on the real-time path.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum MessageError {
    #[error("{field} = {value} is not a finite number")]
    NotFinite { field: Field, value: f64 },
    #[error("{field} = {value} is out of range: must be in [{lo}, {hi}]")]
    OutOfRange {
        field: Field,
        value: f64,
        lo: f64,
        hi: f64,
    },
    #[error("{field} = {value} is out of range: must be in [{lo}, {hi}]")]
    IntOutOfRange {
        field: Field,
        value: u64,
        lo: u64,
        hi: u64,
    },
    #[error("{field} = {value:#x} has unknown bits (known: {known:#x})")]
    UnknownFlags {
        field: Field,
        value: u32,
        known: u32,
    },
    #[error("{field} = {value} is not a known value")]
    UnknownEnum { field: Field, value: u32 },
    #[error("{field}: {reason}")]
    Invalid { field: Field, reason: &'static str },
}

impl MessageError {
    /// The rejected field.
    pub fn field(&self) -> Field {
        match *self {
            MessageError::NotFinite { field, .. }
            | MessageError::OutOfRange { field, .. }
            | MessageError::IntOutOfRange { field, .. }
            | MessageError::UnknownFlags { field, .. }
            | MessageError::UnknownEnum { field, .. }
            | MessageError::Invalid { field, .. } => field,
        }
    }
}

/// Field checks of one message type; every method is allocation-free.
struct Checker {
    message: &'static str,
}

impl Checker {
    fn field(&self, name: &'static str, index: Option<usize>) -> Field {
        Field {
            message: self.message,
            name,
            index: index.map(|i| i as u16),
        }
    }

    fn range_at(
        &self,
        name: &'static str,
        index: Option<usize>,
        value: f64,
        lo: f64,
        hi: f64,
    ) -> Result<(), MessageError> {
        let field = self.field(name, index);
        if !value.is_finite() {
            Err(MessageError::NotFinite { field, value })
        } else if value < lo || value > hi {
            Err(MessageError::OutOfRange {
                field,
                value,
                lo,
                hi,
            })
        } else {
            Ok(())
        }
    }

    fn range(&self, name: &'static str, value: f64, lo: f64, hi: f64) -> Result<(), MessageError> {
        self.range_at(name, None, value, lo, hi)
    }

    fn symmetric(&self, name: &'static str, value: f64, max: f64) -> Result<(), MessageError> {
        self.range(name, value, -max, max)
    }

    fn all(
        &self,
        name: &'static str,
        values: &[f64],
        lo: f64,
        hi: f64,
    ) -> Result<(), MessageError> {
        for (i, &v) in values.iter().enumerate() {
            self.range_at(name, Some(i), v, lo, hi)?;
        }
        Ok(())
    }

    fn int(&self, name: &'static str, value: u64, lo: u64, hi: u64) -> Result<(), MessageError> {
        if value < lo || value > hi {
            Err(MessageError::IntOutOfRange {
                field: self.field(name, None),
                value,
                lo,
                hi,
            })
        } else {
            Ok(())
        }
    }

    fn flags(&self, name: &'static str, value: u32, known: u32) -> Result<(), MessageError> {
        if value & !known != 0 {
            Err(MessageError::UnknownFlags {
                field: self.field(name, None),
                value,
                known,
            })
        } else {
            Ok(())
        }
    }

    fn reserved(&self, name: &'static str, value: u32) -> Result<(), MessageError> {
        if value != 0 {
            Err(MessageError::Invalid {
                field: self.field(name, None),
                reason: "reserved, must be 0",
            })
        } else {
            Ok(())
        }
    }

    fn hop(&self, name: &'static str, hop: &Hop) -> Result<(), MessageError> {
        if hop.publish_ns != 0 && hop.receive_ns != 0 && hop.receive_ns < hop.publish_ns {
            Err(MessageError::Invalid {
                field: self.field(name, None),
                reason: "receive_ns is earlier than publish_ns",
            })
        } else {
            Ok(())
        }
    }

    fn sim_time(&self, value: f64) -> Result<(), MessageError> {
        self.range("sim_time_s", value, 0.0, limits::SIM_TIME_MAX_S)
    }

    fn enumeration<T: TryFrom<u32>>(
        &self,
        name: &'static str,
        value: u32,
    ) -> Result<T, MessageError> {
        T::try_from(value).map_err(|_| MessageError::UnknownEnum {
            field: self.field(name, None),
            value,
        })
    }

    fn scenario(
        &self,
        name: &'static str,
        bytes: &[u8; SCENARIO_NAME_LEN],
        required: bool,
    ) -> Result<(), MessageError> {
        let field = self.field(name, None);
        match scenario_name_str(bytes) {
            Ok("") if required => Err(MessageError::Invalid {
                field,
                reason: "scenario name is empty",
            }),
            Ok(_) => Ok(()),
            Err(reason) => Err(MessageError::Invalid { field, reason }),
        }
    }
}

/// Encodes a scenario name as a NUL-padded fixed array. Accepts 0 to `SCENARIO_NAME_LEN - 1`
/// bytes of `[A-Za-z0-9_.-]` (the characters of scenario ids such as `T3_V`).
pub fn scenario_name_bytes(name: &str) -> Result<[u8; SCENARIO_NAME_LEN], &'static str> {
    if name.len() >= SCENARIO_NAME_LEN {
        return Err("scenario name longer than 31 bytes");
    }
    let mut out = [0u8; SCENARIO_NAME_LEN];
    for (i, b) in name.bytes().enumerate() {
        if !is_scenario_char(b) {
            return Err("scenario name has characters outside [A-Za-z0-9_.-]");
        }
        out[i] = b;
    }
    Ok(out)
}

/// Decodes a NUL-padded scenario name; rejects bytes after the first NUL, a missing NUL
/// terminator and characters outside `[A-Za-z0-9_.-]`.
pub fn scenario_name_str(bytes: &[u8; SCENARIO_NAME_LEN]) -> Result<&str, &'static str> {
    let len = bytes
        .iter()
        .position(|&b| b == 0)
        .ok_or("scenario name is not NUL terminated")?;
    if bytes[len..].iter().any(|&b| b != 0) {
        return Err("scenario name has bytes after its NUL terminator");
    }
    if !bytes[..len].iter().all(|&b| is_scenario_char(b)) {
        return Err("scenario name has characters outside [A-Za-z0-9_.-]");
    }
    // All bytes are ASCII, checked above.
    std::str::from_utf8(&bytes[..len]).map_err(|_| "scenario name is not ASCII")
}

fn is_scenario_char(b: u8) -> bool {
    b.is_ascii_alphanumeric() || b == b'_' || b == b'.' || b == b'-'
}

macro_rules! wire_enum {
    ($(#[$meta:meta])* $name:ident { $($(#[$vmeta:meta])* $variant:ident = $value:expr),+ $(,)? }) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
        #[repr(u32)]
        pub enum $name {
            $($(#[$vmeta])* $variant = $value),+
        }

        impl $name {
            /// Every value, in wire order.
            pub const ALL: &'static [$name] = &[$($name::$variant),+];
            /// The wire value.
            pub const fn to_wire(self) -> u32 {
                self as u32
            }
        }

        impl TryFrom<u32> for $name {
            type Error = u32;
            fn try_from(value: u32) -> Result<Self, u32> {
                match value {
                    $(v if v == $value => Ok($name::$variant),)+
                    other => Err(other),
                }
            }
        }
    };
}

wire_enum!(
    /// `EpisodeControl::command`. 0 is deliberately not a command, so that a zeroed message is
    /// rejected.
    EpisodeCommand {
        /// Start (or resume) stepping the current episode.
        Start = 1,
        /// Stop stepping; the plant applies a safe stop and publishes the summary.
        Stop = 2,
        /// Reset to a new episode with `seed` and `scenario`; stepping starts on `Start`.
        Reset = 3,
    }
);

wire_enum!(
    /// `MpcPlan::status`: where the plan of this step came from. One value per outcome of the
    /// solver (`mpc::SolveStatus`, QP failures included) plus the service's own over-budget
    /// hold, so the mapping is one to one (`runtime::wire::plan_status`). Values 0–5 keep
    /// their earlier meaning; "(previous)" marks the plans that are the shifted previous plan.
    PlanStatus {
        /// Converged within tolerance.
        Solved = 0,
        /// Converged to a reduced tolerance (RTI at its QP iteration cap, or clarabel's
        /// AlmostSolved).
        SolvedInaccurate = 1,
        /// SQP stopped at its iteration cap; the last iterate is used.
        MaxIterations = 2,
        /// The QP was primal infeasible (previous).
        Infeasible = 3,
        /// The solve ran over the MPC budget: the last plan held one more step (previous).
        ShiftedPrevious = 4,
        /// The QP solver failed numerically (previous).
        NumericalError = 5,
        /// SQP ran out of its wall-clock budget after an iterate; that iterate is used.
        TimeBudgetExceeded = 6,
        /// The QP was dual infeasible (previous).
        DualInfeasible = 7,
        /// The QP hit its iteration cap without the reduced tolerance (previous).
        QpMaxIterations = 8,
        /// The QP ran out of time (previous).
        QpMaxTime = 9,
        /// The QP solution was not finite (previous).
        QpNonFinite = 10,
        /// The QP's data update was rejected (previous).
        QpDataUpdate = 11,
        /// Non-finite state, λ or reference (previous).
        InvalidInput = 12,
        /// No solve has run (previous).
        Unsolved = 13,
    }
);

impl PlanStatus {
    /// Whether the plan is the shifted previous plan rather than this step's solution.
    pub const fn is_fallback(self) -> bool {
        !matches!(
            self,
            Self::Solved | Self::SolvedInaccurate | Self::MaxIterations | Self::TimeBudgetExceeded
        )
    }
}

wire_enum!(
    /// `RunSummary::status`: how the episode ended.
    RunStatus {
        /// All steps of the scenario ran.
        Completed = 0,
        /// Stopped by an `EpisodeControl::Stop` or a termination signal.
        Stopped = 1,
        /// Ended in a safe stop after repeated deadline misses or faults.
        SafeStop = 2,
        /// Ended by an error.
        Failed = 3,
    }
);

wire_enum!(
    /// Latency stages of one control step, the row index of [`RunSummary::latency_ns`].
    Stage {
        /// PlantState published → received by the agent.
        PlantToAgent = 0,
        /// Agent: PlantState received → AgentAction published.
        AgentCompute = 1,
        /// AgentAction published → received by the MPC.
        AgentToMpc = 2,
        /// MPC: AgentAction received → Command published.
        MpcSolve = 3,
        /// Command published → received by the plant.
        MpcToPlant = 4,
        /// PlantState published → Command received by the plant.
        EndToEnd = 5,
    }
);

impl Stage {
    /// The stage's name as used in reports (`plant_to_agent`, ..., `e2e`).
    pub const fn name(self) -> &'static str {
        match self {
            Stage::PlantToAgent => "plant_to_agent",
            Stage::AgentCompute => "agent_compute",
            Stage::AgentToMpc => "agent_to_mpc",
            Stage::MpcSolve => "mpc_solve",
            Stage::MpcToPlant => "mpc_to_plant",
            Stage::EndToEnd => "e2e",
        }
    }
}

/// What every payload provides to the channel layer.
pub trait Message: Copy + fmt::Debug + Default + ZeroCopySend + Send + Sync + 'static {
    /// The topic this payload is published on.
    const TOPIC: Topic;
    /// Sequence number (see the message's docs for its meaning).
    fn seq(&self) -> u64;
    /// The episode the message belongs to.
    fn episode_id(&self) -> u64;
    /// The stamps of this message's own hop.
    fn hop(&self) -> &Hop;
    /// Mutable stamps of this message's own hop (written by `send` and `receive`).
    fn hop_mut(&mut self) -> &mut Hop;
    /// Rejects non-finite, out-of-range and unknown values, naming the first bad field.
    fn validate(&self) -> Result<(), MessageError>;
    /// Whether this message starts an episode (an episode-control Reset): when a subscriber
    /// accepts one, every data subscriber of the same node starts its sequence afresh.
    fn starts_episode(&self) -> bool {
        false
    }
}

/// Plant → agent, MPC: the measured state at step `seq` and the reference ahead.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("ac3mpc/PlantState/v1")]
pub struct PlantState {
    /// Step index i within the episode (0 = state after reset).
    pub seq: u64,
    pub episode_id: u64,
    /// Simulated time of this state, s.
    pub sim_time_s: f64,
    /// `[s_x_m, s_y_m, yaw_rad, steer_rad, speed_mps]`, the kinematic bicycle state.
    pub state: [f64; STATE_DIM],
    /// Measured (sensor) speed, m/s.
    pub measured_speed_mps: f64,
    /// Measured longitudinal acceleration, m/s².
    pub accel_mps2: f64,
    /// Distance travelled along the path, m.
    pub distance_m: f64,
    /// Reference speed at this state, m/s.
    pub ref_speed_mps: f64,
    /// Reference speed at the N + 1 points of the MPC horizon, m/s.
    pub ref_speed_horizon_mps: [f64; HORIZON_POINTS],
    /// `PlantState::FLAG_*` bits.
    pub flags: u32,
    pub reserved: u32,
    pub hop: Hop,
}

impl PlantState {
    /// The episode ended with this state (terminal).
    pub const FLAG_TERMINAL: u32 = 1 << 0;
    /// The episode was cut at its step limit (truncated, not terminal).
    pub const FLAG_TRUNCATED: u32 = 1 << 1;
    /// Realtime mode: no fresh command arrived, the previous one was held (zero-order hold).
    pub const FLAG_COMMAND_HELD: u32 = 1 << 2;
    /// The plant is applying a safe stop (brake), whatever the commands say.
    pub const FLAG_SAFE_STOP: u32 = 1 << 3;
    /// First state of an episode, right after reset.
    pub const FLAG_RESET: u32 = 1 << 4;
    /// The controller went silent: the plant has braked to standstill and holds the brake,
    /// stepping at the control rate, until a command answers one of these states (which
    /// releases the hold) or the episode is stopped.
    pub const FLAG_AWAITING_CONTROLLER: u32 = 1 << 5;
    /// Every defined flag.
    pub const FLAGS_KNOWN: u32 = 0x3f;
}

/// The header accessors every message shares (`seq`, `episode_id`, `hop`): the same fields
/// under the same names, so one definition serves all six impls.
macro_rules! message_header {
    ($topic:expr) => {
        const TOPIC: Topic = $topic;
        fn seq(&self) -> u64 {
            self.seq
        }
        fn episode_id(&self) -> u64 {
            self.episode_id
        }
        fn hop(&self) -> &Hop {
            &self.hop
        }
        fn hop_mut(&mut self) -> &mut Hop {
            &mut self.hop
        }
    };
}

impl Message for PlantState {
    message_header!(Topic::PlantState);
    fn validate(&self) -> Result<(), MessageError> {
        use limits::*;
        let c = Checker {
            message: "PlantState",
        };
        c.sim_time(self.sim_time_s)?;
        let bounds = [
            POSITION_MAX_M,
            POSITION_MAX_M,
            YAW_MAX_RAD,
            STEER_MAX_RAD,
            SPEED_MAX_MPS,
        ];
        for (i, (&v, max)) in self.state.iter().zip(bounds).enumerate() {
            c.range_at("state", Some(i), v, -max, max)?;
        }
        c.symmetric("measured_speed_mps", self.measured_speed_mps, SPEED_MAX_MPS)?;
        c.symmetric("accel_mps2", self.accel_mps2, ACCEL_MAX_MPS2)?;
        c.range("distance_m", self.distance_m, 0.0, DISTANCE_MAX_M)?;
        c.range("ref_speed_mps", self.ref_speed_mps, 0.0, SPEED_MAX_MPS)?;
        c.all(
            "ref_speed_horizon_mps",
            &self.ref_speed_horizon_mps,
            0.0,
            SPEED_MAX_MPS,
        )?;
        c.flags("flags", self.flags, Self::FLAGS_KNOWN)?;
        c.reserved("reserved", self.reserved)?;
        c.hop("hop", &self.hop)
    }
}

/// Agent → MPC: the compensation for step `seq`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("ac3mpc/AgentAction/v3")]
pub struct AgentAction {
    /// Equal to the `PlantState::seq` the action was computed from.
    pub seq: u64,
    pub episode_id: u64,
    /// `sim_time_s` of that PlantState, s.
    pub sim_time_s: f64,
    /// Compensation a_rl, a unit command (fraction of full throttle / brake, ±0.33 for the
    /// cooperative controllers; for AC the whole command in [−1, 1]). Not m/s²: the vehicle's
    /// response to a unit command is the MPC model's `accel_gain` (m/s² per unit command).
    pub a_rl_cmd: f64,
    /// λ: the bounded rate of change of a_rl over the horizon, unit command per s.
    pub lambda_cmd_per_s: f64,
    /// Observation → action compute time, ns.
    pub compute_time_ns: u64,
    /// `AgentAction::FLAG_*` bits.
    pub flags: u32,
    pub reserved: u32,
    /// Messages the agent refused (`validate()`) in this episode so far: plant states, plans
    /// and commands. Forwarded by the MPC so that the run summary counts them.
    pub rejected_messages: u32,
    /// Sequence gaps, duplicates and reorderings the agent saw in this episode so far.
    pub sequence_errors: u32,
    /// The PlantState hop as seen by the agent.
    pub state_hop: Hop,
    pub hop: Hop,
}

impl AgentAction {
    /// The action comes from the policy and may be used.
    pub const FLAG_VALID: u32 = 1 << 0;
    /// The agent could not produce an action in time (a_rl = 0 was sent).
    pub const FLAG_FALLBACK: u32 = 1 << 1;
    /// Sampled (exploring) action of a training run rather than the policy mean.
    pub const FLAG_EXPLORATION: u32 = 1 << 2;
    /// Every defined flag.
    pub const FLAGS_KNOWN: u32 = 0x7;
}

impl Message for AgentAction {
    message_header!(Topic::AgentAction);
    fn validate(&self) -> Result<(), MessageError> {
        use limits::*;
        let c = Checker {
            message: "AgentAction",
        };
        c.sim_time(self.sim_time_s)?;
        c.symmetric("a_rl_cmd", self.a_rl_cmd, UNIT_COMMAND_MAX)?;
        c.symmetric(
            "lambda_cmd_per_s",
            self.lambda_cmd_per_s,
            UNIT_COMMAND_RATE_MAX_PER_S,
        )?;
        c.int(
            "compute_time_ns",
            self.compute_time_ns,
            0,
            COMPUTE_TIME_MAX_NS,
        )?;
        c.flags("flags", self.flags, Self::FLAGS_KNOWN)?;
        if self.flags & Self::FLAG_VALID != 0 && self.flags & Self::FLAG_FALLBACK != 0 {
            return Err(MessageError::Invalid {
                field: c.field("flags", None),
                reason: "VALID and FALLBACK are exclusive",
            });
        }
        c.reserved("reserved", self.reserved)?;
        c.hop("state_hop", &self.state_hop)?;
        c.hop("hop", &self.hop)
    }
}

/// MPC → agent: the plan of step `seq`, used by the agent at step `seq + 1` (cooperative
/// information: the applied u_mpc and the predicted inputs and speeds).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("ac3mpc/MpcPlan/v2")]
pub struct MpcPlan {
    /// Equal to the `PlantState::seq` the plan was solved from.
    pub seq: u64,
    pub episode_id: u64,
    pub sim_time_s: f64,
    /// Applied MPC input `[a_mpc_cmd, steer_rate_radps]`: a_mpc as a unit command in [−1, 1]
    /// (not m/s²), the front wheel steering rate ω in rad/s.
    pub u_mpc: [f64; INPUT_DIM],
    /// Predicted inputs û_mpc over the horizon, `[k][a_mpc_cmd, steer_rate_radps]` (unit
    /// command, rad/s), k = 0..N-1.
    pub u_horizon: [[f64; INPUT_DIM]; MPC_HORIZON],
    /// Predicted speeds over the horizon, m/s, k = 0..N.
    pub speed_horizon_mps: [f64; HORIZON_POINTS],
    /// Wall time of the solve, ns.
    pub solve_time_ns: u64,
    /// Solver iterations.
    pub iterations: u32,
    /// A [`PlanStatus`] wire value.
    pub status: u32,
    /// The PlantState hop as seen by the MPC.
    pub state_hop: Hop,
    /// The AgentAction hop as seen by the MPC (zeros for MPC-only steps).
    pub action_hop: Hop,
    pub hop: Hop,
}

impl MpcPlan {
    /// The decoded status.
    pub fn plan_status(&self) -> Result<PlanStatus, u32> {
        PlanStatus::try_from(self.status)
    }
}

impl Message for MpcPlan {
    message_header!(Topic::MpcPlan);
    fn validate(&self) -> Result<(), MessageError> {
        use limits::*;
        let c = Checker { message: "MpcPlan" };
        c.sim_time(self.sim_time_s)?;
        c.range_at(
            "u_mpc",
            Some(INPUT_ACCEL),
            self.u_mpc[INPUT_ACCEL],
            -UNIT_COMMAND_MAX,
            UNIT_COMMAND_MAX,
        )?;
        c.range_at(
            "u_mpc",
            Some(INPUT_STEER_RATE),
            self.u_mpc[INPUT_STEER_RATE],
            -STEER_RATE_MAX_RADPS,
            STEER_RATE_MAX_RADPS,
        )?;
        for (k, u) in self.u_horizon.iter().enumerate() {
            c.range_at(
                "u_horizon",
                Some(k * INPUT_DIM + INPUT_ACCEL),
                u[INPUT_ACCEL],
                -UNIT_COMMAND_MAX,
                UNIT_COMMAND_MAX,
            )?;
            c.range_at(
                "u_horizon",
                Some(k * INPUT_DIM + INPUT_STEER_RATE),
                u[INPUT_STEER_RATE],
                -STEER_RATE_MAX_RADPS,
                STEER_RATE_MAX_RADPS,
            )?;
        }
        c.all(
            "speed_horizon_mps",
            &self.speed_horizon_mps,
            -SPEED_MAX_MPS,
            SPEED_MAX_MPS,
        )?;
        c.int("solve_time_ns", self.solve_time_ns, 0, COMPUTE_TIME_MAX_NS)?;
        c.int(
            "iterations",
            u64::from(self.iterations),
            0,
            u64::from(ITERATIONS_MAX),
        )?;
        c.enumeration::<PlanStatus>("status", self.status)?;
        c.hop("state_hop", &self.state_hop)?;
        c.hop("action_hop", &self.action_hop)?;
        c.hop("hop", &self.hop)
    }
}

/// MPC → plant: the actuator command for step `seq`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("ac3mpc/Command/v3")]
pub struct Command {
    /// Equal to the `PlantState::seq` the command answers.
    pub seq: u64,
    pub episode_id: u64,
    pub sim_time_s: f64,
    /// Pedal command u = u_mpc + u_rl after saturation: +1 full throttle, -1 full brake.
    pub throttle_brake: f64,
    /// Front wheel steering rate, rad/s.
    pub steer_rate_radps: f64,
    /// The MPC's command a_mpc, a unit command in [−1, 1] (not m/s²).
    pub a_mpc_cmd: f64,
    /// The agent's compensation a_rl that was applied (0 on agent fallback), a unit command.
    pub a_rl_cmd: f64,
    /// `Command::FLAG_*` bits.
    pub flags: u32,
    pub reserved: u32,
    /// Messages the MPC and the agent refused (`validate()`) in this episode so far, so that
    /// the plant's run summary counts every process's rejections, not only its own.
    pub upstream_rejected: u32,
    /// Sequence gaps, duplicates and reorderings the MPC and the agent saw in this episode.
    pub upstream_sequence_errors: u32,
    /// The PlantState hop as seen by the agent (copied from `AgentAction::state_hop`).
    pub agent_state_hop: Hop,
    /// The PlantState hop as seen by the MPC.
    pub mpc_state_hop: Hop,
    /// The AgentAction hop as seen by the MPC.
    pub action_hop: Hop,
    pub hop: Hop,
}

impl Command {
    /// u was clipped to the actuator limits.
    pub const FLAG_SATURATED: u32 = 1 << 0;
    /// The MPC missed its budget; the shifted previous plan was applied.
    pub const FLAG_MPC_FALLBACK: u32 = 1 << 1;
    /// The agent was late or invalid; the step ran MPC-only (a_rl = 0).
    pub const FLAG_AGENT_FALLBACK: u32 = 1 << 2;
    /// Brake to standstill: repeated misses or a fault.
    pub const FLAG_SAFE_STOP: u32 = 1 << 3;
    /// With AGENT_FALLBACK: the agent is known to be gone (its process died or left), not
    /// late. The step is a deliberate MPC-only step and does not count towards a safe stop.
    pub const FLAG_AGENT_ABSENT: u32 = 1 << 4;
    /// Every defined flag.
    pub const FLAGS_KNOWN: u32 = 0x1f;

    /// The latency of `stage`, ns, from this command's stamps once it has been received
    /// (`hop.receive_ns` set). `plant_state_publish_ns` is the publish stamp of the PlantState
    /// this command answers (the plant knows it; the MPC's copy carries it too). 0 when a stamp
    /// is missing (e.g. agent stages on an MPC-only step).
    pub fn stage_latency_ns(&self, stage: Stage) -> u64 {
        use super::clock::elapsed_ns;
        match stage {
            Stage::PlantToAgent => self.agent_state_hop.latency_ns(),
            Stage::AgentCompute => {
                elapsed_ns(self.agent_state_hop.receive_ns, self.action_hop.publish_ns)
            }
            Stage::AgentToMpc => self.action_hop.latency_ns(),
            Stage::MpcSolve => {
                let start = if self.action_hop.receive_ns != 0 {
                    self.action_hop.receive_ns
                } else {
                    self.mpc_state_hop.receive_ns
                };
                elapsed_ns(start, self.hop.publish_ns)
            }
            Stage::MpcToPlant => self.hop.latency_ns(),
            Stage::EndToEnd => elapsed_ns(self.mpc_state_hop.publish_ns, self.hop.receive_ns),
        }
    }
}

impl Message for Command {
    message_header!(Topic::Command);
    fn validate(&self) -> Result<(), MessageError> {
        use limits::*;
        let c = Checker { message: "Command" };
        c.sim_time(self.sim_time_s)?;
        c.range("throttle_brake", self.throttle_brake, -1.0, 1.0)?;
        c.symmetric(
            "steer_rate_radps",
            self.steer_rate_radps,
            STEER_RATE_MAX_RADPS,
        )?;
        c.symmetric("a_mpc_cmd", self.a_mpc_cmd, UNIT_COMMAND_MAX)?;
        c.symmetric("a_rl_cmd", self.a_rl_cmd, UNIT_COMMAND_MAX)?;
        c.flags("flags", self.flags, Self::FLAGS_KNOWN)?;
        if self.flags & Self::FLAG_AGENT_ABSENT != 0 && self.flags & Self::FLAG_AGENT_FALLBACK == 0
        {
            return Err(MessageError::Invalid {
                field: c.field("flags", None),
                reason: "AGENT_ABSENT requires AGENT_FALLBACK",
            });
        }
        c.reserved("reserved", self.reserved)?;
        c.hop("agent_state_hop", &self.agent_state_hop)?;
        c.hop("mpc_state_hop", &self.mpc_state_hop)?;
        c.hop("action_hop", &self.action_hop)?;
        c.hop("hop", &self.hop)
    }
}

/// Launcher → services: start, stop or reset an episode.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("ac3mpc/EpisodeControl/v2")]
pub struct EpisodeControl {
    /// Counter of control messages from this launcher, from 1.
    pub seq: u64,
    /// The episode the command applies to (a Reset starts this episode).
    pub episode_id: u64,
    /// An [`EpisodeCommand`] wire value.
    pub command: u32,
    /// A [`ControllerKind`] wire value.
    pub controller: u32,
    /// Seed of the episode's `ChaCha8Rng` streams.
    pub seed: u64,
    /// Scenario id (e.g. `T3_V`), NUL padded; required for Reset.
    pub scenario: [u8; SCENARIO_NAME_LEN],
    pub hop: Hop,
}

impl EpisodeControl {
    /// A control message; `scenario` must satisfy [`scenario_name_bytes`].
    pub fn new(
        seq: u64,
        episode_id: u64,
        command: EpisodeCommand,
        controller: ControllerKind,
        seed: u64,
        scenario: &str,
    ) -> Result<Self, &'static str> {
        Ok(Self {
            seq,
            episode_id,
            command: command.to_wire(),
            controller: controller.to_wire(),
            seed,
            scenario: scenario_name_bytes(scenario)?,
            hop: Hop::default(),
        })
    }

    /// The decoded command.
    pub fn episode_command(&self) -> Result<EpisodeCommand, u32> {
        EpisodeCommand::try_from(self.command)
    }

    /// The decoded controller.
    pub fn controller_kind(&self) -> Result<ControllerKind, u32> {
        ControllerKind::try_from(self.controller)
    }

    /// The scenario name.
    pub fn scenario_name(&self) -> Result<&str, &'static str> {
        scenario_name_str(&self.scenario)
    }
}

impl Message for EpisodeControl {
    message_header!(Topic::Episode);
    fn starts_episode(&self) -> bool {
        self.episode_command() == Ok(EpisodeCommand::Reset)
    }
    fn validate(&self) -> Result<(), MessageError> {
        let c = Checker {
            message: "EpisodeControl",
        };
        let command = c.enumeration::<EpisodeCommand>("command", self.command)?;
        c.enumeration::<ControllerKind>("controller", self.controller)?;
        c.scenario("scenario", &self.scenario, command == EpisodeCommand::Reset)?;
        c.hop("hop", &self.hop)
    }
}

/// End of episode → launcher: the figures `ac3 run` prints.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("ac3mpc/RunSummary/v3")]
pub struct RunSummary {
    /// Counter of summaries from this publisher, from 1.
    pub seq: u64,
    pub episode_id: u64,
    /// Simulated duration of the episode, s.
    pub sim_time_s: f64,
    /// Control steps run.
    pub steps: u64,
    /// δV_rms: root mean square speed tracking error, m/s.
    pub rms_speed_error_mps: f64,
    /// Average absolute jerk, m/s³.
    pub mean_abs_jerk_mps3: f64,
    /// Steps that ran MPC-only because the agent was late or invalid.
    pub agent_fallbacks: u64,
    /// Steps that applied the shifted previous plan.
    pub mpc_fallbacks: u64,
    /// Safe-stop commands issued.
    pub safe_stops: u64,
    /// Steps that missed a budget or the control period.
    pub deadline_misses: u64,
    /// Messages rejected by `validate()`.
    pub rejected_messages: u64,
    /// Sequence gaps and reorderings detected.
    pub sequence_errors: u64,
    /// Values of valid messages (a_rl, λ) the controller clamped to its own bounds.
    pub clamped_inputs: u64,
    /// Hash of the trajectory (bit-identical runs have equal hashes).
    pub trajectory_hash: u64,
    /// A [`ControllerKind`] wire value.
    pub controller: u32,
    /// A [`RunStatus`] wire value.
    pub status: u32,
    /// `RunSummary::FLAG_*` bits.
    pub flags: u32,
    pub reserved: u32,
    pub scenario: [u8; SCENARIO_NAME_LEN],
    /// Latency per [`Stage`] (rows) at the [`PERCENTILES`] (columns), ns.
    pub latency_ns: [[u64; PERCENTILE_COUNT]; STAGE_COUNT],
    /// Samples recorded per [`Stage`].
    pub latency_count: [u64; STAGE_COUNT],
    pub hop: Hop,
}

impl RunSummary {
    /// The MPC refused the episode's Reset (a controller it cannot build): no MPC ran it.
    pub const FLAG_MPC_REFUSED: u32 = 1 << 0;
    /// The agent refused the episode's Reset (no policy, or one that does not fit the
    /// controller): no agent ran it.
    pub const FLAG_AGENT_REFUSED: u32 = 1 << 1;
    /// Partial: the plant died in this episode, and the launcher assembled this summary from
    /// the MPC's and the agent's reports (steps, fallbacks and faults as they saw them; no
    /// trajectory, tracking or latency figures, hash 0). The episode was run again.
    pub const FLAG_PARTIAL: u32 = 1 << 2;
    /// Every defined flag.
    pub const FLAGS_KNOWN: u32 = 0x7;

    /// Fills the [`Stage`] row of `latency_ns` at [`PERCENTILES`] (100 = maximum) and its count
    /// from a histogram of nanosecond latencies.
    pub fn record_latency(&mut self, stage: Stage, histogram: &hdrhistogram::Histogram<u64>) {
        let row = stage.to_wire() as usize;
        for (slot, &p) in self.latency_ns[row].iter_mut().zip(PERCENTILES.iter()) {
            *slot = if p >= 100.0 {
                histogram.max()
            } else {
                histogram.value_at_percentile(p)
            };
        }
        self.latency_count[row] = histogram.len();
    }

    /// The scenario name.
    pub fn scenario_name(&self) -> Result<&str, &'static str> {
        scenario_name_str(&self.scenario)
    }
}

impl Message for RunSummary {
    message_header!(Topic::Summary);
    fn validate(&self) -> Result<(), MessageError> {
        let c = Checker {
            message: "RunSummary",
        };
        c.sim_time(self.sim_time_s)?;
        c.range(
            "rms_speed_error_mps",
            self.rms_speed_error_mps,
            0.0,
            limits::SPEED_MAX_MPS,
        )?;
        c.range("mean_abs_jerk_mps3", self.mean_abs_jerk_mps3, 0.0, f64::MAX)?;
        c.int("agent_fallbacks", self.agent_fallbacks, 0, self.steps)?;
        c.int("mpc_fallbacks", self.mpc_fallbacks, 0, self.steps)?;
        // A safe stop can be declared before the first step is applied.
        c.int(
            "safe_stops",
            self.safe_stops,
            0,
            self.steps.saturating_add(1),
        )?;
        c.int("deadline_misses", self.deadline_misses, 0, self.steps)?;
        c.enumeration::<ControllerKind>("controller", self.controller)?;
        c.enumeration::<RunStatus>("status", self.status)?;
        c.flags("flags", self.flags, Self::FLAGS_KNOWN)?;
        c.reserved("reserved", self.reserved)?;
        c.scenario("scenario", &self.scenario, true)?;
        for (stage, row) in self.latency_ns.iter().enumerate() {
            if row.windows(2).any(|w| w[0] > w[1]) {
                return Err(MessageError::Invalid {
                    field: c.field("latency_ns", Some(stage)),
                    reason: "percentiles must not decrease",
                });
            }
        }
        c.hop("hop", &self.hop)
    }
}

/// Which service a [`ServiceReport`] comes from (its const parameter).
pub mod report_source {
    /// [`super::MpcReport`].
    pub const MPC: u32 = 1;
    /// [`super::AgentReport`].
    pub const AGENT: u32 = 2;
}

/// MPC or agent → plant, launcher: the service's own figures of one episode, cumulative from
/// the episode's Reset, for this process. Published when a figure changes (faults only: a
/// fault-free episode sends none mid-way) and at the episode's end for this service (its
/// terminal state, a Stop, or the next Reset: `FLAG_FINAL`), so that rejections and sequence
/// errors reach the run summary even when the service never publishes a data message, and a
/// launcher can report an episode whose plant died. One layout on two topics
/// (`mpc_report`, `agent_report`): [`MpcReport`] and [`AgentReport`].
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("ac3mpc/ServiceReport/v1")]
pub struct ServiceReport<const SOURCE: u32> {
    /// Counter of reports from this publisher, from 1.
    pub seq: u64,
    /// The episode of the service's last Reset (served or refused).
    pub episode_id: u64,
    /// `sim_time_s` of the last state of the episode the service answered (0 before one).
    pub sim_time_s: f64,
    /// States answered: commands (MPC) or actions (agent) published in the episode.
    pub steps: u64,
    /// MPC: commands flagged AGENT_FALLBACK. Agent: 0.
    pub agent_fallbacks: u64,
    /// MPC: commands flagged MPC_FALLBACK. Agent: 0.
    pub mpc_fallbacks: u64,
    /// MPC: commands flagged SAFE_STOP. Agent: 0.
    pub safe_stops: u64,
    /// Messages this process refused (`validate()`, or another publisher than the topic's).
    pub rejected_messages: u64,
    /// Sequence gaps, duplicates, reorderings and jumps this process saw.
    pub sequence_errors: u64,
    /// MPC: a_rl and λ values its controller clamped to its own bounds. Agent: 0.
    pub clamped_inputs: u64,
    /// The reporting process's id (a restarted service is a new process with new counts).
    pub pid: u32,
    /// `ServiceReport::FLAG_*` bits.
    pub flags: u32,
    pub hop: Hop,
}

/// The MPC's report, on `ac3/<instance>/mpc_report`.
pub type MpcReport = ServiceReport<{ report_source::MPC }>;
/// The agent's report, on `ac3/<instance>/agent_report`.
pub type AgentReport = ServiceReport<{ report_source::AGENT }>;

impl<const SOURCE: u32> ServiceReport<SOURCE> {
    /// The episode is over for this service (terminal state, Stop or next Reset).
    pub const FLAG_FINAL: u32 = 1 << 0;
    /// The service refused the episode's Reset and does not take part in it.
    pub const FLAG_REFUSED: u32 = 1 << 1;
    /// Every defined flag.
    pub const FLAGS_KNOWN: u32 = 0x3;
}

const fn report_topic(source: u32) -> Topic {
    if source == report_source::MPC {
        Topic::MpcReport
    } else {
        Topic::AgentReport
    }
}

impl<const SOURCE: u32> Message for ServiceReport<SOURCE> {
    message_header!(report_topic(SOURCE));
    fn validate(&self) -> Result<(), MessageError> {
        let c = Checker {
            message: if SOURCE == report_source::MPC {
                "MpcReport"
            } else {
                "AgentReport"
            },
        };
        c.sim_time(self.sim_time_s)?;
        c.int("agent_fallbacks", self.agent_fallbacks, 0, self.steps)?;
        c.int("mpc_fallbacks", self.mpc_fallbacks, 0, self.steps)?;
        c.int("safe_stops", self.safe_stops, 0, self.steps)?;
        c.flags("flags", self.flags, Self::FLAGS_KNOWN)?;
        c.hop("hop", &self.hop)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn payloads_have_no_implicit_padding() {
        // Sum of field sizes equals the struct size: the layout is fully explicit.
        assert_eq!(std::mem::size_of::<PlantState>(), 288);
        assert_eq!(std::mem::size_of::<AgentAction>(), 96);
        assert_eq!(std::mem::size_of::<MpcPlan>(), 592);
        assert_eq!(std::mem::size_of::<Command>(), 136);
        assert_eq!(std::mem::size_of::<EpisodeControl>(), 80);
        assert_eq!(std::mem::size_of::<RunSummary>(), 512);
        assert_eq!(std::mem::size_of::<MpcReport>(), 104);
        assert_eq!(std::mem::size_of::<AgentReport>(), 104);
    }

    #[test]
    fn scenario_names_round_trip_and_reject_bad_bytes() {
        let bytes = scenario_name_bytes("T3_V").unwrap();
        assert_eq!(scenario_name_str(&bytes), Ok("T3_V"));
        assert!(scenario_name_bytes(&"x".repeat(32)).is_err());
        assert!(scenario_name_bytes("a b").is_err());
        let mut bad = bytes;
        bad[10] = b'x';
        assert!(scenario_name_str(&bad).is_err());
        assert!(scenario_name_str(&[b'a'; SCENARIO_NAME_LEN]).is_err());
    }

    #[test]
    fn wire_enums_round_trip() {
        for c in ControllerKind::ALL {
            assert_eq!(ControllerKind::try_from(c.to_wire()), Ok(c));
        }
        assert_eq!(EpisodeCommand::try_from(0), Err(0));
        assert_eq!(Stage::ALL.len(), STAGE_COUNT);
    }

    #[test]
    fn summary_takes_percentiles_from_a_histogram() {
        let mut h = hdrhistogram::Histogram::<u64>::new_with_bounds(1, 1_000_000_000, 3).unwrap();
        for v in 1..=10_000u64 {
            h.record(v * 1000).unwrap();
        }
        let mut summary = RunSummary {
            steps: 10_000,
            controller: ControllerKind::Ac3Mpc.to_wire(),
            scenario: scenario_name_bytes("T3_V").unwrap(),
            ..Default::default()
        };
        summary.record_latency(Stage::EndToEnd, &h);
        let row = summary.latency_ns[Stage::EndToEnd as usize];
        // hdrhistogram keeps 3 significant digits: p50 of 1..10000 µs is 5000 µs within 0.1 %.
        assert!(row[0].abs_diff(5_000_000) <= 5_000, "{row:?}");
        assert_eq!(row[5], h.max());
        assert!(row.windows(2).all(|w| w[0] <= w[1]));
        assert_eq!(summary.latency_count[Stage::EndToEnd as usize], 10_000);
        summary.validate().unwrap();
    }

    #[test]
    fn errors_name_the_field_and_index() {
        let mut s = PlantState::default();
        s.ref_speed_horizon_mps[3] = f64::NAN;
        let e = s.validate().unwrap_err();
        assert_eq!(
            e.to_string(),
            "PlantState.ref_speed_horizon_mps[3] = NaN is not a finite number"
        );
        let mut p = MpcPlan::default();
        p.u_mpc[1] = 50.0;
        let e = p.validate().unwrap_err();
        assert_eq!(e.field().index, Some(1), "{e}");
    }
}
