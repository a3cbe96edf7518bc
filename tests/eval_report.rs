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
