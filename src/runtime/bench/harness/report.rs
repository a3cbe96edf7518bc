//! What a latency run reports: per-stage histograms, fallbacks, the OS probe's findings, and
//! their text, JSON and HdrHistogram-log forms.

use super::*;

/// Fallbacks over a run (from the commands' flags).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Fallbacks {
    /// MPC-only steps.
    pub agent: u64,
    /// Shifted-plan steps.
    pub mpc: u64,
    /// Safe-stop commands.
    pub safe_stop: u64,
}

/// One episode's histograms and wall-clock span (an interval of the HdrHistogram logs).
#[derive(Debug, Clone)]
pub struct Interval {
    pub start: SystemTime,
    pub duration: Duration,
    pub histograms: StageHistograms,
    /// The OS probe's wake-up overshoot during the episode, ns (None without a probe).
    pub os_wakeup: Option<Histogram<u64>>,
}

/// What the OS probe saw during a run's episodes.
#[derive(Debug, Clone)]
pub struct OsProbeReport {
    pub settings: ProbeSettings,
    /// The CPUs probed, one thread each.
    pub cpus: Vec<usize>,
    /// Wake-up overshoot over the episodes, every CPU merged, ns.
    pub overshoot: Histogram<u64>,
    /// Stalls (overshoot above the threshold) overlapping an episode.
    pub stalls: u64,
    /// The longest of them, ns (0 without stalls).
    pub longest_stall_ns: u64,
    /// Stalls not kept (beyond the per-CPU bound); not in `stalls`.
    pub stalls_dropped: u64,
    /// Deadline misses whose step span overlaps a stall.
    pub deadline_misses_during_os_stalls: u64,
    /// Deadline misses with a known span (all of them unless an episode had more than
    /// `latency::MAX_MISS_WINDOWS`).
    pub deadline_misses_with_window: u64,
    /// Probe settings the OS refused, one line each.
    pub warnings: Vec<String>,
}

/// Collects, over a run, what the OS probe is intersected with: the episodes' spans and the
/// deadline-missed steps' spans (CLOCK_MONOTONIC, ns).
pub(super) struct ProbeRun {
    probe: OsProbe,
    episodes: Vec<[u64; 2]>,
    misses: Vec<[u64; 2]>,
    episode_start_ns: u64,
}

impl ProbeRun {
    pub(super) fn start(settings: Option<&ProbeSettings>) -> Result<Option<Self>, RuntimeError> {
        settings
            .map(|s| {
                Ok(Self {
                    probe: OsProbe::start(s)?,
                    episodes: Vec::new(),
                    misses: Vec::new(),
                    episode_start_ns: 0,
                })
            })
            .transpose()
    }

    pub(super) fn begin_episode(&mut self) {
        self.probe.begin_interval();
        self.episode_start_ns = ipc::monotonic_ns();
    }

    /// The episode's overshoot histogram; `misses` are its missed steps' spans.
    pub(super) fn end_episode(&mut self, misses: &MissWindows) -> Histogram<u64> {
        self.episodes
            .push([self.episode_start_ns, ipc::monotonic_ns()]);
        self.misses.extend_from_slice(misses.windows());
        self.probe.end_interval()
    }

    pub(super) fn finish(self, intervals: &[Interval]) -> OsProbeReport {
        let record = self.probe.finish();
        let in_episodes: Vec<_> = record
            .stalls
            .iter()
            .filter(|s| self.episodes.iter().any(|[a, b]| s.overlaps(*a, *b)))
            .collect();
        let mut overshoot = new_histogram();
        for h in intervals.iter().filter_map(|i| i.os_wakeup.as_ref()) {
            overshoot.add(h).expect("histograms share their bounds");
        }
        OsProbeReport {
            settings: record.settings.clone(),
            cpus: record.cpus.clone(),
            overshoot,
            stalls: in_episodes.len() as u64,
            longest_stall_ns: in_episodes
                .iter()
                .map(|s| s.overshoot_ns())
                .max()
                .unwrap_or(0),
            stalls_dropped: record.stalls_dropped,
            deadline_misses_during_os_stalls: self
                .misses
                .iter()
                .filter(|[a, b]| os_probe::any_overlaps(&record.stalls, *a, *b))
                .count() as u64,
            deadline_misses_with_window: self.misses.len() as u64,
            warnings: record.warnings,
        }
    }
}

/// The coordinated-omission correction applied to `e2e` in realtime runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoCorrection {
    /// The expected interval: the tick period, ns.
    pub expected_interval_ns: u64,
    /// Samples the correction added.
    pub synthetic_samples: u64,
}

/// What a bench run measured.
#[derive(Debug, Clone)]
pub struct BenchReport {
    pub target: Target,
    pub mode: LoopMode,
    /// The services' wait mode (None in-process).
    pub wait: Option<WaitMode>,
    /// The realtime tick rate, Hz (None in lockstep).
    pub rate_hz: Option<f64>,
    pub controller: ControllerKind,
    pub scenario: String,
    /// Control steps recorded.
    pub steps: u64,
    pub episodes: u64,
    /// Episodes that ended otherwise than completed (safe stop, stopped).
    pub incomplete_episodes: u64,
    pub deadline_misses: u64,
    pub fallbacks: Fallbacks,
    /// The effective budgets, µs: agent, mpc, e2e.
    pub budgets_us: [u64; 3],
    /// Every episode merged (e2e corrected in realtime).
    pub histograms: StageHistograms,
    /// Per episode, for the interval logs.
    pub intervals: Vec<Interval>,
    pub co_correction: Option<CoCorrection>,
    /// Wall time of the whole measurement, s.
    pub wall_s: f64,
    /// The host's 1-minute load average at the start and the end of the measurement
    /// (`/proc/loadavg`; None where unavailable): context for the tails on a shared machine.
    pub load_average: Option<(f64, f64)>,
    /// The OS probe (realtime runs unless disabled).
    pub os_probe: Option<OsProbeReport>,
    pub notes: Vec<String>,
}

/// The stages with samples, in report order (the six stages, then `tick_interval`).
pub fn reported_stages(h: &StageHistograms) -> Vec<(&'static str, &Histogram<u64>)> {
    let mut out: Vec<(&'static str, &Histogram<u64>)> = Stage::ALL
        .iter()
        .map(|s| (s.name(), h.stage(*s)))
        .filter(|(_, h)| !h.is_empty())
        .collect();
    if !h.tick_interval().is_empty() {
        out.push((TICK_INTERVAL, h.tick_interval()));
    }
    out
}

fn us(ns: u64) -> f64 {
    (ns as f64 / 1000.0 * 1000.0).round() / 1000.0
}

fn percentile_ns(h: &Histogram<u64>, p: f64) -> u64 {
    if p >= 100.0 {
        h.max()
    } else {
        h.value_at_percentile(p)
    }
}

impl BenchReport {
    /// Ends a run: its wall time, the load average over it (start and end), the OS probe's
    /// findings and, in realtime, the coordinated-omission correction applied.
    pub(super) fn close(
        &mut self,
        started: std::time::Instant,
        load_start: Option<f64>,
        probe: Option<ProbeRun>,
        period: Option<Duration>,
        synthetic_samples: u64,
    ) {
        self.wall_s = started.elapsed().as_secs_f64();
        self.load_average = load_start.zip(load_average_1m());
        self.os_probe = probe.map(|p| p.finish(&self.intervals));
        if let Some(period) = period {
            self.co_correction = Some(CoCorrection {
                expected_interval_ns: period.as_nanos() as u64,
                synthetic_samples,
            });
        }
    }

    /// `e2e` at percentile `p` (100 = max), µs; None without samples.
    pub fn e2e_us(&self, p: f64) -> Option<f64> {
        let h = self.histograms.stage(Stage::EndToEnd);
        (!h.is_empty()).then(|| us(percentile_ns(h, p)))
    }

    /// The JSON summary (schema in `docs/latency.md`).
    pub fn to_json(&self) -> serde_json::Value {
        let percentiles = |h: &Histogram<u64>| {
            serde_json::json!({
                "count": h.len(),
                "p50_us": us(percentile_ns(h, 50.0)),
                "p90_us": us(percentile_ns(h, 90.0)),
                "p99_us": us(percentile_ns(h, 99.0)),
                "p999_us": us(percentile_ns(h, 99.9)),
                "p9999_us": us(percentile_ns(h, 99.99)),
                "max_us": us(h.max()),
            })
        };
        let mut stages = serde_json::Map::new();
        for (name, h) in reported_stages(&self.histograms) {
            stages.insert(name.into(), percentiles(h));
        }
        if let Some(p) = &self.os_probe {
            stages.insert(OS_WAKEUP.into(), percentiles(&p.overshoot));
        }
        serde_json::json!({
            "target": self.target.as_str(),
            "steps": self.steps,
            "episodes": self.episodes,
            "incomplete_episodes": self.incomplete_episodes,
            "rate_hz": self.rate_hz,
            "mode": self.mode.as_str(),
            "wait": self.wait.map_or("none", WaitMode::as_str),
            "controller": self.controller.name(),
            "scenario": self.scenario,
            "stages": stages,
            "deadline_misses": self.deadline_misses,
            "fallbacks": {
                "agent": self.fallbacks.agent,
                "mpc": self.fallbacks.mpc,
                "safe_stop": self.fallbacks.safe_stop,
            },
            "budgets_us": {
                "agent": self.budgets_us[0],
                "mpc": self.budgets_us[1],
                "e2e": self.budgets_us[2],
            },
            "coordinated_omission": self.co_correction.map(|c| serde_json::json!({
                "method": "record_correct",
                "expected_interval_us": us(c.expected_interval_ns),
                "synthetic_samples": c.synthetic_samples,
            })),
            "wall_s": (self.wall_s * 1000.0).round() / 1000.0,
            "load_average": self.load_average.map(|(a, b)| [a, b]),
            "deadline_misses_during_os_stalls": self
                .os_probe
                .as_ref()
                .map(|p| p.deadline_misses_during_os_stalls),
            "os_probe": self.os_probe.as_ref().map(|p| serde_json::json!({
                "period_us": us(p.settings.period.as_nanos() as u64),
                "stall_threshold_us": us(p.settings.stall_threshold.as_nanos() as u64),
                "sched_fifo_priority": p.settings.fifo_priority,
                "cpus": p.cpus,
                "wakeups": p.overshoot.len(),
                "stalls": p.stalls,
                "longest_stall_us": us(p.longest_stall_ns),
                "stalls_dropped": p.stalls_dropped,
                "deadline_misses_with_window": p.deadline_misses_with_window,
            })),
        })
    }

    /// The human-readable table.
    pub fn text(&self) -> String {
        let mut out = format!(
            "ac3 bench: {} with {}, {} ({}{}{}): {} steps in {} episode{}, {:.1} s\n",
            self.scenario,
            self.controller.label(),
            match self.target {
                Target::Services => "services",
                Target::InProcess => "in-process",
            },
            self.mode,
            self.rate_hz.map_or(String::new(), |r| format!(" {r} Hz")),
            self.wait.map_or(String::new(), |w| format!(", wait {w}")),
            self.steps,
            self.episodes,
            if self.episodes == 1 { "" } else { "s" },
            self.wall_s
        );
        for note in &self.notes {
            out += &format!("  note: {note}\n");
        }
        if let Some((a, b)) = self.load_average {
            out +=
                &format!("  host load        {a:.2} at start, {b:.2} at end (1-minute average)\n");
        }
        out += "  stage (µs)          count       p50       p90       p99     p99.9    p99.99       max\n";
        let row = |name: &str, h: &Histogram<u64>| {
            let mut line = format!("  {name:<16}{:>9}", h.len());
            for p in PERCENTILES {
                line += &format!(" {:>9.1}", us(percentile_ns(h, p)));
            }
            line + "\n"
        };
        for (name, h) in reported_stages(&self.histograms) {
            out += &row(name, h);
        }
        if let Some(p) = &self.os_probe {
            out += &row(OS_WAKEUP, &p.overshoot);
        }
        if let Some(c) = self.co_correction {
            out += &format!(
                "  e2e corrected for coordinated omission (record_correct, expected interval \
                 {:.0} µs): {} synthetic samples\n",
                us(c.expected_interval_ns),
                c.synthetic_samples
            );
        }
        out += &format!(
            "  deadline misses  {} (e2e budget {} µs{})\n",
            self.deadline_misses,
            self.budgets_us[2],
            if self.mode == LoopMode::Lockstep {
                ", not enforced in lockstep"
            } else {
                ""
            }
        );
        if let Some(p) = &self.os_probe {
            let cpus: Vec<String> = p.cpus.iter().map(usize::to_string).collect();
            out += &format!(
                "  os probe         {} µs sleeps on CPU {} ({}): {} stalls > {:.0} µs{}\n",
                p.settings.period.as_micros(),
                cpus.join(", "),
                match p.settings.fifo_priority {
                    0 => "normal scheduler".to_string(),
                    n => format!("SCHED_FIFO {n}"),
                },
                p.stalls,
                us(p.settings.stall_threshold.as_nanos() as u64),
                if p.stalls > 0 {
                    format!(" (longest {:.1} µs)", us(p.longest_stall_ns))
                } else {
                    String::new()
                }
            );
            out += &format!(
                "  misses in stalls {} of {} deadline misses coincided with an OS stall\n",
                p.deadline_misses_during_os_stalls, self.deadline_misses
            );
            for w in &p.warnings {
                out += &format!("  warning: {w}\n");
            }
        }
        out += &format!(
            "  fallbacks        agent {}, mpc {}, safe stop {}\n",
            self.fallbacks.agent, self.fallbacks.mpc, self.fallbacks.safe_stop
        );
        if self.incomplete_episodes > 0 {
            out += &format!(
                "  incomplete       {} episodes ended before the course's end\n",
                self.incomplete_episodes
            );
        }
        out
    }

    /// Writes one HdrHistogram interval log per reported stage into `dir` (`<stage>.hlog`, one
    /// interval per episode, values in ns, V2 compressed encoding, untagged so that the standard
    /// tools read them by default). Returns the files written.
    pub fn write_interval_logs(&self, dir: &Path) -> Result<Vec<PathBuf>, RuntimeError> {
        std::fs::create_dir_all(dir).map_err(|e| RuntimeError::io(dir, "create", e))?;
        let base = self.intervals.first().map_or(UNIX_EPOCH, |i| i.start);
        let mut written = Vec::new();
        let mut names: Vec<&str> = reported_stages(&self.histograms)
            .into_iter()
            .map(|(name, _)| name)
            .collect();
        if self.os_probe.is_some() {
            names.push(OS_WAKEUP);
        }
        let empty = new_histogram();
        for name in names {
            let mut text = Vec::new();
            let mut serializer = V2DeflateSerializer::new();
            {
                let mut log = IntervalLogWriterBuilder::new()
                    .add_comment(&format!(
                        "ac3 bench: {} {name}, {} {} ({}), {} {}, values in ns",
                        if name == OS_WAKEUP {
                            "os probe wake-up overshoot"
                        } else {
                            "stage"
                        },
                        self.target.as_str(),
                        self.mode,
                        self.wait.map_or("no ipc", WaitMode::as_str),
                        self.scenario,
                        self.controller.name()
                    ))
                    .add_comment("one interval per episode; max column in ms")
                    .with_start_time(base)
                    .with_base_time(base)
                    .with_max_value_divisor(1e6)
                    .begin_log_with(&mut text, &mut serializer)
                    .map_err(BenchError::IntervalLogStart)?;
                for interval in &self.intervals {
                    let h = if name == TICK_INTERVAL {
                        interval.histograms.tick_interval()
                    } else if name == OS_WAKEUP {
                        interval.os_wakeup.as_ref().unwrap_or(&empty)
                    } else {
                        let stage = *Stage::ALL
                            .iter()
                            .find(|s| s.name() == name)
                            .expect("a reported stage");
                        interval.histograms.stage(stage)
                    };
                    let offset = interval.start.duration_since(base).unwrap_or_default();
                    log.write_histogram(h, offset, interval.duration, None)
                        .map_err(BenchError::IntervalLogWrite)?;
                }
            }
            let path = dir.join(format!("{name}.hlog"));
            write_atomic(&path, &text)?;
            written.push(path);
        }
        Ok(written)
    }
}
