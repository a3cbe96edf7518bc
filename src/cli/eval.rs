//! `ac3 eval`: every controller on every chosen scenario, in-process and in lockstep, and the
//! paper's Table I, Figs. 2–5 from the results.
//!
//! Outputs in `--out DIR` (default `runs/eval`), each written atomically: `table.csv` (one row
//! per scenario × controller), `table.json` (the object `--json` prints), `table.md` (Table I),
//! `traces/<scenario>_<controller>.csv` (per step), and the figures `fig2_rms.png`,
//! `fig2_jerk.png`, `fig3_<scenario>.png`, `fig4_split.png`, `fig5a_rewards.png`.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::control::ControllerKind;
use crate::episode::Setup;
use crate::episode::closed_loop::{EpisodeResult, TraceRow, run_episode};
use crate::episode::env::spaces;
use crate::episode::setup::Episode;
use crate::eval::scenario::{CheckpointStage, Scenario};
use crate::plant::terrain::{Soil, Terrain, TerrainProfile};
use crate::reference::SpeedProfile;
use crate::rl::checkpoint::Checkpoint;
use crate::rl::inference::Policy;

use super::{CliError, Context, write_atomic};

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

    let t0 = std::time::Instant::now();
    let mut rows = Vec::new();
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
            let result = run_episode(&setup, kind, episode, policy)
                .map_err(|e| CliError::Failed(format!("{} {kind}: {e}", scenario.spec.name)))?;
            rows.push(Row {
                scenario: scenario.spec.name.clone(),
                stage: scenario.spec.checkpoint,
                deformable,
                kind,
                result,
            });
        }
    }
    let seconds = t0.elapsed().as_secs_f64();

    let table = Table::new(&rows);
    std::fs::create_dir_all(args.out.join("traces"))
        .map_err(|e| CliError::Failed(format!("{}: cannot create: {e}", args.out.display())))?;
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
        println!("{json}");
    } else {
        print!("{markdown}");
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
    match figures {
        Ok(n) => eprintln!("wrote {n} figures to {}", args.out.display()),
        Err(e) => return Err(CliError::Failed(format!("figures not written: {e}"))),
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
    let failed = |e: crate::episode::setup::SetupError| CliError::Failed(e.to_string());
    let mut episode = match terrain {
        None => setup.episode(scenario).map_err(failed)?,
        Some(t) => Episode::new(
            setup.plant(t.clone(), scenario.spec.seed).map_err(failed)?,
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
    let ckpt = Checkpoint::load(path).map_err(|e| {
        CliError::Usage(format!(
            "{e} (train it with `ac3 train --controller {kind} --out {}`)",
            path.parent()
                .map_or(".".into(), |p| p.display().to_string())
        ))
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
        .map_err(|e| CliError::Usage(e.to_string()))?;
    ckpt.policy()
        .map_err(|e| CliError::Failed(format!("{}: {e}", path.display())))
}

/// Averages and improvements of Table I.
struct Table {
    /// Scenarios averaged (deformable, final checkpoints), in order.
    averaged: Vec<String>,
    /// Per controller (ALL order): mean δV_rms, mean jerk over `averaged`.
    averages: Vec<Option<(f64, f64)>>,
    /// The same over the deformable under-trained scenarios.
    under_averaged: Vec<String>,
    under_averages: Vec<Option<(f64, f64)>>,
}

fn mean_over(rows: &[Row], kind: ControllerKind, names: &[String]) -> Option<(f64, f64)> {
    let picked: Vec<_> = rows
        .iter()
        .filter(|r| r.kind == kind && names.contains(&r.scenario))
        .collect();
    if picked.is_empty() {
        return None;
    }
    let n = picked.len() as f64;
    Some((
        picked
            .iter()
            .map(|r| r.result.metrics.rms_mps())
            .sum::<f64>()
            / n,
        picked
            .iter()
            .map(|r| r.result.metrics.jerk_mps3())
            .sum::<f64>()
            / n,
    ))
}

fn num(x: f64) -> String {
    serde_json::to_string(&x).unwrap_or_else(|_| "null".into())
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
        let averaged = names(CheckpointStage::Final);
        let under_averaged = names(CheckpointStage::UnderTrained);
        let avg = |names: &[String]| {
            ControllerKind::ALL
                .iter()
                .map(|&k| mean_over(rows, k, names))
                .collect()
        };
        Self {
            averages: avg(&averaged),
            under_averages: avg(&under_averaged),
            averaged,
            under_averaged,
        }
    }

    fn average(&self, kind: ControllerKind) -> Option<(f64, f64)> {
        let i = ControllerKind::ALL.iter().position(|&k| k == kind)?;
        self.averages[i]
    }

    fn csv(&self, rows: &[Row]) -> String {
        let mut s = String::from(
            "scenario,controller,rms_mps,jerk_mps3,steps,end,mpc_fallbacks,trajectory_hash\n",
        );
        for r in rows {
            let _ = writeln!(
                s,
                "{},{},{},{},{},{:?},{},{}",
                r.scenario,
                r.kind.name(),
                r.result.metrics.rms_mps(),
                r.result.metrics.jerk_mps3(),
                r.result.steps,
                r.result.end,
                r.result.mpc_fallbacks,
                r.result.hash.hex()
            );
        }
        s
    }

    /// The `--json` object: rows, averages over the deformable final scenarios, and which
    /// scenarios those are. Fixed key order.
    fn json(&self, rows: &[Row]) -> String {
        let mut s = String::from("{\"rows\": [");
        for (i, r) in rows.iter().enumerate() {
            if i > 0 {
                s.push_str(", ");
            }
            let _ = write!(
                s,
                "{{\"scenario\": \"{}\", \"controller\": \"{}\", \"rms_mps\": {}, \"jerk_mps3\": {}, \"trajectory_hash\": \"{}\"}}",
                r.scenario,
                r.kind.name(),
                num(r.result.metrics.rms_mps()),
                num(r.result.metrics.jerk_mps3()),
                r.result.hash.hex()
            );
        }
        s.push_str("], \"averages\": {");
        let mut first = true;
        for (k, a) in ControllerKind::ALL.iter().zip(&self.averages) {
            if let Some((rms, jerk)) = a {
                if !first {
                    s.push_str(", ");
                }
                first = false;
                let _ = write!(
                    s,
                    "\"{}\": {{\"rms_mps\": {}, \"jerk_mps3\": {}}}",
                    k.name(),
                    num(*rms),
                    num(*jerk)
                );
            }
        }
        let quoted: Vec<String> = self.averaged.iter().map(|n| format!("\"{n}\"")).collect();
        let _ = write!(s, "}}, \"averaged_over\": [{}]}}", quoted.join(", "));
        s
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
        s.push_str(
            "| Scenario | Controller | δV_rms [m/s] | Avg. jerk [m/s³] | end | MPC fallbacks |\n",
        );
        s.push_str("|---|---|---:|---:|---|---:|\n");
        let mut last = "";
        for r in rows {
            let name = if r.scenario != last {
                r.scenario.as_str()
            } else {
                ""
            };
            last = &r.scenario;
            let best_rms = rows
                .iter()
                .filter(|o| o.scenario == r.scenario)
                .all(|o| o.result.metrics.rms_mps() >= r.result.metrics.rms_mps());
            let best_jerk = rows
                .iter()
                .filter(|o| o.scenario == r.scenario)
                .all(|o| o.result.metrics.jerk_mps3() >= r.result.metrics.jerk_mps3());
            let bold = |b: bool, x: f64| {
                if b {
                    format!("**{x:.3}**")
                } else {
                    format!("{x:.3}")
                }
            };
            let _ = writeln!(
                s,
                "| {name} | {} | {} | {} | {:?} | {} |",
                r.kind.label(),
                bold(best_rms, r.result.metrics.rms_mps()),
                bold(best_jerk, r.result.metrics.jerk_mps3()),
                r.result.end,
                r.result.mpc_fallbacks
            );
        }
        for (title, names, averages) in [
            ("deformable scenarios", &self.averaged, &self.averages),
            (
                "deformable scenarios, under-trained (5,000-step) checkpoints",
                &self.under_averaged,
                &self.under_averages,
            ),
        ] {
            if names.is_empty() {
                continue;
            }
            let _ = writeln!(
                s,
                "\n**Average over the {title}** ({}):\n",
                names.join(", ")
            );
            s.push_str("| Controller | δV_rms [m/s] | Avg. jerk [m/s³] |\n|---|---:|---:|\n");
            for (k, a) in ControllerKind::ALL.iter().zip(averages) {
                if let Some((rms, jerk)) = a {
                    let _ = writeln!(s, "| {} | {rms:.4} | {jerk:.4} |", k.label());
                }
            }
        }
        if let Some((rms3, jerk3)) = self.average(ControllerKind::Ac3Mpc) {
            s.push_str("\n**AC³MPC relative to the others** (averages over the deformable scenarios; ratio = AC³MPC / other, improvement = 1 − ratio):\n\n");
            s.push_str("| vs | δV_rms ratio | δV_rms improvement | jerk ratio | jerk improvement |\n|---|---:|---:|---:|---:|\n");
            for k in [
                ControllerKind::Mpc,
                ControllerKind::Ac,
                ControllerKind::Ac2Mpc,
            ] {
                if let Some((rms, jerk)) = self.average(k) {
                    let _ = writeln!(
                        s,
                        "| {} | {:.3} | {:+.1} % | {:.3} | {:+.1} % |",
                        k.label(),
                        rms3 / rms,
                        100.0 * (1.0 - rms3 / rms),
                        jerk3 / jerk,
                        100.0 * (1.0 - jerk3 / jerk)
                    );
                }
            }
        }
        s
    }
}

fn trace_csv(trace: &[TraceRow]) -> String {
    let mut s = String::from("time_s,distance_m,speed_mps,ref_speed_mps,accel_mps2,u,a_mpc,a_rl\n");
    for t in trace {
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{},{}",
            t.time_s,
            t.distance_m,
            t.speed_mps,
            t.ref_speed_mps,
            t.accel_mps2,
            t.u,
            t.a_mpc,
            t.a_rl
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
/// A labelled line.
type Line = (String, Points);
/// Fig. 2 values of one scenario: per controller (label, δV_rms, jerk).
type BarRow = (String, Vec<(&'static str, f64, f64)>);

/// The data of Figs. 2–5, handed to the figure writer.
struct FigureData {
    /// Fig. 3: per scenario (T3_C, T3_V), speed vs distance per controller + the reference.
    speed: Vec<(String, Vec<Line>)>,
    /// Fig. 4: a_mpc, a_rl, u vs distance of AC³MPC on T3_C.
    split: Option<Vec<Line>>,
    /// Fig. 5a: training curves per learnt controller.
    curves: Vec<Line>,
    /// Fig. 2: per scenario, per controller (δV_rms, jerk).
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
        let mut reference = None;
        for r in rows.iter().filter(|r| r.scenario == name) {
            reference
                .get_or_insert_with(|| ("reference".to_string(), series(r, |t| t.ref_speed_mps)));
            lines.push((r.kind.label().to_string(), series(r, |t| t.speed_mps)));
        }
        // The reference goes last so each controller keeps the colour it has in Fig. 2.
        if let Some(reference) = reference {
            lines.push(reference);
            speed.push((name.to_string(), lines));
        }
    }
    let split = rows
        .iter()
        .find(|r| r.scenario == "T3_C" && r.kind == ControllerKind::Ac3Mpc)
        .map(|r| {
            vec![
                ("a_mpc".to_string(), series(r, |t| t.a_mpc)),
                ("a_rl".to_string(), series(r, |t| t.a_rl)),
                ("u".to_string(), series(r, |t| t.u)),
            ]
        });
    let curves = ControllerKind::LEARNT
        .iter()
        .filter_map(|k| {
            read_curve(&checkpoints.join(k.name()).join("curve.csv"))
                .ok()
                .map(|c| (k.label().to_string(), c))
        })
        .collect();
    let mut bars: Vec<BarRow> = Vec::new();
    for r in rows {
        let v = (
            r.kind.label(),
            r.result.metrics.rms_mps(),
            r.result.metrics.jerk_mps3(),
        );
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
fn write_figures(out: &Path, rows: &[Row], checkpoints: &Path) -> Result<usize, String> {
    let data = figure_data(rows, checkpoints);
    render_figures(out, &data)
}

/// Draws the figures with [`crate::eval::figures`]; returns how many were written.
fn render_figures(out: &Path, data: &FigureData) -> Result<usize, String> {
    use crate::eval::figures::{BarGroup, LinePlot, Series, grouped_bars_png, line_plot_png};

    fn series(lines: &[Line]) -> Vec<Series<'_>> {
        lines
            .iter()
            .map(|(label, points)| Series { label, points })
            .collect()
    }
    let mut written = 0;
    for (scenario, lines) in &data.speed {
        let title = format!("Fig. 3: speed tracking on {scenario}");
        let series = series(lines);
        let plot = LinePlot {
            title: &title,
            x_label: "distance [m]",
            y_label: "speed [m/s]",
            series: &series,
        };
        line_plot_png(&out.join(format!("fig3_{scenario}.png")), &plot)
            .map_err(|e| e.to_string())?;
        written += 1;
    }
    if let Some(lines) = &data.split {
        let series = series(lines);
        let plot = LinePlot {
            title: "Fig. 4: AC³MPC control split on T3_C",
            x_label: "distance [m]",
            y_label: "command [-]",
            series: &series,
        };
        line_plot_png(&out.join("fig4_split.png"), &plot).map_err(|e| e.to_string())?;
        written += 1;
    }
    if !data.curves.is_empty() {
        let series = series(&data.curves);
        let plot = LinePlot {
            title: "Fig. 5a: training reward",
            x_label: "training steps",
            y_label: "mean episode reward",
            series: &series,
        };
        line_plot_png(&out.join("fig5a_rewards.png"), &plot).map_err(|e| e.to_string())?;
        written += 1;
    }
    if !data.bars.is_empty() {
        let rms: Vec<Vec<(&str, f64)>> = data
            .bars
            .iter()
            .map(|(_, v)| v.iter().map(|(c, r, _)| (*c, *r)).collect())
            .collect();
        let jerk: Vec<Vec<(&str, f64)>> = data
            .bars
            .iter()
            .map(|(_, v)| v.iter().map(|(c, _, j)| (*c, *j)).collect())
            .collect();
        for (file, title, y_label, values) in [
            (
                "fig2_rms.png",
                "Fig. 2: RMS speed error per scenario",
                "δV_rms [m/s]",
                &rms,
            ),
            (
                "fig2_jerk.png",
                "Fig. 2: average jerk per scenario",
                "average jerk [m/s³]",
                &jerk,
            ),
        ] {
            let groups: Vec<BarGroup<'_>> = data
                .bars
                .iter()
                .zip(values.iter())
                .map(|((scenario, _), values)| BarGroup {
                    group: scenario,
                    values,
                })
                .collect();
            grouped_bars_png(&out.join(file), title, y_label, &groups)
                .map_err(|e| e.to_string())?;
            written += 1;
        }
    }
    Ok(written)
}
