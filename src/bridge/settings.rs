//! `bridge.toml`: which topics of an instance `ac3-bridge` forwards, in which direction, and
//! which Zenoh config file it opens its session with. Validated once at start; every error
//! names the file and the field.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::config::{self, Check, ConfigError, Validate};
use crate::ipc::{MAX_HYBRID_SPIN_US, Topic};

/// Longest interval between two counter reports, s.
pub const MAX_REPORT_INTERVAL_S: f64 = 86_400.0;

/// Which way one topic crosses the bridge.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Direction {
    /// Local iceoryx2 subscriber → Zenoh publisher on `ac3/<instance>/<topic>`.
    Export,
    /// Zenoh subscriber → local iceoryx2 publisher (which notifies as the topic's own
    /// publisher does).
    Import,
}

impl Direction {
    /// The name used in `bridge.toml` and in the counters.
    pub fn as_str(self) -> &'static str {
        match self {
            Direction::Export => "export",
            Direction::Import => "import",
        }
    }
}

/// How an import hands a sample from Zenoh to the local topic.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImportHandler {
    /// Zenoh's receive task checks the sample and publishes it locally itself: no hand-off
    /// between threads, so no wake-up of the topic's thread per sample.
    #[default]
    Callback,
    /// Zenoh's receive task puts the sample in a ring (the newest 16) and the topic's own
    /// thread, woken for it, publishes it.
    Ring,
}

impl ImportHandler {
    /// The name used in `bridge.toml`.
    pub fn as_str(self) -> &'static str {
        match self {
            ImportHandler::Callback => "callback",
            ImportHandler::Ring => "ring",
        }
    }
}

/// The `[topics]` table: one optional direction per topic; an absent topic is not bridged.
#[derive(Debug, Clone, Default, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TopicDirections {
    pub plant_state: Option<Direction>,
    pub agent_action: Option<Direction>,
    pub mpc_plan: Option<Direction>,
    pub command: Option<Direction>,
    pub episode: Option<Direction>,
    pub summary: Option<Direction>,
    pub mpc_report: Option<Direction>,
    pub agent_report: Option<Direction>,
}

impl TopicDirections {
    /// The bridged topics, in pipeline order.
    pub fn bridged(&self) -> Vec<(Topic, Direction)> {
        Topic::ALL
            .into_iter()
            .filter_map(|topic| self.get(topic).map(|d| (topic, d)))
            .collect()
    }

    /// The direction of `topic`, if it is bridged.
    pub fn get(&self, topic: Topic) -> Option<Direction> {
        match topic {
            Topic::PlantState => self.plant_state,
            Topic::AgentAction => self.agent_action,
            Topic::MpcPlan => self.mpc_plan,
            Topic::Command => self.command,
            Topic::Episode => self.episode,
            Topic::Summary => self.summary,
            Topic::MpcReport => self.mpc_report,
            Topic::AgentReport => self.agent_report,
        }
    }
}

/// The contents of `bridge.toml`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BridgeSettings {
    /// The Zenoh config file (JSON5: endpoints, mode, scouting, TLS, access control), relative
    /// to the directory of `bridge.toml`. Required: the network a bridge joins is never a
    /// built-in default.
    pub zenoh_config: PathBuf,
    /// Counters are printed on stderr every this many seconds (0: only at exit). Default 0.
    #[serde(default)]
    pub report_interval_s: f64,
    /// Export topics are opened locally only once a remote subscriber matches them (a bridge
    /// whose peer is away forwards nothing, and its absence is visible to a launcher's
    /// start-up handshake); it waits at most this long, s, then opens them anyway and keeps
    /// forwarding as soon as a peer appears. Default 10.
    #[serde(default = "default_match_timeout_s")]
    pub match_timeout_s: f64,
    /// How imports hand samples from Zenoh to the local topic. Default `callback`.
    #[serde(default)]
    pub import_handler: ImportHandler,
    /// After each forwarded sample, an export of a data topic (plant_state, agent_action,
    /// mpc_plan, command) polls its local topic for the next one this long, µs, yielding the
    /// CPU between polls, before it blocks on the topic's event (the `hybrid` wait of
    /// `services.toml`). It saves the event wake-up of a sample that comes within the budget,
    /// at the price of a core kept busy for the budget after every sample. 0 (the default):
    /// block at once, as the `[wait]` mode of the services says. Ignored when that mode is
    /// `spin` (the export then spins as every subscriber of the instance does).
    #[serde(default)]
    pub export_spin_us: u64,
    /// An export of a data topic predicts when its next sample is due (the median of the last
    /// intervals, see [`super::due`]) and polls its local topic, yielding, from this long
    /// before that time to this long after it, µs; outside the window it blocks on the
    /// topic's event. It saves the event wake-up of a sample that comes in the window, at a
    /// CPU cost of at most twice this per sample (the poll ends with the sample; with 300: at
    /// most 0.6 % of a core at 10 Hz, 6 % at 100 Hz).
    /// 0: no window. Default 300. Ignored when the `[wait]` mode is `spin`.
    #[serde(default = "default_export_spin_window_us")]
    pub export_spin_window_us: u64,
    /// A forwarding thread passes through its loop at least every 50 ms, samples or not; one
    /// silent for longer than this, s, is taken as hung and the systemd watchdog keep-alive is
    /// withheld until it beats again (see [`super::heartbeat`]). Default 1 (twenty passes), at
    /// least 0.5, at most 3600.
    #[serde(default = "default_thread_stall_limit_s")]
    pub thread_stall_limit_s: f64,
    /// Direction per topic.
    pub topics: TopicDirections,
}

fn default_match_timeout_s() -> f64 {
    10.0
}

fn default_export_spin_window_us() -> u64 {
    300
}

fn default_thread_stall_limit_s() -> f64 {
    1.0
}

impl Validate for BridgeSettings {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        check.range(
            "report_interval_s",
            self.report_interval_s,
            0.0,
            MAX_REPORT_INTERVAL_S,
        )?;
        check.range("match_timeout_s", self.match_timeout_s, 0.0, 3600.0)?;
        check.range(
            "thread_stall_limit_s",
            self.thread_stall_limit_s,
            0.5,
            3600.0,
        )?;
        check.range(
            "export_spin_us",
            self.export_spin_us as f64,
            0.0,
            MAX_HYBRID_SPIN_US as f64,
        )?;
        check.range(
            "export_spin_window_us",
            self.export_spin_window_us as f64,
            0.0,
            MAX_HYBRID_SPIN_US as f64,
        )?;
        if self.zenoh_config.as_os_str().is_empty() {
            return Err(check.invalid("zenoh_config", "must name a Zenoh JSON5 config file"));
        }
        if self.topics.bridged().is_empty() {
            return Err(check.invalid(
                "topics",
                "no topic is bridged: give at least one of plant_state, agent_action, mpc_plan, \
                 command, episode, summary, mpc_report, agent_report = \"export\" | \"import\"",
            ));
        }
        Ok(())
    }
}

impl BridgeSettings {
    /// Reads and validates `path`.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        config::load_file(path)
    }

    /// The Zenoh config file, resolved against the directory of `settings_file`.
    pub fn zenoh_config_path(&self, settings_file: &Path) -> PathBuf {
        if self.zenoh_config.is_absolute() {
            return self.zenoh_config.clone();
        }
        settings_file
            .parent()
            .unwrap_or(Path::new("."))
            .join(&self.zenoh_config)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{Format, parse_str};

    fn parse(text: &str) -> Result<BridgeSettings, ConfigError> {
        parse_str(text, Path::new("bridge.toml"), Format::Toml)
    }

    /// The error of a minimal file with the one extra `line`.
    fn refused(line: &str) -> String {
        parse(&format!(
            "zenoh_config = \"z.json5\"\n{line}\n[topics]\ncommand = \"import\"\n"
        ))
        .unwrap_err()
        .to_string()
    }

    #[test]
    fn the_shipped_files_parse_with_their_topics() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
        let plant = BridgeSettings::load(&dir.join("bridge.toml")).unwrap();
        assert_eq!(
            plant.topics.bridged(),
            [
                (Topic::PlantState, Direction::Export),
                (Topic::Command, Direction::Import),
                (Topic::Episode, Direction::Export),
                (Topic::MpcReport, Direction::Import),
                (Topic::AgentReport, Direction::Import),
            ]
        );
        let controllers = BridgeSettings::load(&dir.join("bridge-controllers.toml")).unwrap();
        for (topic, direction) in plant.topics.bridged() {
            let opposite = match direction {
                Direction::Export => Direction::Import,
                Direction::Import => Direction::Export,
            };
            assert_eq!(controllers.topics.get(topic), Some(opposite), "{topic}");
        }
        for s in [&plant, &controllers] {
            assert!(s.zenoh_config_path(&dir.join("bridge.toml")).is_file());
        }
    }

    #[test]
    fn bad_files_name_the_field() {
        let e = parse("zenoh_config = \"z.json5\"\n[topics]\n").unwrap_err();
        assert!(
            e.to_string().contains("bridge.toml: topics: no topic"),
            "{e}"
        );
        let e = parse("zenoh_config = \"z.json5\"\n[topics]\ncommand = \"both\"\n").unwrap_err();
        assert!(e.to_string().contains("topics.command"), "{e}");
        let e = parse("zenoh_config = \"z.json5\"\n[topics]\nstate = \"export\"\n").unwrap_err();
        assert!(e.to_string().contains("state"), "{e}");
        let e = refused("report_interval_s = -1.0");
        assert!(e.contains("report_interval_s = -1"), "{e}");
        let ok =
            parse("zenoh_config = \"/etc/z.json5\"\n[topics]\ncommand = \"import\"\n").unwrap();
        assert_eq!(ok.match_timeout_s, 10.0);
        assert_eq!(ok.import_handler, ImportHandler::Callback);
        assert_eq!(ok.export_spin_us, 0);
        assert_eq!(ok.thread_stall_limit_s, 1.0);
        assert_eq!(ok.export_spin_window_us, 300);
        let e = refused("export_spin_window_us = 10001");
        assert!(e.contains("export_spin_window_us = 10001"), "{e}");
        let e = refused("thread_stall_limit_s = 0.1");
        assert!(e.contains("thread_stall_limit_s = 0.1"), "{e}");
        let e = refused("export_spin_us = 20000");
        assert!(e.contains("export_spin_us = 20000"), "{e}");
        let e = refused("import_handler = \"queue\"");
        assert!(e.contains("import_handler"), "{e}");
        let ring = parse(
            "zenoh_config = \"z.json5\"\nimport_handler = \"ring\"\nexport_spin_us = 500\n[topics]\ncommand = \"import\"\n",
        )
        .unwrap();
        assert_eq!(
            (ring.import_handler, ring.export_spin_us),
            (ImportHandler::Ring, 500)
        );
        assert_eq!(
            ok.zenoh_config_path(Path::new("/x/bridge.toml")),
            Path::new("/etc/z.json5")
        );
    }
}
