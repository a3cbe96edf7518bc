//! `ac3 replay`: feeds the recorded PlantStates of an MCAP file into freshly started
//! `ac3-mpc` and `ac3-agent` (lockstep) and compares the commands they give now with the
//! recorded ones (see [`crate::runtime::recording::replayer`]).
//!
//! Prints per episode the steps compared, the steps that differ and the largest difference of
//! each commanded value; `--per-step` prints every step. Exit 0 when every command is
//! bit-identical, 1 when any differs or is missing, 2 on a file that is not a complete
//! recording (truncated, garbage, no episode) or other bad input.

use std::path::PathBuf;

use crate::ipc::InstanceName;
use crate::ipc::WaitMode;
use crate::runtime::recording::replayer::{self, EpisodeReplay, Recording};
use crate::runtime::{LoopMode, ServiceArgs, ServiceOptions};

use super::{CliError, Context};

/// Arguments of `ac3 replay`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The recording (`ac3 record --out`).
    #[arg(value_name = "FILE.mcap")]
    pub file: PathBuf,
    /// Recorded instance to replay (needed when the file holds several).
    #[arg(long, value_name = "NAME")]
    pub instance: Option<InstanceName>,
    /// Policy checkpoint of the agent (default: checkpoints/<controller>/final.safetensors).
    #[arg(long, value_name = "FILE")]
    pub checkpoint: Option<PathBuf>,
    /// How the replayed services wait (default: services.toml `[wait] mode`).
    #[arg(long, value_name = "events|spin|hybrid")]
    pub wait: Option<WaitMode>,
    /// iceoryx2 resource prefix of the replay's processes (default: iceoryx2's).
    #[arg(long, value_name = "PREFIX")]
    pub iox_prefix: Option<String>,
    /// Print every step: seq and |Δ| of throttle_brake, steer_rate, a_mpc, a_rl.
    #[arg(long)]
    pub per_step: bool,
}

/// Runs `ac3 replay`.
pub fn run(args: &Args, ctx: &Context) -> Result<(), CliError> {
    let recording = Recording::load(&args.file, args.instance.as_ref().map(|i| i.as_str()))?;
    // The replay runs under its own instance name, so it never meets the recorded one.
    let instance = InstanceName::new(&format!("replay-{}", std::process::id()))
        .map_err(crate::runtime::RuntimeError::from)?;
    let options = ServiceOptions::resolve(&ServiceArgs {
        config: Some(ctx.config_dir.clone()),
        instance: Some(instance),
        mode: Some(LoopMode::Lockstep),
        wait: args.wait,
        iox_prefix: args.iox_prefix.clone(),
    })?;
    let setup = options.load_setup()?;
    let controller = recording
        .episodes
        .iter()
        .find(|e| e.incomplete().is_none())
        .and_then(|e| e.reset.and_then(|r| r.controller_kind().ok()));
    let checkpoint = match controller {
        Some(kind) => crate::runtime::services::agent_loop::resolve_checkpoint(
            &setup,
            kind,
            args.checkpoint.as_deref(),
        )?,
        None => None,
    };
    let stop = crate::runtime::supervision::signal::stop_flag()?;
    let bin_dir = crate::runtime::supervision::launcher::sibling_bin_dir()?;
    let results = replayer::replay(&recording, &options, checkpoint, bin_dir, stop)?;
    outln!(
        "ac3 replay: {} (instance {}, {} episode(s){})",
        args.file.display(),
        recording.instance,
        results.len(),
        match results.iter().map(|r| r.run).max() {
            Some(last) if last > 0 => format!(" of {} runs", last + 1),
            _ => String::new(),
        }
    )?;
    let mut differing = 0usize;
    let mut replayed = 0usize;
    let multi_run = results.iter().any(|r| r.run > 0);
    for r in &results {
        super::report(&episode_text(r, multi_run, args.per_step))?;
        if r.skipped.is_none() {
            replayed += 1;
            differing += r.steps.iter().filter(|s| !s.identical()).count();
        }
    }
    if replayed == 0 {
        return Err(CliError::Usage(format!(
            "{}: no episode could be replayed (each needs its Reset and every state from step 0)",
            args.file.display()
        )));
    }
    if differing > 0 {
        return Err(CliError::ReplayDiffers {
            file: args.file.clone(),
            differing,
        });
    }
    Ok(())
}

fn episode_text(r: &EpisodeReplay, multi_run: bool, per_step: bool) -> String {
    let controller = r.controller.map_or("?", |c| c.name());
    // Runs are told apart only when the file has several (`RecordedEpisode::run`).
    let run = if multi_run {
        format!("run {} ", r.run + 1)
    } else {
        String::new()
    };
    let mut out = format!(
        "  {run}episode {} ({}, {controller}): ",
        r.episode_id, r.scenario
    );
    if let Some(reason) = &r.skipped {
        out += &format!("skipped: {reason}\n");
        return out;
    }
    let identical = r.steps.iter().filter(|s| s.identical()).count();
    let missing = r
        .steps
        .iter()
        .filter(|s| s.recorded.is_none() || s.replayed.is_none())
        .count();
    let mut max = [0.0f64; 4];
    for d in r.steps.iter().filter_map(|s| s.differences()) {
        for (m, x) in max.iter_mut().zip(d) {
            *m = m.max(x);
        }
    }
    out += &format!(
        "{} steps, {identical} identical, {} differ, {missing} without a command\n",
        r.steps.len(),
        r.steps.len() - identical - missing,
    );
    out += &format!(
        "    max |Δ|  throttle_brake {:.3e}  steer_rate_radps {:.3e}  a_mpc_cmd {:.3e}  a_rl_cmd {:.3e}\n",
        max[0], max[1], max[2], max[3]
    );
    if per_step {
        out += "    seq  d_throttle_brake  d_steer_rate_radps  d_a_mpc_cmd  d_a_rl_cmd  flags\n";
        for s in &r.steps {
            match s.differences() {
                Some(d) => {
                    let flags = if s.recorded.map(|c| c.flags) == s.replayed.map(|c| c.flags) {
                        "same"
                    } else {
                        "differ"
                    };
                    out += &format!(
                        "    {:>4}  {:.3e}  {:.3e}  {:.3e}  {:.3e}  {flags}\n",
                        s.seq, d[0], d[1], d[2], d[3]
                    );
                }
                None => {
                    let which = if s.replayed.is_none() {
                        "no replayed command"
                    } else {
                        "no recorded command"
                    };
                    out += &format!("    {:>4}  {which}\n", s.seq);
                }
            }
        }
    }
    out
}
