//! `ac3 train`: PPO training of an agent, with checkpoints, an episode log and a final
//! deterministic evaluation.
//!
//! With `--services --episodes N` the agent is trained through the three services instead of
//! in-process ([`train_through_services`]): `ac3-agent --train` learns from the live loop
//! while the plant runs N training episodes (`[training]` of controllers.toml, reference
//! drawn from each episode's seed).
//!
//! Outputs in `--out DIR` (default `runs/<env>-seed<S>`): `final.safetensors` (the checkpoint),
//! `steps-<N>.safetensors` for each `--save-at`, `episodes.csv` (one row per finished training
//! episode) and `curve.csv` (steps, mean return of the last 100 episodes, per rollout). Progress goes to stderr; with
//! `--json` the last stdout line is one JSON object with the run's result.

use std::path::{Path, PathBuf};

use crate::control::ControllerKind;
use crate::episode::Setup;
use crate::episode::env::ControllerEnv;
use crate::rl::checkpoint::Checkpoint;
use crate::rl::config::{PpoFile, TrainConfig};
use crate::rl::env::Env;
use crate::rl::pendulum::Pendulum;
use crate::rl::trainer::{ConsoleProgress, Progress, TrainSummary, Trainer, evaluate};

use crate::ipc::{InstanceName, RunStatus, RunSummary};
use crate::rl::vec_env::episode_seed;
use crate::runtime::services::TRAINING_SCENARIO;
use crate::runtime::supervision::launcher::{self, LaunchSpec, Session};
use crate::runtime::training::{EPISODES_FILE, EPISODES_HEADER, FINAL_CHECKPOINT};
use crate::runtime::{LoopMode, RuntimeError, ServiceArgs, ServiceOptions};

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

impl ControllerName {
    /// The controller.
    pub fn kind(self) -> ControllerKind {
        match self {
            ControllerName::Ac => ControllerKind::Ac,
            ControllerName::Ac2mpc => ControllerKind::Ac2Mpc,
            ControllerName::Ac3mpc => ControllerKind::Ac3Mpc,
        }
    }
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
    /// Env steps to train (rounded up to whole rollouts of n_envs × n_steps); with a
    /// fine-tuning phase (`[ac3mpc.fine_tune]`), the steps of the first phase (0 with
    /// --resume: the fine-tuning phase alone, from the resumed first phase).
    #[arg(
        long,
        required_unless_present = "services",
        conflicts_with = "services"
    )]
    pub steps: Option<u64>,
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
    /// With --controller: train the first phase only, without the fine-tuning phase of
    /// controllers.toml (`[ac3mpc.fine_tune]`).
    #[arg(long, requires = "controller", conflicts_with = "services")]
    pub no_fine_tune: bool,
    /// Also save a checkpoint `steps-<N>.safetensors` as soon as N total steps are reached
    /// (comma-separated, e.g. `--save-at 5000`; N is rounded up to whole rollouts).
    #[arg(
        long,
        value_name = "N,...",
        value_delimiter = ',',
        conflicts_with = "services"
    )]
    pub save_at: Vec<u64>,
    /// Train through the services (ac3-plant, ac3-mpc, ac3-agent --train) instead of
    /// in-process; needs --controller and --episodes.
    #[arg(long, requires = "controller", requires = "episodes")]
    pub services: bool,
    /// Training episodes to run through the services (seeds derived from --seed).
    #[arg(long, value_name = "N", requires = "services",
          value_parser = clap::value_parser!(u64).range(1..))]
    pub episodes: Option<u64>,
    /// With --services: lockstep (simulated time, bit-identical) or realtime (wall clock).
    #[arg(
        long,
        default_value = "lockstep",
        value_name = "lockstep|realtime",
        requires = "services"
    )]
    pub mode: LoopMode,
    /// With --services: write steps-<N>.safetensors every K trained steps (0: only the final
    /// checkpoint).
    #[arg(long, value_name = "K", default_value_t = UNDER_TRAINED_STEPS, requires = "services")]
    pub checkpoint_every_steps: u64,
    /// With --services: instance name (default `train-<pid>`).
    #[arg(long, value_name = "NAME", requires = "services")]
    pub instance: Option<InstanceName>,
    /// With --services: iceoryx2 resource prefix of the services (default: iceoryx2's).
    #[arg(long, value_name = "PREFIX", requires = "services")]
    pub iox_prefix: Option<String>,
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

/// A finished (or interrupted) run's `final.safetensors` in `out` is never overwritten by
/// another run: only by the run that continues it (`--resume` of that very file).
fn refuse_finished_run(out: &Path, resume: Option<&Path>) -> Result<(), CliError> {
    let existing = out.join(FINAL_CHECKPOINT);
    if !existing.exists() {
        return Ok(());
    }
    let same = |p: &Path| std::fs::canonicalize(p).ok() == std::fs::canonicalize(&existing).ok();
    if resume.is_some_and(same) {
        return Ok(());
    }
    Err(CliError::Usage(format!(
        "{}: a previous run's checkpoint is there and would be overwritten; \
         choose another --out, or continue that run with --resume {}",
        existing.display(),
        existing.display()
    )))
}

/// Runs `ac3 train`.
pub fn run(args: &Args, ctx: &Context) -> Result<(), CliError> {
    if args.services {
        return train_through_services(args, ctx);
    }
    if args.steps == Some(0) && (args.resume.is_none() || args.no_fine_tune) {
        return Err(CliError::Usage(
            "--steps must be > 0 (0 only with --resume, to run the fine-tuning phase alone)".into(),
        ));
    }
    match (args.env, args.controller) {
        (Some(EnvName::Pendulum), _) => {
            let envs = vec![Pendulum::new(); ppo_section(ctx, "pendulum")?.n_envs];
            train(args, ctx, "pendulum", envs, &[], Pendulum::new, None)
        }
        (None, Some(c)) => {
            let kind = c.kind();
            let setup = Setup::load(&ctx.config_dir)?;
            let make = || ControllerEnv::new(&setup, kind).map_err(CliError::from);
            let n = ppo_section(ctx, kind.name())?.n_envs;
            let envs = (0..n).map(|_| make()).collect::<Result<Vec<_>, _>>()?;
            let fine_tune = fine_tune_phase(args, ctx, &setup, kind)?;
            // The final evaluation scores the policy with the reward it was trained on last.
            let eval_setup = fine_tune.as_ref().map_or(&setup, |(s, _)| s);
            let mut eval_env = Some(ControllerEnv::new(eval_setup, kind)?);
            train(
                args,
                ctx,
                kind.name(),
                envs,
                &[UNDER_TRAINED_STEPS],
                move || eval_env.take().expect("one evaluation env"),
                fine_tune.map(|(_, phase)| phase),
            )
        }
        (None, None) => Err(CliError::Usage(
            "give --env pendulum or --controller ac|ac2mpc|ac3mpc".into(),
        )),
    }
}

/// The controller's fine-tuning phase, unless it has none (`[ac3mpc.fine_tune] steps = 0`) or
/// `--no-fine-tune`: the setup whose reward weights are the phase's, and the phase.
fn fine_tune_phase(
    args: &Args,
    ctx: &Context,
    setup: &Setup,
    kind: ControllerKind,
) -> Result<Option<(Setup, FineTunePhase<ControllerEnv>)>, CliError> {
    let settings = &setup.controllers.ac3mpc;
    if kind != ControllerKind::Ac3Mpc || settings.fine_tune.steps == 0 || args.no_fine_tune {
        return Ok(None);
    }
    let mut phase_setup = setup.clone();
    // Validated with the file; an error here is a setup built in code.
    phase_setup.controllers.ac3mpc.reward = settings
        .fine_tune_reward()
        .map_err(|m| CliError::Usage(format!("ac3mpc.fine_tune.reward: {m}")))?;
    let mut cfg = ppo_section(ctx, kind.name())?;
    if let Some(lr) = settings.fine_tune.learning_rate {
        cfg.learning_rate = lr;
    }
    let envs = (0..cfg.n_envs)
        .map(|_| ControllerEnv::new(&phase_setup, kind))
        .collect::<Result<Vec<_>, _>>()?;
    let phase = FineTunePhase {
        envs,
        cfg,
        steps: settings.fine_tune.steps,
    };
    Ok(Some((phase_setup, phase)))
}

/// The checkpoint the paper's under-trained scenarios use (`steps-5000.safetensors`), always
/// saved when training a controller.
pub const UNDER_TRAINED_STEPS: u64 = 5_000;

fn ppo_section(ctx: &Context, name: &str) -> Result<TrainConfig, CliError> {
    let cfg_path = ctx.config_file("ppo.toml");
    let file = PpoFile::load(&cfg_path)?;
    Ok(file.section(&cfg_path, name)?.clone())
}

/// A second training phase (`[ac3mpc.fine_tune]`): its env instances (scored with the phase's
/// reward weights), its PPO settings and its steps.
struct FineTunePhase<E> {
    envs: Vec<E>,
    cfg: TrainConfig,
    steps: u64,
}

/// The checkpoint of the first phase of a run with a fine-tuning phase.
pub const PHASE1_CHECKPOINT: &str = "phase1.safetensors";

fn train<E: Env>(
    args: &Args,
    ctx: &Context,
    env_name: &str,
    envs: Vec<E>,
    always_save_at: &[u64],
    eval_env: impl FnOnce() -> E,
    fine_tune: Option<FineTunePhase<E>>,
) -> Result<(), CliError> {
    single_threaded_candle();
    let steps = args
        .steps
        .expect("clap requires --steps without --services");
    if steps == 0 && fine_tune.is_none() {
        return Err(CliError::Usage(
            "--steps 0 runs the fine-tuning phase alone, and this run has none (only AC3MPC \
             has one: controllers.toml [ac3mpc.fine_tune] with steps > 0)"
                .into(),
        ));
    }
    let cfg_path = ctx.config_file("ppo.toml");
    let cfg = ppo_section(ctx, env_name)?;
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/{env_name}-seed{}", args.seed)));
    refuse_finished_run(&out, args.resume.as_deref())?;
    std::fs::create_dir_all(&out).map_err(|e| CliError::io(&out, "create", e))?;

    let mut trainer = open_trainer(args, env_name, &cfg, &cfg_path, envs)?;
    let start = trainer.steps_trained();
    let rollout = cfg.rollout_steps() as u64;
    let target = start + steps.div_ceil(rollout) * rollout;
    let fine_tune_target = fine_tune.as_ref().map(|p| {
        let rollout = p.cfg.rollout_steps() as u64;
        target + p.steps.div_ceil(rollout) * rollout
    });
    trainer.set_lr_horizon(start, target);
    // Ctrl-C / SIGTERM stop after the current rollout; what was trained is still saved.
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = stop.clone();
    let _ = ctrlc::set_handler(move || flag.store(true, std::sync::atomic::Ordering::Relaxed));
    let mut progress = ConsoleProgress::new(start, fine_tune_target.unwrap_or(target))
        .with_stop_flag(stop.clone());
    let milestones = milestones(&args.save_at, always_save_at, start, target);
    let t0 = std::time::Instant::now();
    train_through_milestones(&mut trainer, &milestones, target, &out, &mut progress)?;
    let mut curve = trainer.curve_csv();
    let mut episodes = trainer.episodes_csv();
    let mut next = "continue with --resume".to_string();
    if let (Some(phase), Some(end)) = (fine_tune, fine_tune_target)
        && !progress.should_stop()
    {
        let first_phase = out.join(PHASE1_CHECKPOINT);
        match (&args.resume, steps) {
            // The fine-tuning phase alone: the resumed checkpoint is the first phase, as is.
            (Some(resumed), 0) => copy_unless_same(resumed, &first_phase)?,
            _ => trainer
                .checkpoint()?
                .save(&first_phase)
                .map_err(crate::rl::RlError::from)?,
        }
        drop(trainer);
        trainer = fine_tuned(&first_phase, phase, end, args.seed, &out, &mut progress)?;
        append_rows(&mut curve, &trainer.curve_csv());
        append_rows(&mut episodes, &trainer.episodes_csv());
        next = format!(
            "the fine-tuning phase did not finish: run it again from the first phase with \
             --resume {} --steps 0 and another --out",
            out.join(PHASE1_CHECKPOINT).display()
        );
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

    let ckpt_path = out.join(FINAL_CHECKPOINT);
    trainer
        .checkpoint()?
        .save(&ckpt_path)
        .map_err(crate::rl::RlError::from)?;
    write_atomic(&out.join("episodes.csv"), episodes.as_bytes())?;
    write_atomic(&out.join("curve.csv"), curve.as_bytes())?;
    if progress.should_stop() {
        return Err(CliError::Interrupted {
            after: format!("{} steps", trainer.steps_trained()),
            checkpoint: ckpt_path,
            next,
        });
    }

    let mut policy = trainer.policy()?;
    let mut eval_env = eval_env();
    let eval = evaluate(&mut policy, &mut eval_env, cfg.eval_episodes, args.seed);
    report_trained(
        args,
        env_name,
        &summary,
        cfg.eval_episodes,
        eval,
        &ckpt_path,
    )
}

/// Runs the fine-tuning phase to `end` total steps from the first phase's checkpoint
/// (`first_phase`, [`PHASE1_CHECKPOINT`]), exactly as `ac3 train --resume` of it with the
/// phase's settings would.
fn fine_tuned<E: Env>(
    first_phase: &Path,
    phase: FineTunePhase<E>,
    end: u64,
    seed: u64,
    out: &Path,
    progress: &mut ConsoleProgress,
) -> Result<Trainer<E>, CliError> {
    let ckpt = Checkpoint::load(first_phase).map_err(CliError::Checkpoint)?;
    let mut trainer = Trainer::resume(&ckpt.env, &phase.cfg, seed, phase.envs, &ckpt, first_phase)?;
    let start = trainer.steps_trained();
    trainer.set_lr_horizon(start, end);
    train_through_milestones(&mut trainer, &[], end, out, progress)?;
    Ok(trainer)
}

/// Copies `from` to `to`, unless both name the same file (a copy onto itself would empty it).
fn copy_unless_same(from: &Path, to: &Path) -> Result<(), CliError> {
    let same = std::fs::canonicalize(from).ok() == std::fs::canonicalize(to).ok();
    if !same {
        std::fs::copy(from, to).map_err(|e| CliError::io(to, "write", e))?;
    }
    Ok(())
}

/// Appends the rows of the CSV text `more` (its header line left out) to `csv`.
fn append_rows(csv: &mut String, more: &str) {
    if let Some((_header, rows)) = more.split_once('\n') {
        csv.push_str(rows);
    }
}

/// A new trainer, or one resumed from `--resume` (a checkpoint of the same env; other
/// settings are noted and the current ones used).
fn open_trainer<E: Env>(
    args: &Args,
    env_name: &str,
    cfg: &TrainConfig,
    cfg_path: &Path,
    envs: Vec<E>,
) -> Result<Trainer<E>, CliError> {
    let Some(path) = &args.resume else {
        return Ok(Trainer::new(env_name, cfg, args.seed, envs)?);
    };
    let ckpt = Checkpoint::load(path).map_err(CliError::Checkpoint)?;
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
    Trainer::resume(env_name, cfg, args.seed, envs, &ckpt, path).map_err(|e| match e {
        crate::rl::RlError::Checkpoint(c) => CliError::Checkpoint(c),
        other => CliError::Training(other),
    })
}

/// The step counts in `start < m ≤ target` to save a checkpoint at (`--save-at` and the
/// always-saved ones), sorted, without repeats.
fn milestones(save_at: &[u64], always_save_at: &[u64], start: u64, target: u64) -> Vec<u64> {
    let mut milestones: Vec<u64> = save_at
        .iter()
        .chain(always_save_at)
        .copied()
        .filter(|&m| m > start && m <= target)
        .collect();
    milestones.sort_unstable();
    milestones.dedup();
    milestones
}

/// Trains to `target` steps, saving `steps-<n>.safetensors` at each milestone on the way,
/// until done or stopped.
fn train_through_milestones<E: Env>(
    trainer: &mut Trainer<E>,
    milestones: &[u64],
    target: u64,
    out: &Path,
    progress: &mut ConsoleProgress,
) -> Result<(), CliError> {
    for &m in milestones {
        if trainer.steps_trained() >= m || progress.should_stop() {
            continue;
        }
        trainer.train(m - trainer.steps_trained(), progress)?;
        let path = out.join(format!("steps-{}.safetensors", trainer.steps_trained()));
        trainer
            .checkpoint()?
            .save(&path)
            .map_err(crate::rl::RlError::from)?;
    }
    if trainer.steps_trained() < target && !progress.should_stop() {
        trainer.train(target - trainer.steps_trained(), progress)?;
    }
    Ok(())
}

/// The one-line summary on stderr, and with `--json` the documented JSON line on stdout.
fn report_trained(
    args: &Args,
    env_name: &str,
    summary: &TrainSummary,
    eval_episodes: usize,
    eval: f64,
    ckpt_path: &Path,
) -> Result<(), CliError> {
    eprintln!(
        "trained {} steps ({} total) in {:.1} s ({:.0} steps/s); eval mean return over {} episodes: {:.1}; checkpoint {}",
        summary.steps_this_run,
        summary.steps_trained,
        summary.seconds,
        summary.steps_per_s,
        eval_episodes,
        eval,
        ckpt_path.display()
    );
    if args.json {
        // Fixed key order and spacing, as documented; numbers through serde_json (NaN → null).
        let num = |x: f64| serde_json::to_string(&x).unwrap_or_else(|_| "null".into());
        outln!(
            "{{\"env\": \"{env_name}\", \"steps\": {}, \"seed\": {}, \"final_eval_mean_return\": {}, \"steps_per_s\": {}}}",
            summary.steps_trained,
            args.seed,
            num(eval),
            num(summary.steps_per_s)
        )?;
    }
    Ok(())
}

/// How long `ac3 train --services` waits for the agent to log an episode's return after the
/// plant's summary (the agent's worker writes it, possibly after an update in realtime).
const EPISODE_LOG_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(30);
/// The same for an episode stopped by a signal, which may not be logged at all.
const STOPPED_EPISODE_LOG_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(1);

/// `ac3 train --controller C --services --episodes N`: starts the three services with the
/// agent in training mode, runs N training episodes (seed of episode k:
/// `episode_seed(seed, 0, k)`, offset by the steps of a resumed checkpoint), prints each
/// episode's return as the agent logged it, then stops the services, which makes the agent
/// write `final.safetensors`, `episodes.csv` and `curve.csv` into `--out`.
pub fn train_through_services(args: &Args, ctx: &Context) -> Result<(), CliError> {
    single_threaded_candle();
    let run = ServicesRun::prepare(args, ctx)?;
    let t0 = std::time::Instant::now();
    let mut session = Session::start(&run.spec, &run.setup)?;
    let outcome = match run.episodes(&mut session, args.seed) {
        Ok(outcome) => outcome,
        Err(e) => {
            session.abort();
            return Err(e);
        }
    };
    session.shutdown()?;
    run.report(args, &outcome, t0.elapsed().as_secs_f64())
}

/// Training through the services, set up and checked before any service starts.
struct ServicesRun {
    kind: ControllerKind,
    /// Training episodes to run.
    episodes: u64,
    setup: Setup,
    /// Steps the resumed checkpoint had trained (0 for a fresh run).
    resumed_steps: u64,
    /// The agent's `episodes.csv`, where each episode's return appears.
    log_path: PathBuf,
    /// The agent's `final.safetensors`.
    checkpoint_path: PathBuf,
    spec: LaunchSpec,
}

/// What the training episodes returned.
struct EpisodesOutcome {
    /// The logged return of each episode, in order (episodes stopped before their last state
    /// have none).
    returns: Vec<f64>,
    /// A signal stopped the run before its last episode.
    interrupted: bool,
}

impl ServicesRun {
    /// Resolves the options and the configs, checks a checkpoint to resume and the output
    /// directory, and builds the agent's training arguments.
    fn prepare(args: &Args, ctx: &Context) -> Result<Self, CliError> {
        let kind = args
            .controller
            .expect("clap requires --controller with --services")
            .kind();
        let episodes = args
            .episodes
            .expect("clap requires --episodes with --services");
        let instance = match &args.instance {
            Some(i) => i.clone(),
            None => InstanceName::new(&format!("train-{}", std::process::id()))
                .map_err(RuntimeError::from)?,
        };
        let options = ServiceOptions::resolve(&ServiceArgs {
            config: Some(ctx.config_dir.clone()),
            instance: Some(instance),
            mode: Some(args.mode),
            wait: None,
            iox_prefix: args.iox_prefix.clone(),
        })?;
        let setup = options.load_setup()?;
        ppo_section(ctx, kind.name())?;
        if kind == ControllerKind::Ac3Mpc && setup.controllers.ac3mpc.fine_tune.steps > 0 {
            eprintln!(
                "note: the services train one phase; [ac3mpc.fine_tune] of controllers.toml is \
                 run only by in-process training (ac3 train without --services)"
            );
        }
        let resumed_steps = match &args.resume {
            Some(path) => resumed_steps(path, kind)?,
            None => 0,
        };
        let out = args.out.clone().unwrap_or_else(|| {
            PathBuf::from(format!("runs/{}-services-seed{}", kind.name(), args.seed))
        });
        refuse_finished_run(&out, args.resume.as_deref())?;
        std::fs::create_dir_all(&out).map_err(|e| CliError::io(&out, "create", e))?;
        // A previous run's log must not be mistaken for this one's.
        let log_path = out.join(EPISODES_FILE);
        let _ = std::fs::remove_file(&log_path);
        // The linear schedule decays over the most steps N episodes can take (their time
        // limit).
        let max_steps =
            (setup.controllers.training.max_duration_s / setup.control_period_s()).ceil();
        let lr_horizon = resumed_steps + episodes * max_steps as u64;
        let agent_args: Vec<std::ffi::OsString> = vec![
            "--train".into(),
            "--train-out".into(),
            out.clone().into_os_string(),
            "--train-seed".into(),
            args.seed.to_string().into(),
            "--checkpoint-every-steps".into(),
            args.checkpoint_every_steps.to_string().into(),
            "--lr-horizon-steps".into(),
            lr_horizon.to_string().into(),
        ];
        let spec = LaunchSpec {
            options,
            scenario: TRAINING_SCENARIO.to_string(),
            controller: kind,
            seed: None,
            checkpoint: args.resume.clone(),
            bin_dir: launcher::sibling_bin_dir()?,
            extra_args: [Vec::new(), Vec::new(), agent_args],
            remote: [false; 3],
            attached: false,
        };
        Ok(Self {
            kind,
            episodes,
            setup,
            resumed_steps,
            log_path,
            checkpoint_path: out.join(FINAL_CHECKPOINT),
            spec,
        })
    }

    /// Runs the training episodes on `session`, printing one line per episode. An error
    /// leaves the session to the caller to abort.
    fn episodes(&self, session: &mut Session<'_>, seed: u64) -> Result<EpisodesOutcome, CliError> {
        let mut returns = Vec::with_capacity(self.episodes as usize);
        for k in 0..self.episodes {
            let seed = episode_seed(seed, 0, self.resumed_steps.wrapping_add(k));
            let summary = match session.run_episode(TRAINING_SCENARIO, Some(seed)) {
                Ok(summary) => summary,
                // Interrupted, and the episode did not end in time (a service had already
                // taken the Stop and left a step unanswered): SIGTERM still stops every
                // service in order, and the agent saves its checkpoint on the way out.
                Err(_) if stop_was_requested() => {
                    return Ok(EpisodesOutcome {
                        returns,
                        interrupted: true,
                    });
                }
                Err(e) => return Err(e.into()),
            };
            let stopped = matches!(RunStatus::try_from(summary.status), Ok(RunStatus::Stopped));
            let logged = self.logged_return(&summary, stopped)?;
            let episode_return = match logged {
                Some(row) => {
                    returns.push(row.episode_return);
                    format!("steps {}  return {:.4}", row.length, row.episode_return)
                }
                None => "return not logged (stopped before its last state)".to_string(),
            };
            outln!(
                "episode {}/{}  seed {seed:#018x}  {episode_return}  rms {:.4} m/s  deadline misses {}  {}",
                k + 1,
                self.episodes,
                summary.rms_speed_error_mps,
                summary.deadline_misses,
                status_name(&summary)
            )?;
            if stopped {
                return Ok(EpisodesOutcome {
                    returns,
                    interrupted: true,
                });
            }
        }
        Ok(EpisodesOutcome {
            returns,
            interrupted: false,
        })
    }

    /// The agent's log row of the episode `summary` ends. An episode stopped by a signal is
    /// logged only if the agent saw its last state before the Stop; it is not waited for long.
    fn logged_return(
        &self,
        summary: &RunSummary,
        stopped: bool,
    ) -> Result<Option<LoggedEpisode>, CliError> {
        let timeout = if stopped {
            STOPPED_EPISODE_LOG_TIMEOUT
        } else {
            EPISODE_LOG_TIMEOUT
        };
        match wait_for_episode_log(&self.log_path, summary.episode_id, timeout) {
            Ok(logged) => Ok(logged),
            Err(_) if stopped => Ok(None),
            Err(e) => Err(e),
        }
    }

    /// Reads the checkpoint the agent wrote on its way out and prints the run's result.
    fn report(&self, args: &Args, outcome: &EpisodesOutcome, seconds: f64) -> Result<(), CliError> {
        let ckpt_path = &self.checkpoint_path;
        let ckpt = Checkpoint::load(ckpt_path).map_err(CliError::NoFinalCheckpoint)?;
        let trained = ckpt.steps_trained - self.resumed_steps;
        let returns = &outcome.returns;
        let quarter = returns.len().div_ceil(4).max(1);
        let mean = |r: &[f64]| r.iter().sum::<f64>() / r.len().max(1) as f64;
        let first = mean(&returns[..quarter.min(returns.len())]);
        let last = mean(&returns[returns.len().saturating_sub(quarter)..]);
        let steps_per_s = trained as f64 / seconds.max(1e-9);
        eprintln!(
            "trained {trained} steps ({} total) in {} episodes through the services in {seconds:.1} s ({steps_per_s:.0} steps/s); mean return of the first {quarter} episodes {first:.4}, of the last {quarter} {last:.4}; checkpoint {}",
            ckpt.steps_trained,
            returns.len(),
            ckpt_path.display()
        );
        if outcome.interrupted {
            return Err(CliError::Interrupted {
                after: format!("{} episodes", returns.len()),
                checkpoint: ckpt_path.clone(),
                next: "continue with --resume".into(),
            });
        }
        if args.json {
            let num = |x: f64| serde_json::to_string(&x).unwrap_or_else(|_| "null".into());
            outln!(
                "{{\"controller\": \"{}\", \"mode\": \"{}\", \"episodes\": {}, \"steps\": {}, \"seed\": {}, \"first_mean_return\": {}, \"last_mean_return\": {}, \"steps_per_s\": {}}}",
                self.kind,
                args.mode.as_str(),
                returns.len(),
                ckpt.steps_trained,
                args.seed,
                num(first),
                num(last),
                num(steps_per_s)
            )?;
        }
        Ok(())
    }
}

/// Whether SIGINT/SIGTERM asked this process to stop.
fn stop_was_requested() -> bool {
    crate::runtime::supervision::signal::stop_flag()
        .is_ok_and(|f| f.load(std::sync::atomic::Ordering::Relaxed))
}

/// The steps a checkpoint to resume has trained; refuses one of another controller.
fn resumed_steps(path: &Path, kind: ControllerKind) -> Result<u64, CliError> {
    let ckpt = Checkpoint::load(path).map_err(CliError::Checkpoint)?;
    if ckpt.env != kind.name() {
        return Err(CliError::Usage(format!(
            "{}: checkpoint is for `{}`, not `{kind}`",
            path.display(),
            ckpt.env
        )));
    }
    Ok(ckpt.steps_trained)
}

/// One row of the agent's `episodes.csv`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoggedEpisode {
    /// Steps trained when the episode ended.
    pub steps: u64,
    /// Undiscounted raw return.
    pub episode_return: f64,
    /// Steps of the episode.
    pub length: u32,
    /// Episode id of the Reset.
    pub episode_id: u64,
}

/// Parses the agent's `episodes.csv` (`EPISODES_HEADER`).
pub fn parse_episode_log(text: &str) -> Result<Vec<LoggedEpisode>, String> {
    let mut lines = text.lines();
    if lines.next() != Some(EPISODES_HEADER) {
        return Err(format!("expected the header `{EPISODES_HEADER}`"));
    }
    lines
        .enumerate()
        .map(|(i, line)| {
            let f: Vec<&str> = line.split(',').collect();
            let bad = || format!("line {}: `{line}`", i + 2);
            if f.len() != 5 {
                return Err(bad());
            }
            Ok(LoggedEpisode {
                steps: f[0].parse().map_err(|_| bad())?,
                episode_return: f[2].parse().map_err(|_| bad())?,
                length: f[3].parse().map_err(|_| bad())?,
                episode_id: f[4].parse().map_err(|_| bad())?,
            })
        })
        .collect()
}

/// Waits until the agent has logged episode `episode_id` (an error after `timeout`).
fn wait_for_episode_log(
    path: &std::path::Path,
    episode_id: u64,
    timeout: std::time::Duration,
) -> Result<Option<LoggedEpisode>, CliError> {
    let deadline = std::time::Instant::now() + timeout;
    loop {
        if let Ok(text) = std::fs::read_to_string(path) {
            let rows = parse_episode_log(&text).map_err(|problem| CliError::EpisodeLog {
                path: path.to_path_buf(),
                problem,
            })?;
            if let Some(row) = rows.iter().find(|r| r.episode_id == episode_id) {
                return Ok(Some(*row));
            }
        }
        if std::time::Instant::now() >= deadline {
            return Err(CliError::EpisodeNotLogged {
                path: path.to_path_buf(),
                episode: episode_id,
                timeout,
            });
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
}

fn status_name(summary: &RunSummary) -> &'static str {
    match RunStatus::try_from(summary.status) {
        Ok(RunStatus::Completed) => "completed",
        Ok(RunStatus::Stopped) => "stopped",
        Ok(RunStatus::SafeStop) => "safe stop",
        _ => "unknown status",
    }
}
