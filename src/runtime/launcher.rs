//! Starts `ac3-plant`, `ac3-mpc` and `ac3-agent` as child processes, runs one episode through
//! the episode-control service and returns the plant's `RunSummary` (`ac3 run`).
//!
//! The launcher never leaves children or shared memory behind: every child is terminated
//! (SIGTERM, then SIGKILL after a grace period) and waited for on every path, and on an error
//! path the resources of killed children are cleaned before returning.

use std::path::PathBuf;
use std::process::{Child, Command as Process, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use crate::control::{self, Setup};
use crate::ipc::{EpisodeCommand, EpisodeControl, Publisher, RunSummary, WaitSettings};

use super::error::RuntimeError;
use super::service::{ServiceOptions, controller_to_wire};
use super::settings::LoopMode;

/// The three service binaries, in start order.
pub const SERVICE_BINARIES: [&str; 3] = ["ac3-plant", "ac3-mpc", "ac3-agent"];

/// How long a child may take to exit after SIGTERM before it is killed.
pub const TERMINATE_GRACE: Duration = Duration::from_secs(5);

/// One episode to run on the services.
#[derive(Debug, Clone)]
pub struct LaunchSpec {
    /// Resolved service options (config dir, instance, mode, wait, iceoryx2 prefix).
    pub options: ServiceOptions,
    pub scenario: String,
    pub controller: control::ControllerKind,
    /// Seed of the episode (default: the scenario's).
    pub seed: Option<u64>,
    /// Policy checkpoint for the learnt controllers.
    pub checkpoint: Option<PathBuf>,
    /// Where the service binaries are.
    pub bin_dir: PathBuf,
}

/// The directory of the running executable, where the service binaries are installed.
pub fn sibling_bin_dir() -> Result<PathBuf, RuntimeError> {
    let exe = std::env::current_exe()
        .map_err(|e| RuntimeError::Failed(format!("cannot locate the running executable: {e}")))?;
    exe.parent()
        .map(PathBuf::from)
        .ok_or_else(|| RuntimeError::Failed(format!("{}: no parent directory", exe.display())))
}

/// Runs one episode and returns its summary. `setup` is the loaded config directory (already
/// validated by the caller, who also resolved the scenario and checked the checkpoint).
pub fn run_episode(spec: &LaunchSpec, setup: &Setup) -> Result<RunSummary, RuntimeError> {
    let opts = &spec.options;
    let scenario = setup.scenarios.get(&spec.scenario).ok_or_else(|| {
        RuntimeError::Usage(format!(
            "unknown scenario `{}`; known: {}",
            spec.scenario,
            setup.scenarios.names().join(", ")
        ))
    })?;
    let seed = spec.seed.unwrap_or(scenario.spec.seed);
    for bin in SERVICE_BINARIES {
        let path = spec.bin_dir.join(bin);
        if !path.is_file() {
            return Err(RuntimeError::Failed(format!(
                "{}: service binary not found (build with `cargo build --release --bins`)",
                path.display()
            )));
        }
    }
    let node = opts.open_node(&format!("ac3-run-{}", std::process::id()))?;
    let wait = opts.wait;
    let control = node.publisher::<EpisodeControl>(wait.mode)?;
    let summaries = node.subscriber::<RunSummary>(WaitSettings::new(wait.mode))?;
    let mut children = Children::spawn(spec)?;
    let result = drive(spec, setup, seed, &control, &summaries, &mut children);
    let result = match result {
        Ok(summary) => children.terminate().map(|()| summary),
        Err(e) => {
            children.kill_all();
            Err(e)
        }
    };
    node.cleanup_dead_nodes();
    result
}

/// Reset (until all three services have subscribed), Start, then wait for the summary.
fn drive(
    spec: &LaunchSpec,
    setup: &Setup,
    seed: u64,
    control: &Publisher<EpisodeControl>,
    summaries: &crate::ipc::Subscriber<RunSummary>,
    children: &mut Children,
) -> Result<RunSummary, RuntimeError> {
    let opts = &spec.options;
    let episode_id = 1;
    let controller = controller_to_wire(spec.controller);
    let mut seq = 0u64;
    let mut message = |command: EpisodeCommand| {
        seq += 1;
        EpisodeControl::new(seq, episode_id, command, controller, seed, &spec.scenario)
            .map_err(|e| RuntimeError::Usage(format!("scenario `{}`: {e}", spec.scenario)))
    };
    let startup_deadline =
        Instant::now() + Duration::from_secs_f64(opts.settings.startup_timeout_s);
    let stop = super::signal::stop_flag()?;
    loop {
        if super::signal::stop_requested(stop) {
            return Err(RuntimeError::Failed("interrupted during start-up".into()));
        }
        children.check_alive()?;
        let delivered = control.send(&mut message(EpisodeCommand::Reset)?)?;
        if delivered >= SERVICE_BINARIES.len() {
            break;
        }
        if Instant::now() >= startup_deadline {
            return Err(RuntimeError::Failed(format!(
                "only {delivered} of {} services subscribed to ac3/{}/episode within {} s",
                SERVICE_BINARIES.len(),
                opts.instance,
                opts.settings.startup_timeout_s
            )));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    control.send(&mut message(EpisodeCommand::Start)?)?;

    let ts = setup.control_period_s();
    let scenario = setup
        .scenarios
        .get(&spec.scenario)
        .expect("checked by run_episode");
    let max_steps = (scenario.spec.max_duration_s / ts).ceil()
        + f64::from(opts.settings.fallback.max_safe_stop_steps);
    let per_step = match opts.mode {
        LoopMode::Realtime => opts.settings.tick_period(ts).as_secs_f64(),
        LoopMode::Lockstep => 0.5,
    };
    let run_deadline = Instant::now()
        + Duration::from_secs_f64(max_steps * per_step)
        + opts.settings.fallback.lockstep_timeout()
        + Duration::from_secs(60);
    let stop = super::signal::stop_flag()?;
    let mut stop_sent: Option<Instant> = None;
    loop {
        if stop_sent.is_none() && super::signal::stop_requested(stop) {
            // SIGINT/SIGTERM: ask the plant to end the episode (it brakes to standstill and
            // publishes a summary with status Stopped), then shut the services down.
            control.send(&mut message(EpisodeCommand::Stop)?)?;
            stop_sent = Some(Instant::now());
        }
        if stop_sent.is_some_and(|t| t.elapsed() > Duration::from_secs(5)) {
            return Err(RuntimeError::Failed(
                "interrupted, and the plant sent no summary".into(),
            ));
        }
        children.check_alive()?;
        if let Some(summary) =
            super::service::interruptible(summaries.wait_for(Duration::from_millis(100)))?
            && summary.episode_id == episode_id
        {
            let _ = control.send(&mut message(EpisodeCommand::Stop)?);
            return Ok(summary);
        }
        if Instant::now() >= run_deadline {
            return Err(RuntimeError::Failed(format!(
                "no run summary on ac3/{}/summary before the run's time limit",
                opts.instance
            )));
        }
    }
}

/// The service processes of one run.
struct Children {
    procs: Vec<(&'static str, Child)>,
}

impl Children {
    fn spawn(spec: &LaunchSpec) -> Result<Self, RuntimeError> {
        let opts = &spec.options;
        let mut children = Self { procs: Vec::new() };
        for bin in SERVICE_BINARIES {
            let mut cmd = Process::new(spec.bin_dir.join(bin));
            cmd.arg("--config")
                .arg(&opts.config_dir)
                .args(["--instance", opts.instance.as_str()])
                .args(["--mode", opts.mode.as_str()])
                .args(["--wait", opts.wait.mode.as_str()])
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(Stdio::inherit())
                // The children of `ac3 run` are not the unit's main process: if `ac3 run`
                // itself runs under systemd, they must not report to its notify socket.
                .env_remove("NOTIFY_SOCKET")
                .env_remove("WATCHDOG_USEC")
                .env_remove("WATCHDOG_PID");
            if let Some(prefix) = &opts.iox_prefix {
                cmd.args(["--iox-prefix", prefix]);
            }
            if bin == "ac3-agent"
                && let Some(path) = &spec.checkpoint
            {
                cmd.arg("--checkpoint").arg(path);
            }
            match cmd.spawn() {
                Ok(child) => children.procs.push((bin, child)),
                Err(e) => {
                    children.kill_all();
                    return Err(RuntimeError::Failed(format!(
                        "cannot start {}: {e}",
                        spec.bin_dir.join(bin).display()
                    )));
                }
            }
        }
        Ok(children)
    }

    /// An error if any service has exited.
    fn check_alive(&mut self) -> Result<(), RuntimeError> {
        for (name, child) in &mut self.procs {
            if let Some(status) = child
                .try_wait()
                .map_err(|e| RuntimeError::Failed(format!("{name}: {e}")))?
            {
                return Err(RuntimeError::Failed(format!(
                    "{name} exited early ({})",
                    describe(status)
                )));
            }
        }
        Ok(())
    }

    /// SIGTERM to every child, then waits; a child that does not exit within the grace
    /// period is killed. An error if any exited unsuccessfully.
    fn terminate(&mut self) -> Result<(), RuntimeError> {
        for (_, child) in &self.procs {
            send_sigterm(child);
        }
        let deadline = Instant::now() + TERMINATE_GRACE;
        let mut failures = Vec::new();
        for (name, mut child) in self.procs.drain(..) {
            let status = loop {
                match child.try_wait() {
                    Ok(Some(status)) => break Some(status),
                    Ok(None) if Instant::now() < deadline => {
                        std::thread::sleep(Duration::from_millis(10));
                    }
                    _ => {
                        let _ = child.kill();
                        let _ = child.wait();
                        break None;
                    }
                }
            };
            match status {
                Some(s) if s.success() => {}
                Some(s) => failures.push(format!("{name} exited with {}", describe(s))),
                None => failures.push(format!(
                    "{name} did not exit within {TERMINATE_GRACE:?} of SIGTERM and was killed"
                )),
            }
        }
        if failures.is_empty() {
            Ok(())
        } else {
            Err(RuntimeError::Failed(failures.join("; ")))
        }
    }

    fn kill_all(&mut self) {
        for (_, mut child) in self.procs.drain(..) {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

impl Drop for Children {
    fn drop(&mut self) {
        self.kill_all();
    }
}

/// Sends SIGTERM (the services' orderly shutdown) to a child.
pub fn send_sigterm(child: &Child) {
    if let Ok(pid) = libc::pid_t::try_from(child.id()) {
        // SAFETY: kill(2) with a pid this process spawned and has not yet waited for, so the
        // pid cannot have been reused.
        unsafe {
            libc::kill(pid, libc::SIGTERM);
        }
    }
}

fn describe(status: ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(code), _) => format!("exit code {code}"),
        (None, Some(sig)) => format!("signal {sig}"),
        _ => status.to_string(),
    }
}
