//! `ac3 bench`: the latency harness. Per stage and end to end, where the time of a control
//! step goes, on the three services (`runtime::bench::harness::run_services`) or, with
//! `--in-process`, the same step in this process without IPC; `--compare` runs both, one after
//! the other, and prints the services / in-process ratios. See `docs/latency.md`.
//!
//! Exit 0 when the steps were recorded, 1 when a run failed or was interrupted, 2 on bad input.

use std::path::PathBuf;
use std::time::Duration;

use crate::control::ControllerKind;
use crate::ipc::WaitMode;
use crate::runtime::LoopMode;
use crate::runtime::bench::harness::{self, BenchReport, BenchSpec, OsProbeSpec};

use super::{CliError, Context};

/// Arguments of `ac3 bench`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Record at least this many control steps (whole episodes, back to back).
    #[arg(long, default_value_t = 2000, value_name = "N",
          value_parser = clap::value_parser!(u64).range(1..))]
    pub steps: u64,
    /// Realtime tick rate, Hz (default: services.toml `realtime.rate_hz`, 0 = the control
    /// rate). Realtime only.
    #[arg(long, value_name = "R")]
    pub rate_hz: Option<f64>,
    /// lockstep (as fast as the loop runs) or realtime (ticking at the rate, budgets enforced).
    #[arg(long, default_value = "lockstep", value_name = "lockstep|realtime")]
    pub mode: LoopMode,
    /// How the services wait for messages (default: services.toml `[wait] mode`).
    #[arg(long, value_name = "events|spin|hybrid")]
    pub wait: Option<WaitMode>,
    /// Run the control step in this process, without IPC (isolates the framework's cost).
    #[arg(long, conflicts_with = "compare")]
    pub in_process: bool,
    /// Run in-process, then on the services, and print both with their ratios.
    #[arg(long)]
    pub compare: bool,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
    /// Write one HdrHistogram interval log per stage (`<stage>.hlog`) and `summary.json`
    /// into DIR (with --compare: DIR/in_process and DIR/services).
    #[arg(long, value_name = "DIR")]
    pub hdr_out: Option<PathBuf>,
    /// Scenario of scenarios.toml.
    #[arg(long, default_value = "T3_V")]
    pub scenario: String,
    /// Controller: mpc, ac, ac2mpc or ac3mpc.
    #[arg(long, default_value = "ac3mpc")]
    pub controller: String,
    /// Policy checkpoint (default: checkpoints/<controller>/final.safetensors).
    #[arg(long, value_name = "FILE")]
    pub checkpoint: Option<PathBuf>,
    /// iceoryx2 resource prefix of the services (default: iceoryx2's).
    #[arg(long, value_name = "PREFIX")]
    pub iox_prefix: Option<String>,
    /// Realtime: do not run the OS wake-up latency probe (one sleeping thread per CPU).
    #[arg(long)]
    pub no_os_probe: bool,
    /// Realtime: the OS probe's sleep period, µs (default 1000).
    #[arg(long, value_name = "US", conflicts_with = "no_os_probe")]
    pub os_probe_period_us: Option<u64>,
    /// Realtime: a probe wake-up later than this is an OS stall, µs (default: half the tick).
    #[arg(long, value_name = "US", conflicts_with = "no_os_probe")]
    pub os_stall_us: Option<u64>,
    /// Realtime: SCHED_FIFO priority of the probe threads, 1-99 (default 0: normal scheduler).
    #[arg(
        long,
        value_name = "P",
        default_value_t = 0,
        conflicts_with = "no_os_probe"
    )]
    pub os_probe_priority: u32,
}

/// Runs `ac3 bench`.
pub fn run(args: &Args, ctx: &Context) -> Result<(), CliError> {
    let controller: ControllerKind = args.controller.parse().map_err(CliError::from)?;
    if let Some(r) = args.rate_hz
        && !r.is_finite()
    {
        return Err(CliError::Usage(format!(
            "--rate-hz {r} is not a finite rate"
        )));
    }
    let spec = BenchSpec {
        config_dir: ctx.config_dir.clone(),
        mode: args.mode,
        rate_hz: args.rate_hz,
        wait: args.wait,
        steps: args.steps,
        scenario: args.scenario.clone(),
        controller,
        checkpoint: args.checkpoint.clone(),
        iox_prefix: args.iox_prefix.clone(),
        progress: !args.json,
        os_probe: OsProbeSpec {
            enabled: !args.no_os_probe,
            period: args.os_probe_period_us.map(Duration::from_micros),
            stall_threshold: args.os_stall_us.map(Duration::from_micros),
            fifo_priority: args.os_probe_priority,
        },
    };
    if args.in_process && args.wait.is_some() {
        return Err(CliError::Usage(
            "--wait applies to the services; --in-process has no IPC".into(),
        ));
    }
    let prepared = harness::prepare(&spec).map_err(CliError::from)?;
    if args.compare {
        let in_process = harness::run_in_process(&spec, &prepared).map_err(CliError::from)?;
        let services = harness::run_services(&spec, &prepared).map_err(CliError::from)?;
        let ratios = Ratios::of(&services, &in_process);
        if let Some(dir) = &args.hdr_out {
            write_outputs(&in_process, &dir.join("in_process"))?;
            write_outputs(&services, &dir.join("services"))?;
            let all = compare_json(&services, &in_process, &ratios);
            std::fs::create_dir_all(dir).map_err(|e| CliError::io(dir, "create", e))?;
            super::write_atomic(&dir.join("summary.json"), all.to_string().as_bytes())?;
        }
        if args.json {
            outln!("{}", compare_json(&services, &in_process, &ratios))?;
        } else {
            super::report(&in_process.text())?;
            super::report(&services.text())?;
            super::report(&ratios.text())?;
        }
        return Ok(());
    }
    let report = if args.in_process {
        harness::run_in_process(&spec, &prepared)
    } else {
        harness::run_services(&spec, &prepared)
    }
    .map_err(CliError::from)?;
    if let Some(dir) = &args.hdr_out {
        write_outputs(&report, dir)?;
    }
    if args.json {
        outln!("{}", report_json(&report))?;
    } else {
        super::report(&report.text())?;
        if let Some(dir) = &args.hdr_out {
            outln!(
                "  hdr logs         {}/<stage>.hlog, summary.json",
                dir.display()
            )?;
        }
    }
    Ok(())
}

/// The JSON summary of one report, its `stages` in the one latency shape of every report
/// (`docs/json.md`).
fn report_json(report: &BenchReport) -> serde_json::Value {
    use super::latency_json::{LatencyFigures, StageFigures};
    let mut stages: StageFigures = harness::reported_stages(&report.histograms)
        .into_iter()
        .filter_map(|(name, h)| LatencyFigures::from_histogram(h).map(|f| (name.to_string(), f)))
        .collect();
    if let Some(probe) = &report.os_probe
        && let Some(f) = LatencyFigures::from_histogram(&probe.overshoot)
    {
        stages.insert(harness::OS_WAKEUP.to_string(), f);
    }
    let mut v = report.to_json();
    v["stages"] = serde_json::to_value(stages).expect("latency figures serialise");
    v
}

/// The per-stage interval logs and the JSON summary of one report into `dir`.
fn write_outputs(report: &BenchReport, dir: &std::path::Path) -> Result<(), CliError> {
    report.write_interval_logs(dir).map_err(CliError::from)?;
    super::write_atomic(
        &dir.join("summary.json"),
        report_json(report).to_string().as_bytes(),
    )
}

/// Services over in-process, end to end (the framework-overhead targets).
struct Ratios {
    e2e_p50: Option<f64>,
    e2e_p999: Option<f64>,
}

impl Ratios {
    fn of(services: &BenchReport, in_process: &BenchReport) -> Self {
        let ratio = |p| match (services.e2e_us(p), in_process.e2e_us(p)) {
            (Some(s), Some(i)) if i > 0.0 => Some((s / i * 1000.0).round() / 1000.0),
            _ => None,
        };
        Self {
            e2e_p50: ratio(50.0),
            e2e_p999: ratio(99.9),
        }
    }

    fn text(&self) -> String {
        let show = |r: Option<f64>, target: f64| match r {
            Some(r) => format!(
                "{r:.2}x (target <= {target}x: {})",
                if r <= target { "met" } else { "NOT met" }
            ),
            None => "n/a".into(),
        };
        format!(
            "services / in-process e2e: p50 {}, p99.9 {}\n",
            show(self.e2e_p50, 1.5),
            show(self.e2e_p999, 2.0)
        )
    }
}

fn compare_json(
    services: &BenchReport,
    in_process: &BenchReport,
    ratios: &Ratios,
) -> serde_json::Value {
    serde_json::json!({
        "services": report_json(services),
        "in_process": report_json(in_process),
        "ratios": {
            "e2e_p50": ratios.e2e_p50,
            "e2e_p999": ratios.e2e_p999,
        },
    })
}
