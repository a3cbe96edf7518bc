//! `ac3 soak`: a long realtime run on the three services, watching memory and deadlines.
//!
//! Starts `ac3-plant`, `ac3-mpc` and `ac3-agent` once in realtime mode
//! ([`launcher::Session`]) and runs episodes back to back until the requested duration has
//! passed (the episode in progress then finishes, so a run lasts up to one episode longer).
//! A timer thread of this process samples each service's resident set size (`VmRSS` of
//! `/proc/<pid>/status`) every `--sample-every-s`; the services themselves do nothing extra, so
//! their step path is the one that runs in production.
//!
//! The verdict is the criterion: after the warm-up a service's RSS may grow by at most
//! `--max-rss-growth-kib`, and no step may miss its deadline. Growth is judged by the peak
//! (the largest sample after the warm-up − the first sample at or after it), not only by the
//! last sample: a service returns its episode's memory after the last episode, which would
//! otherwise hide growth during the run. Exit 0 when both hold and every episode completed, 1
//! otherwise (the report is printed either way), 2 on bad arguments or configs.

use std::ffi::OsString;
use std::fmt::Write as _;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{self, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::control::ControllerKind;
use crate::episode::Setup;
use crate::ipc::{InstanceName, PERCENTILES, RunStatus, RunSummary, Stage};
use crate::runtime::supervision::launcher::{self, LaunchSpec, SERVICE_BINARIES};
use crate::runtime::{LoopMode, RuntimeError, ServiceArgs, ServiceOptions};

use super::{CliError, Context};

/// Default allowed RSS growth after the warm-up (the 1 MiB), KiB.
pub const DEFAULT_MAX_RSS_GROWTH_KIB: u64 = 1024;

/// How often the progress line is redrawn, independent of the sampling period.
const PROGRESS_PERIOD: Duration = Duration::from_millis(500);

/// Arguments of `ac3 soak`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Wall-clock duration, s: no episode starts after it (the one running finishes).
    #[arg(long, value_name = "D", allow_negative_numbers = true)]
    pub duration_s: f64,
    /// Warm-up, s: the RSS growth is measured from the first sample at or after it
    /// (default: 60 s, or half the duration when that is shorter).
    #[arg(long, value_name = "W", allow_negative_numbers = true)]
    pub warmup_s: Option<f64>,
    /// RSS sampling period, s.
    #[arg(
        long,
        default_value_t = 5.0,
        value_name = "S",
        allow_negative_numbers = true
    )]
    pub sample_every_s: f64,
    /// Scenario of `scenarios.toml` run in every episode.
    #[arg(long, default_value = "T3_V")]
    pub scenario: String,
    /// Controller: mpc, ac, ac2mpc or ac3mpc (ac3mpc exercises all three services).
    #[arg(long, default_value = "ac3mpc")]
    pub controller: String,
    /// Realtime tick rate, Hz (default: services.toml `[realtime] rate_hz`; 0 = the control
    /// rate). Must leave room for `budgets.e2e_us` in every tick.
    #[arg(long, value_name = "R", allow_negative_numbers = true)]
    pub rate_hz: Option<f64>,
    /// Largest allowed RSS growth of any service after the warm-up, KiB.
    #[arg(long, default_value_t = DEFAULT_MAX_RSS_GROWTH_KIB, value_name = "K")]
    pub max_rss_growth_kib: u64,
    /// Seed of the first episode; episode k runs with seed + k − 1 (default: the scenario's).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Policy checkpoint (default: checkpoints/<controller>/final.safetensors).
    #[arg(long, value_name = "FILE")]
    pub checkpoint: Option<PathBuf>,
    /// Instance name (default: `soak-<pid>`).
    #[arg(long, value_name = "NAME")]
    pub instance: Option<InstanceName>,
    /// iceoryx2 resource prefix for this run's processes (default: iceoryx2's).
    #[arg(long, value_name = "PREFIX")]
    pub iox_prefix: Option<String>,
    /// Print one JSON object (the report) instead of text and no progress line.
    #[arg(long)]
    pub json: bool,
    /// CSV of the RSS samples (`time_s,service,rss_kib`), rewritten atomically after every
    /// episode so that a running soak can be plotted.
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
}

/// One RSS sample of one service.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RssSample {
    /// Seconds since the services were up.
    pub time_s: f64,
    pub service: &'static str,
    /// `VmRSS`, KiB.
    pub rss_kib: u64,
}

/// The RSS figures of one service over a soak.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RssFigures {
    /// The first sample at or after the warm-up, KiB.
    pub after_warmup_kib: u64,
    /// The last sample, KiB.
    pub end_kib: u64,
    /// `end_kib − after_warmup_kib` (negative when the RSS shrank), KiB.
    pub growth_kib: i64,
    /// The largest sample at or after the warm-up, KiB.
    pub max_kib: u64,
    /// `max_kib − after_warmup_kib` (≥ `growth_kib`), KiB: what the verdict limits, so that
    /// memory a service returns after its last episode cannot hide growth during the run.
    pub peak_growth_kib: i64,
    /// Samples of this service (all, warm-up included).
    pub samples: usize,
}

/// RSS figures of `service` from `samples` (in time order), or `None` when no sample was taken
/// at or after `warmup_s`.
pub fn rss_figures(samples: &[RssSample], service: &str, warmup_s: f64) -> Option<RssFigures> {
    let mine: Vec<&RssSample> = samples.iter().filter(|s| s.service == service).collect();
    let after: Vec<&RssSample> = mine
        .iter()
        .copied()
        .filter(|s| s.time_s >= warmup_s)
        .collect();
    let first = after.first()?;
    let last = after.last()?;
    let max_kib = after.iter().map(|s| s.rss_kib).max().unwrap_or(0);
    Some(RssFigures {
        after_warmup_kib: first.rss_kib,
        end_kib: last.rss_kib,
        growth_kib: last.rss_kib as i64 - first.rss_kib as i64,
        max_kib,
        peak_growth_kib: max_kib as i64 - first.rss_kib as i64,
        samples: mine.len(),
    })
}

/// `VmRSS` of a `/proc/<pid>/status` text, KiB.
pub fn parse_vm_rss_kib(status: &str) -> Option<u64> {
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    let mut fields = line["VmRSS:".len()..].split_whitespace();
    let value = fields.next()?.parse().ok()?;
    (fields.next() == Some("kB")).then_some(value)
}

/// `VmRSS` of process `pid`, KiB.
pub fn read_rss_kib(pid: u32) -> Result<u64, String> {
    let path = format!("/proc/{pid}/status");
    let text = std::fs::read_to_string(&path).map_err(|e| format!("{path}: {e}"))?;
    parse_vm_rss_kib(&text).ok_or_else(|| format!("{path}: no VmRSS line in kB"))
}

/// The samples as CSV: `time_s,service,rss_kib`, one row per sample.
pub fn samples_csv(samples: &[RssSample]) -> String {
    let mut out = String::from("time_s,service,rss_kib\n");
    for s in samples {
        let _ = writeln!(out, "{:.3},{},{}", s.time_s, s.service, s.rss_kib);
    }
    out
}

/// Totals over the episodes of a soak.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EpisodeTotals {
    pub episodes: u64,
    /// Episodes whose status was not `Completed`.
    pub incomplete: u64,
    pub steps: u64,
    pub deadline_misses: u64,
    pub agent_fallbacks: u64,
    pub mpc_fallbacks: u64,
    pub safe_stops: u64,
    pub rejected_messages: u64,
    pub sequence_errors: u64,
    /// End-to-end latency samples, summed over the episodes.
    pub e2e_samples: u64,
    /// The largest per-episode e2e p50, ns: an upper bound of the pooled p50 (if every
    /// episode has half its samples at or below x, so has the union).
    pub e2e_p50_ns: u64,
    /// The largest per-episode e2e p90, ns (an upper bound of the pooled p90, likewise).
    pub e2e_p90_ns: u64,
    /// The largest per-episode e2e p99, ns (an upper bound of the pooled p99, likewise).
    pub e2e_p99_ns: u64,
    /// The largest per-episode e2e p99.9, ns (an upper bound of the pooled p99.9, likewise).
    pub e2e_p999_ns: u64,
    /// The largest e2e latency of any step, ns (exact).
    pub e2e_max_ns: u64,
}

impl EpisodeTotals {
    /// Adds one episode's summary.
    pub fn add(&mut self, s: &RunSummary) {
        self.episodes += 1;
        if RunStatus::try_from(s.status) != Ok(RunStatus::Completed) {
            self.incomplete += 1;
        }
        self.steps += s.steps;
        self.deadline_misses += s.deadline_misses;
        self.agent_fallbacks += s.agent_fallbacks;
        self.mpc_fallbacks += s.mpc_fallbacks;
        self.safe_stops += s.safe_stops;
        self.rejected_messages += s.rejected_messages;
        self.sequence_errors += s.sequence_errors;
        let row = Stage::EndToEnd.to_wire() as usize;
        let at = |p: f64| {
            let col = PERCENTILES
                .iter()
                .position(|&q| q == p)
                .expect("a reported percentile");
            s.latency_ns[row][col]
        };
        self.e2e_samples += s.latency_count[row];
        if s.latency_count[row] > 0 {
            self.e2e_p50_ns = self.e2e_p50_ns.max(at(50.0));
            self.e2e_p90_ns = self.e2e_p90_ns.max(at(90.0));
            self.e2e_p99_ns = self.e2e_p99_ns.max(at(99.0));
            self.e2e_p999_ns = self.e2e_p999_ns.max(at(99.9));
            self.e2e_max_ns = self.e2e_max_ns.max(at(100.0));
        }
    }
}

/// Runs `ac3 soak`.
pub fn run(args: &Args, ctx: &Context) -> Result<(), CliError> {
    check_args(args)?;
    let plan = SoakPlan::prepare(args, ctx)?;
    let stop = crate::runtime::supervision::signal::stop_flag()?;
    let mut session = launcher::Session::start(&plan.spec, &plan.setup)?;
    let start = Instant::now();
    let samples = Arc::new(Mutex::new(Vec::<RssSample>::new()));
    let progress = progress_bar(args);
    let sampler = RssSampler::start(
        session.pids(),
        start,
        Duration::from_secs_f64(args.sample_every_s),
        &samples,
        progress.clone(),
    )?;
    let (totals, failure) = run_episodes(
        &mut session,
        &plan,
        args,
        start,
        stop,
        &samples,
        progress.as_ref(),
    );
    // The last sample is taken now, with the services still up.
    let sampler_error = sampler.finish();
    let elapsed_s = start.elapsed().as_secs_f64();
    if let Some(bar) = &progress {
        bar.finish_and_clear();
    }
    let shutdown = if failure.is_some() {
        session.abort();
        Ok(())
    } else {
        session.shutdown()
    };
    let samples = lock(&samples).clone();
    if let Some(path) = &args.out {
        write_csv(path, samples_csv(&samples).as_bytes())?;
    }
    let report = Report {
        scenario: &plan.spec.scenario,
        controller: plan.spec.controller,
        rate_hz: plan.rate_hz,
        requested_duration_s: args.duration_s,
        elapsed_s,
        warmup_s: plan.warmup_s,
        sample_every_s: args.sample_every_s,
        max_rss_growth_kib: args.max_rss_growth_kib,
        totals: &totals,
        rss: SERVICE_BINARIES
            .iter()
            .map(|&name| (name, rss_figures(&samples, name, plan.warmup_s)))
            .collect(),
        samples: samples.len(),
        out: args.out.as_deref(),
    };
    let mut failures = report.failures();
    failures.extend(sampler_error);
    failures.extend(failure);
    let shutdown = shutdown.err().map(Box::new);
    if let Some(e) = &shutdown {
        failures.push(format!("shutdown: {e}"));
    }
    if args.json {
        outln!("{}", report.json(&failures))?;
    } else {
        super::report(&report.text(&failures))?;
    }
    if failures.is_empty() {
        Ok(())
    } else {
        Err(CliError::SoakFailed { failures, shutdown })
    }
}

/// A soak, resolved and checked before any service starts.
struct SoakPlan {
    /// The private config copy that carries `--rate-hz` (removed on drop).
    _derived: Option<DerivedConfig>,
    setup: Setup,
    spec: LaunchSpec,
    /// The services' tick rate, Hz.
    rate_hz: f64,
    warmup_s: f64,
}

impl SoakPlan {
    fn prepare(args: &Args, ctx: &Context) -> Result<Self, CliError> {
        let controller: ControllerKind = args.controller.parse()?;
        let instance = match &args.instance {
            Some(i) => i.clone(),
            None => InstanceName::new(&format!("soak-{}", std::process::id()))
                .map_err(RuntimeError::from)?,
        };
        // A tick rate other than the configured one goes to the services through a private
        // copy of the config directory (the services read `[realtime] rate_hz` from
        // services.toml).
        let derived = match args.rate_hz {
            Some(rate_hz) => Some(DerivedConfig::with_rate(&ctx.config_dir, rate_hz)?),
            None => None,
        };
        let config_dir = derived
            .as_ref()
            .map_or_else(|| ctx.config_dir.clone(), |d| d.dir.clone());
        let options = ServiceOptions::resolve(&ServiceArgs {
            config: Some(config_dir),
            instance: Some(instance),
            mode: Some(LoopMode::Realtime),
            wait: None,
            iox_prefix: args.iox_prefix.clone(),
        })?;
        let setup: Setup = options.load_setup().map_err(|e| match (&derived, e) {
            // Name the user's file and the option, not the private copy.
            (Some(_), RuntimeError::Config(source)) => CliError::RateOverride {
                rate_hz: args.rate_hz.unwrap_or_default(),
                file: ctx.config_file("services.toml"),
                source: Box::new(source),
            },
            (_, other) => CliError::from(other),
        })?;
        let Some(scenario) = setup.scenarios.get(&args.scenario) else {
            return Err(CliError::Usage(format!(
                "unknown scenario `{}`; known: {}",
                args.scenario,
                setup.scenarios.names().join(", ")
            )));
        };
        let first_seed = args.seed.unwrap_or(scenario.spec.seed);
        let checkpoint = crate::runtime::services::agent_loop::resolve_checkpoint(
            &setup,
            controller,
            args.checkpoint.as_deref(),
        )?;
        let spec = LaunchSpec {
            options,
            scenario: args.scenario.clone(),
            controller,
            seed: Some(first_seed),
            checkpoint,
            bin_dir: launcher::sibling_bin_dir()?,
            extra_args: [Vec::<OsString>::new(), Vec::new(), Vec::new()],
            remote: [false; 3],
            attached: false,
        };
        let rate_hz = match spec.options.settings.realtime.rate_hz {
            r if r > 0.0 => r,
            _ => 1.0 / setup.control_period_s(),
        };
        Ok(Self {
            _derived: derived,
            setup,
            spec,
            rate_hz,
            warmup_s: warmup_s(args),
        })
    }
}

/// The progress line on stderr (not with `--json` or without a terminal).
fn progress_bar(args: &Args) -> Option<indicatif::ProgressBar> {
    (!args.json && std::io::stderr().is_terminal()).then(|| {
        let bar = indicatif::ProgressBar::new(args.duration_s.ceil() as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:30} {pos}/{len} s  {msg}  [{elapsed_precise}]",
            )
            .expect("static template"),
        );
        bar
    })
}

/// Runs episodes back to back until the duration has passed, rewriting the samples' CSV after
/// each. Returns the totals and why the run stopped early, if it did.
fn run_episodes(
    session: &mut launcher::Session<'_>,
    plan: &SoakPlan,
    args: &Args,
    start: Instant,
    stop: &std::sync::atomic::AtomicBool,
    samples: &Mutex<Vec<RssSample>>,
    progress: Option<&indicatif::ProgressBar>,
) -> (EpisodeTotals, Option<String>) {
    let mut totals = EpisodeTotals::default();
    let mut seed = plan.spec.seed.expect("the plan sets the first seed");
    while start.elapsed().as_secs_f64() < args.duration_s {
        if crate::runtime::supervision::signal::stop_requested(stop) {
            return (totals, Some("interrupted".into()));
        }
        match session.run_episode(&plan.spec.scenario, Some(seed)) {
            Ok(summary) => {
                totals.add(&summary);
                if let Some(bar) = progress {
                    bar.set_message(format!(
                        "episodes {}  steps {}  deadline misses {}",
                        totals.episodes, totals.steps, totals.deadline_misses
                    ));
                }
            }
            Err(e) => {
                let failure = format!("episode {}: {e}", totals.episodes + 1);
                return (totals, Some(failure));
            }
        }
        seed = seed.wrapping_add(1);
        if let Some(path) = &args.out {
            let csv = samples_csv(&lock(samples));
            if let Err(e) = write_csv(path, csv.as_bytes()) {
                return (totals, Some(e.to_string()));
            }
        }
    }
    (totals, None)
}

/// The RSS sampler thread ([`sample_loop`]) and the channel that stops it.
struct RssSampler {
    stop: mpsc::Sender<()>,
    thread: std::thread::JoinHandle<Option<String>>,
}

impl RssSampler {
    fn start(
        pids: Vec<(&'static str, u32)>,
        start: Instant,
        every: Duration,
        samples: &Arc<Mutex<Vec<RssSample>>>,
        progress: Option<indicatif::ProgressBar>,
    ) -> Result<Self, CliError> {
        let (stop, stopped) = mpsc::channel::<()>();
        let samples = Arc::clone(samples);
        let thread = std::thread::Builder::new()
            .name("rss-sampler".into())
            .spawn(move || sample_loop(&pids, start, every, &stopped, &samples, progress.as_ref()))
            .map_err(|source| RuntimeError::Thread {
                what: "RSS sampler",
                source,
            })?;
        Ok(Self { stop, thread })
    }

    /// Takes the last sample, stops the thread and returns its first read error, if any.
    fn finish(self) -> Option<String> {
        let _ = self.stop.send(());
        self.thread
            .join()
            .unwrap_or_else(|_| Some("the RSS sampler panicked".into()))
    }
}

/// Default warm-up, s.
pub const DEFAULT_WARMUP_S: f64 = 60.0;

/// The warm-up of a run: `--warmup-s`, else [`DEFAULT_WARMUP_S`] or half the duration when
/// that is shorter.
fn warmup_s(args: &Args) -> f64 {
    args.warmup_s
        .unwrap_or_else(|| DEFAULT_WARMUP_S.min(args.duration_s / 2.0))
}

/// Argument checks the parser cannot do (exit 2).
fn check_args(args: &Args) -> Result<(), CliError> {
    let positive = |name: &str, v: f64| {
        if v.is_finite() && v > 0.0 {
            Ok(())
        } else {
            Err(CliError::Usage(format!(
                "--{name} {v}: must be a positive number of seconds"
            )))
        }
    };
    positive("duration-s", args.duration_s)?;
    positive("sample-every-s", args.sample_every_s)?;
    let warmup_s = warmup_s(args);
    if !(warmup_s.is_finite() && warmup_s >= 0.0 && warmup_s < args.duration_s) {
        return Err(CliError::Usage(format!(
            "--warmup-s {warmup_s}: must be in [0, --duration-s {}) so that growth is measured \
             after it",
            args.duration_s
        )));
    }
    if args.sample_every_s > args.duration_s {
        return Err(CliError::Usage(format!(
            "--sample-every-s {}: must not exceed --duration-s {}",
            args.sample_every_s, args.duration_s
        )));
    }
    if let Some(r) = args.rate_hz
        && !(r.is_finite() && (r == 0.0 || (0.1..=10_000.0).contains(&r)))
    {
        return Err(CliError::Usage(format!(
            "--rate-hz {r}: must be 0 (the control rate) or in [0.1, 10000] Hz"
        )));
    }
    Ok(())
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

fn write_csv(path: &Path, bytes: &[u8]) -> Result<(), CliError> {
    super::write_atomic(path, bytes)
}

/// The timer thread: a sample of every service at start, every `every`, and one more when
/// told to stop (or when the channel closes). Returns the first read error, if any (a service
/// that died is also reported by the episode that fails).
fn sample_loop(
    pids: &[(&'static str, u32)],
    start: Instant,
    every: Duration,
    stop: &mpsc::Receiver<()>,
    samples: &Mutex<Vec<RssSample>>,
    progress: Option<&indicatif::ProgressBar>,
) -> Option<String> {
    let mut error = None;
    let take = |error: &mut Option<String>| {
        let time_s = start.elapsed().as_secs_f64();
        for &(service, pid) in pids {
            match read_rss_kib(pid) {
                Ok(rss_kib) => lock(samples).push(RssSample {
                    time_s,
                    service,
                    rss_kib,
                }),
                Err(e) => {
                    error.get_or_insert(format!("RSS of {service} (pid {pid}): {e}"));
                }
            }
        }
    };
    let mut next = start;
    loop {
        take(&mut error);
        next += every;
        loop {
            let now = Instant::now();
            if now >= next {
                break;
            }
            match stop.recv_timeout((next - now).min(PROGRESS_PERIOD)) {
                Ok(()) | Err(RecvTimeoutError::Disconnected) => {
                    take(&mut error);
                    return error;
                }
                Err(RecvTimeoutError::Timeout) => {
                    if let Some(bar) = progress {
                        bar.set_position(start.elapsed().as_secs());
                    }
                }
            }
        }
    }
}

/// A private copy of a config directory with another realtime rate, removed on drop.
struct DerivedConfig {
    dir: PathBuf,
}

impl DerivedConfig {
    fn with_rate(source: &Path, rate_hz: f64) -> Result<Self, CliError> {
        let dir = std::env::temp_dir().join(format!("ac3-soak-{}-configs", std::process::id()));
        std::fs::create_dir_all(&dir).map_err(|e| CliError::io(&dir, "create", e))?;
        let derived = Self { dir };
        let entries = std::fs::read_dir(source).map_err(|e| CliError::io(source, "read", e))?;
        for entry in entries {
            let entry = entry.map_err(|e| CliError::io(source, "read", e))?;
            let path = entry.path();
            if path.is_file() {
                let to = derived.dir.join(entry.file_name());
                std::fs::copy(&path, &to).map_err(|e| CliError::io(&path, "copy", e))?;
            }
        }
        let services = source.join("services.toml");
        let text =
            std::fs::read_to_string(&services).map_err(|e| CliError::io(&services, "read", e))?;
        let mut table: toml::Table =
            crate::config::deserialize(&text, &services, crate::config::Format::Toml)?;
        let realtime = table
            .entry("realtime")
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        let Some(realtime) = realtime.as_table_mut() else {
            return Err(crate::config::Check::new(&services)
                .invalid("realtime", "must be a table")
                .into());
        };
        realtime.insert("rate_hz".into(), toml::Value::Float(rate_hz));
        let text = toml::to_string(&table).map_err(|source| CliError::Toml {
            path: services.clone(),
            source,
        })?;
        let to = derived.dir.join("services.toml");
        std::fs::write(&to, text).map_err(|e| CliError::io(&to, "write", e))?;
        Ok(derived)
    }
}

impl Drop for DerivedConfig {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// What a soak measured.
struct Report<'a> {
    scenario: &'a str,
    controller: ControllerKind,
    rate_hz: f64,
    requested_duration_s: f64,
    elapsed_s: f64,
    warmup_s: f64,
    sample_every_s: f64,
    max_rss_growth_kib: u64,
    totals: &'a EpisodeTotals,
    rss: Vec<(&'static str, Option<RssFigures>)>,
    samples: usize,
    out: Option<&'a Path>,
}

impl Report<'_> {
    /// Why the soak failed (empty: it passed).
    fn failures(&self) -> Vec<String> {
        let mut failures = Vec::new();
        for (service, figures) in &self.rss {
            match figures {
                None => failures.push(format!("{service}: no RSS sample after the warm-up")),
                Some(f) if f.peak_growth_kib > self.max_rss_growth_kib as i64 => {
                    failures.push(format!(
                        "{service}: RSS grew by up to {} KiB after the warm-up (limit {} KiB)",
                        f.peak_growth_kib, self.max_rss_growth_kib
                    ))
                }
                Some(_) => {}
            }
        }
        let t = self.totals;
        if t.episodes == 0 {
            failures.push("no episode ran".into());
        }
        if t.deadline_misses > 0 {
            failures.push(format!("{} deadline misses", t.deadline_misses));
        }
        if t.incomplete > 0 {
            failures.push(format!(
                "{} of {} episodes did not complete",
                t.incomplete, t.episodes
            ));
        }
        failures
    }

    fn stage_figures(&self) -> super::latency_json::StageFigures {
        let t = self.totals;
        let us = |ns: u64| (ns as f64).round() / 1000.0;
        let mut out = super::latency_json::StageFigures::new();
        if t.e2e_samples > 0 {
            out.insert(
                "e2e".into(),
                super::latency_json::LatencyFigures {
                    count: t.e2e_samples,
                    p50_us: us(t.e2e_p50_ns),
                    p90_us: us(t.e2e_p90_ns),
                    p99_us: us(t.e2e_p99_ns),
                    p999_us: us(t.e2e_p999_ns),
                    max_us: us(t.e2e_max_ns),
                },
            );
        }
        out
    }

    fn json(&self, failures: &[String]) -> String {
        let t = self.totals;
        let rss: serde_json::Map<String, serde_json::Value> = self
            .rss
            .iter()
            .map(|(service, f)| {
                let value = match f {
                    Some(f) => serde_json::json!({
                        "after_warmup_kib": f.after_warmup_kib,
                        "end_kib": f.end_kib,
                        "growth_kib": f.growth_kib,
                        "max_kib": f.max_kib,
                        "peak_growth_kib": f.peak_growth_kib,
                        "samples": f.samples,
                    }),
                    None => serde_json::Value::Null,
                };
                ((*service).to_string(), value)
            })
            .collect();
        serde_json::json!({
            "scenario": self.scenario,
            "controller": self.controller.name(),
            "mode": "realtime",
            "rate_hz": self.rate_hz,
            "duration_s": self.requested_duration_s,
            "elapsed_s": (self.elapsed_s * 1000.0).round() / 1000.0,
            "warmup_s": self.warmup_s,
            "sample_every_s": self.sample_every_s,
            "episodes": t.episodes,
            "incomplete_episodes": t.incomplete,
            "steps": t.steps,
            "deadline_misses": t.deadline_misses,
            "fallbacks": {
                "agent": t.agent_fallbacks,
                "mpc": t.mpc_fallbacks,
                "safe_stop": t.safe_stops,
            },
            "rejected_messages": t.rejected_messages,
            "sequence_errors": t.sequence_errors,
            // The shape of every latency report (docs/json.md). The services report per
            // episode, so the percentiles are the worst episode's (upper bounds of the pooled
            // ones), count and max are over the whole soak.
            "stages": self.stage_figures(),
            "rss_kib": rss,
            "max_rss_growth_kib": self.max_rss_growth_kib,
            "rss_samples": self.samples,
            "out": self.out.map(|p| p.display().to_string()),
            "passed": failures.is_empty(),
            "failures": failures,
        })
        .to_string()
    }

    fn text(&self, failures: &[String]) -> String {
        let t = self.totals;
        let mut out = format!(
            "ac3 soak: {} with {} (realtime, {:.1} Hz) for {:.1} s (requested {} s, warm-up {} s)\n",
            self.scenario,
            self.controller.label(),
            self.rate_hz,
            self.elapsed_s,
            self.requested_duration_s,
            self.warmup_s
        );
        let _ = writeln!(
            out,
            "  episodes         {} ({} incomplete), {} steps",
            t.episodes, t.incomplete, t.steps
        );
        let _ = writeln!(out, "  deadline misses  {}", t.deadline_misses);
        let _ = writeln!(
            out,
            "  fallbacks        agent {}, mpc {}, safe stop {}",
            t.agent_fallbacks, t.mpc_fallbacks, t.safe_stops
        );
        let _ = writeln!(
            out,
            "  rejected msgs    {}, sequence errors {}",
            t.rejected_messages, t.sequence_errors
        );
        let _ = writeln!(
            out,
            "  e2e latency (µs) p50 ≤ {:.1}, p99 ≤ {:.1} (worst episode), max {:.1}, {} samples",
            t.e2e_p50_ns as f64 / 1000.0,
            t.e2e_p99_ns as f64 / 1000.0,
            t.e2e_max_ns as f64 / 1000.0,
            t.e2e_samples
        );
        let _ = writeln!(
            out,
            "  RSS (KiB)        after warm-up        end     growth        max  peak growth   samples"
        );
        for (service, f) in &self.rss {
            match f {
                Some(f) => {
                    let _ = writeln!(
                        out,
                        "    {:<14}{:>13} {:>10} {:>+10} {:>10} {:>+12} {:>9}",
                        service,
                        f.after_warmup_kib,
                        f.end_kib,
                        f.growth_kib,
                        f.max_kib,
                        f.peak_growth_kib,
                        f.samples
                    );
                }
                None => {
                    let _ = writeln!(out, "    {service:<14}  no sample after the warm-up");
                }
            }
        }
        let _ = writeln!(
            out,
            "  limit            peak growth ≤ {} KiB, no deadline miss",
            self.max_rss_growth_kib
        );
        if let Some(path) = self.out {
            let _ = writeln!(
                out,
                "  samples          {} in {}",
                self.samples,
                path.display()
            );
        }
        if failures.is_empty() {
            out += "  passed\n";
        } else {
            let _ = writeln!(out, "  FAILED: {}", failures.join("; "));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(time_s: f64, service: &'static str, rss_kib: u64) -> RssSample {
        RssSample {
            time_s,
            service,
            rss_kib,
        }
    }

    #[test]
    fn vm_rss_is_read_from_a_status_text() {
        let text = "Name:\tac3-mpc\nVmPeak:\t  200 kB\nVmRSS:\t   12345 kB\nRssAnon:\t 100 kB\n";
        assert_eq!(parse_vm_rss_kib(text), Some(12345));
        assert_eq!(parse_vm_rss_kib("Name:\tx\n"), None);
        assert_eq!(parse_vm_rss_kib("VmRSS:\t12 MB\n"), None);
        let own = read_rss_kib(std::process::id()).unwrap();
        assert!(own > 0);
        assert!(read_rss_kib(u32::MAX).is_err());
    }

    #[test]
    fn growth_is_measured_from_the_first_sample_after_the_warm_up() {
        let samples = [
            sample(0.0, "ac3-plant", 1000),
            sample(0.0, "ac3-mpc", 5000),
            sample(5.0, "ac3-plant", 3000),
            sample(10.0, "ac3-plant", 3200),
            sample(10.0, "ac3-mpc", 5100),
            sample(15.0, "ac3-plant", 3100),
        ];
        let f = rss_figures(&samples, "ac3-plant", 5.0).unwrap();
        assert_eq!(
            f,
            RssFigures {
                after_warmup_kib: 3000,
                end_kib: 3100,
                growth_kib: 100,
                max_kib: 3200,
                peak_growth_kib: 200,
                samples: 4,
            }
        );
        let m = rss_figures(&samples, "ac3-mpc", 5.0).unwrap();
        assert_eq!((m.after_warmup_kib, m.growth_kib, m.samples), (5100, 0, 2));
        assert_eq!(rss_figures(&samples, "ac3-agent", 0.0), None);
        assert_eq!(rss_figures(&samples, "ac3-mpc", 20.0), None);
        let shrink = [sample(1.0, "a", 10), sample(2.0, "a", 4)];
        let f = rss_figures(&shrink, "a", 0.0).unwrap();
        assert_eq!((f.growth_kib, f.peak_growth_kib), (-6, 0));
    }

    #[test]
    fn csv_has_one_row_per_sample() {
        let csv = samples_csv(&[sample(0.5, "ac3-plant", 7), sample(1.25, "ac3-mpc", 9)]);
        assert_eq!(
            csv,
            "time_s,service,rss_kib\n0.500,ac3-plant,7\n1.250,ac3-mpc,9\n"
        );
    }

    #[test]
    fn totals_bound_the_pooled_percentiles_and_count_incomplete_episodes() {
        let row = Stage::EndToEnd.to_wire() as usize;
        let mut a = RunSummary {
            steps: 10,
            deadline_misses: 1,
            status: RunStatus::Completed as u32,
            ..Default::default()
        };
        a.latency_ns[row] = [100, 200, 300, 400, 500, 600];
        a.latency_count[row] = 10;
        let mut b = RunSummary {
            steps: 5,
            status: RunStatus::SafeStop as u32,
            safe_stops: 1,
            ..Default::default()
        };
        b.latency_ns[row] = [150, 160, 170, 180, 190, 900];
        b.latency_count[row] = 5;
        let mut t = EpisodeTotals::default();
        t.add(&a);
        t.add(&b);
        assert_eq!((t.episodes, t.incomplete, t.steps), (2, 1, 15));
        assert_eq!((t.deadline_misses, t.safe_stops, t.e2e_samples), (1, 1, 15));
        assert_eq!((t.e2e_p50_ns, t.e2e_p99_ns, t.e2e_max_ns), (150, 300, 900));
    }

    #[test]
    fn derived_config_carries_the_rate_and_is_removed() {
        let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
        let d = DerivedConfig::with_rate(&shipped, 25.0).unwrap();
        let dir = d.dir.clone();
        let s = crate::runtime::ServicesSettings::load(&dir.join("services.toml")).unwrap();
        assert_eq!(s.realtime.rate_hz, 25.0);
        assert!(dir.join("scenarios.toml").is_file());
        drop(d);
        assert!(!dir.exists());
    }
}
