//! Plant throughput: simulated seconds per wall-clock second with the 1 ms physics step.
//!
//! `cargo bench --bench plant`. For each terrain preset T0–T3, 300 simulated seconds of a
//! varying command (throttle, coast and brake phases, so every branch of the model runs) at a
//! 0.1 s control period; the best of 5 repetitions is reported (the machine is shared). Target:
//! at least 2000× real time.

use std::hint::black_box;
use std::path::PathBuf;
use std::time::Instant;

use ac3mpc::plant::{self, Plant, PlantCommand, PlantSettings, terrain::TerrainCatalog};

const SIM_SECONDS: f64 = 300.0;
const CONTROL_PERIOD_S: f64 = 0.1;
const REPETITIONS: usize = 5;

fn main() {
    let dir = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/configs"));
    let vehicle = plant::config::load_vehicle(&dir.join("vehicle.toml")).expect("vehicle.toml");
    let catalog = TerrainCatalog::load(&dir.join("terrains.toml")).expect("terrains.toml");
    let settings = PlantSettings {
        physics_dt_s: 1e-3,
        sensor_noise_std_mps: 0.05,
        seed: 1,
    };
    let steps = (SIM_SECONDS / CONTROL_PERIOD_S).round() as usize;
    println!(
        "plant: {SIM_SECONDS} simulated s per run, dt = 1 ms, control period {CONTROL_PERIOD_S} s, best of {REPETITIONS}"
    );
    let mut worst = f64::INFINITY;
    for name in ["T0", "T1", "T2", "T3"] {
        let profile = catalog.get(name).expect("preset");
        let mut p = Plant::new(&vehicle, profile, settings).expect("plant");
        let mut best = f64::INFINITY;
        for _ in 0..REPETITIONS {
            p.reset(1);
            let start = Instant::now();
            for i in 0..steps {
                // 20 s cycle: 10 s throttle 0.8, 5 s coast, 5 s brake 0.3
                let phase = (i % 200) as f64;
                let u = if phase < 100.0 {
                    0.8
                } else if phase < 150.0 {
                    0.0
                } else {
                    -0.3
                };
                let cmd = PlantCommand {
                    throttle_brake: u,
                    steering_rate_radps: 0.0,
                };
                black_box(p.step(black_box(&cmd), CONTROL_PERIOD_S));
            }
            best = best.min(start.elapsed().as_secs_f64());
        }
        let ratio = SIM_SECONDS / best;
        worst = worst.min(ratio);
        println!(
            "  {name}: {:8.1} ms wall for {SIM_SECONDS} s -> {:8.0}x real time ({:.0} ns per physics step)",
            best * 1e3,
            ratio,
            best / (SIM_SECONDS * 1e3) * 1e9
        );
    }
    println!(
        "slowest terrain: {worst:.0}x real time (target >= 2000x): {}",
        if worst >= 2000.0 { "met" } else { "NOT met" }
    );
}
