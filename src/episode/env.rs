//! The learnt controllers as training environments (`rl::env::Env`): plant on the training
//! terrain + a seeded random smooth reference + the controller's MPC, stepped with the same
//! [`ControlStep`] as the evaluation loop.
//!
//! One env step is one control step of Algorithm 1: the action is the agent's raw output for
//! state i, the observation returned is the one of state i + 1 (built from the plan the MPC just
//! made), the reward is r1, r2 or r3 scored on state i + 1. Episodes end at the course length or
//! the time limit, both reported as `truncated` (the task itself has no terminal state, so PPO
//! bootstraps the value of the last state).

use crate::control::agent_stage::AgentOutput;
use crate::control::kind::ControllerKind;
use crate::control::observation::Observer;
use crate::control::settings::ControllerSettings;
use crate::episode::closed_loop::ControlStep;
use crate::episode::setup::{Episode, Setup, SetupError};
use crate::mpc::MpcError;
use crate::plant::terrain::TerrainProfile;
use crate::reference::SpeedProfile;
use crate::rl::env::{Env, Space, Transition};

/// Observations are scaled to O(1) by the observer; these bounds only document the range (they
/// are stored in checkpoints and must be finite).
const OBS_BOUND: f32 = 100.0;

/// Why a controller env could not be built.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("{0} has no agent to train")]
    NotLearnt(ControllerKind),
    #[error("training terrain `{terrain}` is not in terrains.toml; known: {known}")]
    UnknownTerrain { terrain: String, known: String },
    #[error(transparent)]
    Setup(#[from] SetupError),
    #[error("mpc: {0}")]
    Mpc(#[from] MpcError),
}

/// The observation and action spaces of learnt controller `kind` (the layout checkpoints are
/// checked against). Panics for the MPC and MPC+DOB, which have no agent.
pub fn spaces(kind: ControllerKind, settings: &ControllerSettings) -> (Space, Space) {
    // The layout's names do not depend on the model gain the observer's filter runs with.
    let names = Observer::new(kind, settings, 1.0).names();
    let n = names.len();
    let observation_space = Space::new(names, vec![-OBS_BOUND; n], vec![OBS_BOUND; n])
        .expect("observer layouts are non-empty");
    let (action_name, bound) = match kind {
        ControllerKind::Ac => ("u", settings.ac.action_bound),
        ControllerKind::Ac2Mpc => ("a_rl", settings.ac2mpc.action_bound),
        ControllerKind::Ac3Mpc => ("a_rl", settings.ac3mpc.action_bound),
        ControllerKind::Mpc | ControllerKind::MpcDob => {
            panic!("the {kind} controller has no agent")
        }
    };
    let action_space = Space::new(
        vec![action_name.to_string()],
        vec![-bound as f32],
        vec![bound as f32],
    )
    .expect("bounds are ordered");
    (observation_space, action_space)
}

/// A learnt controller on the training terrain.
#[derive(Debug)]
pub struct ControllerEnv {
    kind: ControllerKind,
    control: ControlStep,
    observer: Observer,
    /// The episode of each training terrain: `[training] terrain` first, then the
    /// controller's `training_mix` terrains in order; `active` is the one the current episode
    /// runs on.
    episodes: Vec<Episode>,
    active: usize,
    mix: crate::control::settings::TerrainMix,
    profile_settings: crate::reference::RandomProfileSettings,
    observation_space: Space,
    action_space: Space,
}

impl ControllerEnv {
    /// The env of learnt controller `kind` with the `[training]` settings of `setup`.
    pub fn new(setup: &Setup, kind: ControllerKind) -> Result<Self, EnvError> {
        if !kind.uses_agent() {
            return Err(EnvError::NotLearnt(kind));
        }
        let training = &setup.controllers.training;
        let mix = setup.controllers.training_mix(kind).clone();
        let mut episodes = Vec::with_capacity(1 + mix.other_terrains.len());
        for name in std::iter::once(&training.terrain).chain(&mix.other_terrains) {
            let terrain: TerrainProfile =
                setup
                    .terrains
                    .profile(name)
                    .ok_or_else(|| EnvError::UnknownTerrain {
                        terrain: name.clone(),
                        known: setup.terrains.names().join(", "),
                    })?;
            episodes.push(Episode::new(
                setup.plant(terrain, 0)?,
                SpeedProfile::Constant { speed_mps: 0.0 },
                training.course_length_m,
                training.max_duration_s,
                setup.control_period_s(),
            ));
        }
        let observer = Observer::new(kind, &setup.controllers, setup.mpc.accel_gain);
        let (observation_space, action_space) = spaces(kind, &setup.controllers);
        Ok(Self {
            kind,
            control: ControlStep::new(kind, &setup.controllers, &setup.mpc)?,
            observer,
            episodes,
            active: 0,
            mix,
            profile_settings: training.profile,
            observation_space,
            action_space,
        })
    }

    /// The controller trained.
    pub fn kind(&self) -> ControllerKind {
        self.kind
    }

    /// The current episode (plant, reference).
    pub fn episode(&self) -> &Episode {
        &self.episodes[self.active]
    }

    fn write_observation(&self, obs: &mut [f32]) {
        let m = self.episode().measurement();
        self.observer
            .observe(&m, self.control.predicted_a_mpc(), obs);
    }
}

impl Env for ControllerEnv {
    fn observation_space(&self) -> &Space {
        &self.observation_space
    }

    fn action_space(&self) -> &Space {
        &self.action_space
    }

    /// A new random smooth reference, training terrain and sensor noise from `seed`; the
    /// vehicle at rest.
    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        self.active = self.mix.index(seed).map_or(0, |i| i + 1);
        let episode = &mut self.episodes[self.active];
        episode.profile = SpeedProfile::random_smooth(seed, &self.profile_settings);
        episode.plant.reset(seed);
        self.control.reset();
        self.observer.reset();
        self.write_observation(obs);
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Transition {
        let episode = &mut self.episodes[self.active];
        let m = episode.measurement();
        let out = AgentOutput::from_raw(
            self.kind,
            self.control.settings(),
            self.observer.last_action(),
            action[0],
        );
        let outcome = self
            .control
            .step(episode, &m, out, Some(&mut self.observer));
        self.write_observation(obs);
        Transition {
            reward: outcome.reward as f32,
            terminated: false,
            truncated: self.episode().end().is_some(),
        }
    }
}
