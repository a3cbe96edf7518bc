//! `configs/controllers.toml`: observation layouts, action bounds, history lengths and reward
//! weights of the learnt controllers, each tied to the paper's equation.

use std::path::Path;

use serde::Deserialize;

use crate::config::{self, Check, ConfigError, Validate};
use crate::control::disturbance_observer::DisturbanceObserverSettings;
use crate::control::kind::ControllerKind;
use crate::control::reward::{R1Weights, R2Weights, R3Weights};
use crate::reference::RandomProfileSettings;

/// Longest history any observation may carry (bounds the fixed-size ring buffers).
pub const MAX_HISTORY: usize = 16;

/// Settings shared by all controllers.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerSettings {
    /// Control period Ts [s]; must equal the MPC's `ts_s`.
    pub control_period_s: f64,
    /// Speeds enter observations divided by this [m/s].
    pub speed_scale_mps: f64,
    /// Accelerations enter observations divided by this [m/s²].
    pub accel_scale_mps2: f64,
    pub ac: AcSettings,
    pub ac2mpc: Ac2MpcSettings,
    pub ac3mpc: Ac3MpcSettings,
    /// The offset-free MPC baseline's disturbance observer (`[mpc_dob]`); every field defaults,
    /// so files without the table still load.
    #[serde(default)]
    pub mpc_dob: DisturbanceObserverSettings,
    pub training: TrainingSettings,
}

/// The training episodes of the learnt controllers (paper § III: trained on T1 only, over
/// random speed profiles).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainingSettings {
    /// Terrain preset (or ground name) of `terrains.toml` the agents train on.
    pub terrain: String,
    /// Course length of a training episode [m]: reaching it ends (truncates) the episode.
    pub course_length_m: f64,
    /// Time limit of a training episode [s] (truncation).
    pub max_duration_s: f64,
    /// The seeded random smooth reference profiles, one per episode.
    pub profile: RandomProfileSettings,
}

/// AC: PPO alone (paper § II-A, reward eq. 1).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AcSettings {
    /// The action is the whole command u ∈ [−bound, bound].
    pub action_bound: f64,
    /// h_a: past actions observed (and whose σ is penalised in r1).
    pub action_history: usize,
    /// Past speed errors observed.
    pub error_history: usize,
    pub reward: R1Weights,
}

/// AC²MPC: unaware compensation (paper § II-A, reward eq. 2).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ac2MpcSettings {
    /// a_rl ∈ [−bound, bound] (the paper: 0.33).
    pub action_bound: f64,
    /// Past MPC commands observed.
    pub mpc_history: usize,
    /// h_a: past agent actions observed.
    pub action_history: usize,
    /// Past speed errors observed.
    pub error_history: usize,
    pub reward: R2Weights,
}

/// AC³MPC: cooperative compensation (paper § II-B, eqs. 3–5, Algorithm 1).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ac3MpcSettings {
    /// a_rl ∈ [−bound, bound] (the paper: 0.33).
    pub action_bound: f64,
    /// |λ| ≤ this [1/s]: the bounded rate of change of a_rl the MPC extrapolates over its
    /// horizon (eq. 3, ȧ_rl = λ). 0 makes the MPC hold a_rl constant over the horizon (the
    /// shipped value: a finite-difference λ of any useful size closes a period-2 limit cycle
    /// through the MPC, docs/controllers.md).
    pub lambda_max_per_s: f64,
    /// k past MPC commands observed (u_mpc,i−k … u_mpc,i−1).
    pub mpc_history: usize,
    /// k predicted MPC commands observed (û_mpc,i+1 … û_mpc,i+k of the last plan).
    pub predicted_inputs: usize,
    /// h_a: past agent actions observed (shorter than AC²MPC's, as in the paper).
    pub action_history: usize,
    /// Not in the paper: the observation also carries d̂, the estimate of the MPC's model
    /// error by the `[mpc_dob]` Kalman filter, run by the agent on the measured speed and the
    /// applied command (docs/controllers.md). Default false: the paper's layout.
    #[serde(default)]
    pub observe_disturbance: bool,
    /// Whether the observation starts with v and v_ref (the paper's layout, default true).
    /// Without them the policy cannot tie its compensation to the speed at which T1 needed it,
    /// only to what it measures of the model error (e, a_mpc, a_rl, d̂): docs/controllers.md.
    #[serde(default = "default_true")]
    pub observe_speeds: bool,
    /// Not in the paper: the observation also carries the measured longitudinal acceleration
    /// a (divided by `accel_scale_mps2`, as AC's), last. Default false: the paper's layout.
    #[serde(default)]
    pub observe_accel: bool,
    /// Not in the paper: with `observe_accel`, also the k measured accelerations before the
    /// current one (a_{i−k} … a_{i−1}, scaled alike) just before it. Default 0: none.
    #[serde(default)]
    pub accel_history: usize,
    /// Not in the paper: a share of AC³MPC's training episodes on other terrains than
    /// `[training] terrain` (`[ac3mpc.training_mix]`; default none, the paper's protocol).
    #[serde(default)]
    pub training_mix: TerrainMix,
    pub reward: R3Weights,
    /// Not in the paper: a second training phase after the first (`[ac3mpc.fine_tune]`;
    /// default none, one phase as in the paper).
    #[serde(default)]
    pub fine_tune: FineTune,
}

/// A second training phase that `ac3 train --controller` runs after the `--steps` of the
/// first, from the first phase's weights, optimiser state and normalisers: `steps` more env
/// steps, PPO starting again from `learning_rate` (decayed over this phase as `ppo.toml`'s
/// schedule says), with the reward weights of `reward` in place of those of `[reward]`.
///
/// Why a phase and not the same weights from the start: a jerk term in r3 from step 0 is
/// learnt together with the compensation and costs the settled tracking; added once the
/// compensation is learnt, at a small learning rate, it smooths the policy and keeps the
/// tracking (docs/controllers.md, "A fine-tuning phase for the jerk").
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FineTune {
    /// Env steps of the phase (rounded up to whole rollouts); default 0: no second phase.
    #[serde(default)]
    pub steps: u64,
    /// PPO's initial learning rate in the phase; default: `ppo.toml`'s.
    #[serde(default)]
    pub learning_rate: Option<f64>,
    /// Reward weights of the phase that differ from `[reward]` (any of its keys); default none.
    #[serde(default)]
    pub reward: toml::Table,
}

/// Most env steps a fine-tuning phase may run (10⁹: days of training on these machines).
pub const MAX_FINE_TUNE_STEPS: u64 = 1_000_000_000;

impl Ac3MpcSettings {
    /// The reward weights of the fine-tuning phase: `[reward]` with the keys of
    /// `fine_tune.reward` replaced. The error names the key that is not a weight or not a
    /// number.
    pub fn fine_tune_reward(&self) -> Result<R3Weights, String> {
        let mut table = toml::Table::try_from(self.reward).map_err(|e| e.to_string())?;
        for (key, value) in &self.fine_tune.reward {
            if !table.contains_key(key) {
                return Err(format!("`{key}` is not a key of [ac3mpc.reward]"));
            }
            table.insert(key.clone(), value.clone());
        }
        toml::Value::Table(table)
            .try_into()
            .map_err(|e: toml::de::Error| config::one_line(e.message()))
    }
}

/// Further terrains a share of a controller's training episodes run on. Which terrain an
/// episode gets is a function of its seed ([`TerrainMix::index`]), so the in-process trainer
/// and the services' `training` scenario agree.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TerrainMix {
    /// Terrain presets (or ground names) of `terrains.toml`; default none.
    #[serde(default)]
    pub other_terrains: Vec<String>,
    /// Share of the training episodes on `other_terrains` (each equally likely), in [0, 1];
    /// default 0.
    #[serde(default)]
    pub other_terrain_fraction: f64,
}

fn default_true() -> bool {
    true
}

impl ControllerSettings {
    /// The terrain mix of `kind`'s training episodes (only AC³MPC has one; empty otherwise).
    pub fn training_mix(&self, kind: ControllerKind) -> &TerrainMix {
        static NONE: TerrainMix = TerrainMix {
            other_terrains: Vec::new(),
            other_terrain_fraction: 0.0,
        };
        match kind {
            ControllerKind::Ac3Mpc => &self.ac3mpc.training_mix,
            _ => &NONE,
        }
    }

    /// The terrain of `kind`'s training episode drawn from `seed`: `[training] terrain`, or one
    /// of the controller's `training_mix` terrains for a share of the seeds.
    pub fn training_terrain_for(&self, kind: ControllerKind, seed: u64) -> &str {
        let mix = self.training_mix(kind);
        mix.index(seed).map_or(self.training.terrain.as_str(), |i| {
            mix.other_terrains[i].as_str()
        })
    }
}

impl TerrainMix {
    /// `None` for the `[training] terrain`, `Some(i)` for `other_terrains[i]`: for a share
    /// `other_terrain_fraction` of the seeds, each of `other_terrains` equally likely. A hash of
    /// the seed decides (not its low bits), independent of the reference drawn from it.
    pub fn index(&self, seed: u64) -> Option<usize> {
        if self.other_terrains.is_empty() || self.other_terrain_fraction <= 0.0 {
            return None;
        }
        let mut z = seed ^ 0x6A09_E667_F3BC_C909;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        // 53 high bits as a uniform number in [0, 1).
        let x = (z >> 11) as f64 / (1u64 << 53) as f64;
        if x >= self.other_terrain_fraction {
            return None;
        }
        let n = self.other_terrains.len();
        Some(((x / self.other_terrain_fraction) * n as f64).min(n as f64 - 1.0) as usize)
    }
}

impl ControllerSettings {
    /// Loads and checks `controllers.toml`.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        config::load_file(path)
    }
}

fn history(check: &Check<'_>, field: &str, n: usize, min: i64) -> Result<(), ConfigError> {
    check.int_range(field, n as i64, min, MAX_HISTORY as i64)
}

impl Validate for ControllerSettings {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        check.range("control_period_s", self.control_period_s, 1e-3, 1.0)?;
        check.positive("speed_scale_mps", self.speed_scale_mps)?;
        check.positive("accel_scale_mps2", self.accel_scale_mps2)?;

        let c = check.nested("ac");
        c.range("action_bound", self.ac.action_bound, 0.01, 1.0)?;
        history(&c, "action_history", self.ac.action_history, 1)?;
        history(&c, "error_history", self.ac.error_history, 1)?;
        self.ac.reward.validate(&c.nested("reward"))?;

        let c = check.nested("ac2mpc");
        c.range("action_bound", self.ac2mpc.action_bound, 0.01, 1.0)?;
        history(&c, "mpc_history", self.ac2mpc.mpc_history, 1)?;
        history(&c, "action_history", self.ac2mpc.action_history, 1)?;
        history(&c, "error_history", self.ac2mpc.error_history, 1)?;
        self.ac2mpc.reward.validate(&c.nested("reward"))?;

        let c = check.nested("ac3mpc");
        c.range("action_bound", self.ac3mpc.action_bound, 0.01, 1.0)?;
        c.range("lambda_max_per_s", self.ac3mpc.lambda_max_per_s, 0.0, 100.0)?;
        history(&c, "mpc_history", self.ac3mpc.mpc_history, 1)?;
        history(&c, "predicted_inputs", self.ac3mpc.predicted_inputs, 1)?;
        history(&c, "action_history", self.ac3mpc.action_history, 1)?;
        history(&c, "accel_history", self.ac3mpc.accel_history, 0)?;
        if self.ac3mpc.accel_history > 0 && !self.ac3mpc.observe_accel {
            return Err(c.invalid(
                "accel_history",
                "needs observe_accel = true (the past accelerations lead the current one)",
            ));
        }
        self.ac3mpc.reward.validate(&c.nested("reward"))?;
        let mix = &self.ac3mpc.training_mix;
        let m = c.nested("training_mix");
        m.range(
            "other_terrain_fraction",
            mix.other_terrain_fraction,
            0.0,
            1.0,
        )?;
        if mix.other_terrain_fraction > 0.0 && mix.other_terrains.is_empty() {
            return Err(m.invalid(
                "other_terrains",
                "must name at least one terrain when other_terrain_fraction > 0",
            ));
        }
        let fine_tune = &self.ac3mpc.fine_tune;
        let f = c.nested("fine_tune");
        if fine_tune.steps > MAX_FINE_TUNE_STEPS {
            return Err(f.out_of_range(
                "steps",
                fine_tune.steps,
                format!("in [0, {MAX_FINE_TUNE_STEPS}]"),
            ));
        }
        if let Some(lr) = fine_tune.learning_rate {
            f.range("learning_rate", lr, 1e-8, 1.0)?;
        }
        let weights = self
            .ac3mpc
            .fine_tune_reward()
            .map_err(|m| f.invalid("reward", m))?;
        weights.validate(&f.nested("reward"))?;

        self.mpc_dob.validate(&check.nested("mpc_dob"))?;

        let c = check.nested("training");
        if self.training.terrain.is_empty() {
            return Err(c.invalid("terrain", "must name a terrain preset"));
        }
        c.range(
            "course_length_m",
            self.training.course_length_m,
            1.0,
            100_000.0,
        )?;
        c.range(
            "max_duration_s",
            self.training.max_duration_s,
            1.0,
            86_400.0,
        )?;
        let p = c.nested("profile");
        self.training.profile.validate(&p)?;
        if self.training.profile.length_m < self.training.course_length_m {
            return Err(p.out_of_range(
                "length_m",
                self.training.profile.length_m,
                format!(
                    ">= training.course_length_m = {}",
                    self.training.course_length_m
                ),
            ));
        }
        Ok(())
    }
}

/// The shipped `controllers.toml`, parsed (for unit tests of the modules that use it).
#[cfg(test)]
pub(crate) fn shipped() -> ControllerSettings {
    config::parse_str(
        include_str!("../../configs/controllers.toml"),
        Path::new("controllers.toml"),
        config::Format::Toml,
    )
    .expect("the shipped controllers.toml is valid")
}

#[cfg(test)]
mod tests {
    use super::*;

    const SHIPPED: &str = include_str!("../../configs/controllers.toml");

    fn parse(text: &str) -> Result<ControllerSettings, ConfigError> {
        config::parse_str(text, Path::new("controllers.toml"), config::Format::Toml)
    }

    /// The error of the shipped file with its first `from` replaced by `to`.
    fn refused(from: &str, to: &str) -> String {
        parse(&SHIPPED.replacen(from, to, 1))
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn shipped_file_is_valid() {
        let s = parse(SHIPPED).unwrap();
        assert_eq!(s.ac3mpc.action_bound, 0.33);
        assert!(s.ac3mpc.action_history < s.ac2mpc.action_history);
    }

    #[test]
    fn bad_history_names_the_field_and_bound() {
        let e = refused("predicted_inputs = 5", "predicted_inputs = 40");
        assert_eq!(
            e,
            "controllers.toml: ac3mpc.predicted_inputs = 40 is out of range: must be in [1, 16]"
        );
        let e = refused("w31 =", "w3l =");
        assert!(
            e.starts_with("controllers.toml: ac3mpc.reward") && e.contains("w3l"),
            "{e}"
        );
    }

    #[test]
    fn training_terrain_mix_follows_the_seed_and_its_share() {
        let mut s = parse(SHIPPED).unwrap();
        let t1 = s.training.terrain.clone();
        s.ac3mpc.training_mix = TerrainMix::default();
        let ac3 = ControllerKind::Ac3Mpc;
        assert!((0..1000).all(|seed| s.training_terrain_for(ac3, seed) == t1));
        let t = &mut s.ac3mpc.training_mix;
        t.other_terrains = vec!["T0".into(), "T3".into()];
        t.other_terrain_fraction = 0.25;
        let n = 20_000u64;
        let counts = (0..n).fold([0usize; 3], |mut c, seed| {
            c[t.index(seed).map_or(0, |i| i + 1)] += 1;
            c
        });
        let share = |k: usize| counts[k] as f64 / n as f64;
        assert!((share(0) - 0.75).abs() < 0.015, "{counts:?}");
        assert!((share(1) - 0.125).abs() < 0.01, "{counts:?}");
        assert!((share(2) - 0.125).abs() < 0.01, "{counts:?}");
        assert_eq!(t.index(7), t.index(7));
        t.other_terrain_fraction = 1.0;
        assert!((0..1000).all(|seed| s.training_terrain_for(ac3, seed) != t1));
        // Only AC³MPC has a mix: the others train on [training] terrain whatever the seed.
        for kind in [ControllerKind::Ac, ControllerKind::Ac2Mpc] {
            assert!((0..1000).all(|seed| s.training_terrain_for(kind, seed) == t1));
        }
    }

    #[test]
    fn training_terrain_mix_is_checked() {
        assert_eq!(
            refused("other_terrains = [\"T0\"]", "other_terrains = []"),
            "controllers.toml: ac3mpc.training_mix.other_terrains: must name at least one terrain when other_terrain_fraction > 0"
        );
        assert_eq!(
            refused(
                "other_terrain_fraction = 0.25",
                "other_terrain_fraction = 1.5"
            ),
            "controllers.toml: ac3mpc.training_mix.other_terrain_fraction = 1.5 is out of range: must be in [0, 1]"
        );
    }

    #[test]
    fn mpc_dob_table_is_optional_and_checked() {
        let shipped = parse(SHIPPED).unwrap();
        assert_eq!(shipped.mpc_dob, DisturbanceObserverSettings::default());
        let start = SHIPPED
            .find("[mpc_dob]")
            .expect("shipped file has [mpc_dob]");
        let end = start + SHIPPED[start..].find("\n[training]").unwrap();
        let without = format!("{}{}", &SHIPPED[..start], &SHIPPED[end..]);
        assert!(!without.contains("mpc_dob"));
        assert_eq!(parse(&without).unwrap().mpc_dob, shipped.mpc_dob);
        assert_eq!(
            refused("measurement_noise_mps = 0.05", "measurement_noise_mps = 0"),
            "controllers.toml: mpc_dob.measurement_noise_mps = 0 is out of range: must be in [0.0001, 10]"
        );
    }

    #[test]
    fn fine_tune_reward_replaces_only_its_keys() {
        let s = parse(SHIPPED).unwrap();
        let phase = &s.ac3mpc.fine_tune;
        assert_eq!((phase.steps, phase.learning_rate), (100_000, Some(1e-4)));
        let w = s.ac3mpc.fine_tune_reward().unwrap();
        assert_eq!(w.w38, 0.12);
        assert_eq!(s.ac3mpc.reward.w38, 0.0, "the first phase keeps [reward]");
        assert_eq!(R3Weights { w38: 0.0, ..w }, s.ac3mpc.reward);

        // Without the table: one phase, the [reward] weights.
        let start = SHIPPED.find("[ac3mpc.fine_tune]").unwrap();
        let end = start + SHIPPED[start..].find("\n# MPC+DOB").unwrap();
        let without = parse(&format!("{}{}", &SHIPPED[..start], &SHIPPED[end..])).unwrap();
        assert_eq!(without.ac3mpc.fine_tune, FineTune::default());
        assert_eq!(
            without.ac3mpc.fine_tune_reward().unwrap(),
            without.ac3mpc.reward
        );
    }

    #[test]
    fn bad_fine_tune_names_the_field_and_bound() {
        let f = "controllers.toml: ac3mpc.fine_tune";
        for (from, to, error) in [
            (
                "w38 = 0.12",
                "w38 = -0.1",
                ".reward.w38 = -0.1 is out of range: must be a finite number >= 0",
            ),
            (
                "w38 = 0.12",
                "w83 = 0.1",
                ".reward: `w83` is not a key of [ac3mpc.reward]",
            ),
            (
                "learning_rate = 1e-4",
                "learning_rate = 0",
                ".learning_rate = 0 is out of range: must be in [0.00000001, 1]",
            ),
            (
                "steps = 100000",
                "steps = 2000000000",
                ".steps = 2000000000 is out of range: must be in [0, 1000000000]",
            ),
        ] {
            assert_eq!(refused(from, to), format!("{f}{error}"));
        }
        let e = refused("w38 = 0.12", "w38 = \"a lot\"");
        assert!(
            e.starts_with(&format!("{f}.reward: invalid type: string")),
            "{e}"
        );
        let e = refused("steps = 100000", "stpes = 100000");
        assert!(e.starts_with(f) && e.contains("stpes"), "{e}");
    }
}
