//! Policy benchmarks: inference latency of the allocation-free path against candle's forward
//! for the 2×64 tanh network (same run, same weights), and PPO training throughput on
//! Pendulum-v1 including the updates.
//!
//! Latency is measured per call with `Instant` (its own overhead, printed first, is included)
//! into an HDR histogram; p50/p99/p99.9/max are printed in microseconds.
//! Run: `cargo bench --bench policy` (add `-- --quick` for fewer iterations).

use std::hint::black_box;
use std::path::Path;
use std::time::Instant;

use ac3mpc::rl::config::PpoFile;
use ac3mpc::rl::normalizer::ObsNormalizer;
use ac3mpc::rl::pendulum::Pendulum;
use ac3mpc::rl::policy::ActorCritic;
use ac3mpc::rl::trainer::{NoProgress, Trainer};
use ac3mpc::rl::{env::Env, inference::Policy};
use candle_core::{Module, Tensor};
use hdrhistogram::Histogram;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn report(name: &str, h: &Histogram<u64>) {
    let us = |q: f64| h.value_at_quantile(q) as f64 / 1000.0;
    println!(
        "{name:<46} p50 {:>8.3} us  p99 {:>8.3} us  p99.9 {:>8.3} us  max {:>9.3} us  (n = {})",
        us(0.5),
        us(0.99),
        us(0.999),
        h.max() as f64 / 1000.0,
        h.len()
    );
}

fn measure(iters: usize, mut f: impl FnMut(usize)) -> Histogram<u64> {
    let mut h = Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3).expect("bounds");
    for i in 0..iters / 10 {
        f(i);
    }
    for i in 0..iters {
        let t = Instant::now();
        f(i);
        h.record(t.elapsed().as_nanos() as u64).expect("in range");
    }
    h
}

fn main() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: first statement of main, no other thread exists yet.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    }
    let quick = std::env::args().any(|a| a == "--quick");
    let cfg_path = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/ppo.toml"));
    let cfg = PpoFile::load(cfg_path)
        .expect("configs/ppo.toml")
        .section(cfg_path, "pendulum")
        .expect("[pendulum]")
        .clone();

    // ---- inference latency, 2x64 tanh, 3 -> 1 (Pendulum's sizes)
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let model = ActorCritic::new(3, 1, &cfg.policy, &mut rng).expect("model");
    let env = Pendulum::new();
    let mut norm = ObsNormalizer::new(3, true, 10.0, 1e-8);
    norm.update(&[0.5, -0.2, 1.0, -0.3, 0.8, -2.0]);
    let mut policy = Policy::new(
        model.to_policy_net().expect("net"),
        norm,
        env.action_space().clone(),
    )
    .expect("policy");
    let inputs: Vec<[f32; 3]> = (0..1024)
        .map(|_| {
            let pi = std::f32::consts::PI;
            let th: f32 = rng.random_range(-pi..pi);
            [th.cos(), th.sin(), rng.random_range(-8.0..8.0)]
        })
        .collect();
    let n = if quick { 20_000 } else { 200_000 };
    let nc = if quick { 5_000 } else { 50_000 };

    println!("policy: 2x64 tanh actor, obs 3 -> action 1, single thread");
    let h = measure(n, |_| {
        black_box(Instant::now());
    });
    report("Instant::now overhead", &h);

    let mut action = [0.0f32];
    let h = measure(n, |i| {
        policy.act(black_box(&inputs[i % 1024]), &mut action);
        black_box(action);
    });
    report("allocation-free Policy::act (norm+actor+clip)", &h);

    let mut srng = ChaCha8Rng::seed_from_u64(2);
    let h = measure(n, |i| {
        policy.act_sampled(black_box(&inputs[i % 1024]), &mut srng, &mut action);
        black_box(action);
    });
    report("allocation-free Policy::act_sampled", &h);

    let dev = model.device().clone();
    let h = measure(nc, |i| {
        let x = Tensor::from_slice(&inputs[i % 1024], (1, 3), &dev).expect("tensor");
        let y = model.actor_mean(&x).expect("forward");
        black_box(y.to_vec2::<f32>().expect("read"));
    });
    report("candle forward (this model's ops)", &h);

    // candle-nn's stock Linear + tanh with the same weights.
    let params = model.named_params().expect("params");
    let layer = |k: usize| {
        let w = params
            .iter()
            .find(|p| p.name == format!("actor.{k}.weight"))
            .expect("w");
        let b = params
            .iter()
            .find(|p| p.name == format!("actor.{k}.bias"))
            .expect("b");
        candle_nn::Linear::new(
            Tensor::from_slice(&w.data, w.shape.as_slice(), &dev).expect("w"),
            Some(Tensor::from_slice(&b.data, b.shape.as_slice(), &dev).expect("b")),
        )
    };
    let (l0, l1, l2) = (layer(0), layer(1), layer(2));
    let h = measure(nc, |i| {
        let x = Tensor::from_slice(&inputs[i % 1024], (1, 3), &dev).expect("tensor");
        let h = l0.forward(&x).and_then(|h| h.tanh()).expect("l0");
        let h = l1.forward(&h).and_then(|h| h.tanh()).expect("l1");
        let y = l2.forward(&h).expect("l2");
        black_box(y.to_vec2::<f32>().expect("read"));
    });
    report("candle-nn stock forward (Linear + tanh)", &h);

    // ---- training throughput
    let steps: u64 = if quick { 40_960 } else { 200_000 };
    let mut trainer =
        Trainer::new("pendulum", &cfg, 1, vec![Pendulum::new(); cfg.n_envs]).expect("trainer");
    let s = trainer.train(steps, &mut NoProgress).expect("train");
    println!(
        "PPO training on Pendulum-v1 (configs/ppo.toml [pendulum], seed 1): {} steps in {:.2} s = {:.0} env steps/s including updates",
        s.steps_this_run, s.seconds, s.steps_per_s
    );
}
