//! The allocation-free forward pass used for rollouts and by the real-time loop.
//!
//! At load the weights are copied out of candle into plain `Vec<f32>` arrays, stored transposed
//! (`in × out`) so that each layer is a sequence of `axpy`s over the output vector, which the
//! compiler vectorises without reassociating sums. Scratch buffers are sized at construction;
//! [`Mlp::forward`], [`PolicyNet::mean`], [`PolicyNet::value`], [`PolicyNet::sample`] and
//! [`Policy::act`] never allocate and run a fixed number of iterations.

use rand::Rng;
use rand_distr::StandardNormal;

use super::config::Activation;
use super::env::Space;
use super::normalizer::ObsNormalizer;
use super::{Result, RlError};

/// `0.5·ln(2π)`, the per-dimension constant of the Gaussian log-density.
pub const HALF_LN_2PI: f32 = 0.918_938_5;

/// One dense layer, `y = W x + b`, with `W` kept transposed.
#[derive(Debug, Clone, PartialEq)]
pub struct DenseLayer {
    /// Weights, `n_in × n_out` row-major (the transpose of candle's `out × in`).
    pub w_t: Vec<f32>,
    /// Bias, `n_out`.
    pub b: Vec<f32>,
    /// Input width.
    pub n_in: usize,
    /// Output width.
    pub n_out: usize,
}

impl DenseLayer {
    /// From candle's layout: `weight` is `n_out × n_in` row-major.
    pub fn from_out_in(weight: &[f32], bias: &[f32], n_out: usize, n_in: usize) -> Result<Self> {
        if weight.len() != n_out * n_in || bias.len() != n_out {
            return Err(RlError::Invalid(format!(
                "dense layer: weight {} / bias {} values for {n_out}x{n_in}",
                weight.len(),
                bias.len()
            )));
        }
        let mut w_t = vec![0.0; n_in * n_out];
        for o in 0..n_out {
            for i in 0..n_in {
                w_t[i * n_out + o] = weight[o * n_in + i];
            }
        }
        Ok(Self {
            w_t,
            b: bias.to_vec(),
            n_in,
            n_out,
        })
    }

    #[inline]
    fn forward(&self, x: &[f32], y: &mut [f32]) {
        let y = &mut y[..self.n_out];
        y.copy_from_slice(&self.b);
        for (row, &xi) in self.w_t.chunks_exact(self.n_out).zip(&x[..self.n_in]) {
            for (yo, &w) in y.iter_mut().zip(row) {
                *yo += w * xi;
            }
        }
    }
}

/// A multi-layer perceptron: activation after every layer but the last.
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<DenseLayer>,
    activation: Activation,
    buf_a: Vec<f32>,
    buf_b: Vec<f32>,
}

impl Mlp {
    /// Chains `layers` (consecutive widths must match).
    pub fn new(layers: Vec<DenseLayer>, activation: Activation) -> Result<Self> {
        if layers.is_empty() || layers.windows(2).any(|w| w[0].n_out != w[1].n_in) {
            return Err(RlError::Invalid(
                "mlp: empty or mismatched layer widths".into(),
            ));
        }
        let width = layers.iter().map(|l| l.n_out).max().unwrap_or(1);
        Ok(Self {
            layers,
            activation,
            buf_a: vec![0.0; width],
            buf_b: vec![0.0; width],
        })
    }

    /// Input width.
    pub fn n_in(&self) -> usize {
        self.layers[0].n_in
    }

    /// Output width.
    pub fn n_out(&self) -> usize {
        self.layers[self.layers.len() - 1].n_out
    }

    /// The layers.
    pub fn layers(&self) -> &[DenseLayer] {
        &self.layers
    }

    /// Forward pass of one input vector into `out` (`n_out()` values).
    pub fn forward(&mut self, x: &[f32], out: &mut [f32]) {
        let Self {
            layers,
            activation,
            buf_a,
            buf_b,
        } = self;
        let last = layers.len() - 1;
        for (k, layer) in layers.iter().enumerate() {
            let (src, dst): (&[f32], &mut [f32]) = match (k == 0, k % 2 == 0) {
                (true, _) => (x, &mut buf_a[..]),
                (false, true) => (&buf_b[..], &mut buf_a[..]),
                (false, false) => (&buf_a[..], &mut buf_b[..]),
            };
            if k == last {
                layer.forward(src, out);
            } else {
                layer.forward(src, dst);
                let d = &mut dst[..layer.n_out];
                match activation {
                    Activation::Tanh => d.iter_mut().for_each(|v| *v = super::ops::tanh_f32(*v)),
                    Activation::Relu => d.iter_mut().for_each(|v| *v = v.max(0.0)),
                }
            }
        }
    }
}

/// Actor and critic as plain arrays: a diagonal Gaussian policy with state-independent log-std.
#[derive(Debug, Clone)]
pub struct PolicyNet {
    /// Actor MLP: normalised observation → action mean.
    pub actor: Mlp,
    /// Critic MLP: normalised observation → value (1 output).
    pub critic: Mlp,
    /// Log standard deviation per action dimension.
    pub log_std: Vec<f32>,
    std: Vec<f32>,
    log_std_sum: f32,
    value_buf: [f32; 1],
}

impl PolicyNet {
    /// Assembles the networks; checks that their widths agree.
    pub fn new(actor: Mlp, critic: Mlp, log_std: Vec<f32>) -> Result<Self> {
        if actor.n_in() != critic.n_in() || critic.n_out() != 1 || actor.n_out() != log_std.len() {
            return Err(RlError::Invalid(
                "policy net: actor/critic/log_std widths do not agree".into(),
            ));
        }
        let std = log_std.iter().map(|l| l.exp()).collect();
        let log_std_sum = log_std.iter().sum();
        Ok(Self {
            actor,
            critic,
            log_std,
            std,
            log_std_sum,
            value_buf: [0.0],
        })
    }

    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.actor.n_in()
    }

    /// Action width.
    pub fn act_dim(&self) -> usize {
        self.actor.n_out()
    }

    /// The mean action (the deterministic policy) for a normalised observation.
    pub fn mean(&mut self, obs: &[f32], mean: &mut [f32]) {
        self.actor.forward(obs, mean);
    }

    /// The value estimate of a normalised observation.
    pub fn value(&mut self, obs: &[f32]) -> f32 {
        self.critic.forward(obs, &mut self.value_buf);
        self.value_buf[0]
    }

    /// Samples `action = mean + std·ε`, ε ~ N(0, I) drawn from `rng`, and returns its
    /// log-probability. The action is not clipped (the env side clips).
    pub fn sample<R: Rng>(&mut self, obs: &[f32], rng: &mut R, action: &mut [f32]) -> f32 {
        self.actor.forward(obs, action);
        let mut sq = 0.0f32;
        for (a, &s) in action.iter_mut().zip(&self.std) {
            let eps: f32 = rng.sample(StandardNormal);
            *a += s * eps;
            sq += eps * eps;
        }
        -0.5 * sq - self.log_std_sum - HALF_LN_2PI * self.std.len() as f32
    }
}

/// A deployable policy: frozen observation normaliser + networks + action bounds.
#[derive(Debug, Clone)]
pub struct Policy {
    /// The networks.
    pub net: PolicyNet,
    /// The normaliser the policy was trained with (frozen: never updated here).
    pub normalizer: ObsNormalizer,
    /// Bounds the actions are clipped to.
    pub action_space: Space,
    norm_obs: Vec<f32>,
}

impl Policy {
    /// Assembles a policy; checks the widths.
    pub fn new(net: PolicyNet, normalizer: ObsNormalizer, action_space: Space) -> Result<Self> {
        if normalizer.stats.dim() != net.obs_dim() || action_space.dim() != net.act_dim() {
            return Err(RlError::Invalid(
                "policy: normaliser or action space width does not match the networks".into(),
            ));
        }
        let norm_obs = vec![0.0; net.obs_dim()];
        Ok(Self {
            net,
            normalizer,
            action_space,
            norm_obs,
        })
    }

    /// The deterministic action (Gaussian mean, clipped to the bounds) for a raw observation.
    pub fn act(&mut self, obs: &[f32], action: &mut [f32]) {
        self.normalizer.normalize(obs, &mut self.norm_obs);
        self.net.mean(&self.norm_obs, action);
        self.action_space.clip(action);
    }

    /// A sampled action (clipped to the bounds) for a raw observation.
    pub fn act_sampled<R: Rng>(&mut self, obs: &[f32], rng: &mut R, action: &mut [f32]) {
        self.normalizer.normalize(obs, &mut self.norm_obs);
        self.net.sample(&self.norm_obs, rng, action);
        self.action_space.clip(action);
    }

    /// The critic's value of a raw observation.
    pub fn value(&mut self, obs: &[f32]) -> f32 {
        self.normalizer.normalize(obs, &mut self.norm_obs);
        self.net.value(&self.norm_obs)
    }
}
