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
//! **OS probe** (realtime runs, [`crate::runtime::bench::os_probe`]): while the control steps run, one thread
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

use crate::config::{self, Check, ConfigError};
use crate::control::command::CommandParts;
use crate::control::{AgentOutput, AgentStage, ControllerKind, Timing};
use crate::episode::{ControlStep, Episode, Setup};
use crate::eval::scenario::Scenario;
use crate::eval::trajectory_hash::TrajectoryHash;
use crate::ipc::{self, InstanceName, PERCENTILES, RunStatus, Stage, WaitMode};
use crate::rl::checkpoint::Checkpoint;

use crate::runtime::bench::BenchError;
use crate::runtime::bench::latency::{
    MissWindows, StageHistograms, TICK_INTERVAL, episode_file_name, miss_file_name, new_histogram,
};
use crate::runtime::bench::os_probe::{self, OsProbe, ProbeSettings};
use crate::runtime::error::RuntimeError;
use crate::runtime::services::{ServiceArgs, ServiceOptions};
use crate::runtime::settings::{LoopMode, ServicesSettings};
use crate::runtime::supervision::launcher::{self, LaunchSpec};
use crate::runtime::supervision::signal::{stop_flag, stop_requested};

mod in_process;
mod report;
mod services;

pub use in_process::{StepTimes, TimedStep, in_process_hash, run_in_process};
pub use report::*;
pub use services::run_services;

/// Share of the tick given to `budgets.e2e_us` when the configured budgets do not fit the tick.
pub const SCALED_E2E_SHARE: f64 = 0.9;

/// Runs shorter than this many steps show no progress bar.
pub const PROGRESS_MIN_STEPS: u64 = 500;

/// Name of the OS probe's wake-up overshoot in reports and logs.
pub const OS_WAKEUP: &str = "os_wakeup";

/// The OS probe of a realtime run (see [`crate::runtime::bench::os_probe`]); unset fields take the defaults.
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
    check_spec(spec)?;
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
    let mut table = read_table(&path)?;
    let mut notes = Vec::new();
    let ts = setup.control_period_s();
    let period = override_rate(spec, &configured, ts, &mut table, &mut notes);
    table.insert(
        "mode".into(),
        toml::Value::String(spec.mode.as_str().into()),
    );
    let services_toml = toml::to_string(&table).map_err(|e| ConfigError::Schema {
        file: path.clone(),
        field: "(overrides)".into(),
        message: e.to_string(),
    })?;
    let settings: ServicesSettings =
        config::parse_str(&services_toml, &path, config::Format::Toml)?;
    settings.check_against_period(&path, ts)?;
    check_horizon(spec, &setup)?;
    let checkpoint = crate::runtime::services::agent_loop::resolve_checkpoint(
        &setup,
        spec.controller,
        spec.checkpoint.as_deref(),
    )?;
    let os_probe = os_probe_settings(spec, period)?;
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

/// The options that need one another (`--rate-hz` and the OS probe only in realtime).
fn check_spec(spec: &BenchSpec) -> Result<(), RuntimeError> {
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
    Ok(())
}

/// `services.toml` as a TOML table, to carry the run's overrides.
fn read_table(path: &Path) -> Result<toml::Table, RuntimeError> {
    let text = std::fs::read_to_string(path).map_err(|source| config::ConfigError::Io {
        file: path.to_path_buf(),
        source,
    })?;
    let table: toml::Table = text
        .parse()
        .map_err(|e: toml::de::Error| ConfigError::Schema {
            file: path.to_path_buf(),
            field: "(syntax)".into(),
            message: e.message().trim().replace('\n', " "),
        })?;
    Ok(table)
}

/// In realtime, the tick period: `--rate-hz`, else `realtime.rate_hz`, else the control rate,
/// written into `table`; the budgets are scaled into the tick when they do not fit (noted).
/// None in lockstep.
fn override_rate(
    spec: &BenchSpec,
    configured: &ServicesSettings,
    ts: f64,
    table: &mut toml::Table,
    notes: &mut Vec<String>,
) -> Option<Duration> {
    match spec.mode {
        LoopMode::Lockstep => None,
        LoopMode::Realtime => {
            let rate = spec
                .rate_hz
                .unwrap_or(if configured.realtime.rate_hz > 0.0 {
                    configured.realtime.rate_hz
                } else {
                    1.0 / ts
                });
            sub_table(table, "realtime").insert("rate_hz".into(), toml::Value::Float(rate));
            let period = Duration::from_secs_f64(1.0 / rate);
            let b = configured.budgets;
            if b.e2e() >= period {
                let factor = SCALED_E2E_SHARE * period.as_secs_f64() * 1e6 / b.e2e_us as f64;
                let scale = |us: u64| ((us as f64 * factor).floor() as i64).max(1);
                let budgets = sub_table(table, "budgets");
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
    }
}

/// The messages carry a fixed horizon; `mpc.toml` must match it.
fn check_horizon(spec: &BenchSpec, setup: &Setup) -> Result<(), RuntimeError> {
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
    Ok(())
}

/// The OS probe's settings for a realtime run with the probe enabled.
fn os_probe_settings(
    spec: &BenchSpec,
    period: Option<Duration>,
) -> Result<Option<ProbeSettings>, RuntimeError> {
    Ok(match period {
        Some(tick) if spec.os_probe.enabled => {
            let mut p = ProbeSettings::for_tick(tick);
            p.period = spec.os_probe.period.unwrap_or(p.period);
            p.stall_threshold = spec.os_probe.stall_threshold.unwrap_or(p.stall_threshold);
            p.fifo_priority = spec.os_probe.fifo_priority;
            p.check()?;
            Some(p)
        }
        _ => None,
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
            RuntimeError::io(path, "write", e)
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
            std::fs::create_dir_all(dir.join(sub))
                .map_err(|e| RuntimeError::io(dir.join(sub), "create", e))?;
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
    let fail = |e: std::io::Error| RuntimeError::io(from, "copy", e);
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
