//! `srpo-server` as a library: [`run`] serves the newest valid model of a directory over
//! iceoryx2 request-response until SIGINT/SIGTERM (or a stop flag), so tests and embedders
//! start the real server in-process or as a child.
//!
//! Layout: [`access`] decides which files of the model directory may be read at all (owner,
//! mode, no path outside the directory); [`actor`] is what computes an answer (SRPO's policy or a diffusion sampler);
//! [`registry`] holds the served model (behind an `ArcSwap`, so a reload is one
//! pointer swap and in-flight requests finish on the version they started with) and every
//! version of the model directory, with the operator's pin; [`reload`] is the watcher thread
//! that rescans the directory on inotify events and on a polling interval; [`cleanup`] is the
//! thread that frees dead clients' slots; `serve` runs the
//! request loop in spin or block mode and the status and control services; [`stats`] keeps
//! the counters and the service-time histogram; [`metrics`] serves them to Prometheus.
#![forbid(unsafe_code)]
#![deny(missing_docs)]

pub mod access;
pub mod actor;
mod answer;
pub mod cleanup;
pub mod config_file;
pub mod metrics;
pub mod registry;
pub mod reload;
mod serve;
pub mod stats;
pub mod stream;

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

pub use actor::{ActorConfig, PolicyKind};
pub use serve::run_until;
pub use srpo_wire::WaitMode;
pub use stream::StreamConfig;

/// Everything the server needs to start.
#[derive(Debug, Clone)]
pub struct Config {
    /// Directory of model files; the highest valid `model_version` is served.
    pub models: PathBuf,
    /// Base iceoryx2 service name.
    pub service: String,
    /// How the server waits for requests.
    pub wait: WaitMode,
    /// In block mode, while requests arrive back to back (less than four windows apart),
    /// keep polling this long after each before sleeping again: catching the next request
    /// awake saves a wake-up. Fixed-rate loops with larger gaps are not affected. Zero never
    /// polls. No CPU is used while idle either way.
    pub block_spin: Duration,
    /// Pin the serving thread to this CPU (Linux).
    pub pin_cpu: Option<usize>,
    /// Most clients at once.
    pub max_clients: usize,
    /// How often dead clients are cleaned up.
    pub cleanup_interval: Duration,
    /// How often the model directory is rescanned besides inotify events (`None`: never,
    /// no hot reload at all).
    pub reload_poll: Option<Duration>,
    /// How often a stats line is logged (`None`: never).
    pub stats_interval: Option<Duration>,
    /// iceoryx2 domain (file prefix) isolating this server's services.
    pub domain: Option<String>,
    /// iceoryx2 root directory (tests use a private one).
    pub iox_root: Option<PathBuf>,
    /// What to compute from the model file (SRPO's policy or a diffusion sampler) and how.
    pub actor: ActorConfig,
    /// Read model files of other users and world-writable ones too (see [`access`]).
    pub allow_foreign_files: bool,
    /// Also serve the streaming topics (request-response is always served).
    pub stream: Option<StreamConfig>,
    /// Serve Prometheus metrics on this address (`None`: no endpoint).
    pub metrics_addr: Option<std::net::SocketAddr>,
}

impl Config {
    /// Defaults for a model directory and a service name.
    pub fn new(models: impl Into<PathBuf>, service: impl Into<String>) -> Self {
        Config {
            models: models.into(),
            service: service.into(),
            wait: WaitMode::Block,
            block_spin: Duration::from_micros(50),
            pin_cpu: None,
            max_clients: 32,
            cleanup_interval: Duration::from_millis(250),
            reload_poll: Some(Duration::from_millis(500)),
            stats_interval: Some(Duration::from_secs(10)),
            domain: None,
            iox_root: None,
            actor: ActorConfig::default(),
            allow_foreign_files: false,
            stream: None,
            metrics_addr: None,
        }
    }
}

/// Why the server stopped with an error.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ServeError {
    /// No model could be loaded.
    #[error(transparent)]
    Model(#[from] registry::LoadError),
    /// An iceoryx2 resource could not be created.
    #[error("iceoryx2: {0}")]
    Ipc(String),
    /// The configuration is unusable.
    #[error("configuration: {0}")]
    Config(String),
}

/// Serves until SIGINT or SIGTERM.
pub fn run(config: &Config) -> Result<(), ServeError> {
    run_until(config, Arc::new(AtomicBool::new(false)))
}
