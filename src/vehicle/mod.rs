//! The controller's vehicle model: kinematic bicycle f and augmented f_a, RK4 discretisation,
//! Jacobians.
//!
//! This is the *nominal* model the MPC predicts with (paper eq. 3), not the plant. The plant in
//! `crate::plant` has wheel spin, powertrain and terrain; the mismatch between the two is what
//! the learning agent compensates.
//!
//! State and input order is fixed everywhere in the crate:
//! `x = [s_x (m), s_y (m), yaw (rad), delta (rad), v (m/s), a_rl (unit command)]`,
//! `u = [a_mpc (unit command), omega (rad/s)]`. The vanilla model f is f_a with `a_rl = 0` and
//! `lambda = 0`, so one implementation serves both.

mod bicycle;
mod discrete;

pub use bicycle::{Bicycle, BicycleParams};
pub use discrete::{Rk4, StepSensitivity};

/// Number of states of the augmented model.
pub const NX: usize = 6;
/// Number of inputs.
pub const NU: usize = 2;

/// Index of `s_x` (m) in the state.
pub const SX: usize = 0;
/// Index of `s_y` (m) in the state.
pub const SY: usize = 1;
/// Index of the yaw angle (rad) in the state.
pub const YAW: usize = 2;
/// Index of the front steering angle `delta` (rad) in the state.
pub const DELTA: usize = 3;
/// Index of the speed `v` (m/s) in the state.
pub const V: usize = 4;
/// Index of the agent's compensation `a_rl` (unit command) in the state.
pub const A_RL: usize = 5;

/// Index of the MPC's longitudinal command `a_mpc` (unit command, [-1, 1]) in the input.
pub const A_MPC: usize = 0;
/// Index of the steering rate `omega` (rad/s) in the input.
pub const OMEGA: usize = 1;

/// A state vector in the fixed order above.
pub type State = [f64; NX];
/// An input vector in the fixed order above.
pub type Input = [f64; NU];
