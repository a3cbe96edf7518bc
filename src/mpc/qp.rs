//! The Gauss–Newton QP of one SQP iteration, with a fixed sparsity pattern.
//!
//! The pattern (every entry that can ever be nonzero, including entries that are zero at the
//! current linearisation point, e.g. `∂yaw⁺/∂δ` at v = 0) is built once; each linearisation
//! rewrites values in place through precomputed positions, so clarabel's data-update API can
//! be used and its symbolic factorisation is reused for the life of the controller.
//!
//! With the cost an exact linear least-squares term, the Gauss–Newton Hessian is constant:
//! `P` never changes. `A` and `b` change with the linearisation point, `q` with the references.

// Index loops mirror the matrix and stage notation of the formulas (docs/mpc.md).
#![allow(clippy::needless_range_loop)]

use clarabel::algebra::CscMatrix;
use clarabel::solver::SupportedConeT;

use crate::mpc::ocp::{INPUT_ROWS, Layout, Ocp, STATE_ROWS};
use crate::vehicle::{A_MPC, DELTA, Input, NU, NX, OMEGA, Rk4, State, StepSensitivity, V};

/// Collects `(row, col)` entries and compresses them to CSC, remembering where each went.
#[derive(Default)]
pub(crate) struct PatternBuilder {
    rows: Vec<usize>,
    cols: Vec<usize>,
    values: Vec<f64>,
}

impl PatternBuilder {
    /// Adds an entry; returns its id (its position in `nzval` comes from `compress`).
    pub(crate) fn push(&mut self, row: usize, col: usize, value: f64) -> usize {
        self.rows.push(row);
        self.cols.push(col);
        self.values.push(value);
        self.rows.len() - 1
    }

    /// The six soft state constraints of one stage (row j at `row(j)`), in the stage's speed
    /// column `xv`, steering-angle column `xd` and slack column `s`, each row with the slack:
    /// the speed and steering rows with their constant coefficients, the lateral-acceleration
    /// rows 3 and 4 with their coefficients in v and δ left zero for the linearisation, and
    /// the slack's own row. Returns those varying entries (upper v, upper δ, lower v, lower δ).
    pub(crate) fn push_soft_state_stage(
        &mut self,
        row: impl Fn(usize) -> usize,
        xv: usize,
        xd: usize,
        s: usize,
    ) -> (usize, usize, usize, usize) {
        self.push(row(0), xv, -1.0);
        self.push(row(0), s, -1.0);
        self.push(row(1), xd, 1.0);
        self.push(row(1), s, -1.0);
        self.push(row(2), xd, -1.0);
        self.push(row(2), s, -1.0);
        let upper_v = self.push(row(3), xv, 0.0);
        let upper_delta = self.push(row(3), xd, 0.0);
        self.push(row(3), s, -1.0);
        let lower_v = self.push(row(4), xv, 0.0);
        let lower_delta = self.push(row(4), xd, 0.0);
        self.push(row(4), s, -1.0);
        self.push(row(5), s, -1.0);
        (upper_v, upper_delta, lower_v, lower_delta)
    }

    /// The CSC matrix and, for every pushed entry id, its position in `nzval`.
    pub(crate) fn compress(self, m: usize, n: usize) -> (CscMatrix<f64>, Vec<usize>) {
        let mut order: Vec<usize> = (0..self.rows.len()).collect();
        order.sort_by_key(|&e| (self.cols[e], self.rows[e]));
        let mut colptr = vec![0usize; n + 1];
        let mut rowval = Vec::with_capacity(order.len());
        let mut nzval = Vec::with_capacity(order.len());
        let mut position = vec![0usize; order.len()];
        for (nz, &e) in order.iter().enumerate() {
            if nz > 0 {
                let prev = order[nz - 1];
                assert!(
                    (self.cols[prev], self.rows[prev]) != (self.cols[e], self.rows[e]),
                    "duplicate QP pattern entry ({}, {})",
                    self.rows[e],
                    self.cols[e]
                );
            }
            colptr[self.cols[e] + 1] += 1;
            rowval.push(self.rows[e]);
            nzval.push(self.values[e]);
            position[e] = nz;
        }
        for j in 0..n {
            colptr[j + 1] += colptr[j];
        }
        (CscMatrix::new(m, n, colptr, rowval, nzval), position)
    }
}

/// Marks an entry that is structurally zero (not in the pattern).
pub(crate) const ABSENT: usize = usize::MAX;

/// Positions in `A.nzval` of the entries of one stage's dynamics Jacobian (`ABSENT` for the
/// structural zeros of [`Rk4::sensitivity_pattern`]).
#[derive(Debug, Clone, Copy)]
struct DynamicsSlots {
    a: [[usize; NX]; NX],
    b: [[usize; NU]; NX],
}

/// Positions of the linearised lateral-acceleration rows of one stage.
#[derive(Debug, Clone, Copy)]
struct LateralSlots {
    upper_v: usize,
    upper_delta: usize,
    lower_v: usize,
    lower_delta: usize,
}

/// QP data `min ½wᵀPw + qᵀw  s.t.  A w + s = b, s ∈ {0}^{n_eq} × R₊^{n_ineq}`, unscaled.
#[derive(Debug, Clone)]
pub struct QpData {
    layout: Layout,
    p: CscMatrix<f64>,
    q: Vec<f64>,
    a: CscMatrix<f64>,
    b: Vec<f64>,
    /// `b` as linearised at λ̄, before the x0 and λ parameters are inserted.
    b_base: Vec<f64>,
    /// `∂F/∂λ` per stage, for inserting λ into the dynamics rows of `b`.
    g: Vec<[f64; NX]>,
    /// The λ̄ of the linearisation.
    lambda_bar: f64,
    dynamics: Vec<DynamicsSlots>,
    lateral: Vec<LateralSlots>,
}

/// The initial-state rows and the dynamics rows of every stage (the Jacobian entries of
/// [`Rk4::sensitivity_pattern`] left zero for the linearisation, the identity in the next
/// state). Returns each stage's Jacobian slots (pattern entry ids).
fn push_dynamics_rows(pb: &mut PatternBuilder, l: &Layout) -> Vec<DynamicsSlots> {
    let n = l.horizon();
    let (pat_a, pat_b, _) = Rk4::sensitivity_pattern();
    let mut dyn_ids = Vec::with_capacity(n);
    for j in 0..NX {
        pb.push(l.row_x0(j), l.x(0) + j, 1.0);
    }
    for i in 0..n {
        let mut ids = DynamicsSlots {
            a: [[ABSENT; NX]; NX],
            b: [[ABSENT; NU]; NX],
        };
        for r in 0..NX {
            let row = l.row_dyn(i, r);
            for c in 0..NX {
                if pat_a[r][c] {
                    ids.a[r][c] = pb.push(row, l.x(i) + c, 0.0);
                }
            }
            for c in 0..NU {
                if pat_b[r][c] {
                    ids.b[r][c] = pb.push(row, l.u(i) + c, 0.0);
                }
            }
            pb.push(row, l.x(i + 1) + r, 1.0);
        }
        dyn_ids.push(ids);
    }
    dyn_ids
}

/// The input bounds of every stage: a_mpc upper and lower, ω upper and lower.
fn push_input_rows(pb: &mut PatternBuilder, l: &Layout) {
    let n = l.horizon();
    for i in 0..n {
        pb.push(l.row_input(i, 0), l.u(i) + A_MPC, 1.0);
        pb.push(l.row_input(i, 1), l.u(i) + A_MPC, -1.0);
        pb.push(l.row_input(i, 2), l.u(i) + OMEGA, 1.0);
        pb.push(l.row_input(i, 3), l.u(i) + OMEGA, -1.0);
    }
}

/// P: the constant Gauss–Newton Hessian, diagonal, every diagonal entry stored (slacks carry
/// explicit zeros so the pattern never depends on the weights).
fn cost_hessian(ocp: &Ocp, l: &Layout) -> CscMatrix<f64> {
    let n = l.horizon();
    let nv = l.n_var();
    let mut diag = vec![0.0; nv];
    for i in 0..=n {
        let w = if i < n { &ocp.q } else { &ocp.p };
        for j in 0..NX {
            diag[l.x(i) + j] = 2.0 * w[j];
        }
        if i < n {
            for j in 0..NU {
                diag[l.u(i) + j] = 2.0 * ocp.r[j];
            }
        }
    }
    CscMatrix::new(nv, nv, (0..=nv).collect(), (0..nv).collect(), diag)
}

impl QpData {
    /// The pattern for `ocp`, with the constant entries filled and the varying ones zero.
    pub fn new(ocp: &Ocp) -> Self {
        let l = ocp.layout;
        let n = l.horizon();
        let mut pb = PatternBuilder::default();
        let dyn_ids = push_dynamics_rows(&mut pb, &l);
        push_input_rows(&mut pb, &l);
        let lat_ids: Vec<_> = (1..=n)
            .map(|k| {
                let row = |j| l.row_state(k, j);
                pb.push_soft_state_stage(row, l.x(k) + V, l.x(k) + DELTA, l.slack(k))
            })
            .collect();
        debug_assert_eq!(STATE_ROWS, 6);
        debug_assert_eq!(INPUT_ROWS, 4);
        let (a, position) = pb.compress(l.n_rows(), l.n_var());
        let dynamics = dyn_ids
            .iter()
            .map(|ids| {
                let at = |e: usize| if e == ABSENT { ABSENT } else { position[e] };
                DynamicsSlots {
                    a: ids.a.map(|r| r.map(at)),
                    b: ids.b.map(|r| r.map(at)),
                }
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

        let nv = l.n_var();
        let p = cost_hessian(ocp, &l);

        Self {
            layout: l,
            p,
            q: vec![0.0; nv],
            a,
            b: vec![0.0; l.n_rows()],
            b_base: vec![0.0; l.n_rows()],
            g: vec![[0.0; NX]; n],
            lambda_bar: 0.0,
            dynamics,
            lateral,
        }
    }

    /// The layout.
    pub fn layout(&self) -> &Layout {
        &self.layout
    }
    /// P (upper triangle, CSC).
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

    /// Writes the Jacobians of the dynamics of stage i.
    pub(crate) fn set_dynamics(&mut self, i: usize, sens: &StepSensitivity) {
        let slots = &self.dynamics[i];
        let nz = &mut self.a.nzval;
        for r in 0..NX {
            for c in 0..NX {
                let pos = slots.a[r][c];
                if pos != ABSENT {
                    nz[pos] = -sens.a[r][c];
                } else {
                    debug_assert_eq!(sens.a[r][c], 0.0, "A[{r}][{c}] outside the pattern");
                }
            }
            for c in 0..NU {
                let pos = slots.b[r][c];
                if pos != ABSENT {
                    nz[pos] = -sens.b[r][c];
                } else {
                    debug_assert_eq!(sens.b[r][c], 0.0, "B[{r}][{c}] outside the pattern");
                }
            }
        }
        self.g[i] = sens.g;
    }

    /// Writes the gradient `(∂a_l/∂v, ∂a_l/∂δ)` of stage k (1..=N).
    pub(crate) fn set_lateral(&mut self, k: usize, d_v: f64, d_delta: f64) {
        let s = self.lateral[k - 1];
        let nz = &mut self.a.nzval;
        nz[s.upper_v] = d_v;
        nz[s.upper_delta] = d_delta;
        nz[s.lower_v] = -d_v;
        nz[s.lower_delta] = -d_delta;
    }

    /// `b = A·w̄ − c(w̄)`: the linearisation of `c(w) ≤ 0 / = 0` at `w̄` as `A w ≤ b / = b`.
    /// `c` holds the NLP constraints at `w̄` for x0 = 0 and λ = `lambda_bar`; the x0 rows are
    /// then zero and the λ correction is zero until [`QpData::set_parameters`].
    pub(crate) fn set_rhs(&mut self, w_bar: &[f64], c: &[f64], lambda_bar: f64) {
        self.lambda_bar = lambda_bar;
        self.b_base.copy_from_slice(c);
        for v in self.b_base.iter_mut() {
            *v = -*v;
        }
        let a = &self.a;
        for col in 0..a.n {
            let wj = w_bar[col];
            for nz in a.colptr[col]..a.colptr[col + 1] {
                self.b_base[a.rowval[nz]] += a.nzval[nz] * wj;
            }
        }
        self.b.copy_from_slice(&self.b_base);
    }

    /// Inserts the parameters: the measured state x0 (rows `x_0 = x0`) and the agent's λ
    /// (first order in `λ − λ̄` on the dynamics rows, exact when λ = λ̄ as in every SQP
    /// iteration after the first).
    pub(crate) fn set_parameters(&mut self, x0: &State, lambda: f64) {
        let l = self.layout;
        for j in 0..NX {
            self.b[l.row_x0(j)] = x0[j];
        }
        let dl = lambda - self.lambda_bar;
        for (i, g) in self.g.iter().enumerate() {
            for j in 0..NX {
                let row = l.row_dyn(i, j);
                self.b[row] = self.b_base[row] + g[j] * dl;
            }
        }
    }

    /// `q` for the references χ, μ: `−2Qχ`, `−2Rμ`, `−2Pχ_N`, and ρ on every slack.
    pub(crate) fn set_linear_cost(&mut self, ocp: &Ocp, x_ref: &[State], u_ref: &[Input]) {
        let l = self.layout;
        let n = l.horizon();
        for i in 0..=n {
            let w = if i < n { &ocp.q } else { &ocp.p };
            for j in 0..NX {
                self.q[l.x(i) + j] = -2.0 * w[j] * x_ref[i][j];
            }
            if i < n {
                for j in 0..NU {
                    self.q[l.u(i) + j] = -2.0 * ocp.r[j] * u_ref[i][j];
                }
            }
        }
        for k in 1..=n {
            self.q[l.slack(k)] = ocp.slack_penalty;
        }
    }
}

impl QpData {
    /// q as the `Vec` clarabel's update API takes.
    pub(crate) fn q_vec(&self) -> &Vec<f64> {
        &self.q
    }
    /// b as the `Vec` clarabel's update API takes.
    pub(crate) fn b_vec(&self) -> &Vec<f64> {
        &self.b
    }
}
