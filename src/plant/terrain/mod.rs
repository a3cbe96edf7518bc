//! Ground under the wheels: rigid ground (T0) and Bekker–Wong / Janosi–Hanamoto deformable
//! soil, seeded rocks, and terrain that changes along the course.
//!
//! - [`Soil`]: Bekker–Janosi soil parameters in SI units; [`soils`] is the catalogue of
//!   `soils.csv`.
//! - [`Terrain`]: what one stretch of ground is made of (rigid or a soil).
//! - [`TerrainProfile`]: patches of terrain by path distance plus an optional rock field.
//! - [`TerrainCatalog`]: the named presets of `terrains.toml` (T0–T3) and custom soils.
//! - [`WheelGround`]: a terrain with the wheel geometry folded in, evaluated per physics step.

pub mod bekker;
pub mod catalog;
pub mod profile;
pub mod rigid;
pub mod rocks;
pub mod soils;

use serde::{Deserialize, Serialize};

use crate::config::{Check, ConfigError, Validate};

pub use bekker::{BekkerWheel, SoilContact};
pub use catalog::TerrainCatalog;
pub use profile::{Patch, TerrainProfile};
pub use rigid::RigidGround;
pub use rocks::{RockSettings, Rocks};

/// Bekker pressure–sinkage, Mohr–Coulomb and Janosi–Hanamoto parameters of one soil, SI units.
///
/// Field names in TOML/JSON follow the columns of `soils.csv`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Soil {
    /// Sinkage exponent n [-].
    pub n: f64,
    /// Cohesive modulus k_c [N/m^(n+1)].
    pub k_c: f64,
    /// Frictional modulus k_phi [N/m^(n+2)].
    pub k_phi: f64,
    /// Cohesion c [Pa].
    #[serde(rename = "c")]
    pub c_pa: f64,
    /// Internal friction angle phi [deg].
    pub phi_deg: f64,
    /// Shear deformation modulus K [m].
    #[serde(rename = "K")]
    pub k_shear_m: f64,
}

impl Soil {
    /// The physical bounds the formulas need, as a message naming the broken one.
    pub fn check(&self) -> Result<(), String> {
        let rules: [(&str, f64, f64, f64); 6] = [
            ("n", self.n, 0.01, 2.5),
            ("k_c", self.k_c, 0.0, 1.0e9),
            ("k_phi", self.k_phi, 0.0, 1.0e10),
            ("c", self.c_pa, 0.0, 1.0e6),
            ("phi_deg", self.phi_deg, 0.0, 60.0),
            ("K", self.k_shear_m, 1e-4, 1.0),
        ];
        for (name, v, lo, hi) in rules {
            if !(v.is_finite() && v >= lo && v <= hi) {
                return Err(format!(
                    "{name} = {v} is out of range: must be in [{lo}, {hi}]"
                ));
            }
        }
        if self.k_c + self.k_phi <= 0.0 {
            return Err("k_c and k_phi are both zero: the soil has no bearing strength".into());
        }
        Ok(())
    }
}

impl Validate for Soil {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        check.range("n", self.n, 0.01, 2.5)?;
        check.range("k_c", self.k_c, 0.0, 1.0e9)?;
        check.range("k_phi", self.k_phi, 0.0, 1.0e10)?;
        check.range("c", self.c_pa, 0.0, 1.0e6)?;
        check.range("phi_deg", self.phi_deg, 0.0, 60.0)?;
        check.range("K", self.k_shear_m, 1e-4, 1.0)?;
        if self.k_c + self.k_phi <= 0.0 {
            return Err(check.invalid("k_phi", "k_c and k_phi are both zero: no bearing strength"));
        }
        Ok(())
    }
}

/// What one stretch of ground is made of.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Terrain {
    /// Hard ground: slip–traction curve and rolling resistance.
    Rigid(RigidGround),
    /// Deformable soil: Bekker sinkage and compaction resistance, Janosi traction.
    Deformable(Soil),
}

/// The wheel–ground quantities of one wheel at one load, independent of slip.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct GroundContact {
    /// Static sinkage [m] (0 on rigid ground).
    pub sinkage_m: f64,
    /// Motion resistance magnitude [N]: compaction resistance or rolling resistance.
    pub resistance_n: f64,
    shape: TractionShape,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum TractionShape {
    Rigid { limit_n: f64, slip_scale: f64 },
    Janosi { limit_n: f64, l_over_k: f64 },
}

impl Default for TractionShape {
    fn default() -> Self {
        TractionShape::Janosi {
            limit_n: 0.0,
            l_over_k: 0.0,
        }
    }
}

impl GroundContact {
    /// `(traction, d traction / d slip)` [N] at slip `slip`.
    #[inline]
    pub fn traction(&self, slip: f64) -> (f64, f64) {
        match self.shape {
            TractionShape::Rigid {
                limit_n,
                slip_scale,
            } => rigid::traction_curve(limit_n, slip_scale, slip),
            TractionShape::Janosi { limit_n, l_over_k } => bekker::janosi(limit_n, l_over_k, slip),
        }
    }
}

/// A [`Terrain`] with one wheel's geometry folded in: the model evaluated every physics step.
#[derive(Debug, Clone, Copy)]
pub enum WheelGround {
    Rigid(RigidGround),
    Deformable(BekkerWheel),
}

impl WheelGround {
    pub fn new(terrain: &Terrain, radius_m: f64, width_m: f64) -> Self {
        match terrain {
            Terrain::Rigid(g) => WheelGround::Rigid(*g),
            Terrain::Deformable(s) => {
                WheelGround::Deformable(BekkerWheel::new(s, radius_m, width_m))
            }
        }
    }

    /// Sinkage, resistance and traction curve of one wheel under `load_n`.
    #[inline]
    pub fn contact(&self, load_n: f64) -> GroundContact {
        match self {
            WheelGround::Rigid(g) => GroundContact {
                sinkage_m: 0.0,
                resistance_n: g.rolling_resistance(load_n),
                shape: TractionShape::Rigid {
                    limit_n: g.friction * load_n.max(0.0),
                    slip_scale: g.slip_scale,
                },
            },
            WheelGround::Deformable(w) => {
                let c = w.contact(load_n);
                GroundContact {
                    sinkage_m: c.sinkage_m,
                    resistance_n: c.compaction_resistance_n,
                    shape: TractionShape::Janosi {
                        limit_n: c.traction_limit_n,
                        l_over_k: c.l_over_k,
                    },
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wheel_ground_agrees_with_the_formulas() {
        let soil = soils::by_name("north_gower_clayey_loam_46").unwrap();
        let g = WheelGround::new(&Terrain::Deformable(soil), 0.33, 0.212);
        let c = g.contact(3000.0);
        let z0 = bekker::bekker_sinkage(&soil, 0.33, 0.212, 3000.0);
        let l = bekker::contact_length(0.33, z0);
        assert!((c.sinkage_m - z0).abs() < 1e-12);
        let h = bekker::janosi_traction(&soil, 0.212, l, 3000.0, 0.3);
        assert!((c.traction(0.3).0 - h).abs() < 1e-9);
        let r = RigidGround::default();
        let gr = WheelGround::new(&Terrain::Rigid(r), 0.33, 0.212);
        let cr = gr.contact(3000.0);
        assert_eq!(cr.traction(0.2), r.traction(3000.0, 0.2));
        assert_eq!(cr.resistance_n, r.rolling_resistance(3000.0));
        assert_eq!(cr.sinkage_m, 0.0);
    }

    #[test]
    fn soil_bounds_are_checked() {
        let mut s = soils::by_name("lete_sand").unwrap();
        assert!(s.check().is_ok());
        s.n = 3.0;
        assert!(s.check().unwrap_err().starts_with("n = 3"));
        let z = Soil {
            n: 1.0,
            k_c: 0.0,
            k_phi: 0.0,
            c_pa: 0.0,
            phi_deg: 30.0,
            k_shear_m: 0.01,
        };
        assert!(z.check().is_err());
    }
}
