//! Named terrain presets (`configs/terrains.toml`): T0 rigid, T1 loose sand, T2 sandy and
//! rocky, T3 clay loam, plus any custom ones, and custom soils next to the catalogue's.
//!
//! ```toml
//! [rigid]                       # the ground called "rigid" in patches
//! friction = 0.75
//! rolling_resistance_coefficient = 0.0308
//! slip_scale = 0.05
//!
//! [soils.my_sand]               # optional custom soils, fields as in soils.csv
//! n = 1.0
//! k_c = 1.0e3
//! k_phi = 1.5e6
//! c = 1.0e3
//! phi_deg = 28.0
//! K = 0.02
//!
//! [presets.T2]
//! description = "sandy and rocky"
//! patches = [{ start_m = 0.0, ground = "lete_sand" }]
//! rocks = { seed = 2, start_m = 5.0, spacing_m = 4.0, length_m = 0.8, amplitude_m = 0.08,
//!           min_height_fraction = 0.3, course_length_m = 5000.0 }
//! ```

use std::collections::BTreeMap;
use std::path::Path;

use serde::Deserialize;

use crate::config::{self, Check, ConfigError, Format, Validate};

use super::{Patch, RigidGround, RockSettings, Rocks, Soil, Terrain, TerrainProfile, soils};

/// The name of rigid ground in `patches`.
pub const RIGID: &str = "rigid";

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct TerrainsFile {
    rigid: RigidGround,
    #[serde(default)]
    soils: BTreeMap<String, Soil>,
    presets: BTreeMap<String, PresetSpec>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct PresetSpec {
    #[serde(default)]
    description: String,
    patches: Vec<PatchSpec>,
    rocks: Option<RockSettings>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct PatchSpec {
    start_m: f64,
    ground: String,
}

impl TerrainsFile {
    fn ground(&self, name: &str) -> Option<Terrain> {
        if name == RIGID {
            return Some(Terrain::Rigid(self.rigid));
        }
        self.soils
            .get(name)
            .copied()
            .or_else(|| soils::by_name(name))
            .map(Terrain::Deformable)
    }

    fn ground_names(&self) -> Vec<String> {
        let mut names = vec![RIGID.to_string()];
        names.extend(soils::names().into_iter().map(String::from));
        names.extend(self.soils.keys().cloned());
        names
    }
}

impl Validate for TerrainsFile {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        self.rigid.validate(&check.nested("rigid"))?;
        for (name, soil) in &self.soils {
            let c = check.nested("soils");
            if name == RIGID || soils::by_name(name).is_some() {
                return Err(c.invalid(
                    name,
                    "a custom soil must not reuse the name of rigid ground or of a soils.csv soil",
                ));
            }
            soil.validate(&c.nested(name))?;
        }
        if self.presets.is_empty() {
            return Err(check.invalid("presets", "at least one preset is required"));
        }
        for (name, preset) in &self.presets {
            let c = check.nested("presets").nested(name);
            if preset.patches.is_empty() {
                return Err(c.invalid("patches", "at least one patch is required"));
            }
            for (i, p) in preset.patches.iter().enumerate() {
                let pc = c.nested(format!("patches[{i}]"));
                pc.range("start_m", p.start_m, -1.0e7, 1.0e7)?;
                if i > 0 && p.start_m <= preset.patches[i - 1].start_m {
                    return Err(
                        pc.invalid("start_m", "patches must have strictly increasing start_m")
                    );
                }
                if self.ground(&p.ground).is_none() {
                    return Err(pc.invalid(
                        "ground",
                        format!(
                            "unknown ground `{}`; known: {}",
                            p.ground,
                            self.ground_names().join(", ")
                        ),
                    ));
                }
            }
            if let Some(r) = &preset.rocks {
                r.validate(&c.nested("rocks"))?;
            }
        }
        Ok(())
    }
}

/// The presets and custom soils of one `terrains.toml`.
#[derive(Debug, Clone)]
pub struct TerrainCatalog {
    file: TerrainsFile,
}

impl TerrainCatalog {
    /// Reads and validates `terrains.toml`.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        Ok(Self {
            file: config::load_file(path)?,
        })
    }

    /// Parses a document labelled `file` in errors.
    pub fn parse(text: &str, file: &Path) -> Result<Self, ConfigError> {
        Ok(Self {
            file: config::parse_str(text, file, Format::Toml)?,
        })
    }

    /// Preset names, sorted.
    pub fn names(&self) -> Vec<&str> {
        self.file.presets.keys().map(String::as_str).collect()
    }

    /// The one-line description of a preset.
    pub fn description(&self, name: &str) -> Option<&str> {
        self.file.presets.get(name).map(|p| p.description.as_str())
    }

    /// The profile of preset `name` (rocks generated from their seed).
    pub fn get(&self, name: &str) -> Option<TerrainProfile> {
        let preset = self.file.presets.get(name)?;
        let patches = preset
            .patches
            .iter()
            .map(|p| {
                // grounds are validated at load time
                self.file.ground(&p.ground).map(|terrain| Patch {
                    start_m: p.start_m,
                    terrain,
                })
            })
            .collect::<Option<Vec<_>>>()?;
        let mut profile = TerrainProfile::from_patches(patches).ok()?.with_name(name);
        if let Some(r) = preset.rocks {
            profile = profile.with_rocks(Rocks::generate(r));
        }
        Some(profile)
    }

    /// A preset by name, else a uniform profile of the ground (`rigid` or a soil) by name.
    pub fn profile(&self, name: &str) -> Option<TerrainProfile> {
        self.get(name).or_else(|| {
            self.file
                .ground(name)
                .map(|t| TerrainProfile::uniform(t).with_name(name))
        })
    }

    /// A soil by name: custom soils of this file, then the catalogue.
    pub fn soil(&self, name: &str) -> Option<Soil> {
        self.file
            .soils
            .get(name)
            .copied()
            .or_else(|| soils::by_name(name))
    }

    /// All soil names: the catalogue's in file order, then the custom ones.
    pub fn soil_names(&self) -> Vec<String> {
        let mut names: Vec<String> = soils::names().into_iter().map(String::from).collect();
        names.extend(self.file.soils.keys().cloned());
        names
    }

    /// The rigid-ground parameters.
    pub fn rigid(&self) -> RigidGround {
        self.file.rigid
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DOC: &str = r#"
[rigid]
friction = 0.75
rolling_resistance_coefficient = 0.0308
slip_scale = 0.05

[soils.wet]
n = 1.0
k_c = 1.0e3
k_phi = 1.5e6
c = 1.0e3
phi_deg = 28.0
K = 0.02

[presets.A]
patches = [{ start_m = 0.0, ground = "rigid" }, { start_m = 20.0, ground = "wet" }]

[presets.B]
description = "rocky"
patches = [{ start_m = 0.0, ground = "lete_sand" }]
rocks = { seed = 1, start_m = 5.0, spacing_m = 4.0, length_m = 0.8, amplitude_m = 0.08, min_height_fraction = 0.3, course_length_m = 100.0 }
"#;

    fn parse(text: &str) -> Result<TerrainCatalog, ConfigError> {
        TerrainCatalog::parse(text, Path::new("terrains.toml"))
    }

    #[test]
    fn presets_and_custom_soils() {
        let c = parse(DOC).unwrap();
        assert_eq!(c.names(), vec!["A", "B"]);
        let a = c.get("A").unwrap();
        assert_eq!(a.patches().len(), 2);
        assert!(matches!(a.patches()[1].terrain, Terrain::Deformable(s) if s.n == 1.0));
        assert!(c.get("B").unwrap().rocks().is_some());
        assert_eq!(c.description("B"), Some("rocky"));
        assert!(c.soil("wet").is_some() && c.soil("lete_sand").is_some());
        assert!(c.profile("snow_us").is_some());
        assert!(c.profile("rigid").is_some());
        assert!(c.profile("nope").is_none());
        assert_eq!(c.soil_names().last().map(String::as_str), Some("wet"));
    }

    #[test]
    fn errors_name_file_and_field() {
        let e = parse(&DOC.replace("\"wet\" }", "\"mud\" }"))
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("terrains.toml: presets.A.patches[1].ground: unknown ground `mud`"),
            "{e}"
        );
        let e = parse(&DOC.replace("amplitude_m = 0.08", "amplitude_m = 2.0"))
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("terrains.toml: presets.B.rocks.amplitude_m = 2"),
            "{e}"
        );
        let e = parse(&DOC.replace("phi_deg = 28.0", "phi_deg = 95.0"))
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("terrains.toml: soils.wet.phi_deg = 95"),
            "{e}"
        );
        let e = parse(&DOC.replace("[soils.wet]", "[soils.lete_sand]"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("soils.lete_sand"), "{e}");
        let e = parse(&DOC.replace("slip_scale", "slip_scal"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("terrains.toml: rigid") && e.contains("slip_scal"),
            "{e}"
        );
        let e = parse(&DOC.replace("start_m = 20.0", "start_m = 0.0"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("presets.A.patches[1].start_m"), "{e}");
    }
}
