//! Running mean and variance (observation and return normalisation), as SB3's `VecNormalize`.
//!
//! Statistics are merged with Chan et al.'s parallel update (a batch of `n` samples at a time,
//! numerically a generalised Welford), in `f64` so that millions of samples do not lose
//! precision. The statistics are part of the trained model: a policy is only meaningful with the
//! normaliser it was trained with, so checkpoints store them.

/// Running mean and variance of a vector quantity.
#[derive(Debug, Clone, PartialEq)]
pub struct RunningMeanStd {
    /// Per-coordinate mean.
    pub mean: Vec<f64>,
    /// Per-coordinate (population) variance.
    pub var: Vec<f64>,
    /// Number of samples merged (starts at a tiny `epsilon` so the first merge is well defined).
    pub count: f64,
}

impl RunningMeanStd {
    /// SB3's initial count: avoids a division by zero on the first update.
    pub const INITIAL_COUNT: f64 = 1e-4;

    /// Zero mean, unit variance, for `dim` coordinates.
    pub fn new(dim: usize) -> Self {
        Self {
            mean: vec![0.0; dim],
            var: vec![1.0; dim],
            count: Self::INITIAL_COUNT,
        }
    }

    /// Number of coordinates.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Merges a batch of `batch.len() / dim` samples (row-major). Allocation-free.
    pub fn update(&mut self, batch: &[f32]) {
        let d = self.dim();
        let n = batch.len() / d;
        if n == 0 {
            return;
        }
        let nf = n as f64;
        let total = self.count + nf;
        for j in 0..d {
            let mut s = 0.0;
            for r in 0..n {
                s += f64::from(batch[r * d + j]);
            }
            let bmean = s / nf;
            let mut ss = 0.0;
            for r in 0..n {
                let e = f64::from(batch[r * d + j]) - bmean;
                ss += e * e;
            }
            let bvar = ss / nf;
            let delta = bmean - self.mean[j];
            let m2 = self.var[j] * self.count + bvar * nf + delta * delta * self.count * nf / total;
            self.mean[j] += delta * nf / total;
            self.var[j] = m2 / total;
        }
        self.count = total;
    }
}

/// Observation normaliser: `clip((x − mean) / sqrt(var + ε), ±clip)`.
#[derive(Debug, Clone, PartialEq)]
pub struct ObsNormalizer {
    /// The statistics.
    pub stats: RunningMeanStd,
    /// Symmetric clip of normalised values (SB3 `clip_obs`, default 10).
    pub clip: f32,
    /// Variance regulariser (SB3 `epsilon`, default 1e-8).
    pub epsilon: f64,
    /// When false, [`ObsNormalizer::normalize`] copies the input (normalisation switched off).
    pub enabled: bool,
}

impl ObsNormalizer {
    /// A fresh normaliser for `dim` coordinates.
    pub fn new(dim: usize, enabled: bool, clip: f32, epsilon: f64) -> Self {
        Self {
            stats: RunningMeanStd::new(dim),
            clip,
            epsilon,
            enabled,
        }
    }

    /// Merges a batch of raw observations into the statistics (no-op when disabled).
    pub fn update(&mut self, batch: &[f32]) {
        if self.enabled {
            self.stats.update(batch);
        }
    }

    /// Normalises a batch of rows from `raw` into `out` (same length). Allocation-free.
    pub fn normalize(&self, raw: &[f32], out: &mut [f32]) {
        if !self.enabled {
            out.copy_from_slice(raw);
            return;
        }
        let d = self.stats.dim();
        for (i, (o, &x)) in out.iter_mut().zip(raw).enumerate() {
            let j = i % d;
            let z = (f64::from(x) - self.stats.mean[j]) / (self.stats.var[j] + self.epsilon).sqrt();
            *o = (z as f32).clamp(-self.clip, self.clip);
        }
    }
}

/// Reward scaling by the standard deviation of the discounted return, as SB3's `VecNormalize`
/// with `norm_reward=True`: r / sqrt(var(G) + ε), clipped. Keeps value targets near unit scale.
#[derive(Debug, Clone, PartialEq)]
pub struct RewardNormalizer {
    /// Statistics of the running discounted return.
    pub stats: RunningMeanStd,
    /// Per-instance running discounted return.
    pub returns: Vec<f64>,
    /// Discount of the running return (the PPO γ).
    pub gamma: f64,
    /// Symmetric clip of scaled rewards (SB3 `clip_reward`, default 10).
    pub clip: f32,
    /// Variance regulariser.
    pub epsilon: f64,
    scratch: Vec<f32>,
}

impl RewardNormalizer {
    /// A fresh normaliser for `n_envs` parallel instances.
    pub fn new(n_envs: usize, gamma: f64, clip: f32, epsilon: f64) -> Self {
        Self {
            stats: RunningMeanStd::new(1),
            returns: vec![0.0; n_envs],
            gamma,
            clip,
            epsilon,
            scratch: vec![0.0; n_envs],
        }
    }

    /// Updates the return statistics with one step's rewards of all instances (order of
    /// instances), then resets the running return of instances whose episode ended.
    pub fn update(&mut self, rewards: &[f32], dones: &[bool]) {
        for (i, &r) in rewards.iter().enumerate() {
            self.returns[i] = self.returns[i] * self.gamma + f64::from(r);
            self.scratch[i] = self.returns[i] as f32;
        }
        self.stats.update(&self.scratch[..rewards.len()]);
        for (ret, &d) in self.returns.iter_mut().zip(dones) {
            if d {
                *ret = 0.0;
            }
        }
    }

    /// The scaled reward.
    pub fn scale(&self, reward: f32) -> f32 {
        let s = (self.stats.var[0] + self.epsilon).sqrt();
        ((f64::from(reward) / s) as f32).clamp(-self.clip, self.clip)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batched_update_equals_two_pass_statistics() {
        let data: Vec<f32> = (0..40)
            .map(|i| ((i * 37) % 11) as f32 * 0.5 - 1.0)
            .collect();
        let mut rms = RunningMeanStd::new(2);
        for chunk in data.chunks(6) {
            rms.update(chunk);
        }
        for j in 0..2 {
            let col: Vec<f64> = data.iter().skip(j).step_by(2).map(|&x| x as f64).collect();
            let n = col.len() as f64;
            let m = col.iter().sum::<f64>() / n;
            let v = col.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n;
            // The initial pseudo-count of 1e-4 perturbs the result by O(1e-5).
            assert!((rms.mean[j] - m).abs() < 1e-5, "{} {m}", rms.mean[j]);
            assert!((rms.var[j] - v).abs() < 1e-4, "{} {v}", rms.var[j]);
        }
    }
}
