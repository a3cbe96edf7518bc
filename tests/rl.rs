//! Integration tests of the learning stack: Pendulum-v1 dynamics, GAE, normalisation,
//! checkpoints, inference against candle, learning progress and determinism.

use std::path::{Path, PathBuf};

use ac3mpc::config::{Format, parse_str};
use ac3mpc::rl::checkpoint::{Checkpoint, CheckpointError};
use ac3mpc::rl::config::{Activation, PolicyConfig, PpoFile, TrainConfig};
use ac3mpc::rl::env::{Env, Space, Transition};
use ac3mpc::rl::normalizer::{ObsNormalizer, RunningMeanStd};
use ac3mpc::rl::pendulum::Pendulum;
use ac3mpc::rl::policy::ActorCritic;
use ac3mpc::rl::rollout::{RolloutBuffer, bootstrapped_reward};
use ac3mpc::rl::trainer::{NoProgress, Trainer, evaluate};
use ac3mpc::rl::{RlError, policy};
use candle_core::Tensor;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn shipped_config() -> TrainConfig {
    let path = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/ppo.toml"));
    let file = PpoFile::load(path).expect("shipped ppo.toml is valid");
    file.section(path, "pendulum").unwrap().clone()
}

/// The shipped Pendulum config, shrunk so that tests run quickly.
fn small_config() -> TrainConfig {
    let mut cfg = shipped_config();
    cfg.n_steps = 256;
    cfg.n_epochs = 2;
    cfg
}

// ---------------------------------------------------------------- Pendulum-v1

/// Expected values computed from gymnasium's `PendulumEnv.step` equations in float64:
/// newthdot = clip(thdot + (3g/(2l) sin th + 3/(m l²) u) dt, ±8), newth = th + newthdot dt,
/// reward = −(angle_normalize(th)² + 0.1 thdot² + 0.001 u²), u clipped to ±2.
#[test]
fn pendulum_transitions_match_gymnasium() {
    // (th, thdot, u) → (newth, newthdot, reward)
    type Case = ((f64, f64, f32), (f64, f64, f64));
    let cases: [Case; 4] = [
        (
            (1.0, 0.5, 1.5),
            (1.067_805_161_930_296_2, 1.356_103_238_605_922_6, -1.02725),
        ),
        // θ beyond π is normalised in the cost; torque clipped to −2; speed clipped to −8.
        ((3.5, -7.9, -3.0), (3.1, -8.0, -13.991_120_454_100_328)),
        (
            (-2.0, 7.5, 2.0),
            (-1.644_098_653_505_963, 7.118_026_929_880_739, -9.629),
        ),
        // Speed clipped to +8: 7.9 + (15 sin 1.5 + 6)·0.05 > 8.
        ((1.5, 7.9, 2.0), (1.9, 8.0, -8.495)),
    ];
    let mut p = Pendulum::new();
    let mut obs = [0.0f32; 3];
    for ((th, thd, u), (nth, nthd, r)) in cases {
        p.set_state(th, thd);
        let t = p.step(&[u], &mut obs);
        let (a, b) = p.state();
        assert!((a - nth).abs() < 1e-12, "theta {a} vs {nth}");
        assert!((b - nthd).abs() < 1e-12, "theta_dot {b} vs {nthd}");
        assert!(
            (f64::from(t.reward) - r).abs() < 1e-5 * r.abs().max(1.0),
            "reward {} vs {r}",
            t.reward
        );
        assert_eq!(obs, [nth.cos() as f32, nth.sin() as f32, nthd as f32]);
        assert!(!t.terminated && !t.truncated);
    }
    // The first case's observation, spelled out.
    p.set_state(1.0, 0.5);
    p.step(&[1.5], &mut obs);
    let expected = [0.482_048_4_f32, 0.876_144_6, 1.356_103_2];
    for (o, e) in obs.iter().zip(expected) {
        assert!((o - e).abs() < 1e-6, "{obs:?}");
    }
}

// ---------------------------------------------------------------- GAE

#[test]
fn gae_hand_computed_with_truncation_bootstrap() {
    let (gamma, lambda) = (0.9f32, 0.8f32);
    let mut buf = RolloutBuffer::new(3, 2, 1, 1);
    // env 0: truncated by the time limit after step 1, V(terminal obs) = 5 → bootstrapped.
    // env 1: terminated after step 1 → no bootstrap.
    let values = [[1.0f32, 0.5], [2.0, 0.5], [3.0, 0.5]];
    let done = [[false, false], [true, true], [false, false]];
    let truncated = [[false, false], [true, false], [false, false]];
    for t in 0..3 {
        let (_, _, _, v, r, d) = buf.next_slot();
        for e in 0..2 {
            v[e] = values[t][e];
            r[e] = bootstrapped_reward(1.0, truncated[t][e], gamma, 5.0);
            d[e] = done[t][e];
        }
    }
    assert_eq!(
        buf.rewards[2],
        1.0 + 0.9 * 5.0,
        "truncated step bootstrapped"
    );
    assert_eq!(buf.rewards[3], 1.0, "terminated step not bootstrapped");
    buf.compute_gae(&[4.0, 1.0], gamma, lambda);
    // env 0: δ2 = 1 + 0.9·4 − 3 = 1.6; δ1 = 5.5 − 2 = 3.5 (episode end);
    //        δ0 = 1 + 0.9·2 − 1 = 1.8, A0 = 1.8 + 0.72·3.5 = 4.32.
    // env 1: δ2 = 1 + 0.9·1 − 0.5 = 1.4; δ1 = 1 − 0.5 = 0.5; A0 = 0.95 + 0.72·0.5 = 1.31.
    let expect_adv = [4.32f32, 1.31, 3.5, 0.5, 1.6, 1.4];
    for (a, e) in buf.advantages.iter().zip(expect_adv) {
        assert!((a - e).abs() < 1e-5, "{:?}", buf.advantages);
    }
    let expect_ret = [5.32f32, 1.81, 5.5, 1.0, 4.6, 1.9];
    for (r, e) in buf.returns.iter().zip(expect_ret) {
        assert!((r - e).abs() < 1e-5, "{:?}", buf.returns);
    }
}

// ---------------------------------------------------------------- normaliser

#[test]
fn normaliser_tracks_mean_and_variance_and_clips() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let data: Vec<f32> = (0..3000)
        .map(|i| {
            if i % 2 == 0 {
                3.0 + rng.random_range(-1.0..1.0)
            } else {
                -2.0 * rng.random_range(0.0..1.0)
            }
        })
        .collect();
    let mut n = ObsNormalizer::new(2, true, 5.0, 1e-8);
    for chunk in data.chunks(4 * 2) {
        n.update(chunk);
    }
    let mut whole = RunningMeanStd::new(2);
    whole.update(&data);
    for j in 0..2 {
        let col: Vec<f64> = data
            .iter()
            .skip(j)
            .step_by(2)
            .map(|&x| f64::from(x))
            .collect();
        let m = col.iter().sum::<f64>() / col.len() as f64;
        let v = col.iter().map(|x| (x - m).powi(2)).sum::<f64>() / col.len() as f64;
        assert!((n.stats.mean[j] - m).abs() < 1e-6 && (n.stats.var[j] - v).abs() < 1e-6);
        assert!((whole.mean[j] - n.stats.mean[j]).abs() < 1e-9);
    }
    let mut out = [0.0f32; 2];
    let m0 = n.stats.mean[0] as f32;
    n.normalize(&[m0, 1e6], &mut out);
    assert!(out[0].abs() < 1e-6);
    assert_eq!(out[1], 5.0, "clipped");
}

// ---------------------------------------------------------------- inference == candle

fn check_inference_matches_candle(activation: Activation, hidden: Vec<usize>) {
    let cfg = PolicyConfig {
        hidden_sizes: hidden,
        activation,
        log_std_init: -0.3,
        ortho_init: false,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    let model = ActorCritic::new(5, 2, &cfg, &mut rng).unwrap();
    let mut net = model.to_policy_net().unwrap();
    let b = 64;
    let x: Vec<f32> = (0..b * 5).map(|_| rng.random_range(-3.0..3.0)).collect();
    let xt = Tensor::from_slice(&x, (b, 5), model.device()).unwrap();
    let mean = model.actor_mean(&xt).unwrap().to_vec2::<f32>().unwrap();
    let value = model.value(&xt).unwrap().to_vec1::<f32>().unwrap();
    let mut worst = 0.0f32;
    let mut m = [0.0f32; 2];
    let mut sampled = vec![0.0f32; b * 2];
    let mut logps = vec![0.0f32; b];
    let mut srng = ChaCha8Rng::seed_from_u64(1);
    for r in 0..b {
        let xr = &x[r * 5..(r + 1) * 5];
        net.mean(xr, &mut m);
        worst = worst
            .max((m[0] - mean[r][0]).abs())
            .max((m[1] - mean[r][1]).abs());
        worst = worst.max((net.value(xr) - value[r]).abs());
        logps[r] = net.sample(xr, &mut srng, &mut sampled[r * 2..(r + 1) * 2]);
    }
    assert!(worst < 1e-5, "max |plain − candle| = {worst}");
    // The log-probability of sampled actions agrees with candle's.
    let at = Tensor::from_slice(&sampled, (b, 2), model.device()).unwrap();
    let mt = model.actor_mean(&xt).unwrap();
    let lp = model.log_prob(&mt, &at).unwrap().to_vec1::<f32>().unwrap();
    for (a, c) in logps.iter().zip(&lp) {
        assert!((a - c).abs() < 1e-4, "log-prob {a} vs {c}");
    }
}

#[test]
fn inference_equals_candle_forward_tanh_2x64() {
    check_inference_matches_candle(Activation::Tanh, vec![64, 64]);
}

#[test]
fn inference_equals_candle_forward_relu_3_layers() {
    check_inference_matches_candle(Activation::Relu, vec![32, 48, 16]);
}

#[test]
fn candle_stock_tanh_agrees_with_the_fast_tanh_network() {
    // The networks use a fast tanh; check the whole actor against candle's own `tanh`.
    let cfg = PolicyConfig {
        hidden_sizes: vec![64, 64],
        activation: Activation::Tanh,
        log_std_init: 0.0,
        ortho_init: false,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let model = ActorCritic::new(3, 1, &cfg, &mut rng).unwrap();
    let params = model.named_params().unwrap();
    let mut net = model.to_policy_net().unwrap();
    let x: Vec<f32> = (0..3 * 32).map(|_| rng.random_range(-4.0..4.0)).collect();
    let dev = model.device();
    let mut h = Tensor::from_slice(&x, (32, 3), dev).unwrap();
    for k in 0..3 {
        let w = &params
            .iter()
            .find(|p| p.name == format!("actor.{k}.weight"))
            .unwrap();
        let bias = &params
            .iter()
            .find(|p| p.name == format!("actor.{k}.bias"))
            .unwrap();
        let wt = Tensor::from_slice(&w.data, w.shape.as_slice(), dev).unwrap();
        let bt = Tensor::from_slice(&bias.data, bias.shape.as_slice(), dev).unwrap();
        let lin = candle_nn::Linear::new(wt, Some(bt));
        h = candle_core::Module::forward(&lin, &h).unwrap();
        if k < 2 {
            h = h.tanh().unwrap();
        }
    }
    let reference = h.to_vec2::<f32>().unwrap();
    let mut m = [0.0f32];
    for r in 0..32 {
        net.mean(&x[r * 3..(r + 1) * 3], &mut m);
        assert!(
            (m[0] - reference[r][0]).abs() < 1e-5,
            "{} vs {}",
            m[0],
            reference[r][0]
        );
    }
}

// ---------------------------------------------------------------- checkpoints

/// Pendulum with another observation layout (names), to check that checkpoints refuse it.
#[derive(Clone)]
struct RenamedPendulum {
    inner: Pendulum,
    space: Space,
}

impl RenamedPendulum {
    fn new() -> Self {
        let inner = Pendulum::new();
        let mut space = inner.observation_space().clone();
        space.names[2] = "omega_radps".into();
        Self { inner, space }
    }
}

impl Env for RenamedPendulum {
    fn observation_space(&self) -> &Space {
        &self.space
    }
    fn action_space(&self) -> &Space {
        self.inner.action_space()
    }
    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        self.inner.reset(seed, obs)
    }
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Transition {
        self.inner.step(action, obs)
    }
}

fn trained(cfg: &TrainConfig, seed: u64, steps: u64) -> Trainer<Pendulum> {
    let mut t = Trainer::new("pendulum", cfg, seed, vec![Pendulum::new(); cfg.n_envs]).unwrap();
    t.train(steps, &mut NoProgress).unwrap();
    t
}

#[test]
fn checkpoint_round_trip_resume_and_layout_refusal() {
    let mut cfg = small_config();
    cfg.normalize.observations = true;
    cfg.normalize.rewards = true;
    let trainer = trained(&cfg, 3, 1);
    let dir = tempfile::tempdir().unwrap();
    let path: PathBuf = dir.path().join("ck.safetensors");
    let ck = trainer.checkpoint().unwrap();
    ck.save(&path).unwrap();
    let back = Checkpoint::load(&path).unwrap();
    assert_eq!(back.params, ck.params);
    assert_eq!(back.obs_norm, ck.obs_norm);
    assert_eq!(back.ret_norm, ck.ret_norm);
    assert_eq!(back.adam, ck.adam);
    assert_eq!(back.steps_trained, 1024);
    assert_eq!(back.config_hash, cfg.hash());
    assert_eq!(back.observation, *Pendulum::new().observation_space());
    assert_eq!(back.policy, cfg.policy);

    // The header carries the documented metadata.
    let bytes = std::fs::read(&path).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let meta = meta.metadata().clone().unwrap();
    assert_eq!(meta["format"], "ac3mpc-ppo");
    assert_eq!(meta["format_version"], "1");
    assert_eq!(
        meta["observation_names"],
        r#"["cos_theta","sin_theta","theta_dot_radps"]"#
    );
    assert_eq!(meta["action_low"], "[-2.0]");
    assert_eq!(meta["steps_trained"], "1024");

    // The loaded policy acts exactly like the trainer's.
    let mut p1 = trainer.policy().unwrap();
    let mut p2 = back.policy().unwrap();
    let (mut a1, mut a2) = ([0.0f32], [0.0f32]);
    for k in 0..20 {
        let obs = [(k as f32).cos(), (k as f32).sin(), k as f32 * 0.3 - 3.0];
        p1.act(&obs, &mut a1);
        p2.act(&obs, &mut a2);
        assert_eq!(a1, a2);
    }

    // Resume continues the step count and the weights.
    let mut resumed = Trainer::resume(
        "pendulum",
        &cfg,
        3,
        vec![Pendulum::new(); cfg.n_envs],
        &back,
        &path,
    )
    .unwrap();
    assert_eq!(resumed.model().named_params().unwrap(), ck.params);
    resumed.train(1, &mut NoProgress).unwrap();
    assert_eq!(resumed.steps_trained(), 2048);

    // Another observation layout is refused, naming the file and the difference.
    let err = Trainer::resume(
        "pendulum",
        &cfg,
        3,
        vec![RenamedPendulum::new(); cfg.n_envs],
        &back,
        &path,
    )
    .err()
    .expect("layout mismatch refused");
    let msg = err.to_string();
    assert!(
        matches!(
            err,
            RlError::Checkpoint(CheckpointError::LayoutMismatch { .. })
        ),
        "{msg}"
    );
    assert!(
        msg.contains("ck.safetensors") && msg.contains("observation layout mismatch"),
        "{msg}"
    );
    assert!(
        msg.contains("omega_radps") && msg.contains("theta_dot_radps"),
        "{msg}"
    );

    // Another architecture is refused too.
    let mut wide = cfg.clone();
    wide.policy.hidden_sizes = vec![32];
    let err = Trainer::resume(
        "pendulum",
        &wide,
        3,
        vec![Pendulum::new(); cfg.n_envs],
        &back,
        &path,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(err.contains("network architecture mismatch"), "{err}");

    // The bytes are a function of the checkpoint (the header's map order is not left to a
    // per-process hash seed), so equal runs leave equal files.
    let bytes = ck.to_bytes().unwrap();
    for _ in 0..4 {
        assert_eq!(ck.to_bytes().unwrap(), bytes);
    }
    assert_eq!(std::fs::read(&path).unwrap(), bytes);
    assert_eq!(
        back.to_bytes().unwrap(),
        bytes,
        "a loaded checkpoint writes the same file"
    );

    // A file that is not a checkpoint: clear error with the file name.
    let junk = dir.path().join("junk.safetensors");
    std::fs::write(&junk, b"not safetensors").unwrap();
    let err = Checkpoint::load(&junk).unwrap_err().to_string();
    assert!(
        err.contains("junk.safetensors") && err.contains("not a valid"),
        "{err}"
    );
}

// ---------------------------------------------------------------- learning and determinism

#[test]
fn short_training_improves_the_evaluation_return() {
    // The shipped settings, with a constant learning rate: the shipped linear schedule would
    // anneal to zero within this short run.
    let mut cfg = shipped_config();
    cfg.lr_schedule = ac3mpc::rl::config::LrSchedule::Constant;
    let mut trainer = Trainer::new("pendulum", &cfg, 7, vec![Pendulum::new(); cfg.n_envs]).unwrap();
    let mut env = Pendulum::new();
    let before = evaluate(&mut trainer.policy().unwrap(), &mut env, 10, 7);
    trainer.train(40_000, &mut NoProgress).unwrap();
    let after = evaluate(&mut trainer.policy().unwrap(), &mut env, 10, 7);
    eprintln!("eval mean return: untrained {before:.1}, after 40k steps {after:.1}");
    assert!(
        after > before + 300.0,
        "eval return before {before:.1}, after {after:.1}"
    );
}

#[test]
fn training_is_bit_identical_for_the_same_seed() {
    let cfg = small_config();
    let bits = |t: &Trainer<Pendulum>| -> Vec<u32> {
        t.model()
            .named_params()
            .unwrap()
            .iter()
            .flat_map(|p| p.data.iter().map(|v| v.to_bits()))
            .collect()
    };
    let a = trained(&cfg, 11, 3000);
    let b = trained(&cfg, 11, 3000);
    assert_eq!(bits(&a), bits(&b));
    assert_eq!(a.episodes_csv(), b.episodes_csv());
    // A run split into two calls (as with intermediate checkpoints) is the same run.
    let mut split = Trainer::new("pendulum", &cfg, 11, vec![Pendulum::new(); cfg.n_envs]).unwrap();
    split.set_lr_horizon(0, 3072);
    split.train(1000, &mut NoProgress).unwrap();
    split.train(2000, &mut NoProgress).unwrap();
    assert_eq!(split.steps_trained(), 3072);
    assert_eq!(bits(&a), bits(&split));
    let c = trained(&cfg, 12, 3000);
    assert_ne!(bits(&a), bits(&c), "another seed gives other weights");
}

// ---------------------------------------------------------------- config and CLI

#[test]
fn config_errors_name_file_and_field() {
    let text =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/ppo.toml")).unwrap();
    let bad = text.replace("gamma = 0.9 ", "gamma = 1.5 ");
    let err = parse_str::<PpoFile>(&bad, Path::new("ppo.toml"), Format::Toml)
        .unwrap_err()
        .to_string();
    assert_eq!(
        err,
        "ppo.toml: pendulum.gamma = 1.5 is out of range: must be in [0, 1]"
    );
    let bad = text.replace("batch_size = 64 ", "batch_size = 99999 ");
    let err = parse_str::<PpoFile>(&bad, Path::new("ppo.toml"), Format::Toml)
        .unwrap_err()
        .to_string();
    assert!(
        err.starts_with("ppo.toml: pendulum.batch_size = 99999 is out of range"),
        "{err}"
    );
    let bad = text.replacen("activation = \"tanh\"", "activation = \"gelu\"", 1);
    let err = parse_str::<PpoFile>(&bad, Path::new("ppo.toml"), Format::Toml)
        .unwrap_err()
        .to_string();
    assert!(
        err.starts_with("ppo.toml: pendulum.policy.activation"),
        "{err}"
    );
    let bad = text.replace("n_epochs = 10 ", "n_epoch = 10 ");
    let err = parse_str::<PpoFile>(&bad, Path::new("ppo.toml"), Format::Toml)
        .unwrap_err()
        .to_string();
    assert!(err.contains("unknown field `n_epoch`"), "{err}");
}

#[test]
fn cli_train_prints_the_json_line_and_checks_arguments() {
    let exe = env!("CARGO_BIN_EXE_ac3");
    let dir = tempfile::tempdir().unwrap();
    let out = std::process::Command::new(exe)
        .args([
            "train", "--env", "pendulum", "--steps", "8192", "--seed", "2", "--json",
        ])
        .args(["--save-at", "1000,20000", "--out"])
        .arg(dir.path())
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8(out.stdout).unwrap();
    let last = stdout.lines().last().unwrap();
    assert!(
        last.starts_with(
            r#"{"env": "pendulum", "steps": 8192, "seed": 2, "final_eval_mean_return": "#
        ),
        "{last}"
    );
    let v: serde_json::Value = serde_json::from_str(last).unwrap();
    assert!(v["final_eval_mean_return"].as_f64().unwrap() < 0.0);
    assert!(v["steps_per_s"].as_f64().unwrap() > 0.0);
    assert!(dir.path().join("final.safetensors").exists());
    let csv = std::fs::read_to_string(dir.path().join("episodes.csv")).unwrap();
    assert!(csv.starts_with("steps,instance,episode_return,length\n") && csv.lines().count() > 10);
    // --save-at 1000 → after the first rollout (4096 steps); 20000 is beyond this run.
    assert!(dir.path().join("steps-4096.safetensors").exists());
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        4,
        "final, steps-4096, 2 CSV"
    );
    let curve = std::fs::read_to_string(dir.path().join("curve.csv")).unwrap();
    assert!(
        curve.starts_with("steps,mean_episode_return\n4096,"),
        "{curve}"
    );
    assert_eq!(curve.lines().count(), 3, "{curve}");

    // Resume from the written checkpoint.
    let ck = dir.path().join("final.safetensors");
    let out = std::process::Command::new(exe)
        .args([
            "train", "--env", "pendulum", "--steps", "10", "--json", "--out",
        ])
        .arg(dir.path())
        .arg("--resume")
        .arg(&ck)
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        String::from_utf8(out.stdout)
            .unwrap()
            .contains(r#""steps": 12288"#)
    );

    let out = std::process::Command::new(exe)
        .args(["train", "--controller", "ac3mpc", "--steps", "0"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(err.contains("--steps must be > 0"), "{err}");

    let out = std::process::Command::new(exe)
        .args(["train", "--env", "pendulum", "--steps", "100", "--resume"])
        .arg(dir.path().join("missing.safetensors"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(
        err.starts_with("ac3: error: ") && err.contains("missing.safetensors"),
        "{err}"
    );
}

#[test]
fn orthogonal_init_is_orthogonal() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for (out, inp) in [(64usize, 3usize), (3, 64), (64, 64)] {
        let w = policy::orthogonal(out, inp, 1.0, &mut rng);
        // The smaller Gram matrix is the identity.
        let (p, tall) = (out.min(inp), out >= inp);
        for a in 0..p {
            for b in 0..p {
                let dot: f32 = if tall {
                    (0..out).map(|o| w[o * inp + a] * w[o * inp + b]).sum()
                } else {
                    (0..inp).map(|i| w[a * inp + i] * w[b * inp + i]).sum()
                };
                let e = if a == b { 1.0 } else { 0.0 };
                assert!((dot - e).abs() < 1e-5, "{out}x{inp} ({a},{b}) = {dot}");
            }
        }
    }
}

// ---------------------------------------------------------------- allocation-free paths

mod counting_alloc {
    use std::alloc::{GlobalAlloc, Layout, System};
    use std::cell::Cell;

    thread_local! {
        static ALLOCS: Cell<u64> = const { Cell::new(0) };
    }

    /// Counts allocations per thread, so that tests running in parallel do not interfere.
    pub struct Counting;

    fn bump() {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
    }

    unsafe impl GlobalAlloc for Counting {
        unsafe fn alloc(&self, l: Layout) -> *mut u8 {
            bump();
            unsafe { System.alloc(l) }
        }
        unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
            bump();
            unsafe { System.alloc_zeroed(l) }
        }
        unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
            bump();
            unsafe { System.realloc(p, l, n) }
        }
        unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
            unsafe { System.dealloc(p, l) }
        }
    }

    /// Allocations made by `f` on this thread.
    pub fn allocations_in(f: impl FnOnce()) -> u64 {
        let before = ALLOCS.with(|c| c.get());
        f();
        ALLOCS.with(|c| c.get()) - before
    }
}

#[global_allocator]
static GLOBAL: counting_alloc::Counting = counting_alloc::Counting;

#[test]
fn real_time_and_rollout_paths_do_not_allocate() {
    use ac3mpc::rl::vec_env::VecEnv;
    use counting_alloc::allocations_in;
    let cfg = shipped_config();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let model = ActorCritic::new(3, 1, &cfg.policy, &mut rng).unwrap();
    let mut norm = ObsNormalizer::new(3, true, 10.0, 1e-8);
    norm.update(&[0.1, 0.2, 0.3, -0.1, 0.5, 2.0]);
    let mut policy = ac3mpc::rl::inference::Policy::new(
        model.to_policy_net().unwrap(),
        norm.clone(),
        Pendulum::new().action_space().clone(),
    )
    .unwrap();
    let mut net = model.to_policy_net().unwrap();
    let mut venv = VecEnv::new(vec![Pendulum::new(); 4], 1).unwrap();
    let mut actions = [0.0f32; 4];
    let mut a = [0.0f32];
    let mut normed = [0.0f32; 12];
    let n = allocations_in(|| {
        for k in 0..1000 {
            let obs = [(k as f32).cos(), (k as f32).sin(), 0.01 * k as f32];
            policy.act(&obs, &mut a);
            policy.act_sampled(&obs, &mut rng, &mut a);
            std::hint::black_box(policy.value(&obs));
            norm.update(venv.obs());
            norm.normalize(venv.obs(), &mut normed);
            for i in 0..4 {
                net.sample(
                    &normed[i * 3..(i + 1) * 3],
                    &mut rng,
                    &mut actions[i..i + 1],
                );
                std::hint::black_box(net.value(&normed[i * 3..(i + 1) * 3]));
            }
            venv.step(&actions); // crosses episode ends (auto-reset) five times
        }
    });
    assert_eq!(n, 0, "allocations on the per-step paths");
    // The counter does count.
    assert!(allocations_in(|| drop(std::hint::black_box(vec![1u8; 16]))) >= 1);
}

/// Regression: a run into a directory with a finished run replaced its `final.safetensors`
/// (Ctrl-C wrote the partial checkpoint under the same name). Now it is refused before
/// anything is trained or written.
#[test]
fn cli_train_never_overwrites_a_finished_run() {
    let exe = env!("CARGO_BIN_EXE_ac3");
    let dir = tempfile::tempdir().unwrap();
    let finished = dir.path().join("final.safetensors");
    std::fs::write(&finished, b"a finished run").unwrap();
    let out = std::process::Command::new(exe)
        .args(["train", "--env", "pendulum", "--steps", "10", "--out"])
        .arg(dir.path())
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("would be overwritten"), "{stderr}");
    assert!(stderr.contains("--resume"), "{stderr}");
    assert_eq!(std::fs::read(&finished).unwrap(), b"a finished run");
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
}
