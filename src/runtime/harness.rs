//! The latency harness behind `ac3 bench`: where every microsecond of a control step goes, per
//! stage and end to end, on the three services or in one process.
//!
//! **Services** ([`run_services`]): the three service binaries run through
//! [`launcher::Session`], episodes back to back until the requested number of steps is
//! recorded. The plant measures every stage of every step from the `Command`'s hop stamps
//! into pre-sized histograms (no allocation on the step) and, at each episode's end, writes the
//! raw histograms to a private directory (`ac3-plant --hdr-out DIR`); the harness merges them.
//!
//! **In-process** ([`run_in_process`]): the same control step (the agent stage, the MPC
//! stage, the command composition and the plant, in `episode::closed_loop::ControlStep`'s
//! order) in this process, with no IPC. It isolates what the framework costs: the hop stages are
//! absent, `agent_compute` and `mpc_solve` are the two compute parts and `e2e` is "state
//! available → command ready", the same span as the services' "state published → command
//! received". The plant's physics step comes after the command and is outside every stage, as
//! in the services. Stamps are `CLOCK_MONOTONIC` in both.
//!
//! **Realtime** runs tick at the requested rate (the plant on an iceoryx2 WaitSet interval; the
//! in-process loop on the same [`ipc::run_periodic`]) and correct `e2e` for coordinated
//! omission with HdrHistogram's `record_correct` semantics, the tick period being the expected
//! interval (applied per episode with `Histogram::clone_correct`, which is `record_correct`
//! applied to every recorded value). A command the plant did not get within its budget has no
//! latency sample at all; such steps are counted in `deadline_misses`, and stalls of the plant
//! itself show in the `tick_interval` histogram.
//!
//! **OS probe** (realtime runs, [`super::os_probe`]): while the control steps run, one thread
//! per CPU of this process sleeps to absolute 1 ms deadlines and records how late it wakes
//! (`os_wakeup`); a wake-up later than the stall threshold (half the tick by default) is a
//! stall of the machine. Every deadline-missed step's span (the plant's miss windows, or the
//! in-process step's) that overlaps a stall is counted in `deadline_misses_during_os_stalls`:
//! those misses coincided with the machine not running a runnable thread; the others are the
//! pipeline's (or a stall the probe did not see).
//!
//! Budgets: a realtime run at a rate whose tick is shorter than `budgets.e2e_us` scales the
//! three budgets of `services.toml` by one factor so that `e2e_us` is 90 % of the tick (the
//! services are given a private copy of the config directory with that `services.toml`).

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use hdrhistogram::Histogram;
use hdrhistogram::serialization::V2DeflateSerializer;
use hdrhistogram::serialization::interval_log::IntervalLogWriterBuilder;
use indicatif::{ProgressBar, ProgressStyle};

use crate::config::{self, Check};
use crate::control::command::CommandParts;
use crate::control::{AgentOutput, AgentStage, ControllerKind, Timing};
use crate::episode::{ControlStep, Episode, Setup};
use crate::eval::scenario::Scenario;
use crate::eval::trajectory_hash::TrajectoryHash;
use crate::ipc::{self, InstanceName, PERCENTILES, RunStatus, Stage, WaitMode};
use crate::rl::checkpoint::Checkpoint;

use super::error::RuntimeError;
use super::latency::{
    MissWindows, StageHistograms, TICK_INTERVAL, episode_file_name, miss_file_name, new_histogram,
};
use super::launcher::{self, LaunchSpec};
use super::os_probe::{self, OsProbe, ProbeSettings};
use super::service::{ServiceArgs, ServiceOptions};
use super::settings::{LoopMode, ServicesSettings};
use super::signal::{stop_flag, stop_requested};

/// Share of the tick given to `budgets.e2e_us` when the configured budgets do not fit the tick.
pub const SCALED_E2E_SHARE: f64 = 0.9;

/// Runs shorter than this many steps show no progress bar.
pub const PROGRESS_MIN_STEPS: u64 = 500;

/// Name of the OS probe's wake-up overshoot in reports and logs.
pub const OS_WAKEUP: &str = "os_wakeup";

/// The OS probe of a realtime run (see [`super::os_probe`]); unset fields take the defaults.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OsProbeSpec {
    /// Run the probe (realtime only; default true).
    pub enabled: bool,
    /// Probe period (default [`os_probe::DEFAULT_PERIOD`], 1 ms).
    pub period: Option<Duration>,
    /// Stall threshold (default half the tick).
    pub stall_threshold: Option<Duration>,
    /// SCHED_FIFO priority of the probe threads (0 = normal scheduler, the default).
    pub fifo_priority: u32,
}

impl Default for OsProbeSpec {
    fn default() -> Self {
        Self {
            enabled: true,
            period: None,
            stall_threshold: None,
            fifo_priority: 0,
        }
    }
}

impl OsProbeSpec {
    fn customised(&self) -> bool {
        self.period.is_some() || self.stall_threshold.is_some() || self.fifo_priority > 0
    }
}

/// What to measure.
#[derive(Debug, Clone)]
pub struct BenchSpec {
    /// The config directory (`services.toml` and the control configs).
    pub config_dir: PathBuf,
    /// lockstep (as fast as the loop runs) or realtime (ticking at the rate).
    pub mode: LoopMode,
    /// Realtime tick rate [Hz] (default: `services.toml` `realtime.rate_hz`, 0 = 1 / Ts).
    pub rate_hz: Option<f64>,
    /// How the services wait (default: `services.toml` `[wait]`); unused in-process.
    pub wait: Option<WaitMode>,
    /// Record at least this many control steps (whole episodes).
    pub steps: u64,
    pub scenario: String,
    pub controller: ControllerKind,
    /// Policy of the learnt controllers (default: the shipped `final` checkpoint).
    pub checkpoint: Option<PathBuf>,
    /// iceoryx2 resource prefix of the services (default: iceoryx2's).
    pub iox_prefix: Option<String>,
    /// Show a progress bar on stderr (long runs only).
    pub progress: bool,
    /// The OS wake-up latency probe (realtime runs).
    pub os_probe: OsProbeSpec,
}

/// Where the control step ran.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Target {
    /// The three service processes over iceoryx2.
    Services,
    /// One process, no IPC.
    InProcess,
}

impl Target {
    /// The name used in reports.
    pub const fn as_str(self) -> &'static str {
        match self {
            Target::Services => "services",
            Target::InProcess => "in_process",
        }
    }
}

/// The configs of a bench run, resolved and cross-checked once.
#[derive(Debug, Clone)]
pub struct Prepared {
    /// The effective `services.toml` (rate and, if needed, scaled budgets applied).
    pub settings: ServicesSettings,
    /// Its text, for the services' private config directory.
    pub services_toml: String,
    pub setup: Setup,
    pub scenario: Scenario,
    /// The checkpoint the agent uses (learnt controllers).
    pub checkpoint: Option<PathBuf>,
    /// Realtime tick period (None in lockstep).
    pub period: Option<Duration>,
    /// The OS probe's settings (None: lockstep, or disabled).
    pub os_probe: Option<ProbeSettings>,
    /// What was changed from the config directory's files, one line each.
    pub notes: Vec<String>,
}

/// Loads and checks everything a run needs; bad input is [`RuntimeError::Config`] or
/// [`RuntimeError::Usage`] (exit 2).
pub fn prepare(spec: &BenchSpec) -> Result<Prepared, RuntimeError> {
    if spec.steps == 0 {
        return Err(RuntimeError::Usage("--steps must be at least 1".into()));
    }
    if spec.rate_hz.is_some() && spec.mode != LoopMode::Realtime {
        return Err(RuntimeError::Usage(
            "--rate-hz needs --mode realtime (lockstep runs as fast as the loop goes)".into(),
        ));
    }
    if let Some(rate) = spec.rate_hz
        && !(0.1..=10_000.0).contains(&rate)
    {
        return Err(RuntimeError::Usage(format!(
            "--rate-hz {rate} is out of range: must be in [0.1, 10000]"
        )));
    }
    if spec.mode != LoopMode::Realtime && spec.os_probe.customised() {
        return Err(RuntimeError::Usage(
            "the OS probe options need --mode realtime (lockstep has no deadlines)".into(),
        ));
    }
    let path = spec.config_dir.join("services.toml");
    let configured = ServicesSettings::load(&path)?;
    let setup = Setup::load(&spec.config_dir)?;
    let scenario = setup
        .scenarios
        .get(&spec.scenario)
        .ok_or_else(|| {
            RuntimeError::Usage(format!(
                "unknown scenario `{}`; known: {}",
                spec.scenario,
                setup.scenarios.names().join(", ")
            ))
        })?
        .clone();
    let text = std::fs::read_to_string(&path).map_err(|source| config::ConfigError::Io {
        file: path.clone(),
        source,
    })?;
    let mut table: toml::Table = text
        .parse()
        .map_err(|e: toml::de::Error| RuntimeError::Failed(format!("{}: {e}", path.display())))?;
    let mut notes = Vec::new();
    let ts = setup.control_period_s();
    let period = match spec.mode {
        LoopMode::Lockstep => None,
        LoopMode::Realtime => {
            let rate = spec
                .rate_hz
                .unwrap_or(if configured.realtime.rate_hz > 0.0 {
                    configured.realtime.rate_hz
                } else {
                    1.0 / ts
                });
            sub_table(&mut table, "realtime").insert("rate_hz".into(), toml::Value::Float(rate));
            let period = Duration::from_secs_f64(1.0 / rate);
            let b = configured.budgets;
            if b.e2e() >= period {
                let factor = SCALED_E2E_SHARE * period.as_secs_f64() * 1e6 / b.e2e_us as f64;
                let scale = |us: u64| ((us as f64 * factor).floor() as i64).max(1);
                let budgets = sub_table(&mut table, "budgets");
                for (key, us) in [
                    ("agent_us", b.agent_us),
                    ("mpc_us", b.mpc_us),
                    ("e2e_us", b.e2e_us),
                ] {
                    budgets.insert(key.into(), toml::Value::Integer(scale(us)));
                }
                notes.push(format!(
                    "budgets scaled by {factor:.4} to fit the {} µs tick: agent {} µs, mpc {} µs, \
                     e2e {} µs",
                    period.as_micros(),
                    scale(b.agent_us),
                    scale(b.mpc_us),
                    scale(b.e2e_us)
                ));
            }
            Some(period)
        }
    };
    table.insert(
        "mode".into(),
        toml::Value::String(spec.mode.as_str().into()),
    );
    let services_toml = toml::to_string(&table)
        .map_err(|e| RuntimeError::Failed(format!("{}: {e}", path.display())))?;
    let settings: ServicesSettings =
        config::parse_str(&services_toml, &path, config::Format::Toml)?;
    settings.check_against_period(&path, ts)?;
    if setup.mpc.horizon != ipc::MPC_HORIZON {
        return Err(RuntimeError::Config(
            Check::new(&spec.config_dir.join("mpc.toml")).invalid(
                "horizon",
                format!(
                    "{} must equal the messages' horizon {}",
                    setup.mpc.horizon,
                    ipc::MPC_HORIZON
                ),
            ),
        ));
    }
    let checkpoint =
        super::agent_loop::resolve_checkpoint(&setup, spec.controller, spec.checkpoint.as_deref())?;
    let os_probe = match period {
        Some(tick) if spec.os_probe.enabled => {
            let mut p = ProbeSettings::for_tick(tick);
            p.period = spec.os_probe.period.unwrap_or(p.period);
            p.stall_threshold = spec.os_probe.stall_threshold.unwrap_or(p.stall_threshold);
            p.fifo_priority = spec.os_probe.fifo_priority;
            p.check()?;
            Some(p)
        }
        _ => None,
    };
    Ok(Prepared {
        settings,
        services_toml,
        setup,
        scenario,
        checkpoint,
        period,
        os_probe,
        notes,
    })
}

fn sub_table<'t>(table: &'t mut toml::Table, key: &str) -> &'t mut toml::Table {
    let entry = table
        .entry(key.to_string())
        .or_insert_with(|| toml::Value::Table(toml::Table::new()));
    if !entry.is_table() {
        *entry = toml::Value::Table(toml::Table::new());
    }
    entry.as_table_mut().expect("made a table above")
}

/// Fallbacks over a run (from the commands' flags).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Fallbacks {
    /// MPC-only steps.
    pub agent: u64,
    /// Shifted-plan steps.
    pub mpc: u64,
    /// Safe-stop commands.
    pub safe_stop: u64,
}

/// One episode's histograms and wall-clock span (an interval of the HdrHistogram logs).
#[derive(Debug, Clone)]
pub struct Interval {
    pub start: SystemTime,
    pub duration: Duration,
    pub histograms: StageHistograms,
    /// The OS probe's wake-up overshoot during the episode, ns (None without a probe).
    pub os_wakeup: Option<Histogram<u64>>,
}

/// What the OS probe saw during a run's episodes.
#[derive(Debug, Clone)]
pub struct OsProbeReport {
    pub settings: ProbeSettings,
    /// The CPUs probed, one thread each.
    pub cpus: Vec<usize>,
    /// Wake-up overshoot over the episodes, every CPU merged, ns.
    pub overshoot: Histogram<u64>,
    /// Stalls (overshoot above the threshold) overlapping an episode.
    pub stalls: u64,
    /// The longest of them, ns (0 without stalls).
    pub longest_stall_ns: u64,
    /// Stalls not kept (beyond the per-CPU bound); not in `stalls`.
    pub stalls_dropped: u64,
    /// Deadline misses whose step span overlaps a stall.
    pub deadline_misses_during_os_stalls: u64,
    /// Deadline misses with a known span (all of them unless an episode had more than
    /// `latency::MAX_MISS_WINDOWS`).
    pub deadline_misses_with_window: u64,
    /// Probe settings the OS refused, one line each.
    pub warnings: Vec<String>,
}

/// Collects, over a run, what the OS probe is intersected with: the episodes' spans and the
/// deadline-missed steps' spans (CLOCK_MONOTONIC, ns).
struct ProbeRun {
    probe: OsProbe,
    episodes: Vec<[u64; 2]>,
    misses: Vec<[u64; 2]>,
    episode_start_ns: u64,
}

impl ProbeRun {
    fn start(settings: Option<&ProbeSettings>) -> Result<Option<Self>, RuntimeError> {
        settings
            .map(|s| {
                Ok(Self {
                    probe: OsProbe::start(s)?,
                    episodes: Vec::new(),
                    misses: Vec::new(),
                    episode_start_ns: 0,
                })
            })
            .transpose()
    }

    fn begin_episode(&mut self) {
        self.probe.begin_interval();
        self.episode_start_ns = ipc::monotonic_ns();
    }

    /// The episode's overshoot histogram; `misses` are its missed steps' spans.
    fn end_episode(&mut self, misses: &MissWindows) -> Histogram<u64> {
        self.episodes
            .push([self.episode_start_ns, ipc::monotonic_ns()]);
        self.misses.extend_from_slice(misses.windows());
        self.probe.end_interval()
    }

    fn finish(self, intervals: &[Interval]) -> OsProbeReport {
        let record = self.probe.finish();
        let in_episodes: Vec<_> = record
            .stalls
            .iter()
            .filter(|s| self.episodes.iter().any(|[a, b]| s.overlaps(*a, *b)))
            .collect();
        let mut overshoot = new_histogram();
        for h in intervals.iter().filter_map(|i| i.os_wakeup.as_ref()) {
            overshoot.add(h).expect("histograms share their bounds");
        }
        OsProbeReport {
            settings: record.settings.clone(),
            cpus: record.cpus.clone(),
            overshoot,
            stalls: in_episodes.len() as u64,
            longest_stall_ns: in_episodes
                .iter()
                .map(|s| s.overshoot_ns())
                .max()
                .unwrap_or(0),
            stalls_dropped: record.stalls_dropped,
            deadline_misses_during_os_stalls: self
                .misses
                .iter()
                .filter(|[a, b]| os_probe::any_overlaps(&record.stalls, *a, *b))
                .count() as u64,
            deadline_misses_with_window: self.misses.len() as u64,
            warnings: record.warnings,
        }
    }
}

/// The coordinated-omission correction applied to `e2e` in realtime runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoCorrection {
    /// The expected interval: the tick period, ns.
    pub expected_interval_ns: u64,
    /// Samples the correction added.
    pub synthetic_samples: u64,
}

/// What a bench run measured.
#[derive(Debug, Clone)]
pub struct BenchReport {
    pub target: Target,
    pub mode: LoopMode,
    /// The services' wait mode (None in-process).
    pub wait: Option<WaitMode>,
    /// The realtime tick rate, Hz (None in lockstep).
    pub rate_hz: Option<f64>,
    pub controller: ControllerKind,
    pub scenario: String,
    /// Control steps recorded.
    pub steps: u64,
    pub episodes: u64,
    /// Episodes that ended otherwise than completed (safe stop, stopped).
    pub incomplete_episodes: u64,
    pub deadline_misses: u64,
    pub fallbacks: Fallbacks,
    /// The effective budgets, µs: agent, mpc, e2e.
    pub budgets_us: [u64; 3],
    /// Every episode merged (e2e corrected in realtime).
    pub histograms: StageHistograms,
    /// Per episode, for the interval logs.
    pub intervals: Vec<Interval>,
    pub co_correction: Option<CoCorrection>,
    /// Wall time of the whole measurement, s.
    pub wall_s: f64,
    /// The host's 1-minute load average at the start and the end of the measurement
    /// (`/proc/loadavg`; None where unavailable): context for the tails on a shared machine.
    pub load_average: Option<(f64, f64)>,
    /// The OS probe (realtime runs unless disabled).
    pub os_probe: Option<OsProbeReport>,
    pub notes: Vec<String>,
}

/// The stages with samples, in report order (the six stages, then `tick_interval`).
pub fn reported_stages(h: &StageHistograms) -> Vec<(&'static str, &Histogram<u64>)> {
    let mut out: Vec<(&'static str, &Histogram<u64>)> = Stage::ALL
        .iter()
        .map(|s| (s.name(), h.stage(*s)))
        .filter(|(_, h)| !h.is_empty())
        .collect();
    if !h.tick_interval().is_empty() {
        out.push((TICK_INTERVAL, h.tick_interval()));
    }
    out
}

fn us(ns: u64) -> f64 {
    (ns as f64 / 1000.0 * 1000.0).round() / 1000.0
}

fn percentile_ns(h: &Histogram<u64>, p: f64) -> u64 {
    if p >= 100.0 {
        h.max()
    } else {
        h.value_at_percentile(p)
    }
}

impl BenchReport {
    /// `e2e` at percentile `p` (100 = max), µs; None without samples.
    pub fn e2e_us(&self, p: f64) -> Option<f64> {
        let h = self.histograms.stage(Stage::EndToEnd);
        (!h.is_empty()).then(|| us(percentile_ns(h, p)))
    }

    /// The JSON summary (schema in `docs/latency.md`).
    pub fn to_json(&self) -> serde_json::Value {
        let percentiles = |h: &Histogram<u64>| {
            serde_json::json!({
                "count": h.len(),
                "p50_us": us(percentile_ns(h, 50.0)),
                "p90_us": us(percentile_ns(h, 90.0)),
                "p99_us": us(percentile_ns(h, 99.0)),
                "p999_us": us(percentile_ns(h, 99.9)),
                "p9999_us": us(percentile_ns(h, 99.99)),
                "max_us": us(h.max()),
            })
        };
        let mut stages = serde_json::Map::new();
        for (name, h) in reported_stages(&self.histograms) {
            stages.insert(name.into(), percentiles(h));
        }
        if let Some(p) = &self.os_probe {
            stages.insert(OS_WAKEUP.into(), percentiles(&p.overshoot));
        }
        serde_json::json!({
            "target": self.target.as_str(),
            "steps": self.steps,
            "episodes": self.episodes,
            "incomplete_episodes": self.incomplete_episodes,
            "rate_hz": self.rate_hz,
            "mode": self.mode.as_str(),
            "wait": self.wait.map_or("none", WaitMode::as_str),
            "controller": self.controller.name(),
            "scenario": self.scenario,
            "stages": stages,
            "deadline_misses": self.deadline_misses,
            "fallbacks": {
                "agent": self.fallbacks.agent,
                "mpc": self.fallbacks.mpc,
                "safe_stop": self.fallbacks.safe_stop,
            },
            "budgets_us": {
                "agent": self.budgets_us[0],
                "mpc": self.budgets_us[1],
                "e2e": self.budgets_us[2],
            },
            "coordinated_omission": self.co_correction.map(|c| serde_json::json!({
                "method": "record_correct",
                "expected_interval_us": us(c.expected_interval_ns),
                "synthetic_samples": c.synthetic_samples,
            })),
            "wall_s": (self.wall_s * 1000.0).round() / 1000.0,
            "load_average": self.load_average.map(|(a, b)| [a, b]),
            "deadline_misses_during_os_stalls": self
                .os_probe
                .as_ref()
                .map(|p| p.deadline_misses_during_os_stalls),
            "os_probe": self.os_probe.as_ref().map(|p| serde_json::json!({
                "period_us": us(p.settings.period.as_nanos() as u64),
                "stall_threshold_us": us(p.settings.stall_threshold.as_nanos() as u64),
                "sched_fifo_priority": p.settings.fifo_priority,
                "cpus": p.cpus,
                "wakeups": p.overshoot.len(),
                "stalls": p.stalls,
                "longest_stall_us": us(p.longest_stall_ns),
                "stalls_dropped": p.stalls_dropped,
                "deadline_misses_with_window": p.deadline_misses_with_window,
            })),
        })
    }

    /// The human-readable table.
    pub fn text(&self) -> String {
        let mut out = format!(
            "ac3 bench: {} with {}, {} ({}{}{}): {} steps in {} episode{}, {:.1} s\n",
            self.scenario,
            self.controller.label(),
            match self.target {
                Target::Services => "services",
                Target::InProcess => "in-process",
            },
            self.mode,
            self.rate_hz.map_or(String::new(), |r| format!(" {r} Hz")),
            self.wait.map_or(String::new(), |w| format!(", wait {w}")),
            self.steps,
            self.episodes,
            if self.episodes == 1 { "" } else { "s" },
            self.wall_s
        );
        for note in &self.notes {
            out += &format!("  note: {note}\n");
        }
        if let Some((a, b)) = self.load_average {
            out +=
                &format!("  host load        {a:.2} at start, {b:.2} at end (1-minute average)\n");
        }
        out += "  stage (µs)          count       p50       p90       p99     p99.9    p99.99       max\n";
        let row = |name: &str, h: &Histogram<u64>| {
            let mut line = format!("  {name:<16}{:>9}", h.len());
            for p in PERCENTILES {
                line += &format!(" {:>9.1}", us(percentile_ns(h, p)));
            }
            line + "\n"
        };
        for (name, h) in reported_stages(&self.histograms) {
            out += &row(name, h);
        }
        if let Some(p) = &self.os_probe {
            out += &row(OS_WAKEUP, &p.overshoot);
        }
        if let Some(c) = self.co_correction {
            out += &format!(
                "  e2e corrected for coordinated omission (record_correct, expected interval \
                 {:.0} µs): {} synthetic samples\n",
                us(c.expected_interval_ns),
                c.synthetic_samples
            );
        }
        out += &format!(
            "  deadline misses  {} (e2e budget {} µs{})\n",
            self.deadline_misses,
            self.budgets_us[2],
            if self.mode == LoopMode::Lockstep {
                ", not enforced in lockstep"
            } else {
                ""
            }
        );
        if let Some(p) = &self.os_probe {
            let cpus: Vec<String> = p.cpus.iter().map(usize::to_string).collect();
            out += &format!(
                "  os probe         {} µs sleeps on CPU {} ({}): {} stalls > {:.0} µs{}\n",
                p.settings.period.as_micros(),
                cpus.join(", "),
                match p.settings.fifo_priority {
                    0 => "normal scheduler".to_string(),
                    n => format!("SCHED_FIFO {n}"),
                },
                p.stalls,
                us(p.settings.stall_threshold.as_nanos() as u64),
                if p.stalls > 0 {
                    format!(" (longest {:.1} µs)", us(p.longest_stall_ns))
                } else {
                    String::new()
                }
            );
            out += &format!(
                "  misses in stalls {} of {} deadline misses coincided with an OS stall\n",
                p.deadline_misses_during_os_stalls, self.deadline_misses
            );
            for w in &p.warnings {
                out += &format!("  warning: {w}\n");
            }
        }
        out += &format!(
            "  fallbacks        agent {}, mpc {}, safe stop {}\n",
            self.fallbacks.agent, self.fallbacks.mpc, self.fallbacks.safe_stop
        );
        if self.incomplete_episodes > 0 {
            out += &format!(
                "  incomplete       {} episodes ended before the course's end\n",
                self.incomplete_episodes
            );
        }
        out
    }

    /// Writes one HdrHistogram interval log per reported stage into `dir` (`<stage>.hlog`, one
    /// interval per episode, values in ns, V2 compressed encoding, untagged so that the standard
    /// tools read them by default). Returns the files written.
    pub fn write_interval_logs(&self, dir: &Path) -> Result<Vec<PathBuf>, RuntimeError> {
        std::fs::create_dir_all(dir)
            .map_err(|e| RuntimeError::Failed(format!("{}: cannot create: {e}", dir.display())))?;
        let base = self.intervals.first().map_or(UNIX_EPOCH, |i| i.start);
        let mut written = Vec::new();
        let mut names: Vec<&str> = reported_stages(&self.histograms)
            .into_iter()
            .map(|(name, _)| name)
            .collect();
        if self.os_probe.is_some() {
            names.push(OS_WAKEUP);
        }
        let empty = new_histogram();
        for name in names {
            let mut text = Vec::new();
            let mut serializer = V2DeflateSerializer::new();
            {
                let mut log = IntervalLogWriterBuilder::new()
                    .add_comment(&format!(
                        "ac3 bench: {} {name}, {} {} ({}), {} {}, values in ns",
                        if name == OS_WAKEUP {
                            "os probe wake-up overshoot"
                        } else {
                            "stage"
                        },
                        self.target.as_str(),
                        self.mode,
                        self.wait.map_or("no ipc", WaitMode::as_str),
                        self.scenario,
                        self.controller.name()
                    ))
                    .add_comment("one interval per episode; max column in ms")
                    .with_start_time(base)
                    .with_base_time(base)
                    .with_max_value_divisor(1e6)
                    .begin_log_with(&mut text, &mut serializer)
                    .map_err(|e| RuntimeError::Failed(format!("interval log: {e}")))?;
                for interval in &self.intervals {
                    let h = if name == TICK_INTERVAL {
                        interval.histograms.tick_interval()
                    } else if name == OS_WAKEUP {
                        interval.os_wakeup.as_ref().unwrap_or(&empty)
                    } else {
                        let stage = *Stage::ALL
                            .iter()
                            .find(|s| s.name() == name)
                            .expect("a reported stage");
                        interval.histograms.stage(stage)
                    };
                    let offset = interval.start.duration_since(base).unwrap_or_default();
                    log.write_histogram(h, offset, interval.duration, None)
                        .map_err(|e| RuntimeError::Failed(format!("interval log: {e:?}")))?;
                }
            }
            let path = dir.join(format!("{name}.hlog"));
            write_atomic(&path, &text)?;
            written.push(path);
        }
        Ok(written)
    }
}

/// The 1-minute load average of the host (Linux `/proc/loadavg`).
fn load_average_1m() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

/// Writes `bytes` to `path` through a temporary file and a rename.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), RuntimeError> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes)
        .and_then(|()| std::fs::rename(&tmp, path))
        .map_err(|e| {
            let _ = std::fs::remove_file(&tmp);
            RuntimeError::Failed(format!("{}: cannot write: {e}", path.display()))
        })
}

/// A progress bar on stderr that the measured loops only feed an integer (the bar redraws on
/// its own ticker thread, so no drawing or allocation happens on the step).
struct Progress(Option<ProgressBar>);

impl Progress {
    fn new(enabled: bool, total: u64, what: &str) -> Self {
        if !enabled || total < PROGRESS_MIN_STEPS {
            return Self(None);
        }
        let bar = ProgressBar::new(total);
        bar.set_style(
            ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} steps, {elapsed} ({eta})")
                .expect("constant template")
                .progress_chars("=> "),
        );
        bar.set_message(what.to_string());
        bar.enable_steady_tick(Duration::from_millis(200));
        Self(Some(bar))
    }

    fn set(&self, steps: u64) {
        if let Some(bar) = &self.0 {
            bar.set_position(steps);
        }
    }

    fn finish(&self) {
        if let Some(bar) = &self.0 {
            bar.finish_and_clear();
        }
    }
}

/// A private directory removed when dropped: the services' config copy and the plant's
/// per-episode histogram files.
struct WorkDir(PathBuf);

impl WorkDir {
    fn create() -> Result<Self, RuntimeError> {
        let nanos = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap_or_default()
            .subsec_nanos();
        let dir = std::env::temp_dir().join(format!("ac3-bench-{}-{nanos}", std::process::id()));
        for sub in ["configs", "hdr"] {
            std::fs::create_dir_all(dir.join(sub)).map_err(|e| {
                RuntimeError::Failed(format!("{}: cannot create: {e}", dir.display()))
            })?;
        }
        Ok(Self(dir))
    }
}

impl Drop for WorkDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Copies the files of `from` (not its subdirectories) into `to`, then writes `services_toml`.
fn copy_configs(from: &Path, to: &Path, services_toml: &str) -> Result<(), RuntimeError> {
    let fail = |e: std::io::Error| RuntimeError::Failed(format!("{}: {e}", from.display()));
    for entry in std::fs::read_dir(from).map_err(fail)? {
        let entry = entry.map_err(fail)?;
        if entry.path().is_file() {
            std::fs::copy(entry.path(), to.join(entry.file_name())).map_err(fail)?;
        }
    }
    std::fs::write(to.join("services.toml"), services_toml).map_err(fail)
}

fn budgets_of(settings: &ServicesSettings) -> [u64; 3] {
    let b = settings.budgets;
    [b.agent_us, b.mpc_us, b.e2e_us]
}

/// Corrects an episode's e2e for coordinated omission (realtime) and returns the samples added.
fn correct_e2e(h: &mut StageHistograms, period: Option<Duration>) -> u64 {
    let Some(period) = period else {
        return 0;
    };
    let raw = h.stage(Stage::EndToEnd);
    let corrected = raw.clone_correct(period.as_nanos() as u64);
    let added = corrected.len() - raw.len();
    *h.stage_mut(Stage::EndToEnd) = corrected;
    added
}

/// Runs the services episode after episode until `spec.steps` are recorded.
pub fn run_services(spec: &BenchSpec, prepared: &Prepared) -> Result<BenchReport, RuntimeError> {
    let work = WorkDir::create()?;
    let configs = work.0.join("configs");
    let hdr = work.0.join("hdr");
    copy_configs(&spec.config_dir, &configs, &prepared.services_toml)?;
    let instance = InstanceName::new(&format!("bench-{}", std::process::id()))
        .map_err(|e| RuntimeError::Failed(e.to_string()))?;
    let options = ServiceOptions::resolve(&ServiceArgs {
        config: Some(configs),
        instance: Some(instance),
        mode: Some(spec.mode),
        wait: spec.wait,
        iox_prefix: spec.iox_prefix.clone(),
    })?;
    let setup = options.load_setup()?;
    let wait = options.wait.mode;
    let launch = LaunchSpec {
        options,
        scenario: spec.scenario.clone(),
        controller: spec.controller,
        seed: None,
        checkpoint: prepared.checkpoint.clone(),
        bin_dir: launcher::sibling_bin_dir()?,
        extra_args: [
            vec!["--hdr-out".into(), hdr.clone().into_os_string()],
            Vec::new(),
            Vec::new(),
        ],
    };
    let mut report = empty_report(spec, prepared, Target::Services, Some(wait));
    let progress = Progress::new(spec.progress, spec.steps, "services");
    let load_start = load_average_1m();
    let started = Instant::now();
    let mut session = launcher::Session::start(&launch, &setup)?;
    let mut probe = match ProbeRun::start(prepared.os_probe.as_ref()) {
        Ok(p) => p,
        Err(e) => {
            session.abort();
            return Err(e);
        }
    };
    let mut synthetic = 0;
    let mut episode_id = 0u64;
    let result = loop {
        if report.steps >= spec.steps {
            break Ok(());
        }
        let start = SystemTime::now();
        let t0 = Instant::now();
        if let Some(p) = &mut probe {
            p.begin_episode();
        }
        let summary = match session.run_episode(&spec.scenario, None) {
            Ok(s) => s,
            Err(e) => break Err(e),
        };
        episode_id += 1;
        let duration = t0.elapsed();
        let misses_path = hdr.join(miss_file_name(summary.episode_id));
        let os_wakeup = match &mut probe {
            None => None,
            Some(p) => match MissWindows::read_file(&misses_path) {
                Ok(w) => Some(p.end_episode(&w)),
                Err(e) => {
                    break Err(RuntimeError::Failed(format!(
                        "{}: the plant's deadline-miss windows of episode {episode_id}: {e}",
                        misses_path.display()
                    )));
                }
            },
        };
        let _ = std::fs::remove_file(&misses_path);
        let path = hdr.join(episode_file_name(summary.episode_id));
        let mut h = match StageHistograms::read_episode_file(&path) {
            Ok(h) => h,
            Err(e) => {
                break Err(RuntimeError::Failed(format!(
                    "{}: the plant's latency histograms of episode {episode_id}: {e}",
                    path.display()
                )));
            }
        };
        let _ = std::fs::remove_file(&path);
        synthetic += correct_e2e(&mut h, prepared.period);
        report.histograms.add(&h);
        report.intervals.push(Interval {
            start,
            duration,
            histograms: h,
            os_wakeup,
        });
        report.steps += summary.steps;
        report.episodes += 1;
        report.deadline_misses += summary.deadline_misses;
        report.fallbacks.agent += summary.agent_fallbacks;
        report.fallbacks.mpc += summary.mpc_fallbacks;
        report.fallbacks.safe_stop += summary.safe_stops;
        progress.set(report.steps);
        match RunStatus::try_from(summary.status) {
            Ok(RunStatus::Completed) => {}
            Ok(RunStatus::Stopped) => {
                break Err(RuntimeError::Failed(format!(
                    "interrupted after {} steps",
                    report.steps
                )));
            }
            _ => report.incomplete_episodes += 1,
        }
        if summary.steps == 0 {
            break Err(RuntimeError::Failed(format!(
                "episode {episode_id} ran no steps"
            )));
        }
    };
    progress.finish();
    match result {
        Ok(()) => session.shutdown()?,
        Err(e) => {
            session.abort();
            return Err(e);
        }
    }
    report.wall_s = started.elapsed().as_secs_f64();
    report.load_average = load_start.zip(load_average_1m());
    report.os_probe = probe.map(|p| p.finish(&report.intervals));
    if let Some(period) = prepared.period {
        report.co_correction = Some(CoCorrection {
            expected_interval_ns: period.as_nanos() as u64,
            synthetic_samples: synthetic,
        });
    }
    Ok(report)
}

fn empty_report(
    spec: &BenchSpec,
    prepared: &Prepared,
    target: Target,
    wait: Option<WaitMode>,
) -> BenchReport {
    BenchReport {
        target,
        mode: spec.mode,
        wait,
        rate_hz: prepared.period.map(|p| 1.0 / p.as_secs_f64()),
        controller: spec.controller,
        scenario: spec.scenario.clone(),
        steps: 0,
        episodes: 0,
        incomplete_episodes: 0,
        deadline_misses: 0,
        fallbacks: Fallbacks::default(),
        budgets_us: budgets_of(&prepared.settings),
        histograms: StageHistograms::new(),
        intervals: Vec::new(),
        co_correction: None,
        wall_s: 0.0,
        load_average: None,
        os_probe: None,
        notes: prepared.notes.clone(),
    }
}

/// The in-process loop's control step ([`ControlStep`]) with the agent stage in front of it and
/// stamps between the parts: agent, decide (MPC and composition), then the agent's record, the
/// plant's control period and the preparation of the next step (not timed, as in the services,
/// where preparation runs while the MPC waits for the next state). Everything is sized at
/// construction; [`TimedStep::step`] does not allocate.
pub struct TimedStep {
    agent: Option<AgentStage>,
    control: ControlStep,
}

/// What one in-process step produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepTimes {
    pub parts: CommandParts,
    pub mpc_fallback: bool,
    /// State available → agent done, ns (0 without an agent).
    pub agent_ns: u64,
    /// Agent done → command ready, ns (0 without an MPC).
    pub mpc_ns: u64,
    /// State available → command ready, ns.
    pub e2e_ns: u64,
}

impl TimedStep {
    /// The step of `kind`, timed as `timing` (lockstep lifts the MPC's wall-clock budget,
    /// realtime keeps the configured one and holds the last plan over the MPC budget, as the
    /// services do).
    pub fn new(
        setup: &Setup,
        kind: ControllerKind,
        checkpoint: Option<&Path>,
        timing: Timing,
    ) -> Result<Self, RuntimeError> {
        let agent = match (kind.uses_agent(), checkpoint) {
            (false, _) => None,
            (true, Some(path)) => {
                let c = Checkpoint::load(path)
                    .map_err(|e| RuntimeError::Usage(format!("checkpoint: {e}")))?;
                Some(super::agent_loop::agent_stage_from_checkpoint(
                    setup, kind, &c, path,
                )?)
            }
            (true, None) => {
                return Err(RuntimeError::Usage(format!(
                    "controller {kind} needs a policy checkpoint"
                )));
            }
        };
        let control = ControlStep::with_timing(kind, &setup.controllers, &setup.mpc, timing)
            .map_err(|e| RuntimeError::Failed(format!("mpc: {e}")))?;
        Ok(Self { agent, control })
    }

    /// Start of an episode.
    pub fn reset(&mut self) {
        if let Some(a) = &mut self.agent {
            a.reset();
        }
        self.control.reset();
    }

    /// Step i: measurement → agent → decide (timed), then the rest of the step (not timed).
    pub fn step(&mut self, episode: &mut Episode) -> StepTimes {
        let t0 = ipc::monotonic_ns();
        let m = episode.measurement();
        let out = match &mut self.agent {
            Some(a) => a.act(&m, self.control.predicted_a_mpc()),
            None => AgentOutput::default(),
        };
        let t1 = ipc::monotonic_ns();
        let decision = self.control.decide(episode, out);
        let t2 = ipc::monotonic_ns();
        let observer = self.agent.as_mut().map(AgentStage::observer_mut);
        self.control.apply(episode, &m, &decision, observer);
        StepTimes {
            parts: decision.parts,
            mpc_fallback: decision.mpc_fallback(),
            agent_ns: if self.agent.is_some() { t1 - t0 } else { 0 },
            mpc_ns: if decision.mpc.is_some() { t2 - t1 } else { 0 },
            e2e_ns: t2 - t0,
        }
    }
}

/// One in-process episode in lockstep without timing output: (trajectory hash, steps). The
/// services' lockstep hash and `closed_loop::run_episode`'s must equal it.
pub fn in_process_hash(
    setup: &Setup,
    kind: ControllerKind,
    scenario: &Scenario,
    checkpoint: Option<&Path>,
) -> Result<(u64, u64), RuntimeError> {
    let mut step = TimedStep::new(setup, kind, checkpoint, Timing::Lockstep)?;
    let mut episode = setup
        .episode(scenario)
        .map_err(|e| RuntimeError::Failed(e.to_string()))?;
    step.reset();
    let mut hash = TrajectoryHash::default();
    let mut steps = 0;
    while episode.end().is_none() {
        let t = step.step(&mut episode);
        hash.push_step(episode.state(), &t.parts);
        steps += 1;
    }
    Ok((hash.value(), steps))
}

/// Runs the control step in this process, episode after episode until `spec.steps` are
/// recorded; realtime paces each step on the same ticker as the plant.
pub fn run_in_process(spec: &BenchSpec, prepared: &Prepared) -> Result<BenchReport, RuntimeError> {
    let setup = &prepared.setup;
    let timing = match spec.mode {
        LoopMode::Lockstep => Timing::Lockstep,
        LoopMode::Realtime => Timing::Realtime {
            mpc_budget: prepared.settings.budgets.mpc(),
        },
    };
    let mut step = TimedStep::new(
        setup,
        spec.controller,
        prepared.checkpoint.as_deref(),
        timing,
    )?;
    let stop = stop_flag()?;
    let mut report = empty_report(spec, prepared, Target::InProcess, None);
    let progress = Progress::new(spec.progress, spec.steps, "in-process");
    let e2e_budget_ns = prepared.settings.budgets.e2e_us * 1000;
    let load_start = load_average_1m();
    let started = Instant::now();
    let mut synthetic = 0;
    let mut probe = ProbeRun::start(prepared.os_probe.as_ref())?;
    let mut windows = MissWindows::new();
    while report.steps < spec.steps {
        let mut episode = setup
            .episode(&prepared.scenario)
            .map_err(|e| RuntimeError::Failed(e.to_string()))?;
        step.reset();
        let mut h = StageHistograms::new();
        let mut steps = 0u64;
        let mut misses = 0u64;
        let mut mpc_fallbacks = 0u64;
        windows.clear();
        let start = SystemTime::now();
        let t0 = Instant::now();
        if let Some(p) = &mut probe {
            p.begin_episode();
        }
        let mut one = |h: &mut StageHistograms| {
            let t = step.step(&mut episode);
            if t.agent_ns > 0 {
                h.record(Stage::AgentCompute, t.agent_ns);
            }
            if t.mpc_ns > 0 {
                h.record(Stage::MpcSolve, t.mpc_ns);
            }
            h.record(Stage::EndToEnd, t.e2e_ns);
            steps += 1;
            mpc_fallbacks += u64::from(t.mpc_fallback);
            if t.e2e_ns > e2e_budget_ns {
                misses += 1;
                let now = ipc::monotonic_ns();
                windows.push(now.saturating_sub(t.e2e_ns), now);
            }
            if steps % 64 == 0 {
                progress.set(report.steps + steps);
            }
            episode.end().is_none() && !stop_requested(stop)
        };
        match prepared.period {
            None => while one(&mut h) {},
            Some(period) => {
                let never = AtomicBool::new(false);
                ipc::run_periodic(period, &never, |_| {
                    h.record_tick(Instant::now());
                    if one(&mut h) {
                        std::ops::ControlFlow::Continue(())
                    } else {
                        std::ops::ControlFlow::Break(())
                    }
                })?;
                // Realtime deadlines only; lockstep enforces no budget.
                report.deadline_misses += misses;
            }
        }
        if stop_requested(stop) {
            progress.finish();
            return Err(RuntimeError::Failed(format!(
                "interrupted after {} steps",
                report.steps + steps
            )));
        }
        let os_wakeup = probe.as_mut().map(|p| p.end_episode(&windows));
        synthetic += correct_e2e(&mut h, prepared.period);
        report.histograms.add(&h);
        report.intervals.push(Interval {
            start,
            duration: t0.elapsed(),
            histograms: h,
            os_wakeup,
        });
        report.steps += steps;
        report.episodes += 1;
        report.fallbacks.mpc += mpc_fallbacks;
        progress.set(report.steps);
    }
    progress.finish();
    report.wall_s = started.elapsed().as_secs_f64();
    report.load_average = load_start.zip(load_average_1m());
    report.os_probe = probe.map(|p| p.finish(&report.intervals));
    if let Some(period) = prepared.period {
        report.co_correction = Some(CoCorrection {
            expected_interval_ns: period.as_nanos() as u64,
            synthetic_samples: synthetic,
        });
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::closed_loop;

    fn shipped() -> PathBuf {
        PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/configs"))
    }

    fn spec(mode: LoopMode, rate_hz: Option<f64>) -> BenchSpec {
        BenchSpec {
            config_dir: shipped(),
            mode,
            rate_hz,
            wait: None,
            steps: 100,
            scenario: "T3_V".into(),
            controller: ControllerKind::Mpc,
            checkpoint: None,
            iox_prefix: None,
            progress: false,
            os_probe: OsProbeSpec::default(),
        }
    }

    #[test]
    fn the_in_process_step_is_the_closed_loop_step() {
        let setup = Setup::load(&shipped()).unwrap();
        let scenario = setup.scenarios.get("T3_V").unwrap();
        let (hash, steps) = in_process_hash(&setup, ControllerKind::Mpc, scenario, None).unwrap();
        let reference =
            closed_loop::run_episode(&setup, ControllerKind::Mpc, scenario, None).unwrap();
        assert_eq!(hash, reference.hash.value());
        assert_eq!(steps, reference.steps);
        let path = config::checkpoints_dir(None).join("ac3mpc/final.safetensors");
        let (hash, _) =
            in_process_hash(&setup, ControllerKind::Ac3Mpc, scenario, Some(&path)).unwrap();
        let policy = Checkpoint::load(&path).unwrap().policy().unwrap();
        let reference =
            closed_loop::run_episode(&setup, ControllerKind::Ac3Mpc, scenario, Some(policy))
                .unwrap();
        assert_eq!(hash, reference.hash.value());
    }

    #[test]
    fn realtime_rates_scale_budgets_that_do_not_fit_the_tick() {
        let p = prepare(&spec(LoopMode::Realtime, Some(100.0))).unwrap();
        assert_eq!(p.period, Some(Duration::from_millis(10)));
        assert_eq!(p.settings.budgets.e2e_us, 9_000);
        assert_eq!(p.settings.budgets.mpc_us, 4_500);
        assert_eq!(p.settings.budgets.agent_us, 2_250);
        assert_eq!(p.settings.realtime.rate_hz, 100.0);
        assert_eq!(p.settings.mode, LoopMode::Realtime);
        assert_eq!(p.notes.len(), 1);
        // The control rate (10 Hz) fits the shipped budgets: nothing changes.
        let p = prepare(&spec(LoopMode::Realtime, None)).unwrap();
        assert_eq!(p.period, Some(Duration::from_millis(100)));
        assert_eq!(p.settings.budgets.e2e_us, 80_000);
        assert!(p.notes.is_empty());
        let p = prepare(&spec(LoopMode::Lockstep, None)).unwrap();
        assert_eq!(p.period, None);
    }

    #[test]
    fn bad_specs_are_usage_errors() {
        let mut s = spec(LoopMode::Lockstep, Some(100.0));
        assert!(matches!(prepare(&s), Err(RuntimeError::Usage(m)) if m.contains("--rate-hz")));
        s.rate_hz = None;
        s.steps = 0;
        assert!(matches!(prepare(&s), Err(RuntimeError::Usage(_))));
        s.steps = 10;
        s.scenario = "T9".into();
        assert!(matches!(prepare(&s), Err(RuntimeError::Usage(m)) if m.contains("T9")));
        let mut s = spec(LoopMode::Realtime, Some(0.0));
        assert!(matches!(prepare(&s), Err(RuntimeError::Usage(_))));
        s.rate_hz = Some(10.0);
        s.controller = ControllerKind::Ac3Mpc;
        s.checkpoint = Some("/nonexistent.safetensors".into());
        assert!(matches!(prepare(&s), Err(RuntimeError::Usage(m)) if m.contains("not found")));
    }

    #[test]
    fn in_process_runs_report_compute_stages_only() {
        let mut s = spec(LoopMode::Lockstep, None);
        s.steps = 30;
        let p = prepare(&s).unwrap();
        let r = run_in_process(&s, &p).unwrap();
        assert!(r.steps >= 30);
        assert_eq!(r.histograms.stage(Stage::EndToEnd).len(), r.steps);
        assert_eq!(r.histograms.stage(Stage::MpcSolve).len(), r.steps);
        assert_eq!(r.histograms.stage(Stage::PlantToAgent).len(), 0);
        assert_eq!(r.histograms.stage(Stage::AgentCompute).len(), 0);
        let json = r.to_json();
        assert!(json["stages"]["e2e"]["p50_us"].as_f64().unwrap() > 0.0);
        assert!(json["stages"].get("plant_to_agent").is_none());
        assert_eq!(json["wait"], "none");
        assert!(json["coordinated_omission"].is_null());
        let dir = tempfile::tempdir().unwrap();
        let files = r.write_interval_logs(dir.path()).unwrap();
        assert_eq!(files.len(), 2);
        let text = std::fs::read_to_string(dir.path().join("e2e.hlog")).unwrap();
        use hdrhistogram::serialization::interval_log::{IntervalLogIterator, LogEntry};
        let intervals = IntervalLogIterator::new(text.as_bytes())
            .filter(|e| matches!(e, Ok(LogEntry::Interval(_))))
            .count();
        assert_eq!(intervals as u64, r.episodes);
    }

    #[test]
    fn realtime_in_process_runs_carry_the_os_probe_into_json_and_logs() {
        let mut s = spec(LoopMode::Realtime, Some(1000.0));
        s.steps = 30;
        let p = prepare(&s).unwrap();
        assert_eq!(
            p.os_probe.as_ref().unwrap().stall_threshold,
            Duration::from_micros(500)
        );
        let r = run_in_process(&s, &p).unwrap();
        let probe = r.os_probe.as_ref().unwrap();
        assert!(!probe.overshoot.is_empty());
        assert!(probe.deadline_misses_during_os_stalls <= r.deadline_misses);
        assert_eq!(probe.deadline_misses_with_window, r.deadline_misses);
        let json = r.to_json();
        assert_eq!(json["stages"][OS_WAKEUP]["count"], probe.overshoot.len());
        assert_eq!(json["os_probe"]["wakeups"], probe.overshoot.len());
        let dir = tempfile::tempdir().unwrap();
        r.write_interval_logs(dir.path()).unwrap();
        let text = std::fs::read_to_string(dir.path().join("os_wakeup.hlog")).unwrap();
        use hdrhistogram::serialization::Deserializer;
        use hdrhistogram::serialization::interval_log::{IntervalLogIterator, LogEntry};
        let mut total = 0;
        for entry in IntervalLogIterator::new(text.as_bytes()) {
            if let Ok(LogEntry::Interval(i)) = entry {
                let bytes = base64_decode(i.encoded_histogram());
                let h: Histogram<u64> = Deserializer::new().deserialize(&mut &bytes[..]).unwrap();
                total += h.len();
            }
        }
        assert_eq!(total, probe.overshoot.len());
        // Disabled: no probe.
        s.os_probe.enabled = false;
        assert!(prepare(&s).unwrap().os_probe.is_none());
    }

    /// Standard base64 (the interval logs' histogram encoding), for the test above.
    fn base64_decode(text: &str) -> Vec<u8> {
        const ALPHABET: &[u8] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
        let mut out = Vec::new();
        let (mut acc, mut bits) = (0u32, 0);
        for c in text.bytes().filter(|&c| c != b'=') {
            let v = ALPHABET.iter().position(|&a| a == c).expect("base64") as u32;
            acc = (acc << 6) | v;
            bits += 6;
            if bits >= 8 {
                bits -= 8;
                out.push((acc >> bits) as u8);
                acc &= (1 << bits) - 1;
            }
        }
        out
    }
}
