//! The MPC's side of a control step: the measured state plus the agent's a_rl and λ in, the
//! plan out. The same code runs in-process (training, `ac3 eval`) and in the `ac3-mpc` service.

use crate::control::kind::ControllerKind;
use crate::mpc::{Mpc, MpcError, MpcSettings, OcpKind, References, Solution, SolveMode};
use crate::vehicle::{NX, State};

/// Measured kinematic state `[s_x, s_y, yaw, delta, v]` (the first five entries of the MPC's
/// state; the sixth, a_rl, comes from the agent).
pub type MeasuredState = [f64; NX - 1];

/// The MPC of one controller, with its reference buffer.
#[derive(Debug)]
pub struct MpcStage {
    mpc: Mpc,
    refs: References,
    started: bool,
}

impl MpcStage {
    /// The vanilla OCP for MPC and AC²MPC, the augmented one for AC³MPC and MPC+DOB. `None` for
    /// AC.
    pub fn new(kind: ControllerKind, settings: &MpcSettings) -> Result<Option<Self>, MpcError> {
        if !kind.uses_mpc() {
            return Ok(None);
        }
        let ocp = if kind.augmented_ocp() {
            OcpKind::Cooperative
        } else {
            OcpKind::Vanilla
        };
        Ok(Some(Self {
            mpc: Mpc::new(settings, ocp)?,
            refs: References::constant(settings.horizon, 0.0),
            started: false,
        }))
    }

    /// Number of shooting intervals N (the reference holds N + 1 speeds).
    pub fn horizon(&self) -> usize {
        self.refs.v_ref_mps.len() - 1
    }

    /// The reference buffer to fill before [`MpcStage::solve`]: N + 1 speeds [m/s].
    pub fn reference_mut(&mut self) -> &mut [f64] {
        &mut self.refs.v_ref_mps
    }

    /// Forget the previous plan (start of an episode): the next solve starts from the nominal
    /// rollout of its own state instead of a shifted plan.
    pub fn reset(&mut self) {
        self.started = false;
    }

    /// RTI preparation for the next step: shift the last plan and linearise around it. Needs
    /// neither the next state nor its reference, so a loop runs it while it waits for them. A
    /// no-op before the first solve of an episode (the first linearisation point is the
    /// nominal rollout of the first state) and for SQP (which linearises inside its iterations).
    /// A failed preparation is retried, and reported, by the next [`MpcStage::solve`].
    pub fn prepare(&mut self) {
        if self.started && self.mpc.settings().solver.mode == SolveMode::Rti {
            // An error leaves the QP unprepared; the feedback phase linearises again and
            // returns the shifted previous plan with its status if that fails too.
            let _ = self.mpc.prepare_linearisation();
        }
    }

    /// Solves step i for the measured state, the agent's a_rl (ignored by the vanilla OCP) and
    /// λ, with the reference last written to [`MpcStage::reference_mut`]. Without a
    /// [`MpcStage::prepare`] since the last solve, the preparation runs here (same work, same
    /// result). Never NaN: failures return a status and the shifted previous plan.
    pub fn solve(&mut self, measured: &MeasuredState, a_rl: f64, lambda: f64) -> &Solution {
        let mut x0: State = [0.0; NX];
        x0[..NX - 1].copy_from_slice(measured);
        x0[NX - 1] = a_rl;
        if !self.started {
            self.mpc.reset_guess(&x0, lambda);
            self.started = true;
        }
        match self.mpc.settings().solver.mode {
            SolveMode::Rti => self.mpc.feedback_with(&self.refs, &x0, lambda),
            SolveMode::Sqp => self.mpc.solve_sqp(&self.refs, &x0, lambda),
        }
    }

    /// The underlying solver (settings, last solution).
    pub fn mpc(&self) -> &Mpc {
        &self.mpc
    }
}
