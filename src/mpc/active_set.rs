//! A dense dual active-set solver for small, strictly convex, inequality-constrained QPs that
//! are solved again and again with new linear terms and bounds:
//!
//! ```text
//! minimise ½ xᵀH x + fᵀx   subject to   A x ≤ b,      H ≻ 0 (n × n, dense), A (m × n).
//! ```
//!
//! The algorithm is the dual active-set method of Arnström, Bemporad and Axehill, "A dual
//! active-set solver for embedded quadratic programming using recursive LDLᵀ updates" (IEEE
//! TAC 67(8), 2022; "DAQP"). With `H = RᵀR` (Cholesky) and the transformed rows
//! `mᵢ = R⁻ᵀaᵢ`, the dual of the QP is `min ½λᵀMλ + dᵀλ, λ ≥ 0` with `M = [mᵢ·mⱼ]` and
//! `d = b − A x_u` (x_u the unconstrained minimiser), and `x = −R⁻¹(R⁻ᵀf + Σ λᵢ mᵢ)`. The method
//! keeps a working set W of constraints held as equalities with dual-feasible multipliers
//! (λ ≥ 0) and an LDLᵀ factorisation of `M_WW`, updated by one row when a constraint is added
//! and by a rank-one update when one is removed:
//!
//! - if the equality-constrained dual solution λ* on W is nonnegative it is taken; the most
//!   violated constraint outside W is added, or, if there is none (within
//!   `primal_tolerance`), x is optimal;
//! - otherwise λ moves towards λ* until the first multiplier reaches zero, and that
//!   constraint leaves W;
//! - a constraint that is linearly dependent on W (`M_WW` singular) moves λ along the null
//!   direction of `M` instead; if no multiplier decreases along it, the QP is infeasible.
//!
//! Why this algorithm here: in model predictive control consecutive QPs differ little, so the
//! optimal working set of the last one (shifted by one stage) is nearly the next one's, and a
//! hot-started solve is a handful of rank-one updates. The factorisation of H depends only on
//! H and is done once per matrix ([`ActiveSetSolver::setup`], or [`ActiveSetSolver::setup_csr`]
//! with the rows compressed); it exploits the envelope of H (a column's leading zeros stay zero
//! in R), so a block-diagonal part costs nothing. A transformed row `mᵢ` is computed when row i
//! first enters the working set after a setup, and kept until the next: most rows of an MPC QP
//! never do, and a solve for new `f` and `b` then costs a few triangular solves. A solve does
//! not allocate.
//!
//! Rows are scaled to unit Euclidean norm inside the solver (the tolerances are distances);
//! the multipliers returned are those of the rows as given.
//!
//! ```
//! use ac3mpc::mpc::active_set::{ActiveSetSettings, ActiveSetSolver, ActiveSetStatus};
//! // min ½(x₀² + x₁²) − x₀ − x₁  s.t.  x₀ + x₁ ≤ 1,  −x₀ ≤ 0
//! let mut qp = ActiveSetSolver::new(2, 2, ActiveSetSettings::default());
//! qp.setup(&[1.0, 0.0, 0.0, 1.0], &[1.0, 1.0, -1.0, 0.0])?;
//! let status = qp.solve(&[-1.0, -1.0], &[1.0, 0.0], &[]);
//! assert_eq!(status, ActiveSetStatus::Solved);
//! assert!((qp.x()[0] - 0.5).abs() < 1e-12 && (qp.x()[1] - 0.5).abs() < 1e-12);
//! assert!((qp.multipliers()[0] - 0.5).abs() < 1e-12);
//! assert_eq!(qp.working_set(), &[0]);
//! # Ok::<(), ac3mpc::mpc::active_set::ActiveSetError>(())
//! ```

// Index loops mirror the matrix notation of the algorithm.
#![allow(clippy::needless_range_loop)]

use std::ops::ControlFlow;

/// Why a solver could not be set up.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ActiveSetError {
    /// A matrix has the wrong number of entries.
    #[error("{what} has {got} entries, expected {expected}")]
    Dimension {
        /// Which argument.
        what: &'static str,
        /// Entries expected.
        expected: usize,
        /// Entries given.
        got: usize,
    },
    /// H is not (numerically) positive definite: the Cholesky pivot of `row` was not positive.
    #[error("H is not positive definite (Cholesky pivot {pivot:e} at row {row})")]
    NotPositiveDefinite {
        /// The failing row.
        row: usize,
        /// Its pivot.
        pivot: f64,
    },
    /// H or A contains a non-finite number.
    #[error("{0} contains a non-finite entry")]
    NonFinite(&'static str),
    /// A setting breaks its documented bound.
    #[error("active-set setting {field} = {value:e} is out of range: must be in [{lo:e}, {hi:e}]")]
    Setting {
        /// The setting.
        field: &'static str,
        /// Its value.
        value: f64,
        /// Lower bound.
        lo: f64,
        /// Upper bound.
        hi: f64,
    },
}

/// Outcome of [`ActiveSetSolver::solve`]. Only `Solved` leaves a solution in
/// [`ActiveSetSolver::x`]; on every other status `x` holds the last finite iterate and must not
/// be used as a solution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActiveSetStatus {
    /// Optimal within the tolerances.
    Solved,
    /// The iteration cap was reached.
    MaxIterations,
    /// The constraints are inconsistent (a dual direction of unbounded descent was found).
    Infeasible,
    /// `f` or `b` contained a non-finite number, or `setup` was not called.
    InvalidInput,
    /// A non-finite number appeared in the iteration (ill-conditioning beyond double precision).
    Numerical,
}

/// Settings of the active-set solver; see the [`ActiveSetSettings::builder`] for the documented
/// defaults.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActiveSetSettings {
    /// Iteration cap (additions and removals of constraints) per solve. Default 200.
    pub max_iterations: u32,
    /// A constraint counts as satisfied if it is violated by at most this distance (rows are
    /// scaled to unit norm). Default 1e-10.
    pub primal_tolerance: f64,
    /// A multiplier of the equality-constrained dual solution counts as nonnegative down to
    /// `−dual_tolerance`. Default 1e-12.
    pub dual_tolerance: f64,
    /// A constraint is treated as linearly dependent on the working set when its LDLᵀ pivot is
    /// below this fraction of its diagonal `mⱼ·mⱼ`. Default 1e-12.
    pub singular_tolerance: f64,
}

impl Default for ActiveSetSettings {
    fn default() -> Self {
        Self {
            max_iterations: 200,
            primal_tolerance: 1e-10,
            dual_tolerance: 1e-12,
            singular_tolerance: 1e-12,
        }
    }
}

impl ActiveSetSettings {
    /// A builder starting from the documented defaults; `build` validates.
    pub fn builder() -> ActiveSetSettingsBuilder {
        ActiveSetSettingsBuilder(Self::default())
    }

    /// Checks every setting against its bound.
    pub fn check(&self) -> Result<(), ActiveSetError> {
        let range = |field, value: f64, lo, hi| {
            if (lo..=hi).contains(&value) {
                Ok(())
            } else {
                Err(ActiveSetError::Setting {
                    field,
                    value,
                    lo,
                    hi,
                })
            }
        };
        range("max_iterations", self.max_iterations as f64, 1.0, 1e6)?;
        range("primal_tolerance", self.primal_tolerance, 1e-15, 1e-2)?;
        range("dual_tolerance", self.dual_tolerance, 0.0, 1e-2)?;
        range("singular_tolerance", self.singular_tolerance, 1e-16, 1e-2)
    }
}

/// Builds [`ActiveSetSettings`].
#[derive(Debug, Clone, Copy)]
pub struct ActiveSetSettingsBuilder(ActiveSetSettings);

impl ActiveSetSettingsBuilder {
    /// Iteration cap per solve.
    pub fn max_iterations(mut self, v: u32) -> Self {
        self.0.max_iterations = v;
        self
    }
    /// Primal feasibility tolerance (distance).
    pub fn primal_tolerance(mut self, v: f64) -> Self {
        self.0.primal_tolerance = v;
        self
    }
    /// Dual feasibility tolerance.
    pub fn dual_tolerance(mut self, v: f64) -> Self {
        self.0.dual_tolerance = v;
        self
    }
    /// Relative pivot below which a constraint is dependent on the working set.
    pub fn singular_tolerance(mut self, v: f64) -> Self {
        self.0.singular_tolerance = v;
        self
    }
    /// Validates and returns the settings.
    pub fn build(self) -> Result<ActiveSetSettings, ActiveSetError> {
        self.0.check()?;
        Ok(self.0)
    }
}

/// The solver: dimensions fixed at construction, every buffer allocated there.
#[derive(Debug, Clone)]
pub struct ActiveSetSolver {
    n: usize,
    m: usize,
    settings: ActiveSetSettings,
    ready: bool,
    /// Upper-triangular Cholesky factor R of H, `H = RᵀR`, column-major (column j at
    /// `r[j n..]`): rows `first[j]..=j` of column j are its envelope, zero above.
    r: Vec<f64>,
    first: Vec<usize>,
    /// The rows of A scaled to unit norm, compressed (CSR).
    row_ptr: Vec<usize>,
    col: Vec<usize>,
    val: Vec<f64>,
    /// 1/‖aᵢ‖.
    row_scale: Vec<f64>,
    /// `mᵢ = R⁻ᵀ aᵢ/‖aᵢ‖`, row-major m × n, computed when row i first enters the working set
    /// (`m_ready`); entries outside `m_start[i]..m_end[i]` are zero.
    mrow: Vec<f64>,
    m_start: Vec<usize>,
    m_end: Vec<usize>,
    m_ready: Vec<bool>,
    /// Scaled b of the current solve.
    b: Vec<f64>,
    /// `R⁻ᵀ f`.
    v: Vec<f64>,
    /// The current primal iterate.
    x: Vec<f64>,
    /// Scratch of length n.
    y: Vec<f64>,
    /// Working set (row indices) in factorisation order.
    work: Vec<usize>,
    in_work: Vec<bool>,
    /// Multipliers (scaled rows) by working-set position.
    lambda: Vec<f64>,
    lambda_star: Vec<f64>,
    /// Unit lower-triangular L of `M_WW = L D Lᵀ`, row-major with stride `cap`.
    l: Vec<f64>,
    dgl: Vec<f64>,
    /// Scratch of length `cap`.
    t: Vec<f64>,
    /// Multipliers of the rows as given (length m), after a solve.
    multipliers: Vec<f64>,
    cap: usize,
    iterations: u32,
}

impl ActiveSetSolver {
    /// A solver for QPs with `n` variables and `m` inequality rows.
    pub fn new(n: usize, m: usize, settings: ActiveSetSettings) -> Self {
        // At most n linearly independent rows can be in the working set, plus one pending
        // dependent row.
        let cap = n.min(m) + 1;
        Self {
            n,
            m,
            settings,
            ready: false,
            r: vec![0.0; n * n],
            first: vec![0; n],
            row_ptr: vec![0; m + 1],
            col: vec![0; m * n],
            val: vec![0.0; m * n],
            row_scale: vec![0.0; m],
            mrow: vec![0.0; m * n],
            m_start: vec![0; m],
            m_end: vec![0; m],
            m_ready: vec![false; m],
            b: vec![0.0; m],
            v: vec![0.0; n],
            x: vec![0.0; n],
            y: vec![0.0; n],
            work: Vec::with_capacity(cap),
            in_work: vec![false; m],
            lambda: vec![0.0; cap],
            lambda_star: vec![0.0; cap],
            l: vec![0.0; cap * cap],
            dgl: vec![0.0; cap],
            t: vec![0.0; cap],
            multipliers: vec![0.0; m],
            cap,
            iterations: 0,
        }
    }

    /// Number of variables.
    pub fn n(&self) -> usize {
        self.n
    }
    /// Number of inequality rows.
    pub fn m(&self) -> usize {
        self.m
    }
    /// The settings.
    pub fn settings(&self) -> &ActiveSetSettings {
        &self.settings
    }
    /// Replaces the settings (no allocation).
    pub fn set_settings(&mut self, settings: ActiveSetSettings) {
        self.settings = settings;
    }

    /// Factorises H (dense row-major n × n, symmetric; its upper triangle is read) and takes
    /// the rows of A (dense row-major m × n). No allocation. An all-zero row of A is kept as
    /// the constraint `0 ≤ b`.
    pub fn setup(&mut self, h: &[f64], a: &[f64]) -> Result<(), ActiveSetError> {
        let (n, m) = (self.n, self.m);
        self.ready = false;
        if a.len() != m * n {
            return Err(ActiveSetError::Dimension {
                what: "A",
                expected: m * n,
                got: a.len(),
            });
        }
        let mut nz = 0;
        for i in 0..m {
            self.row_ptr[i] = nz;
            for (j, &v) in a[i * n..(i + 1) * n].iter().enumerate() {
                if v != 0.0 {
                    self.col[nz] = j;
                    self.val[nz] = v;
                    nz += 1;
                }
            }
        }
        self.row_ptr[m] = nz;
        self.factor_and_scale(h)
    }

    /// [`ActiveSetSolver::setup`] with the rows of A compressed: row i has the entries
    /// `val[row_ptr[i]..row_ptr[i + 1]]` in the columns `col[..]` (increasing, no repeats),
    /// `row_ptr` of length m + 1. Work O(envelope of H × n) for the factorisation plus
    /// O(nnz(A)); no allocation.
    pub fn setup_csr(
        &mut self,
        h: &[f64],
        row_ptr: &[usize],
        col: &[usize],
        val: &[f64],
    ) -> Result<(), ActiveSetError> {
        let (n, m) = (self.n, self.m);
        self.ready = false;
        let nnz = row_ptr.last().copied().unwrap_or(usize::MAX);
        if row_ptr.len() != m + 1 || nnz > m * n || col.len() < nnz || val.len() < nnz {
            return Err(ActiveSetError::Dimension {
                what: "A (compressed rows)",
                expected: m + 1,
                got: row_ptr.len(),
            });
        }
        for i in 0..m {
            let (lo, hi) = (row_ptr[i], row_ptr[i + 1]);
            let ordered = lo <= hi
                && col[lo..hi].iter().all(|&c| c < n)
                && col[lo..hi].windows(2).all(|w| w[0] < w[1]);
            if !ordered {
                return Err(ActiveSetError::Dimension {
                    what: "A row (columns increasing and below n)",
                    expected: n,
                    got: i,
                });
            }
        }
        self.row_ptr.copy_from_slice(row_ptr);
        self.col[..nnz].copy_from_slice(&col[..nnz]);
        self.val[..nnz].copy_from_slice(&val[..nnz]);
        self.factor_and_scale(h)
    }

    /// Cholesky of H and the row scaling of the compressed rows in `row_ptr`, `col`, `val`.
    fn factor_and_scale(&mut self, h: &[f64]) -> Result<(), ActiveSetError> {
        let (n, m) = (self.n, self.m);
        if h.len() != n * n {
            return Err(ActiveSetError::Dimension {
                what: "H",
                expected: n * n,
                got: h.len(),
            });
        }
        if !h.iter().all(|v| v.is_finite()) {
            return Err(ActiveSetError::NonFinite("H"));
        }
        if !self.val[..self.row_ptr[m]].iter().all(|v| v.is_finite()) {
            return Err(ActiveSetError::NonFinite("A"));
        }
        // Envelope: the first nonzero of each column of H's upper triangle.
        for j in 0..n {
            self.first[j] = (0..j).find(|&k| h[k * n + j] != 0.0).unwrap_or(j);
        }
        // Cholesky H = RᵀR, R upper, column-major, inside the envelope:
        // R_ij = (H_ij − Σ_k R_ki R_kj) / R_ii over k ≥ max(first_i, first_j).
        let r = &mut self.r;
        for j in 0..n {
            let fj = self.first[j];
            r[j * n..(j + 1) * n].fill(0.0);
            for i in fj..=j {
                let lo = self.first[i].max(fj);
                let (ci, cj) = (i * n, j * n);
                let mut s = h[i * n + j];
                for k in lo..i {
                    s -= r[ci + k] * r[cj + k];
                }
                if i == j {
                    if s.is_nan() || s <= f64::EPSILON * h[j * n + j].abs() || s <= 0.0 {
                        return Err(ActiveSetError::NotPositiveDefinite { row: j, pivot: s });
                    }
                    r[cj + j] = s.sqrt();
                } else {
                    r[cj + i] = s / r[ci + i];
                }
            }
        }
        // Rows: scale to unit norm; their transforms are computed on first use.
        for i in 0..m {
            let (lo, hi) = (self.row_ptr[i], self.row_ptr[i + 1]);
            let norm = self.val[lo..hi].iter().map(|v| v * v).sum::<f64>().sqrt();
            let s = if norm > 0.0 { 1.0 / norm } else { 0.0 };
            self.row_scale[i] = s;
            for v in &mut self.val[lo..hi] {
                *v *= s;
            }
        }
        self.m_ready.fill(false);
        self.ready = true;
        Ok(())
    }

    /// Computes `mᵢ = R⁻ᵀ aᵢ` (scaled row) if it is not yet: a forward solve that starts at
    /// the row's first entry and skips every column whose envelope misses the nonzeros so far.
    fn ensure_m(&mut self, i: usize) {
        if self.m_ready[i] {
            return;
        }
        let n = self.n;
        let (lo, hi) = (self.row_ptr[i], self.row_ptr[i + 1]);
        let mi = &mut self.mrow[i * n..(i + 1) * n];
        mi.fill(0.0);
        if lo == hi {
            self.m_start[i] = 0;
            self.m_end[i] = 0;
            self.m_ready[i] = true;
            return;
        }
        for nz in lo..hi {
            mi[self.col[nz]] = self.val[nz];
        }
        let start = self.col[lo];
        let mut end = self.col[hi - 1] + 1;
        for j in start..n {
            let k_lo = self.first[j].max(start);
            let k_hi = j.min(end);
            let cj = j * n;
            let mut s = mi[j];
            for k in k_lo..k_hi {
                s -= self.r[cj + k] * mi[k];
            }
            let v = s / self.r[cj + j];
            mi[j] = v;
            if v != 0.0 && j >= end {
                end = j + 1;
            }
        }
        self.m_start[i] = start;
        self.m_end[i] = end;
        self.m_ready[i] = true;
    }

    /// The primal solution of the last solve (valid if it returned `Solved`).
    pub fn x(&self) -> &[f64] {
        &self.x
    }
    /// The multipliers of the rows as given (`H x + f + Aᵀλ = 0`, λ ≥ 0) of the last solve.
    pub fn multipliers(&self) -> &[f64] {
        &self.multipliers
    }
    /// The final working set of the last solve (row indices, factorisation order): the rows
    /// held as equalities. Feed it (or a shifted copy) to the next [`ActiveSetSolver::solve`].
    pub fn working_set(&self) -> &[usize] {
        &self.work
    }
    /// Iterations of the last solve.
    pub fn iterations(&self) -> u32 {
        self.iterations
    }

    /// Solves for linear term `f` (length n) and bounds `b` (length m), hot-started from the
    /// working set `warm` (row indices; out-of-range, repeated and dependent rows are skipped).
    /// No allocation.
    pub fn solve(&mut self, f: &[f64], b: &[f64], warm: &[usize]) -> ActiveSetStatus {
        self.iterations = 0;
        self.clear_working_set();
        self.multipliers.fill(0.0);
        if let Err(status) = self.load(f, b) {
            return status;
        }
        self.hot_start(warm);
        // Whether the last row of `work` is dependent on the others (not in the factorisation).
        let mut singular = false;
        loop {
            if self.iterations >= self.settings.max_iterations {
                self.primal();
                return ActiveSetStatus::MaxIterations;
            }
            self.iterations += 1;
            let k = self.work.len();
            let next = if singular {
                self.null_direction_step(k)
            } else {
                self.dual_step(k)
            };
            match next {
                ControlFlow::Continue(dependent) => singular = dependent,
                ControlFlow::Break(status) => return status,
            }
        }
    }

    /// Checks `f` and `b`, scales `b` with the rows and computes v = R⁻ᵀ f.
    fn load(&mut self, f: &[f64], b: &[f64]) -> Result<(), ActiveSetStatus> {
        let (n, m) = (self.n, self.m);
        if !self.ready
            || f.len() != n
            || b.len() != m
            || !f.iter().all(|v| v.is_finite())
            || !b.iter().all(|v| v.is_finite())
        {
            return Err(ActiveSetStatus::InvalidInput);
        }
        for i in 0..m {
            self.b[i] = b[i] * self.row_scale[i];
            if self.row_scale[i] == 0.0 && b[i] < -self.settings.primal_tolerance {
                return Err(ActiveSetStatus::Infeasible);
            }
        }
        for j in 0..n {
            let cj = j * n;
            let mut s = f[j];
            for k in self.first[j]..j {
                s -= self.r[cj + k] * self.v[k];
            }
            self.v[j] = s / self.r[cj + j];
        }
        Ok(())
    }

    /// Factors the rows of `warm` into the working set with zero multipliers, skipping
    /// out-of-range, repeated, empty and dependent rows.
    fn hot_start(&mut self, warm: &[usize]) {
        let m = self.m;
        for &j in warm {
            if j < m
                && !self.in_work[j]
                && self.row_scale[j] > 0.0
                && self.work.len() + 1 < self.cap
            {
                let k = self.work.len();
                if self.append(j) {
                    self.lambda[k] = 0.0;
                } else {
                    self.work.pop();
                    self.in_work[j] = false;
                }
            }
        }
    }

    /// One iteration with the `k` rows of W factorised: λ* = −M_WW⁻¹ d_W with
    /// d_i = b_i + mᵢ·v. If no multiplier of λ* is negative, the primal follows and the most
    /// violated row outside W is added (none: solved); otherwise λ steps towards λ* until the
    /// first multiplier reaches zero and that row is dropped. Continues with whether the row
    /// added is dependent on W; breaks with the final status.
    fn dual_step(&mut self, k: usize) -> ControlFlow<ActiveSetStatus, bool> {
        let dtol = self.settings.dual_tolerance;
        for p in 0..k {
            let i = self.work[p];
            self.t[p] = -(self.b[i] + self.dot_mv(i));
        }
        self.ldl_solve(k);
        let mut blocked = false;
        for p in 0..k {
            self.lambda_star[p] = self.t[p];
            if self.t[p] < -dtol {
                blocked = true;
            }
        }
        if !self.lambda_star[..k].iter().all(|v| v.is_finite()) {
            self.primal();
            return ControlFlow::Break(ActiveSetStatus::Numerical);
        }
        if blocked {
            self.step_to_blocking_multiplier(k, dtol);
            return ControlFlow::Continue(false);
        }
        for p in 0..k {
            self.lambda[p] = self.lambda_star[p].max(0.0);
        }
        self.primal();
        if !self.x.iter().all(|v| v.is_finite()) {
            return ControlFlow::Break(ActiveSetStatus::Numerical);
        }
        let add = self.most_violated_row();
        if add == usize::MAX {
            self.finish();
            return ControlFlow::Break(ActiveSetStatus::Solved);
        }
        if self.work.len() + 1 > self.cap {
            return ControlFlow::Break(ActiveSetStatus::Numerical);
        }
        self.lambda[k] = 0.0;
        ControlFlow::Continue(!self.append(add))
    }

    /// The row outside W violated most beyond the primal tolerance at the current primal
    /// (`usize::MAX` if none is).
    fn most_violated_row(&self) -> usize {
        let mut worst = self.settings.primal_tolerance;
        let mut add = usize::MAX;
        for i in 0..self.m {
            if self.in_work[i] || self.row_scale[i] == 0.0 {
                continue;
            }
            let mut ax = 0.0;
            for nz in self.row_ptr[i]..self.row_ptr[i + 1] {
                ax += self.val[nz] * self.x[self.col[nz]];
            }
            let violation = ax - self.b[i];
            if violation > worst {
                worst = violation;
                add = i;
            }
        }
        add
    }

    /// Steps λ towards λ* until the first multiplier reaches zero, and drops its row.
    fn step_to_blocking_multiplier(&mut self, k: usize, dtol: f64) {
        let mut alpha = f64::INFINITY;
        let mut drop = usize::MAX;
        for p in 0..k {
            let step = self.lambda_star[p] - self.lambda[p];
            if step < 0.0 && self.lambda_star[p] < -dtol {
                let a = self.lambda[p] / -step;
                if a < alpha {
                    alpha = a;
                    drop = p;
                }
            }
        }
        let alpha = alpha.min(1.0);
        for p in 0..k {
            self.lambda[p] += alpha * (self.lambda_star[p] - self.lambda[p]);
        }
        self.remove(drop);
    }

    /// One iteration with the last row j of the `k` in W dependent on the others:
    /// p = (−M_W'W'⁻¹ M_W'j, 1) is a null direction of M, and moving λ along it lowers the
    /// dual objective until a multiplier of W' reaches zero (none: the QP is infeasible). The
    /// blocking row is removed and j factored in again; continues with whether j is still
    /// dependent.
    fn null_direction_step(&mut self, k: usize) -> ControlFlow<ActiveSetStatus, bool> {
        let kk = k - 1;
        let j = self.work[kk];
        for p in 0..kk {
            self.t[p] = -self.dot_mm(self.work[p], j);
        }
        self.ldl_solve(kk);
        let mut alpha = f64::INFINITY;
        let mut drop = usize::MAX;
        for p in 0..kk {
            if self.t[p] < 0.0 {
                let a = self.lambda[p] / -self.t[p];
                if a < alpha {
                    alpha = a;
                    drop = p;
                }
            }
        }
        if drop == usize::MAX {
            self.primal();
            return ControlFlow::Break(ActiveSetStatus::Infeasible);
        }
        for p in 0..kk {
            self.lambda[p] += alpha * self.t[p];
        }
        self.lambda[kk] += alpha;
        self.lambda[drop] = 0.0;
        // Remove the blocking row, then try to factor j in again.
        let lj = self.lambda[kk];
        self.work.pop();
        self.remove(drop);
        let k2 = self.work.len();
        self.in_work[j] = false;
        self.lambda[k2] = lj;
        ControlFlow::Continue(!self.append(j))
    }

    fn clear_working_set(&mut self) {
        for &i in &self.work {
            self.in_work[i] = false;
        }
        self.work.clear();
    }

    /// `mᵢ·v` (`mᵢ` computed).
    fn dot_mv(&self, i: usize) -> f64 {
        let n = self.n;
        let mi = &self.mrow[i * n..(i + 1) * n];
        (self.m_start[i]..self.m_end[i])
            .map(|c| mi[c] * self.v[c])
            .sum()
    }

    /// `mᵢ·mⱼ` (both computed).
    fn dot_mm(&self, i: usize, j: usize) -> f64 {
        let n = self.n;
        let start = self.m_start[i].max(self.m_start[j]);
        let end = self.m_end[i].min(self.m_end[j]);
        let (mi, mj) = (
            &self.mrow[i * n..(i + 1) * n],
            &self.mrow[j * n..(j + 1) * n],
        );
        (start..end.max(start)).map(|c| mi[c] * mj[c]).sum()
    }

    /// Pushes row j onto W and appends it to the factorisation. Returns false (j stays the
    /// last row of W, unfactored) if it is dependent on the rows before it.
    fn append(&mut self, j: usize) -> bool {
        self.ensure_m(j);
        let k = self.work.len();
        let cap = self.cap;
        let mut lead = k;
        for p in 0..k {
            self.t[p] = self.dot_mm(self.work[p], j);
            if self.t[p] != 0.0 && lead == k {
                lead = p;
            }
        }
        // Forward solve L y = c (zero up to the first nonzero of c); l = D⁻¹ y;
        // pivot = M_jj − Σ y²/D.
        let mut pivot = self.dot_mm(j, j);
        let diag = pivot;
        for p in lead..k {
            let mut s = self.t[p];
            for q in lead..p {
                s -= self.l[p * cap + q] * self.t[q];
            }
            self.t[p] = s;
        }
        for p in 0..k {
            let lp = self.t[p] / self.dgl[p];
            self.l[k * cap + p] = lp;
            pivot -= lp * self.t[p];
        }
        self.work.push(j);
        self.in_work[j] = true;
        if pivot.is_nan() || pivot <= self.settings.singular_tolerance * diag {
            return false;
        }
        self.l[k * cap + k] = 1.0;
        self.dgl[k] = pivot;
        true
    }

    /// Removes working-set position `q` (factored): its row and column leave L, and the
    /// trailing block takes the rank-one update `L₃₃D₃L₃₃ᵀ + d_q l₃l₃ᵀ`.
    fn remove(&mut self, q: usize) {
        let k = self.work.len();
        let cap = self.cap;
        let mut alpha = self.dgl[q];
        // w = l₃ in t.
        for r in q + 1..k {
            self.t[r] = self.l[r * cap + q];
        }
        for i in q + 1..k {
            let p = self.t[i];
            let d_new = self.dgl[i] + alpha * p * p;
            let beta = p * alpha / d_new;
            alpha = self.dgl[i] * alpha / d_new;
            self.dgl[i] = d_new;
            for r in i + 1..k {
                self.t[r] -= p * self.l[r * cap + i];
                self.l[r * cap + i] += beta * self.t[r];
            }
        }
        // Close the gap: rows and columns after q move up and left by one.
        for r in q + 1..k {
            for c in 0..q {
                self.l[(r - 1) * cap + c] = self.l[r * cap + c];
            }
            for c in q + 1..=r {
                self.l[(r - 1) * cap + c - 1] = self.l[r * cap + c];
            }
            self.dgl[r - 1] = self.dgl[r];
            self.lambda[r - 1] = self.lambda[r];
        }
        let row = self.work.remove(q);
        self.in_work[row] = false;
    }

    /// Solves `L D Lᵀ z = t` in place on `t[..k]`.
    fn ldl_solve(&mut self, k: usize) {
        let cap = self.cap;
        for p in 0..k {
            let mut s = self.t[p];
            for q in 0..p {
                s -= self.l[p * cap + q] * self.t[q];
            }
            self.t[p] = s;
        }
        for p in 0..k {
            self.t[p] /= self.dgl[p];
        }
        for p in (0..k).rev() {
            let mut s = self.t[p];
            for q in p + 1..k {
                s -= self.l[q * cap + p] * self.t[q];
            }
            self.t[p] = s;
        }
    }

    /// `x = −R⁻¹(v + Σ_W λᵢ mᵢ)` for the factored part of W.
    fn primal(&mut self) {
        let n = self.n;
        self.y.copy_from_slice(&self.v);
        let factored = self.work.len();
        for p in 0..factored {
            let (i, lp) = (self.work[p], self.lambda[p]);
            if lp != 0.0 {
                let mi = &self.mrow[i * n..(i + 1) * n];
                for c in self.m_start[i]..self.m_end[i] {
                    self.y[c] += lp * mi[c];
                }
            }
        }
        // R x = y by columns (column j of R is contiguous, its envelope starts at first[j]).
        for j in (0..n).rev() {
            let cj = j * n;
            let xj = self.y[j] / self.r[cj + j];
            self.x[j] = xj;
            if xj != 0.0 {
                for k in self.first[j]..j {
                    self.y[k] -= self.r[cj + k] * xj;
                }
            }
        }
        for v in self.x.iter_mut() {
            *v = -*v;
        }
    }

    fn finish(&mut self) {
        for (p, &i) in self.work.iter().enumerate() {
            self.multipliers[i] = self.lambda[p] * self.row_scale[i];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clarabel::algebra::CscMatrix;
    use clarabel::solver::{
        DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
    };
    use proptest::prelude::*;

    /// A random QP: dense SPD H, box rows ±xᵢ ≤ uᵢ and general rows feasible at a random
    /// interior point.
    #[derive(Debug, Clone)]
    struct Qp {
        n: usize,
        m: usize,
        h: Vec<f64>,
        f: Vec<f64>,
        a: Vec<f64>,
        b: Vec<f64>,
        /// A lower bound on the smallest eigenvalue of H.
        mu: f64,
    }

    fn qp_strategy() -> impl Strategy<Value = Qp> {
        (1usize..12, 0usize..16, any::<u64>()).prop_map(|(n, general, seed)| {
            let mut state = seed | 1;
            let mut rnd = move || {
                // xorshift64*: deterministic from the proptest seed.
                state ^= state >> 12;
                state ^= state << 25;
                state ^= state >> 27;
                (state.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11) as f64 / (1u64 << 53) as f64 * 2.0
                    - 1.0
            };
            let g: Vec<f64> = (0..n * n).map(|_| rnd()).collect();
            let mut h = vec![0.0; n * n];
            let shift = 0.05 + rnd().abs();
            for i in 0..n {
                for j in 0..n {
                    h[i * n + j] = (0..n).map(|k| g[i * n + k] * g[j * n + k]).sum::<f64>();
                }
                h[i * n + i] += shift;
            }
            let f: Vec<f64> = (0..n).map(|_| 5.0 * rnd()).collect();
            let x_feasible: Vec<f64> = (0..n).map(|_| 0.5 * rnd()).collect();
            let m = 2 * n + general;
            let mut a = vec![0.0; m * n];
            let mut b = vec![0.0; m];
            for i in 0..n {
                let u = 0.6 + rnd().abs();
                a[(2 * i) * n + i] = 1.0;
                b[2 * i] = u;
                a[(2 * i + 1) * n + i] = -1.0;
                b[2 * i + 1] = u;
            }
            for r in 2 * n..m {
                let row = &mut a[r * n..(r + 1) * n];
                for v in row.iter_mut() {
                    *v = 3.0 * rnd();
                }
                let ax: f64 = row.iter().zip(&x_feasible).map(|(a, x)| a * x).sum();
                b[r] = ax + 0.5 * rnd().abs();
            }
            Qp {
                n,
                m,
                h,
                f,
                a,
                b,
                mu: shift,
            }
        })
    }

    /// clarabel at tolerance 1e-10 on the same QP: primal and multipliers.
    fn clarabel_solve(qp: &Qp) -> (Vec<f64>, Vec<f64>) {
        let (n, m) = (qp.n, qp.m);
        let mut pc = vec![0usize];
        let (mut pr, mut pv) = (vec![], vec![]);
        for j in 0..n {
            for i in 0..=j {
                pr.push(i);
                pv.push(qp.h[i * n + j]);
            }
            pc.push(pr.len());
        }
        let p = CscMatrix::new(n, n, pc, pr, pv);
        let mut ac = vec![0usize];
        let (mut ar, mut av) = (vec![], vec![]);
        for j in 0..n {
            for i in 0..m {
                if qp.a[i * n + j] != 0.0 {
                    ar.push(i);
                    av.push(qp.a[i * n + j]);
                }
            }
            ac.push(ar.len());
        }
        let a = CscMatrix::new(m, n, ac, ar, av);
        let settings = DefaultSettingsBuilder::default()
            .verbose(false)
            .tol_gap_abs(1e-10)
            .tol_gap_rel(1e-10)
            .tol_feas(1e-10)
            .max_iter(200)
            .build()
            .unwrap();
        let cones = [SupportedConeT::NonnegativeConeT(m)];
        let mut s = DefaultSolver::new(&p, &qp.f, &a, &qp.b, &cones, settings).unwrap();
        s.solve();
        assert_eq!(s.solution.status, SolverStatus::Solved);
        (s.solution.x.clone(), s.solution.z.clone())
    }

    fn objective(qp: &Qp, x: &[f64]) -> f64 {
        let n = qp.n;
        let mut v = 0.0;
        for i in 0..n {
            v += qp.f[i] * x[i];
            for j in 0..n {
                v += 0.5 * x[i] * qp.h[i * n + j] * x[j];
            }
        }
        v
    }

    /// Stationarity, primal feasibility, dual feasibility and complementarity, ∞-norms.
    fn kkt(qp: &Qp, x: &[f64], lambda: &[f64]) -> [f64; 4] {
        let n = qp.n;
        let mut stat: f64 = 0.0;
        for i in 0..n {
            let mut g = qp.f[i];
            for j in 0..n {
                g += qp.h[i * n + j] * x[j];
            }
            for r in 0..qp.m {
                g += qp.a[r * n + i] * lambda[r];
            }
            stat = stat.max(g.abs());
        }
        let (mut feas, mut dual, mut comp): (f64, f64, f64) = (0.0, 0.0, 0.0);
        for r in 0..qp.m {
            let ax: f64 = (0..n).map(|j| qp.a[r * n + j] * x[j]).sum();
            feas = feas.max(ax - qp.b[r]);
            dual = dual.max(-lambda[r]);
            comp = comp.max((lambda[r] * (ax - qp.b[r])).abs());
        }
        [stat, feas, dual, comp]
    }

    fn solved(qp: &Qp) -> ActiveSetSolver {
        let mut s = ActiveSetSolver::new(qp.n, qp.m, ActiveSetSettings::default());
        s.setup(&qp.h, &qp.a).unwrap();
        assert_eq!(s.solve(&qp.f, &qp.b, &[]), ActiveSetStatus::Solved);
        s
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(300))]

        #[test]
        fn random_strictly_convex_qps_match_clarabel(qp in qp_strategy()) {
            let s = solved(&qp);
            let (reference, reference_z) = clarabel_solve(&qp);
            // The active-set solution satisfies the KKT conditions to rounding ...
            let [stat, feas, dual, comp] = kkt(&qp, s.x(), s.multipliers());
            prop_assert!(stat <= 1e-9 && feas <= 1e-9 && dual <= 0.0 && comp <= 1e-9,
                "KKT {stat:e} {feas:e} {dual:e} {comp:e}");
            let (fa, fc) = (objective(&qp, s.x()), objective(&qp, &reference));
            prop_assert!((fa - fc).abs() <= 1e-9 * (1.0 + fc.abs()), "objective {fa} vs {fc}");
            // ... and is clarabel's to 1e-7 relative, or clarabel's objective is above it by
            // enough to explain the distance: with H ⪰ μI, a feasible x has
            // ‖x − x*‖² ≤ 2(f(x) − f(x*))/μ. (Measured: where |Δx| exceeds 1e-7, clarabel's
            // complementarity residual is ~1e-10 and its objective ~1e-11 above the active
            // set's, whose KKT residuals are ~1e-15.)
            let scale = reference.iter().fold(1.0f64, |a, v| a.max(v.abs()));
            let dx = s.x().iter().zip(&reference).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
            let [_, rf, _, _] = kkt(&qp, &reference, &reference_z);
            let explained = rf <= 1e-12 && dx * dx <= 2.0 * (fc - fa).max(0.0) / qp.mu + 1e-18;
            prop_assert!(dx <= 1e-7 * scale || explained,
                "|Δx| = {dx:e}, clarabel's objective {fc} vs {fa}");
        }

        #[test]
        fn a_hot_start_from_any_set_reaches_the_same_optimum(qp in qp_strategy(), pick in any::<u64>()) {
            let cold = solved(&qp);
            let warm: Vec<usize> = (0..qp.m).filter(|i| (pick >> (i % 64)) & 1 == 1).collect();
            let mut s = ActiveSetSolver::new(qp.n, qp.m, ActiveSetSettings::default());
            s.setup(&qp.h, &qp.a).unwrap();
            prop_assert_eq!(s.solve(&qp.f, &qp.b, &warm), ActiveSetStatus::Solved);
            let dx = s.x().iter().zip(cold.x()).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
            prop_assert!(dx <= 1e-9, "|Δx| = {dx:e}");
            // Hot-started from its own optimal set it is done in one iteration.
            let own = cold.working_set().to_vec();
            prop_assert_eq!(s.solve(&qp.f, &qp.b, &own), ActiveSetStatus::Solved);
            prop_assert_eq!(s.iterations(), 1);
        }

        #[test]
        fn repeated_and_parallel_rows_do_not_change_the_optimum(qp in qp_strategy()) {
            // Every row twice, and once more scaled by 3: degenerate working sets throughout.
            let (n, m) = (qp.n, qp.m);
            let mut a = qp.a.clone();
            a.extend_from_slice(&qp.a);
            a.extend(qp.a.iter().map(|v| 3.0 * v));
            let mut b = qp.b.clone();
            b.extend_from_slice(&qp.b);
            b.extend(qp.b.iter().map(|v| 3.0 * v));
            let tripled = Qp { n, m: 3 * m, h: qp.h.clone(), f: qp.f.clone(), a, b, mu: qp.mu };
            let s = solved(&tripled);
            let single = solved(&qp);
            let dx = s.x().iter().zip(single.x()).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
            prop_assert!(dx <= 1e-9, "|Δx| = {dx:e}");
            let [stat, feas, dual, comp] = kkt(&tripled, s.x(), s.multipliers());
            prop_assert!(stat <= 1e-9 && feas <= 1e-9 && dual <= 0.0 && comp <= 1e-9);
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(200))]

        /// Tight bounds: both rows of a box pair hold one value (lo = hi, the pair is a
        /// hidden equality, as a_mpc with equal bounds would be). The multipliers of the pair
        /// are not unique; the optimum is, and it satisfies the KKT conditions.
        #[test]
        fn a_box_pair_with_equal_bounds_fixes_its_variable(qp in qp_strategy(), pick in any::<usize>()) {
            let mut qp = qp;
            let i = pick % qp.n;
            let n = qp.n;
            // Fix x_i at its value in the optimum: the QP stays feasible and its optimum
            // stays where it was, now with both rows of the pair active.
            let free = solved(&qp);
            let c = free.x()[i];
            qp.b[2 * i] = c;
            qp.b[2 * i + 1] = -c;
            let s = solved(&qp);
            prop_assert!((s.x()[i] - c).abs() <= 1e-9, "x_{i} = {} vs {c}", s.x()[i]);
            let [stat, feas, dual, comp] = kkt(&qp, s.x(), s.multipliers());
            prop_assert!(stat <= 1e-9 && feas <= 1e-9 && dual <= 0.0 && comp <= 1e-9,
                "KKT {stat:e} {feas:e} {dual:e} {comp:e}");
            let dx = s.x().iter().zip(free.x()).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
            prop_assert!(dx <= 1e-8 * (1.0 + n as f64), "|Δx| = {dx:e}");
        }
    }

    #[test]
    fn inconsistent_rows_are_reported_infeasible_with_finite_iterates() {
        // x₀ ≤ −1 and −x₀ ≤ −1 (x₀ ≥ 1).
        let mut s = ActiveSetSolver::new(2, 3, ActiveSetSettings::default());
        s.setup(&[2.0, 0.5, 0.5, 1.0], &[1.0, 0.0, -1.0, 0.0, 0.0, 1.0])
            .unwrap();
        let status = s.solve(&[0.3, -0.2], &[-1.0, -1.0, 5.0], &[]);
        assert_eq!(status, ActiveSetStatus::Infeasible);
        assert!(s.x().iter().all(|v| v.is_finite()));
        // A zero row with a negative bound is inconsistent too.
        let mut s = ActiveSetSolver::new(1, 1, ActiveSetSettings::default());
        s.setup(&[1.0], &[0.0]).unwrap();
        assert_eq!(s.solve(&[0.0], &[-1.0], &[]), ActiveSetStatus::Infeasible);
        assert_eq!(s.solve(&[0.0], &[1.0], &[]), ActiveSetStatus::Solved);
    }

    #[test]
    fn bad_input_gets_a_status_not_a_nan() {
        let mut s = ActiveSetSolver::new(2, 1, ActiveSetSettings::default());
        assert_eq!(
            s.solve(&[0.0, 0.0], &[1.0], &[]),
            ActiveSetStatus::InvalidInput
        );
        assert!(matches!(
            s.setup(&[1.0, 2.0, 2.0, 1.0], &[1.0, 1.0]),
            Err(ActiveSetError::NotPositiveDefinite { row: 1, .. })
        ));
        assert!(matches!(
            s.setup(&[1.0, 0.0, 0.0, f64::NAN], &[1.0, 1.0]),
            Err(ActiveSetError::NonFinite("H"))
        ));
        s.setup(&[1.0, 0.0, 0.0, 1.0], &[1.0, 1.0]).unwrap();
        assert_eq!(
            s.solve(&[f64::NAN, 0.0], &[1.0], &[]),
            ActiveSetStatus::InvalidInput
        );
        assert_eq!(
            ActiveSetSettings::builder().primal_tolerance(0.0).build(),
            Err(ActiveSetError::Setting {
                field: "primal_tolerance",
                value: 0.0,
                lo: 1e-15,
                hi: 1e-2
            })
        );
    }

    #[test]
    fn the_iteration_cap_is_a_status() {
        // Four active rows need at least four additions.
        let n = 4;
        let mut h = vec![0.0; n * n];
        let mut a = vec![0.0; n * n];
        for i in 0..n {
            h[i * n + i] = 1.0;
            a[i * n + i] = 1.0;
        }
        let settings = ActiveSetSettings::builder()
            .max_iterations(2)
            .build()
            .unwrap();
        let mut s = ActiveSetSolver::new(n, n, settings);
        s.setup(&h, &a).unwrap();
        let f = [-1.0; 4];
        assert_eq!(s.solve(&f, &[0.0; 4], &[]), ActiveSetStatus::MaxIterations);
        assert!(s.x().iter().all(|v| v.is_finite()));
        s.set_settings(ActiveSetSettings::default());
        assert_eq!(s.solve(&f, &[0.0; 4], &[]), ActiveSetStatus::Solved);
        assert_eq!(s.working_set().len(), 4);
    }

    #[test]
    fn an_ill_conditioned_hessian_is_solved_or_flagged() {
        // cond(H) = 1e12: solved with a finite answer, or a status.
        let mut s = ActiveSetSolver::new(2, 2, ActiveSetSettings::default());
        s.setup(&[1.0, 0.0, 0.0, 1e-12], &[1.0, 1.0, -1.0, 1.0])
            .unwrap();
        let status = s.solve(&[-1.0, -1.0], &[1.0, 1.0], &[]);
        assert!(s.x().iter().all(|v| v.is_finite()));
        if status == ActiveSetStatus::Solved {
            assert!((s.x()[0] - 0.0).abs() < 1e-6 && (s.x()[1] - 1.0).abs() < 1e-6);
        }
    }
}
