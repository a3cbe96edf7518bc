//! The environment interface, in the spirit of gymnasium's `Env`.
//!
//! Every call writes into caller-owned buffers instead of returning vectors, so that stepping an
//! environment in the training loop or the real-time loop never allocates.

/// A box space: one named, bounded coordinate per dimension (gymnasium's `Box`).
///
/// The names are the *layout* of the vector: checkpoints record them and refuse to load into an
/// environment whose layout differs.
#[derive(Debug, Clone, PartialEq)]
pub struct Space {
    /// Name of each coordinate, with its unit (`theta_dot_radps`).
    pub names: Vec<String>,
    /// Lower bound of each coordinate.
    pub low: Vec<f32>,
    /// Upper bound of each coordinate.
    pub high: Vec<f32>,
}

impl Space {
    /// A box with the given names and bounds; `None` if the lengths differ, the space is empty or
    /// a lower bound exceeds its upper bound.
    pub fn new(names: Vec<String>, low: Vec<f32>, high: Vec<f32>) -> Option<Self> {
        let ok = !names.is_empty()
            && names.len() == low.len()
            && low.len() == high.len()
            && low.iter().zip(&high).all(|(l, h)| l <= h);
        ok.then_some(Self { names, low, high })
    }

    /// Number of coordinates.
    pub fn dim(&self) -> usize {
        self.low.len()
    }

    /// Clips `x` into the box in place (NaN becomes the lower bound, so the env never sees it).
    pub fn clip(&self, x: &mut [f32]) {
        for ((v, &lo), &hi) in x.iter_mut().zip(&self.low).zip(&self.high) {
            *v = if v.is_nan() { lo } else { v.clamp(lo, hi) };
        }
    }

    /// Whether every coordinate of `x` lies inside the box.
    pub fn contains(&self, x: &[f32]) -> bool {
        x.len() == self.dim()
            && x.iter()
                .zip(&self.low)
                .zip(&self.high)
                .all(|((v, lo), hi)| v >= lo && v <= hi)
    }
}

/// The outcome of one [`Env::step`], besides the observation written into the caller's buffer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transition {
    /// Reward of the transition.
    pub reward: f32,
    /// The episode reached a terminal state of the MDP (no bootstrapping past it).
    pub terminated: bool,
    /// The episode was cut short by a time limit (the value of the last state is bootstrapped).
    pub truncated: bool,
}

impl Transition {
    /// Whether the episode is over for either reason.
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// A reinforcement-learning environment.
///
/// Contract: after `reset` or a `step` that returned `done()`, the next call is `reset`. The
/// environment applies the time limit itself (reported as `truncated`). Actions passed to `step`
/// are already clipped into [`Env::action_space`] by the caller (the SB3 convention: the policy's
/// Gaussian is unbounded, the environment is not).
pub trait Env {
    /// Bounds and layout of observations.
    fn observation_space(&self) -> &Space;
    /// Bounds and layout of actions.
    fn action_space(&self) -> &Space;
    /// Starts an episode from a state drawn with `seed` and writes the first observation.
    fn reset(&mut self, seed: u64, obs: &mut [f32]);
    /// Applies `action` for one step and writes the next observation.
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Transition;
}
