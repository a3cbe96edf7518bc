//! The condensed Gauss–Newton QP: the same OCP with every variable eliminated that the
//! interior-point method does not need, so its KKT system is about a third smaller.
//!
//! The sparse QP ([`crate::mpc::qp`]) keeps every state and input of every stage. Most of them
//! are determined by others through dynamics that are *linear with constant coefficients*, and
//! those can be eliminated exactly, with a fixed sparsity pattern and without densifying
//! anything:
//!
//! - `v̇ = a_gain·(a_mpc − a_rl)` and `δ̇ = ω` are linear, and RK4 integrates them exactly
//!   (a_rl is linear in time). So `a_mpc_i = (v_{i+1} − v_i)/(a_gain·Ts) + a_rl_i + λ·Ts/2` and
//!   `ω_i = (δ_{i+1} − δ_i)/Ts`: the speeds and steering angles v_1..v_N, δ_1..δ_N replace
//!   the inputs as decision variables, the input bounds become two-entry rows, and the input
//!   cost `‖u_i − μ_i‖²_R` becomes a constant tridiagonal term of P.
//! - `a_rl_k = a_rl[0] + k·λ·Ts` is a parameter trajectory, not a decision: it enters only
//!   the right-hand side.
//! - `x_0 = x0` is a parameter.
//! - `s_x` influences nothing else; with zero weight (the default, speed tracking along the
//!   path) it is recovered after the solve from its linearised dynamics instead of being a
//!   QP variable.
//!
//! What remains: per stage k = 1..N the variables `[v_k, δ_k, s_y_k, yaw_k (, s_x_k)]` and the
//! slack σ_k; the dynamics rows of `s_y`, `yaw` (and `s_x`); the same input-bound and
//! soft-constraint rows, in the same order, as the sparse QP. N = 20: 100 variables and 240 rows
//! instead of 186 and 326.
//!
//! A fully condensed QP (all states eliminated, only u and σ left) was measured too and lost:
//! its Hessian and constraint rows are dense, and clarabel's sparse LDLᵀ pays for that more
//! than it saves on the smaller dimension (docs/mpc.md).

// Index loops mirror the matrix and stage notation of the formulas (docs/mpc.md).
#![allow(clippy::needless_range_loop)]

use std::collections::BTreeMap;

use clarabel::algebra::CscMatrix;
use clarabel::solver::SupportedConeT;

use crate::mpc::ocp::{INPUT_ROWS, Layout, Ocp, STATE_ROWS};
use crate::mpc::qp::{ABSENT, PatternBuilder};
use crate::vehicle::{
    A_MPC, A_RL, DELTA, Input, NU, NX, OMEGA, Rk4, SX, SY, State, StepSensitivity, V, YAW,
};

/// Variable and row indices of the condensed QP.
///
/// Variables: per stage k = 1..=N the kept states in the order `[v, δ, s_y, yaw (, s_x)]`,
/// then σ_1..σ_N. Rows: the dynamics of the kinematic states `[s_y, yaw (, s_x)]` per stage
/// (zero cone), then 4 input-bound rows per stage and 6 soft-constraint rows per stage k = 1..N
/// (nonnegative cone), in the order of the sparse [`Layout`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CondensedLayout {
    horizon: usize,
    slot: [usize; NX],
    per_stage: usize,
    kinematic: [usize; 3],
    n_kinematic: usize,
}

impl CondensedLayout {
    /// The layout for horizon N; `keep_sx` keeps s_x as a variable (needed when it is weighted).
    pub fn new(horizon: usize, keep_sx: bool) -> Self {
        let mut slot = [ABSENT; NX];
        let mut per_stage = 0;
        for c in [V, DELTA, SY, YAW] {
            slot[c] = per_stage;
            per_stage += 1;
        }
        let (kinematic, n_kinematic) = if keep_sx {
            slot[SX] = per_stage;
            per_stage += 1;
            ([SY, YAW, SX], 3)
        } else {
            ([SY, YAW, SX], 2)
        };
        Self {
            horizon,
            slot,
            per_stage,
            kinematic,
            n_kinematic,
        }
    }
    /// N.
    pub fn horizon(&self) -> usize {
        self.horizon
    }
    /// Whether state component `c` is a QP variable.
    pub fn keeps(&self, c: usize) -> bool {
        self.slot[c] != ABSENT
    }
    /// The state components with dynamics rows, in row order.
    pub fn kinematic(&self) -> &[usize] {
        &self.kinematic[..self.n_kinematic]
    }
    /// Number of QP variables.
    pub fn n_var(&self) -> usize {
        self.horizon * (self.per_stage + 1)
    }
    /// Index of state component `c` of stage k (1..=N); `c` must be kept.
    pub fn state(&self, k: usize, c: usize) -> usize {
        debug_assert!(k >= 1 && self.keeps(c));
        (k - 1) * self.per_stage + self.slot[c]
    }
    /// Index of the slack of stage k (1..=N).
    pub fn slack(&self, k: usize) -> usize {
        self.horizon * self.per_stage + k - 1
    }
    /// Number of equality rows.
    pub fn n_eq(&self) -> usize {
        self.horizon * self.n_kinematic
    }
    /// Number of inequality rows (the same as the sparse QP's).
    pub fn n_ineq(&self) -> usize {
        (INPUT_ROWS + STATE_ROWS) * self.horizon
    }
    /// Total number of rows.
    pub fn n_rows(&self) -> usize {
        self.n_eq() + self.n_ineq()
    }
    /// Row of the dynamics of the `j`-th kinematic state over stage i (0..N).
    pub fn row_dyn(&self, i: usize, j: usize) -> usize {
        i * self.n_kinematic + j
    }
    /// Row j (0..4) of the input bounds of stage i.
    pub fn row_input(&self, i: usize, j: usize) -> usize {
        self.n_eq() + INPUT_ROWS * i + j
    }
    /// Row j (0..6) of the soft state constraints of stage k (1..=N).
    pub fn row_state(&self, k: usize, j: usize) -> usize {
        self.n_eq() + INPUT_ROWS * self.horizon + STATE_ROWS * (k - 1) + j
    }
}

/// Positions in `A.nzval` of the varying entries of one kinematic dynamics row.
#[derive(Debug, Clone, Copy)]
struct DynamicsSlots {
    /// Coefficient of each kept component of `x_i` (stage i ≥ 1), `ABSENT` otherwise.
    current: [usize; NX],
    /// Coefficient of `v_{i+1}` (through a_mpc_i).
    next_v: usize,
    /// Coefficient of `δ_{i+1}` (through ω_i).
    next_delta: usize,
}

/// Positions of the linearised lateral-acceleration rows of one stage.
#[derive(Debug, Clone, Copy)]
struct LateralSlots {
    upper_v: usize,
    upper_delta: usize,
    lower_v: usize,
    lower_delta: usize,
}

/// The condensed QP `min ½zᵀPz + qᵀz  s.t.  A z + s = b`, unscaled, with the data needed to
/// insert the parameters at feedback and to expand a solution to the full variable vector.
#[derive(Debug, Clone)]
pub struct CondensedQp {
    layout: CondensedLayout,
    /// `a_gain·Ts`: speed change per unit command over one stage (m/s).
    speed_per_command: f64,
    ts_s: f64,
    p: CscMatrix<f64>,
    q: Vec<f64>,
    a: CscMatrix<f64>,
    b: Vec<f64>,
    /// Dynamics rows' right-hand side at the linearisation point, before the parameters.
    b_dyn_base: Vec<f64>,
    /// Lateral rows' right-hand side (upper, lower) per stage k = 1..=N.
    b_lateral: Vec<[f64; 2]>,
    /// `F` and its Jacobians at the linearisation point, per stage.
    sens: Vec<StepSensitivity>,
    lambda_bar: f64,
    dynamics: Vec<DynamicsSlots>,
    lateral: Vec<LateralSlots>,
}

/// Why the model does not admit the condensed formulation.
pub(crate) fn check_model(rk4: &Rk4, keep_sx: bool) -> Result<(), String> {
    let (pa, pb, _) = Rk4::sensitivity_pattern();
    // v and δ must depend on nothing but themselves, a_rl and their own input.
    for c in 0..NX {
        if pa[V][c] && c != V && c != A_RL {
            return Err(format!("v depends on state {c}"));
        }
        if pa[DELTA][c] && c != DELTA {
            return Err(format!("δ depends on state {c}"));
        }
    }
    if pb[V][OMEGA] || pb[DELTA][A_MPC] {
        return Err("v or δ depends on the other input".into());
    }
    if !keep_sx && (pa[SY][SX] || pa[YAW][SX] || pa[V][SX] || pa[DELTA][SX]) {
        return Err("a kept state depends on s_x".into());
    }
    // And with the constant coefficients the elimination uses (checked at a generic point).
    let ts = rk4.ts_s();
    let k = rk4.model().params().accel_gain * ts;
    let x = [1.0, -0.5, 0.3, 0.2, 4.0, 0.1];
    let s = rk4.step_with_sensitivity(&x, &[0.3, -0.2], 0.05);
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-12 * (1.0 + b.abs());
    let ok = close(s.a[V][V], 1.0)
        && close(s.b[V][A_MPC], k)
        && close(s.a[V][A_RL], -k)
        && close(s.g[V], -k * ts / 2.0)
        && close(s.a[DELTA][DELTA], 1.0)
        && close(s.b[DELTA][OMEGA], ts);
    if !ok {
        return Err("the speed and steering dynamics are not the exact linear maps".into());
    }
    Ok(())
}

/// The dynamics rows of the kinematic states, stage by stage: the Jacobian entries in the
/// kept states of stage i (none at i = 0, where x0 is a parameter), the input entries through
/// the next speed and steering angle, and the identity in the next state. Returns each row's
/// slots (pattern entry ids).
fn push_dynamics_rows(pb: &mut PatternBuilder, l: &CondensedLayout) -> Vec<DynamicsSlots> {
    let n = l.horizon();
    let (pat_a, pat_b, _) = Rk4::sensitivity_pattern();
    let mut dyn_ids = Vec::with_capacity(n * l.kinematic().len());
    for i in 0..n {
        for (jr, &j) in l.kinematic().iter().enumerate() {
            let row = l.row_dyn(i, jr);
            let mut ids = DynamicsSlots {
                current: [ABSENT; NX],
                next_v: ABSENT,
                next_delta: ABSENT,
            };
            if i >= 1 {
                for c in 0..NX {
                    let via_input = (c == V && pat_b[j][A_MPC]) || (c == DELTA && pat_b[j][OMEGA]);
                    if l.keeps(c) && (pat_a[j][c] || via_input) {
                        ids.current[c] = pb.push(row, l.state(i, c), 0.0);
                    }
                }
            }
            if pat_b[j][A_MPC] {
                ids.next_v = pb.push(row, l.state(i + 1, V), 0.0);
            }
            if pat_b[j][OMEGA] {
                ids.next_delta = pb.push(row, l.state(i + 1, DELTA), 0.0);
            }
            pb.push(row, l.state(i + 1, j), 1.0);
            dyn_ids.push(ids);
        }
    }
    dyn_ids
}

/// The input bounds as rows in the speed and steering differences: a_mpc = (v_{i+1} − v_i)/kv
/// and ω = (δ_{i+1} − δ_i)/Ts (v_0, δ_0 are parameters at stage 0), upper then lower.
fn push_input_rows(pb: &mut PatternBuilder, l: &CondensedLayout, kv: f64, ts: f64) {
    let n = l.horizon();
    for i in 0..n {
        let (v1, d1) = (l.state(i + 1, V), l.state(i + 1, DELTA));
        pb.push(l.row_input(i, 0), v1, 1.0 / kv);
        pb.push(l.row_input(i, 1), v1, -1.0 / kv);
        pb.push(l.row_input(i, 2), d1, 1.0 / ts);
        pb.push(l.row_input(i, 3), d1, -1.0 / ts);
        if i >= 1 {
            let (v0, d0) = (l.state(i, V), l.state(i, DELTA));
            pb.push(l.row_input(i, 0), v0, -1.0 / kv);
            pb.push(l.row_input(i, 1), v0, 1.0 / kv);
            pb.push(l.row_input(i, 2), d0, -1.0 / ts);
            pb.push(l.row_input(i, 3), d0, 1.0 / ts);
        }
    }
}

/// The soft state constraints of stages 1..=N (six rows per stage, each with the stage's
/// slack; the coefficients in v and δ of rows 3 and 4 are set at each linearisation). Returns
/// those varying slots (upper v, upper δ, lower v, lower δ) per stage.
fn push_soft_state_rows(
    pb: &mut PatternBuilder,
    l: &CondensedLayout,
) -> Vec<(usize, usize, usize, usize)> {
    let n = l.horizon();
    (1..=n)
        .map(|k| {
            let row = |j| l.row_state(k, j);
            pb.push_soft_state_stage(row, l.state(k, V), l.state(k, DELTA), l.slack(k))
        })
        .collect()
}

/// P: 2·diag(Q, P) on the kept states, plus the input cost in speed and steering
/// differences, r·((v_{i+1} − v_i)/(a_gain·Ts))² and r·((δ_{i+1} − δ_i)/Ts)²: constant,
/// tridiagonal per component. Every diagonal entry is stored (slacks as explicit zeros).
fn cost_hessian(ocp: &Ocp, l: &CondensedLayout, kv: f64, ts: f64) -> CscMatrix<f64> {
    let n = l.horizon();
    let mut entries: BTreeMap<(usize, usize), f64> = BTreeMap::new();
    for j in 0..l.n_var() {
        entries.insert((j, j), 0.0);
    }
    for k in 1..=n {
        let w = if k < n { &ocp.q } else { &ocp.p };
        for c in 0..NX {
            if l.keeps(c) {
                *entries.get_mut(&(l.state(k, c), l.state(k, c))).unwrap() += 2.0 * w[c];
            }
        }
    }
    for (c, scale, r) in [(V, kv, ocp.r[A_MPC]), (DELTA, ts, ocp.r[OMEGA])] {
        let h = 2.0 * r / (scale * scale);
        for i in 0..n {
            let next = l.state(i + 1, c);
            *entries.get_mut(&(next, next)).unwrap() += h;
            if i >= 1 {
                let cur = l.state(i, c);
                *entries.get_mut(&(cur, cur)).unwrap() += h;
                *entries.entry((next, cur)).or_insert(0.0) -= h;
            }
        }
    }
    // BTreeMap order (col, row) is CSC order; (col, row) with row ≤ col is the upper triangle.
    let nv = l.n_var();
    let mut colptr = vec![0usize; nv + 1];
    let mut rowval = Vec::with_capacity(entries.len());
    let mut nzval = Vec::with_capacity(entries.len());
    for (&(col, row), &v) in &entries {
        debug_assert!(row <= col);
        colptr[col + 1] += 1;
        rowval.push(row);
        nzval.push(v);
    }
    for j in 0..nv {
        colptr[j + 1] += colptr[j];
    }
    CscMatrix::new(nv, nv, colptr, rowval, nzval)
}

impl CondensedQp {
    /// The pattern for `ocp` (P constant and filled, A's varying entries zero).
    pub fn new(ocp: &Ocp) -> Result<Self, String> {
        let n = ocp.layout.horizon();
        let keep_sx = ocp.q[SX] != 0.0 || ocp.p[SX] != 0.0;
        check_model(&ocp.rk4, keep_sx)?;
        let l = CondensedLayout::new(n, keep_sx);
        let ts = ocp.rk4.ts_s();
        let kv = ocp.rk4.model().params().accel_gain * ts;

        let mut pb = PatternBuilder::default();
        let dyn_ids = push_dynamics_rows(&mut pb, &l);
        push_input_rows(&mut pb, &l, kv, ts);
        let lat_ids = push_soft_state_rows(&mut pb, &l);
        let (a, position) = pb.compress(l.n_rows(), l.n_var());
        let at = |e: usize| if e == ABSENT { ABSENT } else { position[e] };
        let dynamics = dyn_ids
            .iter()
            .map(|ids| DynamicsSlots {
                current: ids.current.map(at),
                next_v: at(ids.next_v),
                next_delta: at(ids.next_delta),
            })
            .collect();
        let lateral = lat_ids
            .iter()
            .map(|&(uv, ud, lv, ld)| LateralSlots {
                upper_v: position[uv],
                upper_delta: position[ud],
                lower_v: position[lv],
                lower_delta: position[ld],
            })
            .collect();
        let p = cost_hessian(ocp, &l, kv, ts);
        let nv = l.n_var();
        let zero_sens = StepSensitivity {
            next: [0.0; NX],
            a: [[0.0; NX]; NX],
            b: [[0.0; NU]; NX],
            g: [0.0; NX],
        };
        Ok(Self {
            layout: l,
            speed_per_command: kv,
            ts_s: ts,
            p,
            q: vec![0.0; nv],
            a,
            b: vec![0.0; l.n_rows()],
            b_dyn_base: vec![0.0; l.n_eq()],
            b_lateral: vec![[0.0; 2]; n],
            sens: vec![zero_sens; n],
            lambda_bar: 0.0,
            dynamics,
            lateral,
        })
    }

    /// The layout.
    pub fn layout(&self) -> &CondensedLayout {
        &self.layout
    }
    /// P (upper triangle, CSC), constant.
    pub fn p(&self) -> &CscMatrix<f64> {
        &self.p
    }
    /// q.
    pub fn q(&self) -> &[f64] {
        &self.q
    }
    /// A (CSC).
    pub fn a(&self) -> &CscMatrix<f64> {
        &self.a
    }
    /// b.
    pub fn b(&self) -> &[f64] {
        &self.b
    }
    /// clarabel's cone description of the rows.
    pub fn cones(&self) -> [SupportedConeT<f64>; 2] {
        [
            SupportedConeT::ZeroConeT(self.layout.n_eq()),
            SupportedConeT::NonnegativeConeT(self.layout.n_ineq()),
        ]
    }
    pub(crate) fn q_vec(&self) -> &Vec<f64> {
        &self.q
    }
    pub(crate) fn b_vec(&self) -> &Vec<f64> {
        &self.b
    }

    /// Writes A and the parameter-free part of b for the linearisation point `w_bar` (full
    /// sparse layout `l`) and λ̄.
    pub(crate) fn linearise(&mut self, ocp: &Ocp, l: &Layout, w_bar: &[f64], lambda_bar: f64) {
        let cl = self.layout;
        let n = cl.horizon();
        let (kv, ts) = (self.speed_per_command, self.ts_s);
        self.lambda_bar = lambda_bar;
        for i in 0..n {
            let x = l.state(w_bar, i);
            let u = l.input(w_bar, i);
            let s = ocp.rk4.step_with_sensitivity(&x, &u, lambda_bar);
            for (jr, &j) in cl.kinematic().iter().enumerate() {
                let slots = self.dynamics[i * cl.kinematic().len() + jr];
                let nz = &mut self.a.nzval;
                for c in 0..NX {
                    let pos = slots.current[c];
                    if pos != ABSENT {
                        let mut v = -s.a[j][c];
                        if c == V {
                            v += s.b[j][A_MPC] / kv;
                        }
                        if c == DELTA {
                            v += s.b[j][OMEGA] / ts;
                        }
                        nz[pos] = v;
                    }
                }
                if slots.next_v != ABSENT {
                    nz[slots.next_v] = -s.b[j][A_MPC] / kv;
                }
                if slots.next_delta != ABSENT {
                    nz[slots.next_delta] = -s.b[j][OMEGA] / ts;
                }
                let mut rhs = s.next[j];
                for c in 0..NX {
                    rhs -= s.a[j][c] * x[c];
                }
                for m in 0..NU {
                    rhs -= s.b[j][m] * u[m];
                }
                self.b_dyn_base[cl.row_dyn(i, jr)] = rhs;
            }
            self.sens[i] = s;
        }
        let b = &ocp.bounds;
        for k in 1..=n {
            let x = l.state(w_bar, k);
            let (al, d_v, d_delta) = ocp.rk4.model().lateral_accel_with_gradient(&x);
            let s = self.lateral[k - 1];
            let nz = &mut self.a.nzval;
            nz[s.upper_v] = d_v;
            nz[s.upper_delta] = d_delta;
            nz[s.lower_v] = -d_v;
            nz[s.lower_delta] = -d_delta;
            let lin = d_v * x[V] + d_delta * x[DELTA] - al;
            self.b_lateral[k - 1] = [b.lat_accel[1] + lin, -b.lat_accel[0] - lin];
        }
    }

    /// `a_mpc_i − (v_{i+1} − v_i)/(a_gain·Ts)`: the command that holds the speed of the
    /// nominal model over stage i, `a_rl_i + λ·Ts/2`.
    fn hold(&self, a_rl0: f64, lambda: f64, i: usize) -> f64 {
        a_rl0 + lambda * self.ts_s * (i as f64 + 0.5)
    }

    /// Inserts x0, λ and the references: q and b for the feedback solve.
    pub(crate) fn set_feedback(
        &mut self,
        ocp: &Ocp,
        x0: &State,
        lambda: f64,
        x_ref: &[State],
        u_ref: &[Input],
    ) {
        let cl = self.layout;
        let n = cl.horizon();
        let (kv, ts) = (self.speed_per_command, self.ts_s);
        let (ra, rw) = (ocp.r[A_MPC], ocp.r[OMEGA]);
        // q: −2Qχ on the kept states, the linear part of the input cost, ρ on the slacks.
        for k in 1..=n {
            let w = if k < n { &ocp.q } else { &ocp.p };
            for c in 0..NX {
                if cl.keeps(c) {
                    self.q[cl.state(k, c)] = -2.0 * w[c] * x_ref[k][c];
                }
            }
            self.q[cl.slack(k)] = ocp.slack_penalty;
        }
        for i in 0..n {
            // u_i − μ_i = ((v_{i+1} − v_i)/kv + d, (δ_{i+1} − δ_i)/Ts + e).
            let d = self.hold(x0[A_RL], lambda, i) - u_ref[i][A_MPC];
            let e = -u_ref[i][OMEGA];
            let (v1, d1) = (cl.state(i + 1, V), cl.state(i + 1, DELTA));
            self.q[v1] += 2.0 * ra * d / kv;
            self.q[d1] += 2.0 * rw * e / ts;
            if i >= 1 {
                self.q[cl.state(i, V)] -= 2.0 * ra * d / kv;
                self.q[cl.state(i, DELTA)] -= 2.0 * rw * e / ts;
            } else {
                self.q[v1] -= 2.0 * ra * x0[V] / (kv * kv);
                self.q[d1] -= 2.0 * rw * x0[DELTA] / (ts * ts);
            }
        }
        // b: dynamics rows with a_rl, λ and (stage 0) x0 inserted.
        let dl = lambda - self.lambda_bar;
        for i in 0..n {
            let s = &self.sens[i];
            let a_rl = x0[A_RL] + lambda * ts * i as f64;
            let hold = self.hold(x0[A_RL], lambda, i);
            for (jr, &j) in cl.kinematic().iter().enumerate() {
                let row = cl.row_dyn(i, jr);
                let mut rhs =
                    self.b_dyn_base[row] + s.a[j][A_RL] * a_rl + s.b[j][A_MPC] * hold + s.g[j] * dl;
                if i == 0 {
                    for c in 0..NX {
                        if cl.keeps(c) {
                            rhs += s.a[j][c] * x0[c];
                        }
                    }
                    rhs -= s.b[j][A_MPC] * x0[V] / kv + s.b[j][OMEGA] * x0[DELTA] / ts;
                }
                self.b[row] = rhs;
            }
        }
        let bd = &ocp.bounds;
        for i in 0..n {
            let hold = self.hold(x0[A_RL], lambda, i);
            let (v0, d0) = if i == 0 {
                (x0[V] / kv, x0[DELTA] / ts)
            } else {
                (0.0, 0.0)
            };
            self.b[cl.row_input(i, 0)] = bd.a_mpc[1] - hold + v0;
            self.b[cl.row_input(i, 1)] = -bd.a_mpc[0] + hold - v0;
            self.b[cl.row_input(i, 2)] = bd.omega[1] + d0;
            self.b[cl.row_input(i, 3)] = -bd.omega[0] - d0;
        }
        for k in 1..=n {
            self.b[cl.row_state(k, 0)] = -bd.v_min;
            self.b[cl.row_state(k, 1)] = bd.delta[1];
            self.b[cl.row_state(k, 2)] = -bd.delta[0];
            self.b[cl.row_state(k, 3)] = self.b_lateral[k - 1][0];
            self.b[cl.row_state(k, 4)] = self.b_lateral[k - 1][1];
            self.b[cl.row_state(k, 5)] = 0.0;
        }
    }

    /// Expands a condensed solution `z` to the full variable vector `w` (sparse [`Layout`] `l`):
    /// x_0 = x0, the kept states from z, a_rl from the parameters, the inputs from the speed and
    /// steering differences, s_x (if eliminated) through its linearised dynamics around `w_bar`.
    pub(crate) fn expand(
        &self,
        l: &Layout,
        z: &[f64],
        x0: &State,
        lambda: f64,
        w_bar: &[f64],
        w: &mut [f64],
    ) {
        let cl = self.layout;
        let n = cl.horizon();
        let (kv, ts) = (self.speed_per_command, self.ts_s);
        w[l.x(0)..l.x(0) + NX].copy_from_slice(x0);
        for k in 1..=n {
            for c in 0..NX {
                if cl.keeps(c) {
                    w[l.x(k) + c] = z[cl.state(k, c)];
                }
            }
            w[l.x(k) + A_RL] = x0[A_RL] + lambda * ts * k as f64;
            w[l.slack(k)] = z[cl.slack(k)];
        }
        for i in 0..n {
            let (xi, xn) = (l.x(i), l.x(i + 1));
            w[l.u(i) + A_MPC] = (w[xn + V] - w[xi + V]) / kv + self.hold(x0[A_RL], lambda, i);
            w[l.u(i) + OMEGA] = (w[xn + DELTA] - w[xi + DELTA]) / ts;
        }
        if !cl.keeps(SX) {
            let dl = lambda - self.lambda_bar;
            for i in 0..n {
                let s = &self.sens[i];
                let mut sx = s.next[SX] + s.g[SX] * dl;
                for c in 0..NX {
                    sx += s.a[SX][c] * (w[l.x(i) + c] - w_bar[l.x(i) + c]);
                }
                for m in 0..NU {
                    sx += s.b[SX][m] * (w[l.u(i) + m] - w_bar[l.u(i) + m]);
                }
                w[l.x(i + 1) + SX] = sx;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mpc::ocp::OcpKind;
    use crate::mpc::settings::MpcSettings;

    #[test]
    fn speed_and_steering_follow_the_exact_linear_maps() {
        let s = MpcSettings::default();
        let ocp = Ocp::new(&s, OcpKind::Cooperative);
        check_model(&ocp.rk4, false).unwrap();
        let kv = s.accel_gain * s.ts_s;
        for (x, u, lambda) in [
            ([0.0, 0.0, 0.0, 0.0, 3.0, 0.1], [0.4, 0.2], 0.05),
            ([5.0, -2.0, 1.0, -0.4, 9.0, -0.3], [-1.0, -0.6], -0.2),
        ] {
            let next = ocp.rk4.step(&x, &u, lambda);
            let hold = x[A_RL] + lambda * s.ts_s / 2.0;
            assert!((next[V] - (x[V] + kv * (u[A_MPC] - hold))).abs() < 1e-12);
            assert!((next[DELTA] - (x[DELTA] + s.ts_s * u[OMEGA])).abs() < 1e-12);
        }
    }

    /// The condensed QP at a turning, off-path point of a cooperative OCP, with the NLP
    /// constraints of an expanded z in condensed row order.
    struct Fixture {
        ocp: Ocp,
        qp: CondensedQp,
        w_bar: Vec<f64>,
        z_bar: Vec<f64>,
        x0: State,
        lambda: f64,
        x_ref: Vec<State>,
        u_ref: Vec<Input>,
    }

    impl Fixture {
        fn new() -> Self {
            let s = MpcSettings::default();
            let ocp = Ocp::new(&s, OcpKind::Cooperative);
            let l = ocp.layout;
            let n = l.horizon();
            let (x0, lambda) = ([0.0, 0.4, 0.15, 0.1, 4.0, 0.1], 0.03);
            let mut w_bar = vec![0.0; l.n_var()];
            let mut x = x0;
            for i in 0..=n {
                w_bar[l.x(i)..l.x(i) + NX].copy_from_slice(&x);
                if i < n {
                    let u = [0.3 * (0.4 * i as f64).sin(), -0.2 + 0.03 * i as f64];
                    w_bar[l.u(i)..l.u(i) + NU].copy_from_slice(&u);
                    x = ocp.rk4.step(&x, &u, lambda);
                    w_bar[l.slack(i + 1)] = 0.01 * i as f64;
                }
            }
            let mut qp = CondensedQp::new(&ocp).unwrap();
            qp.linearise(&ocp, &l, &w_bar, lambda);
            let (mut x_ref, mut u_ref) = (vec![[0.0; NX]; n + 1], vec![[0.0; NU]; n]);
            let refs: Vec<f64> = (0..=n).map(|i| 5.0 + 0.1 * i as f64).collect();
            ocp.references(
                &refs,
                &Default::default(),
                &x0,
                lambda,
                &mut x_ref,
                &mut u_ref,
            );
            qp.set_feedback(&ocp, &x0, lambda, &x_ref, &u_ref);
            let cl = *qp.layout();
            let mut z_bar = vec![0.0; cl.n_var()];
            for k in 1..=n {
                for c in 0..NX {
                    if cl.keeps(c) {
                        z_bar[cl.state(k, c)] = w_bar[l.x(k) + c];
                    }
                }
                z_bar[cl.slack(k)] = w_bar[l.slack(k)];
            }
            Self {
                ocp,
                qp,
                w_bar,
                z_bar,
                x0,
                lambda,
                x_ref,
                u_ref,
            }
        }

        fn expand(&self, z: &[f64]) -> Vec<f64> {
            let mut w = vec![0.0; self.ocp.layout.n_var()];
            self.qp.expand(
                &self.ocp.layout,
                z,
                &self.x0,
                self.lambda,
                &self.w_bar,
                &mut w,
            );
            w
        }

        /// The NLP constraints at `expand(z)` in the condensed QP's row order.
        fn constraints(&self, z: &[f64]) -> Vec<f64> {
            let l = self.ocp.layout;
            let cl = *self.qp.layout();
            let mut c = vec![0.0; l.n_rows()];
            self.ocp
                .constraints(&self.expand(z), &self.x0, self.lambda, &mut c);
            let mut out = vec![0.0; cl.n_rows()];
            for i in 0..cl.horizon() {
                for (jr, &j) in cl.kinematic().iter().enumerate() {
                    out[cl.row_dyn(i, jr)] = c[l.row_dyn(i, j)];
                }
            }
            let skip = l.n_eq() - cl.n_eq();
            out[cl.n_eq()..].copy_from_slice(&c[cl.n_eq() + skip..]);
            out
        }

        fn qp_residual(&self, z: &[f64]) -> Vec<f64> {
            let a = self.qp.a();
            let mut r: Vec<f64> = self.qp.b().iter().map(|b| -b).collect();
            for col in 0..a.n {
                for nz in a.colptr[col]..a.colptr[col + 1] {
                    r[a.rowval[nz]] += a.nzval[nz] * z[col];
                }
            }
            r
        }

        fn qp_objective(&self, z: &[f64]) -> f64 {
            let p = self.qp.p();
            let mut f: f64 = self.qp.q().iter().zip(z).map(|(q, z)| q * z).sum();
            for col in 0..p.n {
                for nz in p.colptr[col]..p.colptr[col + 1] {
                    let row = p.rowval[nz];
                    let v = p.nzval[nz] * z[row] * z[col];
                    f += if row == col { 0.5 * v } else { v };
                }
            }
            f
        }
    }

    #[test]
    fn the_condensed_qp_is_the_linearisation_of_the_nlp_in_the_kept_variables() {
        let fx = Fixture::new();
        let z = &fx.z_bar;
        // A z̄ − b equals the NLP constraints at the expanded linearisation point ...
        let (lin, nlp) = (fx.qp_residual(z), fx.constraints(z));
        for r in 0..lin.len() {
            assert!(
                (lin[r] - nlp[r]).abs() <= 1e-9,
                "row {r}: {} vs {}",
                lin[r],
                nlp[r]
            );
        }
        // ... and A is their Jacobian in z (central differences).
        let a = fx.qp.a();
        let mut dense = vec![vec![0.0; a.n]; a.m];
        for col in 0..a.n {
            for nz in a.colptr[col]..a.colptr[col + 1] {
                dense[a.rowval[nz]][col] = a.nzval[nz];
            }
        }
        let h = 1e-6;
        for col in 0..a.n {
            let (mut zp, mut zm) = (z.clone(), z.clone());
            zp[col] += h;
            zm[col] -= h;
            let (cp, cm) = (fx.constraints(&zp), fx.constraints(&zm));
            for r in 0..a.m {
                let fd = (cp[r] - cm[r]) / (2.0 * h);
                assert!(
                    (dense[r][col] - fd).abs() <= 1e-6 * (1.0 + fd.abs()),
                    "A[{r}][{col}] = {} vs {fd}",
                    dense[r][col]
                );
            }
        }
    }

    #[test]
    fn the_condensed_objective_is_the_nlp_objective_up_to_a_constant() {
        // The cost is exactly quadratic in (x, u) and the expansion is affine in z, so
        // ½zᵀPz + qᵀz − (J + ρΣσ)(expand(z)) does not depend on z.
        let fx = Fixture::new();
        let offset =
            |z: &[f64]| fx.qp_objective(z) - fx.ocp.objective(&fx.expand(z), &fx.x_ref, &fx.u_ref);
        let base = offset(&fx.z_bar);
        for k in 0..5 {
            let z: Vec<f64> = fx
                .z_bar
                .iter()
                .enumerate()
                .map(|(i, v)| v + 0.3 * ((i * 7 + k * 13) as f64).sin())
                .collect();
            let d = offset(&z);
            assert!(
                (d - base).abs() <= 1e-8 * (1.0 + base.abs()),
                "{d} vs {base}"
            );
        }
    }

    #[test]
    fn layout_sizes_for_the_default_horizon() {
        let l = CondensedLayout::new(20, false);
        assert_eq!((l.n_var(), l.n_eq(), l.n_rows()), (100, 40, 240));
        let l = CondensedLayout::new(20, true);
        assert_eq!((l.n_var(), l.n_eq(), l.n_rows()), (120, 60, 260));
        assert_eq!(l.kinematic(), &[SY, YAW, SX]);
    }
}
