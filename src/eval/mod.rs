//! Evaluation: scenarios, the paper's tracking metrics and the trajectory hash that proves two
//! runs equal.

pub mod figures;
pub mod metrics;
pub mod scenario;
pub mod trajectory_hash;
