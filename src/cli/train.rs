//! `ac3 train`: PPO training of an agent, with checkpoints, an episode log and a final
//! deterministic evaluation.
//!
//! Outputs in `--out DIR` (default `runs/<env>-seed<S>`): `final.safetensors` (the checkpoint),
//! `steps-<N>.safetensors` for each `--save-at`, `episodes.csv` (one row per finished training
//! episode) and `curve.csv` (steps, mean return of the last 100 episodes, per rollout). Progress goes to stderr; with
//! `--json` the last stdout line is one JSON object with the run's result.

use std::path::PathBuf;

use crate::control::env::ControllerEnv;
use crate::control::{ControllerKind, Setup};
use crate::rl::checkpoint::Checkpoint;
use crate::rl::config::{PpoFile, TrainConfig};
use crate::rl::env::Env;
use crate::rl::pendulum::Pendulum;
use crate::rl::trainer::{ConsoleProgress, Progress, TrainSummary, Trainer, evaluate};

use super::{CliError, Context, write_atomic};

/// Environments `ac3 train --env` accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EnvName {
    /// gymnasium's Pendulum-v1 (the validation benchmark).
    Pendulum,
}

/// The paper's learnt controllers (trained on the T1 terrain).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ControllerName {
    /// PPO alone (the full command).
    Ac,
    /// Vanilla MPC + unaware PPO compensation.
    Ac2mpc,
    /// Cooperative MPC + PPO compensation.
    Ac3mpc,
}

/// Arguments of `ac3 train`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Environment to train on.
    #[arg(long, value_enum, conflicts_with = "controller")]
    pub env: Option<EnvName>,
    /// Controller of the paper to train on the `[training]` terrain of controllers.toml (also
    /// saves `steps-5000.safetensors`, the under-trained checkpoint).
    #[arg(long, value_enum)]
    pub controller: Option<ControllerName>,
    /// Env steps to train (rounded up to whole rollouts of n_envs × n_steps).
    #[arg(long)]
    pub steps: u64,
    /// Seed of weights, sampling and episodes.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print one JSON line with the result as the last line of stdout.
    #[arg(long)]
    pub json: bool,
    /// Output directory (default runs/<env>-seed<S>).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Continue training from this checkpoint.
    #[arg(long, value_name = "CKPT")]
    pub resume: Option<PathBuf>,
    /// Also save a checkpoint `steps-<N>.safetensors` as soon as N total steps are reached
    /// (comma-separated, e.g. `--save-at 5000`; N is rounded up to whole rollouts).
    #[arg(long, value_name = "N,...", value_delimiter = ',')]
    pub save_at: Vec<u64>,
}

/// Small networks train about 3× faster on one thread than with candle's rayon-parallel matmul
/// (measured: 7,700 vs 20,000+ steps/s on Pendulum), and candle reads its thread count from
/// `RAYON_NUM_THREADS` at every matmul. Unless the user chose a value, use 1.
fn single_threaded_candle() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: called from the CLI's main thread before any other thread exists (argument
        // parsing and config loading spawn none), so no concurrent environment access.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    }
}

/// Runs `ac3 train`.
pub fn run(args: &Args, ctx: &Context) -> Result<(), CliError> {
    if args.steps == 0 {
        return Err(CliError::Usage("--steps must be > 0".into()));
    }
    match (args.env, args.controller) {
        (Some(EnvName::Pendulum), _) => {
            let envs = vec![Pendulum::new(); ppo_section(ctx, "pendulum")?.n_envs];
            train(args, ctx, "pendulum", envs, &[], Pendulum::new)
        }
        (None, Some(c)) => {
            let kind = match c {
                ControllerName::Ac => ControllerKind::Ac,
                ControllerName::Ac2mpc => ControllerKind::Ac2Mpc,
                ControllerName::Ac3mpc => ControllerKind::Ac3Mpc,
            };
            let setup = Setup::load(&ctx.config_dir)?;
            let make =
                || ControllerEnv::new(&setup, kind).map_err(|e| CliError::Failed(e.to_string()));
            let n = ppo_section(ctx, kind.name())?.n_envs;
            let envs = (0..n).map(|_| make()).collect::<Result<Vec<_>, _>>()?;
            let eval_env = make()?;
            let mut eval_env = Some(eval_env);
            train(
                args,
                ctx,
                kind.name(),
                envs,
                &[UNDER_TRAINED_STEPS],
                move || eval_env.take().expect("one evaluation env"),
            )
        }
        (None, None) => Err(CliError::Usage(
            "give --env pendulum or --controller ac|ac2mpc|ac3mpc".into(),
        )),
    }
}

/// The checkpoint the paper's under-trained scenarios use (`steps-5000.safetensors`), always
/// saved when training a controller.
pub const UNDER_TRAINED_STEPS: u64 = 5_000;

fn ppo_section(ctx: &Context, name: &str) -> Result<TrainConfig, CliError> {
    let cfg_path = ctx.config_file("ppo.toml");
    let file = PpoFile::load(&cfg_path)?;
    Ok(file.section(&cfg_path, name)?.clone())
}

fn train<E: Env>(
    args: &Args,
    ctx: &Context,
    env_name: &str,
    envs: Vec<E>,
    always_save_at: &[u64],
    eval_env: impl FnOnce() -> E,
) -> Result<(), CliError> {
    single_threaded_candle();
    let cfg_path = ctx.config_file("ppo.toml");
    let cfg = ppo_section(ctx, env_name)?;
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/{env_name}-seed{}", args.seed)));
    std::fs::create_dir_all(&out)
        .map_err(|e| CliError::Failed(format!("{}: cannot create: {e}", out.display())))?;

    let failed = |e: crate::rl::RlError| CliError::Failed(e.to_string());
    let mut trainer = match &args.resume {
        None => Trainer::new(env_name, &cfg, args.seed, envs).map_err(failed)?,
        Some(path) => {
            let ckpt = Checkpoint::load(path).map_err(|e| CliError::Usage(e.to_string()))?;
            if ckpt.env != env_name {
                return Err(CliError::Usage(format!(
                    "{}: checkpoint is for env `{}`, not `{env_name}`",
                    path.display(),
                    ckpt.env
                )));
            }
            if ckpt.config_hash != cfg.hash() {
                eprintln!(
                    "note: {} was trained with other settings (config hash {:016x}, now {:016x}); continuing with {}",
                    path.display(),
                    ckpt.config_hash,
                    cfg.hash(),
                    cfg_path.display()
                );
            }
            Trainer::resume(env_name, &cfg, args.seed, envs, &ckpt, path).map_err(|e| match e {
                crate::rl::RlError::Checkpoint(c) => CliError::Usage(c.to_string()),
                other => CliError::Failed(other.to_string()),
            })?
        }
    };
    let start = trainer.steps_trained();
    let rollout = cfg.rollout_steps() as u64;
    let target = start + args.steps.div_ceil(rollout) * rollout;
    trainer.set_lr_horizon(start, target);
    // Ctrl-C / SIGTERM stop after the current rollout; what was trained is still saved.
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = stop.clone();
    let _ = ctrlc::set_handler(move || flag.store(true, std::sync::atomic::Ordering::Relaxed));
    let mut progress = ConsoleProgress::new(start, target).with_stop_flag(stop.clone());
    let mut milestones: Vec<u64> = args
        .save_at
        .iter()
        .chain(always_save_at)
        .copied()
        .filter(|&m| m > start && m <= target)
        .collect();
    milestones.sort_unstable();
    milestones.dedup();
    let t0 = std::time::Instant::now();
    for m in milestones {
        if trainer.steps_trained() >= m || progress.should_stop() {
            continue;
        }
        trainer
            .train(m - trainer.steps_trained(), &mut progress)
            .map_err(failed)?;
        let path = out.join(format!("steps-{}.safetensors", trainer.steps_trained()));
        trainer
            .checkpoint()
            .map_err(failed)?
            .save(&path)
            .map_err(|e| CliError::Failed(e.to_string()))?;
    }
    if trainer.steps_trained() < target && !progress.should_stop() {
        trainer
            .train(target - trainer.steps_trained(), &mut progress)
            .map_err(failed)?;
    }
    progress.finish();
    let seconds = t0.elapsed().as_secs_f64();
    let done = trainer.steps_trained() - start;
    let summary = TrainSummary {
        steps_this_run: done,
        steps_trained: trainer.steps_trained(),
        seconds,
        steps_per_s: done as f64 / seconds.max(1e-9),
    };

    let ckpt_path = out.join("final.safetensors");
    trainer
        .checkpoint()
        .map_err(failed)?
        .save(&ckpt_path)
        .map_err(|e| CliError::Failed(e.to_string()))?;
    write_atomic(&out.join("episodes.csv"), trainer.episodes_csv().as_bytes())?;
    write_atomic(&out.join("curve.csv"), trainer.curve_csv().as_bytes())?;
    if progress.should_stop() {
        return Err(CliError::Failed(format!(
            "interrupted after {} steps; checkpoint saved to {} (continue with --resume)",
            trainer.steps_trained(),
            ckpt_path.display()
        )));
    }

    let mut policy = trainer.policy().map_err(failed)?;
    let mut eval_env = eval_env();
    let eval = evaluate(&mut policy, &mut eval_env, cfg.eval_episodes, args.seed);
    eprintln!(
        "trained {} steps ({} total) in {:.1} s ({:.0} steps/s); eval mean return over {} episodes: {:.1}; checkpoint {}",
        summary.steps_this_run,
        summary.steps_trained,
        summary.seconds,
        summary.steps_per_s,
        cfg.eval_episodes,
        eval,
        ckpt_path.display()
    );
    if args.json {
        // Fixed key order and spacing, as documented; numbers through serde_json (NaN → null).
        let num = |x: f64| serde_json::to_string(&x).unwrap_or_else(|_| "null".into());
        println!(
            "{{\"env\": \"{env_name}\", \"steps\": {}, \"seed\": {}, \"final_eval_mean_return\": {}, \"steps_per_s\": {}}}",
            summary.steps_trained,
            args.seed,
            num(eval),
            num(summary.steps_per_s)
        );
    }
    Ok(())
}
