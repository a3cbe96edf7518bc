//! The paper's four controllers (MPC, AC, AC²MPC, AC³MPC): their rewards and, later, their
//! observations and steps.

pub mod reward;
