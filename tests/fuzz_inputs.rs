//! Bad input never panics: every parser and validator of ac3mpc is fed arbitrary bytes, arbitrary
//! strings and structured-but-wrong inputs (the shipped configs with one mutation, a real
//! checkpoint truncated or bit-flipped, messages with NaN/Inf/huge fields). Each must return an
//! error that names the file or field, never panic; and a few properties must hold where the
//! input is certainly bad (a non-finite number in a config, a truncated checkpoint).
//!
//! The `fuzz/` crate runs the same entry points under cargo-fuzz for longer campaigns
//! (`docs/fuzzing.md`).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;

use ac3mpc::config::{ConfigError, Format, Validate, parse_str};
use ac3mpc::control::ControllerSettings;
use ac3mpc::episode::Setup;
use ac3mpc::eval::scenario::ScenarioFile;
use ac3mpc::ipc::messages::{
    AgentAction, Command as CommandMsg, ControllerKind, EpisodeCommand, EpisodeControl, Message,
    MessageError, MpcPlan, PlantState, RunStatus, RunSummary, scenario_name_bytes,
};
use ac3mpc::ipc::sequence::{MAX_EPISODE_AHEAD, MAX_SEQ_AHEAD, RESYNC_RUN};
use ac3mpc::ipc::{InstanceName, NameError, SeqEvent, SeqTracker};
use ac3mpc::mpc::{Mpc, MpcSettings, OcpKind};
use ac3mpc::plant::VehicleParams;
use ac3mpc::plant::config::PlantConfig;
use ac3mpc::plant::terrain::{TerrainCatalog, soils};
use ac3mpc::reference::SpeedProfile;
use ac3mpc::rl::checkpoint::Checkpoint;
use ac3mpc::rl::config::PpoFile;
use ac3mpc::rl::pendulum::Pendulum;
use ac3mpc::rl::trainer::Trainer;
use proptest::prelude::*;
use proptest::test_runner::RngSeed;
use serde::de::DeserializeOwned;

/// Cases per property (about 0.1 s for the whole file in release); `PROPTEST_CASES` overrides.
const CASES: u32 = 256;
/// Config mutations get more cases: seven file types share them.
const MUTATION_CASES: u32 = 2048;

/// A fixed seed so that the suite is reproducible; set `PROPTEST_RNG_SEED` (and
/// `PROPTEST_CASES`) for a different or longer campaign.
fn config(cases: u32) -> ProptestConfig {
    let mut c = ProptestConfig::default();
    if std::env::var_os("PROPTEST_CASES").is_none() {
        c.cases = cases;
    }
    if std::env::var_os("PROPTEST_RNG_SEED").is_none() {
        c.rng_seed = RngSeed::Fixed(0xac3);
    }
    // Failing inputs are printed (minimal, shrunk); no regression files next to the sources.
    c.failure_persistence = None;
    c
}

fn shipped(name: &str) -> String {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("configs")
        .join(name);
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The error of a parser must be one line that starts with the file label.
fn check_config_error(e: &ConfigError, label: &Path) -> Result<(), TestCaseError> {
    let msg = e.to_string();
    let prefix = format!("{}: ", label.display());
    prop_assert!(
        msg.starts_with(&prefix),
        "error does not name the file: {msg}"
    );
    prop_assert!(!msg.contains('\n'), "error is not one line: {msg:?}");
    prop_assert_eq!(e.file(), label);
    Ok(())
}

// ------------------------------------------------------------------------------ config mutation

/// Byte ranges of the numeric literals of a TOML text, outside comments and strings.
fn number_spans(text: &str) -> Vec<(usize, usize)> {
    let b = text.as_bytes();
    let ident = |c: u8| c.is_ascii_alphanumeric() || matches!(c, b'_' | b'-' | b'.' | b'+');
    let mut spans = Vec::new();
    let mut i = 0;
    while i < b.len() {
        match b[i] {
            q @ (b'"' | b'\'') => {
                i += 1;
                while i < b.len() && b[i] != q && b[i] != b'\n' {
                    i += if q == b'"' && b[i] == b'\\' { 2 } else { 1 };
                }
                i += 1;
            }
            b'#' => {
                while i < b.len() && b[i] != b'\n' {
                    i += 1;
                }
            }
            c if c.is_ascii_digit()
                || ((c == b'-' || c == b'+') && b.get(i + 1).is_some_and(u8::is_ascii_digit)) =>
            {
                let start = i;
                i += 1;
                while i < b.len() && ident(b[i]) {
                    i += 1;
                }
                spans.push((start, i));
            }
            c if c.is_ascii_alphabetic() || c == b'_' => {
                // bare keys, dotted table names, `true`: skip as a whole so `T2` is no number
                while i < b.len() && ident(b[i]) {
                    i += 1;
                }
            }
            _ => i += 1,
        }
    }
    spans
}

/// Content ranges of the basic (`"..."`) strings of a TOML text, outside comments.
fn string_spans(text: &str) -> Vec<(usize, usize)> {
    let b = text.as_bytes();
    let mut spans = Vec::new();
    let mut i = 0;
    while i < b.len() {
        match b[i] {
            b'#' => {
                while i < b.len() && b[i] != b'\n' {
                    i += 1;
                }
            }
            b'"' => {
                let start = i + 1;
                i += 1;
                while i < b.len() && b[i] != b'"' && b[i] != b'\n' {
                    i += if b[i] == b'\\' { 2 } else { 1 };
                }
                if i < b.len() && b[i] == b'"' {
                    spans.push((start, i));
                }
                i += 1;
            }
            _ => i += 1,
        }
    }
    spans
}

/// String contents a fuzzed string is replaced with: TOML escapes of control characters, quotes,
/// names of the files' own vocabulary.
fn string_content() -> impl Strategy<Value = String> {
    prop::collection::vec(
        prop::sample::select(
            &[
                "\\n",
                "\\t",
                "\\r\\n",
                "\\u001b[31m",
                "\\u0000",
                "\\\"",
                "\\\\",
                " ",
                "x",
                "rigid",
                "T3",
                "lete_sand",
                "table",
                "constant",
                "linear",
                "rti",
                "é",
                "🚜",
            ][..],
        ),
        0..6,
    )
    .prop_map(|parts| parts.concat())
}

/// Values a fuzzed number is replaced with: non-finite, huge, negative, tiny, wrong type.
const BAD_VALUES: &[&str] = &[
    "nan",
    "+nan",
    "-nan",
    "inf",
    "+inf",
    "-inf",
    "-1",
    "-0.0",
    "0",
    "1e308",
    "-1e308",
    "1.7976931348623157e308",
    "5e-324",
    "18446744073709551616",
    "-9223372036854775809",
    "9223372036854775807",
    "4294967296",
    "\"text\"",
    "[]",
    "{}",
    "true",
    "1979-05-27",
    "0x10",
    "1_000",
];

const NON_FINITE: &[&str] = &["nan", "+nan", "-nan", "inf", "+inf", "-inf"];

#[derive(Debug, Clone)]
enum Mutation {
    /// Replace the (n mod count)-th number with the text.
    ReplaceNumber(usize, String),
    DeleteLine(usize),
    InsertUnknownKey(usize),
    DuplicateLine(usize),
    Truncate(usize),
    InsertText(usize, String),
    /// Replace the contents of the (n mod count)-th string.
    ReplaceString(usize, String),
}

fn replacement() -> impl Strategy<Value = String> {
    prop_oneof![
        4 => prop::sample::select(BAD_VALUES).prop_map(String::from),
        1 => any::<f64>().prop_map(|v| format!("{v:e}")),
        1 => any::<i64>().prop_map(|v| v.to_string()),
        1 => "[a-z0-9\"\\[\\]{}., =-]{0,12}",
    ]
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        4 => (any::<usize>(), replacement()).prop_map(|(i, r)| Mutation::ReplaceNumber(i, r)),
        1 => any::<usize>().prop_map(Mutation::DeleteLine),
        1 => any::<usize>().prop_map(Mutation::InsertUnknownKey),
        1 => any::<usize>().prop_map(Mutation::DuplicateLine),
        1 => any::<usize>().prop_map(Mutation::Truncate),
        1 => (any::<usize>(), "\\PC{0,24}").prop_map(|(i, s)| Mutation::InsertText(i, s)),
        2 => (any::<usize>(), string_content()).prop_map(|(i, s)| Mutation::ReplaceString(i, s)),
    ]
}

/// Applies `m` to `text`; returns the mutated text and whether it is certainly invalid.
fn apply(text: &str, m: &Mutation) -> (String, bool) {
    let lines: Vec<&str> = text.lines().collect();
    let join = |ls: Vec<&str>| ls.join("\n") + "\n";
    match m {
        Mutation::ReplaceNumber(i, with) => {
            let spans = number_spans(text);
            let (a, b) = spans[i % spans.len()];
            let out = format!("{}{}{}", &text[..a], with, &text[b..]);
            (out, NON_FINITE.contains(&with.as_str()))
        }
        Mutation::DeleteLine(i) => {
            let mut ls = lines.clone();
            ls.remove(i % lines.len());
            (join(ls), false)
        }
        Mutation::InsertUnknownKey(i) => {
            let mut ls = lines.clone();
            ls.insert(i % (lines.len() + 1), "zzz_unknown_key = 1");
            (join(ls), true)
        }
        Mutation::DuplicateLine(i) => {
            let mut ls = lines.clone();
            let k = i % lines.len();
            ls.insert(k, lines[k]);
            (join(ls), false)
        }
        Mutation::Truncate(i) => {
            let mut cut = i % (text.len() + 1);
            while !text.is_char_boundary(cut) {
                cut -= 1;
            }
            (text[..cut].to_string(), false)
        }
        Mutation::ReplaceString(i, with) => {
            let spans = string_spans(text);
            if spans.is_empty() {
                return (text.to_string(), false);
            }
            let (a, b) = spans[i % spans.len()];
            (format!("{}{}{}", &text[..a], with, &text[b..]), false)
        }
        Mutation::InsertText(i, s) => {
            let mut at = i % (text.len() + 1);
            while !text.is_char_boundary(at) {
                at -= 1;
            }
            (format!("{}{}{}", &text[..at], s, &text[at..]), false)
        }
    }
}

/// A parser of one config file type that also exercises what it returns.
type Parser = fn(&str, &Path) -> Result<(), ConfigError>;

fn typed<T: DeserializeOwned + Validate>(text: &str, file: &Path) -> Result<T, ConfigError> {
    parse_str::<T>(text, file, Format::Toml)
}

fn parse_vehicle(t: &str, f: &Path) -> Result<(), ConfigError> {
    typed::<VehicleParams>(t, f).map(drop)
}
fn parse_plant(t: &str, f: &Path) -> Result<(), ConfigError> {
    typed::<PlantConfig>(t, f).map(drop)
}
fn parse_terrains(t: &str, f: &Path) -> Result<(), ConfigError> {
    let catalog = TerrainCatalog::parse(t, f)?;
    // A validated catalogue builds every preset, and heights are defined everywhere.
    for name in catalog.names() {
        let profile = catalog.get(name).expect("validated preset builds");
        for d in [f64::NAN, -1e300, 0.0, 7.3, 1e300, f64::INFINITY] {
            let h = profile.height_m(d);
            assert!(h.is_finite(), "{name}: height {h} at {d}");
            let _ = profile.patch_index(d);
        }
    }
    Ok(())
}
fn parse_mpc(t: &str, f: &Path) -> Result<(), ConfigError> {
    let settings = typed::<MpcSettings>(t, f)?;
    // Validated settings must build a controller or fail with an error, not a panic.
    let _ = Mpc::new(&settings, OcpKind::Cooperative);
    Ok(())
}
fn parse_ppo(t: &str, f: &Path) -> Result<(), ConfigError> {
    typed::<PpoFile>(t, f).map(drop)
}
fn parse_controllers(t: &str, f: &Path) -> Result<(), ConfigError> {
    typed::<ControllerSettings>(t, f).map(drop)
}
fn parse_scenarios(t: &str, f: &Path) -> Result<(), ConfigError> {
    let file = typed::<ScenarioFile>(t, f)?;
    for spec in file.references.values() {
        let profile = spec
            .to_profile(&ac3mpc::config::Check::new(f))
            .expect("validated reference builds");
        exercise_profile(&profile);
    }
    Ok(())
}

const CONFIG_FILES: &[(&str, Parser)] = &[
    ("vehicle.toml", parse_vehicle),
    ("plant.toml", parse_plant),
    ("terrains.toml", parse_terrains),
    ("mpc.toml", parse_mpc),
    ("ppo.toml", parse_ppo),
    ("controllers.toml", parse_controllers),
    ("scenarios.toml", parse_scenarios),
];

fn shipped_texts() -> &'static [String] {
    static TEXTS: OnceLock<Vec<String>> = OnceLock::new();
    TEXTS.get_or_init(|| CONFIG_FILES.iter().map(|(f, _)| shipped(f)).collect())
}

#[test]
fn shipped_configs_parse_and_have_numbers_to_mutate() {
    for ((name, parse), text) in CONFIG_FILES.iter().zip(shipped_texts()) {
        parse(text, Path::new(name)).unwrap_or_else(|e| panic!("{e}"));
        assert!(number_spans(text).len() >= 3, "{name}");
    }
    // The scanner skips comments, strings and identifiers.
    let spans = number_spans("a = 1 # 2\n[p.T2]\nb = \"3 m\"\nc = [-4.5e-3, +6]\n");
    let s = "a = 1 # 2\n[p.T2]\nb = \"3 m\"\nc = [-4.5e-3, +6]\n";
    let found: Vec<&str> = spans.iter().map(|&(a, b)| &s[a..b]).collect();
    assert_eq!(found, ["1", "-4.5e-3", "+6"]);
}

proptest! {
    #![proptest_config(config(MUTATION_CASES))]

    /// One mutation of a shipped config: no panic; errors name the file; a non-finite number or
    /// an unknown key is always rejected.
    #[test]
    fn mutated_configs_fail_cleanly(which in 0..CONFIG_FILES.len(), m in mutation()) {
        let (name, parse) = CONFIG_FILES[which];
        let label = PathBuf::from(format!("configs/{name}"));
        let (text, certainly_bad) = apply(&shipped_texts()[which], &m);
        match parse(&text, &label) {
            Ok(()) => prop_assert!(!certainly_bad, "{name} accepted {m:?}:\n{text}"),
            Err(e) => check_config_error(&e, &label)?,
        }
    }

    /// Two mutations at once, so that errors past the first field are reached too.
    #[test]
    fn doubly_mutated_configs_fail_cleanly(
        which in 0..CONFIG_FILES.len(), m1 in mutation(), m2 in mutation()
    ) {
        let (name, parse) = CONFIG_FILES[which];
        let label = PathBuf::from(name);
        let (once, _) = apply(&shipped_texts()[which], &m1);
        if number_spans(&once).is_empty() {
            return Ok(());
        }
        let (text, _) = apply(&once, &m2);
        if let Err(e) = parse(&text, &label) {
            check_config_error(&e, &label)?;
        }
    }

    /// Arbitrary text into every config parser.
    #[test]
    fn arbitrary_text_fails_cleanly(which in 0..CONFIG_FILES.len(), text in "\\PC{0,200}") {
        let (name, parse) = CONFIG_FILES[which];
        let label = PathBuf::from(name);
        if let Err(e) = parse(&text, &label) {
            check_config_error(&e, &label)?;
        }
    }

    /// TOML-shaped junk: key = value lines and tables built from the files' own vocabulary.
    #[test]
    fn toml_shaped_junk_fails_cleanly(
        which in 0..CONFIG_FILES.len(),
        lines in prop::collection::vec(
            (prop::sample::select(&["horizon", "mass_kg", "pendulum", "presets.T1", "rigid",
                "references", "scenarios", "ac3mpc", "bounds", "policy", "[[scenarios]]",
                "patches", "kind", "speed_mps", "zzz"][..]),
             replacement(), any::<bool>()),
            0..12),
    ) {
        let (name, parse) = CONFIG_FILES[which];
        let label = PathBuf::from(name);
        let text: String = lines
            .iter()
            .map(|(k, v, table)| if *table { format!("[{k}]\n") } else { format!("{k} = {v}\n") })
            .collect();
        if let Err(e) = parse(&text, &label) {
            check_config_error(&e, &label)?;
        }
    }
}

// ------------------------------------------------------------------- whole config directory

/// The files `Setup::load` reads, in its order.
const SETUP_FILES: [&str; 6] = [
    "vehicle.toml",
    "plant.toml",
    "terrains.toml",
    "mpc.toml",
    "controllers.toml",
    "scenarios.toml",
];

proptest! {
    #![proptest_config(config(CASES))]

    /// One mutated file in a config directory: `Setup::load` (which also checks agreement
    /// between files) fails with an error naming a file of that directory, or succeeds.
    #[test]
    fn setup_with_one_mutated_file(which in 0..SETUP_FILES.len(), m in mutation()) {
        let dir = tempfile::tempdir().unwrap();
        let mut certainly_bad = false;
        for (i, name) in SETUP_FILES.iter().enumerate() {
            let text = shipped(name);
            let text = if i == which {
                let (t, bad) = apply(&text, &m);
                certainly_bad = bad;
                t
            } else {
                text
            };
            std::fs::write(dir.path().join(name), text).unwrap();
        }
        match Setup::load(dir.path()) {
            Ok(_) => prop_assert!(!certainly_bad, "{} accepted {m:?}", SETUP_FILES[which]),
            Err(e) => {
                prop_assert!(e.file().parent() == Some(dir.path()), "{e}");
                check_config_error(&e, e.file())?;
            }
        }
    }

    /// The embedded soil table's parser on mutated and arbitrary text.
    #[test]
    fn soil_table_parser(m in mutation(), junk in "\\PC{0,200}") {
        let shipped_csv = shipped("soils.csv");
        soils::parse_csv(&shipped_csv).unwrap();
        for text in [apply(&shipped_csv, &m).0, junk] {
            if let Err(e) = soils::parse_csv(&text) {
                prop_assert!(!e.is_empty() && !e.contains('\n'), "{e:?}");
            }
        }
    }

    /// Names given on the command line.
    #[test]
    fn name_parsers(name in "\\PC{0,24}") {
        match name.parse::<ac3mpc::control::ControllerKind>() {
            Ok(k) => prop_assert_eq!(k.to_string(), name.clone()),
            Err(e) => prop_assert!(!e.to_string().contains('\n')),
        }
        match name.parse::<ac3mpc::ipc::WaitMode>() {
            Ok(w) => prop_assert_eq!(w.to_string(), name.clone()),
            Err(e) => prop_assert!(!e.to_string().contains('\n')),
        }
    }
}

// ----------------------------------------------------------------------------- speed profiles

/// A parsed profile answers every distance with a speed between its knots' extremes.
fn exercise_profile(profile: &SpeedProfile) {
    let (lo, hi) = match profile {
        SpeedProfile::Constant { speed_mps } => (*speed_mps, *speed_mps),
        SpeedProfile::Table { speed_mps, .. } => (
            speed_mps.iter().copied().fold(f64::INFINITY, f64::min),
            speed_mps.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        ),
    };
    let mut horizon = [0.0; 8];
    for d in [
        f64::NAN,
        f64::NEG_INFINITY,
        -1e300,
        -1.0,
        0.0,
        0.5,
        13.7,
        1e6,
        f64::MAX,
        f64::INFINITY,
    ] {
        let v = profile.speed_at(d);
        assert!(
            v >= lo && v <= hi,
            "speed_at({d}) = {v} outside [{lo}, {hi}]"
        );
        profile.fill_horizon(d, 0.1, &mut horizon);
    }
}

fn check_profile_csv(text: &str) -> Result<(), TestCaseError> {
    let label = Path::new("profiles/course.csv");
    match SpeedProfile::from_csv(text, label) {
        Ok(profile) => exercise_profile(&profile),
        Err(e) => check_config_error(&e, label)?,
    }
    Ok(())
}

#[test]
fn profile_at_nan_distance_holds_the_first_knot() {
    // Regression: a NaN distance used to underflow the knot search and panic.
    let p = SpeedProfile::from_csv("0,1\n10,3\n20,2\n", Path::new("p.csv")).unwrap();
    assert_eq!(p.speed_at(f64::NAN), 1.0);
    let mut out = [0.0; 3];
    p.fill_horizon(f64::NAN, 0.1, &mut out);
    assert_eq!(out, [1.0; 3]);
}

fn csv_cell() -> impl Strategy<Value = String> {
    prop_oneof![
        3 => (-1e3f64..1e3).prop_map(|v| format!("{v}")),
        1 => prop::sample::select(&["nan", "inf", "-inf", "1e400", "-0", "", " ", "x", "1,2"][..])
            .prop_map(String::from),
        1 => any::<f64>().prop_map(|v| format!("{v}")),
        1 => "\\PC{0,6}",
    ]
}

proptest! {
    #![proptest_config(config(CASES))]

    #[test]
    fn arbitrary_text_as_profile_csv(text in "\\PC{0,300}") {
        check_profile_csv(&text)?;
    }

    #[test]
    fn row_shaped_profile_csv(
        header in any::<bool>(),
        rows in prop::collection::vec((csv_cell(), csv_cell(), 0u8..8), 0..40),
    ) {
        let mut text = String::new();
        if header {
            text.push_str("distance_m,speed_mps\n");
        }
        for (a, b, shape) in &rows {
            match shape {
                0 => text.push_str(&format!("{a}\n")),
                1 => text.push_str(&format!("{a},{b},{a}\n")),
                2 => text.push_str(&format!("# {a}\n")),
                _ => text.push_str(&format!("{a},{b}\n")),
            }
        }
        check_profile_csv(&text)?;
    }

    /// Valid-looking tables with increasing distances and random speeds, including out of range.
    #[test]
    fn increasing_tables_parse_or_name_the_knot(
        steps in prop::collection::vec((0.0f64..50.0, -5.0f64..45.0), 1..30),
    ) {
        let mut d = 0.0;
        let text: String = steps
            .iter()
            .map(|(step, v)| {
                d += step;
                format!("{d},{v}\n")
            })
            .collect();
        check_profile_csv(&text)?;
    }
}

// ---------------------------------------------------------------------------------- ac3 solve

/// Runs `ac3 solve --problem FILE` on `problem` and returns (exit code, stderr).
fn solve(problem: &[u8]) -> (Option<i32>, String) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("problem.json");
    std::fs::write(&path, problem).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_ac3"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .env_remove("AC3_CONFIG_DIR")
        .args(["solve", "--problem"])
        .arg(&path)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    (
        out.status.code(),
        stderr.replace(&path.display().to_string(), "<FILE>"),
    )
}

#[test]
fn malformed_problems_exit_2_with_one_line() {
    let x0 = "[0, 0, 0, 0, 3, 0.1]";
    let ok = |over: &str| {
        format!(r#"{{"x0": {x0}, "lambda": 0.02, "v_ref": 5.0, "mode": "rti"{over}}}"#)
    };
    let deep = "[".repeat(5000) + &"]".repeat(5000);
    let mut problems: Vec<Vec<u8>> = [
        "".to_string(),
        "{".into(),
        "[]".into(),
        "null".into(),
        "{}".into(),
        "\"x0\"".into(),
        deep,
        r#"{"x0": [0, 0], "lambda": 0, "v_ref": 1, "mode": "rti"}"#.into(),
        r#"{"x0": [0, 0, 0, 0, 0, 0, 0], "lambda": 0, "v_ref": 1, "mode": "rti"}"#.into(),
        r#"{"x0": [0, 0, 0, 0, 1e999, 0], "lambda": 0, "v_ref": 1, "mode": "rti"}"#.into(),
        r#"{"x0": [0, 0, 0, 0, NaN, 0], "lambda": 0, "v_ref": 1, "mode": "rti"}"#.into(),
        r#"{"x0": "abc", "lambda": 0, "v_ref": 1, "mode": "rti"}"#.into(),
        r#"{"lambda": 0, "v_ref": 1, "mode": "rti"}"#.into(),
        format!(r#"{{"x0": {x0}, "lambda": "x", "v_ref": 1, "mode": "rti"}}"#),
        format!(r#"{{"x0": {x0}, "lambda": 0, "v_ref": -1, "mode": "rti"}}"#),
        format!(r#"{{"x0": {x0}, "lambda": 0, "v_ref": 1e9, "mode": "rti"}}"#),
        format!(r#"{{"x0": {x0}, "lambda": 0, "v_ref": [1, 2], "mode": "rti"}}"#),
        format!(r#"{{"x0": {x0}, "lambda": 0, "v_ref": [], "mode": "rti"}}"#),
        format!(r#"{{"x0": {x0}, "lambda": 0, "v_ref": {{}}, "mode": "rti"}}"#),
        format!(r#"{{"x0": {x0}, "lambda": 0, "v_ref": 1, "mode": "fast"}}"#),
        format!(r#"{{"x0": {x0}, "lambda": 0, "v_ref": 1}}"#),
        ok(r#", "ocp": "other""#),
        ok(r#", "extra": 1"#),
        ok(r#", "config": 3"#),
        ok(r#", "config": {"horizon": 0}"#),
        ok(r#", "config": {"horizon": -1}"#),
        ok(r#", "config": {"horizon": 1e9}"#),
        ok(r#", "config": {"horizon": 100000000000}"#),
        ok(r#", "config": {"ts_s": 0}"#),
        ok(r#", "config": {"ts_s": -0.1}"#),
        ok(r#", "config": {"substeps": 0}"#),
        ok(r#", "config": {"wheelbase_m": 1e308}"#),
        ok(r#", "config": {"q": [1]}"#),
        ok(r#", "config": {"q": [1, 1, 1, 1, 1, -1]}"#),
        ok(r#", "config": {"r": "x"}"#),
        ok(r#", "config": {"bounds": {"lat_accel": [3, -3]}}"#),
        ok(r#", "config": {"bounds": {"a_mpc": [1]}}"#),
        ok(r#", "config": {"bounds": 5}"#),
        ok(r#", "config": {"solver": {"mode": "x"}}"#),
        ok(r#", "config": {"solver": {"max_qp_iterations": -5}}"#),
        ok(r#", "config": {"unknown_key": 1}"#),
        ok(r#", "config": {"bounds": {"unknown_key": 1}}"#),
        ok(r#", "config": {"x\ny": 1}"#),
        ok(r#", "config": {"bounds": {"a\u001b[2J\r\n": 1}}"#),
        ok(r#", "ocp": "coop\nerative""#),
    ]
    .into_iter()
    .map(String::into_bytes)
    .collect();
    problems.push(vec![0xff, 0xfe, b'{', 0x80]); // not UTF-8
    let v_ref_21: Vec<String> = (0..21)
        .map(|i| if i == 7 { "-2".into() } else { "3".into() })
        .collect();
    problems.push(
        ok(&format!(r#", "v_ref": [{}]"#, v_ref_21.join(",")))
            .replacen(r#""v_ref": 5.0, "#, "", 1)
            .into_bytes(),
    );

    for problem in &problems {
        let shown = String::from_utf8_lossy(&problem[..problem.len().min(120)]).into_owned();
        let (code, stderr) = solve(problem);
        assert!(!stderr.contains("panicked"), "{shown}: {stderr}");
        assert_eq!(code, Some(2), "{shown}: {stderr}");
        let lines: Vec<&str> = stderr.lines().collect();
        assert_eq!(lines.len(), 1, "{shown}: {stderr}");
        assert!(
            lines[0].starts_with("ac3: error: <FILE>: "),
            "{shown}: {stderr}"
        );
    }
}

#[test]
fn extreme_but_well_formed_problems_do_not_panic() {
    // Finite values the problem parser accepts: the solver may fail (exit 1) but not panic.
    for (x0, lambda) in [
        ("[1e300, -1e300, 1e300, 1e300, 1e300, 1e300]", "0"),
        ("[0, 0, 0, 0, -50, 0]", "1e300"),
        ("[0, 0, 1e6, 3, 99, -1e6]", "-1e300"),
        ("[0, 0, 0, 0, 1.7976931348623157e308, 0]", "5e-324"),
    ] {
        for mode in ["rti", "sqp"] {
            let p =
                format!(r#"{{"x0": {x0}, "lambda": {lambda}, "v_ref": 100, "mode": "{mode}"}}"#);
            let (code, stderr) = solve(p.as_bytes());
            assert!(!stderr.contains("panicked"), "{p}: {stderr}");
            assert!(matches!(code, Some(0..=2)), "{p}: {code:?} {stderr}");
            assert!(stderr.lines().count() <= 1, "{p}: {stderr}");
        }
    }
}

// -------------------------------------------------------------------------------- checkpoints

/// A real checkpoint (tiny network, both normalisers and the optimiser state) as bytes.
fn checkpoint_bytes() -> &'static [u8] {
    static BYTES: OnceLock<Vec<u8>> = OnceLock::new();
    BYTES.get_or_init(|| {
        let path = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/ppo.toml"));
        let mut cfg = PpoFile::load(path)
            .unwrap()
            .section(path, "pendulum")
            .unwrap()
            .clone();
        cfg.n_envs = 1;
        cfg.policy.hidden_sizes = vec![4];
        cfg.normalize.observations = true;
        cfg.normalize.rewards = true;
        let trainer = Trainer::new("pendulum", &cfg, 7, vec![Pendulum::new()]).unwrap();
        trainer.checkpoint().unwrap().to_bytes().unwrap()
    })
}

const CK_LABEL: &str = "runs/ck.safetensors";

fn check_checkpoint(bytes: &[u8]) -> Result<bool, TestCaseError> {
    match Checkpoint::from_bytes(bytes, Path::new(CK_LABEL)) {
        Ok(ck) => {
            // Whatever parses must also deploy (or refuse) without a panic.
            let _ = ck.policy();
            Ok(true)
        }
        Err(e) => {
            let msg = e.to_string();
            prop_assert!(msg.starts_with(&format!("{CK_LABEL}: ")), "{msg}");
            prop_assert!(!msg.contains('\n'), "{msg:?}");
            Ok(false)
        }
    }
}

#[test]
fn real_checkpoint_round_trips() {
    let bytes = checkpoint_bytes();
    let ck = Checkpoint::from_bytes(bytes, Path::new(CK_LABEL)).unwrap();
    assert!(ck.adam.is_some() && ck.ret_norm.is_some());
    ck.policy().unwrap();
    // Every strict prefix is refused (checked exhaustively: the file is small).
    for n in 0..bytes.len() {
        assert!(
            Checkpoint::from_bytes(&bytes[..n], Path::new(CK_LABEL)).is_err(),
            "prefix of {n} bytes accepted"
        );
    }
}

#[test]
fn checkpoint_metadata_with_control_characters_stays_on_one_line() {
    // Regression: a metadata value with an escaped newline put a raw newline into the error.
    let (header, data) = split_header(checkpoint_bytes());
    let edited = header.replacen("\"ac3mpc-ppo\"", "\"ac3mpc\\nppo\"", 1);
    assert_ne!(edited, header);
    let e = Checkpoint::from_bytes(&join_header(&edited, data), Path::new(CK_LABEL))
        .unwrap_err()
        .to_string();
    assert!(e.starts_with(CK_LABEL) && !e.contains('\n'), "{e:?}");
}

/// Splits safetensors bytes into the JSON header and the data, and joins them back.
fn split_header(bytes: &[u8]) -> (String, &[u8]) {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    (
        String::from_utf8(bytes[8..8 + n].to_vec()).unwrap(),
        &bytes[8 + n..],
    )
}

fn join_header(header: &str, data: &[u8]) -> Vec<u8> {
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    out
}

proptest! {
    #![proptest_config(config(CASES))]

    #[test]
    fn random_bytes_are_not_a_checkpoint(bytes in prop::collection::vec(any::<u8>(), 0..512)) {
        prop_assert!(!check_checkpoint(&bytes)?);
    }

    #[test]
    fn random_header_is_not_a_checkpoint(header in "\\PC{0,200}", data in prop::collection::vec(any::<u8>(), 0..64)) {
        prop_assert!(!check_checkpoint(&join_header(&header, &data))?);
    }

    #[test]
    fn bit_flipped_checkpoint_fails_cleanly(flips in prop::collection::vec(any::<(usize, u8)>(), 1..5)) {
        let mut bytes = checkpoint_bytes().to_vec();
        for (at, bit) in flips {
            let i = at % bytes.len();
            bytes[i] ^= 1 << (bit % 8);
        }
        check_checkpoint(&bytes)?;
    }

    #[test]
    fn overwritten_checkpoint_fails_cleanly(at in any::<usize>(), junk in prop::collection::vec(any::<u8>(), 1..32)) {
        let mut bytes = checkpoint_bytes().to_vec();
        let start = at % bytes.len();
        for (k, b) in junk.iter().enumerate() {
            if let Some(slot) = bytes.get_mut(start + k) {
                *slot = *b;
            }
        }
        check_checkpoint(&bytes)?;
    }

    /// Header edits that keep it JSON-shaped: a number (shape, offset, metadata value) replaced.
    #[test]
    fn checkpoint_header_number_replaced(which in any::<usize>(), with in replacement()) {
        let (header, data) = split_header(checkpoint_bytes());
        let digits: Vec<usize> = header
            .char_indices()
            .filter(|&(i, c)| c.is_ascii_digit()
                && (i == 0 || !header.as_bytes()[i - 1].is_ascii_digit()))
            .map(|(i, _)| i)
            .collect();
        let a = digits[which % digits.len()];
        let b = a + header[a..].find(|c: char| !c.is_ascii_digit()).unwrap_or(header.len() - a);
        let edited = format!("{}{}{}", &header[..a], with, &header[b..]);
        check_checkpoint(&join_header(&edited, data))?;
    }
}

// ----------------------------------------------------------------------------------- messages

/// Reinterprets `bytes` as a message.
fn message_from_bytes<T: Message + Copy>(bytes: &[u8]) -> T {
    assert_eq!(bytes.len(), std::mem::size_of::<T>());
    // SAFETY: the payloads are `#[repr(C)]` structs of u64/f64/u32/u8 scalars and arrays only
    // (docs/messages.md), for which every bit pattern is a valid value; `read_unaligned` copes
    // with the Vec's alignment.
    unsafe { std::ptr::read_unaligned(bytes.as_ptr().cast::<T>()) }
}

fn check_message<T: Message + Copy>(bytes: &[u8]) -> Result<(), TestCaseError> {
    let m: T = message_from_bytes(&bytes[..std::mem::size_of::<T>()]);
    if let Err(e) = m.validate() {
        let msg = e.to_string();
        let field = e.field();
        prop_assert!(msg.starts_with(&field.to_string()), "{msg}");
        prop_assert!(!field.name.is_empty());
    }
    Ok(())
}

/// A valid message of every type, with realistic values.
fn valid_messages() -> (
    PlantState,
    AgentAction,
    MpcPlan,
    CommandMsg,
    EpisodeControl,
    RunSummary,
) {
    let plant = PlantState {
        seq: 3,
        sim_time_s: 0.3,
        state: [1.0, 0.1, 0.01, 0.02, 4.0],
        measured_speed_mps: 4.1,
        accel_mps2: 0.5,
        distance_m: 1.2,
        ref_speed_mps: 5.0,
        ref_speed_horizon_mps: [5.0; 21],
        ..Default::default()
    };
    let action = AgentAction {
        a_rl_cmd: 0.1,
        lambda_cmd_per_s: 0.02,
        flags: AgentAction::FLAG_VALID,
        ..Default::default()
    };
    let plan = MpcPlan {
        u_mpc: [0.5, 0.01],
        u_horizon: [[0.5, 0.01]; 20],
        speed_horizon_mps: [4.0; 21],
        iterations: 3,
        ..Default::default()
    };
    let command = CommandMsg {
        throttle_brake: 0.4,
        steer_rate_radps: 0.1,
        a_mpc_cmd: 0.5,
        a_rl_cmd: 0.1,
        ..Default::default()
    };
    let episode = EpisodeControl::new(
        1,
        2,
        EpisodeCommand::Reset,
        ControllerKind::Ac3Mpc,
        9,
        "T3_V",
    )
    .unwrap();
    let summary = RunSummary {
        steps: 100,
        rms_speed_error_mps: 0.3,
        mean_abs_jerk_mps3: 1.5,
        controller: ControllerKind::Mpc.to_wire(),
        status: RunStatus::Completed.to_wire(),
        scenario: scenario_name_bytes("T1_C").unwrap(),
        ..Default::default()
    };
    (plant, action, plan, command, episode, summary)
}

/// The f64 fields of a message type: (name, number of elements, accessor).
type F64Field<T> = (&'static str, usize, fn(&mut T, usize) -> &mut f64);

fn plant_fields() -> Vec<F64Field<PlantState>> {
    vec![
        ("sim_time_s", 1, |m, _| &mut m.sim_time_s),
        ("state", 5, |m, i| &mut m.state[i]),
        ("measured_speed_mps", 1, |m, _| &mut m.measured_speed_mps),
        ("accel_mps2", 1, |m, _| &mut m.accel_mps2),
        ("distance_m", 1, |m, _| &mut m.distance_m),
        ("ref_speed_mps", 1, |m, _| &mut m.ref_speed_mps),
        ("ref_speed_horizon_mps", 21, |m, i| {
            &mut m.ref_speed_horizon_mps[i]
        }),
    ]
}
fn action_fields() -> Vec<F64Field<AgentAction>> {
    vec![
        ("sim_time_s", 1, |m, _| &mut m.sim_time_s),
        ("a_rl_cmd", 1, |m, _| &mut m.a_rl_cmd),
        ("lambda_cmd_per_s", 1, |m, _| &mut m.lambda_cmd_per_s),
    ]
}
fn plan_fields() -> Vec<F64Field<MpcPlan>> {
    vec![
        ("sim_time_s", 1, |m, _| &mut m.sim_time_s),
        ("u_mpc", 2, |m, i| &mut m.u_mpc[i]),
        ("u_horizon", 40, |m, i| &mut m.u_horizon[i / 2][i % 2]),
        ("speed_horizon_mps", 21, |m, i| &mut m.speed_horizon_mps[i]),
    ]
}
fn command_fields() -> Vec<F64Field<CommandMsg>> {
    vec![
        ("sim_time_s", 1, |m, _| &mut m.sim_time_s),
        ("throttle_brake", 1, |m, _| &mut m.throttle_brake),
        ("steer_rate_radps", 1, |m, _| &mut m.steer_rate_radps),
        ("a_mpc_cmd", 1, |m, _| &mut m.a_mpc_cmd),
        ("a_rl_cmd", 1, |m, _| &mut m.a_rl_cmd),
    ]
}
fn summary_fields() -> Vec<F64Field<RunSummary>> {
    vec![
        ("sim_time_s", 1, |m, _| &mut m.sim_time_s),
        ("rms_speed_error_mps", 1, |m, _| &mut m.rms_speed_error_mps),
        ("mean_abs_jerk_mps3", 1, |m, _| &mut m.mean_abs_jerk_mps3),
    ]
}

/// Sets one f64 field of a valid message to `value`: a non-finite value must be rejected and
/// named (with its index for arrays); any other value is either accepted or rejected by name.
fn poke<T: Message + Copy>(
    valid: T,
    fields: &[F64Field<T>],
    pick: usize,
    value: f64,
) -> Result<(), TestCaseError> {
    prop_assert_eq!(valid.validate(), Ok(()));
    let total: usize = fields.iter().map(|f| f.1).sum();
    let mut k = pick % total;
    let (name, count, get) = fields
        .iter()
        .copied()
        .find(|f| {
            if k < f.1 {
                true
            } else {
                k -= f.1;
                false
            }
        })
        .unwrap();
    let mut m = valid;
    *get(&mut m, k) = value;
    match m.validate() {
        Ok(()) => prop_assert!(value.is_finite(), "{name}[{k}] = {value} accepted"),
        Err(e) => {
            let field = e.field();
            prop_assert_eq!(field.name, name, "{}", e);
            prop_assert_eq!(field.index, (count > 1).then_some(k as u16), "{}", e);
            if !value.is_finite() {
                prop_assert!(matches!(e, MessageError::NotFinite { .. }), "{}", e);
            }
        }
    }
    Ok(())
}

fn wild_f64() -> impl Strategy<Value = f64> {
    prop_oneof![
        prop::sample::select(
            &[
                f64::NAN,
                -f64::NAN,
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::MAX,
                f64::MIN,
                1e300,
                -1e300,
                f64::MIN_POSITIVE,
                -0.0,
            ][..]
        ),
        any::<f64>(),
        // a NaN with a random payload
        any::<u64>().prop_map(|bits| f64::from_bits(bits | 0x7ff0_0000_0000_0001)),
    ]
}

proptest! {
    #![proptest_config(config(CASES))]

    #[test]
    fn random_bytes_as_messages(bytes in prop::collection::vec(any::<u8>(), 592)) {
        check_message::<PlantState>(&bytes)?;
        check_message::<AgentAction>(&bytes)?;
        check_message::<MpcPlan>(&bytes)?;
        check_message::<CommandMsg>(&bytes)?;
        check_message::<EpisodeControl>(&bytes)?;
        check_message::<RunSummary>(&bytes)?;
    }

    #[test]
    fn one_bad_field_is_rejected_by_name(pick in any::<usize>(), value in wild_f64()) {
        let (plant, action, plan, command, _, summary) = valid_messages();
        poke(plant, &plant_fields(), pick, value)?;
        poke(action, &action_fields(), pick, value)?;
        poke(plan, &plan_fields(), pick, value)?;
        poke(command, &command_fields(), pick, value)?;
        poke(summary, &summary_fields(), pick, value)?;
    }

    #[test]
    fn integer_fields_with_random_values(
        words in prop::collection::vec(any::<u32>(), 8), big in any::<u64>(), name in any::<[u8; 32]>()
    ) {
        let (plant, action, plan, command, episode, summary) = valid_messages();
        let mut p = plant;
        p.flags = words[0];
        p.reserved = words[1];
        p.hop.publish_ns = big;
        p.hop.receive_ns = u64::from(words[2]);
        let _ = p.validate();
        let mut a = action;
        a.flags = words[3];
        a.compute_time_ns = big;
        if let Err(e) = a.validate() {
            prop_assert!(e.field().message == "AgentAction");
        }
        let mut pl = plan;
        pl.status = words[4];
        pl.iterations = words[5];
        pl.solve_time_ns = big;
        let _ = pl.validate();
        let mut c = command;
        c.flags = words[6];
        let _ = c.validate();
        let mut e = episode;
        e.command = words[7] % 6;
        e.controller = words[0] % 6;
        e.scenario = name;
        let _ = e.validate();
        let _ = e.scenario_name();
        let mut s = summary;
        s.steps = u64::from(words[1]);
        s.agent_fallbacks = big;
        s.latency_ns[usize::try_from(words[2] % 6).unwrap()][0] = big;
        s.scenario = name;
        let _ = s.validate();
        let _ = s.scenario_name();
    }

    #[test]
    fn instance_names(name in "\\PC{0,40}") {
        match InstanceName::new(&name) {
            Ok(n) => {
                prop_assert_eq!(n.as_str(), name.as_str());
                prop_assert!(name.len() <= 32);
                prop_assert!(name.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit()
                    || b == b'_' || b == b'-'));
            }
            Err(e) => {
                let msg = e.to_string();
                prop_assert!(!msg.is_empty() && !msg.contains('\n'));
                if !name.is_empty() {
                    prop_assert!(!matches!(e, NameError::Empty));
                }
            }
        }
    }

    #[test]
    fn instance_names_from_the_allowed_alphabet(name in "[a-z0-9_-]{0,40}") {
        let ok = !name.is_empty() && name.len() <= 32
            && !name.starts_with('_') && !name.starts_with('-');
        prop_assert_eq!(InstanceName::new(&name).is_ok(), ok, "{}", name);
    }

    /// The tracker's counters agree with a model computed in u128 (saturated), for any stream,
    /// including sequence numbers near u64::MAX.
    #[test]
    fn seq_tracker_counts_match_a_model(
        events in prop::collection::vec(
            (0u64..4, prop_oneof![0u64..16, (u64::MAX - 16)..=u64::MAX, any::<u64>()]),
            0..64),
    ) {
        let mut t = SeqTracker::new();
        let mut last: Option<(u64, u64)> = None;
        let (mut gaps, mut missing, mut dups, mut reordered) = (0u128, 0u128, 0u128, 0u128);
        let mut jumps = 0u128;
        let mut prev_jump: Option<(u64, u64, u32)> = None;
        for &(episode, seq) in &events {
            let event = t.observe(episode, seq);
            let expected = match last {
                None => SeqEvent::First,
                Some((le, _)) if episode > le + MAX_EPISODE_AHEAD => SeqEvent::Jump,
                Some((le, _)) if episode > le => SeqEvent::NewEpisode,
                Some((le, _)) if episode < le => SeqEvent::Reordered { behind: 0 },
                Some((_, ls)) if seq > ls.saturating_add(MAX_SEQ_AHEAD) => SeqEvent::Jump,
                Some((_, ls)) if seq == ls.wrapping_add(1) => SeqEvent::InOrder,
                Some((_, ls)) if seq > ls => SeqEvent::Gap { missing: seq - ls - 1 },
                Some((_, ls)) if seq == ls => SeqEvent::Duplicate,
                Some((_, ls)) => SeqEvent::Reordered { behind: ls - seq },
            };
            // RESYNC_RUN in-order jumps in a row are followed (episodes 0..4 never jump).
            let expected = match (expected, prev_jump) {
                (SeqEvent::Jump, Some((e, s, n)))
                    if e == episode && seq == s.wrapping_add(1) && n + 1 >= RESYNC_RUN =>
                {
                    SeqEvent::Resync
                }
                (e, _) => e,
            };
            prev_jump = match (expected, prev_jump) {
                (SeqEvent::Jump, Some((e, s, n))) if e == episode && seq == s.wrapping_add(1) => {
                    Some((episode, seq, n + 1))
                }
                (SeqEvent::Jump, _) => Some((episode, seq, 1)),
                _ => None,
            };
            prop_assert_eq!(event, expected);
            match event {
                SeqEvent::Gap { missing: m } => {
                    gaps += 1;
                    missing += u128::from(m);
                }
                SeqEvent::Duplicate => dups += 1,
                SeqEvent::Reordered { .. } => reordered += 1,
                SeqEvent::Jump => jumps += 1,
                _ => {}
            }
            if event.is_fresh() {
                last = Some((episode, seq));
            }
            prop_assert_eq!(t.last(), last);
        }
        let sat = |v: u128| u64::try_from(v).unwrap_or(u64::MAX);
        prop_assert_eq!(t.gaps, sat(gaps));
        prop_assert_eq!(t.missing, sat(missing));
        prop_assert_eq!(t.duplicates, sat(dups));
        prop_assert_eq!(t.reordered, sat(reordered));
        prop_assert_eq!(t.jumps, sat(jumps));
        prop_assert_eq!(t.errors(), sat(gaps + dups + reordered + jumps));
    }
}
