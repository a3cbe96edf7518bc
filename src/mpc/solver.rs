//! The controller: RTI (prepare / feedback) on the configured QP backend (the active-set solver
//! by default, clarabel as the alternative) and full SQP on clarabel, warm-started by shifting.
//!
//! One clarabel solver is built at construction and kept for the controller's life; every QP
//! afterwards goes through `update_A` (prepare), `update_q` / `update_b` (feedback) and
//! `solve`, so the symbolic factorisation, the workspace and every buffer here are allocated
//! once. See docs/mpc.md for what clarabel itself allocates during `solve` (measured).

use std::time::Instant;

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSettingsBuilder, SupportedConeT};

use crate::config::ConfigError;
use crate::mpc::active_set::ActiveSetSettings;
use std::sync::atomic::{AtomicU64, Ordering};

use crate::mpc::backend::{
    ActiveSetBackend, ActiveSetBackendSettings, ClarabelBackend, QpBackend, QpSolveLimits,
};
use crate::mpc::comparison;
use crate::mpc::condensed::CondensedQp;
use crate::mpc::ocp::{Layout, Ocp, OcpKind, References, STATE_ROWS, StraightPath};
use crate::mpc::qp::QpData;
use crate::mpc::settings::{Formulation, MpcSettings, QpBackendKind, SolveMode};
use crate::vehicle::{A_MPC, A_RL, Input, NU, NX, OMEGA, SX, SY, State, V};

/// A controller that could not be built.
#[derive(Debug, thiserror::Error)]
pub enum MpcError {
    /// The settings break a documented bound.
    #[error(transparent)]
    Settings(#[from] ConfigError),
    /// clarabel rejected the problem or its settings at construction.
    #[error("clarabel setup failed: {0}")]
    Solver(String),
    /// The references do not fit the horizon.
    #[error("references: {0}")]
    References(String),
}

/// Why clarabel did not deliver a usable QP solution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QpFailure {
    /// The QP was reported primal infeasible (cannot happen with soft state constraints
    /// unless the hard input bounds are inconsistent).
    PrimalInfeasible,
    /// The QP was reported dual infeasible (unbounded).
    DualInfeasible,
    /// The interior-point iteration cap was hit and the last iterate does not meet
    /// `reduced_qp_tolerance`.
    MaxIterations,
    /// clarabel's time limit (the solve's time budget) was hit.
    MaxTime,
    /// Numerical trouble or insufficient progress.
    Numerical,
    /// The solution contained a non-finite number.
    NonFinite,
    /// A data update was rejected.
    DataUpdate,
}

/// Outcome of one solve. Every status leaves a finite plan in [`Solution`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SolveStatus {
    /// Not solved yet.
    Unsolved,
    /// The QP (RTI) or the SQP converged.
    Solved,
    /// The (last) QP met only `reduced_qp_tolerance`: clarabel reported reduced accuracy, or
    /// the QP stopped at its iteration cap (the bounded work of RTI) with an iterate that
    /// meets it. The plan is used.
    SolvedInaccurate,
    /// SQP stopped at its iteration cap; the plan is the last QP solution.
    MaxSqpIterations,
    /// SQP stopped at the time budget; the plan is the last QP solution.
    TimeBudgetExceeded,
    /// The (first) QP failed: the plan is the shifted previous plan.
    QpFailed(QpFailure),
    /// x0 or λ was not finite: the plan is the shifted previous plan.
    InvalidInput,
}

impl SolveStatus {
    /// Whether the plan is the shifted previous plan rather than a fresh solution.
    pub fn is_fallback(&self) -> bool {
        matches!(
            self,
            SolveStatus::QpFailed(_) | SolveStatus::InvalidInput | SolveStatus::Unsolved
        )
    }

    /// A stable name for telemetry and JSON output.
    pub fn as_str(&self) -> &'static str {
        match self {
            SolveStatus::Unsolved => "unsolved",
            SolveStatus::Solved => "solved",
            SolveStatus::SolvedInaccurate => "solved_inaccurate",
            SolveStatus::MaxSqpIterations => "max_sqp_iterations",
            SolveStatus::TimeBudgetExceeded => "time_budget_exceeded",
            SolveStatus::QpFailed(QpFailure::PrimalInfeasible) => "qp_primal_infeasible",
            SolveStatus::QpFailed(QpFailure::DualInfeasible) => "qp_dual_infeasible",
            SolveStatus::QpFailed(QpFailure::MaxIterations) => "qp_max_iterations",
            SolveStatus::QpFailed(QpFailure::MaxTime) => "qp_max_time",
            SolveStatus::QpFailed(QpFailure::Numerical) => "qp_numerical_error",
            SolveStatus::QpFailed(QpFailure::NonFinite) => "qp_non_finite",
            SolveStatus::QpFailed(QpFailure::DataUpdate) => "qp_data_update_rejected",
            SolveStatus::InvalidInput => "invalid_input",
        }
    }
}

/// The plan of one solve. All buffers are sized at construction.
#[derive(Debug, Clone)]
pub struct Solution {
    /// Outcome.
    pub status: SolveStatus,
    /// The input to apply now, `u_0 = [a_mpc, ω]`.
    pub u0: Input,
    /// J + ρ·Σ(minimal slacks of the predicted states): equals J when no soft constraint is
    /// violated.
    pub cost: f64,
    /// QPs solved (1 for RTI).
    pub iterations: u32,
    /// Interior-point iterations over all QPs.
    pub qp_iterations: u32,
    /// Wall-clock time of the solve (s): the feedback phase for RTI, everything for SQP.
    pub solve_time_s: f64,
    /// Largest soft-constraint violation of the predicted states.
    pub max_slack: f64,
    /// Largest per-stage sum of the multipliers of the soft-constraint rows of the (last) QP,
    /// in cost per unit of slack; 0 for a fallback. The KKT condition of slack σ_k reads
    /// `slack_penalty = Σ_j z_kj + z_σk`, so this never exceeds `slack_penalty`, and the
    /// penalty is exact (the slacks vanish whenever the hard-constrained QP is feasible) while
    /// the multipliers of the hard-constrained problem stay below it: the margin
    /// `slack_penalty / max_soft_multiplier` of a solution with zero slack is that safety
    /// factor.
    pub max_soft_multiplier: f64,
    /// The QP solver that produced the plan (`clarabel` after a fallback of the active-set
    /// backend).
    pub backend: QpBackendKind,
    /// Rows of the QP held active at the solution by the active-set backend (0 for clarabel).
    pub active_rows: u32,
    x: Vec<State>,
    u: Vec<Input>,
    a_mpc: Vec<f64>,
    speed: Vec<f64>,
}

impl Solution {
    fn new(horizon: usize) -> Self {
        Self {
            status: SolveStatus::Unsolved,
            u0: [0.0; NU],
            cost: 0.0,
            iterations: 0,
            qp_iterations: 0,
            solve_time_s: 0.0,
            max_slack: 0.0,
            max_soft_multiplier: 0.0,
            backend: QpBackendKind::Clarabel,
            active_rows: 0,
            x: vec![[0.0; NX]; horizon + 1],
            u: vec![[0.0; NU]; horizon],
            a_mpc: vec![0.0; horizon],
            speed: vec![0.0; horizon + 1],
        }
    }
    /// Predicted states x_0..=x_N.
    pub fn x(&self) -> &[State] {
        &self.x
    }
    /// Planned inputs u_0..u_{N−1}.
    pub fn u(&self) -> &[Input] {
        &self.u
    }
    /// The predicted MPC command sequence û_mpc (unit command), observed by the agent.
    pub fn predicted_a_mpc(&self) -> &[f64] {
        &self.a_mpc
    }
    /// The predicted speeds v_0..=v_N (m/s).
    pub fn predicted_speed_mps(&self) -> &[f64] {
        &self.speed
    }
}

/// The QP of one Gauss–Newton step in the configured [`Formulation`].
#[derive(Debug, Clone)]
pub enum MpcQp {
    /// Every state and input a variable ([`QpData`]).
    Sparse(QpData),
    /// Inputs, x_0, a_rl and unweighted s_x eliminated ([`CondensedQp`]).
    Condensed(CondensedQp),
}

impl MpcQp {
    fn new(ocp: &Ocp, formulation: Formulation) -> Result<Self, MpcError> {
        Ok(match formulation {
            Formulation::Sparse => MpcQp::Sparse(QpData::new(ocp)),
            Formulation::Condensed => MpcQp::Condensed(
                CondensedQp::new(ocp)
                    .map_err(|e| MpcError::Solver(format!("condensed formulation: {e}")))?,
            ),
        })
    }
    /// P (upper triangle, CSC).
    pub fn p(&self) -> &CscMatrix<f64> {
        match self {
            MpcQp::Sparse(qp) => qp.p(),
            MpcQp::Condensed(qp) => qp.p(),
        }
    }
    /// q.
    pub fn q(&self) -> &[f64] {
        match self {
            MpcQp::Sparse(qp) => qp.q(),
            MpcQp::Condensed(qp) => qp.q(),
        }
    }
    /// A (CSC).
    pub fn a(&self) -> &CscMatrix<f64> {
        match self {
            MpcQp::Sparse(qp) => qp.a(),
            MpcQp::Condensed(qp) => qp.a(),
        }
    }
    /// b.
    pub fn b(&self) -> &[f64] {
        match self {
            MpcQp::Sparse(qp) => qp.b(),
            MpcQp::Condensed(qp) => qp.b(),
        }
    }
    /// clarabel's cone description of the rows.
    pub fn cones(&self) -> [SupportedConeT<f64>; 2] {
        match self {
            MpcQp::Sparse(qp) => qp.cones(),
            MpcQp::Condensed(qp) => qp.cones(),
        }
    }
    /// The sparse QP, if that is the formulation.
    pub fn sparse(&self) -> Option<&QpData> {
        match self {
            MpcQp::Sparse(qp) => Some(qp),
            MpcQp::Condensed(_) => None,
        }
    }
    /// The condensed QP, if that is the formulation.
    pub fn condensed(&self) -> Option<&CondensedQp> {
        match self {
            MpcQp::Sparse(_) => None,
            MpcQp::Condensed(qp) => Some(qp),
        }
    }
    pub(crate) fn q_vec(&self) -> &Vec<f64> {
        match self {
            MpcQp::Sparse(qp) => qp.q_vec(),
            MpcQp::Condensed(qp) => qp.q_vec(),
        }
    }
    pub(crate) fn b_vec(&self) -> &Vec<f64> {
        match self {
            MpcQp::Sparse(qp) => qp.b_vec(),
            MpcQp::Condensed(qp) => qp.b_vec(),
        }
    }

    /// Writes A and b of the QP linearised at `(w_bar, lambda)` (x0 and λ inserted at feedback).
    fn linearise(&mut self, ocp: &Ocp, w_bar: &[f64], lambda: f64, constraint: &mut [f64]) {
        match self {
            MpcQp::Sparse(qp) => linearise(ocp, qp, w_bar, lambda, constraint),
            MpcQp::Condensed(qp) => qp.linearise(ocp, &ocp.layout, w_bar, lambda),
        }
    }

    /// Inserts the parameters x0, λ and the references χ, μ (q and b).
    fn set_feedback(
        &mut self,
        ocp: &Ocp,
        x0: &State,
        lambda: f64,
        x_ref: &[State],
        u_ref: &[Input],
    ) {
        match self {
            MpcQp::Sparse(qp) => {
                qp.set_linear_cost(ocp, x_ref, u_ref);
                qp.set_parameters(x0, lambda);
            }
            MpcQp::Condensed(qp) => qp.set_feedback(ocp, x0, lambda, x_ref, u_ref),
        }
    }

    /// The full variable vector ([`Layout`]) of the QP solution `z`.
    fn expand(&self, ocp: &Ocp, z: &[f64], x0: &State, lambda: f64, w_bar: &[f64], w: &mut [f64]) {
        match self {
            MpcQp::Sparse(_) => w.copy_from_slice(z),
            MpcQp::Condensed(qp) => qp.expand(&ocp.layout, z, x0, lambda, w_bar, w),
        }
    }
}

/// Nonlinear MPC of paper eq. 4 on clarabel.
pub struct Mpc {
    settings: MpcSettings,
    ocp: Ocp,
    qp: MpcQp,
    /// The reference solver: SQP, the `clarabel` RTI backend and the fallback of the
    /// active-set backend.
    clarabel: ClarabelBackend,
    /// The `active_set` RTI backend, if configured.
    active_set: Option<ActiveSetBackend>,
    /// clarabel holds the current linearisation (its `update_A` is skipped while the
    /// active-set backend runs RTI, and done before a fallback solve).
    clarabel_current: bool,
    /// Which backend's primal and duals belong to the last solution.
    last_backend: QpBackendKind,
    /// The linearisation point was shifted since the last prepare.
    shifted: bool,
    counters: BackendCounters,
    refs: References,
    /// World position (m) of the solver frame's origin. The OCP is translation invariant;
    /// solving it in a frame centred on the vehicle keeps the QP data small and clarabel's
    /// relative tolerances meaningful wherever the vehicle is in the world.
    origin: [f64; 2],
    /// The linearisation point w̄ (the shifted previous solution in RTI), solver frame.
    guess: Vec<f64>,
    /// The λ̄ of the linearisation point (the previous step's λ in RTI).
    guess_lambda: f64,
    /// The λ of the last solution.
    last_lambda: f64,
    /// The last solution's variable vector, solver frame.
    last: Vec<f64>,
    /// Scratch for the NLP constraint values.
    constraint: Vec<f64>,
    /// χ in the solver frame.
    x_ref_local: Vec<State>,
    /// χ in the world frame.
    x_ref: Vec<State>,
    u_ref: Vec<Input>,
    solution: Solution,
    /// A solution newer than the guess exists (shift it at the next prepare).
    fresh: bool,
    prepared: bool,
}

impl std::fmt::Debug for Mpc {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Mpc")
            .field("settings", &self.settings)
            .field("kind", &self.ocp.kind)
            .field("status", &self.solution.status)
            .finish_non_exhaustive()
    }
}

/// clarabel settings tuned for a small, well-scaled, repeatedly solved QP: those of one RTI QP
/// (`max_iter` = `max_qp_iterations`, the reduced tolerances = `reduced_qp_tolerance`), what a
/// one-shot solve of the same QP uses. The controller's own solver is built with the larger of
/// the RTI and SQP caps and stops each QP at its mode's cap from the termination callback.
pub fn clarabel_settings(s: &MpcSettings) -> DefaultSettings<f64> {
    let tol = s.solver.qp_tolerance;
    let reduced = s.solver.reduced_qp_tolerance;
    DefaultSettingsBuilder::default()
        .verbose(false)
        .presolve_enable(false)
        .input_sparse_dropzeros(false)
        .equilibrate_enable(s.solver.equilibrate)
        .direct_solve_method("qdldl".to_string())
        .max_iter(s.solver.max_qp_iterations)
        // The budget is enforced by `Mpc` per QP (see `Deadline`); clarabel's own limit would
        // count its accumulated timers of earlier solves.
        .time_limit(f64::INFINITY)
        .tol_gap_abs(tol)
        .tol_gap_rel(tol)
        .tol_feas(tol)
        .reduced_tol_gap_abs(reduced)
        .reduced_tol_gap_rel(reduced)
        .reduced_tol_feas(reduced)
        .max_threads(1)
        .iterative_refinement_enable(s.solver.qp_refinement_steps > 0)
        .iterative_refinement_max_iter(s.solver.qp_refinement_steps.max(1))
        .build()
        .expect("clarabel settings from validated MpcSettings")
}

/// How often the active-set RTI backend did not deliver and clarabel solved the same QP.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BackendCounters {
    /// Feedbacks that stopped at `active_set_max_iterations`.
    pub cap_hits: u64,
    /// Feedbacks that failed otherwise (infeasible, numerical).
    pub failures: u64,
    /// clarabel solves that replaced them.
    pub clarabel_solves: u64,
}

/// Totals over every controller of the process: active-set RTI feedbacks, those that stopped
/// at the iteration cap and those that failed otherwise (each then solved by clarabel). Run
/// summaries (`ac3 eval`) report them; relaxed atomics, no allocation or blocking.
static PROCESS_ACTIVE_SET_FEEDBACKS: AtomicU64 = AtomicU64::new(0);
static PROCESS_CAP_HITS: AtomicU64 = AtomicU64::new(0);
static PROCESS_FAILURES: AtomicU64 = AtomicU64::new(0);

/// The process-wide active-set totals: (feedbacks, iteration-cap hits, other failures).
pub fn process_active_set_counts() -> (u64, u64, u64) {
    (
        PROCESS_ACTIVE_SET_FEEDBACKS.load(Ordering::Relaxed),
        PROCESS_CAP_HITS.load(Ordering::Relaxed),
        PROCESS_FAILURES.load(Ordering::Relaxed),
    )
}

/// The active-set backend's settings from the controller's.
pub fn active_set_backend_settings(s: &MpcSettings) -> ActiveSetBackendSettings {
    ActiveSetBackendSettings {
        solver: ActiveSetSettings {
            max_iterations: s.solver.active_set_max_iterations,
            primal_tolerance: s.solver.active_set_tolerance,
            ..ActiveSetSettings::default()
        },
        slack_hessian: s.solver.active_set_slack_hessian,
    }
}

impl Mpc {
    /// A controller for `settings` (validated here) solving the `kind` OCP.
    pub fn new(settings: &MpcSettings, kind: OcpKind) -> Result<Self, MpcError> {
        settings.check(std::path::Path::new("(MpcSettings)"))?;
        let ocp = Ocp::new(settings, kind);
        let layout = ocp.layout;
        let n = layout.horizon();
        let mut mpc_qp = MpcQp::new(&ocp, settings.solver.formulation)?;
        let refs = References::constant(n, 0.0);
        let mut x_ref = vec![[0.0; NX]; n + 1];
        let mut u_ref = vec![[0.0; NU]; n];
        ocp.references(
            &refs.v_ref_mps,
            &refs.path,
            &[0.0; NX],
            0.0,
            &mut x_ref,
            &mut u_ref,
        );
        // clarabel equilibrates once, on the data it is built with, and reuses that scaling for
        // every update: build it on a representative operating point (straight driving at
        // `scaling_speed_mps`) rather than on the all-zero guess, where many Jacobian entries
        // vanish. Measured: fewer and less variable interior-point iterations (docs/mpc.md).
        let mut guess = vec![0.0; layout.n_var()];
        for i in 0..=n {
            guess[layout.x(i) + V] = settings.solver.scaling_speed_mps;
        }
        let mut constraint = vec![0.0; layout.n_rows()];
        mpc_qp.linearise(&ocp, &guess, 0.0, &mut constraint);
        let x0 = layout.state(&guess, 0);
        mpc_qp.set_feedback(&ocp, &x0, 0.0, &x_ref, &u_ref);
        guess.fill(0.0);
        let mut clarabel = clarabel_settings(settings);
        clarabel.max_iter = settings
            .solver
            .max_qp_iterations
            .max(settings.solver.sqp_max_qp_iterations);
        // The tighter mode's tolerance; the looser mode stops in the callback (`QpLimits`).
        let tol = settings
            .solver
            .qp_tolerance
            .min(settings.solver.sqp_qp_tolerance);
        clarabel.tol_gap_abs = tol;
        clarabel.tol_gap_rel = tol;
        clarabel.tol_feas = tol;
        let clarabel = ClarabelBackend::new(&mpc_qp, clarabel).map_err(MpcError::Solver)?;
        let active_set = (settings.solver.backend == QpBackendKind::ActiveSet)
            .then(|| ActiveSetBackend::new(&mpc_qp, active_set_backend_settings(settings)));
        Ok(Self {
            settings: settings.clone(),
            ocp,
            qp: mpc_qp,
            clarabel,
            active_set,
            clarabel_current: false,
            last_backend: QpBackendKind::Clarabel,
            shifted: false,
            counters: BackendCounters::default(),
            refs,
            origin: [0.0; 2],
            last: guess.clone(),
            guess,
            guess_lambda: 0.0,
            last_lambda: 0.0,
            constraint,
            x_ref_local: x_ref.clone(),
            x_ref,
            u_ref,
            solution: Solution::new(n),
            fresh: false,
            prepared: false,
        })
    }

    /// The settings.
    pub fn settings(&self) -> &MpcSettings {
        &self.settings
    }
    /// The OCP (model, weights, bounds, layout).
    pub fn ocp(&self) -> &Ocp {
        &self.ocp
    }
    /// The current QP data (unscaled), as last prepared and fed back, in the configured
    /// formulation.
    pub fn qp(&self) -> &MpcQp {
        &self.qp
    }
    /// The variable vector of the last solution (layout: [`Layout`], whatever the
    /// formulation), in the solver frame (positions relative to [`Mpc::frame_origin`]).
    pub fn last_variables(&self) -> &[f64] {
        &self.last
    }
    /// The current linearisation point w̄, in the solver frame.
    pub fn linearisation_point(&self) -> &[f64] {
        &self.guess
    }
    /// World position (m) of the solver frame's origin: the QP, [`Mpc::last_variables`],
    /// [`Mpc::linearisation_point`] and [`Mpc::x_ref_solver_frame`] are relative to it.
    pub fn frame_origin(&self) -> [f64; 2] {
        self.origin
    }
    /// `x` (world frame) expressed in the solver frame.
    pub fn to_solver_frame(&self, x: &State) -> State {
        let mut local = *x;
        local[SX] -= self.origin[0];
        local[SY] -= self.origin[1];
        local
    }
    /// The state references χ_0..=χ_N of the last solve, in the solver frame.
    pub fn x_ref_solver_frame(&self) -> &[State] {
        &self.x_ref_local
    }
    /// The dual variables `z` of the last QP, one per row of [`Mpc::qp`]'s A (clarabel
    /// convention: `P w + q + Aᵀ z = 0`, `z ≥ 0` on the inequalities). The inequality rows are
    /// the same in both formulations; the equality rows are the formulation's own.
    pub fn qp_duals(&self) -> &[f64] {
        self.backend(self.last_backend).duals()
    }

    /// Counts of the RTI backend's failures that were solved by clarabel instead.
    pub fn backend_counters(&self) -> BackendCounters {
        self.counters
    }

    /// The primal solution of the last successful QP of either backend (in the QP's
    /// variables), for comparisons; see [`Mpc::qp`].
    pub fn qp_primal(&self) -> &[f64] {
        self.backend(self.last_backend).primal()
    }

    /// Solves the QP of the last feedback again with clarabel at `tolerance` (at most
    /// `sqp_max_qp_iterations` iterations) and returns the largest |Δ| between its inputs
    /// u_0..u_{N−1} and the last plan's, or `None` if clarabel fails. Verification: the
    /// comparison of the backends on the same QPs (allocates; not for the control loop).
    pub fn compare_with_clarabel(&mut self, tolerance: f64) -> Option<f64> {
        let l = self.ocp.layout;
        if self.solution.status.is_fallback() {
            return None;
        }
        if !self.clarabel_current {
            self.clarabel.prepare(&self.qp, false).ok()?;
            self.clarabel_current = true;
        }
        let limits = QpSolveLimits {
            max_iterations: self.settings.solver.sqp_max_qp_iterations,
            tolerance,
            reduced_tolerance: self.settings.solver.reduced_qp_tolerance,
            time_budget_s: 10.0,
        };
        self.clarabel.feedback(&self.qp, &limits).ok()?;
        let x0 = l.state(&self.last, 0);
        let mut w = vec![0.0; l.n_var()];
        self.qp.expand(
            &self.ocp,
            self.clarabel.primal(),
            &x0,
            self.last_lambda,
            &self.guess,
            &mut w,
        );
        let mut du: f64 = 0.0;
        for i in 0..l.horizon() {
            let (a, b) = (l.input(&w, i), l.input(&self.last, i));
            for j in 0..NU {
                du = du.max((a[j] - b[j]).abs());
            }
        }
        Some(du)
    }

    /// clarabel's primal and multipliers of its last QP solve (after
    /// [`Mpc::compare_with_clarabel`]: the reference solution of the last feedback's QP), in
    /// the QP's variables and rows. Verification only.
    pub fn clarabel_qp_solution(&self) -> (&[f64], &[f64]) {
        (self.clarabel.primal(), self.clarabel.duals())
    }

    /// The variable vector ([`Layout`]) of QP solution `z` of the last feedback, expanded
    /// as the plan is. Verification only (allocates).
    pub fn expand_qp_solution(&self, z: &[f64]) -> Vec<f64> {
        let l = self.ocp.layout;
        let x0 = l.state(&self.last, 0);
        let mut w = vec![0.0; l.n_var()];
        self.qp
            .expand(&self.ocp, z, &x0, self.last_lambda, &self.guess, &mut w);
        w
    }

    fn backend(&self, kind: QpBackendKind) -> &dyn QpBackend {
        backend_of(kind, &self.active_set, &self.clarabel)
    }
    /// The state references χ_0..=χ_N of the last solve (world frame).
    pub fn x_ref(&self) -> &[State] {
        &self.x_ref
    }
    /// The input references μ_0..μ_{N−1} of the last feedback.
    pub fn u_ref(&self) -> &[Input] {
        &self.u_ref
    }
    /// The last solution.
    pub fn solution(&self) -> &Solution {
        &self.solution
    }
    /// The layout of the variable vector.
    pub fn layout(&self) -> &Layout {
        &self.ocp.layout
    }

    /// Replaces the linearisation point by the nominal rollout from `x0` holding the
    /// equilibrium input `[a_rl, 0]` (clamped to the bounds), and forgets the previous plan.
    /// Used for the first step and for repeatable benchmarks. A non-finite `x0` or `lambda`
    /// leaves the guess unchanged (the following feedback reports `InvalidInput` for it), so a
    /// bad measurement can never poison the linearisation point.
    pub fn reset_guess(&mut self, x0: &State, lambda: f64) {
        if !x0.iter().all(|v| v.is_finite()) || !lambda.is_finite() {
            return;
        }
        let (a_rl0, lambda) = self.ocp.effective_compensation(x0[A_RL], lambda);
        let l = self.ocp.layout;
        let ts = self.ocp.rk4.ts_s();
        self.origin = [x0[SX], x0[SY]];
        let b = &self.ocp.bounds;
        let mut x = *x0;
        x[SX] = 0.0;
        x[SY] = 0.0;
        x[A_RL] = a_rl0;
        for i in 0..=l.horizon() {
            self.guess[l.x(i)..l.x(i) + NX].copy_from_slice(&x);
            if i < l.horizon() {
                let hold = (a_rl0 + lambda * ts * (i as f64 + 0.5)).clamp(b.a_mpc[0], b.a_mpc[1]);
                let u = [hold, 0.0];
                self.guess[l.u(i)..l.u(i) + NU].copy_from_slice(&u);
                x = self.ocp.rk4.step(&x, &u, lambda);
                self.guess[l.slack(i + 1)] = self.ocp.minimal_slack(&x);
            }
        }
        self.guess_lambda = lambda;
        self.fresh = false;
        self.prepared = false;
        self.shifted = false;
        if let Some(b) = self.active_set.as_mut() {
            b.reset();
        }
    }

    /// RTI preparation phase: shift the previous solution (if there is a newer one than the
    /// linearisation point), linearise around it and hand `A` to clarabel. Runs before the
    /// state arrives. Bounded work, no allocation.
    pub fn prepare(&mut self, refs: &References) -> Result<(), MpcError> {
        self.set_references(refs)?;
        self.shift_and_linearise()
    }

    /// RTI preparation phase without the references: shift the previous solution and
    /// linearise around it. The linearisation does not depend on the reference speeds, which
    /// only enter the QP's linear term in the feedback phase, so a loop that learns the
    /// reference together with the state (the services: the plant sends both) prepares with
    /// this while it waits, and hands the references to [`Mpc::feedback_with`]. Bounded work,
    /// no allocation.
    pub fn prepare_linearisation(&mut self) -> Result<(), MpcError> {
        self.shift_and_linearise()
    }

    fn shift_and_linearise(&mut self) -> Result<(), MpcError> {
        self.shift_if_fresh();
        // Centre the frame on the predicted current position.
        let x = self.ocp.layout.x(0);
        self.recenter([
            self.origin[0] + self.guess[x + SX],
            self.origin[1] + self.guess[x + SY],
        ]);
        self.linearise_guess(true)
    }

    fn shift_if_fresh(&mut self) {
        if self.fresh {
            shift(&self.ocp, &self.last, self.last_lambda, &mut self.guess);
            self.guess_lambda = self.last_lambda;
            self.fresh = false;
            self.shifted = true;
        }
    }

    /// Moves the solver frame's origin to `origin` (world, m).
    fn recenter(&mut self, origin: [f64; 2]) {
        let d = [origin[0] - self.origin[0], origin[1] - self.origin[1]];
        let l = self.ocp.layout;
        for w in [&mut self.guess, &mut self.last] {
            for i in 0..=l.horizon() {
                w[l.x(i) + SX] -= d[0];
                w[l.x(i) + SY] -= d[1];
            }
        }
        self.origin = origin;
    }

    fn set_references(&mut self, refs: &References) -> Result<(), MpcError> {
        let n = self.ocp.layout.horizon();
        if refs.v_ref_mps.len() != n + 1 {
            return Err(MpcError::References(format!(
                "v_ref_mps has {} values, the horizon needs N + 1 = {}",
                refs.v_ref_mps.len(),
                n + 1
            )));
        }
        if let Some(bad) = refs.v_ref_mps.iter().find(|v| !v.is_finite()) {
            return Err(MpcError::References(format!("v_ref_mps contains {bad}")));
        }
        self.refs.v_ref_mps.copy_from_slice(&refs.v_ref_mps);
        self.refs.path = refs.path;
        Ok(())
    }

    /// Linearises at the guess and hands the QP to the RTI backend (`rti`) or to clarabel.
    fn linearise_guess(&mut self, rti: bool) -> Result<(), MpcError> {
        self.qp.linearise(
            &self.ocp,
            &self.guess,
            self.guess_lambda,
            &mut self.constraint,
        );
        let shifted = std::mem::take(&mut self.shifted);
        match self.active_set.as_mut() {
            Some(b) if rti => {
                self.clarabel_current = false;
                b.prepare(&self.qp, shifted)
            }
            _ => {
                self.clarabel_current = true;
                self.clarabel.prepare(&self.qp, shifted)
            }
        }
        .map_err(|e| MpcError::Solver(format!("QP preparation: {e:?}")))?;
        self.prepared = true;
        Ok(())
    }

    /// RTI feedback phase: insert the measured state `x0` (with `x0[5] = a_rl[0]` from the
    /// agent) and the agent's rate λ, solve the prepared QP and return the plan. If
    /// [`Mpc::prepare`] was not called since the last feedback, it is done here with the last
    /// references (same work, inside the feedback phase).
    pub fn feedback(&mut self, x0: &State, lambda: f64) -> &Solution {
        let start = Instant::now();
        if !self.prepared && self.shift_and_linearise().is_err() {
            self.fallback(SolveStatus::QpFailed(QpFailure::DataUpdate), start);
            return &self.solution;
        }
        self.prepared = false;
        let Some((x0, lambda)) = self.effective_parameters(x0, lambda) else {
            self.fallback(SolveStatus::InvalidInput, start);
            return &self.solution;
        };
        let x0 = self.to_solver_frame(&x0);
        let (cap, tol) = (
            self.settings.solver.max_qp_iterations,
            self.settings.solver.qp_tolerance,
        );
        self.insert_parameters(&x0, lambda);
        let mut result = Err(QpFailure::Numerical);
        let limits = QpSolveLimits {
            max_iterations: self.settings.solver.active_set_max_iterations,
            ..self.limits(cap, tol)
        };
        if let Some(b) = self.active_set.as_mut() {
            result = b.feedback(&self.qp, &limits);
            self.last_backend = QpBackendKind::ActiveSet;
            PROCESS_ACTIVE_SET_FEEDBACKS.fetch_add(1, Ordering::Relaxed);
            match result {
                Ok(_) => {}
                Err(QpFailure::MaxIterations) => {
                    self.counters.cap_hits += 1;
                    PROCESS_CAP_HITS.fetch_add(1, Ordering::Relaxed);
                }
                Err(_) => {
                    self.counters.failures += 1;
                    PROCESS_FAILURES.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
        if self.active_set.is_none() || result.is_err() {
            if self.active_set.is_some() {
                self.counters.clarabel_solves += 1;
            }
            result = self.solve_clarabel(cap, tol);
        }
        match result {
            Ok(status) => {
                let backend = self.backend(self.last_backend);
                let (iterations, active) = (backend.iterations(), backend.active_rows());
                self.qp.expand(
                    &self.ocp,
                    backend_of(self.last_backend, &self.active_set, &self.clarabel).primal(),
                    &x0,
                    lambda,
                    &self.guess,
                    &mut self.last,
                );
                self.last_lambda = lambda;
                self.solution.iterations = 1;
                self.solution.qp_iterations = iterations;
                self.solution.active_rows = active as u32;
                self.solution.backend = self.last_backend;
                self.publish(status, start);
                if self.last_backend == self.settings.solver.backend
                    && let Some(tolerance) = comparison::armed()
                {
                    let du = self.compare_with_clarabel(tolerance);
                    comparison::record(du);
                }
            }
            Err(failure) => self.fallback(SolveStatus::QpFailed(failure), start),
        }
        &self.solution
    }

    /// RTI feedback phase with this step's references: [`Mpc::feedback`] after the references
    /// are set. Invalid references (wrong length, non-finite) return `InvalidInput` and the
    /// shifted previous plan, and the next feedback linearises anew.
    pub fn feedback_with(&mut self, refs: &References, x0: &State, lambda: f64) -> &Solution {
        if self.set_references(refs).is_err() {
            self.prepared = false;
            self.fallback(SolveStatus::InvalidInput, Instant::now());
            return &self.solution;
        }
        self.feedback(x0, lambda)
    }

    /// Full SQP: iterate Gauss–Newton QPs from the (shifted) previous solution until the step
    /// is below `sqp_step_tolerance`, the iteration cap or the time budget.
    pub fn solve_sqp(&mut self, refs: &References, x0: &State, lambda: f64) -> &Solution {
        let start = Instant::now();
        if self.set_references(refs).is_err() {
            self.fallback(SolveStatus::InvalidInput, start);
            return &self.solution;
        }
        self.shift_if_fresh();
        let Some((x0, lambda)) = self.effective_parameters(x0, lambda) else {
            self.fallback(SolveStatus::InvalidInput, start);
            return &self.solution;
        };
        self.recenter([x0[SX], x0[SY]]);
        let x0 = self.to_solver_frame(&x0);
        let l = self.ocp.layout;
        self.guess[l.x(0)..l.x(0) + NX].copy_from_slice(&x0);
        self.guess_lambda = lambda;
        let mut qp_iterations = 0;
        let mut status = SolveStatus::MaxSqpIterations;
        let mut solved = 0;
        for _ in 0..self.settings.solver.max_sqp_iterations {
            if self.linearise_guess(false).is_err() {
                status = SolveStatus::QpFailed(QpFailure::DataUpdate);
                break;
            }
            self.prepared = false;
            let (cap, tol) = (
                self.settings.solver.sqp_max_qp_iterations,
                self.settings.solver.sqp_qp_tolerance,
            );
            self.insert_parameters(&x0, lambda);
            match self.solve_clarabel(cap, tol) {
                Ok(qp_status) => {
                    solved += 1;
                    qp_iterations += self.clarabel.iterations();
                    self.qp.expand(
                        &self.ocp,
                        self.clarabel.primal(),
                        &x0,
                        lambda,
                        &self.guess,
                        &mut self.last,
                    );
                    let w = &self.last;
                    let step = (0..l.x(l.horizon()) + NX)
                        .map(|k| (w[k] - self.guess[k]).abs())
                        .fold(0.0, f64::max);
                    self.guess.copy_from_slice(w);
                    self.last_lambda = lambda;
                    if step <= self.settings.solver.sqp_step_tolerance {
                        status = qp_status;
                        break;
                    }
                    if start.elapsed().as_secs_f64() > self.settings.solver.time_budget_s {
                        status = SolveStatus::TimeBudgetExceeded;
                        break;
                    }
                }
                Err(failure) => {
                    status = SolveStatus::QpFailed(failure);
                    break;
                }
            }
        }
        self.solution.iterations = solved;
        self.solution.qp_iterations = qp_iterations;
        self.solution.active_rows = 0;
        self.solution.backend = QpBackendKind::Clarabel;
        if solved == 0 {
            self.fallback(status, start);
        } else {
            // A failure after a successful iterate keeps that iterate as the plan.
            if let SolveStatus::QpFailed(_) = status {
                status = SolveStatus::MaxSqpIterations;
            }
            self.publish(status, start);
        }
        &self.solution
    }

    /// Runs the configured mode for one control step: RTI (prepare + feedback) or SQP.
    pub fn step(&mut self, refs: &References, x0: &State, lambda: f64) -> &Solution {
        match self.settings.solver.mode {
            SolveMode::Rti => {
                if self.prepare(refs).is_err() {
                    let start = Instant::now();
                    self.fallback(SolveStatus::InvalidInput, start);
                    return &self.solution;
                }
                self.feedback(x0, lambda)
            }
            SolveMode::Sqp => self.solve_sqp(refs, x0, lambda),
        }
    }

    fn effective_parameters(&self, x0: &State, lambda: f64) -> Option<(State, f64)> {
        if !x0.iter().all(|v| v.is_finite()) || !lambda.is_finite() {
            return None;
        }
        let (a_rl0, lambda) = self.ocp.effective_compensation(x0[A_RL], lambda);
        let mut x = *x0;
        x[A_RL] = a_rl0;
        Some((x, lambda))
    }

    /// Inserts the parameters x0, λ and the references (in the solver frame) into the QP.
    fn insert_parameters(&mut self, x0: &State, lambda: f64) {
        let path = StraightPath {
            origin_m: [
                self.refs.path.origin_m[0] - self.origin[0],
                self.refs.path.origin_m[1] - self.origin[1],
            ],
            heading_rad: self.refs.path.heading_rad,
        };
        self.ocp.references(
            &self.refs.v_ref_mps,
            &path,
            x0,
            lambda,
            &mut self.x_ref_local,
            &mut self.u_ref,
        );
        self.qp
            .set_feedback(&self.ocp, x0, lambda, &self.x_ref_local, &self.u_ref);
    }

    fn limits(&self, max_iterations: u32, tolerance: f64) -> QpSolveLimits {
        QpSolveLimits {
            max_iterations,
            tolerance,
            reduced_tolerance: self.settings.solver.reduced_qp_tolerance,
            time_budget_s: self.settings.solver.time_budget_s,
        }
    }

    /// Solves the current QP with clarabel with at most `max_iterations` interior-point
    /// iterations, to `tolerance` (the mode's); the status mapping is
    /// [`ClarabelBackend`]'s.
    fn solve_clarabel(
        &mut self,
        max_iterations: u32,
        tolerance: f64,
    ) -> Result<SolveStatus, QpFailure> {
        self.last_backend = QpBackendKind::Clarabel;
        if !self.clarabel_current {
            self.clarabel.prepare(&self.qp, false)?;
            self.clarabel_current = true;
        }
        let limits = self.limits(max_iterations, tolerance);
        self.clarabel.feedback(&self.qp, &limits)
    }

    /// Publishes the shifted previous plan (the linearisation point) with `status`.
    fn fallback(&mut self, status: SolveStatus, start: Instant) {
        self.last.copy_from_slice(&self.guess);
        self.last_lambda = self.guess_lambda;
        self.solution.active_rows = 0;
        if status != SolveStatus::InvalidInput {
            self.solution.iterations = 0;
            self.solution.qp_iterations = self.backend(self.last_backend).iterations();
        } else {
            self.solution.iterations = 0;
            self.solution.qp_iterations = 0;
        }
        self.publish(status, start);
    }

    /// The largest per-stage sum of the soft-constraint rows' multipliers of the last QP (the
    /// rows relaxed by σ_k, not `σ_k ≥ 0`). Both formulations end with the same soft rows.
    fn max_soft_multiplier(&self) -> f64 {
        let n = self.ocp.layout.horizon();
        let z = self.qp_duals();
        let first = z.len() - STATE_ROWS * n;
        z[first..]
            .chunks_exact(STATE_ROWS)
            .map(|stage| stage[..STATE_ROWS - 1].iter().sum::<f64>())
            .fold(0.0, f64::max)
    }

    /// Fills the [`Solution`] from `self.last`.
    fn publish(&mut self, status: SolveStatus, start: Instant) {
        let l = self.ocp.layout;
        let n = l.horizon();
        let mut penalty = 0.0;
        let mut max_slack: f64 = 0.0;
        for i in 0..=n {
            let x = l.state(&self.last, i);
            let mut world = x;
            world[SX] += self.origin[0];
            world[SY] += self.origin[1];
            self.solution.x[i] = world;
            let mut chi = self.x_ref_local[i];
            chi[SX] += self.origin[0];
            chi[SY] += self.origin[1];
            self.x_ref[i] = chi;
            self.solution.speed[i] = x[V];
            if i < n {
                // The hard input bounds hold exactly in the published plan (an active-set
                // solution sits on an active bound up to rounding, ~1e-16).
                let mut u = l.input(&self.last, i);
                let b = &self.ocp.bounds;
                u[A_MPC] = u[A_MPC].clamp(b.a_mpc[0], b.a_mpc[1]);
                u[OMEGA] = u[OMEGA].clamp(b.omega[0], b.omega[1]);
                self.solution.u[i] = u;
                self.solution.a_mpc[i] = u[A_MPC];
            }
            if i > 0 {
                let s = self.ocp.minimal_slack(&x);
                penalty += s;
                max_slack = max_slack.max(s);
            }
        }
        self.solution.u0 = self.solution.u[0];
        self.solution.cost = self
            .ocp
            .tracking_cost(&self.last, &self.x_ref_local, &self.u_ref)
            + self.ocp.slack_penalty * penalty;
        self.solution.max_slack = max_slack;
        self.solution.max_soft_multiplier = if status.is_fallback() {
            0.0
        } else {
            self.max_soft_multiplier()
        };
        self.solution.status = status;
        self.fresh = true;
        self.solution.solve_time_s = start.elapsed().as_secs_f64();
    }
}

/// The backend of `kind` (clarabel if the active-set backend is not configured).
fn backend_of<'a>(
    kind: QpBackendKind,
    active_set: &'a Option<ActiveSetBackend>,
    clarabel: &'a ClarabelBackend,
) -> &'a dyn QpBackend {
    match (kind, active_set) {
        (QpBackendKind::ActiveSet, Some(b)) => b,
        _ => clarabel,
    }
}

/// Writes A and b of the QP linearised at `(w_bar, lambda)` (x0 and λ inserted at feedback).
fn linearise(ocp: &Ocp, qp: &mut QpData, w_bar: &[f64], lambda: f64, constraint: &mut [f64]) {
    let l = ocp.layout;
    for i in 0..l.horizon() {
        let sens = ocp
            .rk4
            .step_with_sensitivity(&l.state(w_bar, i), &l.input(w_bar, i), lambda);
        qp.set_dynamics(i, &sens);
    }
    for k in 1..=l.horizon() {
        let (_, d_v, d_delta) = ocp
            .rk4
            .model()
            .lateral_accel_with_gradient(&l.state(w_bar, k));
        qp.set_lateral(k, d_v, d_delta);
    }
    ocp.constraints(w_bar, &[0.0; NX], lambda, constraint);
    qp.set_rhs(w_bar, constraint, lambda);
}

/// `guess ← last` advanced by one stage: x_i ← x_{i+1}, u_i ← u_{i+1}, the last input kept
/// and the last state extrapolated through the model. Slacks shift with their states.
fn shift(ocp: &Ocp, last: &[f64], lambda: f64, guess: &mut [f64]) {
    let l = ocp.layout;
    let n = l.horizon();
    for i in 0..n {
        let (src, dst) = (l.x(i + 1), l.x(i));
        guess[dst..dst + NX].copy_from_slice(&last[src..src + NX]);
        let src_u = l.u((i + 1).min(n - 1));
        guess[l.u(i)..l.u(i) + NU].copy_from_slice(&last[src_u..src_u + NU]);
    }
    let x_end = ocp
        .rk4
        .step(&l.state(last, n), &l.input(last, n - 1), lambda);
    guess[l.x(n)..l.x(n) + NX].copy_from_slice(&x_end);
    for k in 1..=n {
        let src = (k + 1).min(n);
        guess[l.slack(k)] = last[l.slack(src)];
    }
    guess[l.slack(n)] = ocp.minimal_slack(&x_end);
}
