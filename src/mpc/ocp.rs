//! The optimal control problem (paper eq. 4) as an NLP over the QP's variable vector: references,
//! cost, constraints in the QP's row order, and the variable/row layout they share.
//!
//! Keeping the NLP functions here, separate from the QP assembly, is what lets the tests compare
//! the QP's data against finite differences of the NLP it is supposed to linearise.

use crate::mpc::settings::{Bounds, MpcSettings};
use crate::vehicle::{
    A_MPC, A_RL, Bicycle, DELTA, Input, NU, NX, OMEGA, Rk4, SX, SY, State, V, YAW,
};

/// Which OCP the MPC solves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OcpKind {
    /// Vanilla MPC: the same OCP with `a_rl = 0` and `λ = 0` whatever the caller passes.
    Vanilla,
    /// AC³MPC: the augmented dynamics f_a, with `a_rl[0]` and `λ` from the agent.
    Cooperative,
}

/// A straight reference path: through `origin_m` with heading `heading_rad`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StraightPath {
    /// A point of the path (m), world frame.
    pub origin_m: [f64; 2],
    /// Direction of travel (rad).
    pub heading_rad: f64,
}

/// What the MPC tracks over its horizon.
#[derive(Debug, Clone, PartialEq)]
pub struct References {
    /// Speed reference per stage 0..=N (m/s), N + 1 values.
    pub v_ref_mps: Vec<f64>,
    /// The lateral reference: a straight line (the x axis by default).
    pub path: StraightPath,
}

impl References {
    /// A constant speed `v_mps` along the x axis, for a horizon of `horizon` stages.
    pub fn constant(horizon: usize, v_mps: f64) -> Self {
        Self {
            v_ref_mps: vec![v_mps; horizon + 1],
            path: StraightPath::default(),
        }
    }
}

/// Variable and row indices of the QP (and of the NLP it linearises).
///
/// Variables: `[x_0, u_0, x_1, u_1, …, x_{N−1}, u_{N−1}, x_N, σ_1 … σ_N]`, with one slack σ_k
/// per stage k = 1..=N (stage 0 is fixed by x0) shared by that stage's soft constraints: the
/// penalty ρ·Σ_k σ_k is an exact ℓ1-over-stages / ℓ∞-within-a-stage penalty, and sharing keeps
/// the KKT system small. x0 and λ are parameters: x0 enters `b` through the rows `x_0 = x0`,
/// λ through the dynamics rows' right-hand side (`∂F/∂λ · Δλ`), so neither changes A.
///
/// Rows (clarabel `A w + s = b`): first the equalities (zero cone): `x_0 = x0` (6), the
/// dynamics `x_{i+1} = F(x_i, u_i, λ)` (6 per stage); then the inequalities (nonnegative cone,
/// `A w ≤ b`): 4 input bounds per stage, then 6 rows per stage k = 1..=N: `v ≥ v_min`,
/// `δ ≤ hi`, `δ ≥ lo`, `a_l ≤ hi`, `a_l ≥ lo` (each relaxed by σ_k) and `σ_k ≥ 0`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    horizon: usize,
}

/// Rows per stage of the soft state constraints.
pub const STATE_ROWS: usize = 6;
/// Rows per stage of the input bounds.
pub const INPUT_ROWS: usize = 4;

impl Layout {
    /// The layout for horizon N.
    pub fn new(horizon: usize) -> Self {
        Self { horizon }
    }
    /// N.
    pub fn horizon(&self) -> usize {
        self.horizon
    }
    /// Number of QP variables.
    pub fn n_var(&self) -> usize {
        (NX + NU) * self.horizon + NX + self.horizon
    }
    /// First index of `x_i`, i in 0..=N.
    pub fn x(&self, i: usize) -> usize {
        (NX + NU) * i
    }
    /// First index of `u_i`, i in 0..N.
    pub fn u(&self, i: usize) -> usize {
        (NX + NU) * i + NX
    }
    /// Index of the slack of stage k, k in 1..=N.
    pub fn slack(&self, k: usize) -> usize {
        (NX + NU) * self.horizon + NX + (k - 1)
    }
    /// Number of equality rows.
    pub fn n_eq(&self) -> usize {
        NX * self.horizon + NX
    }
    /// Number of inequality rows.
    pub fn n_ineq(&self) -> usize {
        (INPUT_ROWS + STATE_ROWS) * self.horizon
    }
    /// Total number of rows.
    pub fn n_rows(&self) -> usize {
        self.n_eq() + self.n_ineq()
    }
    /// Row of `x_0[j] = x0[j]`.
    pub fn row_x0(&self, j: usize) -> usize {
        j
    }
    /// Row of the dynamics of stage i, component j.
    pub fn row_dyn(&self, i: usize, j: usize) -> usize {
        NX + NX * i + j
    }
    /// Row j (0..4) of the input bounds of stage i.
    pub fn row_input(&self, i: usize, j: usize) -> usize {
        self.n_eq() + INPUT_ROWS * i + j
    }
    /// Row j (0..6) of the soft state constraints of stage k (1..=N).
    pub fn row_state(&self, k: usize, j: usize) -> usize {
        self.n_eq() + INPUT_ROWS * self.horizon + STATE_ROWS * (k - 1) + j
    }
    /// `x_i` read from a variable vector.
    pub fn state(&self, w: &[f64], i: usize) -> State {
        let mut x = [0.0; NX];
        x.copy_from_slice(&w[self.x(i)..self.x(i) + NX]);
        x
    }
    /// `u_i` read from a variable vector.
    pub fn input(&self, w: &[f64], i: usize) -> Input {
        let mut u = [0.0; NU];
        u.copy_from_slice(&w[self.u(i)..self.u(i) + NU]);
        u
    }
}

/// The NLP: dynamics, weights, bounds, in the order of [`Layout`].
#[derive(Debug, Clone)]
pub struct Ocp {
    /// Variable/row layout.
    pub layout: Layout,
    /// The discretised nominal model.
    pub rk4: Rk4,
    /// Stage, input and terminal weights.
    pub q: [f64; NX],
    /// Input weights.
    pub r: [f64; NU],
    /// Terminal weights.
    pub p: [f64; NX],
    /// Exact L1 penalty per unit slack.
    pub slack_penalty: f64,
    /// Bounds.
    pub bounds: Bounds,
    /// Vanilla or cooperative.
    pub kind: OcpKind,
}

impl Ocp {
    /// The OCP defined by validated settings.
    pub fn new(settings: &MpcSettings, kind: OcpKind) -> Self {
        Self {
            layout: Layout::new(settings.horizon),
            rk4: Rk4::new(
                Bicycle::new(settings.bicycle()),
                settings.ts_s,
                settings.substeps,
            ),
            q: settings.q,
            r: settings.r,
            p: settings.p,
            slack_penalty: settings.slack_penalty,
            bounds: settings.bounds.clone(),
            kind,
        }
    }

    /// `(a_rl[0], λ)` as the OCP uses them: zero for the vanilla MPC.
    pub fn effective_compensation(&self, a_rl0: f64, lambda: f64) -> (f64, f64) {
        match self.kind {
            OcpKind::Vanilla => (0.0, 0.0),
            OcpKind::Cooperative => (a_rl0, lambda),
        }
    }

    /// Fills the state references χ_0..=χ_N and input references μ_0..μ_{N−1}.
    ///
    /// χ: position advancing along the path from the projection of x0 at the reference speeds,
    /// the path heading (unwrapped to the turn nearest the current yaw), zero steering, the
    /// speed reference, and the predicted `a_rl`.
    /// μ: `[a_rl at the middle of the interval, 0]`, the input that holds the speed of the
    /// nominal model (v̇ = 0), so tracking a constant reference costs nothing at steady state.
    pub fn references(
        &self,
        v_ref_mps: &[f64],
        path: &StraightPath,
        x0: &State,
        lambda: f64,
        x_ref: &mut [State],
        u_ref: &mut [Input],
    ) {
        let n = self.layout.horizon;
        let ts = self.rk4.ts_s();
        let (c, s) = (path.heading_rad.cos(), path.heading_rad.sin());
        let [ox, oy] = path.origin_m;
        // Yaw is not wrapped in the model; the reference heading is the path heading plus the
        // multiple of 2π nearest to the current yaw, so the MPC never turns a full circle.
        let turns = ((x0[YAW] - path.heading_rad) / std::f64::consts::TAU).round();
        let heading = path.heading_rad + turns * std::f64::consts::TAU;
        let mut along = (x0[SX] - ox) * c + (x0[SY] - oy) * s;
        for i in 0..=n {
            let a_rl = x0[A_RL] + lambda * ts * i as f64;
            x_ref[i] = [
                ox + along * c,
                oy + along * s,
                heading,
                0.0,
                v_ref_mps[i],
                a_rl,
            ];
            along += v_ref_mps[i] * ts;
            if i < n {
                let hold = x0[A_RL] + lambda * ts * (i as f64 + 0.5);
                u_ref[i] = [hold, 0.0];
            }
        }
    }

    /// The tracking cost J of paper eq. 4a (no slack term).
    pub fn tracking_cost(&self, w: &[f64], x_ref: &[State], u_ref: &[Input]) -> f64 {
        let l = &self.layout;
        let n = l.horizon;
        let mut j = 0.0;
        for i in 0..=n {
            let x = l.state(w, i);
            let weights = if i < n { &self.q } else { &self.p };
            for k in 0..NX {
                let e = x[k] - x_ref[i][k];
                j += weights[k] * e * e;
            }
            if i < n {
                let u = l.input(w, i);
                for k in 0..NU {
                    let e = u[k] - u_ref[i][k];
                    j += self.r[k] * e * e;
                }
            }
        }
        j
    }

    /// The NLP objective over the QP variables: J + ρ·Σσ.
    pub fn objective(&self, w: &[f64], x_ref: &[State], u_ref: &[Input]) -> f64 {
        let l = &self.layout;
        let mut slack = 0.0;
        for k in 1..=l.horizon {
            slack += w[l.slack(k)];
        }
        self.tracking_cost(w, x_ref, u_ref) + self.slack_penalty * slack
    }

    /// The smallest slack that makes a stage's soft constraints hold at state x: its largest
    /// violation, 0 when every soft constraint holds.
    pub fn minimal_slack(&self, x: &State) -> f64 {
        let b = &self.bounds;
        let al = self.rk4.model().lateral_accel(x);
        (b.v_min - x[V])
            .max(x[DELTA] - b.delta[1])
            .max(b.delta[0] - x[DELTA])
            .max(al - b.lat_accel[1])
            .max(b.lat_accel[0] - al)
            .max(0.0)
    }

    /// The NLP constraints `c(w)` in QP row order: rows `0..n_eq` must be 0, the rest ≤ 0.
    /// `x0` and `lambda` are the given parameters.
    pub fn constraints(&self, w: &[f64], x0: &State, lambda: f64, out: &mut [f64]) {
        let l = &self.layout;
        let n = l.horizon;
        let b = &self.bounds;
        for j in 0..NX {
            out[l.row_x0(j)] = w[l.x(0) + j] - x0[j];
        }
        for i in 0..n {
            let next = self.rk4.step(&l.state(w, i), &l.input(w, i), lambda);
            for j in 0..NX {
                out[l.row_dyn(i, j)] = w[l.x(i + 1) + j] - next[j];
            }
        }
        for i in 0..n {
            let u = l.input(w, i);
            out[l.row_input(i, 0)] = u[A_MPC] - b.a_mpc[1];
            out[l.row_input(i, 1)] = b.a_mpc[0] - u[A_MPC];
            out[l.row_input(i, 2)] = u[OMEGA] - b.omega[1];
            out[l.row_input(i, 3)] = b.omega[0] - u[OMEGA];
        }
        for k in 1..=n {
            let x = l.state(w, k);
            let s = w[l.slack(k)];
            let al = self.rk4.model().lateral_accel(&x);
            out[l.row_state(k, 0)] = b.v_min - x[V] - s;
            out[l.row_state(k, 1)] = x[DELTA] - b.delta[1] - s;
            out[l.row_state(k, 2)] = b.delta[0] - x[DELTA] - s;
            out[l.row_state(k, 3)] = al - b.lat_accel[1] - s;
            out[l.row_state(k, 4)] = b.lat_accel[0] - al - s;
            out[l.row_state(k, 5)] = -s;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn references_follow_the_path_and_unwrap_the_heading() {
        let s = MpcSettings::default();
        let ocp = Ocp::new(&s, OcpKind::Cooperative);
        let n = s.horizon;
        let path = StraightPath {
            origin_m: [1.0, 2.0],
            heading_rad: std::f64::consts::FRAC_PI_2,
        };
        let (mut xr, mut ur) = (vec![[0.0; NX]; n + 1], vec![[0.0; NU]; n]);
        let x0 = [3.0, 5.0, 2.0 * std::f64::consts::TAU + 1.5, 0.0, 4.0, 0.2];
        ocp.references(&vec![4.0; n + 1], &path, &x0, 0.1, &mut xr, &mut ur);
        // Projection of x0 onto the line x = 1 is (1, 5); then 0.4 m per stage along +y.
        assert!((xr[0][SX] - 1.0).abs() < 1e-12 && (xr[0][SY] - 5.0).abs() < 1e-12);
        assert!((xr[3][SY] - 6.2).abs() < 1e-12);
        let expected = std::f64::consts::FRAC_PI_2 + 2.0 * std::f64::consts::TAU;
        assert!((xr[0][YAW] - expected).abs() < 1e-12);
        assert!((xr[2][A_RL] - 0.22).abs() < 1e-12);
        assert!((ur[0][A_MPC] - 0.205).abs() < 1e-12);
    }
}
