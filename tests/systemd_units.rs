//! The systemd deployment (`configs/systemd/`): the unit files carry the keys the services
//! rely on, `install.sh` installs (or with `--dry-run` only prints) into a private prefix and
//! refuses to run without the built binaries, and each service binary speaks the notify
//! protocol (READY=1, WATCHDOG=1, STOPPING=1) to a socket standing in for systemd.

use std::collections::BTreeMap;
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use ac3mpc::ipc::{InstanceName, IpcService, IpcSettings};

const SERVICES: [(&str, &str); 3] = [
    ("ac3-plant", env!("CARGO_BIN_EXE_ac3-plant")),
    ("ac3-mpc", env!("CARGO_BIN_EXE_ac3-mpc")),
    ("ac3-agent", env!("CARGO_BIN_EXE_ac3-agent")),
];

type Unit = BTreeMap<String, BTreeMap<String, Vec<String>>>;

fn systemd_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/systemd")
}

/// `section → key → values` of a unit file (comments skipped, repeated keys kept in order).
fn parse_unit(path: &Path) -> Unit {
    let text = std::fs::read_to_string(path).unwrap();
    let mut out = Unit::new();
    let mut section = String::new();
    for line in text.lines().map(str::trim) {
        if line.is_empty() || line.starts_with('#') || line.starts_with(';') {
            continue;
        }
        if let Some(name) = line.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
            section = name.to_string();
            continue;
        }
        let (key, value) = line
            .split_once('=')
            .unwrap_or_else(|| panic!("{}: not key=value: {line}", path.display()));
        assert!(
            !section.is_empty(),
            "{}: key outside a section",
            path.display()
        );
        out.entry(section.clone())
            .or_default()
            .entry(key.trim().to_string())
            .or_default()
            .push(value.trim().to_string());
    }
    out
}

fn one<'a>(unit: &'a Unit, section: &str, key: &str) -> &'a str {
    let values = unit
        .get(section)
        .and_then(|s| s.get(key))
        .unwrap_or_else(|| panic!("[{section}] {key}= missing"));
    assert_eq!(
        values.len(),
        1,
        "[{section}] {key}= set {} times",
        values.len()
    );
    &values[0]
}

#[test]
fn service_units_carry_the_required_keys() {
    for (bin, _) in SERVICES {
        let path = systemd_dir().join(format!("{bin}@.service"));
        let unit = parse_unit(&path);
        let label = path.display().to_string();
        assert_eq!(one(&unit, "Service", "Type"), "notify", "{label}");
        assert_eq!(one(&unit, "Service", "NotifyAccess"), "main", "{label}");
        assert_eq!(one(&unit, "Service", "WatchdogSec"), "2s", "{label}");
        assert_eq!(one(&unit, "Service", "Restart"), "on-failure", "{label}");
        assert_eq!(one(&unit, "Service", "RestartSec"), "1s", "{label}");
        assert_eq!(one(&unit, "Service", "RemoveIPC"), "no", "{label}");
        assert_eq!(one(&unit, "Service", "LimitMEMLOCK"), "infinity", "{label}");
        let exec = one(&unit, "Service", "ExecStart");
        let words: Vec<&str> = exec.split_whitespace().collect();
        assert_eq!(words[0], format!("/usr/local/bin/{bin}"), "{label}");
        let expected = [
            "--config",
            "/etc/ac3mpc",
            "--instance",
            "%i",
            "--mode",
            "realtime",
        ];
        assert_eq!(&words[1..7], &expected, "{label}: {exec}");
        assert_eq!(one(&unit, "Unit", "PartOf"), "ac3@%i.target", "{label}");
        assert_eq!(
            one(&unit, "Install", "WantedBy"),
            "ac3@%i.target",
            "{label}"
        );
        // Hardening (systemd-analyze security rates each unit 0.8 with these; see
        // docs/deployment.md): a dedicated user, the iceoryx2 root under the runtime
        // directory, a read-only system, and no exit status that disables restarts.
        for (key, value) in [
            ("User", "ac3mpc"),
            ("RuntimeDirectory", "ac3mpc/iceoryx2"),
            ("RuntimeDirectoryPreserve", "yes"),
            ("Environment", "AC3_IOX_ROOT=/run/ac3mpc/iceoryx2"),
            ("NoNewPrivileges", "yes"),
            ("ProtectSystem", "strict"),
            ("ProtectHome", "yes"),
            ("PrivateTmp", "yes"),
            ("PrivateNetwork", "yes"),
            ("MemoryDenyWriteExecute", "yes"),
            ("CapabilityBoundingSet", ""),
            ("LimitRTPRIO", "90"),
        ] {
            let values = unit.get("Service").and_then(|s| s.get(key));
            assert!(
                values.is_some_and(|v| v.iter().any(|x| x == value)),
                "{label}: {key}={value} missing ({values:?})"
            );
        }
        assert!(
            !unit["Service"].contains_key("RestartPreventExitStatus"),
            "{label}: an exit status must not disable restarts"
        );
        assert_eq!(one(&unit, "Unit", "StartLimitBurst"), "5", "{label}");
        // The real-time settings are there, commented out.
        let text = std::fs::read_to_string(&path).unwrap();
        for key in [
            "#CPUAffinity=",
            "#CPUSchedulingPolicy=fifo",
            "#CPUSchedulingPriority=",
        ] {
            assert!(
                text.lines().any(|l| l.starts_with(key)),
                "{label}: {key} missing"
            );
        }
    }
    let target = parse_unit(&systemd_dir().join("ac3@.target"));
    let wants: Vec<&str> = one(&target, "Unit", "Wants").split_whitespace().collect();
    assert_eq!(
        wants,
        [
            "ac3-plant@%i.service",
            "ac3-mpc@%i.service",
            "ac3-agent@%i.service"
        ]
    );
}

fn install(args: &[&str]) -> Output {
    Command::new("bash")
        .arg(systemd_dir().join("install.sh"))
        .args(args)
        .output()
        .unwrap()
}

fn fake_bin_dir() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for b in ["ac3", "ac3-plant", "ac3-mpc", "ac3-agent"] {
        let path = dir.path().join(b);
        std::fs::write(&path, "#!/bin/sh\n").unwrap();
        let mut perms = std::fs::metadata(&path).unwrap().permissions();
        std::os::unix::fs::PermissionsExt::set_mode(&mut perms, 0o755);
        std::fs::set_permissions(&path, perms).unwrap();
    }
    dir
}

fn str_of(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

#[test]
fn install_dry_run_prints_and_changes_nothing() {
    let bins = fake_bin_dir();
    let prefix = tempfile::tempdir().unwrap();
    let root = prefix.path().join("root");
    let out = install(&[
        "--dry-run",
        "--bin-dir",
        bins.path().to_str().unwrap(),
        "--prefix",
        root.to_str().unwrap(),
    ]);
    let stdout = str_of(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", str_of(&out.stderr));
    let plant = format!(
        "would run: install -m 0755 {}/ac3-plant {}/usr/local/bin/ac3-plant",
        bins.path().display(),
        root.display()
    );
    assert!(stdout.contains(&plant), "{stdout}");
    for unit in [
        "ac3-plant@.service",
        "ac3-mpc@.service",
        "ac3-agent@.service",
        "ac3@.target",
    ] {
        let line = format!("{}/etc/systemd/system/{unit}", root.display());
        assert!(stdout.contains(&line), "{unit}: {stdout}");
    }
    let services = format!("{}/etc/ac3mpc/services.toml", root.display());
    assert!(stdout.contains(&services), "{stdout}");
    assert!(!stdout.contains("would run: systemctl"), "{stdout}");
    assert!(stdout.contains("dry run: nothing was changed"), "{stdout}");
    assert!(!root.exists(), "a dry run created {}", root.display());
}

#[test]
fn install_into_a_prefix_places_every_file() {
    let bins = fake_bin_dir();
    let prefix = tempfile::tempdir().unwrap();
    let root = prefix.path();
    let out = install(&[
        "--bin-dir",
        bins.path().to_str().unwrap(),
        "--prefix",
        root.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}{}",
        str_of(&out.stdout),
        str_of(&out.stderr)
    );
    for file in [
        "usr/local/bin/ac3",
        "usr/local/bin/ac3-plant",
        "usr/local/bin/ac3-mpc",
        "usr/local/bin/ac3-agent",
        "etc/ac3mpc/services.toml",
        "etc/ac3mpc/mpc.toml",
        "etc/ac3mpc/zenoh-plant-tls.json5",
        "etc/ac3mpc/tls/make-certs.sh",
        "etc/systemd/system/ac3-plant@.service",
        "etc/systemd/system/ac3-mpc@.service",
        "etc/systemd/system/ac3-agent@.service",
        "etc/systemd/system/ac3@.target",
        "usr/local/share/doc/ac3mpc/deployment.md",
    ] {
        assert!(root.join(file).is_file(), "{file} not installed");
    }
    assert!(
        !root.join("etc/ac3mpc/systemd").exists(),
        "units copied as configs"
    );
    // The installed config directory is one the services accept.
    ac3mpc::episode::Setup::load(&root.join("etc/ac3mpc")).unwrap();
}

#[test]
fn install_refuses_without_the_built_binaries() {
    let empty = tempfile::tempdir().unwrap();
    let prefix = tempfile::tempdir().unwrap();
    let out = install(&[
        "--dry-run",
        "--bin-dir",
        empty.path().to_str().unwrap(),
        "--prefix",
        prefix.path().to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(1));
    let stderr = str_of(&out.stderr);
    assert!(
        stderr.contains("built binaries missing") && stderr.contains("ac3-plant"),
        "{stderr}"
    );
    assert!(stderr.contains("cargo build --release --bins"), "{stderr}");
    let bad = install(&["--frobnicate"]);
    assert_eq!(bad.status.code(), Some(2));
}

/// Waits for a datagram containing `needle`, collecting everything received.
fn wait_for(sock: &UnixDatagram, needle: &str, seen: &mut String, within: Duration) -> bool {
    let end = Instant::now() + within;
    let mut buf = [0u8; 512];
    while !seen.contains(needle) {
        if Instant::now() >= end {
            return false;
        }
        if let Ok(n) = sock.recv(&mut buf) {
            seen.push_str(&String::from_utf8_lossy(&buf[..n]));
            seen.push('\n');
        }
    }
    true
}

#[test]
fn each_service_reports_ready_watchdog_and_stopping() {
    let pid = std::process::id();
    let prefix = format!("ac3d{pid}_");
    let dir = tempfile::tempdir().unwrap();
    let configs = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    for (n, (name, exe)) in SERVICES.into_iter().enumerate() {
        let path = dir.path().join(format!("{name}.sock"));
        let sock = UnixDatagram::bind(&path).unwrap();
        sock.set_read_timeout(Some(Duration::from_millis(200)))
            .unwrap();
        let mut child = Command::new(exe)
            .arg("--config")
            .arg(&configs)
            .args(["--instance", &format!("sd-{pid}-{n}")])
            .args(["--iox-prefix", &prefix, "--mode", "realtime"])
            .env("NOTIFY_SOCKET", &path)
            .env("WATCHDOG_USEC", "2000000")
            .env_remove("WATCHDOG_PID")
            .env("RAYON_NUM_THREADS", "1")
            .spawn()
            .unwrap();
        let mut seen = String::new();
        let ready = wait_for(&sock, "READY=1", &mut seen, Duration::from_secs(60));
        let fed = ready && wait_for(&sock, "WATCHDOG=1", &mut seen, Duration::from_secs(30));
        // SAFETY: kill(2) on a child this test spawned and has not waited for.
        unsafe {
            libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
        }
        let stopping = wait_for(&sock, "STOPPING=1", &mut seen, Duration::from_secs(10));
        let status = child.wait().unwrap();
        assert!(ready, "{name}: no READY=1; received: {seen:?}");
        assert!(seen.contains("STATUS=waiting for"), "{name}: {seen:?}");
        assert!(fed, "{name}: no WATCHDOG=1; received: {seen:?}");
        assert!(stopping, "{name}: no STOPPING=1; received: {seen:?}");
        assert!(status.success(), "{name}: exit {status}");
    }
    let settings = IpcSettings::new(InstanceName::new("x").unwrap(), "ac3-test")
        .with_resource_prefix(&prefix)
        .unwrap();
    let config = settings.config.unwrap();
    // SAFETY: the domain is private to this test, whose processes have all exited.
    let _ = unsafe { iceoryx2::testing::remove_global_mgmt_segment::<IpcService>(&config) };
}
