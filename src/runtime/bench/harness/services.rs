//! The latency run on the three services (through the launcher), measured by the plant.

use super::*;

/// Runs the services episode after episode until `spec.steps` are recorded.
pub fn run_services(spec: &BenchSpec, prepared: &Prepared) -> Result<BenchReport, RuntimeError> {
    let work = WorkDir::create()?;
    let configs = work.0.join("configs");
    let hdr = work.0.join("hdr");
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
        remote: [false; 3],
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
                    break Err(BenchError::MissWindows {
                        path: misses_path,
                        episode: episode_id,
                        source: e,
                    }
                    .into());
                }
            },
        };
        let _ = std::fs::remove_file(&misses_path);
        let path = hdr.join(episode_file_name(summary.episode_id));
        let mut h = match StageHistograms::read_episode_file(&path) {
            Ok(h) => h,
            Err(e) => {
                break Err(BenchError::Histograms {
                    path,
                    episode: episode_id,
                    source: e,
                }
                .into());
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
                break Err(RuntimeError::Interrupted {
                    during: format!("after {} steps", report.steps),
                });
            }
            _ => report.incomplete_episodes += 1,
        }
        if summary.steps == 0 {
            break Err(BenchError::NoSteps {
                episode: episode_id,
            }
            .into());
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
