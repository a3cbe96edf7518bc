//! Integration tests of the five controllers: the closed loop, the training env, the shipped
//! checkpoints and `ac3 eval`.

use std::path::{Path, PathBuf};
use std::process::Command;

use ac3mpc::cli::eval::{checkpoint_path, load_policy};
use ac3mpc::control::{ControllerKind, Observer};
use ac3mpc::episode::Setup;
use ac3mpc::episode::closed_loop::run_episode;
use ac3mpc::episode::env::{ControllerEnv, spaces};
use ac3mpc::eval::scenario::{CheckpointStage, Scenario};
use ac3mpc::rl::checkpoint::Checkpoint;
use ac3mpc::rl::env::Env;
use ac3mpc::rl::inference::Policy;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn setup() -> Setup {
    Setup::load(&root().join("configs")).expect("shipped configs load")
}

fn shipped_policy(setup: &Setup, kind: ControllerKind, stage: CheckpointStage) -> Policy {
    let path = checkpoint_path(&root().join("checkpoints"), kind, stage);
    load_policy(setup, kind, &path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn shortened(setup: &Setup, name: &str, course_length_m: f64) -> Scenario {
    let mut s = setup.scenarios.get(name).unwrap().clone();
    s.spec.course_length_m = course_length_m;
    s
}

#[test]
fn shipped_checkpoints_load_and_match_the_observation_layout() {
    let setup = setup();
    for kind in ControllerKind::LEARNT {
        for stage in [CheckpointStage::Final, CheckpointStage::UnderTrained] {
            let policy = shipped_policy(&setup, kind, stage);
            let names = Observer::new(kind, &setup.controllers, setup.mpc.accel_gain).names();
            assert_eq!(policy.net.obs_dim(), names.len(), "{kind} {stage:?}");
            let ckpt = Checkpoint::load(&checkpoint_path(&root().join("checkpoints"), kind, stage))
                .unwrap();
            assert_eq!(ckpt.observation.names, names, "{kind} {stage:?}");
            assert_eq!(ckpt.env, kind.name());
            if stage == CheckpointStage::UnderTrained {
                assert_eq!(ckpt.steps_trained, 5_000);
            }
        }
    }
}

#[test]
fn closed_loop_is_bit_identical_for_the_same_inputs() {
    let setup = setup();
    let scenario = shortened(&setup, "T2_V", 40.0);
    for kind in ControllerKind::ALL {
        let policy = || {
            kind.uses_agent()
                .then(|| shipped_policy(&setup, kind, CheckpointStage::Final))
        };
        let a = run_episode(&setup, kind, &scenario, policy()).unwrap();
        let b = run_episode(&setup, kind, &scenario, policy()).unwrap();
        assert_eq!(a.hash, b.hash, "{kind}");
        assert_eq!(a.trace, b.trace, "{kind}");
        assert_eq!(a.steps as usize, a.trace.len());
        assert!(a.steps > 10, "{kind}: {} steps", a.steps);
    }
    // Another policy changes the trajectory, and so the hash.
    let kind = ControllerKind::Ac3Mpc;
    let final_policy = shipped_policy(&setup, kind, CheckpointStage::Final);
    let under = shipped_policy(&setup, kind, CheckpointStage::UnderTrained);
    let a = run_episode(&setup, kind, &scenario, Some(final_policy)).unwrap();
    let b = run_episode(&setup, kind, &scenario, Some(under)).unwrap();
    assert_ne!(a.hash, b.hash);
}

#[test]
fn learnt_controllers_need_a_policy() {
    let setup = setup();
    let scenario = shortened(&setup, "T1_C", 10.0);
    let e = run_episode(&setup, ControllerKind::Ac, &scenario, None).unwrap_err();
    assert_eq!(e.to_string(), "controller ac needs a policy");
}

/// Regression for the period-2 limit cycle the finite-difference λ closed through the MPC
/// (before: on T3_C after 60 m, |Δa_rl| up to 0.056 and |Δu| up to 0.158 every step), and for the
/// negative a_rl the shipped policy used to apply while the MPC was at full throttle (−0.057 …
/// −0.094 over the whole start with W32 = 1). The policy that observes the acceleration answers
/// its jump at the launch (0 → 2–3 m/s² in the first step) with one step of a_rl ≈ −0.06, then
/// held ≈ −0.017 (mean over the start −0.012). After the fine-tuning phase (W38, the
/// acceleration change) the launch step is −0.122 and the last steps before the arrival
/// −0.04 … −0.056, easing into the reference (mean over the start −0.0295; T3_C's jerk 0.262 →
/// 0.190 m/s³). One step may dip and the arrival may ease, but the start as a whole may not brake:
/// the mean stays above −0.03 and the vehicle reaches the reference at most one control step
/// after the MPC alone (measured: step 29 against 28).
#[test]
fn shipped_ac3mpc_is_smooth_on_t3_c_and_does_not_brake_the_start() {
    let setup = setup();
    let scenario = setup.scenarios.get("T3_C").unwrap();
    let policy = shipped_policy(&setup, ControllerKind::Ac3Mpc, CheckpointStage::Final);
    let r = run_episode(&setup, ControllerKind::Ac3Mpc, scenario, Some(policy)).unwrap();
    assert_eq!(r.end, ac3mpc::episode::EpisodeEnd::Finished);
    let steady: Vec<_> = r.trace.iter().filter(|t| t.distance_m > 60.0).collect();
    assert!(steady.len() > 100, "{} steady steps", steady.len());
    let max_step = |f: fn(&&ac3mpc::episode::closed_loop::TraceRow) -> f64| {
        steady
            .windows(2)
            .map(|w| (f(&w[1]) - f(&w[0])).abs())
            .fold(0.0, f64::max)
    };
    let (d_rl, d_u) = (max_step(|t| t.a_rl), max_step(|t| t.u));
    assert!(d_rl < 0.01 && d_u < 0.02, "|Δa_rl| {d_rl}, |Δu| {d_u}");
    let start: Vec<f64> = r
        .trace
        .iter()
        .filter(|t| t.a_mpc > 0.99 && t.distance_m < 40.0)
        .map(|t| t.a_rl)
        .collect();
    assert!(start.len() > 10, "{} full-throttle steps", start.len());
    let mean = start.iter().sum::<f64>() / start.len() as f64;
    let min = start.iter().copied().fold(0.0, f64::min);
    assert!(
        mean > -0.03 && min > -0.15,
        "a_rl during the full-throttle start: mean {mean}, min {min}"
    );
    let mpc = run_episode(&setup, ControllerKind::Mpc, scenario, None).unwrap();
    let arrival = |t: &[ac3mpc::episode::closed_loop::TraceRow]| {
        t.iter()
            .position(|r| (r.speed_mps - r.ref_speed_mps).abs() <= 0.5)
            .expect("reaches the reference")
    };
    assert!(
        arrival(&r.trace) <= arrival(&mpc.trace) + 1,
        "AC3MPC reaches the reference at step {}, the MPC at {}",
        arrival(&r.trace),
        arrival(&mpc.trace)
    );
}

/// The compensation does no harm where the MPC's model is nearly right (issue 15's target: T0_C
/// settled δV_rms ≤ 1.1 × the MPC's). Measured with `ac3 eval` (shipped checkpoints): AC³MPC
/// 0.0393 m/s (bias −0.008) against the MPC's 0.0611, 0.64 × (0.0357 before the fine-tuning
/// phase); the AC³MPC trained on T1 only
/// lagged (0.0847, 1.39 ×, a_rl −0.027 where the cooperative MPC needs ≈ u/2 = +0.043), which
/// fails here. Asserted: ≤ 1.1 × and a steady a_rl of the sign that ground needs.
#[test]
fn shipped_ac3mpc_does_no_harm_on_rigid_ground() {
    let setup = setup();
    let scenario = setup.scenarios.get("T0_C").unwrap();
    let mpc = run_episode(&setup, ControllerKind::Mpc, scenario, None).unwrap();
    let policy = shipped_policy(&setup, ControllerKind::Ac3Mpc, CheckpointStage::Final);
    let ac3 = run_episode(&setup, ControllerKind::Ac3Mpc, scenario, Some(policy)).unwrap();
    assert_eq!(ac3.end, ac3mpc::episode::EpisodeEnd::Finished);
    let (m, a) = (mpc.metrics.settled_rms_mps(), ac3.metrics.settled_rms_mps());
    assert!(a <= 1.1 * m, "T0_C settled δV_rms AC³MPC {a} vs MPC {m}");
    let last = ac3.trace.last().unwrap();
    assert!(
        last.a_rl > 0.0 && last.a_rl < last.u,
        "steady a_rl {} for u {}",
        last.a_rl,
        last.u
    );
}

#[test]
fn mpc_tracks_a_constant_reference_on_rigid_ground() {
    let setup = setup();
    let scenario = setup.scenarios.get("T0_C").unwrap();
    let r = run_episode(&setup, ControllerKind::Mpc, scenario, None).unwrap();
    assert_eq!(r.end, ac3mpc::episode::EpisodeEnd::Finished);
    assert_eq!(r.mpc_fallbacks, 0);
    // Most of δV_rms is the start from rest at full throttle; after it the error is small.
    assert!(r.metrics.rms_mps() < 1.2, "rms {}", r.metrics.rms_mps());
    let steady = r
        .trace
        .iter()
        .filter(|t| t.distance_m > 60.0)
        .map(|t| (t.speed_mps - t.ref_speed_mps).abs())
        .fold(0.0, f64::max);
    assert!(steady < 0.1, "steady-state error {steady} m/s");
}

/// The offset-free MPC removes the plain MPC's steady lag on a deformable soil it was not tuned
/// on (the observer is tuned on T1). Measured with `ac3 eval` (shipped configs): T3_C settled
/// δV_rms 0.0449 m/s (bias −0.0015) against the MPC's 0.1875 (bias −0.1851), a ratio of 0.24.
/// Asserted: below 0.5 × the MPC's and a bias within ±0.03 m/s. Without the observer (d̂ = 0)
/// the augmented OCP is the vanilla one and the lag stays: this fails.
#[test]
fn mpc_dob_removes_the_mpcs_steady_lag_on_t3_c() {
    let setup = setup();
    let scenario = setup.scenarios.get("T3_C").unwrap();
    let mpc = run_episode(&setup, ControllerKind::Mpc, scenario, None).unwrap();
    let dob = run_episode(&setup, ControllerKind::MpcDob, scenario, None).unwrap();
    assert_eq!(dob.end, ac3mpc::episode::EpisodeEnd::Finished);
    assert_eq!(dob.mpc_fallbacks, 0);
    let (m, d) = (&mpc.metrics, &dob.metrics);
    assert!(
        d.settled_rms_mps() < 0.5 * m.settled_rms_mps(),
        "settled δV_rms MPC+DOB {} vs MPC {}",
        d.settled_rms_mps(),
        m.settled_rms_mps()
    );
    assert!(
        d.settled_bias_mps().abs() < 0.03,
        "bias {}",
        d.settled_bias_mps()
    );
    assert!(
        m.settled_bias_mps() < -0.1,
        "the MPC lags: {}",
        m.settled_bias_mps()
    );
    // The plant got a_mpc only; the trace carries d̂, which estimates the soil's extra
    // command (positive: the plant needs more than the model).
    assert!(
        dob.trace
            .iter()
            .all(|t| t.a_rl == 0.0 && t.u == t.a_mpc.clamp(-1.0, 1.0))
    );
    let last = dob.trace.last().unwrap().d_hat.unwrap();
    assert!((0.05..0.5).contains(&last), "d̂ at the end {last}");
    assert!(mpc.trace.iter().all(|t| t.d_hat.is_none()));
}

#[test]
fn env_spaces_match_the_observation_layout() {
    let setup = setup();
    for kind in ControllerKind::LEARNT {
        let env = ControllerEnv::new(&setup, kind).unwrap();
        let names = Observer::new(kind, &setup.controllers, setup.mpc.accel_gain).names();
        assert_eq!(env.observation_space().names, names);
        let (obs, act) = spaces(kind, &setup.controllers);
        assert_eq!(env.observation_space(), &obs);
        assert_eq!(env.action_space(), &act);
        let bound = match kind {
            ControllerKind::Ac => setup.controllers.ac.action_bound,
            ControllerKind::Ac2Mpc => setup.controllers.ac2mpc.action_bound,
            _ => setup.controllers.ac3mpc.action_bound,
        } as f32;
        assert_eq!((act.low[0], act.high[0]), (-bound, bound));
    }
    assert!(ControllerEnv::new(&setup, ControllerKind::Mpc).is_err());
}

fn rollout(env: &mut ControllerEnv, seed: u64, steps: usize) -> (Vec<f32>, Vec<f32>) {
    let dim = env.observation_space().dim();
    let mut obs = vec![0.0; dim];
    env.reset(seed, &mut obs);
    let (mut all_obs, mut rewards) = (obs.clone(), Vec::new());
    for i in 0..steps {
        let action = [((i as f32) * 0.37).sin() * 0.3];
        let t = env.step(&action, &mut obs);
        all_obs.extend_from_slice(&obs);
        rewards.push(t.reward);
        assert!(!t.done());
    }
    (all_obs, rewards)
}

#[test]
fn env_reset_and_step_are_deterministic() {
    let setup = setup();
    for kind in ControllerKind::LEARNT {
        let mut a = ControllerEnv::new(&setup, kind).unwrap();
        let mut b = ControllerEnv::new(&setup, kind).unwrap();
        let ra = rollout(&mut a, 7, 50);
        let rb = rollout(&mut b, 7, 50);
        assert_eq!(ra, rb, "{kind}");
        // Resetting the same env again replays the episode.
        assert_eq!(rollout(&mut a, 7, 50), ra, "{kind}");
        // Another seed draws another reference profile.
        assert_ne!(rollout(&mut a, 8, 50).0, ra.0, "{kind}");
        assert!(ra.1.iter().all(|r| r.is_finite()));
    }
}

#[test]
fn env_truncates_at_the_time_limit() {
    let mut setup = setup();
    setup.controllers.training.max_duration_s = 2.0;
    let mut env = ControllerEnv::new(&setup, ControllerKind::Ac3Mpc).unwrap();
    let mut obs = vec![0.0; env.observation_space().dim()];
    env.reset(3, &mut obs);
    let mut steps = 0;
    loop {
        let t = env.step(&[0.0], &mut obs);
        steps += 1;
        assert!(!t.terminated);
        if t.truncated {
            break;
        }
        assert!(steps < 100, "no truncation");
    }
    assert_eq!(steps, 20);
    assert!(env.episode().state().distance_m < setup.controllers.training.course_length_m);
}

fn ac3(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_ac3"))
        .args(args)
        .current_dir(root())
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .expect("ac3 runs")
}

#[test]
fn eval_json_on_a_scenario_subset() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    let run = || {
        let o = ac3(&["eval", "--scenarios", "T0_C,T1_C", "--out", out, "--json"]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let text = String::from_utf8(o.stdout).unwrap();
        serde_json::from_str::<serde_json::Value>(text.trim()).unwrap()
    };
    let v = run();
    let rows = v["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 10);
    for (row, (scenario, controller)) in rows.iter().zip(
        ["T0_C", "T1_C"]
            .iter()
            .flat_map(|s| ["mpc", "ac", "ac2mpc", "ac3mpc", "mpc_dob"].map(|c| (*s, c))),
    ) {
        assert_eq!(row["scenario"], scenario);
        assert_eq!(row["controller"], controller);
        assert!(row["rms_mps"].as_f64().unwrap() > 0.0);
        assert!(row["jerk_mps3"].as_f64().unwrap() >= 0.0);
        assert_eq!(row["trajectory_hash"].as_str().unwrap().len(), 16);
    }
    // Averages are over the deformable scenarios only: T1_C.
    let t1_ac3 = rows[8]["rms_mps"].as_f64().unwrap();
    assert_eq!(v["averages"]["ac3mpc"]["rms_mps"].as_f64().unwrap(), t1_ac3);
    // MPC+DOB has no checkpoint and is averaged and compared like the others.
    let t1_dob = rows[9]["settled_rms_mps"].as_f64().unwrap();
    assert_eq!(
        v["averages"]["mpc_dob"]["settled_rms_mps"]
            .as_f64()
            .unwrap(),
        t1_dob
    );
    assert!(v["ratios"]["mpc_dob"]["settled_rms"].as_f64().unwrap() > 0.0);
    assert_eq!(v["averaged_over"], serde_json::json!(["T1_C"]));
    for f in [
        "table.csv",
        "table.json",
        "table.md",
        "traces/T1_C_ac3mpc.csv",
        "traces/T1_C_mpc_dob.csv",
    ] {
        assert!(Path::new(out).join(f).is_file(), "{f}");
    }
    // Bit-identical across processes.
    assert_eq!(run()["rows"], v["rows"]);
}

#[test]
fn eval_rejects_unknown_names_with_exit_2() {
    let o = ac3(&["eval", "--scenarios", "T1_C,T9_X", "--out", "/nonexistent"]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("unknown scenario `T9_X`"), "{err}");
    assert!(err.contains("known: T0_C, T1_C, T1_V"), "{err}");
    let o = ac3(&["eval", "--scenarios", "T1_C", "--terrain", "moon_dust"]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("unknown terrain `moon_dust`") && err.contains("lete_sand"),
        "{err}"
    );
}

#[test]
fn eval_on_a_custom_soil_and_profile() {
    let dir = tempfile::tempdir().unwrap();
    let soil = dir.path().join("my_soil.toml");
    std::fs::write(
        &soil,
        "n = 1.1\nk_c = 2.0e3\nk_phi = 1.0e6\nc = 1.5e3\nphi_deg = 30.0\nK = 0.025\n",
    )
    .unwrap();
    let profile = dir.path().join("profile.csv");
    std::fs::write(&profile, "distance_m,speed_mps\n0,3\n20,6\n40,4\n").unwrap();
    let out = dir.path().join("out");
    let o = ac3(&[
        "eval",
        "--scenarios",
        "T1_V",
        "--terrain",
        soil.to_str().unwrap(),
        "--profile",
        profile.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["rows"].as_array().unwrap().len(), 5);
    let md = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert!(md.contains("Terrain replaced by `my_soil`"), "{md}");
    // The course ends at the profile's last distance.
    let trace = std::fs::read_to_string(out.join("traces/T1_V_mpc.csv")).unwrap();
    let last: f64 = trace
        .lines()
        .last()
        .unwrap()
        .split(',')
        .nth(1)
        .unwrap()
        .parse()
        .unwrap();
    assert!((40.0..41.5).contains(&last), "{last}");
    // A bad soil file names the field.
    std::fs::write(
        &soil,
        "n = 9.0\nk_c = 2.0e3\nk_phi = 1.0e6\nc = 1.5e3\nphi_deg = 30.0\nK = 0.025\n",
    )
    .unwrap();
    let o = ac3(&[
        "eval",
        "--scenarios",
        "T1_V",
        "--terrain",
        soil.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("my_soil.toml") && err.contains("n = 9"),
        "{err}"
    );
}

#[test]
fn train_writes_both_checkpoints_and_the_curve_deterministically() {
    let dirs = [tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap()];
    for d in &dirs {
        let o = ac3(&[
            "train",
            "--controller",
            "ac",
            "--steps",
            "6000",
            "--seed",
            "3",
            "--out",
            d.path().to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let read = |d: &tempfile::TempDir, f: &str| std::fs::read(d.path().join(f)).unwrap();
    let under = Checkpoint::load(&dirs[0].path().join("steps-5000.safetensors")).unwrap();
    assert_eq!(under.steps_trained, 5_000);
    let fin = Checkpoint::load(&dirs[0].path().join("final.safetensors")).unwrap();
    assert_eq!(fin.steps_trained, 6_000);
    assert_eq!(fin.env, "ac");
    let curve = String::from_utf8(read(&dirs[0], "curve.csv")).unwrap();
    assert!(curve.starts_with("steps,mean_episode_return\n"), "{curve}");
    assert_eq!(curve.lines().count(), 7, "{curve}");
    assert_eq!(read(&dirs[0], "curve.csv"), read(&dirs[1], "curve.csv"));
    let fin2 = Checkpoint::load(&dirs[1].path().join("final.safetensors")).unwrap();
    assert_eq!(
        format!("{:?}", fin.params),
        format!("{:?}", fin2.params),
        "same seed, same weights"
    );
}

/// The shipped configs copied to a temporary directory, with `edits` (file, from, to) applied.
fn edited_configs(edits: &[(&str, &str, &str)]) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(root().join("configs")).unwrap() {
        let path = entry.unwrap().path();
        if path.is_file() {
            std::fs::copy(&path, dir.path().join(path.file_name().unwrap())).unwrap();
        }
    }
    for (file, from, to) in edits {
        let path = dir.path().join(file);
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains(from), "{file} has `{from}`");
        std::fs::write(&path, text.replacen(from, to, 1)).unwrap();
    }
    dir
}

/// `ac3 --config CONFIG train --controller ac3mpc --seed 2 --out OUT` with `args` (and the
/// stderr on failure).
fn train_ac3mpc(config: &Path, out: &Path, args: &[&str]) {
    let mut all = vec![
        "--config",
        config.to_str().unwrap(),
        "train",
        "--controller",
        "ac3mpc",
        "--seed",
        "2",
        "--out",
        out.to_str().unwrap(),
    ];
    all.extend_from_slice(args);
    let o = ac3(&all);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn ac3mpc_fine_tuning_phase_continues_the_first_as_a_resume_would() {
    let params = |p: &Path| format!("{:?}", Checkpoint::load(p).unwrap().params);
    // Two phases of 400 steps (two rollouts each).
    let two = edited_configs(&[("controllers.toml", "steps = 100000", "steps = 400")]);
    let runs = [tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap()];
    for out in &runs {
        train_ac3mpc(two.path(), out.path(), &["--steps", "400"]);
    }
    let phase1 = runs[0].path().join("phase1.safetensors");
    let fin = runs[0].path().join("final.safetensors");
    assert_eq!(Checkpoint::load(&phase1).unwrap().steps_trained, 400);
    assert_eq!(Checkpoint::load(&fin).unwrap().steps_trained, 800);
    assert_ne!(params(&phase1), params(&fin), "the second phase trained");
    let read = |d: &Path, f: &str| std::fs::read_to_string(d.join(f)).unwrap();
    let curve = read(runs[0].path(), "curve.csv");
    let steps: Vec<&str> = curve
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap())
        .collect();
    assert_eq!(steps, ["200", "400", "600", "800"], "{curve}");
    assert_eq!(curve, read(runs[1].path(), "curve.csv"));
    assert_eq!(
        params(&fin),
        params(&runs[1].path().join("final.safetensors"))
    );

    // `--no-fine-tune`: the first phase alone, the same weights.
    let first = tempfile::tempdir().unwrap();
    train_ac3mpc(
        two.path(),
        first.path(),
        &["--steps", "400", "--no-fine-tune"],
    );
    assert!(!first.path().join("phase1.safetensors").exists());
    assert_eq!(
        params(&first.path().join("final.safetensors")),
        params(&phase1)
    );

    // The second phase is `--resume` of the first with the phase's reward and learning rate.
    let phase_settings = edited_configs(&[
        ("controllers.toml", "steps = 100000", "steps = 0"),
        (
            "controllers.toml",
            "[ac3mpc.reward]\n",
            "[ac3mpc.reward]\nw38 = 0.12\n",
        ),
        (
            "ppo.toml",
            "learning_rate = 3e-4       # SB3: 3e-4\nlr_schedule = \"linear\"     # SB3: constant\nclip_range = 0.3",
            "learning_rate = 1e-4\nlr_schedule = \"linear\"\nclip_range = 0.3",
        ),
    ]);
    let resumed = tempfile::tempdir().unwrap();
    let resume = ["--resume", phase1.to_str().unwrap(), "--steps", "400"];
    train_ac3mpc(phase_settings.path(), resumed.path(), &resume);
    assert_eq!(
        params(&resumed.path().join("final.safetensors")),
        params(&fin)
    );

    // `--steps 0 --resume` of the first phase runs the fine-tuning phase alone, the same way
    // (how a run interrupted in that phase is run again); without --resume it is refused.
    let again = tempfile::tempdir().unwrap();
    let alone = ["--resume", phase1.to_str().unwrap(), "--steps", "0"];
    train_ac3mpc(two.path(), again.path(), &alone);
    assert_eq!(
        params(&again.path().join("final.safetensors")),
        params(&fin)
    );
    let o = ac3(&["train", "--controller", "ac3mpc", "--steps", "0"]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--steps must be > 0 (0 only with --resume"),
        "{err}"
    );
}
