//! Correctness of the MPC (issue 3): SQP KKT conditions, QP data against finite differences of
//! the NLP, dynamics consistency and bounds of the SQP solution, closed-loop tracking on the
//! exact model, RTI against SQP, cooperative compensation, fallbacks, allocations in the
//! feedback phase, and the `ac3 solve` command.

// Index loops mirror the matrix and stage notation of the formulas (docs/mpc.md).
#![allow(clippy::needless_range_loop)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::path::Path;
use std::process::Command;

use ac3mpc::mpc::{
    Formulation, Mpc, MpcSettings, OcpKind, QpBackendKind, QpFailure, References, Solution,
    SolveMode, SolveStatus,
};
use ac3mpc::vehicle::{A_MPC, DELTA, NX, OMEGA, State, V};

// ---------------------------------------------------------------------------------------------
// A counting allocator (per thread, so parallel tests do not disturb each other).

struct Counting;

thread_local! {
    static COUNT: Cell<bool> = const { Cell::new(false) };
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
    static BYTES: Cell<u64> = const { Cell::new(0) };
}

fn note(size: usize) {
    let _ = COUNT.try_with(|c| {
        if c.get() {
            ALLOCS.with(|a| a.set(a.get() + 1));
            BYTES.with(|b| b.set(b.get() + size as u64));
        }
    });
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(new_size);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Allocations (count, bytes) made by `f` on this thread.
fn allocations<R>(f: impl FnOnce() -> R) -> (R, u64, u64) {
    ALLOCS.with(|a| a.set(0));
    BYTES.with(|b| b.set(0));
    COUNT.with(|c| c.set(true));
    let r = f();
    COUNT.with(|c| c.set(false));
    (r, ALLOCS.with(|a| a.get()), BYTES.with(|b| b.get()))
}

// ---------------------------------------------------------------------------------------------
// Helpers.

const CONFIG: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/configs");

/// The shipped settings, with the wall-clock budget raised: the budget is a real-time
/// safeguard, and on a shared test machine it must not decide a correctness test.
fn settings() -> MpcSettings {
    let mut s = MpcSettings::load(Path::new(CONFIG).join("mpc.toml").as_path()).unwrap();
    s.solver.time_budget_s = 5.0;
    s
}

/// Settings for verification: tight QP tolerances, SQP to 1e-10, no wall-clock limit in play.
fn tight(mode: SolveMode) -> MpcSettings {
    let mut s = settings();
    s.solver.mode = mode;
    s.solver.qp_tolerance = 1e-10;
    s.solver.sqp_qp_tolerance = 1e-10;
    s.solver.qp_refinement_steps = 10;
    s.solver.sqp_step_tolerance = 1e-10;
    s.solver.max_sqp_iterations = 50;
    s.solver.max_qp_iterations = 200;
    s.solver.sqp_max_qp_iterations = 200;
    s.solver.time_budget_s = 5.0;
    s
}

fn gradient(f: impl Fn(&[f64]) -> f64, w: &[f64]) -> Vec<f64> {
    let h = 1e-6;
    let mut w = w.to_vec();
    (0..w.len())
        .map(|j| {
            let orig = w[j];
            w[j] = orig + h;
            let p = f(&w);
            w[j] = orig - h;
            let m = f(&w);
            w[j] = orig;
            (p - m) / (2.0 * h)
        })
        .collect()
}

/// Central-difference Jacobian (rows × cols) of the NLP constraints at `w`.
fn constraint_jacobian(mpc: &Mpc, w: &[f64], x0: &State, lambda: f64) -> Vec<Vec<f64>> {
    let rows = mpc.layout().n_rows();
    let h = 1e-6;
    let mut jac = vec![vec![0.0; w.len()]; rows];
    let (mut cp, mut cm) = (vec![0.0; rows], vec![0.0; rows]);
    let mut w = w.to_vec();
    for j in 0..w.len() {
        let orig = w[j];
        w[j] = orig + h;
        mpc.ocp().constraints(&w, x0, lambda, &mut cp);
        w[j] = orig - h;
        mpc.ocp().constraints(&w, x0, lambda, &mut cm);
        w[j] = orig;
        for i in 0..rows {
            jac[i][j] = (cp[i] - cm[i]) / (2.0 * h);
        }
    }
    jac
}

fn dense(a: &clarabel::algebra::CscMatrix<f64>) -> Vec<Vec<f64>> {
    let mut d = vec![vec![0.0; a.n]; a.m];
    for col in 0..a.n {
        for nz in a.colptr[col]..a.colptr[col + 1] {
            d[a.rowval[nz]][col] = a.nzval[nz];
        }
    }
    d
}

fn max_abs(v: impl IntoIterator<Item = f64>) -> f64 {
    v.into_iter().fold(0.0, |m, x| m.max(x.abs()))
}

/// `s` with the sparse formulation, whose QP rows the KKT and finite-difference tests read.
fn sparse(mut s: MpcSettings) -> MpcSettings {
    s.solver.formulation = Formulation::Sparse;
    s
}

/// A scenario with active constraints: lateral offset under a tight lateral-acceleration
/// bound, a speed reference far above the current speed (a_mpc saturates), a_rl and λ > 0.
fn active_scenario() -> (MpcSettings, State, f64, References) {
    let mut s = tight(SolveMode::Sqp);
    s.bounds.lat_accel = [-1.0, 1.0];
    let x0 = [0.0, 1.0, 0.0, 0.0, 6.0, 0.1];
    let refs = References::constant(s.horizon, 9.0);
    (s, x0, 0.05, refs)
}

// ---------------------------------------------------------------------------------------------
// SQP: KKT conditions, QP data against the NLP, dynamics consistency and bounds.

#[test]
fn sqp_converges_to_a_kkt_point_of_the_nlp() {
    let (s, x0, lambda, refs) = active_scenario();
    let s = sparse(s);
    let mut mpc = Mpc::new(&s, OcpKind::Cooperative).unwrap();
    mpc.reset_guess(&x0, lambda);
    let status = mpc.solve_sqp(&refs, &x0, lambda).status;
    assert_eq!(status, SolveStatus::Solved);
    assert!(mpc.solution().iterations >= 2);

    // The NLP as the solver sees it: positions relative to the solver frame.
    let x0 = mpc.to_solver_frame(&x0);
    let w = mpc.last_variables().to_vec();
    let z = mpc.qp_duals().to_vec();
    let (x_ref, u_ref) = (mpc.x_ref_solver_frame().to_vec(), mpc.u_ref().to_vec());
    let l = *mpc.layout();
    let rows = l.n_rows();

    // Stationarity of the Lagrangian, all derivatives by finite differences of the NLP.
    let grad = gradient(|w| mpc.ocp().objective(w, &x_ref, &u_ref), &w);
    let jac = constraint_jacobian(&mpc, &w, &x0, lambda);
    let stationarity: Vec<f64> = (0..w.len())
        .map(|j| grad[j] + (0..rows).map(|i| jac[i][j] * z[i]).sum::<f64>())
        .collect();
    let scale = 1.0 + max_abs(z.iter().copied()) + max_abs(grad.iter().copied());
    let res = max_abs(stationarity);
    assert!(
        res <= 1e-6 * scale,
        "stationarity residual {res} (scale {scale})"
    );

    // Primal feasibility, dual feasibility, complementarity.
    let mut c = vec![0.0; rows];
    mpc.ocp().constraints(&w, &x0, lambda, &mut c);
    let eq = max_abs(c[..l.n_eq()].iter().copied());
    assert!(eq <= 1e-8, "equality residual {eq}");
    for i in l.n_eq()..rows {
        assert!(c[i] <= 1e-8, "inequality row {i} violated by {}", c[i]);
        assert!(z[i] >= -1e-12, "negative multiplier z[{i}] = {}", z[i]);
        assert!(
            (z[i] * c[i]).abs() <= 1e-6,
            "complementarity row {i}: {}",
            z[i] * c[i]
        );
    }
    // The scenario really has active constraints: a_mpc at its upper bound and the lateral
    // acceleration bound somewhere along the horizon.
    let a_upper_active = (0..l.horizon()).any(|i| z[l.row_input(i, 0)] > 1e-3);
    let lat_active =
        (1..=l.horizon()).any(|k| z[l.row_state(k, 3)] > 1e-3 || z[l.row_state(k, 4)] > 1e-3);
    assert!(a_upper_active, "a_mpc upper bound never active");
    assert!(lat_active, "lateral acceleration bound never active");
}

#[test]
fn qp_data_equals_the_linearisation_of_the_nlp() {
    let s = sparse(settings());
    let mut mpc = Mpc::new(&s, OcpKind::Cooperative).unwrap();
    // A generic point: turning, off the path, a_rl ramping.
    let x0 = [1.0, 0.5, 0.2, 0.1, 4.0, 0.1];
    let lambda = 0.03;
    let mut refs = References::constant(s.horizon, 6.0);
    for (i, v) in refs.v_ref_mps.iter_mut().enumerate() {
        *v += 0.1 * i as f64;
    }
    mpc.reset_guess(&x0, lambda);
    mpc.prepare(&refs).unwrap();
    mpc.feedback(&x0, lambda);
    let x0_world = x0;
    let x0 = mpc.to_solver_frame(&x0_world);
    let w_bar = mpc.linearisation_point().to_vec();
    let qp = mpc.qp();
    let l = *mpc.layout();

    // A = ∂c/∂w at w̄, entry by entry (the pattern holds every nonzero of the FD Jacobian).
    let a = dense(qp.a());
    let jac = constraint_jacobian(&mpc, &w_bar, &x0, lambda);
    for i in 0..l.n_rows() {
        for j in 0..l.n_var() {
            assert!(
                (a[i][j] - jac[i][j]).abs() <= 1e-6 * (1.0 + jac[i][j].abs()),
                "A[{i}][{j}] = {} vs finite difference {}",
                a[i][j],
                jac[i][j]
            );
        }
    }
    // b = A w̄ − c(w̄): the QP's constraints are the first-order expansion of the NLP's.
    let mut c = vec![0.0; l.n_rows()];
    mpc.ocp().constraints(&w_bar, &x0, lambda, &mut c);
    for i in 0..l.n_rows() {
        let aw: f64 = (0..l.n_var()).map(|j| a[i][j] * w_bar[j]).sum();
        let expected = aw - c[i];
        assert!(
            (qp.b()[i] - expected).abs() <= 1e-9 * (1.0 + expected.abs()),
            "b[{i}] = {} vs {expected}",
            qp.b()[i]
        );
    }
    // P w̄ + q = ∇(J + ρΣσ) at w̄ (the cost is exactly quadratic, so also its Hessian is P).
    let (x_ref, u_ref) = (mpc.x_ref_solver_frame().to_vec(), mpc.u_ref().to_vec());
    let grad = gradient(|w| mpc.ocp().objective(w, &x_ref, &u_ref), &w_bar);
    let p = dense(qp.p());
    for j in 0..l.n_var() {
        let pw: f64 = (0..l.n_var()).map(|k| p[j][k] * w_bar[k]).sum();
        let g = pw + qp.q()[j];
        assert!(
            (g - grad[j]).abs() <= 1e-6 * (1.0 + grad[j].abs()),
            "gradient[{j}]: {g} vs {}",
            grad[j]
        );
    }

    // λ enters b to first order: with λ ≠ λ̄ the dynamics rows differ from the exact
    // expansion only at second order in λ − λ̄.
    mpc.reset_guess(&x0_world, lambda);
    mpc.prepare(&refs).unwrap();
    let lambda2 = lambda + 1e-3;
    mpc.feedback(&x0_world, lambda2);
    assert_eq!(mpc.to_solver_frame(&x0_world), x0);
    mpc.ocp().constraints(&w_bar, &x0, lambda2, &mut c);
    let b = mpc.qp().b();
    for i in 0..l.n_eq() {
        let aw: f64 = (0..l.n_var()).map(|j| a[i][j] * w_bar[j]).sum();
        assert!(
            (b[i] - (aw - c[i])).abs() <= 1e-7,
            "dynamics row {i} with λ − λ̄ = 1e-3"
        );
    }
}

#[test]
fn sqp_solution_matches_its_own_rk4_rollout_and_respects_the_bounds() {
    for formulation in [Formulation::Sparse, Formulation::Condensed] {
        let (mut s, x0, lambda, refs) = active_scenario();
        s.solver.formulation = formulation;
        sqp_rollout_and_bounds(&s, &x0, lambda, &refs);
    }
}

fn sqp_rollout_and_bounds(s: &MpcSettings, x0: &State, lambda: f64, refs: &References) {
    let (s, x0, refs) = (s.clone(), *x0, refs.clone());
    let mut mpc = Mpc::new(&s, OcpKind::Cooperative).unwrap();
    mpc.reset_guess(&x0, lambda);
    let sol = mpc.solve_sqp(&refs, &x0, lambda).clone();
    assert_eq!(sol.status, SolveStatus::Solved);
    let rk4 = mpc.ocp().rk4;
    let mut x = x0;
    let mut worst: f64 = 0.0;
    for i in 0..s.horizon {
        for j in 0..NX {
            worst = worst.max((sol.x()[i][j] - x[j]).abs());
        }
        x = rk4.step(&x, &sol.u()[i], lambda);
    }
    for j in 0..NX {
        worst = worst.max((sol.x()[s.horizon][j] - x[j]).abs());
    }
    assert!(
        worst <= 1e-8,
        "state differs from the RK4 rollout of the inputs by {worst}"
    );

    let b = &s.bounds;
    let eps = 1e-8;
    for u in sol.u() {
        assert!(
            u[A_MPC] >= b.a_mpc[0] - eps && u[A_MPC] <= b.a_mpc[1] + eps,
            "{u:?}"
        );
        assert!(
            u[OMEGA] >= b.omega[0] - eps && u[OMEGA] <= b.omega[1] + eps,
            "{u:?}"
        );
    }
    let model = rk4.model();
    for x in &sol.x()[1..] {
        assert!(x[V] >= b.v_min - eps);
        assert!(x[DELTA] >= b.delta[0] - eps && x[DELTA] <= b.delta[1] + eps);
        let al = model.lateral_accel(x);
        assert!(
            al >= b.lat_accel[0] - eps && al <= b.lat_accel[1] + eps,
            "a_l = {al}"
        );
    }
    assert!(sol.max_slack <= eps);
    // With every slack zero the reported cost is J.
    let j = mpc
        .ocp()
        .tracking_cost(mpc.last_variables(), mpc.x_ref_solver_frame(), mpc.u_ref());
    assert!(
        (sol.cost - j).abs() <= 1e-9 * j,
        "cost {} vs J {j}",
        sol.cost
    );
}

#[test]
fn the_solution_does_not_depend_on_where_the_vehicle_is() {
    // The OCP is translation invariant; the solver frame keeps the numbers small, so a vehicle
    // 10 km from the world origin gets the same plan (to round-off) as one at the origin.
    let s = settings();
    let refs_at = |origin: [f64; 2]| {
        let mut r = References::constant(s.horizon, 6.0);
        r.path.origin_m = origin;
        r
    };
    let near: State = [0.0, 0.4, 0.05, 0.0, 4.0, 0.1];
    let mut far = near;
    far[0] += 10_000.0;
    far[1] -= 7_000.0;
    let mut plans = Vec::new();
    for (x0, origin) in [(near, [0.0, 0.0]), (far, [10_000.0, -7_000.0])] {
        let mut mpc = Mpc::new(&s, OcpKind::Cooperative).unwrap();
        mpc.reset_guess(&x0, 0.02);
        let mut x = x0;
        for _ in 0..5 {
            let u = mpc.step(&refs_at(origin), &x, 0.02).u0;
            x = mpc.ocp().rk4.step(&x, &u, 0.02);
        }
        let sol = mpc.solution().clone();
        assert_eq!(sol.status, SolveStatus::Solved);
        plans.push((sol, origin));
    }
    let ((a, _), (b, ob)) = (&plans[0], &plans[1]);
    for i in 0..s.horizon {
        for j in 0..2 {
            assert!((a.u()[i][j] - b.u()[i][j]).abs() < 1e-6, "u[{i}][{j}]");
        }
    }
    for i in 0..=s.horizon {
        assert!((a.x()[i][0] + ob[0] - b.x()[i][0]).abs() < 1e-6);
        assert!((a.x()[i][1] + ob[1] - b.x()[i][1]).abs() < 1e-6);
    }
}

#[test]
fn soft_constraints_keep_an_infeasible_start_solvable() {
    // x0 violates the steering bound and the lateral-acceleration bound: hard constraints
    // would make the QP infeasible; the slacks absorb it and the cost carries the penalty.
    let mut s = tight(SolveMode::Sqp);
    s.bounds.lat_accel = [-1.0, 1.0];
    let x0 = [0.0, 0.0, 0.0, 0.59, 8.0, 0.0];
    let mut mpc = Mpc::new(&s, OcpKind::Vanilla).unwrap();
    mpc.reset_guess(&x0, 0.0);
    let sol = mpc
        .solve_sqp(&References::constant(s.horizon, 8.0), &x0, 0.0)
        .clone();
    assert!(!sol.status.is_fallback(), "{:?}", sol.status);
    assert!(
        sol.max_slack > 0.1,
        "the start is infeasible, slack {}",
        sol.max_slack
    );
    let j = mpc
        .ocp()
        .tracking_cost(mpc.last_variables(), mpc.x_ref_solver_frame(), mpc.u_ref());
    assert!(sol.cost > j);
    assert!(sol.x().iter().flatten().all(|v| v.is_finite()));
}

/// The SQP solution of the active-bound scenario with penalty `rho`.
fn solve_with_penalty(rho: f64) -> (Solution, Vec<f64>) {
    let (mut s, x0, lambda, refs) = active_scenario();
    s.slack_penalty = rho;
    let mut mpc = Mpc::new(&s, OcpKind::Cooperative).unwrap();
    mpc.reset_guess(&x0, lambda);
    let sol = mpc.solve_sqp(&refs, &x0, lambda).clone();
    assert!(!sol.status.is_fallback(), "rho {rho}: {:?}", sol.status);
    (sol, mpc.last_variables().to_vec())
}

#[test]
fn the_slack_penalty_is_exact_above_the_soft_multipliers() {
    // The exact ℓ1 penalty gives the hard-constrained solution when the penalty exceeds the
    // multipliers of the softened constraints (here the active lateral-acceleration bound).
    let (reference, w_ref) = solve_with_penalty(1e4);
    let multiplier = reference.max_soft_multiplier;
    assert!(reference.max_slack <= 1e-9, "slack {}", reference.max_slack);
    assert!(
        multiplier > 1e-2,
        "the lateral bound is active, multiplier {multiplier}"
    );
    // The shipped penalty is at least 10 times the multiplier, and gives the same solution
    // with zero slack.
    let shipped = MpcSettings::default().slack_penalty;
    assert!(
        shipped >= 10.0 * multiplier,
        "penalty {shipped} vs multiplier {multiplier}"
    );
    let (sol, w) = solve_with_penalty(shipped);
    assert!(sol.max_slack <= 1e-9, "slack {}", sol.max_slack);
    assert!(
        (sol.max_soft_multiplier - multiplier).abs() <= 1e-4 * multiplier,
        "{} vs {multiplier}",
        sol.max_soft_multiplier
    );
    let diff = max_abs(w.iter().zip(&w_ref).map(|(a, b)| a - b));
    // Equal to the accuracy of the interior point (the QP tolerance bounds the cost, so a
    // weakly weighted direction such as ω moves by up to ~1e-4 between two exact solves).
    assert!(diff <= 1e-4, "solutions differ by {diff}");
    assert!((sol.cost - reference.cost).abs() <= 1e-6 * reference.cost.abs().max(1.0));
    // Below the multiplier the penalty is no longer exact: the slack opens and the plan
    // changes (so the two checks above can fail).
    let (below, w_below) = solve_with_penalty(0.25 * multiplier);
    assert!(below.max_slack > 1e-4, "slack {}", below.max_slack);
    let diff = max_abs(w_below.iter().zip(&w_ref).map(|(a, b)| a - b));
    assert!(diff > 1e-1, "solutions differ by only {diff}");
    assert!(
        below.cost < reference.cost,
        "{} vs {}",
        below.cost,
        reference.cost
    );
}

#[test]
fn condensed_and_sparse_formulations_give_the_same_solution() {
    // The condensed QP eliminates variables exactly, so both formulations solve the same QP:
    // one RTI step from the same linearisation point, and SQP to convergence, agree to the
    // solver's accuracy, in the active scenario and in a turning one on a slanted path.
    let (s, x0, lambda, refs) = active_scenario();
    let turning: State = [0.5, -0.8, 0.3, 0.15, 4.0, -0.1];
    let mut curve = References::constant(s.horizon, 5.0);
    curve.path.heading_rad = 0.2;
    for (x0, lambda, refs) in [(x0, lambda, refs), (turning, -0.05, curve)] {
        for mode in [SolveMode::Rti, SolveMode::Sqp] {
            let mut plans = Vec::new();
            for formulation in [Formulation::Sparse, Formulation::Condensed] {
                let mut s = s.clone();
                s.solver.mode = mode;
                s.solver.formulation = formulation;
                // The interior point's primal accuracy follows its tolerance (one QP: at
                // 1e-8 the two formulations' a_mpc differ by 6e-4, at 1e-12 by 1e-8), and SQP
                // cannot resolve steps below that noise.
                s.solver.qp_tolerance = 1e-12;
                s.solver.sqp_qp_tolerance = 1e-12;
                s.solver.sqp_step_tolerance = 1e-8;
                let mut mpc = Mpc::new(&s, OcpKind::Cooperative).unwrap();
                mpc.reset_guess(&x0, lambda);
                let sol = mpc.step(&refs, &x0, lambda).clone();
                assert!(
                    !sol.status.is_fallback(),
                    "{formulation:?} {mode:?}: {:?}",
                    sol.status
                );
                plans.push(sol);
            }
            let (a, b) = (&plans[0], &plans[1]);
            let du = max_abs(
                a.u()
                    .iter()
                    .flatten()
                    .zip(b.u().iter().flatten())
                    .map(|(p, q)| p - q),
            );
            let dx = max_abs(
                a.x()
                    .iter()
                    .flatten()
                    .zip(b.x().iter().flatten())
                    .map(|(p, q)| p - q),
            );
            assert!(du <= 2e-6, "{mode:?}: inputs differ by {du}");
            assert!(dx <= 2e-6, "{mode:?}: states differ by {dx}");
            assert!(
                (a.cost - b.cost).abs() <= 1e-6 * a.cost.abs().max(1.0),
                "{mode:?}: cost {} vs {}",
                a.cost,
                b.cost
            );
            if mode == SolveMode::Sqp {
                assert!(a.iterations >= 2 && b.iterations >= 2);
            }
        }
    }
}

#[test]
fn a_weighted_s_x_is_kept_and_still_gives_the_sparse_solution() {
    // With q[s_x] > 0 the condensed QP keeps s_x as a variable (it is eliminated only when
    // unweighted); the solution still equals the sparse one.
    let mut s = tight(SolveMode::Sqp);
    s.q[0] = 0.5;
    s.p[0] = 0.5;
    let x0: State = [0.3, 0.5, 0.1, 0.05, 4.0, 0.1];
    let refs = References::constant(s.horizon, 6.0);
    let mut plans = Vec::new();
    for formulation in [Formulation::Sparse, Formulation::Condensed] {
        s.solver.formulation = formulation;
        let mut mpc = Mpc::new(&s, OcpKind::Cooperative).unwrap();
        if formulation == Formulation::Condensed {
            let l = mpc.qp().condensed().unwrap().layout();
            assert!(l.keeps(0), "weighted s_x must stay a variable");
        }
        mpc.reset_guess(&x0, 0.02);
        let sol = mpc.solve_sqp(&refs, &x0, 0.02).clone();
        assert_eq!(sol.status, SolveStatus::Solved);
        plans.push(sol);
    }
    let du = max_abs(
        plans[0]
            .u()
            .iter()
            .flatten()
            .zip(plans[1].u().iter().flatten())
            .map(|(p, q)| p - q),
    );
    assert!(du <= 1e-6, "inputs differ by {du}");
}

// ---------------------------------------------------------------------------------------------
// Closed loop on the exact kinematic model.

struct ClosedLoop {
    speeds: Vec<f64>,
    refs: Vec<f64>,
    cost: f64,
    a_mpc: Vec<f64>,
}

/// Runs `steps` control steps on the exact nominal model (no mismatch). The plant's a_rl is
/// `a_rl0 + λ t` (the agent's compensation); the MPC is told a_rl and λ.
fn closed_loop(
    s: &MpcSettings,
    kind: OcpKind,
    v0: f64,
    a_rl0: f64,
    lambda: f64,
    steps: usize,
    v_ref: impl Fn(f64) -> f64,
) -> ClosedLoop {
    let mut mpc = Mpc::new(s, kind).unwrap();
    let rk4 = mpc.ocp().rk4;
    let mut x: State = [0.0, 0.0, 0.0, 0.0, v0, a_rl0];
    let mut refs = References::constant(s.horizon, 0.0);
    let mut out = ClosedLoop {
        speeds: Vec::new(),
        refs: Vec::new(),
        cost: 0.0,
        a_mpc: Vec::new(),
    };
    mpc.reset_guess(&x, lambda);
    for k in 0..steps {
        let t = k as f64 * s.ts_s;
        for (i, v) in refs.v_ref_mps.iter_mut().enumerate() {
            *v = v_ref(t + i as f64 * s.ts_s);
        }
        let sol = mpc.step(&refs, &x, lambda);
        assert!(!sol.status.is_fallback(), "step {k}: {:?}", sol.status);
        let u = sol.u0;
        let (xr, ur) = (mpc.x_ref()[0], mpc.u_ref()[0]);
        let o = mpc.ocp();
        out.cost += (0..NX)
            .map(|j| o.q[j] * (x[j] - xr[j]).powi(2))
            .sum::<f64>()
            + (0..2).map(|j| o.r[j] * (u[j] - ur[j]).powi(2)).sum::<f64>();
        out.speeds.push(x[V]);
        out.refs.push(refs.v_ref_mps[0]);
        out.a_mpc.push(u[A_MPC]);
        let plant_lambda = lambda;
        x = rk4.step(&x, &u, plant_lambda);
    }
    out
}

#[test]
fn closed_loop_tracks_a_constant_speed_without_steady_state_error() {
    let s = settings();
    let run = closed_loop(&s, OcpKind::Vanilla, 0.0, 0.0, 0.0, 120, |_| 5.0);
    for (k, v) in run.speeds.iter().enumerate().skip(90) {
        assert!((v - 5.0).abs() < 1e-4, "step {k}: v = {v}");
    }
    assert!(run.a_mpc.iter().all(|a| (-1.0..=1.0).contains(a)));
}

fn plateaus(t: f64) -> f64 {
    match t {
        t if t < 10.0 => 3.0,
        t if t < 20.0 => 7.0,
        _ => 4.0,
    }
}

#[test]
fn closed_loop_tracks_a_varying_speed_profile() {
    let s = settings();
    let run = closed_loop(&s, OcpKind::Vanilla, 0.0, 0.0, 0.0, 300, plateaus);
    // No steady-state error at the end of every plateau (before the horizon of 2 s sees the
    // next step and the MPC starts anticipating it).
    for end in [75, 175, 299] {
        let e = run.speeds[end] - run.refs[end];
        assert!(e.abs() < 1e-3, "end of plateau at step {end}: error {e}");
    }
    // A smooth profile is followed closely once the start-up transient is over.
    let sine = |t: f64| 6.0 + 2.0 * (0.3 * t).sin();
    let run = closed_loop(&s, OcpKind::Vanilla, 6.0, 0.0, 0.0, 250, sine);
    let err = max_abs((50..250).map(|k| run.speeds[k] - run.refs[k]));
    assert!(
        err < 0.05,
        "max tracking error on the sine profile {err} m/s"
    );
}

#[test]
fn rti_closed_loop_cost_is_within_one_percent_of_sqp() {
    let rti = settings();
    let mut sqp = settings();
    sqp.solver.mode = SolveMode::Sqp;
    let a = closed_loop(&rti, OcpKind::Cooperative, 1.0, 0.1, 0.0, 300, plateaus);
    let b = closed_loop(&sqp, OcpKind::Cooperative, 1.0, 0.1, 0.0, 300, plateaus);
    let rel = (a.cost - b.cost).abs() / b.cost;
    assert!(
        rel <= 0.01,
        "RTI {} vs SQP {}: {:.3} %",
        a.cost,
        b.cost,
        100.0 * rel
    );
}

#[test]
fn closed_loop_steers_back_onto_the_path_within_the_bounds() {
    let s = settings();
    let mut mpc = Mpc::new(&s, OcpKind::Vanilla).unwrap();
    let rk4 = mpc.ocp().rk4;
    let refs = References::constant(s.horizon, 5.0);
    let mut x: State = [0.0, 1.5, 0.0, 0.0, 5.0, 0.0];
    mpc.reset_guess(&x, 0.0);
    for k in 0..150 {
        let sol = mpc.step(&refs, &x, 0.0);
        assert!(!sol.status.is_fallback(), "step {k}: {:?}", sol.status);
        let u = sol.u0;
        assert!(u[OMEGA].abs() <= s.bounds.omega[1] + 1e-6);
        x = rk4.step(&x, &u, 0.0);
        assert!(
            x[DELTA].abs() <= s.bounds.delta[1] + 1e-3,
            "step {k}: δ = {}",
            x[DELTA]
        );
        let al = rk4.model().lateral_accel(&x);
        assert!(
            al.abs() <= s.bounds.lat_accel[1] + 1e-2,
            "step {k}: a_l = {al}"
        );
    }
    assert!(x[1].abs() < 0.02, "lateral offset {} m after 15 s", x[1]);
    assert!(x[2].abs() < 0.01, "heading {} rad after 15 s", x[2]);
    assert!((x[V] - 5.0).abs() < 1e-3);
}

// ---------------------------------------------------------------------------------------------
// Cooperative compensation.

#[test]
fn cooperative_mpc_raises_a_mpc_to_cancel_a_known_a_rl() {
    let s = tight(SolveMode::Sqp);
    let refs = References::constant(s.horizon, 5.0);
    let x0 = [0.0, 0.0, 0.0, 0.0, 5.0, 0.2];
    let mut coop = Mpc::new(&s, OcpKind::Cooperative).unwrap();
    coop.reset_guess(&x0, 0.0);
    let c = coop.solve_sqp(&refs, &x0, 0.0).clone();
    let mut vanilla = Mpc::new(&s, OcpKind::Vanilla).unwrap();
    vanilla.reset_guess(&x0, 0.0);
    let v = vanilla.solve_sqp(&refs, &x0, 0.0).clone();
    assert_eq!(c.status, SolveStatus::Solved);
    assert!(
        (c.u0[A_MPC] - 0.2).abs() < 1e-6,
        "cooperative a_mpc {}",
        c.u0[A_MPC]
    );
    assert!(v.u0[A_MPC].abs() < 1e-6, "vanilla a_mpc {}", v.u0[A_MPC]);
    assert!(max_abs(c.predicted_speed_mps().iter().map(|v| v - 5.0)) < 1e-6);

    // With λ > 0 the compensation grows over the horizon: the planned a_mpc grows with it
    // and the predicted speed still tracks.
    let lambda = 0.1;
    coop.reset_guess(&x0, lambda);
    let c = coop.solve_sqp(&refs, &x0, lambda).clone();
    let plan = c.predicted_a_mpc();
    assert!(plan.windows(2).all(|w| w[1] >= w[0] - 1e-9), "{plan:?}");
    assert!(plan[plan.len() - 1] > plan[0] + 0.1);
    assert!(max_abs(c.predicted_speed_mps().iter().map(|v| v - 5.0)) < 1e-3);

    // In closed loop, the plant carries the same a_rl: the cooperative MPC has no steady-state
    // error and settles at a_mpc = a_rl.
    let run = closed_loop(
        &settings(),
        OcpKind::Cooperative,
        3.0,
        0.2,
        0.0,
        100,
        |_| 5.0,
    );
    assert!(
        (run.speeds[99] - 5.0).abs() < 1e-4,
        "v = {}",
        run.speeds[99]
    );
    assert!(
        (run.a_mpc[99] - 0.2).abs() < 1e-3,
        "a_mpc = {}",
        run.a_mpc[99]
    );
}

// ---------------------------------------------------------------------------------------------
// Failures, fallbacks, allocations.

#[test]
fn failures_return_a_status_and_the_shifted_previous_plan() {
    let mut s = settings();
    // clarabel's interior-point iteration cap, tolerances and budget are under test.
    s.solver.backend = QpBackendKind::Clarabel;
    let mut mpc = Mpc::new(&s, OcpKind::Cooperative).unwrap();
    let refs = References::constant(s.horizon, 5.0);
    let x0 = [0.0, 0.0, 0.0, 0.0, 2.0, 0.0];
    mpc.reset_guess(&x0, 0.0);
    mpc.prepare(&refs).unwrap();
    let prev = mpc.feedback(&x0, 0.0).clone();
    assert_eq!(prev.status, SolveStatus::Solved);
    mpc.prepare(&refs).unwrap();
    let bad = mpc
        .feedback(&[f64::NAN, 0.0, 0.0, 0.0, 2.0, 0.0], 0.0)
        .clone();
    assert_eq!(bad.status, SolveStatus::InvalidInput);
    // Equal up to the round-off of moving the solver frame (positions are re-centred).
    for i in 0..s.horizon {
        for j in 0..NX {
            assert!(
                (bad.x()[i][j] - prev.x()[i + 1][j]).abs() <= 1e-12,
                "x[{i}][{j}]"
            );
        }
        assert_eq!(bad.u()[i], prev.u()[(i + 1).min(s.horizon - 1)]);
    }
    assert_eq!(bad.u0, prev.u()[1]);

    // A non-finite state cannot poison the linearisation point through reset_guess either.
    let before = mpc.linearisation_point().to_vec();
    mpc.reset_guess(&[0.0, f64::INFINITY, 0.0, 0.0, 2.0, 0.0], 0.0);
    assert_eq!(mpc.linearisation_point(), &before[..]);
    mpc.reset_guess(&x0, f64::NAN);
    assert_eq!(mpc.linearisation_point(), &before[..]);

    // A QP that cannot finish within its iteration cap falls back to the initial guess.
    let mut capped = s.clone();
    capped.solver.max_qp_iterations = 1;
    let mut mpc = Mpc::new(&capped, OcpKind::Cooperative).unwrap();
    mpc.reset_guess(&x0, 0.0);
    let guess = mpc.linearisation_point().to_vec();
    mpc.prepare(&refs).unwrap();
    let sol = mpc.feedback(&x0, 0.0).clone();
    assert_eq!(sol.status, SolveStatus::QpFailed(QpFailure::MaxIterations));
    assert!(sol.status.is_fallback());
    assert_eq!(sol.x()[3], mpc.layout().state(&guess, 3));
    assert!(
        sol.x()
            .iter()
            .flatten()
            .chain(sol.u().iter().flatten())
            .all(|v| v.is_finite())
    );
    assert!(sol.cost.is_finite());
}

#[test]
fn a_qp_stopped_at_the_iteration_cap_is_used_if_it_meets_the_reduced_tolerance() {
    let mut s = settings();
    // clarabel's interior-point iteration cap, tolerances and budget are under test.
    s.solver.backend = QpBackendKind::Clarabel;
    let refs = References::constant(s.horizon, 5.0);
    let x0 = [0.0, 0.3, 0.0, 0.0, 3.0, 0.1];
    let solve = |s: &MpcSettings| {
        let mut mpc = Mpc::new(s, OcpKind::Cooperative).unwrap();
        mpc.reset_guess(&x0, 0.02);
        mpc.prepare(&refs).unwrap();
        mpc.feedback(&x0, 0.02).clone()
    };
    let full = solve(&s);
    assert_eq!(full.status, SolveStatus::Solved);
    let needed = full.qp_iterations;
    assert!(needed >= 5, "{needed} iterations");

    // Two iterations short of convergence: the iterate meets 1e-3 and is the plan.
    let mut capped = s.clone();
    capped.solver.max_qp_iterations = needed - 2;
    let sol = solve(&capped);
    assert_eq!(sol.status, SolveStatus::SolvedInaccurate);
    assert!(!sol.status.is_fallback());
    assert_eq!(sol.qp_iterations, needed - 2);
    assert!(
        (sol.u0[A_MPC] - full.u0[A_MPC]).abs() <= 1e-2,
        "{:?} vs {:?}",
        sol.u0,
        full.u0
    );
    assert!(sol.x().iter().flatten().all(|v| v.is_finite()));

    // The same iterate with the reduced tolerance equal to the full one: not usable.
    capped.solver.reduced_qp_tolerance = capped.solver.qp_tolerance;
    let sol = solve(&capped);
    assert_eq!(sol.status, SolveStatus::QpFailed(QpFailure::MaxIterations));

    // A cap at or above what the QP needs changes nothing; the SQP cap is separate.
    let mut loose = s.clone();
    loose.solver.max_qp_iterations = needed;
    let sol = solve(&loose);
    assert_eq!(sol.status, SolveStatus::Solved);
    assert_eq!(sol.u0, full.u0);
    let mut sqp = s.clone();
    sqp.solver.mode = SolveMode::Sqp;
    sqp.solver.max_qp_iterations = 1;
    let mut mpc = Mpc::new(&sqp, OcpKind::Cooperative).unwrap();
    mpc.reset_guess(&x0, 0.02);
    let sol = mpc.solve_sqp(&refs, &x0, 0.02);
    assert_eq!(
        sol.status,
        SolveStatus::Solved,
        "SQP uses sqp_max_qp_iterations"
    );
}

/// RTI and SQP have their own QP tolerances on the one clarabel solver: clarabel is built with
/// the tighter (SQP's) and an RTI QP is stopped by the termination callback as soon as its
/// iterate passes `qp_tolerance`, which must be the very iterate clarabel itself stops at when
/// built with that tolerance.
#[test]
fn rti_and_sqp_qps_stop_at_their_own_tolerances() {
    let mut s = settings();
    // clarabel's interior-point iteration cap, tolerances and budget are under test.
    s.solver.backend = QpBackendKind::Clarabel;
    assert!(s.solver.sqp_qp_tolerance < s.solver.qp_tolerance);
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();

    // RTI: shipped (clarabel at the SQP tolerance, the RTI QP stopped by the callback) against
    // clarabel built at the RTI tolerance itself: the same closed loop, bit for bit.
    let mut own = s.clone();
    own.solver.sqp_qp_tolerance = s.solver.qp_tolerance;
    let shipped = closed_loop(&s, OcpKind::Cooperative, 1.0, 0.1, 0.0, 120, plateaus);
    let reference = closed_loop(&own, OcpKind::Cooperative, 1.0, 0.1, 0.0, 120, plateaus);
    assert_eq!(bits(&shipped.a_mpc), bits(&reference.a_mpc));
    assert_eq!(shipped.cost.to_bits(), reference.cost.to_bits());
    // ... and the RTI tolerance is in effect (a looser one changes the plans).
    let mut loose = s.clone();
    loose.solver.qp_tolerance = 1e-4;
    let loose = closed_loop(&loose, OcpKind::Cooperative, 1.0, 0.1, 0.0, 120, plateaus);
    assert_ne!(bits(&shipped.a_mpc), bits(&loose.a_mpc));

    // SQP solves every QP to `sqp_qp_tolerance`: against the NLP optimum (a verification solve
    // with refinement and 1e-10 everywhere), the shipped one is an order of magnitude closer
    // than the RTI tolerance would be.
    let (tight_s, x0, lambda, refs) = active_scenario();
    let sqp_u = |s: &MpcSettings| {
        let mut mpc = Mpc::new(s, OcpKind::Cooperative).unwrap();
        mpc.reset_guess(&x0, lambda);
        let sol = mpc.solve_sqp(&refs, &x0, lambda);
        assert_eq!(sol.status, SolveStatus::Solved);
        sol.u().iter().flatten().copied().collect::<Vec<f64>>()
    };
    let optimum = sqp_u(&tight_s);
    let mut shipped_sqp = settings();
    shipped_sqp.solver.mode = SolveMode::Sqp;
    shipped_sqp.bounds = tight_s.bounds;
    let mut rti_tol_sqp = shipped_sqp.clone();
    rti_tol_sqp.solver.sqp_qp_tolerance = rti_tol_sqp.solver.qp_tolerance;
    let dist = |u: &[f64]| max_abs(u.iter().zip(&optimum).map(|(a, b)| a - b));
    let (d_shipped, d_rti_tol) = (dist(&sqp_u(&shipped_sqp)), dist(&sqp_u(&rti_tol_sqp)));
    // Measured: 3.7e-5 (shipped) and 1.9e-3 (the RTI tolerance) on this scenario, whose active
    // lateral-acceleration bounds make the QPs' primal accuracy much coarser than their gap.
    assert!(
        d_shipped <= 1e-4,
        "shipped SQP {d_shipped:e} from the optimum"
    );
    assert!(
        d_rti_tol > 10.0 * d_shipped,
        "SQP with the RTI tolerance {d_rti_tol:e} vs shipped {d_shipped:e}"
    );
}

#[test]
fn neither_preparation_nor_feedback_allocates() {
    for (formulation, backend) in [
        (Formulation::Sparse, QpBackendKind::Clarabel),
        (Formulation::Condensed, QpBackendKind::Clarabel),
        (Formulation::Sparse, QpBackendKind::ActiveSet),
        (Formulation::Condensed, QpBackendKind::ActiveSet),
    ] {
        let mut s = settings();
        s.solver.formulation = formulation;
        s.solver.backend = backend;
        let mut mpc = Mpc::new(&s, OcpKind::Cooperative).unwrap();
        let rk4 = mpc.ocp().rk4;
        let mut x: State = [0.0, 0.0, 0.0, 0.0, 1.0, 0.1];
        let mut refs = References::constant(s.horizon, 5.0);
        mpc.reset_guess(&x, 0.02);
        let (mut prep_allocs, mut fb_allocs) = (0, 0);
        let steps = 40;
        for k in 0..steps + 5 {
            for (i, v) in refs.v_ref_mps.iter_mut().enumerate() {
                *v = 5.0 + 0.05 * (k + i) as f64;
            }
            let (r, a, _) = allocations(|| mpc.prepare(&refs));
            r.unwrap();
            let (u, fa, _) = allocations(|| mpc.feedback(&x, 0.02).u0);
            // clarabel builds its nested timer maps during the first solves (see
            // `Mpc::new`); from then on nothing in either phase allocates.
            if k >= 5 {
                prep_allocs += a;
                fb_allocs += fa;
            }
            x = rk4.step(&x, &u, 0.02);
        }
        assert_eq!(
            prep_allocs, 0,
            "{formulation:?} {backend:?}: prepare allocated"
        );
        assert_eq!(
            fb_allocs, 0,
            "{formulation:?} {backend:?}: feedback allocated"
        );
    }
}

#[test]
fn the_time_budget_holds_per_qp_however_many_qps_were_solved() {
    // Regression: clarabel's own time limit counts its accumulated timers, so a kept solver
    // with a 2 ms limit failed every QP after roughly two thousand solves. The budget is now
    // per QP: after 3000 solves the QPs still solve (a few may be preempted past 2 ms on a
    // loaded machine; before the fix, all of the last 1000 failed).
    let mut s = settings();
    // clarabel's interior-point iteration cap, tolerances and budget are under test.
    s.solver.backend = QpBackendKind::Clarabel;
    s.solver.time_budget_s = 2e-3;
    let mut mpc = Mpc::new(&s, OcpKind::Cooperative).unwrap();
    let x0: State = [0.0, 0.3, 0.0, 0.0, 3.0, 0.1];
    let refs = References::constant(s.horizon, 5.0);
    let mut late_failures = 0;
    for k in 0..3000 {
        mpc.reset_guess(&x0, 0.02);
        mpc.prepare(&refs).unwrap();
        let status = mpc.feedback(&x0, 0.02).status;
        if k >= 2000 && status != SolveStatus::Solved {
            assert_eq!(status, SolveStatus::QpFailed(QpFailure::MaxTime));
            late_failures += 1;
        }
    }
    assert!(
        late_failures < 200,
        "{late_failures} of the last 1000 QPs failed"
    );
    // And the budget is enforced: a budget far below one interior-point iteration stops the QP.
    s.solver.time_budget_s = 1e-5;
    let mut mpc = Mpc::new(&s, OcpKind::Cooperative).unwrap();
    mpc.reset_guess(&x0, 0.02);
    mpc.prepare(&refs).unwrap();
    let sol = mpc.feedback(&x0, 0.02);
    assert_eq!(sol.status, SolveStatus::QpFailed(QpFailure::MaxTime));
    assert!(sol.u0.iter().all(|v| v.is_finite()));
}

// ---------------------------------------------------------------------------------------------
// `ac3 solve`.

fn ac3_solve(args: &[&str], stdin: Option<&str>) -> (i32, String, String) {
    use std::io::Write;
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_ac3"));
    cmd.arg("--config").arg(CONFIG).arg("solve").args(args);
    cmd.stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped());
    let mut child = cmd.spawn().unwrap();
    let mut input = child.stdin.take().unwrap();
    input.write_all(stdin.unwrap_or("").as_bytes()).unwrap();
    drop(input);
    let out = child.wait_with_output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8(out.stdout).unwrap(),
        String::from_utf8(out.stderr).unwrap(),
    )
}

#[test]
fn ac3_solve_json_round_trips_through_its_problem_echo() {
    let example = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/problems/example.json");
    for mode in ["rti", "sqp"] {
        let mut problem: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(example).unwrap()).unwrap();
        problem["mode"] = mode.into();
        // The wall-clock budget is a real-time safeguard: on a loaded machine it could stop
        // one of the two solves and not the other, which is not what this test is about.
        problem["config"]["solver"] = serde_json::json!({ "time_budget_s": 5.0 });
        let text = problem.to_string();
        let (code, out, err) = ac3_solve(&["--problem", "-", "--json"], Some(&text));
        assert_eq!(code, 0, "{err}");
        let first: serde_json::Value = serde_json::from_str(&out).unwrap();
        let p = &first["problem"];
        let n = p["horizon"].as_u64().unwrap() as usize;
        assert_eq!(p["x_ref"].as_array().unwrap().len(), n + 1);
        assert_eq!(p["u_ref"].as_array().unwrap().len(), n);
        assert_eq!(first["solution"]["x"].as_array().unwrap().len(), n + 1);
        assert_eq!(first["solution"]["u"].as_array().unwrap().len(), n);
        assert_eq!(first["solution"]["status"], "solved");

        // Rebuild the problem from the echo alone and solve it again: identical solution.
        let v_ref: Vec<f64> = p["x_ref"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r[V].as_f64().unwrap())
            .collect();
        let mut config = serde_json::Map::new();
        for key in [
            "horizon",
            "ts_s",
            "substeps",
            "wheelbase_m",
            "rear_axle_to_cg_m",
            "accel_gain",
            "q",
            "r",
            "p",
            "slack_penalty",
            "bounds",
            "solver",
        ] {
            config.insert(key.into(), p[key].clone());
        }
        let rebuilt = serde_json::json!({
            "x0": p["x0"], "lambda": p["lambda"], "v_ref": v_ref, "mode": p["mode"],
            "ocp": p["ocp"], "config": config,
        });
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("rebuilt.json");
        std::fs::write(&file, rebuilt.to_string()).unwrap();
        let (code, out, err) = ac3_solve(&["--problem", file.to_str().unwrap(), "--json"], None);
        assert_eq!(code, 0, "{err}");
        let second: serde_json::Value = serde_json::from_str(&out).unwrap();
        for key in ["x", "u", "cost", "status", "iterations"] {
            assert_eq!(
                first["solution"][key], second["solution"][key],
                "{mode}: {key}"
            );
        }
        assert_eq!(first["problem"]["x_ref"], second["problem"]["x_ref"]);

        // The same problem through the library gives the same numbers.
        let mut s = settings();
        s.bounds.lat_accel = [-3.0, 3.0];
        s.solver.mode = if mode == "rti" {
            SolveMode::Rti
        } else {
            SolveMode::Sqp
        };
        let mut mpc = Mpc::new(&s, OcpKind::Cooperative).unwrap();
        let x0 = [0.0, 0.3, 0.0, 0.0, 3.0, 0.1];
        mpc.reset_guess(&x0, 0.02);
        let sol = mpc.step(&References::constant(s.horizon, 5.0), &x0, 0.02);
        assert_eq!(first["solution"]["u"][0][0].as_f64().unwrap(), sol.u0[0]);
        assert_eq!(first["solution"]["cost"].as_f64().unwrap(), sol.cost);
    }
}

#[test]
fn ac3_solve_repeat_reports_percentiles() {
    let example = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/problems/example.json");
    let (code, out, err) = ac3_solve(&["--problem", example, "--json", "--repeat", "20"], None);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let t = &v["stages"]["solve"];
    assert_eq!(t["count"], 20, "{t}");
    let (p50, p99, p999, max) = (
        t["p50_us"].as_f64().unwrap(),
        t["p99_us"].as_f64().unwrap(),
        t["p999_us"].as_f64().unwrap(),
        t["max_us"].as_f64().unwrap(),
    );
    assert!(
        p50 > 0.0 && p50 <= p99 && p99 <= p999 && p999 <= max * 1.001,
        "{t}"
    );
    // The human-readable form works too.
    let (code, out, _) = ac3_solve(&["--problem", example], None);
    assert_eq!(code, 0);
    assert!(out.starts_with("status solved"), "{out}");
}

#[test]
fn ac3_solve_rejects_bad_input_with_exit_2_naming_the_field() {
    let ok = r#""x0": [0, 0, 0, 0, 1, 0], "lambda": 0, "v_ref": 3, "mode": "rti""#;
    let cases: [(String, &str); 10] = [
        (
            r#"{"x0": [0, 0, 0, 0, 1], "lambda": 0, "v_ref": 3, "mode": "rti"}"#.into(),
            "x0",
        ),
        (
            r#"{"x0": [0, 0, 0, 0, 1, 0], "v_ref": 3, "mode": "rti"}"#.into(),
            "lambda",
        ),
        (
            r#"{"x0": [0, 0, 0, 0, 1, 0], "lambda": 0, "v_ref": [1, 2], "mode": "rti"}"#.into(),
            "v_ref",
        ),
        (
            r#"{"x0": [0, 0, 0, 0, 1, 0], "lambda": 0, "v_ref": -1, "mode": "rti"}"#.into(),
            "v_ref",
        ),
        (
            r#"{"x0": [0, 0, 0, 0, 1, 0], "lambda": 0, "v_ref": 3, "mode": "ipopt"}"#.into(),
            "mode",
        ),
        (
            format!(r#"{{{ok}, "config": {{"horizon": 0}}}}"#),
            "config.horizon",
        ),
        (
            format!(r#"{{{ok}, "config": {{"bounds": {{"omega": [1, -1]}}}}}}"#),
            "config.bounds.omega",
        ),
        (format!(r#"{{{ok}, "extra": 1}}"#), "extra"),
        // Regression: finite but overflowing values exited 1 from inside the solve.
        (
            r#"{"x0": [0, 0, 0, 0, 1, 0], "lambda": 1e308, "v_ref": 3, "mode": "rti"}"#.into(),
            "lambda",
        ),
        (
            r#"{"x0": [1e308, 0, 0, 0, 1, 0], "lambda": 0, "v_ref": 3, "mode": "sqp"}"#.into(),
            "x0[0]",
        ),
    ];
    for (text, field) in &cases {
        let (code, out, err) = ac3_solve(&["--problem", "-", "--json"], Some(text));
        assert_eq!(code, 2, "{text}: {err}");
        assert!(out.is_empty(), "{out}");
        assert!(err.starts_with("ac3: error: <stdin>: "), "{err}");
        assert!(err.contains(field), "{text}: {err} does not name {field}");
        assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    }
    let (code, _, err) = ac3_solve(&["--problem", "/nonexistent/problem.json"], None);
    assert_eq!(code, 2);
    assert!(err.contains("/nonexistent/problem.json"), "{err}");
    // A problem larger than the input bound is refused before it is parsed.
    let dir = tempfile::tempdir().unwrap();
    let big = dir.path().join("big.json");
    std::fs::write(
        &big,
        format!(r#"{{{ok}, "pad": "{}"}}"#, " ".repeat(17 << 20)),
    )
    .unwrap();
    let (code, _, err) = ac3_solve(&["--problem", big.to_str().unwrap()], None);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("big.json: (file size): larger than"), "{err}");
}

// ---------------------------------------------------------------------------------------------
// The active-set RTI backend against clarabel.

/// KKT residuals of a primal-dual pair of the QP `min ½zᵀPz + qᵀz, Az + s = b, s ∈ {0}ⁿᵉ × ℝ₊`
/// (clarabel's convention `Pz + q + Aᵀy = 0`, y ≥ 0 on the inequality rows), ∞-norms:
/// (stationarity, stationarity without the slack components, primal infeasibility, dual
/// infeasibility, complementarity, objective).
fn qp_kkt(mpc: &Mpc, z: &[f64], y: &[f64], slacks: &[usize]) -> [f64; 6] {
    let qp = mpc.qp();
    let (p, a, q, b) = (qp.p(), qp.a(), qp.q(), qp.b());
    let n_eq = a.m - mpc.layout().n_ineq();
    let mut grad = q.to_vec();
    let mut obj: f64 = q.iter().zip(z).map(|(q, z)| q * z).sum();
    for col in 0..p.n {
        for nz in p.colptr[col]..p.colptr[col + 1] {
            let (row, v) = (p.rowval[nz], p.nzval[nz]);
            grad[row] += v * z[col];
            obj += if row == col { 0.5 } else { 1.0 } * v * z[row] * z[col];
            if row != col {
                grad[col] += v * z[row];
            }
        }
    }
    let mut az = vec![0.0; a.m];
    for col in 0..a.n {
        for nz in a.colptr[col]..a.colptr[col + 1] {
            grad[col] += a.nzval[nz] * y[a.rowval[nz]];
            az[a.rowval[nz]] += a.nzval[nz] * z[col];
        }
    }
    let stat = grad.iter().fold(0.0f64, |m, g| m.max(g.abs()));
    let stat_u = grad
        .iter()
        .enumerate()
        .filter(|(i, _)| !slacks.contains(i))
        .fold(0.0f64, |m, (_, g)| m.max(g.abs()));
    let (mut feas, mut dual, mut comp) = (0.0f64, 0.0f64, 0.0f64);
    for r in 0..a.m {
        let res = az[r] - b[r];
        if r < n_eq {
            feas = feas.max(res.abs());
        } else {
            feas = feas.max(res);
            dual = dual.max(-y[r]);
            comp = comp.max((y[r] * res).abs());
        }
    }
    [stat, stat_u, feas, dual, comp, obj]
}

/// What [`active_set_against_clarabel`] measured.
#[derive(Debug, Default)]
struct BackendComparison {
    /// max |Δu| between the active set's plan and clarabel's at 1e-10 (the RTI comparison of
    /// the issue) and at 1e-12 (the reference), over all steps.
    du: f64,
    du_tight: f64,
    /// The same over the steps whose QP has an active slack (σ_k > 1e-6 in the reference).
    du_slack: f64,
    du_slack_tight: f64,
    slack_steps: usize,
    /// max |Δu| between clarabel's plans at 1e-10 and at 1e-12.
    du_clarabel_10_12: f64,
    /// Steps with an active lateral-acceleration or steering row.
    bound_active: usize,
    cap_hits: u64,
    largest_working_set: u32,
    /// The largest KKT residuals (stationarity without the slack components, primal
    /// infeasibility, complementarity) of each solution on the exact QP (no ½εσ²).
    kkt_active_set: [f64; 3],
    kkt_clarabel: [f64; 3],
    kkt_clarabel_tight: [f64; 3],
}

fn widen_kkt(m: &mut [f64; 3], k: [f64; 6]) {
    for (m, v) in m.iter_mut().zip([k[1], k[2], k[4]]) {
        *m = m.max(v);
    }
}

/// The inputs u_0..u_{N−1} of the expansion of QP solution `z` of the last feedback.
fn plan_inputs(mpc: &Mpc, z: &[f64]) -> Vec<f64> {
    let l = *mpc.layout();
    let w = mpc.expand_qp_solution(z);
    (0..l.horizon()).flat_map(|i| l.input(&w, i)).collect()
}

/// Closed loop on the nominal model with the active-set backend; every feedback's QP is solved
/// again by clarabel at 1e-10 and at 1e-12, and every solution is checked on the exact QP.
fn active_set_against_clarabel(
    s: &MpcSettings,
    x0: State,
    lambda: f64,
    steps: usize,
    v_ref: impl Fn(usize) -> f64,
) -> BackendComparison {
    let mut s = s.clone();
    s.solver.backend = QpBackendKind::ActiveSet;
    s.solver.mode = SolveMode::Rti;
    // clarabel (the reference, not the RTI path) built to reach 1e-12.
    s.solver.sqp_qp_tolerance = 1e-12;
    s.solver.sqp_max_qp_iterations = 200;
    let mut mpc = Mpc::new(&s, OcpKind::Cooperative).unwrap();
    let rk4 = mpc.ocp().rk4;
    let mut x = x0;
    let mut refs = References::constant(s.horizon, 0.0);
    mpc.reset_guess(&x, lambda);
    let mut r = BackendComparison::default();
    let l = *mpc.layout();
    let slacks: Vec<usize> = match mpc.qp().condensed() {
        Some(c) => (1..=l.horizon()).map(|k| c.layout().slack(k)).collect(),
        None => (1..=l.horizon()).map(|k| l.slack(k)).collect(),
    };
    let max_diff = |a: &[f64], b: &[f64]| {
        a.iter()
            .zip(b)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max)
    };
    for k in 0..steps {
        for (i, v) in refs.v_ref_mps.iter_mut().enumerate() {
            *v = v_ref(k + i);
        }
        let sol = mpc.step(&refs, &x, lambda);
        assert_eq!(sol.status, SolveStatus::Solved, "step {k}");
        assert_eq!(sol.backend, QpBackendKind::ActiveSet, "step {k}");
        r.largest_working_set = r.largest_working_set.max(sol.active_rows);
        let u = sol.u0;
        let z = mpc.qp_duals();
        let n_eq = z.len() - l.n_ineq();
        if (1..=l.horizon()).any(|k| (1..5).any(|j| z[n_eq + l.row_state(k, j) - l.n_eq()] > 1e-9))
        {
            r.bound_active += 1;
        }
        let (z_as, y_as) = (mpc.qp_primal().to_vec(), mpc.qp_duals().to_vec());
        widen_kkt(&mut r.kkt_active_set, qp_kkt(&mpc, &z_as, &y_as, &slacks));
        let u_as = plan_inputs(&mpc, &z_as);
        let du = mpc
            .compare_with_clarabel(1e-10)
            .unwrap_or_else(|| panic!("step {k}: clarabel failed on the same QP"));
        let (z10, y10) = mpc.clarabel_qp_solution();
        widen_kkt(&mut r.kkt_clarabel, qp_kkt(&mpc, z10, y10, &slacks));
        let u10 = plan_inputs(&mpc, z10);
        assert!(
            max_diff(&u10, &u_as) == du,
            "step {k}: the plan expansion is compare_with_clarabel's"
        );
        mpc.compare_with_clarabel(1e-12)
            .unwrap_or_else(|| panic!("step {k}: clarabel failed at 1e-12"));
        let (z12, y12) = mpc.clarabel_qp_solution();
        widen_kkt(&mut r.kkt_clarabel_tight, qp_kkt(&mpc, z12, y12, &slacks));
        let u12 = plan_inputs(&mpc, z12);
        let du_tight = max_diff(&u_as, &u12);
        r.du = r.du.max(du);
        r.du_tight = r.du_tight.max(du_tight);
        r.du_clarabel_10_12 = r.du_clarabel_10_12.max(max_diff(&u10, &u12));
        if slacks.iter().any(|&i| z12[i] > 1e-6) {
            r.slack_steps += 1;
            r.du_slack = r.du_slack.max(du);
            r.du_slack_tight = r.du_slack_tight.max(du_tight);
        }
        x = rk4.step(&x, &u, lambda);
    }
    r.cap_hits = mpc.backend_counters().cap_hits;
    r
}

#[test]
fn the_active_set_backend_matches_clarabel_on_the_same_rti_qps() {
    // Speed steps, a lateral jump, a_rl ramping: both formulations.
    for formulation in [Formulation::Condensed, Formulation::Sparse] {
        let mut s = settings();
        s.solver.formulation = formulation;
        let r = active_set_against_clarabel(&s, [0.0, 1.0, 0.0, 0.0, 2.0, 0.1], 0.02, 150, |k| {
            if k < 60 { 7.0 } else { 3.0 }
        });
        eprintln!("{formulation:?}: {r:?}");
        assert!(
            r.du_tight <= 1e-6,
            "{formulation:?}: max |Δu| = {:e}",
            r.du_tight
        );
        assert_eq!(r.cap_hits, 0);
    }
}

#[test]
fn the_active_set_backend_matches_clarabel_with_active_lateral_and_steering_bounds() {
    // configs/problems/turn_lat_accel.json, run as a closed loop.
    let text =
        std::fs::read_to_string(Path::new(CONFIG).join("problems/turn_lat_accel.json")).unwrap();
    let problem: serde_json::Value = serde_json::from_str(&text).unwrap();
    let x0: Vec<f64> = serde_json::from_value(problem["x0"].clone()).unwrap();
    let lambda = problem["lambda"].as_f64().unwrap();
    let v_ref = problem["v_ref"].as_f64().unwrap();
    let bounds = &problem["config"]["bounds"];
    let mut s = settings();
    s.bounds.lat_accel = serde_json::from_value(bounds["lat_accel"].clone()).unwrap();
    s.bounds.delta = serde_json::from_value(bounds["delta"].clone()).unwrap();
    let x0: State = x0.try_into().unwrap();
    for eps in [1e-2, 1e-4, 1e-8] {
        let mut s = s.clone();
        s.solver.active_set_slack_hessian = eps;
        let r = active_set_against_clarabel(&s, x0, lambda, 80, |_| v_ref);
        eprintln!("slack Hessian {eps:e}: {r:?}");
    }
    let r = active_set_against_clarabel(&s, x0, lambda, 80, |_| v_ref);
    eprintln!("default: {r:?}");
    // Against the 1e-12 reference the plans agree; clarabel at 1e-10 is the less accurate
    // of the two (docs/mpc.md).
    assert!(r.du_tight <= 1e-6, "max |Δu| = {:e}", r.du_tight);
    assert!(
        r.bound_active >= 10,
        "bounds active in only {} of 80 steps",
        r.bound_active
    );
    assert!(
        r.largest_working_set >= 2,
        "largest working set {}",
        r.largest_working_set
    );
    assert_eq!(r.cap_hits, 0);
}

#[test]
fn the_active_set_backend_falls_back_to_clarabel_at_its_iteration_cap() {
    let mut s = settings();
    s.solver.backend = QpBackendKind::ActiveSet;
    s.solver.active_set_max_iterations = 1;
    let mut mpc = Mpc::new(&s, OcpKind::Cooperative).unwrap();
    let x0 = [0.0, 1.0, 0.0, 0.0, 2.0, 0.1];
    let refs = References::constant(s.horizon, 9.0);
    mpc.reset_guess(&x0, 0.0);
    let sol = mpc.step(&refs, &x0, 0.0);
    assert_eq!(sol.status, SolveStatus::Solved);
    assert_eq!(sol.backend, QpBackendKind::Clarabel);
    assert!(sol.u0.iter().all(|v| v.is_finite()));
    let c = mpc.backend_counters();
    assert_eq!((c.cap_hits, c.clarabel_solves), (1, 1));
}
