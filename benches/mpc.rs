//! Feedback-phase latency of the default N = 20 MPC problem, side by side with clarabel's
//! one-shot setup + solve of the very same QP (a fresh `DefaultSolver` each time), in one run,
//! for both QP formulations (condensed, the default, and sparse).
//!
//! The scenario is the closed loop on the exact nominal model tracking a varying speed
//! reference with a cooperative a_rl, so every QP has fresh data. Per control step:
//! `prepare` (untimed, it runs before the state arrives), `feedback` (timed), then one-shot
//! solves of the QP the feedback just solved (timed). Allocations inside `feedback` are counted
//! with a counting global allocator.
//!
//! A second closed loop runs the MPC service's step and nothing else (prepare, feedback, the
//! model's step): no one-shot solve between two feedbacks evicts the controller's data from the
//! caches, as in the `ac3-mpc` service. It runs five times (deterministic, the same QPs); the
//! smallest CPU time of each step over the runs is the step's work with the machine's
//! interference filtered out, and its p99 / p50 is the bounded-work figure.
//!
//! `cargo bench --bench mpc [-- STEPS] [--rt]` (default 2000 steps); `AC3_MPC_TOML=FILE`
//! selects another settings file (the formulation in it is overridden: both are run). `--rt`
//! runs the whole benchmark as a real-time service would run (`realtime_os`: SCHED_FIFO 80,
//! mlockall, pinned to the last CPU), where the OS permits it; refusals are printed.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

use ac3mpc::mpc::comparison::REFERENCE_TOLERANCE;
use ac3mpc::mpc::solver::clarabel_settings;
use ac3mpc::mpc::{
    Formulation, Mpc, MpcSettings, OcpKind, QpBackendKind, References, SolveMode, SolveStatus,
};
use ac3mpc::runtime::settings::ServiceOsSettings;
use ac3mpc::runtime::supervision::realtime_os;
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

/// The agent's rate λ of the identical example problem (and the first step of the loops).
const LAMBDA: f64 = 0.02;

/// The agent's rate λ at time `t_s` of the closed loops: ±0.02 /s, switching every 10 s, so
/// a_rl is a triangle wave between 0.05 and 0.25 and stays inside what a_mpc ∈ [−1, 1] can
/// compensate. (A constant λ = 0.02 drove a_rl past 1 after 47.5 s: from then on the speed
/// could not be held, the soft speed bound was violated by up to 1000 m/s and the multipliers
/// sat at the penalty, which was not the tracking problem this benchmark is meant to time.)
fn lambda_at(t_s: f64) -> f64 {
    if (t_s / 10.0).floor() as i64 % 2 == 0 {
        LAMBDA
    } else {
        -LAMBDA
    }
}

fn v_ref(t_s: f64) -> f64 {
    6.0 + 3.0 * (0.4 * t_s).sin()
}

fn us(h: &Histogram<u64>, q: f64) -> f64 {
    h.value_at_quantile(q) as f64 / 1000.0
}

fn histogram() -> Histogram<u64> {
    Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3).unwrap()
}

fn report(name: &str, h: &Histogram<u64>) {
    println!(
        "  {name:<42} n={:<5} p50={:>7.1} us  p99={:>7.1} us  p999={:>7.1} us  max={:>7.1} us",
        h.len(),
        us(h, 0.5),
        us(h, 0.99),
        us(h, 0.999),
        h.max() as f64 / 1000.0
    );
}

/// clarabel's defaults (quiet), the figure a straightforward integration would see.
fn default_settings() -> clarabel::solver::DefaultSettings<f64> {
    DefaultSettingsBuilder::default()
        .verbose(false)
        .build()
        .unwrap()
}

/// A fresh clarabel solver for the QP the controller just solved: setup + solve, timed.
fn one_shot(
    mpc: &Mpc,
    settings: clarabel::solver::DefaultSettings<f64>,
    lambda: f64,
) -> (u64, u64, f64, u32) {
    let qp = mpc.qp();
    let c0 = thread_cpu_ns();
    let t0 = Instant::now();
    let mut fresh =
        DefaultSolver::new(qp.p(), qp.q(), qp.a(), qp.b(), &qp.cones(), settings).unwrap();
    fresh.solve();
    let wall = t0.elapsed().as_nanos() as u64;
    let cpu = thread_cpu_ns() - c0;
    // With an iteration cap below clarabel's default the same-settings one-shot stops where
    // the feedback stops; its last iterate is still the comparison.
    assert!(
        matches!(
            fresh.solution.status,
            SolverStatus::Solved | SolverStatus::AlmostSolved | SolverStatus::MaxIterations
        ),
        "one-shot: {:?}",
        fresh.solution.status
    );
    // a_mpc[0] of the fresh solution, in either formulation.
    let a0 = match qp.condensed() {
        None => fresh.solution.x[mpc.layout().u(0)],
        Some(c) => {
            let l = c.layout();
            let s = mpc.settings();
            let x0 = mpc.solution().x()[0];
            let v1 = fresh.solution.x[l.state(1, V)];
            (v1 - x0[V]) / (s.accel_gain * s.ts_s) + x0[5] + lambda * s.ts_s / 2.0
        }
    };
    (wall, cpu, a0, fresh.solution.iterations)
}

struct LoopStats {
    feedback: Histogram<u64>,
    feedback_cpu: Histogram<u64>,
    prepare: Histogram<u64>,
    one_shot: Histogram<u64>,
    one_shot_cpu: Histogram<u64>,
    one_shot_default: Histogram<u64>,
    fb_iters: Vec<u32>,
    os_iters: Vec<u32>,
    allocs: u64,
    overruns: u64,
    max_u_diff: f64,
    max_u_diff_default: f64,
    size: (usize, usize, usize, usize),
    /// Feedbacks per status: solved, solved_inaccurate, fallback (shifted plan).
    statuses: [u64; 3],
    /// Σ (v − v_ref)² of the closed loop (m²/s²), for δV_rms.
    speed_sq_err: f64,
    /// Σ of the realised stage cost ‖x − χ_0‖²_Q + ‖u − μ_0‖²_R.
    stage_cost: f64,
    /// Largest `max_soft_multiplier` and `max_slack` of any feedback.
    max_multiplier: f64,
    max_slack: f64,
}

impl LoopStats {
    fn new(mpc: &Mpc, steps: usize) -> Self {
        let qp = mpc.qp();
        let eq = match qp.cones()[0] {
            clarabel::solver::SupportedConeT::ZeroConeT(m) => m,
            _ => 0,
        };
        Self {
            feedback: histogram(),
            feedback_cpu: histogram(),
            prepare: histogram(),
            one_shot: histogram(),
            one_shot_cpu: histogram(),
            one_shot_default: histogram(),
            fb_iters: Vec::with_capacity(steps),
            os_iters: Vec::with_capacity(steps),
            allocs: 0,
            overruns: 0,
            max_u_diff: 0.0,
            max_u_diff_default: 0.0,
            size: (qp.a().n, qp.a().m, eq, qp.a().nzval.len()),
            statuses: [0; 3],
            speed_sq_err: 0.0,
            stage_cost: 0.0,
            max_multiplier: 0.0,
            max_slack: 0.0,
        }
    }
}

/// The closed loop, one controller per settings, stepped in turn (so every formulation sees
/// the same machine load): prepare (untimed), feedback (timed), one-shot solves of the same QP.
fn closed_loops(settings: &[MpcSettings], steps: usize, budget_s: f64) -> Vec<LoopStats> {
    let mut runs: Vec<(Mpc, State, LoopStats, References)> = settings
        .iter()
        .map(|s| {
            let mut mpc = Mpc::new(s, OcpKind::Cooperative).expect("mpc");
            let mut x: State = [0.0; NX];
            x[V] = 2.0;
            x[5] = 0.05;
            mpc.reset_guess(&x, LAMBDA);
            let st = LoopStats::new(&mpc, steps);
            (mpc, x, st, References::constant(s.horizon, 0.0))
        })
        .collect();
    let warmup = 50;
    for k in 0..steps + warmup {
        for (mpc, x, st, refs) in runs.iter_mut() {
            let ts = mpc.settings().ts_s;
            let t = k as f64 * ts;
            for (i, v) in refs.v_ref_mps.iter_mut().enumerate() {
                *v = v_ref(t + i as f64 * ts);
            }
            let lambda = lambda_at(t);
            let t0 = Instant::now();
            mpc.prepare(refs).unwrap();
            let t_prep = t0.elapsed();

            ALLOCS.store(0, Ordering::Relaxed);
            COUNTING.store(true, Ordering::Relaxed);
            let c0 = thread_cpu_ns();
            let t0 = Instant::now();
            let sol = mpc.feedback(x, lambda);
            let t_fb = t0.elapsed();
            let c_fb = thread_cpu_ns() - c0;
            COUNTING.store(false, Ordering::Relaxed);
            let u0 = sol.u0;
            let fb_it = sol.qp_iterations;
            let status = match sol.status {
                SolveStatus::Solved => 0,
                SolveStatus::SolvedInaccurate => 1,
                s if s.is_fallback() => 2,
                s => panic!("step {k}: unexpected RTI status {s:?}"),
            };
            let (multiplier, slack) = (sol.max_soft_multiplier, sol.max_slack);
            let (xr, ur) = (mpc.x_ref()[0], mpc.u_ref()[0]);
            let o = mpc.ocp();
            let cost = (0..NX)
                .map(|j| o.q[j] * (x[j] - xr[j]).powi(2))
                .sum::<f64>()
                + (0..2)
                    .map(|j| o.r[j] * (u0[j] - ur[j]).powi(2))
                    .sum::<f64>();

            let (w_os, c_os, a_os, it_os) =
                one_shot(mpc, clarabel_settings(mpc.settings()), lambda);
            let (w_def, _, a_def, _) = one_shot(mpc, default_settings(), lambda);
            st.max_u_diff = st.max_u_diff.max((a_os - u0[0]).abs());
            st.max_u_diff_default = st.max_u_diff_default.max((a_def - u0[0]).abs());
            if k >= warmup {
                if t_fb.as_secs_f64() > budget_s {
                    st.overruns += 1;
                }
                st.allocs += ALLOCS.load(Ordering::Relaxed);
                st.feedback.record(t_fb.as_nanos() as u64).unwrap();
                st.feedback_cpu.saturating_record(c_fb.max(1));
                st.one_shot_cpu.saturating_record(c_os.max(1));
                st.one_shot.record(w_os).unwrap();
                st.one_shot_default.record(w_def).unwrap();
                st.prepare.record(t_prep.as_nanos() as u64).unwrap();
                st.fb_iters.push(fb_it);
                st.os_iters.push(it_os);
                st.statuses[status] += 1;
                st.speed_sq_err += (x[V] - refs.v_ref_mps[0]).powi(2);
                st.stage_cost += cost;
                st.max_multiplier = st.max_multiplier.max(multiplier);
                st.max_slack = st.max_slack.max(slack);
            }
            *x = mpc.ocp().rk4.step(x, &u0, lambda);
        }
    }
    runs.into_iter().map(|(_, _, st, _)| st).collect()
}

/// Feedback (wall, CPU) and one-shot histograms of the identical example problem, and its
/// QP iterations.
type Identical = (Histogram<u64>, Histogram<u64>, Histogram<u64>, u32);

/// The identical example problem solved repeatedly from the same initial guess (what `ac3
/// solve --repeat` measures, configs/problems/example.json), one controller per settings,
/// in turn.
fn identical(settings: &[MpcSettings], steps: usize) -> Vec<Identical> {
    let mut runs: Vec<(Mpc, Identical)> = settings
        .iter()
        .map(|s| {
            let mut example = s.clone();
            example.bounds.lat_accel = [-3.0, 3.0];
            let mpc = Mpc::new(&example, OcpKind::Cooperative).unwrap();
            (mpc, (histogram(), histogram(), histogram(), 0))
        })
        .collect();
    let x0 = [0.0, 0.3, 0.0, 0.0, 3.0, 0.1];
    for k in 0..steps + 50 {
        for (mpc, (fb, fb_cpu, os, iters)) in runs.iter_mut() {
            let refs = References::constant(mpc.settings().horizon, 5.0);
            mpc.reset_guess(&x0, LAMBDA);
            mpc.prepare(&refs).unwrap();
            let c0 = thread_cpu_ns();
            let t0 = Instant::now();
            let sol = mpc.feedback(&x0, LAMBDA);
            let t_fb = t0.elapsed();
            let c_fb = thread_cpu_ns() - c0;
            assert!(!sol.status.is_fallback());
            *iters = sol.qp_iterations;
            let (w_os, _, _, _) = one_shot(mpc, clarabel_settings(mpc.settings()), LAMBDA);
            if k >= 50 {
                fb.record(t_fb.as_nanos() as u64).unwrap();
                fb_cpu.saturating_record(c_fb.max(1));
                os.record(w_os).unwrap();
            }
        }
    }
    runs.into_iter().map(|(_, h)| h).collect()
}

/// Per-step feedback times (wall, CPU; ns), QP iterations and the applied inputs of
/// one run of [`service_loop`].
struct ServiceRun {
    wall_ns: Vec<u64>,
    cpu_ns: Vec<u64>,
    iters: Vec<u32>,
    u0: Vec<[f64; 2]>,
}

/// The closed loop of [`closed_loops`] with the MPC service's step only: prepare, feedback
/// (timed), the model's step. Nothing else touches memory between two feedbacks. The loop is
/// deterministic: every run solves the same sequence of QPs.
fn service_loop(settings: &MpcSettings, steps: usize) -> ServiceRun {
    let mut mpc = Mpc::new(settings, OcpKind::Cooperative).expect("mpc");
    let mut x: State = [0.0; NX];
    x[V] = 2.0;
    x[5] = 0.05;
    mpc.reset_guess(&x, LAMBDA);
    let mut refs = References::constant(settings.horizon, 0.0);
    let mut run = ServiceRun {
        wall_ns: Vec::with_capacity(steps),
        cpu_ns: Vec::with_capacity(steps),
        iters: Vec::with_capacity(steps),
        u0: Vec::with_capacity(steps),
    };
    let warmup = 50;
    let ts = settings.ts_s;
    for k in 0..steps + warmup {
        let t = k as f64 * ts;
        for (i, v) in refs.v_ref_mps.iter_mut().enumerate() {
            *v = v_ref(t + i as f64 * ts);
        }
        let lambda = lambda_at(t);
        mpc.prepare(&refs).unwrap();
        let c0 = thread_cpu_ns();
        let t0 = Instant::now();
        let sol = mpc.feedback(&x, lambda);
        let t_fb = t0.elapsed();
        let c_fb = thread_cpu_ns() - c0;
        assert!(!sol.status.is_fallback(), "step {k}: {:?}", sol.status);
        let u0 = sol.u0;
        if k >= warmup {
            run.wall_ns.push(t_fb.as_nanos() as u64);
            run.cpu_ns.push(c_fb.max(1));
            run.iters.push(sol.qp_iterations);
            run.u0.push(u0);
        }
        x = mpc.ocp().rk4.step(&x, &u0, lambda);
    }
    run
}

/// Repetitions of [`service_loop`] for the per-step work figure.
const SERVICE_RUNS: usize = 5;

/// Histograms of the service step: the first run's wall and CPU time, and the per-step minimum
/// of the CPU time over [`SERVICE_RUNS`] identical runs. Step k is the same QP in every run
/// (asserted: bit-identical inputs), so the minimum over the runs is that QP's work with the
/// machine's interference (preemption by the host, cache evictions by other tenants) filtered
/// out; its p99 / p50 shows how much the work itself varies from step to step.
fn service_stats(
    settings: &MpcSettings,
    steps: usize,
) -> (Histogram<u64>, Histogram<u64>, Histogram<u64>, Vec<u32>) {
    let runs: Vec<ServiceRun> = (0..SERVICE_RUNS)
        .map(|_| service_loop(settings, steps))
        .collect();
    for r in &runs[1..] {
        assert!(
            r.u0.iter()
                .zip(&runs[0].u0)
                .all(|(a, b)| a[0].to_bits() == b[0].to_bits() && a[1].to_bits() == b[1].to_bits())
                && r.iters == runs[0].iters,
            "the service loop is not deterministic"
        );
    }
    let (mut wall, mut cpu, mut work) = (histogram(), histogram(), histogram());
    for k in 0..steps {
        wall.record(runs[0].wall_ns[k]).unwrap();
        cpu.saturating_record(runs[0].cpu_ns[k]);
        work.saturating_record(runs.iter().map(|r| r.cpu_ns[k]).min().unwrap());
    }
    (wall, cpu, work, runs.into_iter().next().unwrap().iters)
}

/// `--rt`: the settings a real-time MPC service would run with on a dedicated CPU.
fn apply_realtime() {
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    let rt = ServiceOsSettings {
        cpu_affinity: vec![cpus - 1],
        sched_fifo_priority: 80,
        mlockall: true,
        cpu_wakeup_latency_us: None,
    };
    let applied = realtime_os::apply(&rt);
    for w in applied.warnings("bench mpc", &rt) {
        println!("{w}");
    }
    println!(
        "--rt: CPU {} {:?}, SCHED_FIFO 80 {:?}, mlockall {:?}",
        cpus - 1,
        applied.cpu_affinity,
        applied.sched_fifo,
        applied.mlockall
    );
}

fn percentile(v: &[u32], q: f64) -> u32 {
    let mut sorted = v.to_vec();
    sorted.sort_unstable();
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// One closed loop (the benchmark's scenario) per RTI backend and horizon: prepare and feedback
/// in thread CPU time, iterations, cap hits and working-set sizes, and every feedback's plan
/// against clarabel at 1e-12 on the same QP (untimed, after the feedback).
fn backend_comparison(settings: &MpcSettings, steps: usize) {
    println!(
        "\nRTI backends, same closed loop per horizon ({steps} steps after 50 warm-up), thread CPU time:"
    );
    println!(
        "  {:>3} {:<10} {:>10} {:>10} {:>10} {:>10} {:>9} {:>9} {:>5} {:>9} {:>10} {:>12}",
        "N",
        "backend",
        "prep p50",
        "prep p99",
        "fb p50",
        "fb p99",
        "it p50",
        "it max",
        "caps",
        "W p50/max",
        "max|du|",
        "prep+fb p50"
    );
    for horizon in [20, 40, 80] {
        let (mut fb_p50, mut fb_p99) = ([0.0; 2], [0.0; 2]);
        for (b, backend) in [QpBackendKind::Clarabel, QpBackendKind::ActiveSet]
            .into_iter()
            .enumerate()
        {
            let mut s = settings.clone();
            s.horizon = horizon;
            s.solver.backend = backend;
            s.solver.mode = SolveMode::Rti;
            // clarabel built to reach the reference tolerance (the RTI QPs stop at theirs).
            s.solver.sqp_qp_tolerance = REFERENCE_TOLERANCE;
            let mut mpc = Mpc::new(&s, OcpKind::Cooperative).expect("MPC");
            let rk4 = mpc.ocp().rk4;
            let mut x: State = [0.0, 0.5, 0.0, 0.0, 3.0, 0.15];
            let mut refs = References::constant(horizon, 0.0);
            mpc.reset_guess(&x, LAMBDA);
            let (mut prep, mut fb, mut both) = (histogram(), histogram(), histogram());
            let (mut iters, mut active) = (Vec::new(), Vec::new());
            let mut du_max: f64 = 0.0;
            for k in 0..steps + 50 {
                let t = k as f64 * s.ts_s;
                let lambda = lambda_at(t);
                for (i, v) in refs.v_ref_mps.iter_mut().enumerate() {
                    *v = v_ref(t + i as f64 * s.ts_s);
                }
                let c0 = thread_cpu_ns();
                mpc.prepare(&refs).expect("prepare");
                let c1 = thread_cpu_ns();
                let sol = mpc.feedback(&x, lambda);
                let c2 = thread_cpu_ns();
                let (u, qp_it, rows) = (sol.u0, sol.qp_iterations, sol.active_rows);
                if k >= 50 {
                    prep.record((c1 - c0).max(1)).unwrap();
                    fb.record((c2 - c1).max(1)).unwrap();
                    both.record((c2 - c0).max(1)).unwrap();
                    iters.push(qp_it);
                    active.push(rows);
                    if backend == QpBackendKind::ActiveSet {
                        du_max = du_max.max(
                            mpc.compare_with_clarabel(REFERENCE_TOLERANCE)
                                .unwrap_or(f64::NAN),
                        );
                    }
                }
                x = rk4.step(&x, &u, lambda);
            }
            (fb_p50[b], fb_p99[b]) = (us(&fb, 0.5), us(&fb, 0.99));
            println!(
                "  {horizon:>3} {:<10} {:>7.1} us {:>7.1} us {:>7.1} us {:>7.1} us {:>9} {:>9} {:>5} {:>4}/{:<4} {:>10.1e} {:>9.1} us",
                backend.as_str(),
                us(&prep, 0.5),
                us(&prep, 0.99),
                us(&fb, 0.5),
                us(&fb, 0.99),
                percentile(&iters, 0.5),
                iters.iter().max().unwrap(),
                mpc.backend_counters().cap_hits,
                percentile(&active, 0.5),
                active.iter().max().unwrap(),
                du_max,
                us(&both, 0.5),
            );
        }
        println!(
            "  {horizon:>3} feedback p50 clarabel / active_set = {:.1} [target >= 10]; active_set p99 {:.1} us vs clarabel p50 / 4 = {:.1} us [target <=]",
            fb_p50[0] / fb_p50[1],
            fb_p99[1],
            fb_p50[0] / 4.0
        );
    }
}

fn main() {
    let steps: usize = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(2000);
    let rt = std::env::args().any(|a| a == "--rt");
    // `AC3_MPC_TOML=FILE` benchmarks another settings file (used to compare solver settings).
    let path = std::env::var("AC3_MPC_TOML")
        .unwrap_or_else(|_| concat!(env!("CARGO_MANIFEST_DIR"), "/configs/mpc.toml").to_string());
    let mut settings = MpcSettings::load(path.as_ref()).expect("MPC settings");
    // On a shared machine a preempted solve can exceed the real-time budget; here that must
    // be measured, not turned into a fallback, so the budget is lifted and overruns counted.
    let budget_s = settings.solver.time_budget_s;
    settings.solver.time_budget_s = 1.0;
    if std::env::args().any(|a| a == "--backends") {
        // Only the backend table (prepare and feedback per backend and horizon).
        backend_comparison(&settings, steps);
        return;
    }
    let mean = |v: &[u32]| v.iter().map(|&i| i as f64).sum::<f64>() / v.len() as f64;
    println!(
        "ac3mpc MPC benchmark: N = {}, RTI backend {}, qp_tolerance = {:e}, reduced_qp_tolerance = {:e}, max_qp_iterations = {}, slack_penalty = {:e}, equilibrate = {}, {steps} closed-loop steps after 50 warm-up steps",
        settings.horizon,
        settings.solver.backend.as_str(),
        settings.solver.qp_tolerance,
        settings.solver.reduced_qp_tolerance,
        settings.solver.max_qp_iterations,
        settings.slack_penalty,
        settings.solver.equilibrate
    );
    let formulations = [Formulation::Condensed, Formulation::Sparse];
    let per: Vec<MpcSettings> = formulations
        .iter()
        .map(|&f| {
            let mut s = settings.clone();
            s.solver.formulation = f;
            s
        })
        .collect();
    if rt {
        apply_realtime();
    }
    let same = identical(&per, steps);
    let loops = closed_loops(&per, steps, budget_s);
    for ((formulation, (fb, fb_cpu, os, iters)), st) in formulations.iter().zip(&same).zip(&loops) {
        let (nv, nr, ne, nnz) = st.size;
        println!(
            "\n{formulation:?} QP: {nv} variables, {nr} rows ({ne} equalities), nnz(A) = {nnz}"
        );
        println!(
            "identical example problem ({iters} {} iterations each):",
            settings.solver.backend.as_str()
        );
        report("RTI feedback", fb);
        report("RTI feedback, thread CPU time", fb_cpu);
        report("one-shot setup+solve, same settings", os);
        println!(
            "  ratios: one-shot / feedback p50 = {:.2}; feedback p99 / p50 = {:.2} (wall), {:.2} (CPU)",
            us(os, 0.5) / us(fb, 0.5),
            us(fb, 0.99) / us(fb, 0.5),
            us(fb_cpu, 0.99) / us(fb_cpu, 0.5),
        );
        println!("closed loop:");
        report("RTI prepare (before the state arrives)", &st.prepare);
        report("RTI feedback (update + solve)", &st.feedback);
        report("RTI feedback, thread CPU time", &st.feedback_cpu);
        report("one-shot setup+solve, same settings", &st.one_shot);
        report("one-shot same settings, CPU time", &st.one_shot_cpu);
        report(
            "one-shot setup+solve, clarabel defaults",
            &st.one_shot_default,
        );
        println!(
            "  {} iterations per feedback: mean {:.2}, p50 {}, p99 {}, max {} (clarabel one-shot mean {:.2})",
            settings.solver.backend.as_str(),
            mean(&st.fb_iters),
            percentile(&st.fb_iters, 0.5),
            percentile(&st.fb_iters, 0.99),
            st.fb_iters.iter().max().unwrap(),
            mean(&st.os_iters)
        );
        println!(
            "  max |a_mpc0 feedback - one-shot| = {:.2e} (same settings), {:.2e} (clarabel defaults, tolerance 1e-8)",
            st.max_u_diff, st.max_u_diff_default
        );
        println!(
            "  allocations in the feedback phase: {} over {steps} steps; feedbacks over the {budget_s} s budget: {}",
            st.allocs, st.overruns
        );
        println!(
            "  statuses: {} solved, {} solved_inaccurate, {} fallbacks; closed-loop dV_rms = {:.6} m/s, stage cost = {:.6}",
            st.statuses[0],
            st.statuses[1],
            st.statuses[2],
            (st.speed_sq_err / steps as f64).sqrt(),
            st.stage_cost
        );
        println!(
            "  largest soft-constraint multiplier (per stage) = {:.4e} (slack_penalty {:e}: margin {:.1}x); largest slack = {:.2e}",
            st.max_multiplier,
            settings.slack_penalty,
            settings.slack_penalty / st.max_multiplier.max(f64::MIN_POSITIVE),
            st.max_slack
        );
    }

    // Full SQP on the same scenario, separately (offline mode), default formulation.
    let mut sqp_settings = settings.clone();
    sqp_settings.solver.mode = SolveMode::Sqp;
    let mut mpc_sqp = Mpc::new(&sqp_settings, OcpKind::Cooperative).unwrap();
    let mut x: State = [0.0; NX];
    x[V] = 2.0;
    x[5] = 0.05;
    mpc_sqp.reset_guess(&x, LAMBDA);
    let mut refs = References::constant(settings.horizon, 0.0);
    let mut sqp = histogram();
    let mut sqp_iters = 0u64;
    let sqp_steps = (steps / 4).max(50);
    for k in 0..sqp_steps {
        let t = k as f64 * settings.ts_s;
        for (i, v) in refs.v_ref_mps.iter_mut().enumerate() {
            *v = v_ref(t + i as f64 * settings.ts_s);
        }
        let t0 = Instant::now();
        let lambda = lambda_at(t);
        let sol = mpc_sqp.solve_sqp(&refs, &x, lambda);
        sqp.record(t0.elapsed().as_nanos() as u64).unwrap();
        sqp_iters += sol.iterations as u64;
        let u0 = sol.u0;
        x = mpc_sqp.ocp().rk4.step(&x, &u0, lambda);
    }
    println!(
        "\nSQP to convergence ({:?} QP, {:.2} QPs per solve):",
        settings.solver.formulation,
        sqp_iters as f64 / sqp_steps as f64
    );
    report("SQP solve", &sqp);

    let (svc, svc_cpu, svc_work, svc_iters) = service_stats(&per[0], steps);
    println!(
        "\nclosed loop, the MPC service's step only (prepare, feedback, model step; {:?} QP; {SERVICE_RUNS} identical runs):",
        per[0].solver.formulation
    );
    report("RTI feedback (update + solve)", &svc);
    report("RTI feedback, thread CPU time", &svc_cpu);
    report("per-step work: min CPU time over the runs", &svc_work);
    println!(
        "  {} iterations per feedback: mean {:.2}, p50 {}, p99 {}, max {}",
        settings.solver.backend.as_str(),
        mean(&svc_iters),
        percentile(&svc_iters, 0.5),
        percentile(&svc_iters, 0.99),
        svc_iters.iter().max().unwrap()
    );

    let (c, s) = (&loops[0], &loops[1]);
    let p50 = us(&c.feedback, 0.5);
    let cpu50 = us(&c.feedback_cpu, 0.5);
    println!("\ntargets, condensed RTI feedback (closed loop), wall clock:");
    println!(
        "  one-shot / feedback p50: {:.2} (condensed QP, same settings), {:.2} (condensed QP, clarabel defaults), {:.2} (sparse QP, same settings), {:.2} (sparse QP, clarabel defaults)  [target >= 2]",
        us(&c.one_shot, 0.5) / p50,
        us(&c.one_shot_default, 0.5) / p50,
        us(&s.one_shot, 0.5) / p50,
        us(&s.one_shot_default, 0.5) / p50
    );
    println!(
        "  feedback p99 / p50: {:.2} wall, {:.2} CPU (service step only: {:.2} wall, {:.2} CPU; its per-step work {:.2})  [target <= 1.5]",
        us(&c.feedback, 0.99) / p50,
        us(&c.feedback_cpu, 0.99) / cpu50,
        us(&svc, 0.99) / us(&svc, 0.5),
        us(&svc_cpu, 0.99) / us(&svc_cpu, 0.5),
        us(&svc_work, 0.99) / us(&svc_work, 0.5)
    );
    println!(
        "  20 ms (CasADi+IPOPT figure from the issue; benches/casadi_ipopt.py measures it) / feedback p50: {:.0} wall, {:.0} CPU (service step only: {:.0} wall, {:.0} CPU)  [target >= 100, i.e. p50 <= 200 us]",
        20_000.0 / p50,
        20_000.0 / cpu50,
        20_000.0 / us(&svc, 0.5),
        20_000.0 / us(&svc_cpu, 0.5)
    );
    println!(
        "  condensed / sparse feedback p50: {:.2} wall, {:.2} CPU",
        us(&s.feedback, 0.5) / p50,
        us(&s.feedback_cpu, 0.5) / cpu50
    );
    backend_comparison(&settings, steps);
}
