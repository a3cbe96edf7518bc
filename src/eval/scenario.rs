//! Evaluation scenarios (`configs/scenarios.toml`): a terrain preset, a course length, a
//! reference speed profile and which checkpoint the learnt controllers use.
//!
//! The 13 scenarios of the paper's Fig. 2 are T0_C, T1_C, T1_V, T2_C, T2_V, T3_C, T3_V and the
//! under-trained T1_C^u … T3_V^u (named `T1_C_u` … here), which use the 5,000-step checkpoints.

use std::collections::BTreeMap;
use std::path::Path;

use serde::Deserialize;

use crate::config::{self, Check, ConfigError, Validate};
use crate::reference::{Interpolation, SpeedProfile};

/// A named reference speed profile as written in the file.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ReferenceSpec {
    /// One speed over the whole course.
    Constant { speed_mps: f64 },
    /// Knots over distance.
    Table {
        interpolation: Interpolation,
        distance_m: Vec<f64>,
        speed_mps: Vec<f64>,
    },
}

/// Which training checkpoint the learnt controllers use in a scenario.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CheckpointStage {
    /// The fully trained policy.
    Final,
    /// The policy after 5,000 training steps (the paper's under-trained scenarios).
    UnderTrained,
}

/// One scenario as written in the file.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioSpec {
    /// Unique name, e.g. `T3_V`.
    pub name: String,
    /// Terrain preset name of `terrains.toml` (checked by the caller, who owns that catalogue).
    pub terrain: String,
    /// Key of `[references]`.
    pub reference: String,
    /// Course length [m]: the episode ends when the vehicle has travelled it.
    pub course_length_m: f64,
    /// Episode time limit [s], in case a controller never finishes the course.
    pub max_duration_s: f64,
    /// Checkpoint stage of the learnt controllers.
    pub checkpoint: CheckpointStage,
    /// Seed of the plant's stochastic parts (rocks, sensor noise).
    pub seed: u64,
}

/// The whole `scenarios.toml`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioFile {
    pub references: BTreeMap<String, ReferenceSpec>,
    pub scenarios: Vec<ScenarioSpec>,
}

/// A scenario resolved against its reference profile.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    pub spec: ScenarioSpec,
    pub profile: SpeedProfile,
}

/// All scenarios of a file, in file order.
#[derive(Debug, Clone, PartialEq)]
pub struct ScenarioCatalog {
    scenarios: Vec<Scenario>,
}

impl Validate for ScenarioFile {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        for (key, reference) in &self.references {
            reference.to_profile(&check.nested(format!("references.{key}")))?;
        }
        let mut seen = std::collections::BTreeSet::new();
        for (i, s) in self.scenarios.iter().enumerate() {
            let c = check.nested(format!("scenarios[{i}]"));
            if s.name.is_empty() || !seen.insert(s.name.as_str()) {
                return Err(c.invalid("name", format!("`{}` must be non-empty and unique", s.name)));
            }
            if !self.references.contains_key(&s.reference) {
                let known: Vec<_> = self.references.keys().map(String::as_str).collect();
                return Err(c.invalid(
                    "reference",
                    format!(
                        "unknown reference `{}`; known: {}",
                        s.reference,
                        known.join(", ")
                    ),
                ));
            }
            c.range("course_length_m", s.course_length_m, 1.0, 100_000.0)?;
            c.range("max_duration_s", s.max_duration_s, 1.0, 86_400.0)?;
        }
        Ok(())
    }
}

impl ReferenceSpec {
    /// The profile this spec describes, checked.
    pub fn to_profile(&self, check: &Check<'_>) -> Result<SpeedProfile, ConfigError> {
        match self {
            ReferenceSpec::Constant { speed_mps } => {
                check.range("speed_mps", *speed_mps, 0.0, 40.0)?;
                Ok(SpeedProfile::Constant {
                    speed_mps: *speed_mps,
                })
            }
            ReferenceSpec::Table {
                interpolation,
                distance_m,
                speed_mps,
            } => SpeedProfile::table(distance_m.clone(), speed_mps.clone(), *interpolation, check),
        }
    }
}

impl ScenarioCatalog {
    /// Loads and checks `scenarios.toml`.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let file: ScenarioFile = config::load_file(path)?;
        let check = Check::new(path);
        let scenarios = file
            .scenarios
            .iter()
            .map(|spec| {
                let reference = &file.references[&spec.reference];
                let profile = reference
                    .to_profile(&check.nested(format!("references.{}", spec.reference)))?;
                Ok(Scenario {
                    spec: spec.clone(),
                    profile,
                })
            })
            .collect::<Result<_, ConfigError>>()?;
        Ok(Self { scenarios })
    }

    /// Every scenario, in file order.
    pub fn all(&self) -> &[Scenario] {
        &self.scenarios
    }

    /// The scenario called `name`.
    pub fn get(&self, name: &str) -> Option<&Scenario> {
        self.scenarios.iter().find(|s| s.spec.name == name)
    }

    /// Names of all scenarios, for error messages.
    pub fn names(&self) -> Vec<&str> {
        self.scenarios
            .iter()
            .map(|s| s.spec.name.as_str())
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SHIPPED: &str = include_str!("../../configs/scenarios.toml");

    fn parse(text: &str) -> Result<ScenarioFile, ConfigError> {
        config::parse_str(text, Path::new("scenarios.toml"), config::Format::Toml)
    }

    #[test]
    fn shipped_file_has_the_papers_13_scenarios() {
        let file = parse(SHIPPED).unwrap();
        let names: Vec<_> = file.scenarios.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "T0_C", "T1_C", "T1_V", "T2_C", "T2_V", "T3_C", "T3_V", "T1_C_u", "T1_V_u",
                "T2_C_u", "T2_V_u", "T3_C_u", "T3_V_u"
            ]
        );
        let under = file
            .scenarios
            .iter()
            .filter(|s| s.checkpoint == CheckpointStage::UnderTrained)
            .count();
        assert_eq!(under, 6);
    }

    #[test]
    fn unknown_reference_is_named() {
        let text = SHIPPED.replacen("reference = \"constant\"", "reference = \"nope\"", 1);
        let e = parse(&text).unwrap_err().to_string();
        assert!(
            e.starts_with("scenarios.toml: scenarios[0].reference: unknown reference `nope`"),
            "{e}"
        );
    }

    #[test]
    fn bad_table_is_named() {
        let text = "[references.v]\nkind = \"table\"\ninterpolation = \"linear\"\ndistance_m = [0, 0]\n\
                    speed_mps = [1, 2]\n[[scenarios]]\nname = \"a\"\nterrain = \"T0\"\nreference = \"v\"\n\
                    course_length_m = 10\nmax_duration_s = 10\ncheckpoint = \"final\"\nseed = 1\n";
        let e = parse(text).unwrap_err().to_string();
        assert!(
            e.starts_with("scenarios.toml: references.v.distance_m[1]:"),
            "{e}"
        );
        let e = parse(&text.replace("kind = \"table\"", "kind = \"tabel\""))
            .unwrap_err()
            .to_string();
        assert!(e.contains("references.v") && e.contains("tabel"), "{e}");
    }
}
