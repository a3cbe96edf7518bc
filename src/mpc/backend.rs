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
#![allow(clippy::type_complexity)]

use std::sync::Arc;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};
use std::time::Instant;

use clarabel::algebra::CscMatrix;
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
///
/// The elimination exploits the stage structure of both formulations: the equality rows are
/// lower triangular in the eliminated variables (each stage's dynamics give the next stage's
/// eliminated states from the current ones), with the eliminated variable of row r at position
/// r, so `E_d` needs no factorisation, and row r of `T = −E_d⁻¹E_f` is nonzero only in the
/// columns of the inputs up to its stage (`t_lo..t_hi`, fixed by the pattern). P is sparse and
/// constant. The reduced Hessian `H = P_ff + P_fdT + TᵀP_df + TᵀP_ddT` is accumulated row by
/// row of T over those windows, the reduced rows are kept compressed, and the slacks come first
/// among the reduced variables so that their (diagonal) block costs nothing in the envelope
/// Cholesky of [`ActiveSetSolver::setup_csr`].
#[derive(Debug, Clone)]
pub struct ActiveSetBackend {
    settings: ActiveSetBackendSettings,
    horizon: usize,
    n_eq: usize,
    /// Reduced (free) variables: the slacks, then the inputs in stage order; and the
    /// eliminated (dependent) ones, dependent variable r determined by equality row r.
    free: Vec<usize>,
    dep: Vec<usize>,
    /// Positions (in `free`) of the slacks.
    slack_free: Vec<usize>,
    /// P in blocks, constant: upper triangle of P_ff (i ≤ j), P_fd entries (free, dep), and
    /// P_dd compressed by row (both triangles).
    p_ff: Vec<(usize, usize, f64)>,
    p_fd: Vec<(usize, usize, f64)>,
    pdd_ptr: Vec<usize>,
    pdd_col: Vec<usize>,
    pdd_val: Vec<f64>,
    /// E_d by row: strictly lower entries (dep position, index in `A.nzval`), the diagonal's
    /// index; E_f by row: (free position, index in `A.nzval`).
    ed_ptr: Vec<usize>,
    ed_entries: Vec<(usize, usize)>,
    ed_diag: Vec<usize>,
    ef_ptr: Vec<usize>,
    ef_entries: Vec<(usize, usize)>,
    /// Inequality rows: entries in free columns (increasing position, index in `A.nzval`) and
    /// in dependent columns.
    in_ptr: Vec<usize>,
    in_entries: Vec<(usize, usize)>,
    in_dep_ptr: Vec<usize>,
    in_dep_entries: Vec<(usize, usize)>,
    /// T (n_d × n_f, row-major), nonzero in row r only in columns `t_lo[r]..t_hi[r]`; P_dd T
    /// likewise in `pt_lo..pt_hi`.
    t_map: Vec<f64>,
    t_lo: Vec<usize>,
    t_hi: Vec<usize>,
    pdd_t: Vec<f64>,
    pt_lo: Vec<usize>,
    pt_hi: Vec<usize>,
    /// H (n_f × n_f, upper triangle used) and the reduced rows C = A_in,f + A_in,d T,
    /// compressed by row.
    h: Vec<f64>,
    c_ptr: Vec<usize>,
    c_col: Vec<usize>,
    c_val: Vec<f64>,
    row_scratch: Vec<f64>,
    solver: ActiveSetSolver,
    /// Per feedback: t = E_d⁻¹b_eq, q_d + P_dd t, reduced f and b, the full primal, P z and
    /// the duals.
    t_vec: Vec<f64>,
    w_vec: Vec<f64>,
    f_red: Vec<f64>,
    b_red: Vec<f64>,
    z: Vec<f64>,
    pz: Vec<f64>,
    duals: Vec<f64>,
    scratch: Vec<f64>,
    /// Working set for the next hot start (inequality-row indices).
    warm: Vec<usize>,
    warm_len: usize,
    iterations: u32,
    active: usize,
}

/// Compressed rows of `(column, value)` lists: pointers and entries.
fn compress<T: Copy>(rows: &[Vec<T>]) -> (Vec<usize>, Vec<T>) {
    let mut ptr = Vec::with_capacity(rows.len() + 1);
    let mut entries = Vec::new();
    ptr.push(0);
    for r in rows {
        entries.extend_from_slice(r);
        ptr.push(entries.len());
    }
    (ptr, entries)
}

/// The split of the QP's variables into reduced (free) and eliminated (dependent) ones.
struct Partition {
    free: Vec<usize>,
    dep: Vec<usize>,
    /// Positions (in `free`) of the slacks.
    slacks: Vec<usize>,
    horizon: usize,
    n_eq: usize,
}

impl Partition {
    /// The slacks, then the inputs in stage order, are free; the states (sparse) or the
    /// kinematic states (condensed) are eliminated by the equality rows in order.
    fn of(qp: &MpcQp) -> Self {
        let (free, dep, horizon, n_eq) = match qp {
            MpcQp::Sparse(s) => {
                let l = *s.layout();
                let n = l.horizon();
                let mut free: Vec<usize> = (1..=n).map(|k| l.slack(k)).collect();
                for i in 0..n {
                    for j in 0..NU {
                        free.push(l.u(i) + j);
                    }
                }
                let dep = (0..=n)
                    .flat_map(|i| (0..NX).map(move |c| l.x(i) + c))
                    .collect();
                (free, dep, n, l.n_eq())
            }
            MpcQp::Condensed(c) => {
                let l = *c.layout();
                let n = l.horizon();
                let mut free: Vec<usize> = (1..=n).map(|k| l.slack(k)).collect();
                for k in 1..=n {
                    free.push(l.state(k, V));
                    free.push(l.state(k, DELTA));
                }
                let mut dep = Vec::new();
                for k in 1..=n {
                    for &j in l.kinematic() {
                        dep.push(l.state(k, j));
                    }
                }
                (free, dep, n, l.n_eq())
            }
        };
        Partition {
            free,
            dep,
            slacks: (0..horizon).collect(),
            horizon,
            n_eq,
        }
    }
}

/// The position of each variable in `vars` (`usize::MAX` for a variable not in it).
fn positions(vars: &[usize], n_var: usize) -> Vec<usize> {
    let mut pos = vec![usize::MAX; n_var];
    for (p, &v) in vars.iter().enumerate() {
        pos[v] = p;
    }
    pos
}

/// P in blocks: the upper triangle of P_ff (i ≤ j), the P_fd entries (free, dep), and the rows
/// of P_dd (both triangles).
fn split_hessian(
    pm: &CscMatrix<f64>,
    free_pos: &[usize],
    dep_pos: &[usize],
    nd: usize,
) -> (
    Vec<(usize, usize, f64)>,
    Vec<(usize, usize, f64)>,
    Vec<Vec<(usize, f64)>>,
) {
    let (mut p_ff, mut p_fd) = (Vec::new(), Vec::new());
    let mut pdd_rows: Vec<Vec<(usize, f64)>> = vec![Vec::new(); nd];
    for col in 0..pm.n {
        for nz in pm.colptr[col]..pm.colptr[col + 1] {
            let (row, v) = (pm.rowval[nz], pm.nzval[nz]);
            if v == 0.0 {
                continue;
            }
            match (dep_pos[row], dep_pos[col]) {
                (usize::MAX, usize::MAX) => {
                    let (a, b) = (free_pos[row], free_pos[col]);
                    p_ff.push((a.min(b), a.max(b), v));
                }
                (usize::MAX, d) => p_fd.push((free_pos[row], d, v)),
                (d, usize::MAX) => p_fd.push((free_pos[col], d, v)),
                (d1, d2) => {
                    pdd_rows[d1].push((d2, v));
                    if d1 != d2 {
                        pdd_rows[d2].push((d1, v));
                    }
                }
            }
        }
    }
    (p_ff, p_fd, pdd_rows)
}

/// A in blocks, as (position, index in `A.nzval`) lists (the pattern; the values are read
/// from `A.nzval` at prepare).
struct ConstraintBlocks {
    /// E_d by row: strictly lower entries, and the diagonal's index.
    ed_rows: Vec<Vec<(usize, usize)>>,
    ed_diag: Vec<usize>,
    /// E_f by row.
    ef_rows: Vec<Vec<(usize, usize)>>,
    /// Inequality rows: entries in free columns (increasing position) and in dependent ones.
    in_rows: Vec<Vec<(usize, usize)>>,
    in_dep_rows: Vec<Vec<(usize, usize)>>,
}

impl ConstraintBlocks {
    fn of(
        a: &CscMatrix<f64>,
        n_eq: usize,
        free_pos: &[usize],
        dep_pos: &[usize],
        n_in: usize,
    ) -> Self {
        let nd = n_eq;
        let mut ed_rows: Vec<Vec<(usize, usize)>> = vec![Vec::new(); nd];
        let mut ef_rows: Vec<Vec<(usize, usize)>> = vec![Vec::new(); nd];
        let mut in_rows: Vec<Vec<(usize, usize)>> = vec![Vec::new(); n_in];
        let mut in_dep_rows: Vec<Vec<(usize, usize)>> = vec![Vec::new(); n_in];
        let mut ed_diag = vec![usize::MAX; nd];
        for col in 0..a.n {
            for nz in a.colptr[col]..a.colptr[col + 1] {
                let row = a.rowval[nz];
                match (row < n_eq, dep_pos[col]) {
                    (true, usize::MAX) => ef_rows[row].push((free_pos[col], nz)),
                    (true, d) if d == row => ed_diag[row] = nz,
                    (true, d) => {
                        assert!(
                            d < row,
                            "equality row {row} is not lower triangular in the eliminated variables"
                        );
                        ed_rows[row].push((d, nz));
                    }
                    (false, usize::MAX) => in_rows[row - n_eq].push((free_pos[col], nz)),
                    (false, d) => in_dep_rows[row - n_eq].push((d, nz)),
                }
            }
        }
        assert!(
            ed_diag.iter().all(|&d| d != usize::MAX),
            "every equality row has its eliminated variable"
        );
        for r in &mut in_rows {
            r.sort_unstable();
        }
        Self {
            ed_rows,
            ed_diag,
            ef_rows,
            in_rows,
            in_dep_rows,
        }
    }
}

/// The windows `lo..hi` of T's rows and of P_dd T's rows (the pattern's reach): row r of T is
/// nonzero only in the columns of E_f's row r and of the T rows E_d's row r refers to.
fn row_windows(
    blocks: &ConstraintBlocks,
    pdd_rows: &[Vec<(usize, f64)>],
) -> (Vec<usize>, Vec<usize>, Vec<usize>, Vec<usize>) {
    let (ed_rows, ef_rows) = (&blocks.ed_rows, &blocks.ef_rows);
    let nd = ed_rows.len();
    let (mut t_lo, mut t_hi) = (vec![0usize; nd], vec![0usize; nd]);
    let widen = |lo: &mut usize, hi: &mut usize, a: usize, b: usize| {
        if a < b {
            if *lo >= *hi {
                (*lo, *hi) = (a, b);
            } else {
                (*lo, *hi) = ((*lo).min(a), (*hi).max(b));
            }
        }
    };
    for r in 0..nd {
        let (mut lo, mut hi) = (0, 0);
        for &(f, _) in &ef_rows[r] {
            widen(&mut lo, &mut hi, f, f + 1);
        }
        for &(c, _) in &ed_rows[r] {
            widen(&mut lo, &mut hi, t_lo[c], t_hi[c]);
        }
        (t_lo[r], t_hi[r]) = (lo, hi);
    }
    let (mut pt_lo, mut pt_hi) = (vec![0usize; nd], vec![0usize; nd]);
    for r in 0..nd {
        let (mut lo, mut hi) = (0, 0);
        for &(c, _) in &pdd_rows[r] {
            widen(&mut lo, &mut hi, t_lo[c], t_hi[c]);
        }
        (pt_lo[r], pt_hi[r]) = (lo, hi);
    }
    (t_lo, t_hi, pt_lo, pt_hi)
}

impl ActiveSetBackend {
    /// The backend for `qp` (only the sparsity pattern and the constant P are read here).
    pub fn new(qp: &MpcQp, settings: ActiveSetBackendSettings) -> Self {
        let (n_var, n_rows) = (qp.a().n, qp.a().m);
        let Partition {
            free,
            dep,
            slacks,
            horizon,
            n_eq,
        } = Partition::of(qp);
        assert_eq!(
            dep.len(),
            n_eq,
            "the equality rows determine the eliminated variables"
        );
        assert_eq!(free.len() + dep.len(), n_var);
        let (free_pos, dep_pos) = (positions(&free, n_var), positions(&dep, n_var));
        let (nf, nd, n_in) = (free.len(), dep.len(), n_rows - n_eq);
        let (p_ff, p_fd, pdd_rows) = split_hessian(qp.p(), &free_pos, &dep_pos, nd);
        let (pdd_ptr, pdd) = compress(&pdd_rows);
        let (pdd_col, pdd_val) = pdd.into_iter().unzip();
        let blocks = ConstraintBlocks::of(qp.a(), n_eq, &free_pos, &dep_pos, n_in);
        let (t_lo, t_hi, pt_lo, pt_hi) = row_windows(&blocks, &pdd_rows);
        let (ed_ptr, ed_entries) = compress(&blocks.ed_rows);
        let (ef_ptr, ef_entries) = compress(&blocks.ef_rows);
        let (in_ptr, in_entries) = compress(&blocks.in_rows);
        let (in_dep_ptr, in_dep_entries) = compress(&blocks.in_dep_rows);
        let ed_diag = blocks.ed_diag;
        Self {
            settings,
            horizon,
            n_eq,
            free,
            dep,
            slack_free: slacks,
            p_ff,
            p_fd,
            pdd_ptr,
            pdd_col,
            pdd_val,
            ed_ptr,
            ed_entries,
            ed_diag,
            ef_ptr,
            ef_entries,
            in_ptr,
            in_entries,
            in_dep_ptr,
            in_dep_entries,
            t_map: vec![0.0; nd * nf],
            t_lo,
            t_hi,
            pdd_t: vec![0.0; nd * nf],
            pt_lo,
            pt_hi,
            h: vec![0.0; nf * nf],
            c_ptr: vec![0; n_in + 1],
            c_col: vec![0; n_in * nf],
            c_val: vec![0.0; n_in * nf],
            row_scratch: vec![0.0; nf],
            solver: ActiveSetSolver::new(nf, n_in, settings.solver),
            t_vec: vec![0.0; nd],
            w_vec: vec![0.0; nd],
            f_red: vec![0.0; nf],
            b_red: vec![0.0; n_in],
            z: vec![0.0; n_var],
            pz: vec![0.0; n_var],
            duals: vec![0.0; n_rows],
            scratch: vec![0.0; nd],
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

    /// T = −E_d⁻¹E_f, row by row: T_r = (−E_f,r − Σ_c E_d,rc T_c) / E_d,rr over the row's
    /// window (E_d is lower triangular, so the rows above r are final when row r is built).
    fn build_elimination_map(&mut self, av: &[f64]) -> Result<(), QpFailure> {
        let (nf, nd) = (self.free.len(), self.dep.len());
        for r in 0..nd {
            let (lo, hi) = (self.t_lo[r], self.t_hi[r]);
            let row = r * nf;
            self.t_map[row + lo..row + hi].fill(0.0);
            for &(f, src) in &self.ef_entries[self.ef_ptr[r]..self.ef_ptr[r + 1]] {
                self.t_map[row + f] = -av[src];
            }
            for &(c, src) in &self.ed_entries[self.ed_ptr[r]..self.ed_ptr[r + 1]] {
                let v = av[src];
                if v == 0.0 {
                    continue;
                }
                let (cl, ch) = (self.t_lo[c], self.t_hi[c]);
                let (head, tail) = self.t_map.split_at_mut(row);
                let src_row = &head[c * nf + cl..c * nf + ch];
                for (t, s) in tail[cl..ch].iter_mut().zip(src_row) {
                    *t -= v * s;
                }
            }
            let d = av[self.ed_diag[r]];
            if d == 0.0 || !d.is_finite() {
                return Err(QpFailure::Numerical);
            }
            if d != 1.0 {
                for t in &mut self.t_map[row + lo..row + hi] {
                    *t /= d;
                }
            }
        }
        Ok(())
    }

    /// P_dd T, over the windows of its rows.
    fn build_pdd_t(&mut self) {
        let (nf, nd) = (self.free.len(), self.dep.len());
        for r in 0..nd {
            let (lo, hi) = (self.pt_lo[r], self.pt_hi[r]);
            let row = r * nf;
            self.pdd_t[row + lo..row + hi].fill(0.0);
            for nz in self.pdd_ptr[r]..self.pdd_ptr[r + 1] {
                let (c, v) = (self.pdd_col[nz], self.pdd_val[nz]);
                let (cl, ch) = (self.t_lo[c], self.t_hi[c]);
                let src = &self.t_map[c * nf + cl..c * nf + ch];
                for (t, s) in self.pdd_t[row + cl..row + ch].iter_mut().zip(src) {
                    *t += v * s;
                }
            }
        }
    }

    /// H (upper triangle): P_ff, TᵀP_ddT accumulated over the rows of T, the P_fd terms, the
    /// slack regulariser.
    fn build_reduced_hessian(&mut self) {
        let (nf, nd) = (self.free.len(), self.dep.len());
        self.h.fill(0.0);
        for &(i, j, v) in &self.p_ff {
            self.h[i * nf + j] += v;
        }
        for k in 0..nd {
            let (plo, phi) = (self.pt_lo[k], self.pt_hi[k]);
            let pt = &self.pdd_t[k * nf..(k + 1) * nf];
            for i in self.t_lo[k]..self.t_hi[k] {
                let tki = self.t_map[k * nf + i];
                if tki == 0.0 {
                    continue;
                }
                let from = i.max(plo);
                if from >= phi {
                    continue;
                }
                let hrow = &mut self.h[i * nf + from..i * nf + phi];
                for (h, p) in hrow.iter_mut().zip(&pt[from..phi]) {
                    *h += tki * p;
                }
            }
        }
        for &(f, d, v) in &self.p_fd {
            for j in self.t_lo[d]..self.t_hi[d] {
                let x = v * self.t_map[d * nf + j];
                if j >= f {
                    self.h[f * nf + j] += x;
                }
                if j <= f {
                    self.h[j * nf + f] += x;
                }
            }
        }
        for &s in &self.slack_free {
            self.h[s * nf + s] += self.settings.slack_hessian;
        }
    }

    /// C = A_in,f + A_in,d T, compressed by row.
    fn build_reduced_rows(&mut self, av: &[f64]) {
        let nf = self.free.len();
        let n_in = self.solver.m();
        let mut nz = 0;
        for r in 0..n_in {
            self.c_ptr[r] = nz;
            let deps = &self.in_dep_entries[self.in_dep_ptr[r]..self.in_dep_ptr[r + 1]];
            let own = &self.in_entries[self.in_ptr[r]..self.in_ptr[r + 1]];
            if deps.is_empty() {
                for &(f, src) in own {
                    self.c_col[nz] = f;
                    self.c_val[nz] = av[src];
                    nz += 1;
                }
                continue;
            }
            self.row_scratch.fill(0.0);
            for &(f, src) in own {
                self.row_scratch[f] += av[src];
            }
            for &(d, src) in deps {
                let v = av[src];
                for j in self.t_lo[d]..self.t_hi[d] {
                    self.row_scratch[j] += v * self.t_map[d * nf + j];
                }
            }
            for (j, &v) in self.row_scratch.iter().enumerate() {
                if v != 0.0 {
                    self.c_col[nz] = j;
                    self.c_val[nz] = v;
                    nz += 1;
                }
            }
        }
        self.c_ptr[n_in] = nz;
    }

    /// t = E_d⁻¹ b_eq (forward substitution).
    fn eliminate_equalities(&mut self, b: &[f64], av: &[f64]) {
        let nd = self.dep.len();
        for r in 0..nd {
            let mut s = b[r];
            for &(c, src) in &self.ed_entries[self.ed_ptr[r]..self.ed_ptr[r + 1]] {
                s -= av[src] * self.t_vec[c];
            }
            self.t_vec[r] = s / av[self.ed_diag[r]];
        }
    }

    /// f = q_f + P_fd t + Tᵀ(q_d + P_dd t).
    fn reduce_linear_term(&mut self, q: &[f64]) {
        let (nf, nd) = (self.free.len(), self.dep.len());
        for r in 0..nd {
            let mut s = q[self.dep[r]];
            for nz in self.pdd_ptr[r]..self.pdd_ptr[r + 1] {
                s += self.pdd_val[nz] * self.t_vec[self.pdd_col[nz]];
            }
            self.w_vec[r] = s;
        }
        for i in 0..nf {
            self.f_red[i] = q[self.free[i]];
        }
        for &(f, d, v) in &self.p_fd {
            self.f_red[f] += v * self.t_vec[d];
        }
        for k in 0..nd {
            let w = self.w_vec[k];
            let (lo, hi) = (self.t_lo[k], self.t_hi[k]);
            for (f, t) in self.f_red[lo..hi]
                .iter_mut()
                .zip(&self.t_map[k * nf + lo..k * nf + hi])
            {
                *f += t * w;
            }
        }
    }

    /// b_in − A_in,d t.
    fn reduce_bounds(&mut self, b: &[f64], av: &[f64]) {
        let n_eq = self.n_eq;
        self.b_red.copy_from_slice(&b[n_eq..]);
        for r in 0..self.b_red.len() {
            for &(d, src) in &self.in_dep_entries[self.in_dep_ptr[r]..self.in_dep_ptr[r + 1]] {
                self.b_red[r] -= av[src] * self.t_vec[d];
            }
        }
    }

    /// Solves the reduced QP hot-started from the kept working set, and keeps the new working
    /// set for the next hot start.
    fn solve_reduced(&mut self, limits: &QpSolveLimits) -> Result<(), QpFailure> {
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
        Ok(())
    }

    /// The full primal: z_f, z_d = t + T z_f.
    fn recover_primal(&mut self) {
        let (nf, nd) = (self.free.len(), self.dep.len());
        let x = self.solver.x();
        for i in 0..nf {
            self.z[self.free[i]] = x[i];
        }
        for k in 0..nd {
            let (lo, hi) = (self.t_lo[k], self.t_hi[k]);
            let mut s = self.t_vec[k];
            for (t, xj) in self.t_map[k * nf + lo..k * nf + hi].iter().zip(&x[lo..hi]) {
                s += t * xj;
            }
            self.z[self.dep[k]] = s;
        }
    }

    /// Duals: the inequality rows' from the solver; the equality rows' from stationarity in
    /// the eliminated variables, E_dᵀ y = −(P z + q + A_inᵀ z_in)_d, by back substitution.
    fn recover_duals(&mut self, qp: &MpcQp) {
        let (nd, n_eq) = (self.dep.len(), self.n_eq);
        let (q, av) = (qp.q(), &qp.a().nzval);
        self.duals[..n_eq].fill(0.0);
        self.duals[n_eq..].copy_from_slice(self.solver.multipliers());
        let (pm, a) = (qp.p(), qp.a());
        self.pz.fill(0.0);
        for col in 0..pm.n {
            for nz in pm.colptr[col]..pm.colptr[col + 1] {
                let (row, v) = (pm.rowval[nz], pm.nzval[nz]);
                self.pz[row] += v * self.z[col];
                if row != col {
                    self.pz[col] += v * self.z[row];
                }
            }
        }
        for k in 0..nd {
            let d = self.dep[k];
            let mut s = q[d] + self.pz[d];
            for nz in a.colptr[d]..a.colptr[d + 1] {
                let row = a.rowval[nz];
                if row >= n_eq {
                    s += a.nzval[nz] * self.duals[row];
                }
            }
            self.scratch[k] = -s;
        }
        // Back substitution with E_dᵀ (its rows are the equality rows in order, so y is
        // indexed by row).
        for r in (0..nd).rev() {
            let y = self.scratch[r] / av[self.ed_diag[r]];
            self.duals[r] = y;
            for &(c, src) in &self.ed_entries[self.ed_ptr[r]..self.ed_ptr[r + 1]] {
                self.scratch[c] -= av[src] * y;
            }
        }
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
        let av = &qp.a().nzval;
        self.build_elimination_map(av)?;
        self.build_pdd_t();
        self.build_reduced_hessian();
        self.build_reduced_rows(av);
        self.solver
            .setup_csr(&self.h, &self.c_ptr, &self.c_col, &self.c_val)
            .map_err(|_| QpFailure::Numerical)
    }

    fn feedback(&mut self, qp: &MpcQp, limits: &QpSolveLimits) -> Result<SolveStatus, QpFailure> {
        let (q, b) = (qp.q(), qp.b());
        let av = &qp.a().nzval;
        self.eliminate_equalities(b, av);
        self.reduce_linear_term(q);
        self.reduce_bounds(b, av);
        self.solve_reduced(limits)?;
        self.recover_primal();
        self.recover_duals(qp);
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
