//! `ac3 run`: one episode on the three services (plant, MPC, agent) over shared memory.
//!
//! Starts `ac3-plant`, `ac3-mpc` and `ac3-agent` (found next to this executable), runs the
//! episode through the episode-control service and prints the plant's run summary: δV_rms,
//! jerk, steps, fallbacks, deadline misses and end-to-end latency percentiles. Exit 0 on a
//! completed episode, 1 on a run that ended otherwise or failed, 2 on bad input.
//!
//! `--supervise` restarts a service that dies (bounded, with backoff; see
//! [`crate::runtime::supervision::launcher::SupervisePolicy`]) and reports the restarts.

use std::path::PathBuf;

use crate::control::ControllerKind;
use crate::episode::Setup;
use crate::ipc::{InstanceName, PERCENTILES, RunStatus, RunSummary, STAGE_COUNT, Stage, WaitMode};
use crate::runtime::supervision::launcher::{self, LaunchSpec, RestartCounts, SupervisePolicy};
use crate::runtime::{LoopMode, ServiceArgs, ServiceOptions};

use super::{CliError, Context};

/// Arguments of `ac3 run`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Scenario of `scenarios.toml`.
    #[arg(long, default_value = "T3_V")]
    pub scenario: String,
    /// Controller: mpc, ac, ac2mpc, ac3mpc or mpc_dob (MPC+DOB, no agent).
    #[arg(long, default_value = "ac3mpc")]
    pub controller: String,
    /// lockstep (simulated time, bit-identical) or realtime (wall clock) [default: lockstep].
    /// With --attach: the mode the attached services run in (the systemd units: realtime).
    #[arg(long, value_name = "lockstep|realtime")]
    pub mode: Option<LoopMode>,
    /// How the services wait for messages (default: services.toml `[wait] mode`).
    #[arg(long, value_name = "events|spin|hybrid")]
    pub wait: Option<WaitMode>,
    /// Instance name (default: `run-<pid>`, unique per run, so that concurrent runs and
    /// services started by hand under the configured instance never collide).
    #[arg(long, value_name = "NAME")]
    pub instance: Option<InstanceName>,
    /// Seed of the episode (default: the scenario's).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Policy checkpoint (default: checkpoints/<controller>/final.safetensors).
    #[arg(long, value_name = "FILE")]
    pub checkpoint: Option<PathBuf>,
    /// iceoryx2 resource prefix for this run's processes (default: iceoryx2's).
    #[arg(long, value_name = "PREFIX")]
    pub iox_prefix: Option<String>,
    /// Episodes to run back to back on the same three services (each with the same seed,
    /// so every episode must reproduce the first one's trajectory hash).
    #[arg(long, default_value_t = 1, value_name = "N",
          value_parser = clap::value_parser!(u64).range(1..))]
    pub episodes: u64,
    /// Restart a service that dies (the faults of docs/services.md recover without systemd).
    #[arg(long)]
    pub supervise: bool,
    /// With --supervise: restarts allowed per service; the next death fails the run.
    #[arg(long, default_value_t = SupervisePolicy::default().max_restarts, value_name = "N")]
    pub max_restarts: u32,
    /// With --supervise: wait before the first restart of a service, ms (doubled for each
    /// further restart of it, at most 5 s).
    #[arg(long, default_value_t = 100, value_name = "MS",
          value_parser = clap::value_parser!(u64).range(0..=60_000))]
    pub restart_backoff_ms: u64,
    /// Print one JSON object per episode (one per line) instead of text.
    #[arg(long)]
    pub json: bool,
    /// Services not started here (comma-separated: plant, mpc, agent): they run on another
    /// host, reached through `ac3-bridge`, and must be up before this run starts (see
    /// docs/deployment.md, "Two hosts").
    #[arg(long, value_delimiter = ',', value_name = "SERVICE")]
    pub remote: Vec<RemoteService>,
    /// Drive the services of `--instance` that already run on this host (the systemd units
    /// of docs/deployment.md, or services started by hand): start none, stop none. Needs
    /// --instance and --mode; the agent uses the checkpoint it was started with. With
    /// --remote mpc,agent: the plant runs here, the MPC and the agent on another host.
    #[arg(long, conflicts_with_all = ["supervise", "checkpoint"])]
    pub attach: bool,
}

/// A service that `ac3 run --remote` does not start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RemoteService {
    Plant,
    Mpc,
    Agent,
}

impl RemoteService {
    /// Its index in [`launcher::SERVICE_BINARIES`].
    pub fn index(self) -> usize {
        match self {
            RemoteService::Plant => 0,
            RemoteService::Mpc => 1,
            RemoteService::Agent => 2,
        }
    }
}

/// Runs `ac3 run`.
pub fn run(args: &Args, ctx: &Context) -> Result<(), CliError> {
    let (spec, setup) = launch_spec(args, ctx)?;
    let mut session = launcher::Session::start(&spec, &setup).map_err(CliError::from)?;
    if args.supervise {
        let initial_backoff = std::time::Duration::from_millis(args.restart_backoff_ms);
        session.supervise(SupervisePolicy {
            max_restarts: args.max_restarts,
            initial_backoff,
            max_backoff: initial_backoff.max(SupervisePolicy::default().max_backoff),
        });
    }
    let mut incomplete = None;
    // Partial summaries of episodes whose plant died, reported with the episode run again.
    let mut killed_reported = 0;
    let progress = super::progress_bar(args.episodes, args.episodes > 1 && !args.json, "episodes");
    for episode in 1..=args.episodes {
        let summary = match session.run_episode(&spec.scenario, spec.seed) {
            Ok(summary) => summary,
            Err(e) => {
                if let Some(bar) = &progress {
                    bar.finish_and_clear();
                }
                session.abort();
                return Err(CliError::from(e));
            }
        };
        if let Some(bar) = &progress {
            bar.inc(1);
        }
        let restarts = session.restarts();
        let killed = &session.killed_episodes()[killed_reported..];
        killed_reported += killed.len();
        // Reports go to stdout with the bar on stderr hidden meanwhile.
        let text = episode_report(args, &spec, episode, &summary, &restarts, killed);
        let written = match &progress {
            Some(bar) => bar.suspend(|| super::write_stdout(&text)),
            None => super::write_stdout(&text),
        };
        if let Some(verdict) = verdict(episode, &summary) {
            incomplete.get_or_insert(verdict);
        }
        match written {
            Ok(true) => {}
            // Nobody reads the reports any more (`ac3 run … | head -1`): the run ends
            // cleanly here, the services shut down, and the verdict so far stands.
            Ok(false) => break,
            Err(e) => {
                session.abort();
                return Err(e);
            }
        }
    }
    if let Some(bar) = &progress {
        bar.finish_and_clear();
    }
    session.shutdown().map_err(CliError::from)?;
    match incomplete {
        None => Ok(()),
        Some(verdict) => Err(verdict),
    }
}

/// The launch of `args` and the setup it was checked against: the services' options, the
/// scenario (one of the configured ones), the checkpoint and which services run on another
/// host.
fn launch_spec(args: &Args, ctx: &Context) -> Result<(LaunchSpec, Setup), CliError> {
    let controller: ControllerKind = args.controller.parse().map_err(CliError::from)?;
    let instance = match &args.instance {
        Some(i) => i.clone(),
        None if args.attach => {
            return Err(CliError::Usage(
                "--attach needs --instance NAME: the instance the running services serve \
                 (the systemd units' ac3-plant@NAME)"
                    .into(),
            ));
        }
        None => InstanceName::new(&format!("run-{}", std::process::id()))
            .map_err(crate::runtime::RuntimeError::from)?,
    };
    let mode = match args.mode {
        Some(mode) => mode,
        None if args.attach => {
            return Err(CliError::Usage(
                "--attach needs --mode lockstep|realtime: the mode the running services were \
                 started in (the systemd units: realtime)"
                    .into(),
            ));
        }
        None => LoopMode::Lockstep,
    };
    let service_args = ServiceArgs {
        config: Some(ctx.config_dir.clone()),
        instance: Some(instance),
        mode: Some(mode),
        wait: args.wait,
        iox_prefix: args.iox_prefix.clone(),
    };
    let options = ServiceOptions::resolve(&service_args).map_err(CliError::from)?;
    let setup: Setup = options.load_setup().map_err(CliError::from)?;
    if setup.scenarios.get(&args.scenario).is_none() {
        return Err(CliError::Usage(format!(
            "unknown scenario `{}`; known: {}",
            args.scenario,
            setup.scenarios.names().join(", ")
        )));
    }
    // An attached agent has loaded its own checkpoint (and refuses a Reset it does not fit).
    let checkpoint = if args.attach {
        None
    } else {
        crate::runtime::services::agent_loop::resolve_checkpoint(
            &setup,
            controller,
            args.checkpoint.as_deref(),
        )?
    };
    let mut remote = [false; 3];
    for service in &args.remote {
        remote[service.index()] = true;
    }
    if remote[0] {
        // The plant publishes the summary this launcher waits for; it must be local.
        return Err(CliError::Usage(
            "--remote plant: the plant must run next to `ac3 run` (it reports the episode's \
             summary); run `ac3 run` on the plant's host"
                .into(),
        ));
    }
    let spec = LaunchSpec {
        options,
        scenario: args.scenario.clone(),
        controller,
        seed: args.seed,
        checkpoint,
        bin_dir: launcher::sibling_bin_dir().map_err(CliError::from)?,
        extra_args: Default::default(),
        remote,
        attached: args.attach,
    };
    Ok((spec, setup))
}

/// One episode's report (JSON or text), as printed to stdout.
fn episode_report(
    args: &Args,
    spec: &LaunchSpec,
    episode: u64,
    summary: &RunSummary,
    restarts: &RestartCounts,
    killed: &[RunSummary],
) -> String {
    use std::fmt::Write;
    if args.json {
        return format!("{}\n", json(spec, summary, restarts, killed));
    }
    let mut out = String::new();
    if args.episodes > 1 {
        let _ = writeln!(out, "episode {episode} of {}", args.episodes);
    }
    out.push_str(&text(spec, summary));
    for k in killed {
        let _ = writeln!(
            out,
            "  plant lost in episode {} (partial, as the MPC and agent saw it): \
             {} steps ({:.1} s), fallbacks agent {}, mpc {}, safe stop {}; \
             rejected {}, sequence errors {}, clamped {}",
            k.episode_id,
            k.steps,
            k.sim_time_s,
            k.agent_fallbacks,
            k.mpc_fallbacks,
            k.safe_stops,
            k.rejected_messages,
            k.sequence_errors,
            k.clamped_inputs
        );
    }
    if args.supervise {
        let _ = writeln!(
            out,
            "  restarts         plant {}, mpc {}, agent {}; episodes run again {}",
            restarts.plant(),
            restarts.mpc(),
            restarts.agent(),
            restarts.episodes
        );
    }
    out
}

/// The verdict on an episode that did not complete (`None` when it did).
fn verdict(episode: u64, summary: &RunSummary) -> Option<CliError> {
    let refused_by =
        |flag: u32, service: &'static str| (summary.flags & flag != 0).then_some(service);
    let refused: Vec<&'static str> = [
        refused_by(RunSummary::FLAG_MPC_REFUSED, "ac3-mpc"),
        refused_by(RunSummary::FLAG_AGENT_REFUSED, "ac3-agent"),
    ]
    .into_iter()
    .flatten()
    .collect();
    if !refused.is_empty() {
        return Some(CliError::EpisodeRefused {
            episode,
            services: refused.join(" and "),
        });
    }
    match summary.status_kind() {
        Ok(RunStatus::Completed) => None,
        Ok(other) => Some(CliError::EpisodeIncomplete {
            episode,
            status: status_name(other),
        }),
        Err(v) => Some(CliError::UnknownRunStatus { episode, status: v }),
    }
}

fn status_name(status: RunStatus) -> &'static str {
    match status {
        RunStatus::Completed => "completed",
        RunStatus::Stopped => "stopped",
        RunStatus::SafeStop => "safe stop",
        RunStatus::Failed => "failed",
    }
}

/// Helpers on the summary for printing.
trait SummaryExt {
    fn status_kind(&self) -> Result<RunStatus, u32>;
    fn latency_us(&self, stage: Stage, percentile: f64) -> f64;
}

impl SummaryExt for RunSummary {
    fn status_kind(&self) -> Result<RunStatus, u32> {
        RunStatus::try_from(self.status)
    }

    fn latency_us(&self, stage: Stage, percentile: f64) -> f64 {
        let row = stage.to_wire() as usize;
        debug_assert!(row < STAGE_COUNT);
        let col = PERCENTILES
            .iter()
            .position(|&p| p == percentile)
            .expect("a reported percentile");
        self.latency_ns[row][col] as f64 / 1000.0
    }
}

/// The figures a summary and a partial one (a killed episode's) share.
fn faults_json(s: &RunSummary) -> serde_json::Value {
    serde_json::json!({
        "rejected_messages": s.rejected_messages,
        "sequence_errors": s.sequence_errors,
        "clamped_inputs": s.clamped_inputs,
        "refused": {
            "mpc": s.flags & RunSummary::FLAG_MPC_REFUSED != 0,
            "agent": s.flags & RunSummary::FLAG_AGENT_REFUSED != 0,
        },
    })
}

fn json(
    spec: &LaunchSpec,
    s: &RunSummary,
    restarts: &RestartCounts,
    killed: &[RunSummary],
) -> String {
    let killed: Vec<serde_json::Value> = killed
        .iter()
        .map(|k| {
            let mut v = serde_json::json!({
                "episode_id": k.episode_id,
                "partial": k.flags & RunSummary::FLAG_PARTIAL != 0,
                "steps": k.steps,
                "sim_time_s": k.sim_time_s,
                "fallbacks": {
                    "agent": k.agent_fallbacks,
                    "mpc": k.mpc_fallbacks,
                    "safe_stop": k.safe_stops,
                },
            });
            if let (Some(m), serde_json::Value::Object(f)) = (v.as_object_mut(), faults_json(k)) {
                m.extend(f);
            }
            v
        })
        .collect();
    let mut v = serde_json::json!({
        "episode_id": s.episode_id,
        "scenario": spec.scenario,
        "controller": spec.controller.name(),
        "mode": spec.options.mode.as_str(),
        "status": s.status_kind().map(status_name).unwrap_or("unknown"),
        "steps": s.steps,
        "rms_mps": s.rms_speed_error_mps,
        "jerk_mps3": s.mean_abs_jerk_mps3,
        "trajectory_hash": format!("{:016x}", s.trajectory_hash),
        "fallbacks": {
            "agent": s.agent_fallbacks,
            "mpc": s.mpc_fallbacks,
            "safe_stop": s.safe_stops,
        },
        "deadline_misses": s.deadline_misses,
        "restarts": {
            "plant": restarts.plant(),
            "mpc": restarts.mpc(),
            "agent": restarts.agent(),
            "episodes": restarts.episodes,
        },
        // Every stage the text shows, in the shape of all latency reports (docs/json.md).
        "stages": super::latency_json::LatencyFigures::of_summary(s),
        "killed_episodes": killed,
    });
    if let (Some(m), serde_json::Value::Object(f)) = (v.as_object_mut(), faults_json(s)) {
        m.extend(f);
    }
    v.to_string()
}

fn text(spec: &LaunchSpec, s: &RunSummary) -> String {
    let mut out = format!(
        "ac3 run: {} with {} ({}, {}): {}\n",
        spec.scenario,
        spec.controller.label(),
        spec.options.mode,
        spec.options.wait.mode,
        s.status_kind().map(status_name).unwrap_or("unknown")
    );
    out += &format!(
        "  steps            {} ({:.1} s simulated)\n",
        s.steps, s.sim_time_s
    );
    out += &format!("  δV_rms           {:.4} m/s\n", s.rms_speed_error_mps);
    out += &format!("  jerk             {:.4} m/s³\n", s.mean_abs_jerk_mps3);
    out += &format!(
        "  fallbacks        agent {}, mpc {}, safe stop {}\n",
        s.agent_fallbacks, s.mpc_fallbacks, s.safe_stops
    );
    out += &format!("  deadline misses  {}\n", s.deadline_misses);
    out += &format!(
        "  rejected msgs    {}, sequence errors {}, clamped inputs {}\n",
        s.rejected_messages, s.sequence_errors, s.clamped_inputs
    );
    for (flag, service) in [
        (RunSummary::FLAG_MPC_REFUSED, "ac3-mpc"),
        (RunSummary::FLAG_AGENT_REFUSED, "ac3-agent"),
    ] {
        if s.flags & flag != 0 {
            out += &format!("  refused          {service} refused the episode (see its log)\n");
        }
    }
    out += "  latency (µs)         p50       p99     p99.9       max   samples\n";
    for stage in Stage::ALL {
        let row = stage.to_wire() as usize;
        if s.latency_count[row] == 0 {
            continue;
        }
        out += &format!(
            "    {:<16}{:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9}\n",
            stage.name(),
            s.latency_us(*stage, 50.0),
            s.latency_us(*stage, 99.0),
            s.latency_us(*stage, 99.9),
            s.latency_us(*stage, 100.0),
            s.latency_count[row]
        );
    }
    out += &format!("  trajectory hash  {:016x}\n", s.trajectory_hash);
    out
}
