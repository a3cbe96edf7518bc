//! The latency run on the three services (through the launcher), measured by the plant.

use super::*;
use crate::ipc::RunSummary;

/// Runs the services episode after episode until `spec.steps` are recorded.
pub fn run_services(spec: &BenchSpec, prepared: &Prepared) -> Result<BenchReport, RuntimeError> {
    let work = WorkDir::create()?;
    let hdr = work.0.join("hdr");
    let (launch, setup) = launch_spec(spec, prepared, &work.0, &hdr)?;
    let wait = launch.options.wait.mode;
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
        // Counted before the episode: the errors reading its files name it.
        episode_id += 1;
        let episode = MeasuredEpisode {
            id: episode_id,
            hdr: &hdr,
            period: prepared.period,
        };
        let summary = match episode.run(&mut session, &mut probe, &spec.scenario, &mut report) {
            Ok((summary, added)) => {
                synthetic += added;
                summary
            }
            Err(e) => break Err(e),
        };
        progress.set(report.steps);
        if let Err(e) = check_episode_end(&summary, episode_id, &mut report) {
            break Err(e);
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
    report.close(started, load_start, probe, prepared.period, synthetic);
    Ok(report)
}

/// The launch of the services on a private copy of the configs in `work` (with the run's
/// `services.toml`), the plant writing its histograms to `hdr`; and the setup they load.
fn launch_spec(
    spec: &BenchSpec,
    prepared: &Prepared,
    work: &Path,
    hdr: &Path,
) -> Result<(LaunchSpec, Setup), RuntimeError> {
    let configs = work.join("configs");
    copy_configs(&spec.config_dir, &configs, &prepared.services_toml)?;
    let instance = InstanceName::new(&format!("bench-{}", std::process::id()))?;
    let options = ServiceOptions::resolve(&ServiceArgs {
        config: Some(configs),
        instance: Some(instance),
        mode: Some(spec.mode),
        wait: spec.wait,
        iox_prefix: spec.iox_prefix.clone(),
    })?;
    let setup = options.load_setup()?;
    let launch = LaunchSpec {
        options,
        scenario: spec.scenario.clone(),
        controller: spec.controller,
        seed: None,
        checkpoint: prepared.checkpoint.clone(),
        bin_dir: launcher::sibling_bin_dir()?,
        extra_args: [
            vec!["--hdr-out".into(), hdr.to_path_buf().into_os_string()],
            Vec::new(),
            Vec::new(),
        ],
        remote: [false; 3],
        attached: false,
    };
    Ok((launch, setup))
}

/// One measured episode of the services: its number in this run, where the plant writes its
/// histograms, the tick period (realtime) for the e2e correction.
struct MeasuredEpisode<'a> {
    id: u64,
    hdr: &'a Path,
    period: Option<Duration>,
}

impl MeasuredEpisode<'_> {
    /// Runs the episode, reads the histograms (and, with the OS probe, the deadline-miss
    /// windows) the plant wrote for it, and adds them and its counts to `report`. Returns the
    /// summary and the e2e samples added for the ticks a late step skipped.
    fn run(
        &self,
        session: &mut launcher::Session<'_>,
        probe: &mut Option<ProbeRun>,
        scenario: &str,
        report: &mut BenchReport,
    ) -> Result<(RunSummary, u64), RuntimeError> {
        let start = SystemTime::now();
        let t0 = Instant::now();
        if let Some(p) = probe.as_mut() {
            p.begin_episode();
        }
        let summary = session.run_episode(scenario, None)?;
        let episode_id = self.id;
        let duration = t0.elapsed();
        let misses_path = self.hdr.join(miss_file_name(summary.episode_id));
        let os_wakeup = match probe.as_mut() {
            None => None,
            Some(p) => match MissWindows::read_file(&misses_path) {
                Ok(w) => Some(p.end_episode(&w)),
                Err(e) => {
                    return Err(BenchError::MissWindows {
                        path: misses_path,
                        episode: episode_id,
                        source: e,
                    }
                    .into());
                }
            },
        };
        let _ = std::fs::remove_file(&misses_path);
        let path = self.hdr.join(episode_file_name(summary.episode_id));
        let mut h = match StageHistograms::read_episode_file(&path) {
            Ok(h) => h,
            Err(e) => {
                return Err(BenchError::Histograms {
                    path,
                    episode: episode_id,
                    source: e,
                }
                .into());
            }
        };
        let _ = std::fs::remove_file(&path);
        let synthetic = correct_e2e(&mut h, self.period);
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
        Ok((summary, synthetic))
    }
}

/// How an episode ended: a stopped one ends the run (interrupted), an incomplete one is
/// counted, one without steps is an error (the run would never end).
fn check_episode_end(
    summary: &RunSummary,
    episode_id: u64,
    report: &mut BenchReport,
) -> Result<(), RuntimeError> {
    match RunStatus::try_from(summary.status) {
        Ok(RunStatus::Completed) => {}
        Ok(RunStatus::Stopped) => {
            return Err(RuntimeError::Interrupted {
                during: format!("after {} steps", report.steps),
            });
        }
        _ => report.incomplete_episodes += 1,
    }
    if summary.steps == 0 {
        return Err(BenchError::NoSteps {
            episode: episode_id,
        }
        .into());
    }
    Ok(())
}

pub(super) fn empty_report(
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
