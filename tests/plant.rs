//! Integration tests of the plant: physical sanity on the terrain presets, no creep, braking,
//! determinism, numerical convergence of the 1 ms step, config errors and the CLI.

use std::path::{Path, PathBuf};
use std::process::Command;

use ac3mpc::plant::{
    self, Plant, PlantCommand, PlantSettings, VehicleParams, VehicleState, open_loop,
    terrain::{TerrainCatalog, TerrainProfile, soils},
};

fn configs() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/configs"))
}

fn vehicle() -> VehicleParams {
    plant::config::load_vehicle(&configs().join("vehicle.toml")).unwrap()
}

fn catalog() -> TerrainCatalog {
    TerrainCatalog::load(&configs().join("terrains.toml")).unwrap()
}

fn plant_on(profile: TerrainProfile, settings: PlantSettings) -> Plant {
    Plant::new(&vehicle(), profile, settings).unwrap()
}

fn cmd(u: f64) -> PlantCommand {
    PlantCommand {
        throttle_brake: u,
        steering_rate_radps: 0.0,
    }
}

/// (top speed over 60 s, mean acceleration over the first 10 s) from rest at command `u`.
fn top_speed_and_accel(name: &str, u: f64) -> (f64, f64) {
    let mut p = plant_on(catalog().get(name).unwrap(), PlantSettings::default());
    let mut v10 = f64::NAN;
    let s = open_loop::run(&mut p, cmd(u), 0.1, 60.0, |st| {
        if (st.time_s - 10.0).abs() < 1e-6 {
            v10 = st.speed_mps;
        }
    });
    (s.max_speed_mps, v10 / 10.0)
}

#[test]
fn terrains_rank_as_in_the_paper_at_half_throttle() {
    let t: Vec<(f64, f64)> = ["T0", "T1", "T2", "T3"]
        .iter()
        .map(|n| top_speed_and_accel(n, 0.5))
        .collect();
    let (t0, t1, t2, t3) = (t[0], t[1], t[2], t[3]);
    // top speed T0 > T2 > T1, T3 below T0
    assert!(
        t0.0 > t2.0 && t2.0 > t1.0 && t3.0 < t0.0,
        "top speeds {t:?}"
    );
    // mean acceleration T0 > T2 > T1, T3 below T0
    assert!(
        t0.1 > t2.1 && t2.1 > t1.1 && t3.1 < t0.1,
        "mean accelerations {t:?}"
    );
    // the mismatch is marked, not marginal: loose sand costs at least a third of the top speed
    assert!(t1.0 < 0.67 * t0.0, "{t:?}");
    // rigid top speed ~20 m/s by the final drive choice
    assert!((18.0..22.0).contains(&t0.0), "{t:?}");
}

fn all_profiles() -> Vec<TerrainProfile> {
    let c = catalog();
    let mut v: Vec<TerrainProfile> = c.names().iter().map(|n| c.get(n).unwrap()).collect();
    v.extend(soils::names().iter().map(|n| c.profile(n).unwrap()));
    v
}

#[test]
fn no_creep_at_standstill_with_zero_command_on_every_terrain() {
    for profile in all_profiles() {
        let name = profile.name().to_string();
        let mut p = plant_on(profile, PlantSettings::default());
        for _ in 0..100 {
            let s = p.step(&cmd(0.0), 0.1);
            assert!(s.speed_mps.abs() < 1e-12, "{name}: v = {}", s.speed_mps);
            assert!(s.distance_m.abs() < 1e-12, "{name}: d = {}", s.distance_m);
        }
    }
}

#[test]
fn rolling_starts_come_to_rest_without_reversing_in_both_directions() {
    for profile in all_profiles() {
        let name = profile.name().to_string();
        let mut p = plant_on(profile, PlantSettings::default());
        for v0 in [0.3, -0.3] {
            p.reset_with_speed(0, v0);
            let mut last = *p.state();
            for _ in 0..200 {
                last = *p.step(&cmd(0.0), 0.1);
                assert!(
                    last.speed_mps * v0 >= -1e-9,
                    "{name}: reversed from {v0} to {}",
                    last.speed_mps
                );
            }
            assert!(
                last.speed_mps.abs() < 1e-3,
                "{name} from {v0}: still {} m/s",
                last.speed_mps
            );
            // and it stays put
            let d = last.distance_m;
            for _ in 0..50 {
                last = *p.step(&cmd(0.0), 0.1);
            }
            assert!(
                (last.distance_m - d).abs() < 1e-2,
                "{name}: crept {} m",
                last.distance_m - d
            );
        }
    }
}

#[test]
fn braking_stops_the_vehicle_on_every_preset() {
    let c = catalog();
    for name in c.names() {
        let mut p = plant_on(c.get(name).unwrap(), PlantSettings::default());
        p.reset_with_speed(0, 15.0);
        let mut stopped_at = None;
        for i in 0..150 {
            let s = *p.step(&cmd(-1.0), 0.1);
            assert!(s.speed_mps > -1e-6, "{name}: rolled back {}", s.speed_mps);
            if stopped_at.is_none() && s.speed_mps.abs() < 0.01 {
                stopped_at = Some(i);
            }
            if i > 0 && stopped_at.is_some() {
                assert!(
                    s.speed_mps.abs() < 0.01,
                    "{name}: moved again after stopping"
                );
            }
        }
        let t = stopped_at.unwrap_or_else(|| panic!("{name}: did not stop in 15 s"));
        // 820 N·m per wheel on 0.33 m wheels is ~ 0.75 g on rigid ground: 15 m/s in ~2 s; soil
        // adds resistance, the friction limit bounds it.
        assert!(t < 60, "{name}: took {} s", t as f64 / 10.0);
        assert_eq!(p.state().wheel_radps, 0.0, "{name}: wheels locked");
    }
}

fn drive(p: &mut Plant, steps: usize) -> Vec<VehicleState> {
    (0..steps)
        .map(|i| {
            let t = i as f64 * 0.1;
            let c = PlantCommand {
                throttle_brake: (0.3 * t).sin() * 0.8 + 0.2,
                steering_rate_radps: 0.2 * (0.5 * t).cos(),
            };
            *p.step(&c, 0.1)
        })
        .collect()
}

#[test]
fn same_seed_and_config_give_bit_identical_trajectories() {
    let settings = PlantSettings {
        sensor_noise_std_mps: 0.1,
        seed: 42,
        ..PlantSettings::default()
    };
    let t2 = catalog().get("T2").unwrap();
    let a = drive(&mut plant_on(t2.clone(), settings), 300);
    let b = drive(&mut plant_on(t2.clone(), settings), 300);
    assert_eq!(a, b);
    // reset with the same seed reproduces it on the same instance
    let mut p = plant_on(t2.clone(), settings);
    let first = drive(&mut p, 300);
    p.reset(42);
    assert_eq!(drive(&mut p, 300), first);
    // another seed changes only the sensor
    let c = drive(
        &mut plant_on(
            t2,
            PlantSettings {
                seed: 43,
                ..settings
            },
        ),
        300,
    );
    assert!(a.iter().zip(&c).all(|(x, y)| x.speed_mps == y.speed_mps));
    assert!(
        a.iter()
            .zip(&c)
            .any(|(x, y)| x.measured_speed_mps != y.measured_speed_mps)
    );
    let noise: Vec<f64> = a
        .iter()
        .map(|s| s.measured_speed_mps - s.speed_mps)
        .collect();
    let rms = (noise.iter().map(|n| n * n).sum::<f64>() / noise.len() as f64).sqrt();
    assert!((0.07..0.13).contains(&rms), "{rms}");
}

/// The 1 ms step is converged: a launch at full throttle on loose sand and on rigid ground
/// agrees with a 0.1 ms step, and every state stays finite with slip in [−1, 1].
#[test]
fn one_millisecond_step_is_stable_and_converged() {
    for name in ["T0", "T1", "T3"] {
        let profile = catalog().get(name).unwrap();
        let run = |dt: f64| {
            let mut p = plant_on(
                profile.clone(),
                PlantSettings {
                    physics_dt_s: dt,
                    ..PlantSettings::default()
                },
            );
            let mut states = Vec::new();
            open_loop::run(&mut p, cmd(1.0), 0.1, 15.0, |s| states.push(*s));
            states
        };
        let coarse = run(1e-3);
        let fine = run(1e-4);
        for s in &coarse {
            assert!(s.speed_mps.is_finite() && s.wheel_radps.is_finite());
            assert!(
                s.wheel_radps >= 0.0 && (-1.0..=1.0).contains(&s.mean_slip),
                "{name}: {s:?}"
            );
        }
        for (c, f) in coarse.iter().zip(&fine).skip(20) {
            assert!(
                (c.speed_mps - f.speed_mps).abs() < 0.02 * f.speed_mps.max(1.0),
                "{name} t={}: {} vs {}",
                c.time_s,
                c.speed_mps,
                f.speed_mps
            );
        }
    }
}

#[test]
fn steering_follows_the_rate_command_within_bounds() {
    let v = vehicle();
    let mut p = plant_on(catalog().get("T0").unwrap(), PlantSettings::default());
    p.reset_with_speed(0, 5.0);
    let c = PlantCommand {
        throttle_brake: 0.2,
        steering_rate_radps: 10.0,
    };
    let s = *p.step(&c, 0.1);
    // rate clamped to max_rate_radps
    assert!(
        (s.steer_rad - v.steering.max_rate_radps * 0.1).abs() < 1e-9,
        "{}",
        s.steer_rad
    );
    let mut s = s;
    for _ in 0..20 {
        s = *p.step(&c, 0.1);
    }
    assert_eq!(s.steer_rad, v.steering.max_angle_rad);
    // kinematic bicycle: yaw rate v·sin β / L_r
    let before = s;
    let after = *p.step(
        &PlantCommand {
            steering_rate_radps: 0.0,
            ..c
        },
        0.1,
    );
    let beta =
        (v.chassis.cog_to_rear_axle_m / v.chassis.wheelbase_m * before.steer_rad.tan()).atan();
    let expect = 0.5 * (before.speed_mps + after.speed_mps) * beta.sin()
        / v.chassis.cog_to_rear_axle_m
        * 0.1;
    assert!(
        ((after.yaw_rad - before.yaw_rad) - expect).abs() < 1e-3 * expect.abs(),
        "{} vs {expect}",
        after.yaw_rad - before.yaw_rad
    );
    assert!((after.slip_angle_rad - beta).abs() < 1e-12);
}

#[test]
fn terrain_changes_along_the_course_and_rocks_pitch_the_chassis() {
    let c = catalog();
    let mut p = plant_on(c.get("T1_from_rigid").unwrap(), PlantSettings::default());
    let mut sinkage_on_rigid = 0.0f64;
    let mut sinkage_on_sand = 0.0f64;
    open_loop::run(&mut p, cmd(0.5), 0.1, 30.0, |s| {
        if s.distance_m < 25.0 {
            sinkage_on_rigid = sinkage_on_rigid.max(s.mean_sinkage_m);
        } else if s.distance_m > 35.0 {
            sinkage_on_sand = sinkage_on_sand.max(s.mean_sinkage_m);
        }
    });
    assert_eq!(sinkage_on_rigid, 0.0);
    assert!(sinkage_on_sand > 0.05, "{sinkage_on_sand}");

    let mut p = plant_on(c.get("T2").unwrap(), PlantSettings::default());
    let mut max_pitch = 0.0f64;
    open_loop::run(&mut p, cmd(0.5), 0.1, 20.0, |s| {
        max_pitch = max_pitch.max(s.pitch_rad.abs())
    });
    assert!(max_pitch > 0.01, "{max_pitch}");
}

#[test]
fn calibration_fits_a_positive_gain_on_rigid_ground() {
    let cal = plant::calibration::calibrate(
        &vehicle(),
        &catalog().get("T0").unwrap(),
        PlantSettings::default(),
        &plant::calibration::CalibrationSettings::default(),
    )
    .unwrap();
    assert_eq!(cal.samples.len(), 60);
    assert!(
        cal.accel_gain > 1.0 && cal.accel_gain < 8.0,
        "{}",
        cal.accel_gain
    );
    // least squares through the origin: residual orthogonal to u
    let dot: f64 = cal
        .samples
        .iter()
        .map(|s| s.command * (s.accel_mps2 - cal.accel_gain * s.command))
        .sum();
    assert!(dot.abs() < 1e-9, "{dot}");
    assert!(cal.residual_rms_mps2 > 0.0);
}

// ---------- config errors ----------

fn write_configs(dir: &Path, vehicle_edit: impl Fn(String) -> String) {
    for f in ["vehicle.toml", "terrains.toml", "plant.toml"] {
        let text = std::fs::read_to_string(configs().join(f)).unwrap();
        let text = if f == "vehicle.toml" {
            vehicle_edit(text)
        } else {
            text
        };
        std::fs::write(dir.join(f), text).unwrap();
    }
}

#[test]
fn vehicle_config_errors_name_the_file_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("vehicle.toml");
    let base = std::fs::read_to_string(configs().join("vehicle.toml")).unwrap();
    let cases: [(&str, &str, &str); 5] = [
        (
            "mass_kg = 1370.0",
            "mass_kg = -5.0",
            "chassis.mass_kg = -5 is out of range",
        ),
        (
            "radius_m = 0.330",
            "radius_m = 0.330\nradius_mm = 330",
            "unknown field `radius_mm`",
        ),
        ("upshift_rpm = 2375.0\n", "", "missing field `upshift_rpm`"),
        (
            "downshift_rpm = 1200.0",
            "downshift_rpm = 1300.0",
            "transmission.downshift_rpm = 1300 is out of range",
        ),
        (
            "[2000.0, 358.4], [2500.0, 276.0]",
            "[2500.0, 358.4], [2000.0, 276.0]",
            "engine.full_throttle_torque[5]",
        ),
    ];
    for (from, to, expect) in cases {
        assert!(base.contains(from), "{from}");
        std::fs::write(&path, base.replacen(from, to, 1)).unwrap();
        let e = plant::config::load_vehicle(&path).unwrap_err().to_string();
        assert!(e.starts_with(&path.display().to_string()), "{e}");
        assert!(e.contains(expect), "expected `{expect}` in `{e}`");
    }
}

#[test]
fn cli_reports_config_errors_with_exit_code_2() {
    let dir = tempfile::tempdir().unwrap();
    write_configs(dir.path(), |t| {
        t.replace("time_constant_s = 0.10", "time_constant_s = -1.0")
    });
    let out = Command::new(env!("CARGO_BIN_EXE_ac3"))
        .args([
            "--config",
            dir.path().to_str().unwrap(),
            "sim",
            "--duration-s",
            "1",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("vehicle.toml: actuator.time_constant_s = -1"),
        "{err}"
    );
    assert_eq!(err.lines().count(), 1, "{err}");
}

// ---------- CLI ----------

fn ac3(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_ac3"))
        .arg("--config")
        .arg(configs())
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn cli_unknown_soil_exits_2_and_lists_the_known_ones() {
    let out = ac3(&[
        "terrain",
        "--soil",
        "moon_dust",
        "--load",
        "3000",
        "--slip",
        "0.2",
    ]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("unknown soil `moon_dust`"), "{err}");
    for n in soils::names() {
        assert!(err.contains(n), "{n} missing from {err}");
    }
}

#[test]
fn cli_terrain_json_has_the_documented_fields() {
    let out = ac3(&[
        "terrain",
        "--soil",
        "chrono_scm_mid",
        "--load",
        "3000",
        "--slip",
        "0.1",
        "--json",
    ]);
    assert_eq!(
        out.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for f in [
        "soil",
        "wheel",
        "load_n",
        "slip",
        "sinkage_m",
        "compaction_resistance_n",
        "contact_length_m",
        "traction_n",
        "drawbar_pull_n",
    ] {
        assert!(v.get(f).is_some(), "{f}");
    }
    assert_eq!(v["soil"]["name"], "chrono_scm_mid");
    assert_eq!(v["soil"]["k_phi"], 2.0e6);
    assert_eq!(v["wheel"]["radius_m"], 0.33);
    assert_eq!(v["wheel"]["width_m"], 0.212);
    // hand-computed in the unit tests of terrain::bekker
    assert!((v["sinkage_m"].as_f64().unwrap() - 0.0686230).abs() < 2e-6);
    assert!((v["compaction_resistance_n"].as_f64().unwrap() - 727.33).abs() < 0.1);
    assert!((v["traction_n"].as_f64().unwrap() - 1024.27).abs() < 0.1);
    let dp = v["traction_n"].as_f64().unwrap() - v["compaction_resistance_n"].as_f64().unwrap();
    assert_eq!(v["drawbar_pull_n"].as_f64().unwrap(), dp);
}

#[test]
fn cli_sim_runs_by_default_and_writes_json_and_csv() {
    let out = ac3(&["sim"]);
    assert_eq!(
        out.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("terrain T1"));

    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("trace.csv");
    let out = ac3(&[
        "sim",
        "--terrain",
        "T0",
        "--command",
        "0.5",
        "--duration-s",
        "5",
        "--json",
        "--csv",
        csv.to_str().unwrap(),
    ]);
    assert_eq!(
        out.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for f in [
        "terrain",
        "final_speed_mps",
        "distance_m",
        "mean_slip",
        "mean_sinkage_m",
        "mean_accel_mps2",
    ] {
        assert!(v.get(f).is_some(), "{f}");
    }
    let text = std::fs::read_to_string(&csv).unwrap();
    assert!(text.starts_with("time_s,x_m,y_m,yaw_rad,steer_rad,speed_mps,"));
    assert_eq!(
        text.lines().count(),
        1 + 1 + 50,
        "header, initial state, 50 control steps"
    );

    let out = ac3(&["sim", "--terrain", "T9"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown terrain `T9`"));
    let out = ac3(&["sim", "--command", "1.5"]);
    assert_eq!(out.status.code(), Some(2));
    let out = ac3(&[
        "sim",
        "--command",
        "-0.5",
        "--duration-s",
        "2",
        "--initial-speed-mps",
        "5",
    ]);
    assert_eq!(out.status.code(), Some(0), "negative commands parse");
}

#[test]
fn cli_calibrate_prints_the_gain() {
    let out = ac3(&["calibrate", "--json"]);
    assert_eq!(
        out.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(v["accel_gain"].as_f64().unwrap() > 0.0);
    assert!(v["residual_rms_mps2"].as_f64().is_some());
}

#[test]
fn plant_rejects_bad_settings_and_parameters_built_in_code() {
    let t0 = catalog().get("T0").unwrap();
    let bad_dt = PlantSettings {
        physics_dt_s: 0.0,
        ..PlantSettings::default()
    };
    assert!(Plant::new(&vehicle(), t0.clone(), bad_dt).is_err());
    let bad_noise = PlantSettings {
        sensor_noise_std_mps: f64::NAN,
        ..PlantSettings::default()
    };
    assert!(Plant::new(&vehicle(), t0.clone(), bad_noise).is_err());
    let mut v = vehicle();
    v.transmission.gear_ratios.clear();
    let e = Plant::new(&v, t0, PlantSettings::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("transmission.gear_ratios"), "{e}");
}
