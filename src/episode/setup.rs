//! Everything a closed-loop run needs from `configs/`, loaded and cross-checked once, and the
//! episode built from a scenario. Shared by training, `ac3 eval`, `ac3 run` and the services.

use std::path::{Path, PathBuf};

use crate::config::{Check, ConfigError};
use crate::control::command::CommandParts;
use crate::control::mpc_stage::MeasuredState;
use crate::control::observation::Measurement;
use crate::control::settings::ControllerSettings;
use crate::eval::scenario::{Scenario, ScenarioCatalog};
use crate::mpc::MpcSettings;
use crate::plant::config::{PlantConfig, load_plant, load_vehicle};
use crate::plant::terrain::{TerrainCatalog, TerrainProfile};
use crate::plant::{Plant, PlantCommand, PlantSettings, VehicleParams, VehicleState};
use crate::reference::SpeedProfile;

/// The loaded config directory.
#[derive(Debug, Clone)]
pub struct Setup {
    pub dir: PathBuf,
    pub vehicle: VehicleParams,
    pub plant: PlantConfig,
    pub terrains: TerrainCatalog,
    pub mpc: MpcSettings,
    pub controllers: ControllerSettings,
    pub scenarios: ScenarioCatalog,
}

/// Why an episode could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum SetupError {
    #[error("{0}")]
    Config(#[from] ConfigError),
    #[error("plant: {0}")]
    Plant(#[from] crate::plant::PlantError),
}

impl Setup {
    /// Loads `vehicle.toml`, `plant.toml`, `terrains.toml`, `mpc.toml`, `controllers.toml` and
    /// `scenarios.toml` from `dir`, and checks what must agree between them: the control period
    /// of the controllers and the MPC, and every scenario's terrain.
    pub fn load(dir: &Path) -> Result<Self, ConfigError> {
        let setup = Self {
            dir: dir.to_path_buf(),
            vehicle: load_vehicle(&dir.join("vehicle.toml"))?,
            plant: load_plant(&dir.join("plant.toml"))?,
            terrains: TerrainCatalog::load(&dir.join("terrains.toml"))?,
            mpc: MpcSettings::load(&dir.join("mpc.toml"))?,
            controllers: ControllerSettings::load(&dir.join("controllers.toml"))?,
            scenarios: ScenarioCatalog::load(&dir.join("scenarios.toml"))?,
        };
        let controllers_file = dir.join("controllers.toml");
        let check = Check::new(&controllers_file);
        let ts = setup.controllers.control_period_s;
        if (ts - setup.mpc.ts_s).abs() > 1e-12 {
            return Err(check.invalid(
                "control_period_s",
                format!("{ts} s must equal mpc.toml ts_s = {} s", setup.mpc.ts_s),
            ));
        }
        let c = &setup.controllers;
        let named = std::iter::once(("training", "terrain".to_string(), &c.training.terrain))
            .chain(
                c.ac3mpc
                    .training_mix
                    .other_terrains
                    .iter()
                    .enumerate()
                    .map(|(i, t)| ("ac3mpc.training_mix", format!("other_terrains[{i}]"), t)),
            );
        for (table, field, terrain) in named {
            if setup.terrains.profile(terrain).is_none() {
                return Err(check.nested(table).invalid(
                    &field,
                    format!(
                        "unknown terrain `{terrain}`; known: {}",
                        setup.terrains.names().join(", ")
                    ),
                ));
            }
        }
        let scenarios_file = dir.join("scenarios.toml");
        let check = Check::new(&scenarios_file);
        for (i, s) in setup.scenarios.all().iter().enumerate() {
            if setup.terrains.get(&s.spec.terrain).is_none() {
                return Err(check.nested(format!("scenarios[{i}]")).invalid(
                    "terrain",
                    format!(
                        "unknown terrain `{}`; known: {}",
                        s.spec.terrain,
                        setup.terrains.names().join(", ")
                    ),
                ));
            }
        }
        Ok(setup)
    }

    /// Control period Ts [s].
    pub fn control_period_s(&self) -> f64 {
        self.controllers.control_period_s
    }

    /// The plant for a terrain profile, seeded.
    pub fn plant(&self, terrain: TerrainProfile, seed: u64) -> Result<Plant, SetupError> {
        let settings = PlantSettings {
            seed,
            ..self.plant.settings()
        };
        Ok(Plant::new(&self.vehicle, terrain, settings)?)
    }

    /// The episode of a scenario (its terrain, reference, course and seed).
    pub fn episode(&self, scenario: &Scenario) -> Result<Episode, SetupError> {
        let terrain = self
            .terrains
            .get(&scenario.spec.terrain)
            .expect("scenario terrains are checked in Setup::load");
        Ok(Episode::new(
            self.plant(terrain, scenario.spec.seed)?,
            scenario.profile.clone(),
            scenario.spec.course_length_m,
            scenario.spec.max_duration_s,
            self.control_period_s(),
        ))
    }
}

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EpisodeEnd {
    /// The vehicle travelled the whole course.
    Finished,
    /// The time limit ran out first (truncation, in RL terms).
    TimedOut,
}

/// A plant driving one course against one reference profile.
#[derive(Debug, Clone)]
pub struct Episode {
    pub plant: Plant,
    pub profile: SpeedProfile,
    pub course_length_m: f64,
    pub max_duration_s: f64,
    pub control_period_s: f64,
}

impl Episode {
    /// An episode from its parts; the plant should be freshly reset.
    pub fn new(
        plant: Plant,
        profile: SpeedProfile,
        course_length_m: f64,
        max_duration_s: f64,
        control_period_s: f64,
    ) -> Self {
        Self {
            plant,
            profile,
            course_length_m,
            max_duration_s,
            control_period_s,
        }
    }

    /// The plant's current state.
    pub fn state(&self) -> &VehicleState {
        self.plant.state()
    }

    /// What the controllers measure now: sensor speed, reference at the current distance,
    /// mean acceleration of the last step.
    pub fn measurement(&self) -> Measurement {
        measurement(self.plant.state(), &self.profile)
    }

    /// The MPC's measured state `[s_x, s_y, yaw, δ, v]` with the sensor's speed.
    pub fn measured_state(&self) -> MeasuredState {
        measured_state(self.plant.state())
    }

    /// The reference over the MPC horizon from the current distance (N + 1 values into `out`).
    pub fn reference_horizon(&self, out: &mut [f64]) {
        self.profile
            .fill_horizon(self.plant.state().distance_m, self.control_period_s, out);
    }

    /// Applies `command` for one control period.
    pub fn step(&mut self, command: &CommandParts) -> &VehicleState {
        let cmd = PlantCommand {
            throttle_brake: command.throttle_brake,
            steering_rate_radps: command.steering_rate_radps,
        };
        self.plant.step(&cmd, self.control_period_s)
    }

    /// Whether the episode is over, and how.
    pub fn end(&self) -> Option<EpisodeEnd> {
        let s = self.plant.state();
        if s.distance_m >= self.course_length_m {
            Some(EpisodeEnd::Finished)
        } else if s.time_s >= self.max_duration_s - 1e-9 {
            Some(EpisodeEnd::TimedOut)
        } else {
            None
        }
    }
}

/// The controllers' measurement of a plant state against a profile (shared with the services,
/// which only have the state message).
pub fn measurement(state: &VehicleState, profile: &SpeedProfile) -> Measurement {
    Measurement {
        speed_mps: state.measured_speed_mps,
        ref_speed_mps: profile.speed_at(state.distance_m),
        accel_mps2: state.accel_mps2,
    }
}

/// The MPC's measured state of a plant state.
pub fn measured_state(state: &VehicleState) -> MeasuredState {
    [
        state.x_m,
        state.y_m,
        state.yaw_rad,
        state.steer_rad,
        state.measured_speed_mps,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped() -> PathBuf {
        PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/configs"))
    }

    #[test]
    fn shipped_configs_load_and_agree() {
        let setup = Setup::load(&shipped()).unwrap();
        assert_eq!(setup.control_period_s(), setup.mpc.ts_s);
        let scenario = setup.scenarios.get("T3_V").unwrap();
        let mut episode = setup.episode(scenario).unwrap();
        assert_eq!(episode.end(), None);
        let m = episode.measurement();
        assert_eq!(m.ref_speed_mps, scenario.profile.speed_at(0.0));
        let full = CommandParts {
            throttle_brake: 1.0,
            ..Default::default()
        };
        for _ in 0..20 {
            episode.step(&full);
        }
        assert!(episode.state().speed_mps > 0.5);
    }

    #[test]
    fn mismatched_control_period_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        for entry in std::fs::read_dir(shipped()).unwrap() {
            let entry = entry.unwrap();
            if entry.path().is_file() {
                std::fs::copy(entry.path(), dir.path().join(entry.file_name())).unwrap();
            }
        }
        let path = dir.path().join("controllers.toml");
        let text = std::fs::read_to_string(&path).unwrap();
        std::fs::write(
            &path,
            text.replacen("control_period_s = 0.1", "control_period_s = 0.05", 1),
        )
        .unwrap();
        let e = Setup::load(dir.path()).unwrap_err().to_string();
        assert!(
            e.ends_with(
                "controllers.toml: control_period_s: 0.05 s must equal mpc.toml ts_s = 0.1 s"
            ),
            "{e}"
        );
    }
}
