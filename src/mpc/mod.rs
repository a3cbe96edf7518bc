//! Nonlinear MPC of AC³MPC (paper eq. 4): the vanilla and the cooperative (augmented) OCP,
//! solved by real-time iteration (prepare / feedback) or full SQP; the RTI QP by clarabel or by
//! a warm-started dual active-set solver ([`backend`]), every SQP QP by clarabel.
//!
//! ```no_run
//! use ac3mpc::mpc::{Mpc, MpcSettings, OcpKind, References};
//! let settings = MpcSettings::load("configs/mpc.toml".as_ref())?;
//! let mut mpc = Mpc::new(&settings, OcpKind::Cooperative)?;
//! let refs = References::constant(settings.horizon, 5.0);
//! let x0 = [0.0, 0.0, 0.0, 0.0, 3.0, 0.1]; // [s_x, s_y, yaw, delta, v, a_rl]
//! mpc.reset_guess(&x0, 0.0);
//! mpc.prepare(&refs)?;                  // before the state arrives
//! let plan = mpc.feedback(&x0, 0.0);    // x0 and the agent's λ
//! println!("{:?} {:?}", plan.status, plan.u0);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod active_set;
pub mod backend;
pub mod comparison;
pub mod condensed;
pub mod ocp;
pub mod qp;
pub mod settings;
pub mod solver;

pub use condensed::{CondensedLayout, CondensedQp};
pub use ocp::{Layout, Ocp, OcpKind, References, StraightPath};
pub use qp::QpData;
pub use settings::{
    Bounds, Formulation, MpcSettings, MpcSettingsBuilder, QpBackendKind, SolveMode, SolverSettings,
};
pub use solver::{
    BackendCounters, Mpc, MpcError, MpcQp, QpFailure, Solution, SolveStatus,
    process_active_set_counts,
};
