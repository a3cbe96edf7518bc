//! Pendulum-v1 with gymnasium's exact dynamics: the public benchmark PPO is validated on.
//!
//! State θ (rad, 0 = upright) and θ̇ (rad/s), torque u (N·m). Per step, with the state *before*
//! the update: cost = normalise(θ)² + 0.1·θ̇² + 0.001·u², then
//! θ̇' = clip(θ̇ + (3g/(2l)·sin θ + 3/(m l²)·u)·dt, ±8), θ' = θ + θ̇'·dt.
//! The observation is [cos θ, sin θ, θ̇]; episodes are truncated after 200 steps. Physics in
//! `f64` like gymnasium's numpy state, observation in `f32` like its observation space.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::env::{Env, Space, Transition};

/// Gravity (m/s²), as gymnasium's default `g = 10.0`.
pub const GRAVITY_MPS2: f64 = 10.0;
/// Pendulum mass (kg).
pub const MASS_KG: f64 = 1.0;
/// Pendulum length (m).
pub const LENGTH_M: f64 = 1.0;
/// Time step (s).
pub const DT_S: f64 = 0.05;
/// Angular speed limit (rad/s).
pub const MAX_SPEED_RADPS: f64 = 8.0;
/// Torque limit (N·m).
pub const MAX_TORQUE_NM: f64 = 2.0;
/// Episode length of gymnasium's registration (`max_episode_steps=200`).
pub const MAX_EPISODE_STEPS: u32 = 200;

/// gymnasium's `angle_normalize`: `((x + π) mod 2π) − π` with Python's non-negative modulo.
pub fn angle_normalize(x: f64) -> f64 {
    (x + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI
}

/// The Pendulum-v1 environment.
#[derive(Debug, Clone)]
pub struct Pendulum {
    theta_rad: f64,
    theta_dot_radps: f64,
    steps: u32,
    obs_space: Space,
    act_space: Space,
}

impl Default for Pendulum {
    fn default() -> Self {
        Self::new()
    }
}

impl Pendulum {
    /// A pendulum at rest, upright; call [`Env::reset`] before stepping.
    pub fn new() -> Self {
        let ms = MAX_SPEED_RADPS as f32;
        Self {
            theta_rad: 0.0,
            theta_dot_radps: 0.0,
            steps: 0,
            obs_space: Space::new(
                vec![
                    "cos_theta".into(),
                    "sin_theta".into(),
                    "theta_dot_radps".into(),
                ],
                vec![-1.0, -1.0, -ms],
                vec![1.0, 1.0, ms],
            )
            .expect("static bounds are valid"),
            act_space: Space::new(
                vec!["torque_nm".into()],
                vec![-MAX_TORQUE_NM as f32],
                vec![MAX_TORQUE_NM as f32],
            )
            .expect("static bounds are valid"),
        }
    }

    /// Puts the pendulum in a given state (for tests and scripted starts); resets the step count.
    pub fn set_state(&mut self, theta_rad: f64, theta_dot_radps: f64) {
        self.theta_rad = theta_rad;
        self.theta_dot_radps = theta_dot_radps;
        self.steps = 0;
    }

    /// The state (θ in rad, θ̇ in rad/s).
    pub fn state(&self) -> (f64, f64) {
        (self.theta_rad, self.theta_dot_radps)
    }

    /// Writes [cos θ, sin θ, θ̇] as `f32`.
    pub fn observe(&self, obs: &mut [f32]) {
        obs[0] = self.theta_rad.cos() as f32;
        obs[1] = self.theta_rad.sin() as f32;
        obs[2] = self.theta_dot_radps as f32;
    }
}

impl Env for Pendulum {
    fn observation_space(&self) -> &Space {
        &self.obs_space
    }

    fn action_space(&self) -> &Space {
        &self.act_space
    }

    /// θ ∈ U[−π, π], θ̇ ∈ U[−1, 1], as gymnasium (with ChaCha8 instead of numpy's PCG64).
    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let pi = std::f64::consts::PI;
        self.theta_rad = rng.random_range(-pi..=pi);
        self.theta_dot_radps = rng.random_range(-1.0..=1.0);
        self.steps = 0;
        self.observe(obs);
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Transition {
        let (th, thdot) = (self.theta_rad, self.theta_dot_radps);
        let u = f64::from(action[0]).clamp(-MAX_TORQUE_NM, MAX_TORQUE_NM);
        let cost = angle_normalize(th).powi(2) + 0.1 * thdot * thdot + 0.001 * u * u;
        let (g, m, l, dt) = (GRAVITY_MPS2, MASS_KG, LENGTH_M, DT_S);
        let newthdot = (thdot + (3.0 * g / (2.0 * l) * th.sin() + 3.0 / (m * l * l) * u) * dt)
            .clamp(-MAX_SPEED_RADPS, MAX_SPEED_RADPS);
        self.theta_rad = th + newthdot * dt;
        self.theta_dot_radps = newthdot;
        self.steps += 1;
        self.observe(obs);
        Transition {
            reward: -cost as f32,
            terminated: false,
            truncated: self.steps >= MAX_EPISODE_STEPS,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn angle_normalize_matches_python_modulo() {
        use std::f64::consts::PI;
        assert!((angle_normalize(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-12);
        assert!((angle_normalize(-3.0 * PI / 2.0) - PI / 2.0).abs() < 1e-12);
        assert_eq!(angle_normalize(0.5), 0.5);
    }

    #[test]
    fn reset_draws_inside_gymnasium_bounds_and_is_seeded() {
        let mut a = Pendulum::new();
        let mut b = Pendulum::new();
        let (mut oa, mut ob) = ([0.0f32; 3], [0.0f32; 3]);
        for seed in 0..50 {
            a.reset(seed, &mut oa);
            b.reset(seed, &mut ob);
            assert_eq!(oa, ob);
            let (th, thd) = a.state();
            assert!(th.abs() <= std::f64::consts::PI && thd.abs() <= 1.0);
        }
    }

    #[test]
    fn truncates_after_200_steps_never_terminates() {
        let mut p = Pendulum::new();
        let mut o = [0.0f32; 3];
        p.reset(3, &mut o);
        for i in 1..=200 {
            let t = p.step(&[0.3], &mut o);
            assert!(!t.terminated);
            assert_eq!(t.truncated, i == 200);
        }
    }
}
