//! `ac3 eval`'s report: the settled metrics next to the paper's in `--json`, `table.csv` and
//! Table I, and an episode that did not finish marked and never shown as best.

use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Runs `ac3 eval --scenarios <list> --out <dir> --json` and parses stdout.
fn eval_json(scenarios: &str, out: &Path) -> serde_json::Value {
    let o = Command::new(env!("CARGO_BIN_EXE_ac3"))
        .args(["eval", "--scenarios", scenarios, "--json", "--out"])
        .arg(out)
        .current_dir(root())
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .expect("ac3 runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_str(String::from_utf8(o.stdout).unwrap().trim()).unwrap()
}

#[test]
fn settled_fields_sit_next_to_the_papers_metrics() {
    let dir = tempfile::tempdir().unwrap();
    let v = eval_json("T1_C", dir.path());
    let rows = v["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 5);
    for row in rows {
        let rms = row["rms_mps"].as_f64().unwrap();
        let settled = row["settled_rms_mps"].as_f64().unwrap();
        let bias = row["settled_bias_mps"].as_f64().unwrap();
        // The start is left out, so the settled RMS is below the whole course's, and
        // |mean| <= RMS over the same steps.
        assert!(settled > 0.0 && settled < rms, "{row}");
        assert!(bias.abs() <= settled + 1e-12, "{row}");
        let i0 = row["start_steps"].as_u64().unwrap();
        assert!(i0 > 0 && i0 < row["steps"].as_u64().unwrap(), "{row}");
        assert_eq!(row["end"], "finished");
        assert_eq!(row["mpc_fallbacks"], 0);
    }
    // The shipped MPC lags on T1 (its model is rigid ground's).
    assert!(rows[0]["settled_bias_mps"].as_f64().unwrap() < -0.1);
    // Averages over the one deformable scenario equal its rows; ratios are AC³MPC / other.
    let ac3 = &rows[3];
    let avg = &v["averages"]["ac3mpc"];
    for key in [
        "rms_mps",
        "jerk_mps3",
        "settled_rms_mps",
        "settled_bias_mps",
    ] {
        assert_eq!(avg[key], ac3[key], "{key}");
    }
    assert_eq!(avg["unfinished"], 0);
    let ratio = v["ratios"]["mpc"]["settled_rms"].as_f64().unwrap();
    let expected =
        ac3["settled_rms_mps"].as_f64().unwrap() / rows[0]["settled_rms_mps"].as_f64().unwrap();
    assert!((ratio - expected).abs() < 1e-12);
    assert!(v["ratios"].get("ac3mpc").is_none());
    assert_eq!(v["under_trained_averaged_over"], serde_json::json!([]));

    let csv = std::fs::read_to_string(dir.path().join("table.csv")).unwrap();
    assert!(csv.starts_with(
        "scenario,controller,rms_mps,jerk_mps3,settled_rms_mps,settled_bias_mps,start_steps,steps,end,"
    ));
    let md = std::fs::read_to_string(dir.path().join("table.md")).unwrap();
    assert!(md.contains("| settled δV_rms [m/s] | settled bias [m/s] | i₀ [steps] |"));
    assert!(md.contains("| vs | δV_rms ratio | δV_rms improvement | settled δV_rms ratio |"));
    for f in ["fig2_settled_rms.png", "fig2_rms.png", "fig2_jerk.png"] {
        assert!(dir.path().join(f).is_file(), "{f}");
    }
}

/// On T1_V_u the under-trained AC runs out of time (measured: 4.05 m/s whole course, jerk
/// 0.011, the lowest of the four): it is marked and its jerk is not shown as best; the best
/// of the finished ones is.
#[test]
fn unfinished_episode_is_marked_and_never_best() {
    let dir = tempfile::tempdir().unwrap();
    let v = eval_json("T1_V_u", dir.path());
    let rows = v["rows"].as_array().unwrap();
    let ac = &rows[1];
    assert_eq!(ac["controller"], "ac");
    assert_eq!(ac["end"], "time_limit");
    let jerks: Vec<f64> = rows
        .iter()
        .map(|r| r["jerk_mps3"].as_f64().unwrap())
        .collect();
    let ac_jerk = jerks[1];
    assert!(jerks.iter().all(|&j| j >= ac_jerk), "{jerks:?}");
    assert_eq!(v["under_trained_averages"]["ac"]["unfinished"], 1);
    assert_eq!(v["under_trained_averages"]["mpc"]["unfinished"], 0);

    let md = std::fs::read_to_string(dir.path().join("table.md")).unwrap();
    let line = |label: &str| {
        md.lines()
            .find(|l| l.split('|').nth(2).map(str::trim) == Some(label))
            .unwrap_or_else(|| panic!("no row {label} in\n{md}"))
            .to_string()
    };
    let ac_line = line("AC †");
    assert!(ac_line.contains("time limit †"), "{ac_line}");
    assert!(
        !ac_line.contains("**"),
        "an unfinished row is never best: {ac_line}"
    );
    // The lowest jerk of the finished rows is bold instead.
    let finished_best = (0..4)
        .filter(|&i| i != 1)
        .min_by(|&a, &b| jerks[a].total_cmp(&jerks[b]))
        .unwrap();
    let label = ["MPC", "AC", "AC²MPC", "AC³MPC"][finished_best];
    assert!(
        line(label).contains(&format!("**{:.3}**", jerks[finished_best])),
        "{md}"
    );
    assert!(md.contains("† did not finish the course"), "{md}");
    assert!(md.contains("| AC † (1 of 1 did not finish) |"), "{md}");
}

/// Runs `ac3 [--config DIR] eval --scenarios <list> --json --out <dir> [extra]`: (exit code,
/// stdout, stderr).
fn eval_with(
    config: Option<&Path>,
    scenarios: &str,
    out: &Path,
    extra: &[&str],
) -> (i32, String, String) {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_ac3"));
    if let Some(c) = config {
        cmd.arg("--config").arg(c);
    }
    let o = cmd
        .args(["eval", "--scenarios", scenarios, "--json", "--out"])
        .arg(out)
        .args(extra)
        .current_dir(root())
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .expect("ac3 runs");
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8(o.stdout).unwrap(),
        String::from_utf8(o.stderr).unwrap(),
    )
}

fn comparison(out: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(out.join("backend_comparison.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

/// `--compare-backends` solves every active-set RTI QP again by clarabel to 1e-12: the plans
/// agree to the 1e-6 on every QP, and the trajectories are those of a run without it.
#[test]
fn compare_backends_finds_the_active_set_plans_within_the_bound_and_changes_nothing() {
    let (plain, compared) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let scenarios = "T1_V,T2_C";
    let (code, reference, err) = eval_with(None, scenarios, plain.path(), &[]);
    assert_eq!(code, 0, "{err}");
    assert!(!plain.path().join("backend_comparison.json").exists());
    let (code, out, err) = eval_with(None, scenarios, compared.path(), &["--compare-backends"]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(out, reference, "the comparison changed a trajectory");
    let c = comparison(compared.path());
    assert_eq!(c["backend"], "active_set");
    assert_eq!(c["reference_tolerance"], 1e-12);
    // Every MPC-based controller's RTI QPs (4 of 5 controllers, 2 scenarios, some hundred
    // steps each) were compared, none failed.
    let n = c["compared_qps"].as_u64().unwrap();
    assert!(n > 1000, "{c}");
    assert!(err.contains(&format!("active-set RTI QPs {n},")), "{err}");
    assert_eq!(c["reference_failures"], 0);
    assert_eq!(c["above_bound"], 0);
    let max = c["max_du"].as_f64().unwrap();
    assert!(max > 0.0 && max <= 1e-6, "{c}");
}

/// With the clarabel backend the comparison measures clarabel's own RTI error (its QPs stop at
/// `qp_tolerance` 1e-7): visible against the 1e-12 reference, reported and not judged.
#[test]
fn compare_backends_sees_clarabels_rti_tolerance() {
    let config = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(root().join("configs")).unwrap() {
        let entry = entry.unwrap();
        if entry.file_type().unwrap().is_file() {
            std::fs::copy(entry.path(), config.path().join(entry.file_name())).unwrap();
        }
    }
    let mpc = std::fs::read_to_string(root().join("configs/mpc.toml")).unwrap();
    let edited = mpc.replace("backend = \"active_set\"", "backend = \"clarabel\"");
    assert_ne!(edited, mpc, "configs/mpc.toml names its backend");
    std::fs::write(config.path().join("mpc.toml"), edited).unwrap();
    let out = tempfile::tempdir().unwrap();
    let (code, _, err) = eval_with(
        Some(config.path()),
        "T1_V",
        out.path(),
        &["--compare-backends"],
    );
    assert_eq!(code, 0, "{err}");
    let c = comparison(out.path());
    assert_eq!(c["backend"], "clarabel");
    assert!(c["compared_qps"].as_u64().unwrap() > 500, "{c}");
    assert!(c["max_du"].as_f64().unwrap() > 1e-9, "{c}");
}

/// Runs `ac3 <args>` with a stdout whose reader has already gone (the pipe's read end closed
/// before the first write, as `ac3 … | head -0` does): (exit code, stderr).
fn with_closed_stdout(args: &[&str]) -> (Option<i32>, String) {
    use std::io::Read;
    let mut child = Command::new(env!("CARGO_BIN_EXE_ac3"))
        .args(args)
        .current_dir(root())
        .env("RAYON_NUM_THREADS", "1")
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("ac3 runs");
    drop(child.stdout.take());
    let mut stderr = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut stderr)
        .unwrap();
    (child.wait().unwrap().code(), stderr)
}

/// A reader that goes away ends the report, not the command: `ac3 eval` still writes every
/// file it writes with a reader (the same bytes), and the quick commands exit 0 (each
/// panicked at its first `println!` before, exit 101).
#[test]
fn a_reader_that_goes_away_ends_the_report_not_the_command() {
    let dir = tempfile::tempdir().unwrap();
    let (with_reader, without) = (dir.path().join("read"), dir.path().join("gone"));
    eval_json("T1_C", &with_reader);
    let out = without.to_str().unwrap();
    let (code, stderr) = with_closed_stdout(&["eval", "--scenarios", "T1_C", "--out", out]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    for file in [
        "table.csv",
        "table.json",
        "table.md",
        "traces/T1_C_ac3mpc.csv",
    ] {
        let read = std::fs::read(with_reader.join(file)).unwrap();
        assert_eq!(read, std::fs::read(without.join(file)).unwrap(), "{file}");
    }
    assert!(without.join("fig2_settled_rms.png").is_file());
    for args in [
        &["terrain", "--soil", "heavy_clay_25"][..],
        &["sim", "--duration-s", "1"],
        &["sim", "--duration-s", "1", "--json"],
    ] {
        let (code, stderr) = with_closed_stdout(args);
        assert_eq!(code, Some(0), "ac3 {args:?}: {stderr}");
        assert!(!stderr.contains("panicked"), "ac3 {args:?}: {stderr}");
    }
}
