//! Typed configuration files and their validation.
//!
//! Every config file of ac3mpc is a TOML document deserialised into a typed struct with
//! `#[serde(deny_unknown_fields)]`, then checked by its [`Validate`] impl. Every failure is a
//! [`ConfigError`] that names the file, the field (as a dotted path such as `engine.idle_rpm`)
//! and the rule that was broken, so an operator can fix the file without reading code. The CLI
//! maps these errors to exit code 2.
//!
//! The same machinery parses JSON inputs (`ac3 solve --problem`), so problem files get the same
//! quality of error messages.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;

/// A configuration or input file that could not be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read at all.
    #[error("{file}: cannot read: {source}")]
    Io {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The text is not valid for the schema: syntax error, unknown field, missing field, wrong type.
    #[error("{file}: {field}: {message}")]
    Schema {
        file: PathBuf,
        field: String,
        message: String,
    },
    /// A numeric field lies outside its documented bounds.
    #[error("{file}: {field} = {value} is out of range: must be {rule}")]
    OutOfRange {
        file: PathBuf,
        field: String,
        value: String,
        rule: String,
    },
    /// A field is well-typed but inconsistent (unknown name, inconsistent lengths, ...).
    #[error("{file}: {field}: {message}")]
    Invalid {
        file: PathBuf,
        field: String,
        message: String,
    },
}

impl ConfigError {
    /// The file the error refers to.
    pub fn file(&self) -> &Path {
        match self {
            ConfigError::Io { file, .. }
            | ConfigError::Schema { file, .. }
            | ConfigError::OutOfRange { file, .. }
            | ConfigError::Invalid { file, .. } => file,
        }
    }
}

/// Checks a deserialised value against its bounds. Implemented by every config struct.
pub trait Validate {
    /// Returns the first broken rule. `check` carries the file name for the error message;
    /// `prefix` is the dotted path of `self` inside the file (empty at the top level).
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError>;
}

/// Context for [`Validate`]: the file being checked and the path of the value inside it.
#[derive(Debug, Clone)]
pub struct Check<'a> {
    file: &'a Path,
    prefix: String,
}

impl<'a> Check<'a> {
    /// A check at the top level of `file`.
    pub fn new(file: &'a Path) -> Self {
        Self {
            file,
            prefix: String::new(),
        }
    }

    /// A check for the nested table `name` (e.g. `engine` inside `vehicle.toml`).
    pub fn nested(&self, name: impl fmt::Display) -> Check<'a> {
        Check {
            file: self.file,
            prefix: self.path(&name.to_string()),
        }
    }

    /// The file under check.
    pub fn file(&self) -> &Path {
        self.file
    }

    /// The dotted path of `field` inside the file (control characters of keys escaped).
    pub fn path(&self, field: &str) -> String {
        let path = if self.prefix.is_empty() {
            field.to_string()
        } else if field.is_empty() {
            self.prefix.clone()
        } else {
            format!("{}.{}", self.prefix, field)
        };
        escape_controls(path)
    }

    /// `lo <= value <= hi`, and finite.
    pub fn range(&self, field: &str, value: f64, lo: f64, hi: f64) -> Result<(), ConfigError> {
        if value.is_finite() && value >= lo && value <= hi {
            Ok(())
        } else {
            Err(self.out_of_range(field, value, format!("in [{lo}, {hi}]")))
        }
    }

    /// `value > 0`, and finite.
    pub fn positive(&self, field: &str, value: f64) -> Result<(), ConfigError> {
        if value.is_finite() && value > 0.0 {
            Ok(())
        } else {
            Err(self.out_of_range(field, value, "a finite number > 0".into()))
        }
    }

    /// `value >= 0`, and finite.
    pub fn non_negative(&self, field: &str, value: f64) -> Result<(), ConfigError> {
        if value.is_finite() && value >= 0.0 {
            Ok(())
        } else {
            Err(self.out_of_range(field, value, "a finite number >= 0".into()))
        }
    }

    /// Any finite number.
    pub fn finite(&self, field: &str, value: f64) -> Result<(), ConfigError> {
        if value.is_finite() {
            Ok(())
        } else {
            Err(self.out_of_range(field, value, "a finite number".into()))
        }
    }

    /// `lo <= value <= hi` for integers.
    pub fn int_range(&self, field: &str, value: i64, lo: i64, hi: i64) -> Result<(), ConfigError> {
        if value >= lo && value <= hi {
            Ok(())
        } else {
            Err(self.out_of_range(field, value, format!("in [{lo}, {hi}]")))
        }
    }

    /// `lo < hi` for a pair of bounds given as `[lo, hi]`.
    pub fn ordered(&self, field: &str, lo: f64, hi: f64) -> Result<(), ConfigError> {
        if lo.is_finite() && hi.is_finite() && lo < hi {
            Ok(())
        } else {
            Err(self.invalid(
                field,
                format!("bounds [{lo}, {hi}] must be finite with lower < upper"),
            ))
        }
    }

    /// An out-of-range error for `field`.
    pub fn out_of_range(&self, field: &str, value: impl fmt::Display, rule: String) -> ConfigError {
        ConfigError::OutOfRange {
            file: self.file.to_path_buf(),
            field: self.path(field),
            value: escape_controls(value.to_string()),
            rule,
        }
    }

    /// An inconsistency error for `field`.
    pub fn invalid(&self, field: &str, message: impl Into<String>) -> ConfigError {
        ConfigError::Invalid {
            file: self.file.to_path_buf(),
            field: self.path(field),
            message: escape_controls(message.into()),
        }
    }
}

/// Text formats the loader understands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Toml,
    Json,
}

/// Parses `text` (labelled `file` in errors) into `T` and validates it.
pub fn parse_str<T: DeserializeOwned + Validate>(
    text: &str,
    file: &Path,
    format: Format,
) -> Result<T, ConfigError> {
    let value: T = deserialize(text, file, format)?;
    value.validate(&Check::new(file))?;
    Ok(value)
}

/// Deserialises without validation (for documents that are validated in pieces).
pub fn deserialize<T: DeserializeOwned>(
    text: &str,
    file: &Path,
    format: Format,
) -> Result<T, ConfigError> {
    let schema = |field: String, message: String| ConfigError::Schema {
        file: file.to_path_buf(),
        field,
        message,
    };
    match format {
        Format::Toml => {
            let de = toml::Deserializer::parse(text)
                .map_err(|e| schema("(syntax)".into(), one_line(e.message())))?;
            serde_path_to_error::deserialize(de).map_err(|e| {
                let field = field_path(e.path());
                schema(field, one_line(e.inner().message()))
            })
        }
        Format::Json => {
            let mut de = serde_json::Deserializer::from_str(text);
            serde_path_to_error::deserialize(&mut de).map_err(|e| {
                let field = field_path(e.path());
                schema(field, one_line(&e.inner().to_string()))
            })
        }
    }
}

/// Largest config, problem or profile file read, in bytes (16 MiB): far more than any valid
/// one needs (a 100 km profile at 1 m spacing is ~2 MB), and refused before anything is
/// parsed, so that a huge file cannot take memory and minutes first.
pub const MAX_INPUT_BYTES: u64 = 16 << 20;

/// Reads the text of `path`, refusing (before reading it all) a file larger than `limit`.
pub fn read_bounded(path: &Path, limit: u64) -> Result<String, ConfigError> {
    let io = |source| ConfigError::Io {
        file: path.to_path_buf(),
        source,
    };
    let file = std::fs::File::open(path).map_err(io)?;
    read_text_bounded(file, limit, path)
}

/// [`read_bounded`] for any reader (standard input); `name` names it in errors.
pub fn read_text_bounded(
    reader: impl std::io::Read,
    limit: u64,
    name: &Path,
) -> Result<String, ConfigError> {
    use std::io::Read;
    let mut text = String::new();
    reader
        .take(limit.saturating_add(1))
        .read_to_string(&mut text)
        .map_err(|source| ConfigError::Io {
            file: name.to_path_buf(),
            source,
        })?;
    if text.len() as u64 > limit {
        return Err(ConfigError::Invalid {
            file: name.to_path_buf(),
            field: "(file size)".into(),
            message: format!("larger than {limit} bytes: refused before parsing"),
        });
    }
    Ok(text)
}

/// Reads, parses and validates one file; the format follows the extension (`.json` or TOML).
pub fn load_file<T: DeserializeOwned + Validate>(path: &Path) -> Result<T, ConfigError> {
    let text = read_bounded(path, MAX_INPUT_BYTES)?;
    let format = if path.extension().is_some_and(|e| e == "json") {
        Format::Json
    } else {
        Format::Toml
    };
    parse_str(&text, path, format)
}

fn field_path(path: &serde_path_to_error::Path) -> String {
    let s = path.to_string();
    if s.is_empty() || s == "." {
        "(top level)".into()
    } else {
        escape_controls(s)
    }
}

/// Escapes control characters (`\n` → `\\n`), so that names and values quoted from a file keep
/// every error on one line. Idempotent, and a no-op (no allocation) for ordinary text.
pub(crate) fn escape_controls(s: String) -> String {
    if !s.chars().any(char::is_control) {
        return s;
    }
    s.chars()
        .map(|c| {
            if c.is_control() {
                c.escape_default().to_string()
            } else {
                c.to_string()
            }
        })
        .collect()
}

/// `message` on one line: runs of whitespace, newlines included, become one space.
pub(crate) fn one_line(message: &str) -> String {
    message.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// System-wide config directory (what `configs/systemd/install.sh` installs).
pub const SYSTEM_CONFIG_DIR: &str = "/etc/ac3mpc";

/// Environment variable naming the config directory.
pub const CONFIG_DIR_ENV: &str = "AC3_CONFIG_DIR";

/// The directory holding `vehicle.toml`, `terrains.toml`, `mpc.toml`, ...
///
/// Resolution order (the first that applies wins):
/// 1. the explicit `--config DIR`;
/// 2. `$AC3_CONFIG_DIR`;
/// 3. `./configs` when it holds a `services.toml` (a source checkout: the README's quick start
///    and the tests run from the repository root). It comes before `/etc` on purpose: whoever
///    runs from a directory with its own configs means those;
/// 4. [`SYSTEM_CONFIG_DIR`] (`/etc/ac3mpc`) when it exists;
/// 5. the configs shipped with the installed binary, `<exe>/../share/ac3mpc/configs`.
///
/// Never the directory the binary was built in: a copied binary finds its configs by the rules
/// above or not at all. With none found the result is the share directory of step 5, so the
/// first config read fails naming it.
pub fn config_dir(explicit: Option<&Path>) -> PathBuf {
    discover_config_dir(
        explicit,
        std::env::var_os(CONFIG_DIR_ENV).map(PathBuf::from),
        Path::new("configs"),
        Path::new(SYSTEM_CONFIG_DIR),
        &installed_share_dir().join("configs"),
    )
}

/// [`config_dir`] with every place given (testable without touching the process's
/// environment or working directory).
fn discover_config_dir(
    explicit: Option<&Path>,
    env: Option<PathBuf>,
    local: &Path,
    system: &Path,
    shipped: &Path,
) -> PathBuf {
    if let Some(dir) = explicit {
        return dir.to_path_buf();
    }
    if let Some(dir) = env.filter(|d| !d.as_os_str().is_empty()) {
        return dir;
    }
    if local.join("services.toml").is_file() {
        return local.to_path_buf();
    }
    if system.is_dir() {
        return system.to_path_buf();
    }
    shipped.to_path_buf()
}

/// `<exe>/../share/ac3mpc`: where an installation keeps the shipped configs and policies
/// (`<prefix>/bin/ac3` → `<prefix>/share/ac3mpc`).
pub fn installed_share_dir() -> PathBuf {
    let exe = std::env::current_exe().ok();
    let bin_dir = exe
        .as_deref()
        .and_then(Path::parent)
        .unwrap_or(Path::new("."));
    bin_dir.join("..").join("share").join("ac3mpc")
}

/// The directory of trained policies (`<controller>/final.safetensors`, ...).
///
/// Resolution order: the explicit directory, then `./checkpoints` if it exists (a source
/// checkout), then the policies installed with the binary, `<exe>/../share/ac3mpc/checkpoints`.
/// Never the build directory compiled into the binary.
pub fn checkpoints_dir(explicit: Option<&Path>) -> PathBuf {
    if let Some(dir) = explicit {
        return dir.to_path_buf();
    }
    let local = PathBuf::from("checkpoints");
    if local.is_dir() {
        return local;
    }
    installed_share_dir().join("checkpoints")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_discovery_follows_the_documented_order() {
        let root = tempfile::tempdir().unwrap();
        let dir = |name: &str| {
            let d = root.path().join(name);
            std::fs::create_dir_all(&d).unwrap();
            d
        };
        let (explicit, env, local, system, shipped) = (
            dir("explicit"),
            dir("env"),
            dir("local"),
            root.path().join("etc-absent"),
            dir("share"),
        );
        let find = |e: Option<&Path>, v: Option<PathBuf>, sys: &Path| {
            discover_config_dir(e, v, &local, sys, &shipped)
        };
        assert_eq!(find(Some(&explicit), Some(env.clone()), &system), explicit);
        assert_eq!(find(None, Some(env.clone()), &system), env);
        assert_eq!(find(None, Some(PathBuf::new()), &system), shipped);
        // ./configs counts only with a services.toml in it.
        assert_eq!(find(None, None, &system), shipped);
        std::fs::write(local.join("services.toml"), "").unwrap();
        assert_eq!(find(None, None, &system), local);
        std::fs::remove_file(local.join("services.toml")).unwrap();
        let system = dir("etc");
        assert_eq!(find(None, None, &system), system);
    }

    #[test]
    fn installed_configs_are_found_next_to_the_binary_not_in_the_build_tree() {
        let share = installed_share_dir();
        assert!(share.ends_with("../share/ac3mpc"), "{}", share.display());
        assert!(!config_dir(Some(Path::new("x"))).starts_with(env!("CARGO_MANIFEST_DIR")));
    }
    use serde::Deserialize;

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Inner {
        mass_kg: f64,
    }

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Outer {
        name: String,
        inner: Inner,
    }

    impl Validate for Outer {
        fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
            check
                .nested("inner")
                .positive("mass_kg", self.inner.mass_kg)
        }
    }

    fn parse(text: &str) -> Result<Outer, ConfigError> {
        parse_str(text, Path::new("x.toml"), Format::Toml)
    }

    #[test]
    fn valid_document_parses() {
        let v = parse("name = \"a\"\n[inner]\nmass_kg = 3.0\n").unwrap();
        assert_eq!(v.name, "a");
        assert_eq!(v.inner.mass_kg, 3.0);
    }

    #[test]
    fn unknown_field_names_file_and_path() {
        let e = parse("name = \"a\"\n[inner]\nmass_kg = 3.0\nmas = 1\n").unwrap_err();
        let s = e.to_string();
        assert!(s.starts_with("x.toml: inner"), "{s}");
        assert!(s.contains("unknown field `mas`"), "{s}");
    }

    #[test]
    fn missing_field_is_reported() {
        let s = parse("name = \"a\"\n[inner]\n").unwrap_err().to_string();
        assert!(
            s.contains("x.toml") && s.contains("missing field `mass_kg`"),
            "{s}"
        );
    }

    #[test]
    fn out_of_range_names_the_bound() {
        let s = parse("name = \"a\"\n[inner]\nmass_kg = -1.0\n")
            .unwrap_err()
            .to_string();
        assert_eq!(
            s,
            "x.toml: inner.mass_kg = -1 is out of range: must be a finite number > 0"
        );
    }

    #[test]
    fn quoted_control_characters_stay_on_one_line() {
        // Regression (found by fuzzing): a key or value with an escaped newline put a raw
        // newline into the error message.
        let e = parse("name = \"a\"\n[inner]\nmass_kg = -1.0\n\"x\\ny\" = 1\n")
            .unwrap_err()
            .to_string();
        assert!(!e.contains('\n'), "{e}");
        let c = Check::new(Path::new("f.toml")).nested("a\nb");
        let e = c.invalid("k", "unknown `x\ny`").to_string();
        assert_eq!(e, "f.toml: a\\nb.k: unknown `x\\ny`");
        assert_eq!(escape_controls("plain".into()), "plain");
    }

    #[test]
    fn json_errors_carry_the_path() {
        let e = parse_str::<Outer>(
            r#"{"name": "a", "inner": {"mass_kg": "x"}}"#,
            Path::new("p.json"),
            Format::Json,
        )
        .unwrap_err()
        .to_string();
        assert!(e.starts_with("p.json: inner.mass_kg:"), "{e}");
    }
}
