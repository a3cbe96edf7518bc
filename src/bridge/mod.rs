//! `ac3-bridge`: the topics of one instance between this host's iceoryx2 domain and Zenoh, so
//! that the plant can run on one host and the controllers on another (HIL benches, a vehicle
//! and its compute unit).
//!
//! Each bridged topic is forwarded in one direction (`configs/bridge.toml`): exported from the
//! local domain to the Zenoh key expression `ac3/<instance>/<topic>`, or imported from it and
//! published locally. Payloads cross unchanged, in the layouts of `docs/messages.md`, tagged
//! with their type name; a sample from the network that is not exactly one valid message of
//! the topic's layout is dropped and counted ([`wire::decode`], [`counters`]). Zenoh's own
//! config file (endpoints, peer or client mode, scouting, TLS, access control) is named in
//! `bridge.toml`; the shipped one listens and connects on 127.0.0.1 only, without multicast
//! scouting.
//!
//! The forwarding needs the `bridge` cargo feature (zenoh); settings, the wire checks and the
//! counters are always built, so that they are tested by the default test run.

pub mod counters;
pub mod due;
pub mod error;
#[cfg(feature = "bridge")]
pub mod forward;
pub mod heartbeat;
pub mod settings;
pub mod wire;

pub use counters::{CountsSnapshot, TopicCounters};
pub use due::DuePredictor;
pub use error::BridgeError;
pub use heartbeat::{Heartbeat, first_stalled};
pub use settings::{BridgeSettings, Direction, ImportHandler, TopicDirections};
pub use wire::Refusal;

#[cfg(feature = "bridge")]
pub use run::run_bridge;

#[cfg(feature = "bridge")]
mod run {
    use std::path::Path;
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::mpsc;
    use std::time::{Duration, Instant};

    use zenoh::Wait;

    use super::error::BridgeError;
    use super::forward::{self, Forwarding, TopicThread};
    use super::heartbeat::first_stalled;
    use super::settings::BridgeSettings;
    use crate::config::ConfigError;
    use crate::runtime::error::RuntimeError;
    use crate::runtime::services::{STOP_POLL, ServiceOptions};
    use crate::runtime::supervision::{signal, systemd};

    /// Runs the bridge of `options.instance` with the settings file `settings_path` until
    /// SIGINT/SIGTERM, then prints its counters (one line per topic) on stderr.
    pub fn run_bridge(options: &ServiceOptions, settings_path: &Path) -> Result<(), RuntimeError> {
        let settings = BridgeSettings::load(settings_path)?;
        let zenoh_path = settings.zenoh_config_path(settings_path);
        let config = zenoh::Config::from_file(&zenoh_path).map_err(|e| ConfigError::Invalid {
            file: zenoh_path.clone(),
            field: "(zenoh config)".into(),
            message: e
                .to_string()
                .split_whitespace()
                .collect::<Vec<_>>()
                .join(" "),
        })?;
        let stop = signal::stop_flag()?;
        let session = zenoh::open(config)
            .wait()
            .map_err(|source| BridgeError::Session { source })?;
        let forwarding = Forwarding {
            options: options.clone(),
            session: session.clone(),
            quit: Arc::new(AtomicBool::new(false)),
            match_timeout: Duration::from_secs_f64(settings.match_timeout_s),
            import_handler: settings.import_handler,
            export_spin: Duration::from_micros(settings.export_spin_us),
            export_window_half: Duration::from_micros(settings.export_spin_window_us),
        };
        let topics = settings.topics.bridged();
        let (ready_tx, ready_rx) = mpsc::channel();
        let mut threads: Vec<TopicThread> = Vec::new();
        let mut result = Ok(());
        for &(topic, direction) in &topics {
            match forward::spawn(&forwarding, topic, direction, ready_tx.clone()) {
                Ok(t) => threads.push(t),
                Err(e) => {
                    result = Err(e);
                    break;
                }
            }
        }
        if result.is_ok() {
            result = supervise(&forwarding, &threads, &settings, stop, &ready_rx);
        }
        forwarding.quit.store(true, Ordering::Relaxed);
        for t in threads {
            let counters = t.counters.clone();
            match t.handle.join() {
                Ok(Ok(())) => {}
                Ok(Err(e)) => {
                    if result.is_ok() {
                        result = Err(e);
                    }
                }
                Err(_) => {
                    if result.is_ok() {
                        result = Err(BridgeError::ThreadPanicked {
                            topic: counters.topic.suffix(),
                        }
                        .into());
                    }
                }
            }
            eprintln!("ac3-bridge: {counters}");
        }
        let _ = session.close().wait();
        result
    }

    /// Waits until every thread is ready, tells systemd, then watches the threads and the
    /// stop flag, printing the counters every `report_interval_s`.
    fn supervise(
        f: &Forwarding,
        threads: &[TopicThread],
        settings: &BridgeSettings,
        stop: &'static AtomicBool,
        ready: &mpsc::Receiver<forward::ReadySignal>,
    ) -> Result<(), RuntimeError> {
        let mut waiting = threads.len();
        while waiting > 0 {
            if signal::stop_requested(stop) {
                return Ok(());
            }
            if ready.recv_timeout(STOP_POLL).is_ok() {
                waiting -= 1;
            }
            if threads.iter().any(|t| t.handle.is_finished()) {
                return Ok(());
            }
        }
        let list = threads
            .iter()
            .map(|t| format!("{} {}", t.counters.topic, t.counters.direction.as_str()))
            .collect::<Vec<_>>()
            .join(", ");
        let status = format!("instance {}: {list}", f.options.instance);
        eprintln!("ac3-bridge: ready: {status}");
        systemd::service_ready("ac3-bridge", &status)?;
        let dog = systemd::watchdog();
        let interval = (settings.report_interval_s > 0.0)
            .then(|| Duration::from_secs_f64(settings.report_interval_s));
        let mut next_report = interval.map(|d| Instant::now() + d);
        let stall_limit = Duration::from_secs_f64(settings.thread_stall_limit_s);
        let mut stalled = None;
        loop {
            // The keep-alive says every forwarding thread is alive, not only this one.
            let now = Instant::now();
            let beats = threads.iter().map(|t| {
                let name = (t.counters.topic, t.counters.direction.as_str());
                (name, &*t.heartbeat)
            });
            match first_stalled(beats, now, stall_limit) {
                None => {
                    if let Some((topic, direction)) = stalled.take() {
                        eprintln!("ac3-bridge: {topic} {direction}: forwarding thread alive again");
                    }
                    dog.keep_alive();
                }
                Some((name, silence)) => {
                    if stalled.is_none() {
                        let (topic, direction) = name;
                        eprintln!(
                            "ac3-bridge: {topic} {direction}: forwarding thread silent for {:.1} s (thread_stall_limit_s = {}): \
                             the watchdog keep-alive is withheld",
                            silence.as_secs_f64(),
                            settings.thread_stall_limit_s
                        );
                    }
                    stalled = Some(name);
                }
            }
            if signal::stop_requested(stop) {
                systemd::notify_or_warn("ac3-bridge", "STOPPING", systemd::notify_stopping());
                return Ok(());
            }
            if threads.iter().any(|t| t.handle.is_finished()) {
                // The thread's error is collected when it is joined.
                return Ok(());
            }
            if let (Some(at), Some(every)) = (next_report, interval)
                && Instant::now() >= at
            {
                for t in threads {
                    eprintln!("ac3-bridge: {}", t.counters);
                }
                next_report = Some(at + every);
            }
            std::thread::sleep(STOP_POLL);
        }
    }
}
