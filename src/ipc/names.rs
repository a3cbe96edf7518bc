//! Service names: `ac3/<instance>/<topic>` for publish-subscribe and
//! `ac3/<instance>/<topic>/event` for the wake-up event of the same topic.
//!
//! The instance prefix lets several control loops run side by side on one host (parallel
//! training, tests, a HIL bench next to a simulation) without seeing each other's messages.
//! Names are validated once, at setup, so that a typo in `--instance` is a clear error rather
//! than an iceoryx2 failure deep in the service builder.

use std::fmt;

use iceoryx2::prelude::ServiceName;

/// Root of every ac3mpc service name.
pub const SERVICE_ROOT: &str = "ac3";

/// Longest accepted instance name, in bytes.
pub const INSTANCE_NAME_MAX_LEN: usize = 32;

/// Suffix of the event service that wakes the subscribers of a topic.
pub const EVENT_SUFFIX: &str = "event";

/// Why an instance name was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NameError {
    #[error("instance name is empty: use 1 to {INSTANCE_NAME_MAX_LEN} characters of [a-z0-9_-]")]
    Empty,
    #[error(
        "instance name {name:?} is {len} bytes long: at most {INSTANCE_NAME_MAX_LEN} are allowed"
    )]
    TooLong { name: String, len: usize },
    #[error(
        "instance name {name:?} contains {found:?} at byte {position}: only [a-z0-9_-] are allowed"
    )]
    InvalidCharacter {
        name: String,
        found: char,
        position: usize,
    },
    #[error("instance name {name:?} must start with a letter or a digit")]
    InvalidStart { name: String },
    #[error("service name {name:?} is not accepted by iceoryx2: {reason}")]
    Rejected { name: String, reason: String },
}

/// A validated instance name: 1 to [`INSTANCE_NAME_MAX_LEN`] bytes of `[a-z0-9_-]`, starting
/// with a letter or digit. Lower case only, so that names map one to one onto file names on
/// case-insensitive file systems and in systemd unit instances.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct InstanceName(String);

impl InstanceName {
    /// Validates `name`.
    pub fn new(name: &str) -> Result<Self, NameError> {
        if name.is_empty() {
            return Err(NameError::Empty);
        }
        if name.len() > INSTANCE_NAME_MAX_LEN {
            return Err(NameError::TooLong {
                name: name.to_string(),
                len: name.len(),
            });
        }
        for (position, c) in name.char_indices() {
            if !(c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_' || c == '-') {
                return Err(NameError::InvalidCharacter {
                    name: name.to_string(),
                    found: c,
                    position,
                });
            }
        }
        let first = name.as_bytes()[0];
        if !(first.is_ascii_lowercase() || first.is_ascii_digit()) {
            return Err(NameError::InvalidStart {
                name: name.to_string(),
            });
        }
        Ok(Self(name.to_string()))
    }

    /// The name as text.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for InstanceName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::str::FromStr for InstanceName {
    type Err = NameError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::new(s)
    }
}

/// The message streams of one control loop. Each topic is one publish-subscribe service plus
/// one event service carrying its wake-ups.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Topic {
    /// `PlantState`: plant → agent, MPC.
    PlantState,
    /// `AgentAction`: agent → MPC.
    AgentAction,
    /// `MpcPlan`: MPC → agent (used at the next step).
    MpcPlan,
    /// `Command`: MPC → plant.
    Command,
    /// `EpisodeControl`: launcher → all services.
    Episode,
    /// `RunSummary`: plant (or MPC) → launcher.
    Summary,
    /// `MpcReport`: the MPC's own figures of an episode → plant, launcher.
    MpcReport,
    /// `AgentReport`: the agent's own figures of an episode → plant, launcher.
    AgentReport,
}

impl Topic {
    /// Every topic, in pipeline order.
    pub const ALL: [Topic; 8] = [
        Topic::PlantState,
        Topic::AgentAction,
        Topic::MpcPlan,
        Topic::Command,
        Topic::Episode,
        Topic::Summary,
        Topic::MpcReport,
        Topic::AgentReport,
    ];

    /// The last path segment of the topic's service name.
    pub const fn suffix(self) -> &'static str {
        match self {
            Topic::PlantState => "plant_state",
            Topic::AgentAction => "agent_action",
            Topic::MpcPlan => "mpc_plan",
            Topic::Command => "command",
            Topic::Episode => "episode",
            Topic::Summary => "summary",
            Topic::MpcReport => "mpc_report",
            Topic::AgentReport => "agent_report",
        }
    }
}

impl fmt::Display for Topic {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.suffix())
    }
}

/// The publish-subscribe service name of `topic` in `instance`: `ac3/<instance>/<topic>`.
pub fn topic_service_name(instance: &InstanceName, topic: Topic) -> String {
    format!("{SERVICE_ROOT}/{instance}/{}", topic.suffix())
}

/// The event service name of `topic` in `instance`: `ac3/<instance>/<topic>/event`.
pub fn event_service_name(instance: &InstanceName, topic: Topic) -> String {
    format!(
        "{SERVICE_ROOT}/{instance}/{}/{EVENT_SUFFIX}",
        topic.suffix()
    )
}

/// Both iceoryx2 service names of one topic, converted and checked once at setup.
#[derive(Debug, Clone)]
pub struct TopicNames {
    pub topic: Topic,
    pub data: ServiceName,
    pub event: ServiceName,
}

impl TopicNames {
    /// The names of `topic` in `instance`.
    pub fn new(instance: &InstanceName, topic: Topic) -> Result<Self, NameError> {
        Ok(Self {
            topic,
            data: to_service_name(&topic_service_name(instance, topic))?,
            event: to_service_name(&event_service_name(instance, topic))?,
        })
    }
}

fn to_service_name(name: &str) -> Result<ServiceName, NameError> {
    ServiceName::new(name).map_err(|e| NameError::Rejected {
        name: name.to_string(),
        reason: format!("{e:?}"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_valid_instance_names() {
        for name in ["a", "default", "train-07", "bench_2", "0", &"x".repeat(32)] {
            assert_eq!(InstanceName::new(name).unwrap().as_str(), name);
        }
    }

    #[test]
    fn rejects_invalid_instance_names() {
        assert_eq!(InstanceName::new(""), Err(NameError::Empty));
        assert!(matches!(
            InstanceName::new(&"x".repeat(33)),
            Err(NameError::TooLong { len: 33, .. })
        ));
        assert!(matches!(
            InstanceName::new("a/b"),
            Err(NameError::InvalidCharacter {
                found: '/',
                position: 1,
                ..
            })
        ));
        assert!(matches!(
            InstanceName::new("Upper"),
            Err(NameError::InvalidCharacter { found: 'U', .. })
        ));
        assert!(matches!(
            InstanceName::new("a b"),
            Err(NameError::InvalidCharacter { found: ' ', .. })
        ));
        assert!(matches!(
            InstanceName::new("-a"),
            Err(NameError::InvalidStart { .. })
        ));
        let message = InstanceName::new("a.b").unwrap_err().to_string();
        assert!(message.contains("[a-z0-9_-]"), "{message}");
    }

    #[test]
    fn service_names_follow_the_documented_scheme() {
        let instance = InstanceName::new("a").unwrap();
        let expected = [
            "plant_state",
            "agent_action",
            "mpc_plan",
            "command",
            "episode",
            "summary",
        ];
        for (topic, suffix) in Topic::ALL.into_iter().zip(expected) {
            assert_eq!(
                topic_service_name(&instance, topic),
                format!("ac3/a/{suffix}")
            );
            assert_eq!(
                event_service_name(&instance, topic),
                format!("ac3/a/{suffix}/event")
            );
            let names = TopicNames::new(&instance, topic).unwrap();
            assert_eq!(names.data.as_str(), format!("ac3/a/{suffix}"));
        }
    }
}
