//! The JSON form of the six messages in a recording, and its JSON Schema.
//!
//! Each recorded sample is one JSON object with the fields of `docs/messages.md` under their
//! wire names (hops as nested objects `{"publish_ns", "receive_ns"}`, arrays as JSON arrays,
//! scenario names as their 32 bytes). JSON is what Foxglove decodes and plots without a plugin
//! (it has no reader for raw C structs), and `mcap cat --json` prints it. Numbers survive the
//! round trip bit for bit: `serde_json` writes the shortest representation that reads back to
//! the same f64 and is built with `float_roundtrip`, so a replay feeds the services exactly
//! the recorded values. Every integer field is below 2^53 in practice (monotonic stamps are
//! nanoseconds since boot), so JavaScript readers see them exactly as well.
//!
//! The mapping is written once per message by [`json_message!`], which builds the message with
//! a struct literal: a field added to or removed from a message fails to compile here instead
//! of silently dropping out of recordings.

use serde_json::{Map, Value};

use crate::ipc::{
    AgentAction, AgentReport, Command, EpisodeControl, Hop, Message, MpcPlan, MpcReport,
    PlantState, RunSummary,
};

/// A recorded message that does not decode: where and why.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("field `{path}`: {reason}")]
pub struct DecodeError {
    /// Dotted path of the field (`hop.publish_ns`, `state[3]`).
    pub path: String,
    pub reason: String,
}

impl DecodeError {
    fn new(path: &str, reason: impl Into<String>) -> Self {
        Self {
            path: path.to_string(),
            reason: reason.into(),
        }
    }
}

/// A value with a JSON form and a JSON Schema.
pub trait JsonField: Sized {
    /// The JSON form.
    fn to_json(&self) -> Value;
    /// Reads the JSON form back; `path` names the field in errors.
    fn from_json(v: &Value, path: &str) -> Result<Self, DecodeError>;
    /// The JSON Schema of the JSON form.
    fn json_schema() -> Value;
}

impl JsonField for u64 {
    fn to_json(&self) -> Value {
        Value::from(*self)
    }
    fn from_json(v: &Value, path: &str) -> Result<Self, DecodeError> {
        v.as_u64()
            .ok_or_else(|| DecodeError::new(path, format!("{v} is not an unsigned 64-bit integer")))
    }
    fn json_schema() -> Value {
        serde_json::json!({"type": "integer", "minimum": 0})
    }
}

macro_rules! narrow_unsigned {
    ($($t:ty),+) => {$(
        impl JsonField for $t {
            fn to_json(&self) -> Value {
                Value::from(*self)
            }
            fn from_json(v: &Value, path: &str) -> Result<Self, DecodeError> {
                v.as_u64()
                    .and_then(|x| <$t>::try_from(x).ok())
                    .ok_or_else(|| DecodeError::new(
                        path,
                        format!("{v} is not an integer in 0..={}", <$t>::MAX),
                    ))
            }
            fn json_schema() -> Value {
                serde_json::json!({"type": "integer", "minimum": 0, "maximum": <$t>::MAX})
            }
        }
    )+};
}
narrow_unsigned!(u32, u8);

impl JsonField for f64 {
    fn to_json(&self) -> Value {
        // Non-finite values are refused by `validate()` before anything is recorded; should
        // one get here it becomes `null` and fails to decode, loudly.
        Value::from(*self)
    }
    fn from_json(v: &Value, path: &str) -> Result<Self, DecodeError> {
        v.as_f64()
            .ok_or_else(|| DecodeError::new(path, format!("{v} is not a finite number")))
    }
    fn json_schema() -> Value {
        serde_json::json!({"type": "number"})
    }
}

impl<T: JsonField + Copy + Default, const N: usize> JsonField for [T; N] {
    fn to_json(&self) -> Value {
        Value::Array(self.iter().map(JsonField::to_json).collect())
    }
    fn from_json(v: &Value, path: &str) -> Result<Self, DecodeError> {
        let items = v
            .as_array()
            .ok_or_else(|| DecodeError::new(path, "not a JSON array"))?;
        if items.len() != N {
            return Err(DecodeError::new(
                path,
                format!("{} elements, expected {N}", items.len()),
            ));
        }
        let mut out = [T::default(); N];
        for (i, (slot, item)) in out.iter_mut().zip(items).enumerate() {
            *slot = T::from_json(item, &format!("{path}[{i}]"))?;
        }
        Ok(out)
    }
    fn json_schema() -> Value {
        serde_json::json!({
            "type": "array",
            "items": T::json_schema(),
            "minItems": N,
            "maxItems": N,
        })
    }
}

fn join(path: &str, field: &str) -> String {
    if path.is_empty() {
        field.to_string()
    } else {
        format!("{path}.{field}")
    }
}

fn schema_of<S, T: JsonField>(_field: fn(&S) -> &T) -> Value {
    T::json_schema()
}

/// `JsonField` for a message struct from the list of its fields (all of them, in wire order).
macro_rules! json_message {
    ($ty:ident { $($field:ident),+ $(,)? }) => {
        impl JsonField for $ty {
            fn to_json(&self) -> Value {
                let mut m = Map::new();
                $( m.insert(stringify!($field).to_string(), self.$field.to_json()); )+
                Value::Object(m)
            }
            fn from_json(v: &Value, path: &str) -> Result<Self, DecodeError> {
                let obj = v
                    .as_object()
                    .ok_or_else(|| DecodeError::new(path, "not a JSON object"))?;
                Ok($ty {
                    $( $field: {
                        let p = join(path, stringify!($field));
                        let value = obj
                            .get(stringify!($field))
                            .ok_or_else(|| DecodeError::new(&p, "missing"))?;
                        JsonField::from_json(value, &p)?
                    }, )+
                })
            }
            fn json_schema() -> Value {
                let mut properties = Map::new();
                $( properties.insert(
                    stringify!($field).to_string(),
                    schema_of(|m: &$ty| &m.$field),
                ); )+
                serde_json::json!({
                    "type": "object",
                    "properties": properties,
                    "required": [$(stringify!($field)),+],
                })
            }
        }
    };
}

json_message!(Hop {
    publish_ns,
    receive_ns
});
json_message!(PlantState {
    seq,
    episode_id,
    sim_time_s,
    state,
    measured_speed_mps,
    accel_mps2,
    distance_m,
    ref_speed_mps,
    ref_speed_horizon_mps,
    flags,
    reserved,
    hop,
});
json_message!(AgentAction {
    seq,
    episode_id,
    sim_time_s,
    a_rl_cmd,
    lambda_cmd_per_s,
    compute_time_ns,
    flags,
    reserved,
    rejected_messages,
    sequence_errors,
    state_hop,
    hop,
});
json_message!(MpcPlan {
    seq,
    episode_id,
    sim_time_s,
    u_mpc,
    u_horizon,
    speed_horizon_mps,
    solve_time_ns,
    iterations,
    status,
    state_hop,
    action_hop,
    hop,
});
json_message!(Command {
    seq,
    episode_id,
    sim_time_s,
    throttle_brake,
    steer_rate_radps,
    a_mpc_cmd,
    a_rl_cmd,
    flags,
    reserved,
    upstream_rejected,
    upstream_sequence_errors,
    agent_state_hop,
    mpc_state_hop,
    action_hop,
    hop,
});
json_message!(EpisodeControl {
    seq,
    episode_id,
    command,
    controller,
    seed,
    scenario,
    hop,
});
json_message!(RunSummary {
    seq,
    episode_id,
    sim_time_s,
    steps,
    rms_speed_error_mps,
    mean_abs_jerk_mps3,
    agent_fallbacks,
    mpc_fallbacks,
    safe_stops,
    deadline_misses,
    rejected_messages,
    sequence_errors,
    clamped_inputs,
    trajectory_hash,
    controller,
    status,
    flags,
    reserved,
    scenario,
    latency_ns,
    latency_count,
    hop,
});

/// The service report's fields, once for both of its aliases.
macro_rules! json_service_report {
    ($($ty:ident),+) => {
        $(json_message!($ty {
            seq,
            episode_id,
            sim_time_s,
            steps,
            agent_fallbacks,
            mpc_fallbacks,
            safe_stops,
            rejected_messages,
            sequence_errors,
            clamped_inputs,
            pid,
            flags,
            hop,
        });)+
    };
}
json_service_report!(MpcReport, AgentReport);

/// A message that can be recorded: its JSON form plus the wire type name it is recorded under.
pub trait Recordable: Message + JsonField {
    /// The iceoryx2 type name (`ac3mpc/PlantState/v1`), the MCAP schema name.
    fn wire_type_name() -> &'static str {
        // SAFETY: `type_name` only returns the name given in `#[type_name(...)]`.
        unsafe { <Self as iceoryx2::prelude::ZeroCopySend>::type_name() }
    }

    /// The MCAP schema document: the JSON Schema with the type name as its title.
    fn schema_document() -> Vec<u8> {
        let mut schema = Self::json_schema();
        if let Value::Object(m) = &mut schema {
            m.insert(
                "$schema".into(),
                Value::from("https://json-schema.org/draft/2020-12/schema"),
            );
            m.insert("title".into(), Value::from(Self::wire_type_name()));
        }
        serde_json::to_vec(&schema).expect("a JSON value serialises")
    }

    /// The recorded bytes of one message.
    fn encode(&self) -> Vec<u8> {
        serde_json::to_vec(&self.to_json()).expect("a JSON value serialises")
    }

    /// Reads recorded bytes back, then validates the message like a subscriber would.
    fn decode(bytes: &[u8]) -> Result<Self, DecodeError> {
        let value: Value = serde_json::from_slice(bytes)
            .map_err(|e| DecodeError::new("", format!("not JSON: {e}")))?;
        let msg = Self::from_json(&value, "")?;
        msg.validate()
            .map_err(|e| DecodeError::new("", format!("invalid message: {e}")))?;
        Ok(msg)
    }
}

impl Recordable for PlantState {}
impl Recordable for AgentAction {}
impl Recordable for MpcPlan {}
impl Recordable for Command {}
impl Recordable for EpisodeControl {}
impl Recordable for RunSummary {}
impl Recordable for MpcReport {}
impl Recordable for AgentReport {}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn any_f64(rng: &mut impl Rng) -> f64 {
        // Arbitrary bit patterns, finite only: every mantissa and exponent, subnormals too.
        loop {
            let x = f64::from_bits(rng.random());
            if x.is_finite() {
                return x;
            }
        }
    }

    #[test]
    fn every_f64_and_u64_survives_the_json_round_trip_bit_for_bit() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for _ in 0..20_000 {
            let x = any_f64(&mut rng);
            let back = f64::from_json(
                &serde_json::from_slice(&serde_json::to_vec(&x.to_json()).unwrap()).unwrap(),
                "x",
            )
            .unwrap();
            assert_eq!(back.to_bits(), x.to_bits(), "{x:e}");
            let n: u64 = rng.random();
            let back = u64::from_json(
                &serde_json::from_slice(&serde_json::to_vec(&n.to_json()).unwrap()).unwrap(),
                "n",
            )
            .unwrap();
            assert_eq!(back, n);
        }
    }

    #[test]
    fn a_command_round_trips_and_names_a_missing_field() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut c = Command {
            seq: 17,
            episode_id: 3,
            sim_time_s: 1.7,
            throttle_brake: rng.random_range(-1.0..1.0),
            steer_rate_radps: rng.random_range(-0.5..0.5),
            a_mpc_cmd: rng.random_range(-1.0..1.0),
            a_rl_cmd: rng.random_range(-0.3..0.3),
            ..Default::default()
        };
        c.hop.publish_ns = 123_456_789_012;
        assert_eq!(Command::decode(&c.encode()).unwrap(), c);
        let mut v = c.to_json();
        v["hop"].as_object_mut().unwrap().remove("publish_ns");
        let e = Command::decode(&serde_json::to_vec(&v).unwrap()).unwrap_err();
        assert_eq!(e.path, "hop.publish_ns");
        let e = Command::decode(b"{\"seq\": 1").unwrap_err();
        assert!(e.reason.contains("not JSON"), "{e}");
    }

    #[test]
    fn schemas_list_every_field_with_its_shape() {
        let schema: Value = serde_json::from_slice(&PlantState::schema_document()).unwrap();
        assert_eq!(schema["title"], "ac3mpc/PlantState/v1");
        assert_eq!(
            schema["properties"]["ref_speed_horizon_mps"]["maxItems"],
            21
        );
        assert_eq!(schema["properties"]["hop"]["required"][0], "publish_ns");
        assert_eq!(
            schema["required"].as_array().unwrap().len(),
            PlantState::default().to_json().as_object().unwrap().len()
        );
        let schema: Value = serde_json::from_slice(&MpcPlan::schema_document()).unwrap();
        assert_eq!(schema["properties"]["u_horizon"]["items"]["maxItems"], 2);
    }
}
