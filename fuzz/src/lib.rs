//! Entry points of the cargo-fuzz targets. Each one feeds its input to a parser or validator of
//! ac3mpc and panics only if that code panics or breaks its error contract (an error that does
//! not name the file, or spans several lines). `tests/fuzz_inputs.rs` in the main crate checks
//! the same properties with proptest on every `cargo test`.
//!
//! Inputs are used two ways, so that the fuzzer reaches deep code without a seed corpus: as raw
//! text/bytes, and as a patch (offset + bytes) spliced into a shipped config or a real
//! checkpoint built at start-up.

use std::path::Path;
use std::sync::OnceLock;

use ac3mpc::config::{ConfigError, Format, parse_str};
use ac3mpc::control::ControllerSettings;
use ac3mpc::eval::scenario::ScenarioFile;
use ac3mpc::ipc::messages::{
    AgentAction, AgentReport, Command, EpisodeControl, Message, MpcPlan, MpcReport, PlantState,
    RunSummary,
};
use ac3mpc::ipc::{InstanceName, SeqTracker};
use ac3mpc::mpc::MpcSettings;
use ac3mpc::plant::VehicleParams;
use ac3mpc::plant::config::PlantConfig;
use ac3mpc::plant::terrain::TerrainCatalog;
use ac3mpc::reference::SpeedProfile;
use ac3mpc::rl::checkpoint::Checkpoint;
use ac3mpc::rl::config::PpoFile;
use ac3mpc::rl::pendulum::Pendulum;
use ac3mpc::rl::trainer::Trainer;

/// The shipped config files, as the seeds of splicing.
const CONFIGS: [(&str, &str); 7] = [
    ("vehicle.toml", include_str!("../../configs/vehicle.toml")),
    ("plant.toml", include_str!("../../configs/plant.toml")),
    ("terrains.toml", include_str!("../../configs/terrains.toml")),
    ("mpc.toml", include_str!("../../configs/mpc.toml")),
    ("ppo.toml", include_str!("../../configs/ppo.toml")),
    ("controllers.toml", include_str!("../../configs/controllers.toml")),
    ("scenarios.toml", include_str!("../../configs/scenarios.toml")),
];

fn assert_names_file(e: &ConfigError, label: &Path) {
    let msg = e.to_string();
    assert!(
        msg.starts_with(&format!("{}: ", label.display())),
        "error does not name the file: {msg}"
    );
    assert!(!msg.contains('\n'), "error is not one line: {msg:?}");
}

/// `data[..4]` (little endian) as an offset into `len + 1` positions, and the rest.
fn splice_point(data: &[u8], len: usize) -> Option<(usize, &[u8])> {
    let head: [u8; 4] = data.get(..4)?.try_into().ok()?;
    Some((u32::from_le_bytes(head) as usize % (len + 1), &data[4..]))
}

/// Replaces `patch.len()` bytes of `base` at `at` (growing it if needed).
fn spliced(base: &[u8], at: usize, patch: &[u8]) -> Vec<u8> {
    let mut out = base.to_vec();
    let end = at + patch.len();
    if end > out.len() {
        out.resize(end, 0);
    }
    out[at..end].copy_from_slice(patch);
    out
}

fn parse_config(which: usize, text: &str) {
    let (name, _) = CONFIGS[which];
    let label = Path::new(name);
    let result: Result<(), ConfigError> = match which {
        0 => parse_str::<VehicleParams>(text, label, Format::Toml).map(drop),
        1 => parse_str::<PlantConfig>(text, label, Format::Toml).map(drop),
        2 => TerrainCatalog::parse(text, label).map(|catalog| {
            for preset in catalog.names() {
                let profile = catalog.get(preset).expect("validated preset builds");
                for d in [f64::NAN, -1.0, 0.0, 12.5, 1e12, f64::INFINITY] {
                    assert!(profile.height_m(d).is_finite(), "{preset}: height at {d}");
                    profile.patch_index(d);
                }
            }
        }),
        3 => parse_str::<MpcSettings>(text, label, Format::Toml).map(drop),
        4 => parse_str::<PpoFile>(text, label, Format::Toml).map(drop),
        5 => parse_str::<ControllerSettings>(text, label, Format::Toml).map(drop),
        _ => parse_str::<ScenarioFile>(text, label, Format::Toml).map(|file| {
            for spec in file.references.values() {
                let profile = spec
                    .to_profile(&ac3mpc::config::Check::new(label))
                    .expect("validated reference builds");
                exercise_profile(&profile);
            }
        }),
    };
    if let Err(e) = result {
        assert_names_file(&e, label);
    }
}

/// Byte 0 picks the config type; byte 1 picks raw text (even) or a splice into the shipped
/// file (odd); the rest is the text or `offset(4 bytes LE) ++ patch`.
pub fn config_parse(data: &[u8]) {
    let [selector, mode, rest @ ..] = data else {
        return;
    };
    let which = usize::from(*selector) % CONFIGS.len();
    if mode % 2 == 0 {
        if let Ok(text) = std::str::from_utf8(rest) {
            parse_config(which, text);
        }
    } else {
        let base = CONFIGS[which].1.as_bytes();
        if let Some((at, patch)) = splice_point(rest, base.len()) {
            let bytes = spliced(base, at, patch);
            parse_config(which, &String::from_utf8_lossy(&bytes));
        }
    }
}

fn exercise_profile(profile: &SpeedProfile) {
    let mut horizon = [0.0; 4];
    for d in [f64::NAN, f64::NEG_INFINITY, -1.0, 0.0, 3.3, 1e9, f64::INFINITY] {
        let v = profile.speed_at(d);
        assert!(v.is_finite(), "speed_at({d}) = {v}");
        profile.fill_horizon(d, 0.1, &mut horizon);
    }
}

/// The input as a `distance_m,speed_mps` CSV.
pub fn profile_csv(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let label = Path::new("profile.csv");
    match SpeedProfile::from_csv(text, label) {
        Ok(profile) => exercise_profile(&profile),
        Err(e) => assert_names_file(&e, label),
    }
}

fn real_checkpoint() -> &'static [u8] {
    static BYTES: OnceLock<Vec<u8>> = OnceLock::new();
    BYTES.get_or_init(|| {
        let text = include_str!("../../configs/ppo.toml");
        let label = Path::new("ppo.toml");
        let file: PpoFile = parse_str(text, label, Format::Toml).expect("shipped ppo.toml");
        let mut cfg = file.section(label, "pendulum").expect("pendulum").clone();
        cfg.n_envs = 1;
        cfg.policy.hidden_sizes = vec![4];
        cfg.normalize.observations = true;
        cfg.normalize.rewards = true;
        let trainer = Trainer::new("pendulum", &cfg, 7, vec![Pendulum::new()]).expect("trainer");
        trainer.checkpoint().expect("checkpoint").to_bytes().expect("bytes")
    })
}

fn load_checkpoint(bytes: &[u8]) {
    let label = "ck.safetensors";
    match Checkpoint::from_bytes(bytes, Path::new(label)) {
        Ok(ck) => {
            let _ = ck.policy();
        }
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.starts_with(&format!("{label}: ")), "{msg}");
            assert!(!msg.contains('\n'), "{msg:?}");
        }
    }
}

/// Byte 0 even: the rest as a checkpoint file; odd: `offset ++ patch` over a real checkpoint.
pub fn checkpoint_bytes(data: &[u8]) {
    let [mode, rest @ ..] = data else {
        return;
    };
    if mode % 2 == 0 {
        load_checkpoint(rest);
    } else {
        let base = real_checkpoint();
        if let Some((at, patch)) = splice_point(rest, base.len()) {
            load_checkpoint(&spliced(base, at, patch));
        }
    }
}

fn validate_as<T: Message + Copy>(bytes: &[u8]) {
    let Some(raw) = bytes.get(..std::mem::size_of::<T>()) else {
        return;
    };
    // SAFETY: the payloads are `#[repr(C)]` structs of u64/f64/u32/u8 scalars and arrays only,
    // for which every bit pattern is a valid value; `read_unaligned` copes with any alignment.
    let message: T = unsafe { std::ptr::read_unaligned(raw.as_ptr().cast::<T>()) };
    if let Err(e) = message.validate() {
        assert!(e.to_string().starts_with(&e.field().to_string()));
    }
}

/// The input as each message type, as an instance name, and as a `(episode, seq)` stream.
pub fn message_validate(data: &[u8]) {
    validate_as::<PlantState>(data);
    validate_as::<AgentAction>(data);
    validate_as::<MpcPlan>(data);
    validate_as::<Command>(data);
    validate_as::<EpisodeControl>(data);
    validate_as::<RunSummary>(data);
    validate_as::<MpcReport>(data);
    validate_as::<AgentReport>(data);
    if let Ok(name) = std::str::from_utf8(data) {
        if let Ok(n) = InstanceName::new(name) {
            assert_eq!(n.as_str(), name);
        }
    }
    let mut tracker = SeqTracker::new();
    for pair in data.chunks_exact(16) {
        let episode = u64::from_le_bytes(pair[..8].try_into().expect("8 bytes"));
        let seq = u64::from_le_bytes(pair[8..].try_into().expect("8 bytes"));
        tracker.observe(episode % 4, seq);
    }
    let _ = tracker.errors();
}
