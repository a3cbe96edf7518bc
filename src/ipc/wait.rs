//! How a receiver waits for the next message: block on an event, busy-poll, or both.
//!
//! * `events` (default): block on the topic's iceoryx2 event listener until a notification or
//!   the deadline. Costs a wake-up (tens of µs) per hop, burns no CPU while waiting.
//! * `spin`: busy-poll the subscriber until a sample or the deadline. Lowest latency, but one
//!   core per waiting process is at 100 %: only for isolated cores (the latency harness).
//!   Publishers of a spin topic do not notify, which saves a system call per hop.
//! * `hybrid`: poll for a budget (µs), yielding the CPU between polls, then block like
//!   `events`. Catches fast answers at near-spin latency and bounds the CPU burnt on slow ones.
//!   The yield matters when there are fewer free cores than busy threads (this 2-core machine
//!   runs three services): a woken peer often lands on the waker's core, and a pure busy-poll
//!   there would starve it for the whole budget (measured: ~55 µs per hop with a 50 µs budget,
//!   ~1 µs with yielding; see `benches/ipc.rs`).
//!
//! `events` and `hybrid` endpoints can be mixed on one topic; `spin` cannot be mixed with the
//! others (its publishers do not notify). The channel layer enforces this with an attribute on
//! the topic's event service, so a mismatch fails at setup instead of as missed wake-ups.

use std::fmt;
use std::str::FromStr;
use std::time::Duration;

use serde::Deserialize;

use crate::config::{Check, ConfigError, Validate};

/// The three ways of waiting for a message.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WaitMode {
    /// Block on the iceoryx2 event listener (the default).
    #[default]
    Events,
    /// Busy-poll the subscriber.
    Spin,
    /// Spin for a budget, then block.
    Hybrid,
}

impl WaitMode {
    /// Every mode, in documentation order.
    pub const ALL: [WaitMode; 3] = [WaitMode::Events, WaitMode::Spin, WaitMode::Hybrid];

    /// The name used in configs and on the command line.
    pub const fn as_str(self) -> &'static str {
        match self {
            WaitMode::Events => "events",
            WaitMode::Spin => "spin",
            WaitMode::Hybrid => "hybrid",
        }
    }

    /// Whether publishers notify the topic's event service (every mode but `spin`).
    pub const fn notifies(self) -> bool {
        !matches!(self, WaitMode::Spin)
    }
}

impl fmt::Display for WaitMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A wait mode name that is not one of `events`, `spin`, `hybrid`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown wait mode {0:?}: expected one of events, spin, hybrid")]
pub struct UnknownWaitMode(pub String);

impl FromStr for WaitMode {
    type Err = UnknownWaitMode;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "events" => Ok(WaitMode::Events),
            "spin" => Ok(WaitMode::Spin),
            "hybrid" => Ok(WaitMode::Hybrid),
            other => Err(UnknownWaitMode(other.to_string())),
        }
    }
}

/// Default spin budget of `hybrid`, µs: longer than a spinning round trip (about 1.4 µs on the
/// reference machine) plus a fast agent or MPC step, far shorter than a control period.
pub const DEFAULT_HYBRID_SPIN_US: u64 = 50;

/// Longest accepted spin budget, µs (a full 100 Hz control period).
pub const MAX_HYBRID_SPIN_US: u64 = 10_000;

/// A wait mode and its parameters, as given in `services.toml` (`[wait]`) or on the CLI.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WaitSettings {
    /// `events`, `spin` or `hybrid`.
    #[serde(default)]
    pub mode: WaitMode,
    /// Spin budget of `hybrid` before blocking, µs. Ignored by the other modes.
    #[serde(default = "default_hybrid_spin_us")]
    pub hybrid_spin_us: u64,
}

fn default_hybrid_spin_us() -> u64 {
    DEFAULT_HYBRID_SPIN_US
}

impl Default for WaitSettings {
    fn default() -> Self {
        Self::new(WaitMode::Events)
    }
}

impl WaitSettings {
    /// `mode` with the default spin budget.
    pub const fn new(mode: WaitMode) -> Self {
        Self {
            mode,
            hybrid_spin_us: DEFAULT_HYBRID_SPIN_US,
        }
    }

    /// The spin budget as a duration (zero for `events`, unbounded for `spin`).
    pub fn spin_budget(&self) -> Duration {
        match self.mode {
            WaitMode::Events => Duration::ZERO,
            WaitMode::Spin => Duration::MAX,
            WaitMode::Hybrid => Duration::from_micros(self.hybrid_spin_us),
        }
    }
}

impl Validate for WaitSettings {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        check.int_range(
            "hybrid_spin_us",
            self.hybrid_spin_us as i64,
            0,
            MAX_HYBRID_SPIN_US as i64,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_mode_names() {
        for mode in WaitMode::ALL {
            assert_eq!(mode.as_str().parse::<WaitMode>(), Ok(mode));
        }
        let e = "busy".parse::<WaitMode>().unwrap_err();
        assert_eq!(
            e.to_string(),
            "unknown wait mode \"busy\": expected one of events, spin, hybrid"
        );
    }

    #[test]
    fn parses_mode_and_instance_from_the_command_line() {
        use clap::Parser;
        #[derive(Debug, Parser)]
        struct Args {
            #[arg(long, default_value = "events")]
            wait: WaitMode,
            #[arg(long)]
            instance: crate::ipc::InstanceName,
        }
        let args = Args::try_parse_from(["ac3", "--wait", "hybrid", "--instance", "a-1"]).unwrap();
        assert_eq!(args.wait, WaitMode::Hybrid);
        assert_eq!(args.instance.as_str(), "a-1");
        let e = Args::try_parse_from(["ac3", "--wait", "busy", "--instance", "a"]).unwrap_err();
        assert!(
            e.to_string()
                .contains("expected one of events, spin, hybrid"),
            "{e}"
        );
        let e = Args::try_parse_from(["ac3", "--instance", "A/B"]).unwrap_err();
        assert!(e.to_string().contains("[a-z0-9_-]"), "{e}");
    }

    #[test]
    fn parses_and_validates_settings_from_toml() {
        let s: WaitSettings = crate::config::parse_str(
            "mode = \"hybrid\"\nhybrid_spin_us = 20\n",
            std::path::Path::new("services.toml"),
            crate::config::Format::Toml,
        )
        .unwrap();
        assert_eq!(s.mode, WaitMode::Hybrid);
        assert_eq!(s.spin_budget(), Duration::from_micros(20));
        let d: WaitSettings = crate::config::parse_str(
            "",
            std::path::Path::new("services.toml"),
            crate::config::Format::Toml,
        )
        .unwrap();
        assert_eq!(d, WaitSettings::default());
        let e = crate::config::parse_str::<WaitSettings>(
            "mode = \"hybrid\"\nhybrid_spin_us = 20000\n",
            std::path::Path::new("services.toml"),
            crate::config::Format::Toml,
        )
        .unwrap_err();
        assert!(e.to_string().contains("hybrid_spin_us"), "{e}");
        let e = crate::config::parse_str::<WaitSettings>(
            "mode = \"busy\"\n",
            std::path::Path::new("services.toml"),
            crate::config::Format::Toml,
        )
        .unwrap_err();
        assert!(e.to_string().contains("mode"), "{e}");
    }
}
