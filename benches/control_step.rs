//! One in-process control step per controller: state available → command ready (agent stage,
//! MPC stage, composition), the span `ac3 bench --in-process` reports as `e2e`, and the whole
//! step including the plant's control period (100 physics steps of 1 ms).
//!
//! The step is `runtime::bench::harness::TimedStep`, the in-process harness's step (the agent stage in
//! front of `episode::closed_loop::ControlStep`, the one step of every loop), on scenario T3_V with the
//! shipped configs and checkpoints; episodes restart when they end. Lockstep settings (the
//! MPC's wall-clock budget lifted). p50 / p99 / p99.9 / max in µs from an HDR histogram.
//!
//! `cargo bench --bench control_step` (add `-- --quick` for fewer steps,
//! `-- --controller ac3mpc` for one controller).

use std::path::{Path, PathBuf};
use std::time::Instant;

use ac3mpc::config;
use ac3mpc::control::ControllerKind;
use ac3mpc::control::Timing;
use ac3mpc::episode::Setup;
use ac3mpc::runtime::bench::harness::TimedStep;
use hdrhistogram::Histogram;

fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("bounds")
}

fn report(name: &str, h: &Histogram<u64>) {
    let us = |q: f64| h.value_at_quantile(q) as f64 / 1000.0;
    println!(
        "{name:<40} p50 {:>8.1} us  p99 {:>8.1} us  p99.9 {:>8.1} us  max {:>8.1} us  (n = {})",
        us(0.5),
        us(0.99),
        us(0.999),
        h.max() as f64 / 1000.0,
        h.len()
    );
}

fn main() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: first statement of main, no other thread exists yet.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    }
    let args: Vec<String> = std::env::args().collect();
    let quick = args.iter().any(|a| a == "--quick");
    let only = args
        .iter()
        .position(|a| a == "--controller")
        .and_then(|i| args.get(i + 1))
        .map(|name| name.parse::<ControllerKind>().expect("--controller NAME"));
    let steps = if quick { 500 } else { 3000 };
    let warmup = steps / 10;
    let dir = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/configs"));
    let setup = Setup::load(dir).expect("configs");
    let scenario = setup.scenarios.get("T3_V").expect("T3_V").clone();
    println!(
        "control step, T3_V, lockstep settings, {steps} steps per controller after {warmup} warm-up, {} cores",
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    for kind in ControllerKind::ALL {
        if only.is_some_and(|k| k != kind) {
            continue;
        }
        let checkpoint: Option<PathBuf> = kind.uses_agent().then(|| {
            config::checkpoints_dir(None)
                .join(kind.name())
                .join("final.safetensors")
        });
        let mut step = TimedStep::new(&setup, kind, checkpoint.as_deref(), Timing::Lockstep)
            .expect("control step");
        let mut episode = setup.episode(&scenario).expect("episode");
        step.reset();
        let mut control = histogram();
        let mut whole = histogram();
        for i in 0..warmup + steps {
            if episode.end().is_some() {
                episode = setup.episode(&scenario).expect("episode");
                step.reset();
            }
            let t = Instant::now();
            let times = step.step(&mut episode);
            let took = t.elapsed().as_nanos() as u64;
            if i >= warmup {
                control.record(times.e2e_ns.max(1)).expect("in range");
                whole.record(took.max(1)).expect("in range");
            }
        }
        report(&format!("{kind}: state -> command"), &control);
        report(&format!("{kind}: with the plant period"), &whole);
    }
}
