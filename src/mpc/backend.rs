//! The QP solvers behind the controller: one trait, two backends.
//!
//! - [`ClarabelBackend`]: the interior-point solver on the (sparse or condensed) QP as built,
//!   one clarabel instance kept for the controller's life. The reference, the SQP solver and
//!   the fallback of the active-set backend.
//! - [`ActiveSetBackend`]: the dual active-set solver ([`crate::mpc::active_set`]) on the
//!   *fully condensed* QP: every equality row is eliminated, leaving the speeds and steering
//!   angles (the inputs, up to a constant affine map) and the slacks. In `prepare` the
//!   elimination, the dense Hessian and its Cholesky factor are computed; `feedback` only
//!   maps the new `q` and `b` (x0, a_rl, λ and the references enter there) to the reduced
//!   linear term and bounds, and hot-starts from the previous working set shifted by one stage.
//!
//! The slacks of the exact L1 soft constraints have no quadratic cost, and the dual method
//! needs a strictly convex QP, so the active-set backend adds `½ε σ_k²` (ε =
//! `active_set_slack_hessian`). For any fixed inputs the optimal slack is the same with and
//! without it (`σ_k = max(0, violation of stage k)`, as ρ + εσ > 0), so where no slack is
//! active the optimum, the multipliers and the working set are clarabel's exactly (the
//! gradient εσ vanishes at σ = 0); where a soft row binds with σ_k > 0, the penalty is
//! `ρσ + ½εσ²` instead of `ρσ`, a relative change of `εσ/(2ρ)` in the penalty (1e-10 for
//! σ = 0.2 with the defaults), which the tests bound against clarabel.

// Index loops mirror the matrix notation of the formulas.
#![allow(clippy::needless_range_loop)]

use std::sync::Arc;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};
use std::time::Instant;

use clarabel::solver::{DefaultInfo, DefaultSettings, DefaultSolver, IPSolver, SolverStatus};

use crate::mpc::active_set::{ActiveSetSettings, ActiveSetSolver, ActiveSetStatus};
use crate::mpc::ocp::{INPUT_ROWS, STATE_ROWS};
use crate::mpc::solver::{MpcQp, QpFailure, SolveStatus};
use crate::vehicle::{DELTA, NU, NX, V};

/// The limits of one QP solve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QpSolveLimits {
    /// Iteration cap (interior-point iterations for clarabel, working-set changes for the
    /// active-set solver).
    pub max_iterations: u32,
    /// Convergence tolerance (clarabel's gap and residual test).
    pub tolerance: f64,
    /// The tolerance a capped interior-point iterate must meet to be used.
    pub reduced_tolerance: f64,
    /// Wall-clock budget (s).
    pub time_budget_s: f64,
}

/// A QP solver for the controller's Gauss–Newton QP ([`MpcQp`]).
///
/// `prepare` is called once per linearisation (A and the linearised parts of b changed);
/// `feedback` once the parameters (x0, a_rl, λ) and the references are in the QP's `q` and
/// `b`, and returns the status of the plan. `prepare` and `feedback` do not allocate.
pub trait QpBackend {
    /// A stable name (`settings.solver.backend`).
    fn name(&self) -> &'static str;
    /// Takes the QP's new linearisation. `shifted`: the linearisation point is the previous
    /// solution shifted by one stage (so is the working set a warm-starting backend keeps).
    fn prepare(&mut self, qp: &MpcQp, shifted: bool) -> Result<(), QpFailure>;
    /// Solves the prepared QP with the current `q` and `b`.
    fn feedback(&mut self, qp: &MpcQp, limits: &QpSolveLimits) -> Result<SolveStatus, QpFailure>;
    /// The primal solution of the last successful feedback, in the QP's variables.
    fn primal(&self) -> &[f64];
    /// The multipliers `z` of the last successful feedback, one per row of the QP's A
    /// (clarabel convention `P w + q + Aᵀz = 0`, z ≥ 0 on the inequality rows).
    fn duals(&self) -> &[f64];
    /// Iterations of the last feedback.
    fn iterations(&self) -> u32;
    /// Rows of the QP held active at the last solution (0 if the backend has no working set).
    fn active_rows(&self) -> usize;
    /// Forgets any warm start.
    fn reset(&mut self);
}

/// clarabel's convergence test (`DefaultInfo::is_solved` with its κ/τ condition) at tolerance
/// `tol` for the gap (absolute or relative) and the relative primal and dual residuals.
fn meets_tolerance(info: &DefaultInfo<f64>, tol: f64) -> bool {
    info.ktratio <= 1.0
        && (info.gap_abs < tol || info.gap_rel < tol)
        && info.res_primal < tol
        && info.res_dual < tol
}

/// The limits of the running QP (wall-clock deadline and interior-point iteration cap), read
/// by clarabel's termination callback at every iteration.
///
/// clarabel's own `time_limit` is not usable for a solver that is kept and re-solved: it
/// compares against the solver's accumulated timer total, which includes the one-time setup
/// and every previous solve's post-processing, so after some thousands of solves every QP
/// "times out" at its first iteration (measured: with a 5 ms limit, every QP after about 4000
/// failed). The budget is therefore enforced here, per QP, from a fresh start time. The
/// iteration cap and the convergence tolerance are enforced here too, so that RTI and SQP can
/// have different caps and tolerances on the one solver without touching clarabel's settings
/// (whose update allocates): clarabel is built with the tighter of the two tolerances, and a
/// QP of the looser mode is stopped as soon as its iterate passes that mode's tolerance. The
/// callback runs right where clarabel runs its own convergence test (after the residuals of
/// the iterate are updated), so the stopped QP is the one clarabel would have returned as
/// solved at that tolerance.
#[derive(Debug, Clone)]
struct QpLimits {
    epoch: Instant,
    /// Nanoseconds after `epoch` at which the running QP is stopped.
    at_ns: Arc<AtomicU64>,
    /// Interior-point iterations after which the running QP is stopped.
    max_iterations: Arc<AtomicU32>,
    /// The running QP's convergence tolerance (`f64` bits).
    tolerance: Arc<AtomicU64>,
}

impl QpLimits {
    fn new() -> Self {
        Self {
            epoch: Instant::now(),
            at_ns: Arc::new(AtomicU64::new(u64::MAX)),
            max_iterations: Arc::new(AtomicU32::new(u32::MAX)),
            tolerance: Arc::new(AtomicU64::new(0.0f64.to_bits())),
        }
    }
    fn arm(&self, budget_s: f64, max_iterations: u32, tolerance: f64) {
        let now = self.epoch.elapsed().as_nanos() as u64;
        let budget = (budget_s * 1e9) as u64;
        self.at_ns
            .store(now.saturating_add(budget), Ordering::Relaxed);
        self.max_iterations.store(max_iterations, Ordering::Relaxed);
        self.tolerance.store(tolerance.to_bits(), Ordering::Relaxed);
    }
    fn tolerance(&self) -> f64 {
        f64::from_bits(self.tolerance.load(Ordering::Relaxed))
    }
    fn converged(&self, info: &DefaultInfo<f64>) -> bool {
        meets_tolerance(info, self.tolerance())
    }
    fn time_passed(&self) -> bool {
        self.epoch.elapsed().as_nanos() as u64 > self.at_ns.load(Ordering::Relaxed)
    }
    fn cap_reached(&self, iterations: u32) -> bool {
        iterations >= self.max_iterations.load(Ordering::Relaxed)
    }
}

/// clarabel on the QP as built, with data updates only.
pub struct ClarabelBackend {
    solver: DefaultSolver<f64>,
    limits: QpLimits,
}

impl std::fmt::Debug for ClarabelBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ClarabelBackend").finish_non_exhaustive()
    }
}

impl ClarabelBackend {
    /// A solver for `qp` (its current data fixes the equilibration) with `settings`.
    pub fn new(qp: &MpcQp, settings: DefaultSettings<f64>) -> Result<Self, String> {
        let mut solver = DefaultSolver::new(qp.p(), qp.q(), qp.a(), qp.b(), &qp.cones(), settings)
            .map_err(|e| e.to_string())?;
        if !solver.is_data_update_allowed() {
            return Err("clarabel does not allow data updates for this problem".into());
        }
        let limits = QpLimits::new();
        let watch = limits.clone();
        solver.set_termination_callback(move |info: &DefaultInfo<f64>| {
            watch.converged(info) || watch.time_passed() || watch.cap_reached(info.iterations)
        });
        // clarabel resets its root-level "solve" timer at every solve, which drops the nested
        // timer maps and allocates them again (one allocation per solve). Running every solve
        // under an outer timer that is never reset nests "solve" one level down, where it is not
        // reset: its maps are built in the first solves and reused. The timer totals are then
        // meaningless, and nothing reads them (the budget is the callback above).
        if let Some(timers) = solver.timers.as_mut() {
            timers.start_as_current("ac3mpc feedback");
        }
        Ok(Self { solver, limits })
    }
}

impl QpBackend for ClarabelBackend {
    fn name(&self) -> &'static str {
        "clarabel"
    }

    fn prepare(&mut self, qp: &MpcQp, _shifted: bool) -> Result<(), QpFailure> {
        self.solver
            .update_A(&qp.a().nzval)
            .map_err(|_| QpFailure::DataUpdate)
    }

    /// Status mapping: an iterate that meets `tolerance` (stopped by the callback, or
    /// clarabel's own `Solved` at the tighter tolerance it is built with) is `Solved`;
    /// `AlmostSolved` (its reduced tolerances) is `SolvedInaccurate`. A QP stopped at the
    /// iteration cap is judged on its last iterate (the cap is the bounded-work design of RTI,
    /// like a fixed-iteration real-time solver): `SolvedInaccurate` if it meets
    /// `reduced_tolerance`, otherwise a failure (`MaxIterations`). A QP stopped by the time
    /// budget is a failure (`MaxTime`).
    fn feedback(&mut self, qp: &MpcQp, limits: &QpSolveLimits) -> Result<SolveStatus, QpFailure> {
        self.solver
            .update_q(qp.q_vec())
            .and_then(|_| self.solver.update_b(qp.b_vec()))
            .map_err(|_| QpFailure::DataUpdate)?;
        self.limits.arm(
            limits.time_budget_s,
            limits.max_iterations,
            limits.tolerance,
        );
        self.solver.solve();
        let status = match self.solver.solution.status {
            SolverStatus::Solved => SolveStatus::Solved,
            SolverStatus::AlmostSolved => SolveStatus::SolvedInaccurate,
            SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
                return Err(QpFailure::PrimalInfeasible);
            }
            SolverStatus::DualInfeasible | SolverStatus::AlmostDualInfeasible => {
                return Err(QpFailure::DualInfeasible);
            }
            SolverStatus::MaxIterations => return Err(QpFailure::MaxIterations),
            SolverStatus::CallbackTerminated if self.limits.converged(&self.solver.info) => {
                SolveStatus::Solved
            }
            SolverStatus::CallbackTerminated
                if self.limits.cap_reached(self.solver.info.iterations) =>
            {
                if meets_tolerance(&self.solver.info, limits.reduced_tolerance) {
                    SolveStatus::SolvedInaccurate
                } else {
                    return Err(QpFailure::MaxIterations);
                }
            }
            SolverStatus::CallbackTerminated | SolverStatus::MaxTime => {
                return Err(QpFailure::MaxTime);
            }
            _ => return Err(QpFailure::Numerical),
        };
        if !self.solver.solution.x.iter().all(|v| v.is_finite()) {
            return Err(QpFailure::NonFinite);
        }
        Ok(status)
    }

    fn primal(&self) -> &[f64] {
        &self.solver.solution.x
    }
    fn duals(&self) -> &[f64] {
        &self.solver.solution.z
    }
    fn iterations(&self) -> u32 {
        self.solver.solution.iterations
    }
    fn active_rows(&self) -> usize {
        0
    }
    fn reset(&mut self) {}
}

/// Settings of the active-set backend.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActiveSetBackendSettings {
    /// The solver's settings (iteration cap and tolerances).
    pub solver: ActiveSetSettings,
    /// ε of the `½εσ²` added on every slack (see the module docs).
    pub slack_hessian: f64,
}

/// The dual active-set solver on the fully condensed QP.
#[derive(Debug, Clone)]
pub struct ActiveSetBackend {
    settings: ActiveSetBackendSettings,
    horizon: usize,
    n_var: usize,
    n_eq: usize,
    /// Reduced (free) variables, in stage order, and the eliminated (dependent) ones.
    free: Vec<usize>,
    dep: Vec<usize>,
    /// Position of each QP variable among `free` (or `dep`), `usize::MAX` otherwise.
    free_pos: Vec<usize>,
    dep_pos: Vec<usize>,
    /// Positions (in `free`) of the slacks.
    slack_free: Vec<usize>,
    /// P, dense symmetric (n_var × n_var), constant.
    p: Vec<f64>,
    /// LU of E_d (n_dep × n_dep, row-major) with row pivots.
    lu: Vec<f64>,
    piv: Vec<usize>,
    /// T = −E_d⁻¹E_f (n_dep × n_f): z_d = t + T z_f.
    t_map: Vec<f64>,
    /// G = P_fd + TᵀP_dd (n_f × n_dep).
    g_map: Vec<f64>,
    /// Scratch for H (n_f × n_f), C (n_in × n_f), PT products.
    h: Vec<f64>,
    c: Vec<f64>,
    pdd_t: Vec<f64>,
    /// Entries of A in inequality rows and dependent columns: (row − n_eq, dep position, value).
    a_in_dep: Vec<(usize, usize, f64)>,
    solver: ActiveSetSolver,
    /// Per feedback: t, reduced f and b, the full primal and duals.
    t_vec: Vec<f64>,
    f_red: Vec<f64>,
    b_red: Vec<f64>,
    z: Vec<f64>,
    duals: Vec<f64>,
    scratch: Vec<f64>,
    /// Working set for the next hot start (inequality-row indices).
    warm: Vec<usize>,
    warm_len: usize,
    iterations: u32,
    active: usize,
}

impl ActiveSetBackend {
    /// The backend for `qp` (only the sparsity pattern and the constant P are read here).
    pub fn new(qp: &MpcQp, settings: ActiveSetBackendSettings) -> Self {
        let (n_var, n_rows) = (qp.a().n, qp.a().m);
        let (free, dep, slacks, horizon, n_eq) = match qp {
            MpcQp::Sparse(s) => {
                let l = *s.layout();
                let n = l.horizon();
                let mut free = Vec::new();
                let mut slacks = Vec::new();
                for i in 0..n {
                    for j in 0..NU {
                        free.push(l.u(i) + j);
                    }
                    slacks.push(free.len());
                    free.push(l.slack(i + 1));
                }
                let dep = (0..=n)
                    .flat_map(|i| (0..NX).map(move |c| l.x(i) + c))
                    .collect();
                (free, dep, slacks, n, l.n_eq())
            }
            MpcQp::Condensed(c) => {
                let l = *c.layout();
                let n = l.horizon();
                let mut free = Vec::new();
                let mut slacks = Vec::new();
                for k in 1..=n {
                    free.push(l.state(k, V));
                    free.push(l.state(k, DELTA));
                    slacks.push(free.len());
                    free.push(l.slack(k));
                }
                let mut dep = Vec::new();
                for k in 1..=n {
                    for &j in l.kinematic() {
                        dep.push(l.state(k, j));
                    }
                }
                (free, dep, slacks, n, l.n_eq())
            }
        };
        assert_eq!(
            dep.len(),
            n_eq,
            "the equality rows determine the eliminated variables"
        );
        assert_eq!(free.len() + dep.len(), n_var);
        let mut free_pos = vec![usize::MAX; n_var];
        let mut dep_pos = vec![usize::MAX; n_var];
        for (p, &v) in free.iter().enumerate() {
            free_pos[v] = p;
        }
        for (p, &v) in dep.iter().enumerate() {
            dep_pos[v] = p;
        }
        let (nf, nd, n_in) = (free.len(), dep.len(), n_rows - n_eq);
        let pm = qp.p();
        let mut p = vec![0.0; n_var * n_var];
        for col in 0..pm.n {
            for nz in pm.colptr[col]..pm.colptr[col + 1] {
                let row = pm.rowval[nz];
                p[row * n_var + col] = pm.nzval[nz];
                p[col * n_var + row] = pm.nzval[nz];
            }
        }
        let a_nnz = qp.a().nzval.len();
        Self {
            settings,
            horizon,
            n_var,
            n_eq,
            free,
            dep,
            free_pos,
            dep_pos,
            slack_free: slacks,
            p,
            lu: vec![0.0; nd * nd],
            piv: vec![0; nd],
            t_map: vec![0.0; nd * nf],
            g_map: vec![0.0; nf * nd],
            h: vec![0.0; nf * nf],
            c: vec![0.0; n_in * nf],
            pdd_t: vec![0.0; nd * nf],
            a_in_dep: Vec::with_capacity(a_nnz),
            solver: ActiveSetSolver::new(nf, n_in, settings.solver),
            t_vec: vec![0.0; nd],
            f_red: vec![0.0; nf],
            b_red: vec![0.0; n_in],
            z: vec![0.0; n_var],
            duals: vec![0.0; n_rows],
            scratch: vec![0.0; n_var.max(nd)],
            warm: vec![0; n_in],
            warm_len: 0,
            iterations: 0,
            active: 0,
        }
    }

    /// The reduced QP's dimensions: (variables, inequality rows).
    pub fn reduced_size(&self) -> (usize, usize) {
        (self.solver.n(), self.solver.m())
    }

    /// Solves `E_d y = r` in place (LU with the stored pivots).
    fn lu_solve(&self, r: &mut [f64]) {
        let nd = self.dep.len();
        for i in 0..nd {
            r.swap(i, self.piv[i]);
        }
        for i in 0..nd {
            let mut s = r[i];
            for k in 0..i {
                s -= self.lu[i * nd + k] * r[k];
            }
            r[i] = s;
        }
        for i in (0..nd).rev() {
            let mut s = r[i];
            for k in i + 1..nd {
                s -= self.lu[i * nd + k] * r[k];
            }
            r[i] = s / self.lu[i * nd + i];
        }
    }

    /// Solves `E_dᵀ y = r` in place.
    fn lu_solve_transposed(&self, r: &mut [f64]) {
        let nd = self.dep.len();
        // (P⁻¹LU)ᵀ y = r with P applied as swaps: Uᵀ w = r, Lᵀ v = w, y = Pᵀ v.
        for i in 0..nd {
            let mut s = r[i];
            for k in 0..i {
                s -= self.lu[k * nd + i] * r[k];
            }
            r[i] = s / self.lu[i * nd + i];
        }
        for i in (0..nd).rev() {
            let mut s = r[i];
            for k in i + 1..nd {
                s -= self.lu[k * nd + i] * r[k];
            }
            r[i] = s;
        }
        for i in (0..nd).rev() {
            r.swap(i, self.piv[i]);
        }
    }

    /// Maps a working set of the previous stage grid one stage forward: input rows of stage
    /// i ≥ 1 become those of stage i − 1, soft rows of stage k ≥ 2 those of stage k − 1.
    fn shift_warm_start(&mut self) {
        let n = self.horizon;
        let soft0 = INPUT_ROWS * n;
        let mut kept = 0;
        for p in 0..self.warm_len {
            let r = self.warm[p];
            let shifted = if r < soft0 {
                (r >= INPUT_ROWS).then(|| r - INPUT_ROWS)
            } else {
                (r >= soft0 + STATE_ROWS).then(|| r - STATE_ROWS)
            };
            if let Some(s) = shifted {
                self.warm[kept] = s;
                kept += 1;
            }
        }
        self.warm_len = kept;
    }
}

impl QpBackend for ActiveSetBackend {
    fn name(&self) -> &'static str {
        "active_set"
    }

    fn prepare(&mut self, qp: &MpcQp, shifted: bool) -> Result<(), QpFailure> {
        if shifted {
            self.shift_warm_start();
        }
        let (nf, nd, n_eq) = (self.free.len(), self.dep.len(), self.n_eq);
        let n_in = self.solver.m();
        let a = qp.a();
        // E_d (LU scratch) and −E_f (into T, column-major by free position, solved below).
        self.lu.fill(0.0);
        self.t_map.fill(0.0);
        self.c.fill(0.0);
        self.a_in_dep.clear();
        for col in 0..a.n {
            for nz in a.colptr[col]..a.colptr[col + 1] {
                let (row, v) = (a.rowval[nz], a.nzval[nz]);
                if row < n_eq {
                    if self.dep_pos[col] != usize::MAX {
                        self.lu[row * nd + self.dep_pos[col]] = v;
                    } else {
                        self.t_map[row * nf + self.free_pos[col]] = -v;
                    }
                } else if self.dep_pos[col] != usize::MAX {
                    self.a_in_dep.push((row - n_eq, self.dep_pos[col], v));
                } else {
                    self.c[(row - n_eq) * nf + self.free_pos[col]] = v;
                }
            }
        }
        // LU with partial pivoting (row swaps recorded as in LAPACK's getrf).
        for k in 0..nd {
            let mut best = k;
            for i in k + 1..nd {
                if self.lu[i * nd + k].abs() > self.lu[best * nd + k].abs() {
                    best = i;
                }
            }
            self.piv[k] = best;
            if best != k {
                for c in 0..nd {
                    self.lu.swap(k * nd + c, best * nd + c);
                }
            }
            let pivot = self.lu[k * nd + k];
            if pivot == 0.0 || !pivot.is_finite() {
                return Err(QpFailure::Numerical);
            }
            for i in k + 1..nd {
                let f = self.lu[i * nd + k] / pivot;
                self.lu[i * nd + k] = f;
                if f != 0.0 {
                    for c in k + 1..nd {
                        self.lu[i * nd + c] -= f * self.lu[k * nd + c];
                    }
                }
            }
        }
        // T = E_d⁻¹(−E_f), column by column.
        for j in 0..nf {
            for i in 0..nd {
                self.scratch[i] = self.t_map[i * nf + j];
            }
            let mut col = std::mem::take(&mut self.scratch);
            self.lu_solve(&mut col[..nd]);
            self.scratch = col;
            for i in 0..nd {
                self.t_map[i * nf + j] = self.scratch[i];
            }
        }
        // P_dd T (n_d × n_f), G = P_fd + TᵀP_dd, H = P_ff + T'P_df + G T.
        let nv = self.n_var;
        for i in 0..nd {
            let pi = self.dep[i];
            for j in 0..nf {
                let mut s = 0.0;
                for k in 0..nd {
                    let pk = self.p[pi * nv + self.dep[k]];
                    if pk != 0.0 {
                        s += pk * self.t_map[k * nf + j];
                    }
                }
                self.pdd_t[i * nf + j] = s;
            }
        }
        for i in 0..nf {
            let fi = self.free[i];
            for j in 0..nd {
                // (TᵀP_dd)_ij = (P_dd T)_ji.
                self.g_map[i * nd + j] = self.p[fi * nv + self.dep[j]] + self.pdd_t[j * nf + i];
            }
        }
        for i in 0..nf {
            let fi = self.free[i];
            for j in 0..nf {
                let fj = self.free[j];
                let mut s = self.p[fi * nv + fj];
                for k in 0..nd {
                    // (TᵀP_df)_ij = Σ_k T_ki P_{d_k f_j}; (G T)_ij = Σ_k G_ik T_kj.
                    s += self.t_map[k * nf + i] * self.p[self.dep[k] * nv + fj]
                        + self.g_map[i * nd + k] * self.t_map[k * nf + j];
                }
                self.h[i * nf + j] = s;
            }
        }
        // Symmetrise (rounding) and regularise the slacks.
        for i in 0..nf {
            for j in i + 1..nf {
                let s = 0.5 * (self.h[i * nf + j] + self.h[j * nf + i]);
                self.h[i * nf + j] = s;
                self.h[j * nf + i] = s;
            }
        }
        for &s in &self.slack_free {
            self.h[s * nf + s] += self.settings.slack_hessian;
        }
        // C = A_in,f + A_in,d T.
        for &(r, d, v) in &self.a_in_dep {
            for j in 0..nf {
                self.c[r * nf + j] += v * self.t_map[d * nf + j];
            }
        }
        debug_assert_eq!(self.c.len(), n_in * nf);
        self.solver
            .setup(&self.h, &self.c)
            .map_err(|_| QpFailure::Numerical)
    }

    fn feedback(&mut self, qp: &MpcQp, limits: &QpSolveLimits) -> Result<SolveStatus, QpFailure> {
        let (nf, nd, n_eq, nv) = (self.free.len(), self.dep.len(), self.n_eq, self.n_var);
        let (q, b) = (qp.q(), qp.b());
        // t = E_d⁻¹ b_eq.
        self.t_vec.copy_from_slice(&b[..n_eq]);
        let mut t = std::mem::take(&mut self.t_vec);
        self.lu_solve(&mut t);
        self.t_vec = t;
        // f = q_f + Tᵀq_d + G t.
        for i in 0..nf {
            let mut s = q[self.free[i]];
            for k in 0..nd {
                s += self.t_map[k * nf + i] * q[self.dep[k]]
                    + self.g_map[i * nd + k] * self.t_vec[k];
            }
            self.f_red[i] = s;
        }
        // b_in − A_in,d t.
        self.b_red.copy_from_slice(&b[n_eq..]);
        for &(r, d, v) in &self.a_in_dep {
            self.b_red[r] -= v * self.t_vec[d];
        }
        let mut settings = *self.solver.settings();
        settings.max_iterations = limits.max_iterations;
        self.solver.set_settings(settings);
        let status = self
            .solver
            .solve(&self.f_red, &self.b_red, &self.warm[..self.warm_len]);
        self.iterations = self.solver.iterations();
        match status {
            ActiveSetStatus::Solved => {}
            ActiveSetStatus::MaxIterations => return Err(QpFailure::MaxIterations),
            ActiveSetStatus::Infeasible => return Err(QpFailure::PrimalInfeasible),
            ActiveSetStatus::InvalidInput => return Err(QpFailure::NonFinite),
            ActiveSetStatus::Numerical => return Err(QpFailure::Numerical),
        }
        let ws = self.solver.working_set();
        self.warm_len = ws.len();
        self.warm[..ws.len()].copy_from_slice(ws);
        self.active = ws.len();
        // The full primal: z_f, z_d = t + T z_f.
        let x = self.solver.x();
        for i in 0..nf {
            self.z[self.free[i]] = x[i];
        }
        for k in 0..nd {
            let mut s = self.t_vec[k];
            for j in 0..nf {
                s += self.t_map[k * nf + j] * x[j];
            }
            self.z[self.dep[k]] = s;
        }
        // Duals: the inequality rows' from the solver; the equality rows' from stationarity
        // in the eliminated variables, E_dᵀ y = −(P z + q + A_inᵀ z_in)_d.
        self.duals[..n_eq].fill(0.0);
        self.duals[n_eq..].copy_from_slice(self.solver.multipliers());
        let a = qp.a();
        for k in 0..nd {
            let d = self.dep[k];
            let mut s = q[d];
            for j in 0..nv {
                s += self.p[d * nv + j] * self.z[j];
            }
            for nz in a.colptr[d]..a.colptr[d + 1] {
                let row = a.rowval[nz];
                if row >= n_eq {
                    s += a.nzval[nz] * self.duals[row];
                }
            }
            self.scratch[k] = -s;
        }
        let mut y = std::mem::take(&mut self.scratch);
        self.lu_solve_transposed(&mut y[..nd]);
        self.scratch = y;
        // E_d's rows are the equality rows in order, so y is indexed by row.
        self.duals[..nd].copy_from_slice(&self.scratch[..nd]);
        if !self.z.iter().all(|v| v.is_finite()) {
            return Err(QpFailure::NonFinite);
        }
        Ok(SolveStatus::Solved)
    }

    fn primal(&self) -> &[f64] {
        &self.z
    }
    fn duals(&self) -> &[f64] {
        &self.duals
    }
    fn iterations(&self) -> u32 {
        self.iterations
    }
    fn active_rows(&self) -> usize {
        self.active
    }
    fn reset(&mut self) {
        self.warm_len = 0;
    }
}
