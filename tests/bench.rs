//! `ac3 bench`, the latency harness, as a user runs it: on the services and in-process, in
//! lockstep and realtime, with its JSON summary and HdrHistogram interval logs, and its refusal
//! of bad input. Counts and behaviour only: no timing assertions (the machine is shared).
//!
//! Every test uses its own iceoryx2 resource prefix and a copy of the shipped configs with 20 m
//! courses (as tests/services.rs does), so runs stay short.

mod common;
use common::leftovers;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::atomic::{AtomicU64, Ordering};

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use ac3mpc::control::ControllerKind;
use ac3mpc::control::Timing;
use ac3mpc::episode::Setup;
use ac3mpc::ipc::{Command as IpcCommand, Hop, InstanceName, IpcService, IpcSettings, Stage};
use ac3mpc::runtime::bench::StageHistograms;
use ac3mpc::runtime::bench::harness::TimedStep;

// Allocation counting, per thread (parallel tests do not disturb each other).
struct CountingAllocator;

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

fn count_allocation() {
    let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
}

unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count_allocation();
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count_allocation();
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count_allocation();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

fn allocations() -> u64 {
    ALLOCATIONS.with(|c| c.get())
}

const AC3: &str = env!("CARGO_BIN_EXE_ac3");
const HOPS: [&str; 3] = ["plant_to_agent", "agent_to_mpc", "mpc_to_plant"];

struct Fixture {
    dir: tempfile::TempDir,
    prefix: String,
}

impl Fixture {
    fn new() -> Self {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let dir = common::shipped_config_copy();
        common::short_courses(dir.path());
        Self {
            dir,
            prefix: format!("ac3b{}x{n}_", std::process::id()),
        }
    }

    fn bench(&self, args: &[&str]) -> Output {
        Command::new(AC3)
            .arg("--config")
            .arg(self.dir.path())
            .arg("bench")
            .args(["--iox-prefix", &self.prefix])
            .args(args)
            .env("RAYON_NUM_THREADS", "1")
            .output()
            .unwrap()
    }

    fn bench_json(&self, args: &[&str]) -> serde_json::Value {
        let out = self.bench(&[args, &["--json"]].concat());
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "ac3 bench {args:?} failed ({:?}): stdout {stdout} stderr {}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_str(stdout.trim()).unwrap()
    }

    fn out_dir(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    /// Nothing of this run's iceoryx2 domain is left (after removing iceoryx2's persistent
    /// node counter of the domain).
    fn assert_clean(&self) {
        let settings = IpcSettings::new(InstanceName::new("x").unwrap(), "ac3-test")
            .with_resource_prefix(&self.prefix)
            .unwrap();
        // SAFETY: the domain is private to this test, whose processes have all exited.
        let removed = unsafe {
            iceoryx2::testing::remove_global_mgmt_segment::<IpcService>(&settings.config.unwrap())
        };
        assert!(removed.is_ok(), "{removed:?}");
        let left = leftovers(&self.prefix);
        assert!(left.is_empty(), "iceoryx2 resources left behind: {left:?}");
    }
}

fn count(report: &serde_json::Value, stage: &str) -> u64 {
    report["stages"][stage]["count"].as_u64().unwrap_or(0)
}

/// Interval lines of an HdrHistogram interval log (the non-comment lines).
fn intervals(path: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(path).unwrap();
    text.lines()
        .filter(|l| !l.starts_with('#') && !l.starts_with('"') && !l.is_empty())
        .map(str::to_string)
        .collect()
}

#[test]
fn compare_reports_every_stage_on_the_services_and_the_compute_stages_in_process() {
    let f = Fixture::new();
    let out = f.out_dir("hdr");
    let v = f.bench_json(&[
        "--compare",
        "--steps",
        "200",
        "--hdr-out",
        out.to_str().unwrap(),
    ]);
    let services = &v["services"];
    let in_process = &v["in_process"];
    let steps = services["steps"].as_u64().unwrap();
    assert!(steps >= 200, "{services}");
    assert_eq!(services["mode"], "lockstep");
    assert_eq!(services["wait"], "events");
    assert_eq!(services["controller"], "ac3mpc");
    assert!(services["rate_hz"].is_null());
    for stage in common::STAGE_NAMES {
        assert!(count(services, stage) > 0, "services {stage}: {services}");
        for key in ["p50_us", "p90_us", "p99_us", "p999_us", "max_us"] {
            assert!(
                services["stages"][stage][key].as_f64().unwrap() > 0.0,
                "{stage} {key}"
            );
        }
    }
    // Every lockstep step has every stage (ac3mpc: the agent answers every state).
    assert_eq!(count(services, "e2e"), steps, "{services}");
    assert_eq!(services["deadline_misses"], 0);
    assert_eq!(services["fallbacks"]["safe_stop"], 0);

    assert!(in_process["steps"].as_u64().unwrap() >= 200);
    assert_eq!(in_process["wait"], "none");
    for stage in ["agent_compute", "mpc_solve", "e2e"] {
        assert_eq!(
            count(in_process, stage),
            in_process["steps"].as_u64().unwrap(),
            "in-process {stage}: {in_process}"
        );
    }
    for stage in HOPS {
        assert!(in_process["stages"].get(stage).is_none(), "{stage}");
    }
    assert!(v["ratios"]["e2e_p50"].as_f64().unwrap() > 0.0, "{v}");
    assert!(v["ratios"]["e2e_p999"].as_f64().unwrap() > 0.0, "{v}");

    // Outputs: the JSON summaries and one interval log per stage, one interval per episode.
    let written: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(written, v);
    let episodes = services["episodes"].as_u64().unwrap() as usize;
    for stage in common::STAGE_NAMES {
        let log = out.join("services").join(format!("{stage}.hlog"));
        let lines = intervals(&log);
        assert_eq!(lines.len(), episodes, "{}", log.display());
        assert!(
            lines
                .iter()
                .all(|l| l.split(',').nth(3).unwrap().starts_with("HIST"))
        );
    }
    assert!(out.join("in_process/e2e.hlog").is_file());
    assert!(!out.join("in_process/plant_to_agent.hlog").exists());
    f.assert_clean();
}

#[test]
fn realtime_runs_tick_at_the_rate_and_correct_for_coordinated_omission() {
    let f = Fixture::new();
    let out = f.out_dir("rt");
    let v = f.bench_json(&[
        "--mode",
        "realtime",
        "--rate-hz",
        "50",
        "--steps",
        "100",
        "--hdr-out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(v["mode"], "realtime");
    assert_eq!(v["rate_hz"], 50.0);
    assert!(v["steps"].as_u64().unwrap() >= 100, "{v}");
    assert!(count(&v, "e2e") > 0, "{v}");
    assert!(count(&v, "tick_interval") > 0, "{v}");
    // The shipped budgets (e2e 80 ms) do not fit a 20 ms tick: scaled to 90 % of it.
    assert_eq!(v["budgets_us"]["e2e"], 18_000, "{v}");
    assert_eq!(v["coordinated_omission"]["method"], "record_correct");
    assert_eq!(v["coordinated_omission"]["expected_interval_us"], 20_000.0);
    assert_os_probe(&v, 10_000.0);
    let lines = intervals(&out.join("os_wakeup.hlog"));
    assert_eq!(lines.len() as u64, v["episodes"].as_u64().unwrap());
    f.assert_clean();

    // Without the probe: no os_wakeup stage, no attribution.
    let v = f.bench_json(&[
        "--mode",
        "realtime",
        "--rate-hz",
        "50",
        "--steps",
        "30",
        "--no-os-probe",
    ]);
    assert!(v["stages"].get("os_wakeup").is_none(), "{v}");
    assert!(v["os_probe"].is_null(), "{v}");
    assert!(v["deadline_misses_during_os_stalls"].is_null(), "{v}");
    f.assert_clean();

    let v = f.bench_json(&[
        "--in-process",
        "--mode",
        "realtime",
        "--rate-hz",
        "100",
        "--steps",
        "50",
    ]);
    assert_eq!(v["rate_hz"], 100.0);
    assert!(count(&v, "e2e") >= 50, "{v}");
    assert!(count(&v, "tick_interval") > 0, "{v}");
    assert_os_probe(&v, 5_000.0);
}

/// The OS probe ran on at least one CPU, woke (a positive count), and attributed no more
/// deadline misses to OS stalls than there were (counts, not timing).
fn assert_os_probe(v: &serde_json::Value, stall_threshold_us: f64) {
    assert!(count(v, "os_wakeup") > 0, "{v}");
    let probe = &v["os_probe"];
    assert_eq!(probe["period_us"], 1000.0, "{v}");
    assert_eq!(probe["stall_threshold_us"], stall_threshold_us, "{v}");
    assert!(!probe["cpus"].as_array().unwrap().is_empty(), "{v}");
    assert_eq!(probe["wakeups"], v["stages"]["os_wakeup"]["count"]);
    let misses = v["deadline_misses"].as_u64().unwrap();
    let during = v["deadline_misses_during_os_stalls"].as_u64().unwrap();
    assert!(during <= misses, "{v}");
    assert_eq!(probe["deadline_misses_with_window"], misses, "{v}");
    assert!(probe["stalls"].as_u64().is_some(), "{v}");
}

#[test]
fn the_mpc_controller_has_no_agent_stages() {
    let f = Fixture::new();
    let v = f.bench_json(&["--controller", "mpc", "--steps", "50", "--wait", "hybrid"]);
    assert_eq!(v["wait"], "hybrid");
    for stage in ["mpc_solve", "mpc_to_plant", "e2e"] {
        assert!(count(&v, stage) > 0, "{stage}: {v}");
    }
    for stage in ["plant_to_agent", "agent_compute", "agent_to_mpc"] {
        assert!(v["stages"].get(stage).is_none(), "{stage}: {v}");
    }
    f.assert_clean();
}

#[test]
fn bad_arguments_and_configs_exit_2_with_one_line() {
    let f = Fixture::new();
    let cases: &[&[&str]] = &[
        &["--steps", "0"],
        &["--rate-hz", "100"],
        &["--mode", "realtime", "--rate-hz", "0"],
        &["--mode", "realtime", "--rate-hz", "nan"],
        &["--mode", "fast"],
        &["--wait", "busy"],
        &["--scenario", "T9_X"],
        &["--controller", "pid"],
        &["--in-process", "--compare"],
        &["--in-process", "--wait", "spin"],
        &["--os-stall-us", "5000"],
        &["--mode", "realtime", "--os-probe-period-us", "10"],
        &["--mode", "realtime", "--os-stall-us", "0"],
        &["--mode", "realtime", "--os-probe-priority", "100"],
        &[
            "--mode",
            "realtime",
            "--no-os-probe",
            "--os-stall-us",
            "5000",
        ],
        &[
            "--controller",
            "ac3mpc",
            "--checkpoint",
            "/nonexistent.safetensors",
        ],
    ];
    for args in cases {
        let out = f.bench(args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {stderr}");
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
        assert!(out.stdout.is_empty(), "{args:?}");
    }
    // Our own errors are one line naming the problem.
    let out = f.bench(&["--steps", "10", "--scenario", "T9_X"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(stderr.lines().count(), 1, "{stderr}");
    assert!(
        stderr.starts_with("ac3: error: unknown scenario `T9_X`"),
        "{stderr}"
    );

    // A bad real-time OS setting names file, field and bound.
    let services = f.dir.path().join("services.toml");
    let text = std::fs::read_to_string(&services).unwrap();
    let bad = text.replacen("sched_fifo_priority = 0", "sched_fifo_priority = 120", 1);
    std::fs::write(&services, bad).unwrap();
    let out = f.bench(&["--steps", "10"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert_eq!(stderr.lines().count(), 1, "{stderr}");
    assert!(
        stderr.contains("services.toml: realtime_os.plant.sched_fifo_priority = 120 is out of range: must be in [0, 99]"),
        "{stderr}"
    );
}

#[test]
fn recording_and_the_in_process_step_do_not_allocate() {
    let mut h = StageHistograms::new();
    let command = IpcCommand {
        agent_state_hop: Hop {
            publish_ns: 1_000,
            receive_ns: 2_000,
        },
        mpc_state_hop: Hop {
            publish_ns: 1_000,
            receive_ns: 2_500,
        },
        action_hop: Hop {
            publish_ns: 3_000,
            receive_ns: 4_000,
        },
        hop: Hop {
            publish_ns: 9_000,
            receive_ns: 10_000,
        },
        ..Default::default()
    };
    let before = allocations();
    for i in 0..1000u64 {
        h.record_command(&command);
        h.record(Stage::EndToEnd, 1 + i * 997);
        h.record_tick(std::time::Instant::now());
    }
    assert_eq!(allocations() - before, 0, "recording allocated");
    assert_eq!(h.stage(Stage::AgentToMpc).len(), 1000);

    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    let setup = Setup::load(&dir).unwrap();
    let scenario = setup.scenarios.get("T3_V").unwrap();
    for kind in ControllerKind::ALL {
        let checkpoint = kind.uses_agent().then(|| {
            ac3mpc::config::checkpoints_dir(None)
                .join(kind.name())
                .join("final.safetensors")
        });
        let mut step =
            TimedStep::new(&setup, kind, checkpoint.as_deref(), Timing::Lockstep).unwrap();
        let mut episode = setup.episode(scenario).unwrap();
        step.reset();
        for _ in 0..20 {
            step.step(&mut episode);
        }
        let before = allocations();
        for _ in 0..50 {
            let t = step.step(&mut episode);
            h.record(Stage::EndToEnd, t.e2e_ns);
        }
        // The whole step, MPC feedback included (docs/mpc.md: no allocation in clarabel's
        // solve either), allocates nothing.
        let n = allocations() - before;
        assert_eq!(n, 0, "{kind}: {n} allocations in 50 steps");
    }
}
