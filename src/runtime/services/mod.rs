//! The three service loops ([`plant_loop`], [`mpc_loop`], [`agent_loop`]) and what they share:
//! command-line options, the loaded configs, the iceoryx2 node, the episode-control protocol and
//! waiting that stays responsive to the stop flag.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use iceoryx2::port::listener::ListenerWaitError;

use crate::config;
use crate::control;
use crate::episode::Setup;
use crate::eval::scenario::Scenario;
use crate::ipc::{
    self, EpisodeCommand, EpisodeControl, InstanceName, IpcError, IpcNode, IpcSettings, Message,
    Subscriber, TransferFailure, WaitMode, WaitSettings,
};

use crate::runtime::error::RuntimeError;
use crate::runtime::settings::{LoopMode, ServicesSettings};
use crate::runtime::supervision::signal::stop_requested;

pub mod agent_loop;
pub mod mpc_loop;
pub mod plant_loop;
pub mod report;

/// Environment variable naming the directory of iceoryx2's node, service and socket files
/// (default `/tmp/iceoryx2/`); every process of an instance must use the same one. The
/// systemd units set it to their `RuntimeDirectory=`, `/run/ac3mpc/iceoryx2`.
pub const IOX_ROOT_ENV: &str = "AC3_IOX_ROOT";

/// Longest a service blocks before it looks at its stop flag again.
pub const STOP_POLL: Duration = Duration::from_millis(50);

/// The command line every service binary takes.
#[derive(Debug, Clone, clap::Args)]
pub struct ServiceArgs {
    /// Directory of config files (default: $AC3_CONFIG_DIR, else ./configs, else /etc/ac3mpc,
    /// else <exe>/../share/ac3mpc/configs).
    #[arg(long, value_name = "DIR")]
    pub config: Option<PathBuf>,
    /// Instance name: services are named ac3/<instance>/... (default: services.toml `instance`).
    #[arg(long, value_name = "NAME")]
    pub instance: Option<InstanceName>,
    /// lockstep (simulated time) or realtime (wall clock) (default: services.toml `mode`).
    #[arg(long, value_name = "lockstep|realtime")]
    pub mode: Option<LoopMode>,
    /// How to wait for messages (default: services.toml `[wait] mode`).
    #[arg(long, value_name = "events|spin|hybrid")]
    pub wait: Option<WaitMode>,
    /// iceoryx2 resource prefix (default: iceoryx2's `iox2_`); every process of an instance
    /// must use the same one. Gives a run its own iceoryx2 domain (tests, isolation).
    #[arg(long, value_name = "PREFIX")]
    pub iox_prefix: Option<String>,
}

/// Resolved options of one service process.
#[derive(Debug, Clone)]
pub struct ServiceOptions {
    pub config_dir: PathBuf,
    pub instance: InstanceName,
    pub mode: LoopMode,
    pub wait: WaitSettings,
    pub iox_prefix: Option<String>,
    pub settings: ServicesSettings,
}

impl ServiceOptions {
    /// Loads `services.toml` from the config directory and applies the command-line overrides.
    pub fn resolve(args: &ServiceArgs) -> Result<Self, RuntimeError> {
        let config_dir = config::config_dir(args.config.as_deref());
        let file = config_dir.join("services.toml");
        let settings = ServicesSettings::load(&file)?;
        let instance = match &args.instance {
            Some(i) => i.clone(),
            None => InstanceName::new(&settings.instance).map_err(|e| {
                RuntimeError::ConfiguredInstance {
                    file,
                    source: Box::new(e),
                }
            })?,
        };
        let mut wait = settings.wait;
        if let Some(mode) = args.wait {
            wait.mode = mode;
        }
        Ok(Self {
            config_dir,
            instance,
            mode: args.mode.unwrap_or(settings.mode),
            wait,
            iox_prefix: args.iox_prefix.clone(),
            settings,
        })
    }

    /// Loads the control configs and checks `services.toml` against the control period.
    pub fn load_setup(&self) -> Result<Setup, RuntimeError> {
        let setup = Setup::load(&self.config_dir)?;
        self.settings.check_against_period(
            &self.config_dir.join("services.toml"),
            setup.control_period_s(),
        )?;
        // The longest silence of a healthy loop: a realtime tick, plus its end-to-end budget.
        crate::runtime::supervision::systemd::watchdog().allow_silence(
            self.settings.tick_period(setup.control_period_s()) + self.settings.budgets.e2e(),
        );
        if setup.mpc.horizon != ipc::MPC_HORIZON {
            return Err(RuntimeError::Config(
                config::Check::new(&self.config_dir.join("mpc.toml")).invalid(
                    "horizon",
                    format!(
                        "{} must equal the messages' horizon {} (MpcPlan is fixed-size)",
                        setup.mpc.horizon,
                        ipc::MPC_HORIZON
                    ),
                ),
            ));
        }
        Ok(setup)
    }

    /// The iceoryx2 settings of a node named `node_name`.
    pub fn ipc_settings(&self, node_name: &str) -> Result<IpcSettings, RuntimeError> {
        ipc::init_iceoryx2_logging();
        let mut settings = IpcSettings::new(self.instance.clone(), node_name);
        if let Some(root) = std::env::var_os(IOX_ROOT_ENV).filter(|v| !v.is_empty()) {
            settings = settings.with_root_dir(std::path::Path::new(&root))?;
        }
        Ok(match &self.iox_prefix {
            Some(prefix) => settings.with_resource_prefix(prefix)?,
            None => settings,
        })
    }

    /// How long the MPC or the agent holds an episode's first state for its Reset
    /// ([`awaits_reset`]): in lockstep the liveness timeout, which the plant waits for a
    /// command anyway; in realtime the end-to-end budget, after which the command would be
    /// late.
    pub fn reset_wait(&self) -> Duration {
        match self.mode {
            LoopMode::Lockstep => self.settings.fallback.lockstep_timeout(),
            LoopMode::Realtime => self.settings.budgets.e2e(),
        }
    }

    /// Opens this process's node (signal handling disabled, dead nodes cleaned).
    pub fn open_node(&self, node_name: &str) -> Result<IpcNode, RuntimeError> {
        Ok(IpcNode::open(&self.ipc_settings(node_name)?)?)
    }
}

/// One episode as configured by a Reset.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeSpec {
    pub episode_id: u64,
    pub controller: control::ControllerKind,
    pub seed: u64,
    pub scenario: String,
}

/// A decoded episode-control message.
#[derive(Debug, Clone, PartialEq)]
pub enum ControlEvent {
    Reset(EpisodeSpec),
    Start { episode_id: u64 },
    Stop { episode_id: u64 },
}

/// Decodes a validated control message.
pub fn decode_control(msg: &EpisodeControl) -> Option<ControlEvent> {
    let command = msg.episode_command().ok()?;
    Some(match command {
        EpisodeCommand::Reset => ControlEvent::Reset(EpisodeSpec {
            episode_id: msg.episode_id,
            controller: msg.controller_kind().ok()?,
            seed: msg.seed,
            scenario: msg.scenario_name().ok()?.to_string(),
        }),
        EpisodeCommand::Start => ControlEvent::Start {
            episode_id: msg.episode_id,
        },
        EpisodeCommand::Stop => ControlEvent::Stop {
            episode_id: msg.episode_id,
        },
    })
}

/// The scenario of a Reset with its seed applied, or a usage error naming the known ones.
pub fn scenario_for(setup: &Setup, spec: &EpisodeSpec) -> Result<Scenario, RuntimeError> {
    let mut scenario = scenario_named(setup, spec.controller, &spec.scenario, spec.seed)?;
    scenario.spec.seed = spec.seed;
    Ok(scenario)
}

/// The reserved scenario name of training episodes: `controllers.toml` `[training]` (terrain,
/// course, time limit) with a random smooth reference drawn from the episode's seed, the
/// episodes the in-process trainer uses.
pub const TRAINING_SCENARIO: &str = "training";

/// A scenario of `scenarios.toml`, or `controller`'s training episode of `seed` for
/// [`TRAINING_SCENARIO`] (its terrain drawn from the seed as the in-process env draws it); a
/// usage error naming the known ones otherwise.
pub fn scenario_named(
    setup: &Setup,
    controller: control::ControllerKind,
    name: &str,
    seed: u64,
) -> Result<Scenario, RuntimeError> {
    if name == TRAINING_SCENARIO {
        let t = &setup.controllers.training;
        return Ok(Scenario {
            spec: crate::eval::scenario::ScenarioSpec {
                name: TRAINING_SCENARIO.to_string(),
                terrain: setup
                    .controllers
                    .training_terrain_for(controller, seed)
                    .to_string(),
                reference: "random_smooth".to_string(),
                course_length_m: t.course_length_m,
                max_duration_s: t.max_duration_s,
                checkpoint: crate::eval::scenario::CheckpointStage::Final,
                seed,
            },
            profile: crate::reference::SpeedProfile::random_smooth(seed, &t.profile),
        });
    }
    setup.scenarios.get(name).cloned().ok_or_else(|| {
        RuntimeError::Usage(format!(
            "unknown scenario `{name}`; known: {}, {TRAINING_SCENARIO}",
            setup.scenarios.names().join(", ")
        ))
    })
}

/// Refuses a Reset whose episode id repeats one this process began (or goes back before
/// it; [`report::Reporter::repeated_by`]): prints why and finishes the current episode's
/// report. True when it refused; the caller then leaves its episode.
pub fn refused_as_repeat<const SOURCE: u32>(
    service: &str,
    spec: &EpisodeSpec,
    reporter: &mut report::Reporter<SOURCE>,
    faults: crate::ipc::InputFaults,
) -> Result<bool, RuntimeError> {
    let Some(last) = reporter.repeated_by(spec.episode_id) else {
        return Ok(false);
    };
    let repeated = Err::<(), _>(RuntimeError::RepeatedEpisode {
        episode_id: spec.episode_id,
        last,
    });
    served_or_refused(service, spec, repeated);
    reporter.finish(faults)?;
    Ok(true)
}

/// The episode a service prepared for a Reset, or `None` after printing why it refuses the
/// Reset (one line on stderr, naming the episode): a bad Reset from a client must not take a
/// long-lived service down, since a restart could not serve it either.
pub fn served_or_refused<T>(
    service: &str,
    spec: &EpisodeSpec,
    prepared: Result<T, RuntimeError>,
) -> Option<T> {
    match prepared {
        Ok(v) => Some(v),
        Err(e) => {
            tracing::warn!(
                "{service}: episode {} refused ({} {}): {e}",
                spec.episode_id,
                spec.scenario,
                spec.controller
            );
            None
        }
    }
}

/// Waits for a message until `deadline`, in slices of [`STOP_POLL`] so that a stop request is
/// seen promptly. `Ok(None)` on timeout or stop.
pub fn wait_or_stop<M: Message>(
    sub: &Subscriber<M>,
    deadline: Instant,
    stop: &AtomicBool,
) -> Result<Option<M>, RuntimeError> {
    wait_matching(sub, deadline, stop, |_| true)
}

/// [`wait_or_stop`] for the first message `accept` takes; the others (stale answers, other
/// episodes) are dropped.
pub fn wait_matching<M: Message>(
    sub: &Subscriber<M>,
    deadline: Instant,
    stop: &AtomicBool,
    mut accept: impl FnMut(&M) -> bool,
) -> Result<Option<M>, RuntimeError> {
    loop {
        if stop_requested(stop) {
            return Ok(None);
        }
        let now = Instant::now();
        if now >= deadline {
            return Ok(None);
        }
        // Every wait slice of the MPC and agent loops feeds the systemd watchdog (a time
        // compare unless a ping is due).
        crate::runtime::supervision::systemd::watchdog().keep_alive();
        let slice = (now + STOP_POLL).min(deadline);
        if let Some(msg) = interruptible(sub.wait_until(slice))? {
            if accept(&msg) {
                return Ok(Some(msg));
            }
        }
    }
}

/// A wait interrupted by a signal (EINTR) is a wake-up, not an error: the caller looks at its
/// stop flag and waits again.
pub fn interruptible<T>(result: Result<Option<T>, IpcError>) -> Result<Option<T>, IpcError> {
    match result {
        Err(IpcError::Transfer {
            failure: TransferFailure::Wait(ListenerWaitError::InterruptSignal),
            ..
        }) => Ok(None),
        other => other,
    }
}

/// Whether a controller service must wait for the Reset of `state`'s episode before it can
/// answer `state`: the episode's first state (FLAG_RESET) of an episode newer than
/// `last_reset`, the episode of the last Reset this process handled. Locally a Reset always
/// reaches the MPC and the agent before the plant can publish the episode's first state; across
/// `ac3-bridge` the two travel on different Zenoh keys (the state at real-time priority), and
/// the state may come first. Dropped, it would leave the plant waiting for a command until its
/// controller-loss hold. Later states of an episode follow a command of it, so they cannot
/// overtake its Reset; a restarted service meets the running episode at a later state and
/// learns its Reset from the topic's history, as before.
pub fn awaits_reset(state: &ipc::PlantState, last_reset: u64) -> bool {
    state.flags & ipc::PlantState::FLAG_RESET != 0
        && state.flags & ipc::PlantState::FLAG_TERMINAL == 0
        && state.episode_id > last_reset
}

/// Holds `state` for its Reset when it [`awaits_reset`] after `last_reset`: handles
/// episode-control messages as they arrive (`on_event`) until one is the Reset of `state`'s
/// episode, `wait` has passed ([`ServiceOptions::reset_wait`]) or a stop is requested.
/// Without the Reset the caller drops the state as before.
pub fn await_reset(
    sub: &Subscriber<EpisodeControl>,
    state: &ipc::PlantState,
    last_reset: u64,
    wait: Duration,
    stop: &AtomicBool,
    mut on_event: impl FnMut(ControlEvent) -> Result<(), RuntimeError>,
) -> Result<(), RuntimeError> {
    if !awaits_reset(state, last_reset) {
        return Ok(());
    }
    let deadline = Instant::now() + wait;
    while let Some(msg) = wait_or_stop(sub, deadline, stop)? {
        let Some(event) = decode_control(&msg) else {
            continue;
        };
        let awaited =
            matches!(&event, ControlEvent::Reset(spec) if spec.episode_id == state.episode_id);
        on_event(event)?;
        if awaited {
            break;
        }
    }
    Ok(())
}

/// Receives every pending control message published at or after `after_ns`
/// (CLOCK_MONOTONIC); older ones (the topic's history, replayed to a new subscriber) are
/// dropped.
pub fn drain_control_published_after(
    sub: &Subscriber<EpisodeControl>,
    after_ns: u64,
    mut on_event: impl FnMut(ControlEvent) -> Result<(), RuntimeError>,
) -> Result<(), RuntimeError> {
    while let Some(msg) = sub.try_receive()? {
        if msg.hop.publish_ns >= after_ns
            && let Some(event) = decode_control(&msg)
        {
            on_event(event)?;
        }
    }
    Ok(())
}

/// Receives every pending control message.
pub fn drain_control(
    sub: &Subscriber<EpisodeControl>,
    mut on_event: impl FnMut(ControlEvent) -> Result<(), RuntimeError>,
) -> Result<(), RuntimeError> {
    while let Some(msg) = sub.try_receive()? {
        if let Some(event) = decode_control(&msg) {
            on_event(event)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_messages_decode_to_events() {
        let msg = EpisodeControl::new(
            1,
            7,
            EpisodeCommand::Reset,
            ipc::ControllerKind::Ac3Mpc,
            42,
            "T3_V",
        )
        .unwrap();
        assert_eq!(
            decode_control(&msg),
            Some(ControlEvent::Reset(EpisodeSpec {
                episode_id: 7,
                controller: control::ControllerKind::Ac3Mpc,
                seed: 42,
                scenario: "T3_V".into(),
            }))
        );
        let mut bad = msg;
        bad.command = 0;
        assert_eq!(decode_control(&bad), None);
    }

    #[test]
    fn only_a_first_state_of_a_newer_episode_awaits_its_reset() {
        let state = |episode_id: u64, seq: u64, flags: u32| ipc::PlantState {
            episode_id,
            seq,
            flags,
            ..Default::default()
        };
        let first = ipc::PlantState::FLAG_RESET;
        assert!(awaits_reset(&state(3, 0, first), 2));
        assert!(awaits_reset(&state(1, 0, first), 0), "a fresh process");
        // Its Reset was handled, or a later one (a leftover of an older episode).
        assert!(!awaits_reset(&state(3, 0, first), 3));
        assert!(!awaits_reset(&state(2, 0, first), 3));
        // A later state: a restarted service meets the running episode there.
        assert!(!awaits_reset(&state(3, 7, 0), 0));
        let terminal = first | ipc::PlantState::FLAG_TERMINAL;
        assert!(!awaits_reset(&state(3, 0, terminal), 2));
    }

    #[test]
    fn mode_names_parse() {
        assert_eq!("lockstep".parse::<LoopMode>(), Ok(LoopMode::Lockstep));
        assert_eq!("realtime".parse::<LoopMode>(), Ok(LoopMode::Realtime));
        let e = "fast".parse::<LoopMode>().unwrap_err().to_string();
        assert_eq!(e, "unknown mode \"fast\": expected lockstep or realtime");
    }

    #[test]
    fn a_seed_override_changes_only_the_seed() {
        let setup = Setup::load(&PathBuf::from(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/configs"
        )))
        .unwrap();
        let spec = EpisodeSpec {
            episode_id: 1,
            controller: control::ControllerKind::Mpc,
            seed: 99,
            scenario: "T3_V".into(),
        };
        let s = scenario_for(&setup, &spec).unwrap();
        assert_eq!(s.spec.seed, 99);
        assert_eq!(s.spec.name, "T3_V");
        let unknown = EpisodeSpec {
            scenario: "nope".into(),
            ..spec
        };
        let e = scenario_for(&setup, &unknown).unwrap_err().to_string();
        assert!(e.starts_with("unknown scenario `nope`; known: T0_C"), "{e}");
        assert!(e.ends_with(", training"), "{e}");
    }

    #[test]
    fn the_training_scenario_is_the_training_envs_episode() {
        let setup = Setup::load(&PathBuf::from(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/configs"
        )))
        .unwrap();
        let t = &setup.controllers.training;
        let ac3 = control::ControllerKind::Ac3Mpc;
        let a = scenario_named(&setup, ac3, TRAINING_SCENARIO, 5).unwrap();
        assert_eq!(
            a.spec.terrain,
            setup.controllers.training_terrain_for(ac3, 5)
        );
        // The terrain is drawn from the seed as the in-process env draws it: over many seeds,
        // every training terrain of the controller appears (AC³MPC: T1 and its training_mix;
        // AC and AC²MPC: T1 only).
        for kind in control::ControllerKind::LEARNT {
            let drawn: std::collections::BTreeSet<String> = (0..200)
                .map(|seed| {
                    scenario_named(&setup, kind, TRAINING_SCENARIO, seed)
                        .unwrap()
                        .spec
                        .terrain
                })
                .collect();
            let mix = setup.controllers.training_mix(kind);
            let others: &[String] = if mix.other_terrain_fraction > 0.0 {
                &mix.other_terrains
            } else {
                &[]
            };
            let expected: std::collections::BTreeSet<String> =
                std::iter::once(&t.terrain).chain(others).cloned().collect();
            assert_eq!(drawn, expected, "{kind}");
        }
        assert_eq!(a.spec.course_length_m, t.course_length_m);
        assert_eq!(a.spec.max_duration_s, t.max_duration_s);
        assert_eq!(
            a.profile,
            crate::reference::SpeedProfile::random_smooth(5, &t.profile)
        );
        let b = scenario_named(&setup, ac3, TRAINING_SCENARIO, 6).unwrap();
        assert_ne!(a.profile, b.profile, "the reference is drawn from the seed");
        setup.episode(&a).unwrap();
    }
}
