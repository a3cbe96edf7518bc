//! `ac3 eval`: every controller on every chosen scenario, in-process and in lockstep, and the
//! paper's Table I, Figs. 2–5 from the results.
//!
//! Outputs in `--out DIR` (default `runs/eval`), each written atomically: `table.csv` (one row
//! per scenario × controller), `table.json` (the object `--json` prints), `table.md` (Table I),
//! `traces/<scenario>_<controller>.csv` (per step), and the figures `fig2_rms.png`,
//! `fig2_settled_rms.png`, `fig2_jerk.png`, `fig3_<scenario>.png` (speed and speed error),
//! `fig4_split.png`, `fig5a_rewards.png`. An episode that did not finish is marked † in every
//! table and figure and is never shown as best.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::control::ControllerKind;
use crate::episode::Setup;
use crate::episode::closed_loop::{EpisodeResult, TraceRow, run_episode};
use crate::episode::env::spaces;
use crate::episode::setup::{Episode, EpisodeEnd};
use crate::eval::figures::FigureError;
use crate::eval::metrics::{SETTLED_TOLERANCE_MPS, TrackingMetrics};
use crate::eval::scenario::{CheckpointStage, Scenario};
use crate::plant::terrain::{Soil, Terrain, TerrainProfile};
use crate::reference::SpeedProfile;
use crate::rl::checkpoint::Checkpoint;
use crate::rl::inference::Policy;

use super::{CliError, Context, write_atomic};

mod compare;

/// Arguments of `ac3 eval`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Directory with `<controller>/final.safetensors` and `<controller>/steps-5000.safetensors`
    /// (and `<controller>/curve.csv` for Fig. 5a), as written by `ac3 train` (default:
    /// ./checkpoints, else the shipped policies).
    #[arg(long, value_name = "DIR")]
    pub checkpoints: Option<PathBuf>,
    /// Comma-separated scenario names of scenarios.toml (default: all).
    #[arg(long, value_name = "LIST", value_delimiter = ',')]
    pub scenarios: Vec<String>,
    /// Drive every chosen scenario on this ground instead: a preset of terrains.toml, a soil of
    /// soils.csv by name, or a TOML file with one soil (n, k_c, k_phi, c, phi_deg, K).
    #[arg(long, value_name = "NAME|FILE")]
    pub terrain: Option<String>,
    /// Drive every chosen scenario with this reference instead: a CSV of distance_m,speed_mps
    /// (the course ends at its last distance).
    #[arg(long, value_name = "FILE")]
    pub profile: Option<PathBuf>,
    /// Output directory.
    #[arg(long, value_name = "DIR", default_value = "runs/eval")]
    pub out: PathBuf,
    /// Print the results as one JSON object on stdout (instead of the table).
    #[arg(long)]
    pub json: bool,
    /// Also solve every RTI QP with clarabel to 1e-12 on the same linearisation and report the
    /// largest |Δu| between the plans, in `OUT/backend_comparison.json` too (verification:
    /// slower, same trajectories); exit 1 if an active-set plan is more than 1e-6 off.
    #[arg(long)]
    pub compare_backends: bool,
}

/// The under-trained checkpoint's file stem (`ac3 train` always writes it).
const UNDER_TRAINED_FILE: &str = "steps-5000.safetensors";
const FINAL_FILE: &str = "final.safetensors";

/// One scenario × controller result.
struct Row {
    scenario: String,
    stage: CheckpointStage,
    deformable: bool,
    kind: ControllerKind,
    result: EpisodeResult,
}

/// Runs `ac3 eval`.
pub fn run(args: &Args, ctx: &Context) -> Result<(), CliError> {
    let setup = Setup::load(&ctx.config_dir)?;
    let scenarios = select_scenarios(&setup, &args.scenarios)?;
    let terrain = args
        .terrain
        .as_deref()
        .map(|t| resolve_terrain(&setup, t))
        .transpose()?;
    let profile = args
        .profile
        .as_deref()
        .map(SpeedProfile::load_csv)
        .transpose()?;
    let checkpoints = crate::config::checkpoints_dir(args.checkpoints.as_deref());
    let policies = Policies::load(&setup, &checkpoints, &scenarios)?;

    let setup = match args.compare_backends {
        true => compare::enable(setup),
        false => setup,
    };
    let t0 = std::time::Instant::now();
    let mut rows = Vec::new();
    let total = (scenarios.len() * ControllerKind::ALL.len()) as u64;
    let progress = super::progress_bar(total, !args.json, "episodes");
    for scenario in &scenarios {
        for kind in ControllerKind::ALL {
            let episode = episode(&setup, scenario, terrain.as_ref(), profile.as_ref())?;
            let deformable = episode
                .plant
                .profile()
                .patches()
                .iter()
                .any(|p| matches!(p.terrain, Terrain::Deformable(_)));
            let policy = policies.get(kind, scenario.spec.checkpoint);
            let result =
                run_episode(&setup, kind, episode, policy).map_err(|source| CliError::Episode {
                    scenario: scenario.spec.name.clone(),
                    controller: kind,
                    source: Box::new(source),
                })?;
            rows.push(Row {
                scenario: scenario.spec.name.clone(),
                stage: scenario.spec.checkpoint,
                deformable,
                kind,
                result,
            });
            if let Some(bar) = &progress {
                bar.inc(1);
            }
        }
    }
    if let Some(bar) = progress {
        bar.finish_and_clear();
    }
    let seconds = t0.elapsed().as_secs_f64();

    let table = Table::new(&rows);
    std::fs::create_dir_all(args.out.join("traces"))
        .map_err(|e| CliError::io(&args.out, "create", e))?;
    write_atomic(&args.out.join("table.csv"), table.csv(&rows).as_bytes())?;
    let json = table.json(&rows);
    write_atomic(&args.out.join("table.json"), json.as_bytes())?;
    let markdown = table.markdown(&rows, terrain.as_ref(), args.profile.as_deref());
    write_atomic(&args.out.join("table.md"), markdown.as_bytes())?;
    for r in &rows {
        let path = args
            .out
            .join("traces")
            .join(format!("{}_{}.csv", r.scenario, r.kind.name()));
        write_atomic(&path, trace_csv(&r.result.trace).as_bytes())?;
    }
    let figures = write_figures(&args.out, &rows, &checkpoints);

    if args.json {
        outln!("{json}")?;
    } else {
        super::report(&markdown)?;
    }
    let fallbacks: u64 = rows.iter().map(|r| r.result.mpc_fallbacks).sum();
    let (as_solves, as_caps, as_failures) = crate::mpc::process_active_set_counts();
    eprintln!(
        "evaluated {} scenarios x {} controllers in {seconds:.1} s; {fallbacks} MPC fallbacks; active-set RTI QPs {as_solves}, iteration-cap hits {as_caps} ({:.3} %), other failures {as_failures}; results in {}",
        scenarios.len(),
        ControllerKind::ALL.len(),
        100.0 * as_caps as f64 / as_solves.max(1) as f64,
        args.out.display()
    );
    if args.compare_backends {
        compare::report(&setup, &args.out)?;
    }
    match figures {
        Ok(n) => eprintln!("wrote {n} figures to {}", args.out.display()),
        Err(source) => {
            return Err(CliError::Figures {
                dir: args.out.clone(),
                source,
            });
        }
    }
    Ok(())
}

fn select_scenarios(setup: &Setup, names: &[String]) -> Result<Vec<Scenario>, CliError> {
    if names.is_empty() {
        return Ok(setup.scenarios.all().to_vec());
    }
    names
        .iter()
        .map(|n| {
            setup.scenarios.get(n.trim()).cloned().ok_or_else(|| {
                CliError::Usage(format!(
                    "--scenarios: unknown scenario `{n}`; known: {}",
                    setup.scenarios.names().join(", ")
                ))
            })
        })
        .collect()
}

/// A preset, a ground name, or a TOML soil file.
fn resolve_terrain(setup: &Setup, name: &str) -> Result<TerrainProfile, CliError> {
    let path = Path::new(name);
    if path.extension().is_some_and(|e| e == "toml") || path.is_file() {
        let soil: Soil = crate::config::load_file(path)?;
        let label = path
            .file_stem()
            .map_or_else(|| name.to_string(), |s| s.to_string_lossy().into_owned());
        return Ok(TerrainProfile::uniform(Terrain::Deformable(soil)).with_name(label));
    }
    setup.terrains.profile(name).ok_or_else(|| {
        CliError::Usage(format!(
            "--terrain: unknown terrain `{name}` (not a preset, a soil or a .toml file); presets: {}; soils: {}",
            setup.terrains.names().join(", "),
            setup.terrains.soil_names().join(", ")
        ))
    })
}

/// The scenario's episode, with the terrain and/or reference replaced.
fn episode(
    setup: &Setup,
    scenario: &Scenario,
    terrain: Option<&TerrainProfile>,
    profile: Option<&SpeedProfile>,
) -> Result<Episode, CliError> {
    let mut episode = match terrain {
        None => setup.episode(scenario)?,
        Some(t) => Episode::new(
            setup.plant(t.clone(), scenario.spec.seed)?,
            scenario.profile.clone(),
            scenario.spec.course_length_m,
            scenario.spec.max_duration_s,
            setup.control_period_s(),
        ),
    };
    if let Some(p) = profile {
        let length = match p {
            SpeedProfile::Table { distance_m, .. } => *distance_m.last().expect("non-empty"),
            SpeedProfile::Constant { .. } => episode.course_length_m,
        };
        // Same time allowance per metre as the scenario.
        episode.max_duration_s *= (length / episode.course_length_m).max(0.05);
        episode.course_length_m = length;
        episode.profile = p.clone();
    }
    Ok(episode)
}

/// The learnt controllers' policies, loaded once and checked against the current layout.
struct Policies {
    by_key: Vec<((ControllerKind, CheckpointStage), Policy)>,
}

impl Policies {
    fn load(setup: &Setup, dir: &Path, scenarios: &[Scenario]) -> Result<Self, CliError> {
        let mut by_key = Vec::new();
        for stage in [CheckpointStage::Final, CheckpointStage::UnderTrained] {
            if !scenarios.iter().any(|s| s.spec.checkpoint == stage) {
                continue;
            }
            for kind in ControllerKind::LEARNT {
                let path = checkpoint_path(dir, kind, stage);
                let policy = load_policy(setup, kind, &path)?;
                by_key.push(((kind, stage), policy));
            }
        }
        Ok(Self { by_key })
    }

    fn get(&self, kind: ControllerKind, stage: CheckpointStage) -> Option<Policy> {
        self.by_key
            .iter()
            .find(|(k, _)| *k == (kind, stage))
            .map(|(_, p)| p.clone())
    }
}

/// `DIR/<controller>/final.safetensors` or `.../steps-5000.safetensors`.
pub fn checkpoint_path(dir: &Path, kind: ControllerKind, stage: CheckpointStage) -> PathBuf {
    let file = match stage {
        CheckpointStage::Final => FINAL_FILE,
        CheckpointStage::UnderTrained => UNDER_TRAINED_FILE,
    };
    dir.join(kind.name()).join(file)
}

/// Loads a checkpoint of `kind` and refuses one for another controller or layout.
pub fn load_policy(setup: &Setup, kind: ControllerKind, path: &Path) -> Result<Policy, CliError> {
    let ckpt = Checkpoint::load(path).map_err(|source| CliError::PolicyCheckpoint {
        controller: kind,
        dir: path
            .parent()
            .map_or(".".into(), |p| p.display().to_string()),
        source,
    })?;
    if ckpt.env != kind.name() {
        return Err(CliError::Usage(format!(
            "{}: checkpoint is for `{}`, not `{kind}`",
            path.display(),
            ckpt.env
        )));
    }
    let (obs, act) = spaces(kind, &setup.controllers);
    ckpt.check_layout(path, &obs, &act)
        .map_err(CliError::Checkpoint)?;
    ckpt.policy().map_err(|source| CliError::Policy {
        path: path.to_path_buf(),
        source,
    })
}

/// How an episode ended, as `ac3 eval` reports it. In-process lockstep episodes end on the
/// course or on the time limit; they have no safe stop (a failed solve falls back to the shifted
/// plan and is counted in `mpc_fallbacks`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
enum Ending {
    /// The whole course was travelled.
    Finished,
    /// The time limit ran out first.
    TimeLimit,
}

impl From<EpisodeEnd> for Ending {
    fn from(end: EpisodeEnd) -> Self {
        match end {
            EpisodeEnd::Finished => Self::Finished,
            EpisodeEnd::TimedOut => Self::TimeLimit,
        }
    }
}

impl Ending {
    /// The name in `table.csv` and `--json`.
    fn name(self) -> &'static str {
        match self {
            Self::Finished => "finished",
            Self::TimeLimit => "time_limit",
        }
    }

    /// The words in Table I.
    fn words(self) -> &'static str {
        match self {
            Self::Finished => "finished",
            Self::TimeLimit => "time limit",
        }
    }
}

/// The mark of an episode that did not finish, in every table and figure.
const UNFINISHED_MARK: &str = "†";
/// What the mark means.
const UNFINISHED_NOTE: &str =
    "did not finish the course (time limit): figures over a shorter course, never shown as best";

impl Row {
    fn metrics(&self) -> &TrackingMetrics {
        &self.result.metrics
    }

    fn ending(&self) -> Ending {
        self.result.end.into()
    }

    fn finished(&self) -> bool {
        self.ending() == Ending::Finished
    }

    /// The controller's label, marked if the episode did not finish.
    fn label(&self) -> String {
        if self.finished() {
            self.kind.label().to_string()
        } else {
            format!("{} {UNFINISHED_MARK}", self.kind.label())
        }
    }
}

/// Means of one controller's metrics over a set of scenarios.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
struct Average {
    rms_mps: f64,
    jerk_mps3: f64,
    settled_rms_mps: f64,
    settled_bias_mps: f64,
    /// Episodes averaged.
    episodes: usize,
    /// Of those, how many did not finish (the average is then marked).
    unfinished: usize,
}

fn mean_over(rows: &[Row], kind: ControllerKind, names: &[String]) -> Option<Average> {
    let picked: Vec<&Row> = rows
        .iter()
        .filter(|r| r.kind == kind && names.contains(&r.scenario))
        .collect();
    if picked.is_empty() {
        return None;
    }
    let n = picked.len() as f64;
    let mean =
        |f: fn(&TrackingMetrics) -> f64| picked.iter().map(|r| f(r.metrics())).sum::<f64>() / n;
    Some(Average {
        rms_mps: mean(TrackingMetrics::rms_mps),
        jerk_mps3: mean(TrackingMetrics::jerk_mps3),
        settled_rms_mps: mean(TrackingMetrics::settled_rms_mps),
        settled_bias_mps: mean(TrackingMetrics::settled_bias_mps),
        episodes: picked.len(),
        unfinished: picked.iter().filter(|r| !r.finished()).count(),
    })
}

/// AC³MPC's averages divided by another controller's (< 1: AC³MPC lower).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
struct Ratio {
    rms: f64,
    jerk: f64,
    settled_rms: f64,
}

impl Ratio {
    fn of(ac3: &Average, other: &Average) -> Self {
        Self {
            rms: ac3.rms_mps / other.rms_mps,
            jerk: ac3.jerk_mps3 / other.jerk_mps3,
            settled_rms: ac3.settled_rms_mps / other.settled_rms_mps,
        }
    }
}

/// Averages (and ratios) of one set of scenarios.
#[derive(Debug, Clone)]
struct AverageSet {
    /// Scenarios averaged, in order.
    names: Vec<String>,
    /// Per controller (ALL order), those with at least one of the scenarios.
    averages: Vec<(ControllerKind, Average)>,
}

impl AverageSet {
    fn new(rows: &[Row], names: Vec<String>) -> Self {
        let averages = ControllerKind::ALL
            .iter()
            .filter_map(|&k| mean_over(rows, k, &names).map(|a| (k, a)))
            .collect();
        Self { names, averages }
    }

    fn get(&self, kind: ControllerKind) -> Option<&Average> {
        self.averages
            .iter()
            .find(|(k, _)| *k == kind)
            .map(|(_, a)| a)
    }

    /// AC³MPC relative to every other controller averaged.
    fn ratios(&self) -> Vec<(ControllerKind, Ratio)> {
        let Some(ac3) = self.get(ControllerKind::Ac3Mpc) else {
            return Vec::new();
        };
        self.averages
            .iter()
            .filter(|(k, _)| *k != ControllerKind::Ac3Mpc)
            .map(|(k, a)| (*k, Ratio::of(ac3, a)))
            .collect()
    }
}

/// A JSON object keyed by controller name, in the table's controller order.
struct ByController<'a, T>(&'a [(ControllerKind, T)]);

impl<T: Serialize> Serialize for ByController<'_, T> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        let mut map = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in self.0 {
            map.serialize_entry(k.name(), v)?;
        }
        map.end()
    }
}

/// One row of `--json`: the paper's metrics, then the settled ones and how the episode ended.
#[derive(Serialize)]
struct JsonRow<'a> {
    scenario: &'a str,
    controller: &'static str,
    rms_mps: f64,
    jerk_mps3: f64,
    settled_rms_mps: f64,
    settled_bias_mps: f64,
    /// i₀; null if the speed never came within the tolerance (settled = whole course).
    start_steps: Option<u64>,
    end: Ending,
    steps: u64,
    mpc_fallbacks: u64,
    trajectory_hash: String,
}

/// The `--json` object (also `table.json`).
#[derive(Serialize)]
struct JsonReport<'a> {
    rows: Vec<JsonRow<'a>>,
    /// Over the deformable scenarios with the final checkpoints.
    averages: ByController<'a, Average>,
    averaged_over: &'a [String],
    /// AC³MPC / other, over the same scenarios.
    ratios: ByController<'a, Ratio>,
    /// The same over the deformable under-trained (5,000-step) scenarios.
    under_trained_averages: ByController<'a, Average>,
    under_trained_averaged_over: &'a [String],
    under_trained_ratios: ByController<'a, Ratio>,
}

/// Averages and improvements of Table I.
struct Table {
    /// Deformable scenarios, final checkpoints (the paper's Table I average).
    final_set: AverageSet,
    /// Deformable scenarios, under-trained checkpoints.
    under_set: AverageSet,
}

/// `**x**` for the best, plain otherwise, 3 decimals.
fn bold(best: bool, x: f64) -> String {
    if best {
        format!("**{x:.3}**")
    } else {
        format!("{x:.3}")
    }
}

/// Whether row `r`'s `f` is the lowest among the finished rows of its scenario. An unfinished
/// row is never best.
fn is_best(rows: &[Row], r: &Row, f: fn(&TrackingMetrics) -> f64) -> bool {
    r.finished()
        && rows
            .iter()
            .filter(|o| o.scenario == r.scenario && o.finished())
            .all(|o| f(o.metrics()) >= f(r.metrics()))
}

impl Table {
    fn new(rows: &[Row]) -> Self {
        let names = |stage: CheckpointStage| {
            let mut v: Vec<String> = Vec::new();
            for r in rows {
                if r.deformable && r.stage == stage && !v.contains(&r.scenario) {
                    v.push(r.scenario.clone());
                }
            }
            v
        };
        Self {
            final_set: AverageSet::new(rows, names(CheckpointStage::Final)),
            under_set: AverageSet::new(rows, names(CheckpointStage::UnderTrained)),
        }
    }

    fn csv(&self, rows: &[Row]) -> String {
        let mut s = String::from(
            "scenario,controller,rms_mps,jerk_mps3,settled_rms_mps,settled_bias_mps,start_steps,steps,end,mpc_fallbacks,trajectory_hash\n",
        );
        for r in rows {
            let m = r.metrics();
            let _ = writeln!(
                s,
                "{},{},{},{},{},{},{},{},{},{},{}",
                r.scenario,
                r.kind.name(),
                m.rms_mps(),
                m.jerk_mps3(),
                m.settled_rms_mps(),
                m.settled_bias_mps(),
                m.start_steps().map_or_else(String::new, |i| i.to_string()),
                r.result.steps,
                r.ending().name(),
                r.result.mpc_fallbacks,
                r.result.hash.hex()
            );
        }
        s
    }

    /// The `--json` object: rows, averages and ratios over the deformable final (and
    /// under-trained) scenarios, and which scenarios those are. Fixed key order.
    fn json(&self, rows: &[Row]) -> String {
        let final_ratios = self.final_set.ratios();
        let under_ratios = self.under_set.ratios();
        let report = JsonReport {
            rows: rows
                .iter()
                .map(|r| {
                    let m = r.metrics();
                    JsonRow {
                        scenario: &r.scenario,
                        controller: r.kind.name(),
                        rms_mps: m.rms_mps(),
                        jerk_mps3: m.jerk_mps3(),
                        settled_rms_mps: m.settled_rms_mps(),
                        settled_bias_mps: m.settled_bias_mps(),
                        start_steps: m.start_steps(),
                        end: r.ending(),
                        steps: r.result.steps,
                        mpc_fallbacks: r.result.mpc_fallbacks,
                        trajectory_hash: r.result.hash.hex(),
                    }
                })
                .collect(),
            averages: ByController(&self.final_set.averages),
            averaged_over: &self.final_set.names,
            ratios: ByController(&final_ratios),
            under_trained_averages: ByController(&self.under_set.averages),
            under_trained_averaged_over: &self.under_set.names,
            under_trained_ratios: ByController(&under_ratios),
        };
        serde_json::to_string(&report).expect("the report serialises (plain numbers and strings)")
    }

    /// Table I as markdown (also what is printed).
    fn markdown(
        &self,
        rows: &[Row],
        terrain: Option<&TerrainProfile>,
        profile: Option<&Path>,
    ) -> String {
        let mut s = String::from("## Table I: speed tracking per scenario and controller\n\n");
        if let Some(t) = terrain {
            let _ = writeln!(s, "Terrain replaced by `{}` in every scenario.\n", t.name());
        }
        if let Some(p) = profile {
            let _ = writeln!(
                s,
                "Reference replaced by `{}` in every scenario.\n",
                p.display()
            );
        }
        let _ = writeln!(
            s,
            "Settled: from the first step i₀ with |v − v_ref| ≤ {SETTLED_TOLERANCE_MPS} m/s to the end (the whole course if never); bias = mean of v − v_ref there (< 0: lag). Best of the finished episodes in bold.\n"
        );
        s.push_str(
            "| Scenario | Controller | δV_rms [m/s] | Avg. jerk [m/s³] | settled δV_rms [m/s] | settled bias [m/s] | i₀ [steps] | end | MPC fallbacks |\n",
        );
        s.push_str("|---|---|---:|---:|---:|---:|---:|---|---:|\n");
        let mut last = "";
        for r in rows {
            let name = if r.scenario != last {
                r.scenario.as_str()
            } else {
                ""
            };
            last = &r.scenario;
            let m = r.metrics();
            let end = if r.finished() {
                r.ending().words().to_string()
            } else {
                format!("{} {UNFINISHED_MARK}", r.ending().words())
            };
            let _ = writeln!(
                s,
                "| {name} | {} | {} | {} | {} | {:+.3} | {} | {end} | {} |",
                r.label(),
                bold(is_best(rows, r, TrackingMetrics::rms_mps), m.rms_mps()),
                bold(is_best(rows, r, TrackingMetrics::jerk_mps3), m.jerk_mps3()),
                bold(
                    is_best(rows, r, TrackingMetrics::settled_rms_mps),
                    m.settled_rms_mps()
                ),
                m.settled_bias_mps(),
                m.start_steps()
                    .map_or_else(|| "never".to_string(), |i| i.to_string()),
                r.result.mpc_fallbacks
            );
        }
        if rows.iter().any(|r| !r.finished()) {
            let _ = writeln!(s, "\n{UNFINISHED_MARK} {UNFINISHED_NOTE}.");
        }
        for (title, set) in [
            ("deformable scenarios", &self.final_set),
            (
                "deformable scenarios, under-trained (5,000-step) checkpoints",
                &self.under_set,
            ),
        ] {
            if set.names.is_empty() {
                continue;
            }
            let _ = writeln!(
                s,
                "\n**Average over the {title}** ({}):\n",
                set.names.join(", ")
            );
            s.push_str("| Controller | δV_rms [m/s] | Avg. jerk [m/s³] | settled δV_rms [m/s] | settled bias [m/s] |\n|---|---:|---:|---:|---:|\n");
            for (k, a) in &set.averages {
                let label = if a.unfinished == 0 {
                    k.label().to_string()
                } else {
                    format!(
                        "{} {UNFINISHED_MARK} ({} of {} did not finish)",
                        k.label(),
                        a.unfinished,
                        a.episodes
                    )
                };
                let _ = writeln!(
                    s,
                    "| {label} | {:.4} | {:.4} | {:.4} | {:+.4} |",
                    a.rms_mps, a.jerk_mps3, a.settled_rms_mps, a.settled_bias_mps
                );
            }
            let ratios = set.ratios();
            if ratios.is_empty() {
                continue;
            }
            let _ = writeln!(
                s,
                "\n**AC³MPC relative to the others** (averages over the {title}; ratio = AC³MPC / other, improvement = 1 − ratio):\n"
            );
            s.push_str("| vs | δV_rms ratio | δV_rms improvement | settled δV_rms ratio | settled improvement | jerk ratio | jerk improvement |\n|---|---:|---:|---:|---:|---:|---:|\n");
            for (k, q) in ratios {
                let _ = writeln!(
                    s,
                    "| {} | {:.3} | {:+.1} % | {:.3} | {:+.1} % | {:.3} | {:+.1} % |",
                    k.label(),
                    q.rms,
                    100.0 * (1.0 - q.rms),
                    q.settled_rms,
                    100.0 * (1.0 - q.settled_rms),
                    q.jerk,
                    100.0 * (1.0 - q.jerk)
                );
            }
        }
        s
    }
}

/// One trace as CSV; `d_hat` (MPC+DOB's disturbance estimate) is empty for the others.
fn trace_csv(trace: &[TraceRow]) -> String {
    let mut s =
        String::from("time_s,distance_m,speed_mps,ref_speed_mps,accel_mps2,u,a_mpc,a_rl,d_hat\n");
    for t in trace {
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{},{},{}",
            t.time_s,
            t.distance_m,
            t.speed_mps,
            t.ref_speed_mps,
            t.accel_mps2,
            t.u,
            t.a_mpc,
            t.a_rl,
            t.d_hat.map_or_else(String::new, |d| d.to_string())
        );
    }
    s
}

/// Reads a `curve.csv` of `ac3 train` (steps, mean episode reward; rows without a mean are
/// skipped).
fn read_curve(path: &Path) -> Result<Points, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
    let mut points = Vec::new();
    for line in text.lines().skip(1) {
        let mut cols = line.split(',');
        if let (Some(a), Some(b)) = (cols.next(), cols.next())
            && let (Ok(x), Ok(y)) = (a.trim().parse::<f64>(), b.trim().parse::<f64>())
        {
            points.push((x, y));
        }
    }
    Ok(points)
}

/// (x, y) points of one line.
type Points = Vec<(f64, f64)>;
/// A labelled line and its palette index (`None`: its position in the figure).
type Line = (String, Points, Option<usize>);

/// The palette index of a controller: its position in [`ControllerKind::ALL`], so that it has
/// the same color in every figure, including those that show only some controllers.
fn color_of(kind: ControllerKind) -> Option<usize> {
    ControllerKind::ALL.iter().position(|&k| k == kind)
}

/// Fig. 2 cuts bars taller than this many times the median bar of the chart, so that a few
/// outliers (the under-trained AC at 2–4 m/s) do not squash differences of 0.05 m/s.
const BAR_CUT_MEDIANS: f64 = 4.0;

fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    match values.len() {
        0 => 0.0,
        n if n % 2 == 1 => values[n / 2],
        n => 0.5 * (values[n / 2 - 1] + values[n / 2]),
    }
}
/// One bar of Fig. 2: a controller's metrics on one scenario.
struct BarValue {
    kind: ControllerKind,
    rms_mps: f64,
    jerk_mps3: f64,
    settled_rms_mps: f64,
    finished: bool,
}

/// Fig. 2 values of one scenario, one per controller.
type BarRow = (String, Vec<BarValue>);

/// Fig. 3 of one scenario: speed vs distance per controller + the reference, and the speed
/// error per controller.
struct SpeedFigure {
    scenario: String,
    speed: Vec<Line>,
    error: Vec<Line>,
}

/// |v − v_ref| beyond which Fig. 3's error panel clamps [m/s], so that the start does not
/// squash the differences of 0.1 m/s after it.
const ERROR_PANEL_CLAMP_MPS: f64 = 5.0;

/// The data of Figs. 2–5, handed to the figure writer.
struct FigureData {
    /// Fig. 3: T3_C and T3_V.
    speed: Vec<SpeedFigure>,
    /// Fig. 4: a_mpc, a_rl, u vs distance of AC³MPC on T3_C, and whether it finished.
    split: Option<(Vec<Line>, bool)>,
    /// Fig. 5a: training curves per learnt controller.
    curves: Vec<Line>,
    /// Fig. 2: per scenario, per controller.
    bars: Vec<BarRow>,
}

fn figure_data(rows: &[Row], checkpoints: &Path) -> FigureData {
    let series = |r: &Row, f: fn(&TraceRow) -> f64| -> Points {
        r.result
            .trace
            .iter()
            .map(|t| (t.distance_m, f(t)))
            .collect()
    };
    let mut speed = Vec::new();
    for name in ["T3_C", "T3_V"] {
        let mut lines = Vec::new();
        let mut error = Vec::new();
        let mut reference = None;
        for r in rows.iter().filter(|r| r.scenario == name) {
            reference.get_or_insert_with(|| {
                (
                    "reference".to_string(),
                    series(r, |t| t.ref_speed_mps),
                    Some(ControllerKind::ALL.len()),
                )
            });
            let label = if r.finished() {
                r.label()
            } else {
                format!("{} ({})", r.label(), r.ending().words())
            };
            lines.push((label.clone(), series(r, |t| t.speed_mps), color_of(r.kind)));
            error.push((
                label,
                series(r, |t| {
                    (t.speed_mps - t.ref_speed_mps)
                        .clamp(-ERROR_PANEL_CLAMP_MPS, ERROR_PANEL_CLAMP_MPS)
                }),
                color_of(r.kind),
            ));
        }
        // The reference goes last so each controller keeps the colour it has in Fig. 2.
        if let Some(reference) = reference {
            lines.push(reference);
            speed.push(SpeedFigure {
                scenario: name.to_string(),
                speed: lines,
                error,
            });
        }
    }
    let split = rows
        .iter()
        .find(|r| r.scenario == "T3_C" && r.kind == ControllerKind::Ac3Mpc)
        .map(|r| {
            (
                vec![
                    ("a_mpc".to_string(), series(r, |t| t.a_mpc), None),
                    ("a_rl".to_string(), series(r, |t| t.a_rl), None),
                    ("u".to_string(), series(r, |t| t.u), None),
                ],
                r.finished(),
            )
        });
    let curves = ControllerKind::LEARNT
        .iter()
        .filter_map(|k| {
            read_curve(&checkpoints.join(k.name()).join("curve.csv"))
                .ok()
                .map(|c| (k.label().to_string(), c, color_of(*k)))
        })
        .collect();
    let mut bars: Vec<BarRow> = Vec::new();
    for r in rows {
        let m = r.metrics();
        let v = BarValue {
            kind: r.kind,
            rms_mps: m.rms_mps(),
            jerk_mps3: m.jerk_mps3(),
            settled_rms_mps: m.settled_rms_mps(),
            finished: r.finished(),
        };
        match bars.iter_mut().find(|(n, _)| *n == r.scenario) {
            Some((_, vals)) => vals.push(v),
            None => bars.push((r.scenario.clone(), vec![v])),
        }
    }
    FigureData {
        speed,
        split,
        curves,
        bars,
    }
}

/// Writes Figs. 2–5 as PNG; returns how many were written.
fn write_figures(out: &Path, rows: &[Row], checkpoints: &Path) -> Result<usize, FigureError> {
    let data = figure_data(rows, checkpoints);
    render_figures(out, &data)
}

/// Draws the figures with [`crate::eval::figures`]; returns how many were written.
fn render_figures(out: &Path, data: &FigureData) -> Result<usize, FigureError> {
    use crate::eval::figures::{
        Bar, BarChart, BarGroup, LinePlot, PanelStyle, Series, grouped_bars_png, line_plot_png,
        stacked_line_plots_png,
    };

    fn series(lines: &[Line]) -> Vec<Series<'_>> {
        lines
            .iter()
            .map(|(label, points, color)| Series {
                label,
                points,
                color: *color,
            })
            .collect()
    }
    let mut written = 0;
    for fig in &data.speed {
        let speed_title = format!("Fig. 3: speed tracking on {}", fig.scenario);
        let error_title = format!(
            "speed error on {} (clamped to ±{ERROR_PANEL_CLAMP_MPS} m/s)",
            fig.scenario
        );
        let speed = series(&fig.speed);
        let error = series(&fig.error);
        let panels = [
            (
                LinePlot {
                    title: &speed_title,
                    x_label: "distance [m]",
                    y_label: "speed [m/s]",
                    series: &speed,
                },
                PanelStyle {
                    legend: true,
                    zero_line: false,
                },
            ),
            (
                LinePlot {
                    title: &error_title,
                    x_label: "distance [m]",
                    y_label: "v − v_ref [m/s]",
                    series: &error,
                },
                PanelStyle {
                    legend: false,
                    zero_line: true,
                },
            ),
        ];
        stacked_line_plots_png(&out.join(format!("fig3_{}.png", fig.scenario)), &panels)?;
        written += 1;
    }
    if let Some((lines, finished)) = &data.split {
        let series = series(lines);
        let title = if *finished {
            "Fig. 4: AC³MPC control split on T3_C".to_string()
        } else {
            format!("Fig. 4: AC³MPC control split on T3_C ({UNFINISHED_MARK} did not finish)")
        };
        let plot = LinePlot {
            title: &title,
            x_label: "distance [m]",
            y_label: "command [-]",
            series: &series,
        };
        line_plot_png(&out.join("fig4_split.png"), &plot)?;
        written += 1;
    }
    if !data.curves.is_empty() {
        let series = series(&data.curves);
        let plot = LinePlot {
            title: "Fig. 5a: training reward (r1, r2, r3: each on its own scale)",
            x_label: "training steps",
            y_label: "mean episode reward",
            series: &series,
        };
        line_plot_png(&out.join("fig5a_rewards.png"), &plot)?;
        written += 1;
    }
    if !data.bars.is_empty() {
        type Metric = fn(&BarValue) -> f64;
        let charts: [(&str, &str, &str, Metric); 3] = [
            (
                "fig2_rms.png",
                "Fig. 2: RMS speed error per scenario (whole course)",
                "δV_rms [m/s]",
                |b| b.rms_mps,
            ),
            (
                "fig2_settled_rms.png",
                "Fig. 2: settled RMS speed error per scenario (from |v − v_ref| ≤ 0.5 m/s on)",
                "settled δV_rms [m/s]",
                |b| b.settled_rms_mps,
            ),
            (
                "fig2_jerk.png",
                "Fig. 2: average jerk per scenario",
                "average jerk [m/s³]",
                |b| b.jerk_mps3,
            ),
        ];
        for (file, title, y_label, metric) in charts {
            let bars: Vec<Vec<Bar<'_>>> = data
                .bars
                .iter()
                .map(|(_, values)| {
                    values
                        .iter()
                        .map(|b| Bar {
                            label: b.kind.label(),
                            value: metric(b),
                            marked: !b.finished,
                        })
                        .collect()
                })
                .collect();
            let groups: Vec<BarGroup<'_>> = data
                .bars
                .iter()
                .zip(&bars)
                .map(|((scenario, _), bars)| BarGroup {
                    group: scenario,
                    bars,
                })
                .collect();
            let mut values: Vec<f64> = groups
                .iter()
                .flat_map(|g| g.bars.iter().map(|b| b.value))
                .collect();
            let chart = BarChart {
                title,
                y_label,
                groups: &groups,
                marked_note: UNFINISHED_NOTE,
                cut_above: Some(BAR_CUT_MEDIANS * median(&mut values)),
            };
            grouped_bars_png(&out.join(file), &chart)?;
            written += 1;
        }
    }
    Ok(written)
}
