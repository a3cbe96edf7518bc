//! Several environment instances stepped in lockstep in one process, with auto-reset.
//!
//! Like SB3's `DummyVecEnv`: when an instance's episode ends, its last observation is kept in
//! [`VecEnv::terminal_obs`] (needed to bootstrap truncated episodes) and the instance is reset at
//! once, so [`VecEnv::obs`] always holds the observation the policy acts on next. Every buffer
//! is sized at construction; [`VecEnv::step`] does not allocate.

use super::env::{Env, Space, Transition};

/// Statistics of an episode that just finished.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeStats {
    /// Undiscounted sum of the raw rewards.
    pub episode_return: f64,
    /// Number of steps.
    pub length: u32,
}

/// The seed of episode `episode` of instance `instance`: a SplitMix64 mix of the base seed, so
/// that every instance and episode gets an independent, reproducible initial state.
pub fn episode_seed(base_seed: u64, instance: usize, episode: u64) -> u64 {
    let mut z = base_seed
        ^ (instance as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ episode.wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A vector of environments of one type.
#[derive(Debug)]
pub struct VecEnv<E: Env> {
    envs: Vec<E>,
    obs_dim: usize,
    act_dim: usize,
    base_seed: u64,
    episode_index: Vec<u64>,
    obs: Vec<f32>,
    terminal_obs: Vec<f32>,
    transitions: Vec<Transition>,
    finished: Vec<Option<EpisodeStats>>,
    running_return: Vec<f64>,
    running_len: Vec<u32>,
    action_buf: Vec<f32>,
}

impl<E: Env> VecEnv<E> {
    /// Wraps `envs` (at least one, all with the same spaces); episodes are seeded from
    /// `base_seed` with [`episode_seed`].
    pub fn new(envs: Vec<E>, base_seed: u64) -> super::Result<Self> {
        let first = envs
            .first()
            .ok_or_else(|| super::RlError::Invalid("VecEnv needs at least one env".into()))?;
        let (os, acts) = (
            first.observation_space().clone(),
            first.action_space().clone(),
        );
        if envs
            .iter()
            .any(|e| *e.observation_space() != os || *e.action_space() != acts)
        {
            return Err(super::RlError::Invalid(
                "VecEnv: all envs must share observation and action spaces".into(),
            ));
        }
        let n = envs.len();
        let (obs_dim, act_dim) = (os.dim(), acts.dim());
        let mut v = Self {
            envs,
            obs_dim,
            act_dim,
            base_seed,
            episode_index: vec![0; n],
            obs: vec![0.0; n * obs_dim],
            terminal_obs: vec![0.0; n * obs_dim],
            transitions: vec![
                Transition {
                    reward: 0.0,
                    terminated: false,
                    truncated: false
                };
                n
            ],
            finished: vec![None; n],
            running_return: vec![0.0; n],
            running_len: vec![0; n],
            action_buf: vec![0.0; act_dim],
        };
        v.reset();
        Ok(v)
    }

    /// Number of instances.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// Always false: a `VecEnv` has at least one instance.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// Observation space shared by the instances.
    pub fn observation_space(&self) -> &Space {
        self.envs[0].observation_space()
    }

    /// Action space shared by the instances.
    pub fn action_space(&self) -> &Space {
        self.envs[0].action_space()
    }

    /// Resets every instance, starting a new episode each.
    pub fn reset(&mut self) {
        for i in 0..self.envs.len() {
            self.reset_instance(i);
            self.finished[i] = None;
        }
    }

    fn reset_instance(&mut self, i: usize) {
        let seed = episode_seed(self.base_seed, i, self.episode_index[i]);
        self.episode_index[i] += 1;
        let d = self.obs_dim;
        self.envs[i].reset(seed, &mut self.obs[i * d..(i + 1) * d]);
        self.running_return[i] = 0.0;
        self.running_len[i] = 0;
    }

    /// Steps every instance with its row of `actions` (`len() × act_dim`, row-major), clipped
    /// into the action space first. Instances whose episode ended are reset.
    pub fn step(&mut self, actions: &[f32]) {
        let (d, a) = (self.obs_dim, self.act_dim);
        assert_eq!(
            actions.len(),
            self.envs.len() * a,
            "VecEnv::step: actions length"
        );
        for i in 0..self.envs.len() {
            self.action_buf
                .copy_from_slice(&actions[i * a..(i + 1) * a]);
            self.envs[i].action_space().clip(&mut self.action_buf);
            let obs = &mut self.obs[i * d..(i + 1) * d];
            let t = self.envs[i].step(&self.action_buf, obs);
            self.transitions[i] = t;
            self.running_return[i] += f64::from(t.reward);
            self.running_len[i] += 1;
            if t.done() {
                self.terminal_obs[i * d..(i + 1) * d].copy_from_slice(obs);
                self.finished[i] = Some(EpisodeStats {
                    episode_return: self.running_return[i],
                    length: self.running_len[i],
                });
                self.reset_instance(i);
            } else {
                self.finished[i] = None;
            }
        }
    }

    /// Current observations, `len() × obs_dim` row-major (after auto-reset).
    pub fn obs(&self) -> &[f32] {
        &self.obs
    }

    /// The transition of instance `i` in the last step.
    pub fn transition(&self, i: usize) -> Transition {
        self.transitions[i]
    }

    /// The last observation of the episode instance `i` just finished (valid when
    /// `transition(i).done()`).
    pub fn terminal_obs(&self, i: usize) -> &[f32] {
        &self.terminal_obs[i * self.obs_dim..(i + 1) * self.obs_dim]
    }

    /// The episode instance `i` finished in the last step, if any.
    pub fn finished_episode(&self, i: usize) -> Option<EpisodeStats> {
        self.finished[i]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rl::pendulum::Pendulum;

    #[test]
    fn auto_resets_and_keeps_terminal_obs() {
        let mut v = VecEnv::new(vec![Pendulum::new(), Pendulum::new()], 7).unwrap();
        let start: Vec<f32> = v.obs().to_vec();
        assert_ne!(start[..3], start[3..], "instances get different seeds");
        let mut last = [0.0; 6];
        for step in 1..=200 {
            last.copy_from_slice(v.obs());
            v.step(&[5.0, -5.0]);
            let done = step == 200;
            assert_eq!(v.transition(0).truncated, done);
            assert_eq!(v.finished_episode(1).is_some(), done);
        }
        let ep = v.finished_episode(0).unwrap();
        assert_eq!(ep.length, 200);
        assert!(ep.episode_return < 0.0);
        // The new episode starts from a fresh seeded state, not from the terminal one.
        assert_ne!(v.terminal_obs(0), &v.obs()[..3]);
    }

    #[test]
    fn same_seed_same_trajectory() {
        let run = || {
            let mut v = VecEnv::new(vec![Pendulum::new(); 3], 11).unwrap();
            for _ in 0..450 {
                v.step(&[0.5, 1.0, -2.0]);
            }
            v.obs().to_vec()
        };
        assert_eq!(run(), run());
    }
}
