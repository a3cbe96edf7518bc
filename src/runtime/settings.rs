//! Typed `configs/services.toml`: the loop mode, rates, per-step budgets, fallback policy,
//! wait mode and instance of the three services.
//!
//! Every key is optional; the defaults are documented on each field and in the shipped file.
//! Budgets only decide anything in realtime mode: lockstep runs in simulated time, so a
//! decision taken on the wall clock would make two runs differ. Lockstep has a liveness
//! timeout instead (a peer silent that long is treated as dead).

use std::fmt;
use std::path::Path;
use std::str::FromStr;
use std::time::Duration;

use serde::Deserialize;

use crate::config::{self, Check, ConfigError, Validate};
use crate::ipc::WaitSettings;

/// How the plant advances.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LoopMode {
    /// The plant advances only when `Command[i]` arrives: simulated time, bit-identical runs.
    #[default]
    Lockstep,
    /// The plant ticks on the wall clock with zero-order hold; budgets are enforced.
    Realtime,
}

impl LoopMode {
    /// The name used on the command line, in files and in JSON.
    pub const fn as_str(self) -> &'static str {
        match self {
            LoopMode::Lockstep => "lockstep",
            LoopMode::Realtime => "realtime",
        }
    }
}

impl fmt::Display for LoopMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// An unknown loop mode name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown mode {0:?}: expected lockstep or realtime")]
pub struct UnknownLoopMode(pub String);

impl FromStr for LoopMode {
    type Err = UnknownLoopMode;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "lockstep" => Ok(LoopMode::Lockstep),
            "realtime" => Ok(LoopMode::Realtime),
            other => Err(UnknownLoopMode(other.to_string())),
        }
    }
}

/// Per-step budgets of the realtime loop, µs, measured from the stamps of the step's messages.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Budgets {
    /// The MPC waits this long after receiving `PlantState[i]` for `AgentAction[i]`; later →
    /// MPC-only step (a_rl = 0, counted). Default 20 000 µs.
    pub agent_us: u64,
    /// Solve budget of the MPC from the moment it has its inputs; over → the shifted previous
    /// plan is applied (counted). Default 40 000 µs.
    pub mpc_us: u64,
    /// `PlantState[i]` published → `Command[i]` received by the plant; later → the plant holds
    /// the previous command (zero-order hold, counted as a deadline miss). Must be shorter than
    /// the tick period. Default 80 000 µs.
    pub e2e_us: u64,
}

impl Default for Budgets {
    fn default() -> Self {
        Self {
            agent_us: 20_000,
            mpc_us: 40_000,
            e2e_us: 80_000,
        }
    }
}

impl Budgets {
    /// The agent budget.
    pub fn agent(&self) -> Duration {
        Duration::from_micros(self.agent_us)
    }
    /// The MPC budget.
    pub fn mpc(&self) -> Duration {
        Duration::from_micros(self.mpc_us)
    }
    /// The end-to-end budget.
    pub fn e2e(&self) -> Duration {
        Duration::from_micros(self.e2e_us)
    }
}

/// What happens when budgets are missed.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FallbackPolicy {
    /// Consecutive steps with a fallback or a missed deadline before a safe stop (full brake).
    /// Default 5.
    pub consecutive_misses_to_safe_stop: u32,
    /// Lockstep liveness timeout, ms: a peer that does not answer within this is treated as
    /// dead (agent → MPC-only step; MPC → safe stop at the plant). Default 10 000 ms.
    pub lockstep_timeout_ms: u64,
    /// A safe stop brakes until the true speed is below this, m/s. Default 0.05 m/s.
    pub standstill_speed_mps: f64,
    /// At most this many braking steps in a safe stop. Default 600 (60 s at 10 Hz).
    pub max_safe_stop_steps: u32,
}

impl Default for FallbackPolicy {
    fn default() -> Self {
        Self {
            consecutive_misses_to_safe_stop: 5,
            lockstep_timeout_ms: 10_000,
            standstill_speed_mps: 0.05,
            max_safe_stop_steps: 600,
        }
    }
}

impl FallbackPolicy {
    /// The lockstep liveness timeout.
    pub fn lockstep_timeout(&self) -> Duration {
        Duration::from_millis(self.lockstep_timeout_ms)
    }
}

/// The realtime clock.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RealtimeSettings {
    /// Wall-clock tick rate, Hz. 0 (the default) means the control rate 1 / Ts, i.e. real time;
    /// another value runs the simulated plant faster or slower than real time (each tick still
    /// advances the simulation by Ts), which a HIL bridge never does.
    pub rate_hz: f64,
}

impl Default for RealtimeSettings {
    fn default() -> Self {
        Self { rate_hz: 0.0 }
    }
}

/// Real-time OS settings of one service (`[realtime_os.plant]`, `.mpc`, `.agent`), applied at
/// its start by [`crate::runtime::supervision::realtime_os`]. Every default leaves the OS alone.
#[derive(Debug, Clone, Default, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServiceOsSettings {
    /// CPUs (indices as in `/proc/cpuinfo`) the service's threads may run on; empty (the
    /// default) = wherever the OS schedules them.
    pub cpu_affinity: Vec<usize>,
    /// SCHED_FIFO priority 1..=99; 0 (the default) = the normal scheduler (SCHED_OTHER).
    pub sched_fifo_priority: u32,
    /// Lock all current and future pages in RAM (`mlockall(MCL_CURRENT | MCL_FUTURE)`), so the
    /// step path never takes a page fault. Default false.
    pub mlockall: bool,
    /// Hold a CPU wake-up latency request (Linux PM QoS, `/dev/cpu_dma_latency`) of this many
    /// µs while the service runs: idle CPUs then only enter idle states that wake within it
    /// (0 = the polling idle state, no halt). Blocked waiters (`wait.mode = "events"`) wake
    /// through an idle CPU on every hop, and on a virtual machine a halted vCPU can take tens of
    /// µs to wake. The request is machine-wide and ends with the process. Absent (the default)
    /// = leave the OS alone.
    pub cpu_wakeup_latency_us: Option<u32>,
}

impl Validate for ServiceOsSettings {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        let max = super::supervision::realtime_os::MAX_CPU_INDEX;
        for (i, &cpu) in self.cpu_affinity.iter().enumerate() {
            check.int_range(&format!("cpu_affinity[{i}]"), cpu as i64, 0, max as i64)?;
            if self.cpu_affinity[..i].contains(&cpu) {
                return Err(check.invalid(
                    &format!("cpu_affinity[{i}]"),
                    format!("CPU {cpu} is listed twice"),
                ));
            }
        }
        check.int_range(
            "sched_fifo_priority",
            i64::from(self.sched_fifo_priority),
            0,
            i64::from(super::supervision::realtime_os::MAX_FIFO_PRIORITY),
        )?;
        if let Some(us) = self.cpu_wakeup_latency_us {
            check.int_range(
                "cpu_wakeup_latency_us",
                i64::from(us),
                0,
                i64::from(super::supervision::realtime_os::MAX_CPU_WAKEUP_LATENCY_US),
            )?;
        }
        Ok(())
    }
}

/// `[realtime_os]`: one [`ServiceOsSettings`] per service.
#[derive(Debug, Clone, Default, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RealtimeOsSettings {
    pub plant: ServiceOsSettings,
    pub mpc: ServiceOsSettings,
    pub agent: ServiceOsSettings,
}

impl Validate for RealtimeOsSettings {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        self.plant.validate(&check.nested("plant"))?;
        self.mpc.validate(&check.nested("mpc"))?;
        self.agent.validate(&check.nested("agent"))
    }
}

/// The whole `services.toml`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServicesSettings {
    /// Instance name, the `ac3/<instance>/…` prefix of every service. Default `default`.
    pub instance: String,
    /// Loop mode. Default lockstep.
    pub mode: LoopMode,
    pub realtime: RealtimeSettings,
    pub budgets: Budgets,
    pub fallback: FallbackPolicy,
    pub wait: WaitSettings,
    /// Seconds `ac3 run` waits for the services to subscribe before giving up. Default 20 s.
    pub startup_timeout_s: f64,
    /// CPU affinity, SCHED_FIFO priority and mlockall per service (all off by default).
    pub realtime_os: RealtimeOsSettings,
    /// Whether the MPC service runs the RTI preparation of the next step (linearisation around
    /// the shifted plan) right after it sends a command, while it waits for the next state.
    /// `false` leaves the same work inside the next step's solve, on the critical path: the
    /// trajectory is bit for bit the same, only the `mpc_solve` stage grows. Default true.
    pub mpc_prepare_ahead: bool,
}

impl Default for ServicesSettings {
    fn default() -> Self {
        Self {
            instance: "default".into(),
            mode: LoopMode::Lockstep,
            realtime: RealtimeSettings::default(),
            budgets: Budgets::default(),
            fallback: FallbackPolicy::default(),
            wait: WaitSettings::default(),
            startup_timeout_s: 20.0,
            realtime_os: RealtimeOsSettings::default(),
            mpc_prepare_ahead: true,
        }
    }
}

impl Validate for ServicesSettings {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        crate::ipc::InstanceName::new(&self.instance)
            .map_err(|e| check.invalid("instance", e.to_string()))?;
        let rt = check.nested("realtime");
        if self.realtime.rate_hz != 0.0 {
            rt.range("rate_hz", self.realtime.rate_hz, 0.1, 10_000.0)?;
        }
        let b = check.nested("budgets");
        let us = |c: &Check<'_>, name: &str, v: u64| c.int_range(name, v as i64, 1, 10_000_000);
        us(&b, "agent_us", self.budgets.agent_us)?;
        us(&b, "mpc_us", self.budgets.mpc_us)?;
        us(&b, "e2e_us", self.budgets.e2e_us)?;
        let f = check.nested("fallback");
        f.int_range(
            "consecutive_misses_to_safe_stop",
            i64::from(self.fallback.consecutive_misses_to_safe_stop),
            1,
            1_000_000,
        )?;
        f.int_range(
            "lockstep_timeout_ms",
            self.fallback.lockstep_timeout_ms as i64,
            10,
            3_600_000,
        )?;
        f.range(
            "standstill_speed_mps",
            self.fallback.standstill_speed_mps,
            0.0,
            5.0,
        )?;
        f.int_range(
            "max_safe_stop_steps",
            i64::from(self.fallback.max_safe_stop_steps),
            1,
            1_000_000,
        )?;
        self.wait.validate(&check.nested("wait"))?;
        self.realtime_os.validate(&check.nested("realtime_os"))?;
        check.range("startup_timeout_s", self.startup_timeout_s, 0.1, 3600.0)
    }
}

impl ServicesSettings {
    /// Loads and validates `path`.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        config::load_file(path)
    }

    /// Checks what must agree with the control period Ts [s]: the realtime tick and the
    /// end-to-end budget (which must fit in one tick).
    pub fn check_against_period(&self, path: &Path, ts_s: f64) -> Result<(), ConfigError> {
        let check = Check::new(path);
        let period = self.tick_period(ts_s);
        if self.budgets.e2e() >= period {
            return Err(check.nested("budgets").invalid(
                "e2e_us",
                format!(
                    "{} µs must be shorter than the realtime tick period {} µs",
                    self.budgets.e2e_us,
                    period.as_micros()
                ),
            ));
        }
        Ok(())
    }

    /// The realtime tick period for control period Ts [s].
    pub fn tick_period(&self, ts_s: f64) -> Duration {
        if self.realtime.rate_hz > 0.0 {
            Duration::from_secs_f64(1.0 / self.realtime.rate_hz)
        } else {
            Duration::from_secs_f64(ts_s)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<ServicesSettings, ConfigError> {
        config::parse_str(text, Path::new("services.toml"), config::Format::Toml)
    }

    #[test]
    fn shipped_file_parses() {
        let s = parse(include_str!("../../configs/services.toml")).unwrap();
        s.check_against_period(Path::new("services.toml"), 0.1)
            .unwrap();
        assert_eq!(s.tick_period(0.1), Duration::from_millis(100));
    }

    #[test]
    fn bad_values_name_the_field() {
        let e = parse("[budgets]\nagent_us = 0\n").unwrap_err().to_string();
        assert!(e.contains("budgets.agent_us"), "{e}");
        let e = parse("mode = \"fast\"\n").unwrap_err().to_string();
        assert!(e.contains("mode"), "{e}");
        let e = parse("[budgets]\nfoo = 1\n").unwrap_err().to_string();
        assert!(e.contains("foo"), "{e}");
        let s = parse("[realtime]\nrate_hz = 20.0\n[budgets]\ne2e_us = 60000\n").unwrap();
        let e = s
            .check_against_period(Path::new("services.toml"), 0.1)
            .unwrap_err()
            .to_string();
        assert!(e.contains("budgets.e2e_us"), "{e}");
    }

    #[test]
    fn realtime_os_settings_parse_and_are_bounded() {
        let shipped = parse(include_str!("../../configs/services.toml")).unwrap();
        assert_eq!(shipped.realtime_os, RealtimeOsSettings::default());
        let s = parse(
            "[realtime_os.mpc]\ncpu_affinity = [1]\nsched_fifo_priority = 80\nmlockall = true\n",
        )
        .unwrap();
        assert_eq!(s.realtime_os.mpc.cpu_affinity, vec![1]);
        assert_eq!(s.realtime_os.mpc.sched_fifo_priority, 80);
        assert!(s.realtime_os.mpc.mlockall);
        assert_eq!(s.realtime_os.mpc.cpu_wakeup_latency_us, None);
        assert_eq!(s.realtime_os.plant, ServiceOsSettings::default());
        let s = parse("[realtime_os.plant]\ncpu_wakeup_latency_us = 0\n").unwrap();
        assert_eq!(s.realtime_os.plant.cpu_wakeup_latency_us, Some(0));
        let e = parse("[realtime_os.mpc]\ncpu_wakeup_latency_us = 2000000\n")
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "services.toml: realtime_os.mpc.cpu_wakeup_latency_us = 2000000 is out of range: \
             must be in [0, 1000000]"
        );
        let e = parse("[realtime_os.plant]\nsched_fifo_priority = 100\n")
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "services.toml: realtime_os.plant.sched_fifo_priority = 100 is out of range: \
             must be in [0, 99]"
        );
        let e = parse("[realtime_os.agent]\ncpu_affinity = [0, 5000]\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("realtime_os.agent.cpu_affinity[1] = 5000"),
            "{e}"
        );
        let e = parse("[realtime_os.agent]\ncpu_affinity = [1, 1]\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("realtime_os.agent.cpu_affinity[1]: CPU 1 is listed twice"),
            "{e}"
        );
        let e = parse("[realtime_os.agent]\npriority = 1\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("priority"), "{e}");
        let e = parse("[realtime_os.bridge]\nmlockall = true\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("bridge"), "{e}");
    }
}
