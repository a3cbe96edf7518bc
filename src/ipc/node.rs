//! The iceoryx2 node of a service process: created with iceoryx2's signal handling disabled
//! (ctrlc owns SIGINT/SIGTERM and the services decide how to shut down), and with the stale
//! resources of dead nodes removed first, so that a restart after `kill -9` never fails on
//! leftovers.

use std::path::{Path, PathBuf};
use std::time::Duration;

use iceoryx2::config::Config;
use iceoryx2::prelude::{FileName, FilePath, NodeBuilder, NodeName, SignalHandlingMode};
use iceoryx2::prelude::{Node, SemanticString};
use iceoryx2::service::Service;

use super::IpcService;
use super::channel::{ChannelSettings, Publisher, Subscriber, TopicMonitor};
use super::error::IpcError;
use super::messages::Message;
use super::names::InstanceName;
use super::wait::{WaitMode, WaitSettings};

/// Sets iceoryx2's log level from `IOX2_LOG_LEVEL` or, when unset, to `Error`, so that the
/// services' stderr carries only ac3mpc's one-line errors (iceoryx2 warns, for example, when it
/// falls back to its built-in config). Process-wide; call once at start.
pub fn init_iceoryx2_logging() {
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
}

/// How long the start-up cleanup waits for a dead node that another process is cleaning.
pub const DEFAULT_CLEANUP_TIMEOUT: Duration = Duration::from_millis(500);

/// Where and how a service process joins its instance.
#[derive(Debug, Clone)]
pub struct IpcSettings {
    /// The loop this process belongs to (`ac3/<instance>/...`).
    pub instance: InstanceName,
    /// The iceoryx2 node name, for `iox2 node list` (e.g. `ac3-plant`).
    pub node_name: String,
    /// iceoryx2 configuration; `None` uses iceoryx2's global config (its config file or
    /// built-in defaults).
    pub config: Option<Config>,
    /// Cleanup wait for dead nodes being cleaned by another process.
    pub cleanup_timeout: Duration,
}

impl IpcSettings {
    /// Settings with iceoryx2's global config.
    pub fn new(instance: InstanceName, node_name: &str) -> Self {
        Self {
            instance,
            node_name: node_name.to_string(),
            config: None,
            cleanup_timeout: DEFAULT_CLEANUP_TIMEOUT,
        }
    }

    /// Uses the iceoryx2 config file `path` (e.g. `configs/iceoryx2.toml`).
    pub fn with_config_file(mut self, path: &Path) -> Result<Self, IpcError> {
        let config_error = |reason: String| IpcError::Config {
            path: path.to_path_buf(),
            reason,
        };
        let text = path
            .to_str()
            .ok_or_else(|| config_error("path is not UTF-8".into()))?;
        let file = FilePath::new(text.as_bytes())
            .map_err(|e| config_error(format!("invalid path: {e:?}")))?;
        let config = Config::from_file(&file).map_err(|e| config_error(format!("{e:?}")))?;
        self.config = Some(config);
        Ok(self)
    }

    /// Prefixes every file iceoryx2 creates (shared memory in `/dev/shm`, sockets, node files)
    /// with `prefix` instead of `iox2_`. Processes only see each other with equal prefixes;
    /// tests use a unique prefix to find and check their own files.
    pub fn with_resource_prefix(mut self, prefix: &str) -> Result<Self, IpcError> {
        let mut config = self
            .config
            .take()
            .unwrap_or_else(|| Config::global_config().clone());
        config.global.prefix = FileName::new(prefix.as_bytes()).map_err(|e| IpcError::Config {
            path: PathBuf::from("<resource prefix>"),
            reason: format!("prefix {prefix:?} is not a valid file name: {e:?}"),
        })?;
        self.config = Some(config);
        Ok(self)
    }

    /// Keeps iceoryx2's node, service and socket files under `dir` instead of
    /// `/tmp/iceoryx2/` (shared memory stays in `/dev/shm`). The systemd units use their
    /// `RuntimeDirectory=` (`/run/ac3mpc/iceoryx2`), since each unit has a private `/tmp`.
    pub fn with_root_dir(mut self, dir: &Path) -> Result<Self, IpcError> {
        let config_error = |reason: String| IpcError::Config {
            path: dir.to_path_buf(),
            reason,
        };
        let mut text = dir
            .to_str()
            .ok_or_else(|| config_error("path is not UTF-8".into()))?
            .to_string();
        if !text.starts_with('/') {
            return Err(config_error(
                "the iceoryx2 root must be an absolute path".into(),
            ));
        }
        if !text.ends_with('/') {
            text.push('/');
        }
        let root = iceoryx2::prelude::Path::new(text.as_bytes())
            .map_err(|e| config_error(format!("invalid path: {e:?}")))?;
        let mut config = self
            .config
            .take()
            .unwrap_or_else(|| Config::global_config().clone());
        config.global.set_root_path(&root);
        self.config = Some(config);
        Ok(self)
    }

    /// The resource prefix in effect.
    pub fn resource_prefix(&self) -> String {
        let config = self.config.as_ref().unwrap_or(Config::global_config());
        config.global.prefix.to_string()
    }
}

/// Outcome of a dead-node cleanup.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CleanupReport {
    /// Dead nodes whose resources were removed.
    pub cleaned: u64,
    /// Dead nodes that could not be cleaned (insufficient permissions, or busy elsewhere).
    pub failed: u64,
}

/// A process's connection to its instance: the iceoryx2 node, and the factory of its
/// publishers and subscribers. `S` is the iceoryx2 service flavour of the node and of every
/// port it creates: [`IpcService`] (single-threaded) unless a caller needs ports it can
/// move between threads (see the module docs of [`super`]).
#[derive(Debug)]
pub struct IpcNode<S: Service = IpcService> {
    node: Node<S>,
    instance: InstanceName,
    startup_cleanup: CleanupReport,
    /// The episode Resets this node's subscribers accepted (see `channel::EpisodeEpoch`).
    epoch: super::channel::SharedEpoch,
}

impl IpcNode {
    /// Creates the node (signal handling disabled) and removes the resources of dead nodes.
    pub fn open(settings: &IpcSettings) -> Result<Self, IpcError> {
        Self::open_flavour(settings)
    }
}

impl<S: Service> IpcNode<S> {
    /// [`IpcNode::open`] with the service flavour `S`, e.g.
    /// `IpcNode::<iceoryx2::service::ipc_threadsafe::Service>::open_flavour`: its ports are
    /// `Send` and talk to the [`IpcService`] ports of other processes (same shared memory).
    pub fn open_flavour(settings: &IpcSettings) -> Result<Self, IpcError> {
        let node_error = |reason: String| IpcError::Node {
            name: settings.node_name.clone(),
            reason,
        };
        let name = NodeName::new(&settings.node_name)
            .map_err(|e| node_error(format!("invalid node name: {e:?}")))?;
        let mut config = settings
            .config
            .clone()
            .unwrap_or_else(|| Config::global_config().clone());
        // The cleanup is done explicitly below, with a timeout and a report.
        config.global.node.cleanup_dead_nodes_on_creation = false;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<S>()
            .map_err(|e| node_error(format!("{e:?}")))?;
        let state = node.blocking_cleanup_dead_nodes(settings.cleanup_timeout);
        Ok(Self {
            node,
            instance: settings.instance.clone(),
            startup_cleanup: CleanupReport {
                cleaned: state.cleanups,
                failed: state.failed_cleanups,
            },
            epoch: Default::default(),
        })
    }

    /// The instance this node serves.
    pub fn instance(&self) -> &InstanceName {
        &self.instance
    }

    /// What the start-up cleanup removed.
    pub fn startup_cleanup(&self) -> CleanupReport {
        self.startup_cleanup
    }

    /// Removes the resources of nodes that died since (e.g. before re-opening a topic whose
    /// publisher was killed).
    pub fn cleanup_dead_nodes(&self) -> CleanupReport {
        let state = self.node.try_cleanup_dead_nodes();
        CleanupReport {
            cleaned: state.cleanups,
            failed: state.failed_cleanups,
        }
    }

    /// A publisher of `M` on `ac3/<instance>/<M::TOPIC>`. `mode` must match the topic's
    /// subscribers (`spin` publishers do not notify).
    pub fn publisher<M: Message>(&self, mode: WaitMode) -> Result<Publisher<M, S>, IpcError> {
        Publisher::create(
            &self.node,
            &self.instance,
            mode,
            ChannelSettings::for_topic(M::TOPIC),
        )
    }

    /// A publisher of `M` on a topic sized by `settings` (which creates the topic if it does
    /// not exist yet, else must not ask for more than it has). With more than one publisher
    /// slot a second publisher can join a topic; the subscribers accept only one of them per
    /// episode (see [`super::Subscriber`]). Tests model an intruder on the host this way.
    pub fn publisher_with_settings<M: Message>(
        &self,
        mode: WaitMode,
        settings: ChannelSettings,
    ) -> Result<Publisher<M, S>, IpcError> {
        Publisher::create(&self.node, &self.instance, mode, settings)
    }

    /// A subscriber of `M` that waits as `wait` says and keeps the topic's `buffer_size`
    /// samples (the latest value on the data topics): what a consumer acts on.
    pub fn subscriber<M: Message>(&self, wait: WaitSettings) -> Result<Subscriber<M, S>, IpcError> {
        let buffer = ChannelSettings::for_topic(M::TOPIC).buffer_size;
        Subscriber::create(&self.node, &self.instance, wait, self.epoch.clone(), buffer)
    }

    /// A subscriber of `M` that queues up to the topic's `max_buffer_size` samples
    /// ([`super::RECORDER_BUFFER`] on the data topics): a recorder, which must write every
    /// sample, drains the queue when it gets the CPU back instead of finding only the newest.
    /// The publishers still never wait (safe overflow): past that many samples the oldest is
    /// replaced and the loss is counted from the sequence numbers.
    pub fn recording_subscriber<M: Message>(
        &self,
        wait: WaitSettings,
    ) -> Result<Subscriber<M, S>, IpcError> {
        let buffer = ChannelSettings::for_topic(M::TOPIC).max_buffer_size;
        Subscriber::create(&self.node, &self.instance, wait, self.epoch.clone(), buffer)
    }

    /// A port-less view of `M`'s topic (who is subscribed); creates the topic if needed.
    pub fn monitor<M: Message>(&self, mode: WaitMode) -> Result<TopicMonitor<M, S>, IpcError> {
        TopicMonitor::open(&self.node, &self.instance, mode)
    }

    /// The underlying iceoryx2 node, for patterns this module does not wrap.
    pub fn iceoryx2_node(&self) -> &Node<S> {
        &self.node
    }
}
