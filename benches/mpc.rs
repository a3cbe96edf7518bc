//! Feedback-phase latency of the default N = 20 MPC problem, side by side with clarabel's
//! one-shot setup + solve of the very same QP (a fresh `DefaultSolver` each time), in one run.
//!
//! The scenario is the closed loop on the exact nominal model tracking a varying speed
//! reference with a cooperative a_rl, so every QP has fresh data. Per control step:
//! `prepare` (untimed, it runs before the state arrives), `feedback` (timed), then a one-shot
//! solve of the QP the feedback just solved (timed). Allocations inside `feedback` are counted
//! with a counting global allocator.
//!
//! `cargo bench --bench mpc [-- STEPS]` (default 2000 steps); `AC3_MPC_TOML=FILE` selects
//! another settings file.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

use ac3mpc::mpc::solver::clarabel_settings;
use ac3mpc::mpc::{Mpc, MpcSettings, OcpKind, References, SolveMode};
use ac3mpc::vehicle::{NX, State, V};
use clarabel::solver::{DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus};
use hdrhistogram::Histogram;

struct Counting;
static COUNTING: AtomicBool = AtomicBool::new(false);
static ALLOCS: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// CPU time of the calling thread (ns), which excludes time the thread spent preempted: on a
/// shared machine it shows the work per step separately from the scheduler's noise.
#[cfg(target_os = "linux")]
fn thread_cpu_ns() -> u64 {
    #[repr(C)]
    struct Timespec {
        tv_sec: i64,
        tv_nsec: i64,
    }
    unsafe extern "C" {
        fn clock_gettime(clock: i32, ts: *mut Timespec) -> i32;
    }
    const CLOCK_THREAD_CPUTIME_ID: i32 = 3;
    let mut ts = Timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; the clock id is a Linux constant.
    let rc = unsafe { clock_gettime(CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    assert_eq!(rc, 0, "clock_gettime(CLOCK_THREAD_CPUTIME_ID)");
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

#[cfg(not(target_os = "linux"))]
fn thread_cpu_ns() -> u64 {
    0
}

fn v_ref(t_s: f64) -> f64 {
    6.0 + 3.0 * (0.4 * t_s).sin()
}

fn us(h: &Histogram<u64>, q: f64) -> f64 {
    h.value_at_quantile(q) as f64 / 1000.0
}

fn report(name: &str, h: &Histogram<u64>) {
    println!(
        "{name:<34} n={:<6} p50={:>8.1} us  p99={:>8.1} us  p999={:>8.1} us  max={:>8.1} us",
        h.len(),
        us(h, 0.5),
        us(h, 0.99),
        us(h, 0.999),
        h.max() as f64 / 1000.0
    );
}

fn main() {
    let steps: usize = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(2000);
    // `AC3_MPC_TOML=FILE` benchmarks another settings file (used to compare solver settings).
    let path = std::env::var("AC3_MPC_TOML")
        .unwrap_or_else(|_| concat!(env!("CARGO_MANIFEST_DIR"), "/configs/mpc.toml").to_string());
    let mut settings = MpcSettings::load(path.as_ref()).expect("MPC settings");
    // On a shared machine a preempted solve can exceed the real-time budget; here that must
    // be measured, not turned into a fallback, so the budget is lifted and overruns counted.
    let budget_s = settings.solver.time_budget_s;
    settings.solver.time_budget_s = 1.0;
    let n = settings.horizon;
    let ts = settings.ts_s;
    let mut mpc = Mpc::new(&settings, OcpKind::Cooperative).expect("mpc");
    // The same clarabel settings as the controller's, so the ratio is the gain of keeping the
    // solver (no setup, no symbolic factorisation) and nothing else.
    let one_shot_settings = || clarabel_settings(&settings);
    // clarabel's defaults (quiet), the figure a straightforward integration would see.
    let default_settings = || {
        DefaultSettingsBuilder::default()
            .verbose(false)
            .build()
            .unwrap()
    };

    let mut feedback = Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3).unwrap();
    let mut one_shot = feedback.clone();
    let mut one_shot_default = feedback.clone();
    let mut feedback_cpu = feedback.clone();
    let mut one_shot_cpu = feedback.clone();
    let mut prepare = feedback.clone();
    let mut sqp = feedback.clone();
    let mut fb_iters = Vec::with_capacity(steps);
    let mut os_iters = Vec::with_capacity(steps);
    let mut allocs_feedback = 0u64;
    let mut overruns = 0u64;
    let mut max_u_diff: f64 = 0.0;
    let mut max_u_diff_default: f64 = 0.0;

    let mut x: State = [0.0; NX];
    x[V] = 2.0;
    let lambda = 0.02;
    x[5] = 0.05;
    let mut refs = References::constant(n, 0.0);
    mpc.reset_guess(&x, lambda);
    let warmup = 50;
    for k in 0..steps + warmup {
        let t = k as f64 * ts;
        for (i, v) in refs.v_ref_mps.iter_mut().enumerate() {
            *v = v_ref(t + i as f64 * ts);
        }
        let t0 = Instant::now();
        mpc.prepare(&refs).unwrap();
        let t_prep = t0.elapsed();

        ALLOCS.store(0, Ordering::Relaxed);
        COUNTING.store(true, Ordering::Relaxed);
        let c0 = thread_cpu_ns();
        let t0 = Instant::now();
        let sol = mpc.feedback(&x, lambda);
        let t_fb = t0.elapsed();
        let c_fb = thread_cpu_ns() - c0;
        COUNTING.store(false, Ordering::Relaxed);
        let u0 = sol.u0;
        let fb_it = sol.qp_iterations;
        assert!(!sol.status.is_fallback(), "step {k}: {:?}", sol.status);

        let qp = mpc.qp();
        let c0 = thread_cpu_ns();
        let t0 = Instant::now();
        let mut fresh = DefaultSolver::new(
            qp.p(),
            qp.q(),
            qp.a(),
            qp.b(),
            &qp.cones(),
            one_shot_settings(),
        )
        .unwrap();
        fresh.solve();
        let t_os = t0.elapsed();
        let c_os = thread_cpu_ns() - c0;
        assert_eq!(fresh.solution.status, SolverStatus::Solved);
        let l = mpc.layout();
        max_u_diff = max_u_diff.max((fresh.solution.x[l.u(0)] - u0[0]).abs());
        let t0 = Instant::now();
        let mut fresh_default = DefaultSolver::new(
            qp.p(),
            qp.q(),
            qp.a(),
            qp.b(),
            &qp.cones(),
            default_settings(),
        )
        .unwrap();
        fresh_default.solve();
        let t_os_default = t0.elapsed();
        assert_eq!(fresh_default.solution.status, SolverStatus::Solved);
        max_u_diff_default =
            max_u_diff_default.max((fresh_default.solution.x[l.u(0)] - u0[0]).abs());

        if k >= warmup {
            if t_fb.as_secs_f64() > budget_s {
                overruns += 1;
            }
            allocs_feedback += ALLOCS.load(Ordering::Relaxed);
            feedback.record(t_fb.as_nanos() as u64).unwrap();
            feedback_cpu.saturating_record(c_fb.max(1));
            one_shot_cpu.saturating_record(c_os.max(1));
            one_shot.record(t_os.as_nanos() as u64).unwrap();
            one_shot_default
                .record(t_os_default.as_nanos() as u64)
                .unwrap();
            prepare.record(t_prep.as_nanos() as u64).unwrap();
            fb_iters.push(fb_it);
            os_iters.push(fresh.solution.iterations);
        }
        x = mpc.ocp().rk4.step(&x, &u0, lambda);
    }

    // The identical problem solved repeatedly from the same initial guess (what `ac3 solve
    // --repeat` measures): the example problem of configs/problems/example.json.
    let mut same_fb = Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3).unwrap();
    let mut same_fb_cpu = same_fb.clone();
    let mut same_os = same_fb.clone();
    let mut same_iters = 0;
    {
        let mut example = settings.clone();
        example.bounds.lat_accel = [-3.0, 3.0];
        let mut mpc = Mpc::new(&example, OcpKind::Cooperative).unwrap();
        let x0 = [0.0, 0.3, 0.0, 0.0, 3.0, 0.1];
        let lambda = 0.02;
        let refs = References::constant(n, 5.0);
        for k in 0..steps + warmup {
            mpc.reset_guess(&x0, lambda);
            mpc.prepare(&refs).unwrap();
            let c0 = thread_cpu_ns();
            let t0 = Instant::now();
            let sol = mpc.feedback(&x0, lambda);
            let t_fb = t0.elapsed();
            let c_fb = thread_cpu_ns() - c0;
            assert!(!sol.status.is_fallback());
            same_iters = sol.qp_iterations;
            let qp = mpc.qp();
            let t0 = Instant::now();
            let mut fresh = DefaultSolver::new(
                qp.p(),
                qp.q(),
                qp.a(),
                qp.b(),
                &qp.cones(),
                clarabel_settings(&example),
            )
            .unwrap();
            fresh.solve();
            let t_os = t0.elapsed();
            if k >= warmup {
                same_fb.record(t_fb.as_nanos() as u64).unwrap();
                same_fb_cpu.saturating_record(c_fb.max(1));
                same_os.record(t_os.as_nanos() as u64).unwrap();
            }
        }
    }

    // Full SQP on the same scenario, separately (offline mode).
    let mut sqp_settings = settings.clone();
    sqp_settings.solver.mode = SolveMode::Sqp;
    let mut mpc_sqp = Mpc::new(&sqp_settings, OcpKind::Cooperative).unwrap();
    let mut x: State = [0.0; NX];
    x[V] = 2.0;
    x[5] = 0.05;
    mpc_sqp.reset_guess(&x, lambda);
    let mut sqp_iters = 0u64;
    let sqp_steps = (steps / 4).max(50);
    for k in 0..sqp_steps {
        let t = k as f64 * ts;
        for (i, v) in refs.v_ref_mps.iter_mut().enumerate() {
            *v = v_ref(t + i as f64 * ts);
        }
        let t0 = Instant::now();
        let sol = mpc_sqp.solve_sqp(&refs, &x, lambda);
        sqp.record(t0.elapsed().as_nanos() as u64).unwrap();
        sqp_iters += sol.iterations as u64;
        let u0 = sol.u0;
        x = mpc_sqp.ocp().rk4.step(&x, &u0, lambda);
    }

    let layout = mpc.layout();
    println!(
        "ac3mpc MPC benchmark: N = {n}, {} variables, {} rows ({} eq), nnz(A) = {}, qp_tolerance = {:e}, equilibrate = {}",
        layout.n_var(),
        layout.n_rows(),
        layout.n_eq(),
        mpc.qp().a().nzval.len(),
        settings.solver.qp_tolerance,
        settings.solver.equilibrate
    );
    println!(
        "identical example problem, {steps} repetitions ({same_iters} interior-point iterations each):"
    );
    report("  RTI feedback", &same_fb);
    report("  RTI feedback, thread CPU time", &same_fb_cpu);
    report("  one-shot setup+solve, same settings", &same_os);
    println!(
        "  ratios: one-shot / feedback p50 = {:.2}; feedback p99 / p50 = {:.2} (wall), {:.2} (CPU); 20 ms / feedback p50 = {:.0}",
        us(&same_os, 0.5) / us(&same_fb, 0.5),
        us(&same_fb, 0.99) / us(&same_fb, 0.5),
        us(&same_fb_cpu, 0.99) / us(&same_fb_cpu, 0.5),
        20_000.0 / us(&same_fb, 0.5)
    );
    println!("closed loop:");
    let mean = |v: &[u32]| v.iter().map(|&i| i as f64).sum::<f64>() / v.len() as f64;
    println!("closed loop, {steps} control steps after {warmup} warm-up steps");
    report("RTI prepare (untimed in loop)", &prepare);
    report("RTI feedback (update + solve)", &feedback);
    report("one-shot setup+solve, same settings", &one_shot);
    report("one-shot setup+solve, clarabel defaults", &one_shot_default);
    report("SQP to convergence", &sqp);
    report("RTI feedback, thread CPU time", &feedback_cpu);
    report("one-shot same settings, CPU time", &one_shot_cpu);
    println!(
        "interior-point iterations: feedback mean {:.2} (max {}), one-shot mean {:.2}; SQP mean {:.2} QPs per solve",
        mean(&fb_iters),
        fb_iters.iter().max().unwrap(),
        mean(&os_iters),
        sqp_iters as f64 / sqp_steps as f64
    );
    println!(
        "max |a_mpc0 feedback - one-shot| = {max_u_diff:.2e} (same settings), {max_u_diff_default:.2e} (clarabel defaults, tolerance 1e-8)"
    );
    println!("feedback phases over the {budget_s} s budget of the shipped settings: {overruns}");
    println!(
        "allocations in the feedback phase: {allocs_feedback} over {steps} steps ({:.2} per step)",
        allocs_feedback as f64 / steps as f64
    );
    let mut sorted = fb_iters.clone();
    sorted.sort_unstable();
    println!(
        "feedback interior-point iterations: p50 {}, p99 {}, max {}",
        sorted[sorted.len() / 2],
        sorted[(sorted.len() * 99) / 100],
        sorted[sorted.len() - 1]
    );
    let p50 = us(&feedback, 0.5);
    println!(
        "ratios: one-shot p50 / feedback p50 = {:.2} (same settings), {:.2} (clarabel defaults) (target >= 2); feedback p99 / p50 = {:.2} (target <= 1.5); 20 ms (CasADi+IPOPT figure from the issue, not run here) / feedback p50 = {:.0} (target >= 100)",
        us(&one_shot, 0.5) / p50,
        us(&one_shot_default, 0.5) / p50,
        us(&feedback, 0.99) / p50,
        20_000.0 / p50
    );
    let cpu50 = us(&feedback_cpu, 0.5);
    println!(
        "CPU-time ratios: one-shot / feedback p50 = {:.2}, feedback p99 / p50 = {:.2}, 20 ms / feedback p50 = {:.0}",
        us(&one_shot_cpu, 0.5) / cpu50,
        us(&feedback_cpu, 0.99) / cpu50,
        20_000.0 / cpu50
    );
}
