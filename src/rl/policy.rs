//! The candle actor-critic: the trainable model, held as data in a `VarMap`.
//!
//! Actor: MLP from the normalised observation to the mean of a diagonal Gaussian, with a
//! state-independent log standard deviation (a free parameter vector, as SB3's `log_std`).
//! Critic: a separate MLP to one value. Parameters are named `actor.{k}.weight`,
//! `actor.{k}.bias`, `actor.log_std`, `critic.{k}.weight`, `critic.{k}.bias` (layer `k`, the last
//! being the head) and kept in one fixed order, which is the optimiser's and the checkpoint's.
//!
//! Initialisation does not use candle's initialisers (they draw from a global RNG): weights are
//! orthogonal (SB3's gains: √2 for hidden layers, 0.01 for the policy head, 1 for the value head)
//! or uniform ±1/√fan_in, drawn from the caller's seeded `ChaCha8Rng`; biases are zero.

use candle_core::{Device, Tensor, Var};
use candle_nn::VarMap;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::config::{Activation, PolicyConfig};
use super::inference::{DenseLayer, HALF_LN_2PI, Mlp, PolicyNet};
use super::{Result, RlError};

/// One named parameter as plain data: name, shape, row-major values.
#[derive(Debug, Clone, PartialEq)]
pub struct NamedParam {
    /// Parameter name (see the module docs).
    pub name: String,
    /// Shape (candle's: weights are `out × in`).
    pub shape: Vec<usize>,
    /// Values, row-major.
    pub data: Vec<f32>,
}

/// Orthogonal matrix `out × in` scaled by `gain` (torch's `orthogonal_`: rows orthonormal when
/// out ≤ in, columns when out ≥ in), by modified Gram-Schmidt on Gaussian vectors.
pub fn orthogonal(out: usize, inp: usize, gain: f32, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let (p, q) = (out.max(inp), out.min(inp));
    let mut vecs: Vec<Vec<f64>> = Vec::with_capacity(q);
    while vecs.len() < q {
        let mut v: Vec<f64> = (0..p).map(|_| rng.sample(StandardNormal)).collect();
        for u in &vecs {
            let d: f64 = v.iter().zip(u).map(|(a, b)| a * b).sum();
            v.iter_mut().zip(u).for_each(|(a, b)| *a -= d * b);
        }
        let n = v.iter().map(|a| a * a).sum::<f64>().sqrt();
        if n > 1e-8 {
            v.iter_mut().for_each(|a| *a /= n);
            vecs.push(v);
        }
    }
    let mut w = vec![0.0f32; out * inp];
    for o in 0..out {
        for i in 0..inp {
            let x = if out >= inp { vecs[i][o] } else { vecs[o][i] };
            w[o * inp + i] = gain * x as f32;
        }
    }
    w
}

struct Layer {
    weight: Tensor,
    bias: Tensor,
}

/// The trainable actor-critic.
pub struct ActorCritic {
    varmap: VarMap,
    params: Vec<(String, Var)>,
    actor: Vec<Layer>,
    critic: Vec<Layer>,
    log_std: Var,
    activation: Activation,
    obs_dim: usize,
    act_dim: usize,
    device: Device,
}

impl std::fmt::Debug for ActorCritic {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ActorCritic")
            .field("obs_dim", &self.obs_dim)
            .field("act_dim", &self.act_dim)
            .field(
                "params",
                &self.params.iter().map(|p| &p.0).collect::<Vec<_>>(),
            )
            .finish()
    }
}

impl ActorCritic {
    /// A freshly initialised model for `obs_dim → act_dim`, drawn from `rng`.
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        cfg: &PolicyConfig,
        rng: &mut ChaCha8Rng,
    ) -> Result<Self> {
        let device = Device::Cpu;
        let varmap = VarMap::new();
        let mut params = Vec::new();
        let mut make = |name: String, shape: Vec<usize>, data: Vec<f32>| -> Result<Var> {
            let t = Tensor::from_vec(data, shape, &device)?;
            let var = Var::from_tensor(&t)?;
            varmap
                .data()
                .lock()
                .map_err(|_| RlError::Invalid("varmap lock poisoned".into()))?
                .insert(name.clone(), var.clone());
            params.push((name, var.clone()));
            Ok(var)
        };
        let mut build = |prefix: &str, head_out: usize, head_gain: f32| -> Result<Vec<Layer>> {
            let mut widths = vec![obs_dim];
            widths.extend(&cfg.hidden_sizes);
            widths.push(head_out);
            let n = widths.len() - 1;
            let mut layers = Vec::with_capacity(n);
            for k in 0..n {
                let (inp, out) = (widths[k], widths[k + 1]);
                let gain = if k + 1 == n { head_gain } else { 2f32.sqrt() };
                let w = if cfg.ortho_init {
                    orthogonal(out, inp, gain, rng)
                } else {
                    let bound = 1.0 / (inp as f32).sqrt();
                    (0..out * inp)
                        .map(|_| rng.random_range(-bound..bound))
                        .collect()
                };
                let weight = make(format!("{prefix}.{k}.weight"), vec![out, inp], w)?;
                let bias = make(format!("{prefix}.{k}.bias"), vec![out], vec![0.0; out])?;
                layers.push(Layer {
                    weight: weight.as_tensor().clone(),
                    bias: bias.as_tensor().clone(),
                });
            }
            Ok(layers)
        };
        let actor = build("actor", act_dim, 0.01)?;
        let critic = build("critic", 1, 1.0)?;
        let log_std = make(
            "actor.log_std".into(),
            vec![act_dim],
            vec![cfg.log_std_init; act_dim],
        )?;
        // Keep the order actor layers, log_std, critic layers (construction pushed log_std last).
        let pos = params
            .iter()
            .position(|(n, _)| n == "actor.log_std")
            .expect("just inserted");
        let ls = params.remove(pos);
        let n_actor = 2 * actor.len();
        params.insert(n_actor, ls);
        Ok(Self {
            varmap,
            params,
            actor,
            critic,
            log_std,
            activation: cfg.activation,
            obs_dim,
            act_dim,
            device,
        })
    }

    /// The candle variables, by name (the model as data).
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// Parameters in their fixed order.
    pub fn vars(&self) -> &[(String, Var)] {
        &self.params
    }

    /// The device tensors live on (CPU).
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Action width.
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// The log-std parameter, shape `(act_dim)`.
    pub fn log_std(&self) -> &Tensor {
        self.log_std.as_tensor()
    }

    fn mlp(&self, layers: &[Layer], x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        let last = layers.len() - 1;
        for (k, l) in layers.iter().enumerate() {
            h = super::ops::linear(&h, &l.weight, &l.bias)?;
            if k != last {
                h = match self.activation {
                    Activation::Tanh => super::ops::fast_tanh(&h)?,
                    Activation::Relu => h.relu()?,
                };
            }
        }
        Ok(h)
    }

    /// Action means for a batch of normalised observations `(B, obs_dim)` → `(B, act_dim)`.
    pub fn actor_mean(&self, obs: &Tensor) -> Result<Tensor> {
        self.mlp(&self.actor, obs)
    }

    /// Values for a batch `(B, obs_dim)` → `(B)`.
    pub fn value(&self, obs: &Tensor) -> Result<Tensor> {
        Ok(self.mlp(&self.critic, obs)?.squeeze(1)?)
    }

    /// Log-probabilities `(B)` of `actions` `(B, act_dim)` under the Gaussian with `mean`.
    pub fn log_prob(&self, mean: &Tensor, actions: &Tensor) -> Result<Tensor> {
        let inv_std = self.log_std.as_tensor().neg()?.exp()?;
        let z = (actions - mean)?.broadcast_mul(&inv_std)?;
        let quad = (z.sqr()?.sum(1)? * -0.5)?;
        let norm =
            (self.log_std.as_tensor().sum_all()? + f64::from(HALF_LN_2PI) * self.act_dim as f64)?;
        Ok(quad.broadcast_sub(&norm)?)
    }

    /// Entropy of the Gaussian (the same for every state): Σ (½ + ½ln 2π + log σ).
    pub fn entropy(&self) -> Result<Tensor> {
        let c = (0.5 + f64::from(HALF_LN_2PI)) * self.act_dim as f64;
        Ok((self.log_std.as_tensor().sum_all()? + c)?)
    }

    /// Every parameter copied out as plain data, in the fixed order.
    pub fn named_params(&self) -> Result<Vec<NamedParam>> {
        self.params
            .iter()
            .map(|(name, var)| {
                Ok(NamedParam {
                    name: name.clone(),
                    shape: var.dims().to_vec(),
                    data: var.as_tensor().flatten_all()?.to_vec1::<f32>()?,
                })
            })
            .collect()
    }

    /// Overwrites every parameter from `params` (names and shapes must match exactly).
    pub fn load_params(&self, params: &[NamedParam]) -> Result<()> {
        if params.len() != self.params.len() {
            return Err(RlError::Invalid(format!(
                "expected {} parameters, got {}",
                self.params.len(),
                params.len()
            )));
        }
        for (p, (name, var)) in params.iter().zip(&self.params) {
            if &p.name != name || p.shape != var.dims() {
                return Err(RlError::Invalid(format!(
                    "parameter {name} {:?} does not match {} {:?}",
                    var.dims(),
                    p.name,
                    p.shape
                )));
            }
            var.set(&Tensor::from_slice(
                &p.data,
                p.shape.as_slice(),
                &self.device,
            )?)?;
        }
        Ok(())
    }

    /// Writes every parameter from one flat buffer in the fixed order (the optimiser's layout).
    pub fn set_flat(&self, flat: &[f32]) -> Result<()> {
        let mut off = 0;
        for (_, var) in &self.params {
            let n = var.elem_count();
            var.set(&Tensor::from_slice(
                &flat[off..off + n],
                var.dims(),
                &self.device,
            )?)?;
            off += n;
        }
        Ok(())
    }

    /// The allocation-free inference copy of the current weights.
    pub fn to_policy_net(&self) -> Result<PolicyNet> {
        policy_net_from_params(&self.named_params()?, self.activation)
    }
}

/// Builds the inference networks from named parameters (as saved in a checkpoint).
pub fn policy_net_from_params(params: &[NamedParam], activation: Activation) -> Result<PolicyNet> {
    let find = |name: &str| -> Result<&NamedParam> {
        params
            .iter()
            .find(|p| p.name == name)
            .ok_or_else(|| RlError::Invalid(format!("missing parameter {name}")))
    };
    let mlp = |prefix: &str| -> Result<Mlp> {
        let mut layers = Vec::new();
        for k in 0.. {
            let Ok(w) = find(&format!("{prefix}.{k}.weight")) else {
                break;
            };
            let b = find(&format!("{prefix}.{k}.bias"))?;
            if w.shape.len() != 2 {
                return Err(RlError::Invalid(format!("{}: not a matrix", w.name)));
            }
            layers.push(DenseLayer::from_out_in(
                &w.data, &b.data, w.shape[0], w.shape[1],
            )?);
        }
        Mlp::new(layers, activation)
    };
    PolicyNet::new(
        mlp("actor")?,
        mlp("critic")?,
        find("actor.log_std")?.data.clone(),
    )
}
