//! The PPO update: clipped surrogate, optional value clipping, entropy bonus, Adam with global
//! gradient-norm clipping, minibatches and epochs, per-minibatch advantage normalisation.
//!
//! candle computes the loss and its gradients. The optimiser works on one flat `f32` copy of the
//! parameters: the gradients are read out once per minibatch, the global norm is computed over
//! all of them (torch's `clip_grad_norm_`), Adam (torch's formulation, as SB3 uses) updates the
//! flat copy, and the variables are overwritten from it. This costs a few tensor copies instead
//! of a dozen tensor ops per parameter in candle's `AdamW`, which dominates for small networks.

use candle_core::Tensor;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use super::Result;
use super::config::TrainConfig;
use super::policy::ActorCritic;
use super::rollout::RolloutBuffer;

/// Adam moments over a flat parameter vector.
#[derive(Debug, Clone, PartialEq)]
pub struct Adam {
    /// First moments.
    pub m: Vec<f32>,
    /// Second moments.
    pub v: Vec<f32>,
    /// Steps taken (for bias correction).
    pub t: u64,
    /// β1.
    pub beta1: f64,
    /// β2.
    pub beta2: f64,
    /// ε.
    pub eps: f64,
}

impl Adam {
    /// Zero moments for `n` parameters.
    pub fn new(n: usize, beta1: f64, beta2: f64, eps: f64) -> Self {
        Self {
            m: vec![0.0; n],
            v: vec![0.0; n],
            t: 0,
            beta1,
            beta2,
            eps,
        }
    }

    /// One step of torch's Adam (no weight decay) on `params` with `grads`.
    pub fn step(&mut self, params: &mut [f32], grads: &[f32], lr: f64) {
        self.t += 1;
        let bc1 = 1.0 - self.beta1.powi(self.t as i32);
        let bc2 = 1.0 - self.beta2.powi(self.t as i32);
        let step_size = (lr / bc1) as f32;
        let inv_sqrt_bc2 = (1.0 / bc2.sqrt()) as f32;
        let (b1, b2, eps) = (self.beta1 as f32, self.beta2 as f32, self.eps as f32);
        for (((p, &g), m), v) in params
            .iter_mut()
            .zip(grads)
            .zip(self.m.iter_mut())
            .zip(self.v.iter_mut())
        {
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * g * g;
            let denom = v.sqrt() * inv_sqrt_bc2 + eps;
            *p -= step_size * *m / denom;
        }
    }
}

/// Scales `grads` in place so that their global L2 norm is at most `max_norm` (torch's
/// `clip_grad_norm_`, with its 1e-6 guard); returns the norm before clipping.
pub fn clip_grad_norm(grads: &mut [f32], max_norm: f64) -> f64 {
    let norm = grads
        .iter()
        .map(|&g| f64::from(g) * f64::from(g))
        .sum::<f64>()
        .sqrt();
    let coef = max_norm / (norm + 1e-6);
    if coef < 1.0 {
        let c = coef as f32;
        grads.iter_mut().for_each(|g| *g *= c);
    }
    norm
}

/// Averages over the last update phase, for progress output.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct UpdateStats {
    /// Clipped surrogate loss.
    pub policy_loss: f64,
    /// Value loss (MSE).
    pub value_loss: f64,
    /// Policy entropy.
    pub entropy: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Minibatch updates done.
    pub n_updates: usize,
}

/// The PPO optimiser state and its pre-sized minibatch buffers.
#[derive(Debug)]
pub struct Ppo {
    cfg: TrainConfig,
    /// Adam state (saved in checkpoints to resume).
    pub adam: Adam,
    params: Vec<f32>,
    grads: Vec<f32>,
    perm: Vec<usize>,
    mb_obs: Vec<f32>,
    mb_act: Vec<f32>,
    mb_logp: Vec<f32>,
    mb_adv: Vec<f32>,
    mb_ret: Vec<f32>,
    mb_val: Vec<f32>,
}

impl Ppo {
    /// Optimiser state for `model` with the hyper-parameters of `cfg`.
    pub fn new(model: &ActorCritic, cfg: &TrainConfig) -> Result<Self> {
        let params: Vec<f32> = model
            .named_params()?
            .into_iter()
            .flat_map(|p| p.data)
            .collect();
        let n = params.len();
        let b = cfg.batch_size;
        Ok(Self {
            cfg: cfg.clone(),
            adam: Adam::new(n, cfg.adam_beta1, cfg.adam_beta2, cfg.adam_eps),
            grads: vec![0.0; n],
            params,
            perm: (0..cfg.rollout_steps()).collect(),
            mb_obs: vec![0.0; b * model.obs_dim()],
            mb_act: vec![0.0; b * model.act_dim()],
            mb_logp: vec![0.0; b],
            mb_adv: vec![0.0; b],
            mb_ret: vec![0.0; b],
            mb_val: vec![0.0; b],
        })
    }

    /// Re-reads the flat parameter copy from the model (after loading a checkpoint).
    pub fn sync_from(&mut self, model: &ActorCritic) -> Result<()> {
        self.params = model
            .named_params()?
            .into_iter()
            .flat_map(|p| p.data)
            .collect();
        Ok(())
    }

    /// `n_epochs` passes over `buf` in shuffled minibatches, at learning rate `lr`.
    pub fn update(
        &mut self,
        model: &ActorCritic,
        buf: &RolloutBuffer,
        lr: f64,
        rng: &mut ChaCha8Rng,
    ) -> Result<UpdateStats> {
        let n = buf.capacity();
        let (od, ad) = (buf.obs_dim, buf.act_dim);
        let mut stats = UpdateStats::default();
        for _ in 0..self.cfg.n_epochs {
            self.perm.shuffle(rng);
            let mut start = 0;
            while start < n {
                let b = self.cfg.batch_size.min(n - start);
                for (k, &i) in self.perm[start..start + b].iter().enumerate() {
                    self.mb_obs[k * od..(k + 1) * od]
                        .copy_from_slice(&buf.obs[i * od..(i + 1) * od]);
                    self.mb_act[k * ad..(k + 1) * ad]
                        .copy_from_slice(&buf.actions[i * ad..(i + 1) * ad]);
                    self.mb_logp[k] = buf.log_probs[i];
                    self.mb_adv[k] = buf.advantages[i];
                    self.mb_ret[k] = buf.returns[i];
                    self.mb_val[k] = buf.values[i];
                }
                if self.cfg.normalize_advantage && b > 1 {
                    normalize(&mut self.mb_adv[..b]);
                }
                let (pl, vl, ent, gn) = self.minibatch(model, b, lr)?;
                stats.grad_norm += gn;
                stats.policy_loss += pl;
                stats.value_loss += vl;
                stats.entropy += ent;
                stats.n_updates += 1;
                start += b;
            }
        }
        let k = stats.n_updates.max(1) as f64;
        stats.policy_loss /= k;
        stats.value_loss /= k;
        stats.entropy /= k;
        stats.grad_norm /= k;
        Ok(stats)
    }

    fn minibatch(
        &mut self,
        model: &ActorCritic,
        b: usize,
        lr: f64,
    ) -> Result<(f64, f64, f64, f64)> {
        let dev = model.device();
        let (od, ad) = (model.obs_dim(), model.act_dim());
        let obs = Tensor::from_slice(&self.mb_obs[..b * od], (b, od), dev)?;
        let act = Tensor::from_slice(&self.mb_act[..b * ad], (b, ad), dev)?;
        let old_logp = Tensor::from_slice(&self.mb_logp[..b], b, dev)?;
        let adv = Tensor::from_slice(&self.mb_adv[..b], b, dev)?;
        let ret = Tensor::from_slice(&self.mb_ret[..b], b, dev)?;

        let mean = model.actor_mean(&obs)?;
        let logp = model.log_prob(&mean, &act)?;
        let ratio = (logp - old_logp)?.exp()?;
        let clip = self.cfg.clip_range;
        let s1 = (&ratio * &adv)?;
        let s2 = (ratio.clamp(1.0 - clip, 1.0 + clip)? * &adv)?;
        let policy_loss = s1.minimum(&s2)?.mean_all()?.neg()?;

        let values = model.value(&obs)?;
        let values_pred = match self.cfg.clip_range_vf {
            None => values,
            Some(cv) => {
                let old = Tensor::from_slice(&self.mb_val[..b], b, dev)?;
                (&old + (values - &old)?.clamp(-cv, cv)?)?
            }
        };
        let value_loss = (ret - values_pred)?.sqr()?.mean_all()?;
        let entropy = model.entropy()?;
        let loss = ((&policy_loss + (&value_loss * self.cfg.vf_coef)?)?
            - (&entropy * self.cfg.ent_coef)?)?;

        let grads = loss.backward()?;
        let mut off = 0;
        for (_, var) in model.vars() {
            let n = var.elem_count();
            match grads.get(var.as_tensor()) {
                Some(g) => {
                    let g = g.flatten_all()?;
                    let g = g.to_vec1::<f32>()?;
                    self.grads[off..off + n].copy_from_slice(&g);
                }
                None => self.grads[off..off + n].fill(0.0),
            }
            off += n;
        }
        let grad_norm = clip_grad_norm(&mut self.grads, self.cfg.max_grad_norm);
        self.adam.step(&mut self.params, &self.grads, lr);
        model.set_flat(&self.params)?;
        Ok((
            f64::from(policy_loss.to_scalar::<f32>()?),
            f64::from(value_loss.to_scalar::<f32>()?),
            f64::from(entropy.to_scalar::<f32>()?),
            grad_norm,
        ))
    }
}

/// `(x − mean) / (std + 1e-8)` in place, as SB3 (torch's sample std, n − 1).
fn normalize(x: &mut [f32]) {
    let n = x.len() as f64;
    let mean = x.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
    let var = x
        .iter()
        .map(|&v| (f64::from(v) - mean).powi(2))
        .sum::<f64>()
        / (n - 1.0);
    let std = var.sqrt();
    x.iter_mut()
        .for_each(|v| *v = ((f64::from(*v) - mean) / (std + 1e-8)) as f32);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grad_norm_clipping_scales_to_the_bound() {
        let mut g = vec![3.0, 4.0];
        let n = clip_grad_norm(&mut g, 1.0);
        assert!((n - 5.0).abs() < 1e-9);
        assert!((g[0] - 0.6).abs() < 1e-5 && (g[1] - 0.8).abs() < 1e-5);
        let mut small = vec![0.1, 0.1];
        clip_grad_norm(&mut small, 1.0);
        assert_eq!(small, vec![0.1, 0.1]);
    }

    #[test]
    fn adam_first_step_moves_by_lr_against_the_gradient_sign() {
        let mut a = Adam::new(2, 0.9, 0.999, 1e-8);
        let mut p = vec![1.0, 1.0];
        a.step(&mut p, &[0.5, -2.0], 0.01);
        assert!(
            (p[0] - 0.99).abs() < 1e-6 && (p[1] - 1.01).abs() < 1e-6,
            "{p:?}"
        );
    }
}
