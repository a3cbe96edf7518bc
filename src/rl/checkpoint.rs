//! Checkpoints: one safetensors file with the actor, the critic, the normalisers and the
//! optimiser state, plus metadata in the header's `__metadata__` map.
//!
//! Metadata keys (all strings; lists and objects as JSON): `format` (= [`FORMAT`]),
//! `format_version`, `env`, `observation_names`, `observation_low`, `observation_high`,
//! `action_names`, `action_low`, `action_high`, `policy` (the [`PolicyConfig`]), `steps_trained`,
//! `config_hash` (hex of [`TrainConfig::hash`](super::config::TrainConfig::hash)), `seed`,
//! `obs_norm` (enabled, clip, epsilon, count), `ret_norm_count`, `adam_step`.
//!
//! Tensors: the model parameters under their names (`actor.0.weight`, ..., F32),
//! `obs_norm.mean`/`obs_norm.var` (F64), optionally `ret_norm.mean`/`ret_norm.var` (F64) and
//! `adam.m`/`adam.v` (F32, the flat parameter order).
//!
//! A checkpoint only makes sense for the observation layout it was trained on: loading it for an
//! environment with other names, order or bounds is refused with an error naming the file and
//! the first difference. Files are written atomically (temporary file, then rename).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, TensorView};
use serde::{Deserialize, Serialize};

use super::config::PolicyConfig;
use super::env::Space;
use super::inference::Policy;
use super::normalizer::{ObsNormalizer, RunningMeanStd};
use super::policy::{NamedParam, policy_net_from_params};
use super::ppo::Adam;

/// Value of the `format` metadata key.
pub const FORMAT: &str = "ac3mpc-ppo";
/// Value of the `format_version` metadata key this code writes and reads.
pub const FORMAT_VERSION: u32 = 1;

/// A checkpoint that cannot be written, read or used.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// The file could not be read or written.
    #[error("{file}: {action}: {source}")]
    Io {
        file: PathBuf,
        action: &'static str,
        #[source]
        source: std::io::Error,
    },
    /// The file is not a valid checkpoint of this format.
    #[error("{file}: not a valid {FORMAT} checkpoint: {message}")]
    Format { file: PathBuf, message: String },
    /// The checkpoint was trained for another observation or action layout.
    #[error("{file}: {what} mismatch: checkpoint has {checkpoint}, expected {expected}")]
    LayoutMismatch {
        file: PathBuf,
        what: String,
        checkpoint: String,
        expected: String,
    },
}

/// Normaliser settings stored as JSON metadata.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct ObsNormMeta {
    enabled: bool,
    clip: f32,
    epsilon: f64,
    count: f64,
}

/// Everything a checkpoint holds.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    /// Name of the environment (the `ppo.toml` section).
    pub env: String,
    /// Observation layout and bounds.
    pub observation: Space,
    /// Action layout and bounds.
    pub action: Space,
    /// Network architecture.
    pub policy: PolicyConfig,
    /// Env steps trained so far.
    pub steps_trained: u64,
    /// Hash of the training config.
    pub config_hash: u64,
    /// Seed of the run that wrote it.
    pub seed: u64,
    /// Model parameters, in the model's order.
    pub params: Vec<NamedParam>,
    /// Observation normaliser.
    pub obs_norm: ObsNormalizer,
    /// Return statistics of the reward normaliser, if used.
    pub ret_norm: Option<RunningMeanStd>,
    /// Optimiser state, to resume training.
    pub adam: Option<Adam>,
}

fn f32_bytes(x: &[f32]) -> Vec<u8> {
    x.iter().flat_map(|v| v.to_le_bytes()).collect()
}

fn f64_bytes(x: &[f64]) -> Vec<u8> {
    x.iter().flat_map(|v| v.to_le_bytes()).collect()
}

fn json<T: Serialize>(v: &T) -> String {
    serde_json::to_string(v).expect("metadata serialises")
}

/// Writes `bytes` to `path` through a temporary file in the same directory and a rename,
/// synced ([`replace_durably`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let io = |source| CheckpointError::Io {
        file: path.to_path_buf(),
        action: "cannot write",
        source,
    };
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path.file_name().ok_or_else(|| {
        io(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "not a file path",
        ))
    })?;
    let tmp = dir.join(format!(
        ".{}.tmp{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    replace_durably(&tmp, path, bytes).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        io(e)
    })
}

/// Writes `bytes` to `tmp`, syncs it, renames it to `path` and syncs the directory, so that
/// after a crash or power loss `path` is either the old file or the complete new one (a
/// rename alone may reach the disk before the data it names).
pub fn replace_durably(tmp: &Path, path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    let mut file = std::fs::File::create(tmp)?;
    file.write_all(bytes)?;
    file.sync_all()?;
    drop(file);
    std::fs::rename(tmp, path)?;
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::File::open(dir)?.sync_all()
}

/// `bytes` (a safetensors file) with the keys of its JSON header sorted. safetensors writes
/// the metadata in the order of a `HashMap`, which is seeded differently in every process;
/// sorted, the file's bytes are a function of the checkpoint alone, so two runs with the same
/// seed and config leave byte-identical files. Readers do not depend on the order (tensors are
/// located by their offsets).
fn sorted_header(bytes: Vec<u8>) -> Vec<u8> {
    use std::collections::BTreeMap;
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8-byte length")) as usize;
    let mut header: BTreeMap<String, serde_json::Value> =
        serde_json::from_slice(&bytes[8..8 + n]).expect("safetensors writes a JSON object");
    if let Some(meta) = header.get_mut("__metadata__") {
        let sorted: BTreeMap<String, String> =
            serde_json::from_value(meta.take()).expect("metadata is a string map");
        *meta = serde_json::to_value(sorted).expect("a string map serialises");
    }
    let mut json = serde_json::to_vec(&header).expect("a JSON object serialises");
    // safetensors aligns the data to 8 bytes, padding the header with spaces.
    json.resize(json.len().next_multiple_of(8), b' ');
    let mut out = Vec::with_capacity(8 + json.len() + bytes.len() - 8 - n);
    out.extend_from_slice(&(json.len() as u64).to_le_bytes());
    out.extend_from_slice(&json);
    out.extend_from_slice(&bytes[8 + n..]);
    out
}

impl Checkpoint {
    /// Serialises to safetensors bytes (the same bytes for the same checkpoint).
    pub fn to_bytes(&self) -> Result<Vec<u8>, safetensors::SafeTensorError> {
        let mut owned: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
        for p in &self.params {
            owned.push((
                p.name.clone(),
                Dtype::F32,
                p.shape.clone(),
                f32_bytes(&p.data),
            ));
        }
        let d = self.obs_norm.stats.dim();
        owned.push((
            "obs_norm.mean".into(),
            Dtype::F64,
            vec![d],
            f64_bytes(&self.obs_norm.stats.mean),
        ));
        owned.push((
            "obs_norm.var".into(),
            Dtype::F64,
            vec![d],
            f64_bytes(&self.obs_norm.stats.var),
        ));
        if let Some(r) = &self.ret_norm {
            owned.push((
                "ret_norm.mean".into(),
                Dtype::F64,
                vec![1],
                f64_bytes(&r.mean),
            ));
            owned.push((
                "ret_norm.var".into(),
                Dtype::F64,
                vec![1],
                f64_bytes(&r.var),
            ));
        }
        if let Some(a) = &self.adam {
            owned.push((
                "adam.m".into(),
                Dtype::F32,
                vec![a.m.len()],
                f32_bytes(&a.m),
            ));
            owned.push((
                "adam.v".into(),
                Dtype::F32,
                vec![a.v.len()],
                f32_bytes(&a.v),
            ));
        }
        let mut meta = HashMap::new();
        meta.insert("format".to_string(), FORMAT.to_string());
        meta.insert("format_version".into(), FORMAT_VERSION.to_string());
        meta.insert("env".into(), self.env.clone());
        meta.insert("observation_names".into(), json(&self.observation.names));
        meta.insert("observation_low".into(), json(&self.observation.low));
        meta.insert("observation_high".into(), json(&self.observation.high));
        meta.insert("action_names".into(), json(&self.action.names));
        meta.insert("action_low".into(), json(&self.action.low));
        meta.insert("action_high".into(), json(&self.action.high));
        meta.insert("policy".into(), json(&self.policy));
        meta.insert("steps_trained".into(), self.steps_trained.to_string());
        meta.insert("config_hash".into(), format!("{:016x}", self.config_hash));
        meta.insert("seed".into(), self.seed.to_string());
        meta.insert(
            "obs_norm".into(),
            json(&ObsNormMeta {
                enabled: self.obs_norm.enabled,
                clip: self.obs_norm.clip,
                epsilon: self.obs_norm.epsilon,
                count: self.obs_norm.stats.count,
            }),
        );
        if let Some(r) = &self.ret_norm {
            meta.insert("ret_norm_count".into(), json(&r.count));
        }
        if let Some(a) = &self.adam {
            meta.insert("adam_step".into(), a.t.to_string());
            meta.insert("adam_hyper".into(), json(&[a.beta1, a.beta2, a.eps]));
        }
        let views = owned
            .iter()
            .map(|(n, dt, shape, bytes)| {
                Ok((n.clone(), TensorView::new(*dt, shape.clone(), bytes)?))
            })
            .collect::<Result<Vec<_>, safetensors::SafeTensorError>>()?;
        safetensors::serialize(views, Some(meta)).map(sorted_header)
    }

    /// Writes the checkpoint atomically to `path`.
    pub fn save(&self, path: &Path) -> Result<(), CheckpointError> {
        let bytes = self.to_bytes().map_err(|e| CheckpointError::Format {
            file: path.to_path_buf(),
            message: e.to_string(),
        })?;
        write_atomic(path, &bytes)
    }

    /// Reads and checks a checkpoint file.
    pub fn load(path: &Path) -> Result<Self, CheckpointError> {
        let bytes = std::fs::read(path).map_err(|source| CheckpointError::Io {
            file: path.to_path_buf(),
            action: "cannot read",
            source,
        })?;
        Self::from_bytes(&bytes, path)
    }

    /// Parses safetensors bytes (`path` labels errors).
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self, CheckpointError> {
        let r = Reader::new(bytes, path)?;
        if r.get("format")? != FORMAT {
            return Err(r.bad(format!("format is `{}`", r.get("format")?)));
        }
        let version: u32 = r.parse("format_version")?;
        if version != FORMAT_VERSION {
            return Err(r.bad(format!(
                "format_version {version}, this build reads {FORMAT_VERSION}"
            )));
        }
        let observation = r.space("observation")?;
        let action = r.space("action")?;
        let policy: PolicyConfig = r.parse("policy")?;
        let steps_trained: u64 = r.parse("steps_trained")?;
        let config_hash = u64::from_str_radix(r.get("config_hash")?, 16)
            .map_err(|e| r.bad(format!("metadata `config_hash`: {e}")))?;
        let seed: u64 = r.parse("seed")?;
        let params = r.params(&policy)?;
        // The structure must agree with the metadata, or the inference copy would read garbage.
        let net = policy_net_from_params(&params, policy.activation)
            .map_err(|e| r.bad(format!("parameters: {e}")))?;
        let (od, ad) = (observation.dim(), action.dim());
        if net.obs_dim() != od || net.act_dim() != ad {
            return Err(r.bad(format!(
                "networks are {}→{} but the metadata spaces are {od}→{ad}",
                net.obs_dim(),
                net.act_dim()
            )));
        }
        let obs_norm = r.obs_norm(od)?;
        let ret_norm = r.ret_norm()?;
        let adam = r.adam(params.iter().map(|p| p.data.len()).sum())?;
        Ok(Self {
            env: r.get("env")?.clone(),
            observation,
            action,
            policy,
            steps_trained,
            config_hash,
            seed,
            params,
            obs_norm,
            ret_norm,
            adam,
        })
    }

    /// Refuses a checkpoint whose observation or action layout differs from the environment's
    /// (`path` labels the error).
    pub fn check_layout(
        &self,
        path: &Path,
        observation: &Space,
        action: &Space,
    ) -> Result<(), CheckpointError> {
        let mismatch = |what: &str, c: String, e: String| CheckpointError::LayoutMismatch {
            file: path.to_path_buf(),
            what: what.to_string(),
            checkpoint: c,
            expected: e,
        };
        for (what, c, e) in [
            ("observation", &self.observation, observation),
            ("action", &self.action, action),
        ] {
            if c.names != e.names {
                return Err(mismatch(
                    &format!("{what} layout"),
                    format!("{} {:?}", c.names.len(), c.names),
                    format!("{} {:?}", e.names.len(), e.names),
                ));
            }
            if c.low != e.low || c.high != e.high {
                return Err(mismatch(
                    &format!("{what} bounds"),
                    format!("low {:?} high {:?}", c.low, c.high),
                    format!("low {:?} high {:?}", e.low, e.high),
                ));
            }
        }
        Ok(())
    }

    /// The deployable, allocation-free policy of this checkpoint.
    pub fn policy(&self) -> super::Result<Policy> {
        let net = policy_net_from_params(&self.params, self.policy.activation)?;
        Policy::new(net, self.obs_norm.clone(), self.action.clone())
    }
}

/// The parts of a safetensors checkpoint, read with errors that name the file and the key.
struct Reader<'a> {
    path: &'a Path,
    meta: HashMap<String, String>,
    tensors: safetensors::SafeTensors<'a>,
}

impl<'a> Reader<'a> {
    fn new(bytes: &'a [u8], path: &'a Path) -> Result<Self, CheckpointError> {
        let bad = |message: String| Self::format_error(path, message);
        let (_, header) =
            safetensors::SafeTensors::read_metadata(bytes).map_err(|e| bad(e.to_string()))?;
        let tensors =
            safetensors::SafeTensors::deserialize(bytes).map_err(|e| bad(e.to_string()))?;
        let meta = header
            .metadata()
            .clone()
            .ok_or_else(|| bad("no __metadata__ in the header".into()))?;
        Ok(Self {
            path,
            meta,
            tensors,
        })
    }

    /// Metadata values are quoted in messages: control characters are escaped to keep one line.
    fn format_error(path: &Path, message: String) -> CheckpointError {
        CheckpointError::Format {
            file: path.to_path_buf(),
            message: crate::config::escape_controls(message),
        }
    }

    fn bad(&self, message: String) -> CheckpointError {
        Self::format_error(self.path, message)
    }

    fn get(&self, key: &str) -> Result<&String, CheckpointError> {
        self.meta
            .get(key)
            .ok_or_else(|| self.bad(format!("metadata key `{key}` missing")))
    }

    /// A JSON metadata value.
    fn parse<T: serde::de::DeserializeOwned>(&self, key: &str) -> Result<T, CheckpointError> {
        self.parse_value(self.get(key)?, key)
    }

    fn parse_value<T: serde::de::DeserializeOwned>(
        &self,
        value: &str,
        key: &str,
    ) -> Result<T, CheckpointError> {
        serde_json::from_str(value).map_err(|e| self.bad(format!("metadata `{key}`: {e}")))
    }

    /// The observation or action space stored as `<prefix>_names`, `_low`, `_high`.
    fn space(&self, prefix: &str) -> Result<Space, CheckpointError> {
        let part = |suffix: &str| self.get(&format!("{prefix}_{suffix}"));
        let names: Vec<String> = self.parse_value(part("names")?, prefix)?;
        let low: Vec<f32> = self.parse_value(part("low")?, prefix)?;
        let high: Vec<f32> = self.parse_value(part("high")?, prefix)?;
        Space::new(names, low, high).ok_or_else(|| self.bad(format!("inconsistent {prefix} space")))
    }

    /// A tensor's shape and raw little-endian bytes, of the expected dtype.
    fn tensor(&self, name: &str, dtype: Dtype) -> Result<(Vec<usize>, Vec<u8>), CheckpointError> {
        let t = self
            .tensors
            .tensor(name)
            .map_err(|_| self.bad(format!("tensor `{name}` missing")))?;
        if t.dtype() != dtype {
            return Err(self.bad(format!(
                "tensor `{name}` is {:?}, expected {dtype:?}",
                t.dtype()
            )));
        }
        Ok((t.shape().to_vec(), t.data().to_vec()))
    }

    fn f32s(&self, name: &str) -> Result<(Vec<usize>, Vec<f32>), CheckpointError> {
        let (shape, b) = self.tensor(name, Dtype::F32)?;
        let data = b
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        Ok((shape, data))
    }

    fn f64s(&self, name: &str) -> Result<Vec<f64>, CheckpointError> {
        let (_, b) = self.tensor(name, Dtype::F64)?;
        Ok(b.chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect())
    }

    /// The actor's and the critic's layers (weight, bias) and the actor's log σ, in order.
    fn params(&self, policy: &PolicyConfig) -> Result<Vec<NamedParam>, CheckpointError> {
        let mut params = Vec::new();
        let mut push = |name: String| -> Result<(), CheckpointError> {
            let (shape, data) = self.f32s(&name)?;
            params.push(NamedParam { name, shape, data });
            Ok(())
        };
        for prefix in ["actor", "critic"] {
            for k in 0..=policy.hidden_sizes.len() {
                for part in ["weight", "bias"] {
                    push(format!("{prefix}.{k}.{part}"))?;
                }
            }
            if prefix == "actor" {
                push("actor.log_std".into())?;
            }
        }
        Ok(params)
    }

    fn obs_norm(&self, width: usize) -> Result<ObsNormalizer, CheckpointError> {
        let meta: ObsNormMeta = self.parse("obs_norm")?;
        let (mean, var) = (self.f64s("obs_norm.mean")?, self.f64s("obs_norm.var")?);
        if mean.len() != width || var.len() != width {
            return Err(self.bad("obs_norm tensors do not match the observation width".into()));
        }
        Ok(ObsNormalizer {
            stats: RunningMeanStd {
                mean,
                var,
                count: meta.count,
            },
            clip: meta.clip,
            epsilon: meta.epsilon,
            enabled: meta.enabled,
        })
    }

    fn ret_norm(&self) -> Result<Option<RunningMeanStd>, CheckpointError> {
        let Some(c) = self.meta.get("ret_norm_count") else {
            return Ok(None);
        };
        let count: f64 = self.parse_value(c, "ret_norm_count")?;
        Ok(Some(RunningMeanStd {
            mean: self.f64s("ret_norm.mean")?,
            var: self.f64s("ret_norm.var")?,
            count,
        }))
    }

    /// Adam's state, whose moments must cover `n_params` parameters.
    fn adam(&self, n_params: usize) -> Result<Option<Adam>, CheckpointError> {
        let Some(s) = self.meta.get("adam_step") else {
            return Ok(None);
        };
        let t: u64 = self.parse_value(s, "adam_step")?;
        let h: [f64; 3] = self.parse("adam_hyper")?;
        let (_, m) = self.f32s("adam.m")?;
        let (_, v) = self.f32s("adam.v")?;
        if m.len() != n_params || v.len() != n_params {
            return Err(self.bad("adam moments do not match the parameter count".into()));
        }
        Ok(Some(Adam {
            m,
            v,
            t,
            beta1: h[0],
            beta2: h[1],
            eps: h[2],
        }))
    }
}
