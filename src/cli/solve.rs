//! `ac3 solve --problem FILE|- [--json] [--repeat K]`: solves one MPC optimal control problem.
//!
//! The problem file is JSON:
//!
//! ```json
//! { "x0": [0, 0, 0, 0, 3.0, 0.1], "lambda": 0.02, "v_ref": 5.0, "mode": "rti",
//!   "config": { "horizon": 30, "bounds": { "lat_accel": [-3, 3] } } }
//! ```
//!
//! `v_ref` is one number or N + 1 numbers (m/s); `mode` is `rti` (one Gauss–Newton QP from
//! the nominal rollout, the controller's per-step work) or `sqp` (to convergence); `config`
//! overrides keys of `configs/mpc.toml` (merged over the file, then validated); optional `ocp`
//! is `cooperative` (default) or `vanilla`. The output echoes every parameter that defines the
//! OCP, so another tool can rebuild it, and the solution.

use std::path::{Path, PathBuf};

use hdrhistogram::Histogram;
use serde::Deserialize;
use serde_json::{Map, Value, json};

use super::{CliError, Context};
use crate::config::{self, Check, ConfigError, Format, Validate};
use crate::mpc::{Mpc, MpcSettings, OcpKind, References, Solution, SolveMode};
use crate::vehicle::NX;

/// Arguments of `ac3 solve`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Problem file (JSON), or `-` to read it from stdin.
    #[arg(long, value_name = "FILE|-")]
    pub problem: String,
    /// Print the problem and solution as JSON (default: a short summary).
    #[arg(long)]
    pub json: bool,
    /// Solve the identical problem K times from the same initial guess and report solve-time
    /// percentiles (`rti`: the feedback phase; `sqp`: the whole solve).
    #[arg(long, value_name = "K", value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    pub repeat: Option<u32>,
}

/// The speed reference: one value for every stage, or one per stage 0..=N.
#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
enum SpeedReference {
    Constant(f64),
    Profile(Vec<f64>),
}

#[derive(Debug, Clone, Copy, Deserialize, Default, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
enum OcpName {
    #[default]
    Cooperative,
    Vanilla,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ProblemFile {
    x0: [f64; NX],
    lambda: f64,
    v_ref: SpeedReference,
    mode: SolveMode,
    #[serde(default)]
    ocp: OcpName,
    #[serde(default)]
    config: Option<Map<String, Value>>,
}

/// Upper bound of a speed reference (m/s), far above any off-road vehicle.
const V_REF_MAX_MPS: f64 = 100.0;

impl ProblemFile {
    fn validate(&self, check: &Check<'_>, horizon: usize) -> Result<Vec<f64>, ConfigError> {
        // The wire limits of the same quantities (docs/messages.md): finite values beyond
        // them (λ = 1e308) would overflow inside the solve instead of being refused here.
        use crate::ipc::messages::limits;
        let x0_max = [
            limits::POSITION_MAX_M,
            limits::POSITION_MAX_M,
            limits::YAW_MAX_RAD,
            limits::STEER_MAX_RAD,
            limits::SPEED_MAX_MPS,
            limits::UNIT_COMMAND_MAX,
        ];
        for (i, (v, max)) in self.x0.iter().zip(x0_max).enumerate() {
            check.range(&format!("x0[{i}]"), *v, -max, max)?;
        }
        check.range(
            "lambda",
            self.lambda,
            -limits::UNIT_COMMAND_RATE_MAX_PER_S,
            limits::UNIT_COMMAND_RATE_MAX_PER_S,
        )?;
        let profile = match &self.v_ref {
            SpeedReference::Constant(v) => {
                check.range("v_ref", *v, 0.0, V_REF_MAX_MPS)?;
                vec![*v; horizon + 1]
            }
            SpeedReference::Profile(values) => {
                if values.len() != horizon + 1 {
                    return Err(check.invalid(
                        "v_ref",
                        format!(
                            "has {} values; the horizon N = {horizon} needs one number or N + 1 = {}",
                            values.len(),
                            horizon + 1
                        ),
                    ));
                }
                for (i, v) in values.iter().enumerate() {
                    check.range(&format!("v_ref[{i}]"), *v, 0.0, V_REF_MAX_MPS)?;
                }
                values.clone()
            }
        };
        Ok(profile)
    }
}

/// Merges `overrides` into `base`: objects key by key, anything else replaced.
fn merge(base: &mut Value, overrides: &Map<String, Value>) {
    if let Value::Object(target) = base {
        for (key, value) in overrides {
            match (target.get_mut(key), value) {
                (Some(existing @ Value::Object(_)), Value::Object(inner)) => merge(existing, inner),
                _ => {
                    target.insert(key.clone(), value.clone());
                }
            }
        }
    }
}

/// The settings of `mpc.toml` with the problem's `config` overrides applied and validated;
/// errors name the problem file and `config.<key>`.
fn merged_settings(
    base: &MpcSettings,
    overrides: Option<&Map<String, Value>>,
    file: &Path,
) -> Result<MpcSettings, ConfigError> {
    let Some(overrides) = overrides else {
        return Ok(base.clone());
    };
    let mut value = serde_json::to_value(base).expect("MpcSettings serialises");
    merge(&mut value, overrides);
    let settings: MpcSettings = serde_path_to_error::deserialize(value).map_err(|e| {
        let path = e.path().to_string();
        ConfigError::Schema {
            file: file.to_path_buf(),
            field: if path.is_empty() || path == "." {
                "config".into()
            } else {
                config::escape_controls(format!("config.{path}"))
            },
            // Keys quoted from the problem may hold control characters: keep one line.
            message: config::escape_controls(e.inner().to_string()),
        }
    })?;
    settings.validate(&Check::new(file).nested("config"))?;
    Ok(settings)
}

fn read_problem(source: &str) -> Result<(String, PathBuf), CliError> {
    if source == "-" {
        let name = PathBuf::from("<stdin>");
        let text = config::read_text_bounded(std::io::stdin(), config::MAX_INPUT_BYTES, &name)?;
        Ok((text, name))
    } else {
        let path = PathBuf::from(source);
        let text = config::read_bounded(&path, config::MAX_INPUT_BYTES)?;
        Ok((text, path))
    }
}

fn rows<const K: usize>(rows: &[[f64; K]]) -> Value {
    Value::Array(rows.iter().map(|r| json!(r.to_vec())).collect())
}

/// Runs `ac3 solve`.
pub fn run(args: &Args, ctx: &Context) -> Result<(), CliError> {
    let (text, file) = read_problem(&args.problem)?;
    let problem: ProblemFile = config::deserialize(&text, &file, Format::Json)?;
    let base = MpcSettings::load(&ctx.config_file("mpc.toml"))?;
    let mut settings = merged_settings(&base, problem.config.as_ref(), &file)?;
    settings.solver.mode = problem.mode;
    let v_ref = problem.validate(&Check::new(&file), settings.horizon)?;
    let kind = match problem.ocp {
        OcpName::Cooperative => OcpKind::Cooperative,
        OcpName::Vanilla => OcpKind::Vanilla,
    };
    let mut mpc = Mpc::new(&settings, kind)?;
    let refs = References {
        v_ref_mps: v_ref,
        path: Default::default(),
    };
    let (a_rl0, lambda) = mpc
        .ocp()
        .effective_compensation(problem.x0[5], problem.lambda);
    let mut x0 = problem.x0;
    x0[5] = a_rl0;

    let repeat = args.repeat.unwrap_or(1);
    let mut histogram = Histogram::<u64>::new_with_bounds(1, 100_000_000_000, 3)
        .expect("1 ns to 100 s at 3 significant digits are valid histogram bounds");
    let mut first: Option<Solution> = None;
    for _ in 0..repeat {
        mpc.reset_guess(&x0, lambda);
        let solution = match settings.solver.mode {
            SolveMode::Rti => {
                mpc.prepare(&refs)?;
                mpc.feedback(&x0, lambda)
            }
            SolveMode::Sqp => mpc.solve_sqp(&refs, &x0, lambda),
        };
        histogram.saturating_record((solution.solve_time_s * 1e9).round().max(1.0) as u64);
        if first.is_none() {
            first = Some(solution.clone());
        }
    }
    let solution = first.expect("at least one solve");

    let mut out = json!({
        "problem": problem_json(&mpc, &settings, kind, &x0, lambda),
        "solution": solution_json(&solution),
    });
    if args.repeat.is_some() {
        // The shape of every latency report (docs/json.md); count = the repeats.
        let stages = super::latency_json::StageFigures::from_iter(
            super::latency_json::LatencyFigures::from_histogram(&histogram)
                .map(|f| ("solve".to_string(), f)),
        );
        out["stages"] = serde_json::to_value(stages).expect("latency figures serialise");
    }
    let text = if args.json {
        let mut text = serde_json::to_string_pretty(&out).expect("JSON output serialises");
        text.push('\n');
        text
    } else {
        solution_text(&solution, args.repeat.map(|_| (repeat, &histogram)))
    };
    super::write_stdout(&text)?;
    if solution.status.is_fallback() {
        return Err(CliError::SolveFailed {
            status: solution.status.as_str(),
        });
    }
    Ok(())
}

/// The problem as solved, in the `--json` output: the OCP, the settings that shaped it, x₀,
/// λ and the references.
fn problem_json(
    mpc: &Mpc,
    settings: &MpcSettings,
    kind: OcpKind,
    x0: &[f64; NX],
    lambda: f64,
) -> Value {
    json!({
        "ocp": match kind { OcpKind::Cooperative => "cooperative", OcpKind::Vanilla => "vanilla" },
        "mode": match settings.solver.mode { SolveMode::Rti => "rti", SolveMode::Sqp => "sqp" },
        "horizon": settings.horizon,
        "ts_s": settings.ts_s,
        "substeps": settings.substeps,
        "wheelbase_m": settings.wheelbase_m,
        "rear_axle_to_cg_m": settings.rear_axle_to_cg_m,
        "accel_gain": settings.accel_gain,
        "q": settings.q.to_vec(),
        "r": settings.r.to_vec(),
        "p": settings.p.to_vec(),
        "slack_penalty": settings.slack_penalty,
        "bounds": {
            "a_mpc": settings.bounds.a_mpc.to_vec(),
            "omega": settings.bounds.omega.to_vec(),
            "delta": settings.bounds.delta.to_vec(),
            "lat_accel": settings.bounds.lat_accel.to_vec(),
            "v_min": settings.bounds.v_min,
        },
        "solver": serde_json::to_value(&settings.solver).expect("solver settings serialise"),
        "x0": x0.to_vec(),
        "lambda": lambda,
        "x_ref": rows(mpc.x_ref()),
        "u_ref": rows(mpc.u_ref()),
    })
}

/// The solution in the `--json` output.
fn solution_json(solution: &Solution) -> Value {
    json!({
        "status": solution.status.as_str(),
        "cost": solution.cost,
        "u0": solution.u0.to_vec(),
        "x": rows(solution.x()),
        "u": rows(solution.u()),
        "iterations": solution.iterations,
        "qp_iterations": solution.qp_iterations,
        "max_slack": solution.max_slack,
        "solve_time_s": solution.solve_time_s,
    })
}

/// The text output: status, u₀, the predicted speeds and, over `repeats` solves, the solve
/// time percentiles.
fn solution_text(solution: &Solution, repeats: Option<(u32, &Histogram<u64>)>) -> String {
    use std::fmt::Write as _;
    let mut text = String::new();
    let _ = writeln!(
        text,
        "status {}  cost {:.6}  u0 = [a_mpc {:.6}, omega {:.6} rad/s]  iterations {} (QP iterations {})  solve {:.1} us",
        solution.status.as_str(),
        solution.cost,
        solution.u0[0],
        solution.u0[1],
        solution.iterations,
        solution.qp_iterations,
        solution.solve_time_s * 1e6
    );
    let speeds: Vec<String> = solution
        .predicted_speed_mps()
        .iter()
        .map(|v| format!("{v:.3}"))
        .collect();
    let _ = writeln!(text, "predicted speed (m/s): {}", speeds.join(" "));
    if let Some((repeat, histogram)) = repeats {
        let percentile = |q: f64| histogram.value_at_quantile(q) as f64 / 1000.0;
        let _ = writeln!(
            text,
            "solve_us over {repeat} solves: p50 {:.1}  p99 {:.1}  p999 {:.1}  max {:.1}",
            percentile(0.5),
            percentile(0.99),
            percentile(0.999),
            histogram.max() as f64 / 1000.0
        );
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overrides_merge_into_nested_tables() {
        let base = MpcSettings::default();
        let overrides: Map<String, Value> =
            serde_json::from_str(r#"{"horizon": 30, "bounds": {"v_min": 1.0}}"#).unwrap();
        let s = merged_settings(&base, Some(&overrides), Path::new("p.json")).unwrap();
        assert_eq!(s.horizon, 30);
        assert_eq!(s.bounds.v_min, 1.0);
        assert_eq!(s.bounds.a_mpc, base.bounds.a_mpc);
    }

    #[test]
    fn bad_overrides_name_the_config_field() {
        let base = MpcSettings::default();
        let o: Map<String, Value> = serde_json::from_str(r#"{"horizon": 0}"#).unwrap();
        let e = merged_settings(&base, Some(&o), Path::new("p.json")).unwrap_err();
        assert_eq!(
            e.to_string(),
            "p.json: config.horizon = 0 is out of range: must be in [1, 200]"
        );
        let o: Map<String, Value> = serde_json::from_str(r#"{"bounds": {"vmin": 1}}"#).unwrap();
        let e = merged_settings(&base, Some(&o), Path::new("p.json")).unwrap_err();
        assert!(e.to_string().starts_with("p.json: config.bounds"), "{e}");
    }
}
