//! Loading the plant's config files: `vehicle.toml` and `plant.toml` (`terrains.toml` is read
//! by [`super::terrain::TerrainCatalog`]).

use std::path::Path;

use serde::Deserialize;

use crate::config::{self, Check, ConfigError, Validate};

use super::{PlantSettings, VehicleParams};

/// Reads and validates `vehicle.toml`.
pub fn load_vehicle(path: &Path) -> Result<VehicleParams, ConfigError> {
    config::load_file(path)
}

/// The typed `plant.toml`: simulation settings that are not properties of the vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantConfig {
    /// Fixed physics step [s] (1 ms by default).
    pub physics_dt_s: f64,
    /// Default control period for open-loop runs [s]: the plant runs
    /// `round(control_period_s / physics_dt_s)` sub-steps per command.
    pub control_period_s: f64,
    /// Standard deviation of the speed sensor's Gaussian noise [m/s]; 0 turns it off.
    pub sensor_noise_std_mps: f64,
    /// Seed of the sensor noise.
    pub seed: u64,
}

impl Validate for PlantConfig {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        check.range("physics_dt_s", self.physics_dt_s, 1e-5, 0.01)?;
        check.range(
            "control_period_s",
            self.control_period_s,
            self.physics_dt_s,
            10.0,
        )?;
        check.range("sensor_noise_std_mps", self.sensor_noise_std_mps, 0.0, 10.0)
    }
}

impl PlantConfig {
    pub fn settings(&self) -> PlantSettings {
        PlantSettings {
            physics_dt_s: self.physics_dt_s,
            sensor_noise_std_mps: self.sensor_noise_std_mps,
            seed: self.seed,
        }
    }
}

/// Reads and validates `plant.toml`.
pub fn load_plant(path: &Path) -> Result<PlantConfig, ConfigError> {
    config::load_file(path)
}
