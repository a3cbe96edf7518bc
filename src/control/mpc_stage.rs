//! The MPC's side of a control step: the measured state plus the agent's a_rl and λ in, the
//! plan out. The same code runs in-process (training, `ac3 eval`) and in the `ac3-mpc` service.

use crate::control::kind::ControllerKind;
use crate::mpc::{Mpc, MpcError, MpcSettings, OcpKind, References, Solution};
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
    /// The vanilla OCP for MPC and AC²MPC, the augmented one for AC³MPC. `None` for AC.
    pub fn new(kind: ControllerKind, settings: &MpcSettings) -> Result<Option<Self>, MpcError> {
        if !kind.uses_mpc() {
            return Ok(None);
        }
        let ocp = if kind.cooperative() {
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

    /// Solves step i for the measured state, the agent's a_rl (ignored by the vanilla OCP) and
    /// λ, with the reference last written to [`MpcStage::reference_mut`]. Never NaN: failures
    /// return a status and the shifted previous plan.
    pub fn solve(&mut self, measured: &MeasuredState, a_rl: f64, lambda: f64) -> &Solution {
        let mut x0: State = [0.0; NX];
        x0[..NX - 1].copy_from_slice(measured);
        x0[NX - 1] = a_rl;
        if !self.started {
            self.mpc.reset_guess(&x0, lambda);
            self.started = true;
        }
        self.mpc.step(&self.refs, &x0, lambda)
    }

    /// The underlying solver (settings, last solution).
    pub fn mpc(&self) -> &Mpc {
        &self.mpc
    }
}
