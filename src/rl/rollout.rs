//! The rollout buffer and generalised advantage estimation.
//!
//! Layout: step-major, `index = t · n_envs + env`. `dones[t]` says whether the episode of that
//! instance ended *with* step `t` (terminated or truncated); GAE does not look past it. A
//! truncated episode is not a terminal state of the MDP, so its reward is bootstrapped before it
//! is stored, `r + γ·V(s_terminal)` ([`bootstrapped_reward`]), as SB3 does: that way GAE can cut
//! the trace at every episode end and still treat time limits correctly.

/// The reward to store for a step: `reward + γ·V(terminal obs)` when the episode was truncated
/// by a time limit, `reward` otherwise (after termination, or mid-episode).
pub fn bootstrapped_reward(reward: f32, truncated: bool, gamma: f32, terminal_value: f32) -> f32 {
    if truncated {
        reward + gamma * terminal_value
    } else {
        reward
    }
}

/// One rollout of `n_steps × n_envs` transitions, pre-allocated.
#[derive(Debug, Clone)]
pub struct RolloutBuffer {
    /// Steps per instance.
    pub n_steps: usize,
    /// Instances.
    pub n_envs: usize,
    /// Observation width.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// Normalised observations the policy acted on.
    pub obs: Vec<f32>,
    /// Sampled (unclipped) actions.
    pub actions: Vec<f32>,
    /// Log-probabilities of the actions when sampled.
    pub log_probs: Vec<f32>,
    /// Critic values when sampled.
    pub values: Vec<f32>,
    /// Stored rewards (scaled and bootstrapped as described in the module docs).
    pub rewards: Vec<f32>,
    /// Episode ended with this step.
    pub dones: Vec<bool>,
    /// GAE advantages (after [`RolloutBuffer::compute_gae`]).
    pub advantages: Vec<f32>,
    /// Value targets `advantages + values`.
    pub returns: Vec<f32>,
    pos: usize,
}

impl RolloutBuffer {
    /// An empty buffer.
    pub fn new(n_steps: usize, n_envs: usize, obs_dim: usize, act_dim: usize) -> Self {
        let n = n_steps * n_envs;
        Self {
            n_steps,
            n_envs,
            obs_dim,
            act_dim,
            obs: vec![0.0; n * obs_dim],
            actions: vec![0.0; n * act_dim],
            log_probs: vec![0.0; n],
            values: vec![0.0; n],
            rewards: vec![0.0; n],
            dones: vec![false; n],
            advantages: vec![0.0; n],
            returns: vec![0.0; n],
            pos: 0,
        }
    }

    /// Number of transitions a full buffer holds.
    pub fn capacity(&self) -> usize {
        self.n_steps * self.n_envs
    }

    /// Steps added since the last [`RolloutBuffer::clear`].
    pub fn filled(&self) -> usize {
        self.pos
    }

    /// Whether all `n_steps` have been added.
    pub fn is_full(&self) -> bool {
        self.pos == self.n_steps
    }

    /// Empties the buffer (keeps the memory).
    pub fn clear(&mut self) {
        self.pos = 0;
    }

    /// Mutable slices for step `pos` of all instances, to be filled in place:
    /// `(obs, actions, log_probs, values, rewards, dones)`.
    #[allow(clippy::type_complexity)]
    pub fn next_slot(
        &mut self,
    ) -> (
        &mut [f32],
        &mut [f32],
        &mut [f32],
        &mut [f32],
        &mut [f32],
        &mut [bool],
    ) {
        assert!(self.pos < self.n_steps, "rollout buffer is full");
        let (t, n) = (self.pos, self.n_envs);
        self.pos += 1;
        let r = t * n..(t + 1) * n;
        (
            &mut self.obs[t * n * self.obs_dim..(t + 1) * n * self.obs_dim],
            &mut self.actions[t * n * self.act_dim..(t + 1) * n * self.act_dim],
            &mut self.log_probs[r.clone()],
            &mut self.values[r.clone()],
            &mut self.rewards[r.clone()],
            &mut self.dones[r],
        )
    }

    /// GAE(γ, λ) over the full buffer; `last_values` are the critic's values of the observations
    /// after the last step (ignored for instances whose last step ended the episode).
    pub fn compute_gae(&mut self, last_values: &[f32], gamma: f32, lambda: f32) {
        let n = self.n_envs;
        for (e, &last_value) in last_values.iter().enumerate().take(n) {
            let mut gae = 0.0f32;
            for t in (0..self.pos).rev() {
                let i = t * n + e;
                let next_value = if t + 1 == self.pos {
                    last_value
                } else {
                    self.values[i + n]
                };
                let non_terminal = if self.dones[i] { 0.0 } else { 1.0 };
                let delta = self.rewards[i] + gamma * next_value * non_terminal - self.values[i];
                gae = delta + gamma * lambda * non_terminal * gae;
                self.advantages[i] = gae;
                self.returns[i] = gae + self.values[i];
            }
        }
    }
}
