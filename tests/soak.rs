//! `ac3 soak` on the real services: a short soak samples the RSS of all three services and
//! passes; bad arguments exit 2 without starting anything.
//!
//! Each test uses its own instance name, its own iceoryx2 resource prefix (a private domain)
//! and a copy of the shipped configs with 20 m courses, realtime at 20 Hz. No timing
//! assertions: only counts, the verdict and the files.

mod common;
use std::path::Path;
use std::process::{Command, Output};
use std::sync::atomic::{AtomicU64, Ordering};

const AC3: &str = env!("CARGO_BIN_EXE_ac3");
const SERVICES: [&str; 3] = ["ac3-plant", "ac3-mpc", "ac3-agent"];

/// A private config directory, instance name and iceoryx2 domain.
struct Fixture {
    dir: tempfile::TempDir,
    instance: String,
    prefix: String,
}

impl Fixture {
    fn new(tag: &str) -> Self {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let pid = std::process::id();
        let dir = common::shipped_config_copy();
        common::short_courses(dir.path());
        common::realtime_at_20_hz(dir.path());
        Self {
            dir,
            instance: format!("{tag}-{pid}-{n}"),
            prefix: format!("ac3k{pid}x{n}_"),
        }
    }

    fn config(&self) -> &Path {
        self.dir.path()
    }

    /// `ac3 soak` with this fixture's config, instance and domain, plus `extra`.
    fn soak(&self, extra: &[&str]) -> Output {
        Command::new(AC3)
            .arg("--config")
            .arg(self.config())
            .args(["soak", "--instance", &self.instance])
            .args(["--iox-prefix", &self.prefix])
            .args(extra)
            .env("RAYON_NUM_THREADS", "1")
            .output()
            .unwrap()
    }

    /// Removes iceoryx2's persistent node counter of this private domain, then checks that
    /// nothing else of the domain is left.
    fn assert_clean(&self) {
        common::assert_domain_clean(&self.prefix);
    }
}

fn report(out: &Output) -> serde_json::Value {
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    serde_json::from_str(stdout.trim())
        .unwrap_or_else(|e| panic!("not one JSON object ({e}): {stdout}\nstderr: {stderr}"))
}

/// The CSV's rows per service, after checking its header and that times are in order.
fn csv_rows(path: &Path) -> Vec<(String, usize)> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("time_s,service,rss_kib"));
    let mut last_time = 0.0;
    let mut rows = Vec::new();
    for line in lines {
        let fields: Vec<&str> = line.split(',').collect();
        assert_eq!(fields.len(), 3, "{line}");
        let time_s: f64 = fields[0].parse().unwrap();
        assert!(time_s >= last_time, "{line}");
        last_time = time_s;
        let rss_kib: u64 = fields[2].parse().unwrap();
        assert!(rss_kib > 0, "{line}");
        rows.push(fields[1].to_string());
    }
    SERVICES
        .iter()
        .map(|s| (s.to_string(), rows.iter().filter(|r| r == s).count()))
        .collect()
}

#[test]
fn a_short_soak_samples_every_service_and_passes() {
    let f = Fixture::new("soak");
    let csv = f.dir.path().join("rss.csv");
    let out = f.soak(&[
        "--duration-s",
        "4",
        "--warmup-s",
        "1",
        "--sample-every-s",
        "0.5",
        "--controller",
        "ac3mpc",
        "--json",
        "--out",
        csv.to_str().unwrap(),
        // A few seconds cannot judge flatness (the first episode still touches new pages):
        // this test checks the mechanics, the long soak the 1 MiB criterion.
        "--max-rss-growth-kib",
        "65536",
    ]);
    let v = report(&out);
    assert!(
        out.status.success(),
        "{v}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(v["passed"], true, "{v}");
    assert_eq!(v["mode"], "realtime");
    assert_eq!(v["controller"], "ac3mpc");
    assert_eq!(v["rate_hz"], 20.0);
    assert_eq!(v["max_rss_growth_kib"], 65536);
    assert!(v["episodes"].as_u64().unwrap() >= 1, "{v}");
    assert!(v["steps"].as_u64().unwrap() > 0, "{v}");
    assert_eq!(v["deadline_misses"], 0, "{v}");
    assert_eq!(v["incomplete_episodes"], 0, "{v}");
    assert!(v["stages"]["e2e"]["count"].as_u64().unwrap() > 0, "{v}");
    for service in SERVICES {
        let r = &v["rss_kib"][service];
        assert!(
            r["after_warmup_kib"].as_u64().unwrap() > 0,
            "{service}: {v}"
        );
        assert!(r["end_kib"].as_u64().unwrap() > 0, "{service}: {v}");
        assert!(
            r["max_kib"].as_u64() >= r["end_kib"].as_u64(),
            "{service}: {v}"
        );
        // A sample at start, after the warm-up and at the end, at least.
        assert!(r["samples"].as_u64().unwrap() >= 3, "{service}: {v}");
        assert!(
            r["growth_kib"].as_i64() <= r["peak_growth_kib"].as_i64(),
            "{service}: {v}"
        );
    }
    for (service, rows) in csv_rows(&csv) {
        assert_eq!(
            rows as u64,
            v["rss_kib"][&service]["samples"].as_u64().unwrap(),
            "{service}"
        );
    }
    f.assert_clean();
}

#[test]
fn deadline_misses_fail_the_soak_with_1_and_the_report_is_still_printed() {
    let f = Fixture::new("soakmiss");
    // A 1 µs end-to-end budget cannot be met (the command needs an MPC step): every step is
    // a deadline miss, and 5 in a row end each episode in a safe stop.
    let services = f.config().join("services.toml");
    let text = std::fs::read_to_string(&services).unwrap();
    std::fs::write(&services, text.replace("e2e_us = 40000 ", "e2e_us = 1 ")).unwrap();
    // --rate-hz runs the services on a private copy of the config directory.
    let out = f.soak(&[
        "--duration-s",
        "2",
        "--warmup-s",
        "0",
        "--sample-every-s",
        "1",
        "--controller",
        "mpc",
        "--rate-hz",
        "24",
        "--json",
    ]);
    let v = report(&out);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{v}\n{stderr}");
    assert!(stderr.contains("deadline misses"), "{stderr}");
    assert_eq!(v["passed"], false, "{v}");
    assert_eq!(v["rate_hz"], 24.0, "{v}");
    assert_eq!(v["controller"], "mpc");
    assert!(v["deadline_misses"].as_u64().unwrap() > 0, "{v}");
    assert!(v["fallbacks"]["safe_stop"].as_u64().unwrap() > 0, "{v}");
    assert!(v["incomplete_episodes"].as_u64().unwrap() > 0, "{v}");
    let failures = v["failures"].as_array().unwrap();
    assert!(
        failures
            .iter()
            .any(|m| m.as_str().unwrap().ends_with("deadline misses")),
        "{v}"
    );
    for service in SERVICES {
        assert!(
            v["rss_kib"][service]["samples"].as_u64().unwrap() >= 2,
            "{v}"
        );
    }
    f.assert_clean();
}

#[test]
fn bad_arguments_exit_2_with_one_line_naming_the_option() {
    let f = Fixture::new("soakbad");
    let cases: &[(&[&str], &str)] = &[
        (&["--duration-s", "0"], "--duration-s"),
        (&["--duration-s", "nan"], "--duration-s"),
        (&["--duration-s", "5", "--warmup-s", "5"], "--warmup-s"),
        (&["--duration-s", "5", "--warmup-s", "-1"], "--warmup-s"),
        (
            &["--duration-s", "5", "--sample-every-s", "0"],
            "--sample-every-s",
        ),
        (&["--duration-s", "5", "--rate-hz", "-3"], "--rate-hz"),
        // 50 Hz: a 20 ms tick cannot hold the 40 ms e2e budget.
        (&["--duration-s", "5", "--rate-hz", "50"], "budgets.e2e_us"),
        (
            &["--duration-s", "5", "--scenario", "T9"],
            "unknown scenario",
        ),
        (&["--duration-s", "5", "--controller", "pid"], "pid"),
        (
            &[
                "--duration-s",
                "5",
                "--checkpoint",
                "/nonexistent.safetensors",
            ],
            "checkpoint not found",
        ),
        (&[], "--duration-s"),
        (&["--duration-s", "5", "--max-rss-growth-kib", "-1"], "-1"),
    ];
    for (args, needle) in cases {
        let out = f.soak(args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {stderr}");
        assert!(stderr.contains(needle), "{args:?}: {stderr}");
        assert!(out.stdout.is_empty(), "{args:?}");
    }
    f.assert_clean();
}
