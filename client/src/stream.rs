//! Both ends of a streaming server (`srpo-server --mode stream`): an
//! [`ObservationPublisher`] for a state estimator, an [`ActionSubscriber`] for a motor driver.
//!
//! ```no_run
//! use srpo_client::{ActionSubscriber, ClientOptions, ObservationPublisher};
//! let opts = ClientOptions::default();
//! let mut estimator = ObservationPublisher::connect("srpo/policy/obs", 7, &opts)?;
//! let mut driver = ActionSubscriber::connect("srpo/policy/actions", &opts)?;
//! let seq = estimator.publish(&vec![0.0; estimator.obs_dim()])?;
//! let a = driver.receive()?; // the action for source 7, sequence `seq`
//! # Ok::<(), srpo_client::ClientError>(())
//! ```

use std::collections::HashMap;
use std::time::{Duration, Instant};

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::EventOpenError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError;
use iceoryx2::service::port_factory::{event, publish_subscribe};
use srpo_wire::{
    ACTION_REPLAY, ActionHeader, MAX_BATCH, ObservationHeader, PROTOCOL_VERSION, Status,
    StreamNames, WaitMode, attr, iceoryx_config, unix_now_ns,
};

use crate::{ClientError, ClientOptions, ipc};

fn node(opts: &ClientOptions) -> Result<Node<ipc::Service>, ClientError> {
    let iox = iceoryx_config(opts.domain.as_deref(), opts.iox_root.as_deref())
        .map_err(ClientError::Ipc)?;
    NodeBuilder::new()
        .config(&iox)
        .create::<ipc::Service>()
        .map_err(ipc("creating the node"))
}

fn service_name(s: &str) -> Result<ServiceName, ClientError> {
    s.try_into().map_err(ipc("topic name"))
}

/// Opens a topic the server created, waiting up to `connect_timeout` for it.
fn open_topic<H: std::fmt::Debug + ZeroCopySend>(
    node: &Node<ipc::Service>,
    topic: &str,
    opts: &ClientOptions,
) -> Result<publish_subscribe::PortFactory<ipc::Service, [f32], H>, ClientError> {
    let name = service_name(topic)?;
    let deadline = Instant::now() + opts.connect_timeout;
    loop {
        match node
            .service_builder(&name)
            .publish_subscribe::<[f32]>()
            .user_header::<H>()
            .open()
        {
            Ok(s) => return Ok(s),
            Err(PublishSubscribeOpenError::DoesNotExist) if Instant::now() < deadline => {
                std::thread::sleep(Duration::from_millis(10))
            }
            Err(PublishSubscribeOpenError::DoesNotExist) => {
                return Err(ClientError::ServerGone(topic.to_string()));
            }
            Err(e) => return Err(ClientError::Ipc(format!("opening topic {topic:?}: {e:?}"))),
        }
    }
}

/// Waits up to `connect_timeout` for `ready` (a server's port on the topic).
fn wait_for(
    opts: &ClientOptions,
    topic: &str,
    ready: impl Fn() -> bool,
) -> Result<(), ClientError> {
    let deadline = Instant::now() + opts.connect_timeout;
    while !ready() {
        if Instant::now() >= deadline {
            return Err(ClientError::ServerGone(topic.to_string()));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok(())
}

fn open_event(
    node: &Node<ipc::Service>,
    name: &str,
) -> Result<event::PortFactory<ipc::Service>, ClientError> {
    node.service_builder(&service_name(name)?)
        .event()
        .open()
        .map_err(|e| match e {
            EventOpenError::DoesNotExist => ClientError::ServerGone(name.to_string()),
            other => ClientError::Ipc(format!("opening event {name:?}: {other:?}")),
        })
}

/// The width attribute `key` of a topic.
fn dim<H: std::fmt::Debug + ZeroCopySend>(
    s: &publish_subscribe::PortFactory<ipc::Service, [f32], H>,
    key: &'static str,
) -> Result<usize, ClientError> {
    let k = key.try_into().map_err(ipc("attribute key"))?;
    let protocol_key = attr::PROTOCOL.try_into().map_err(ipc("attribute key"))?;
    let protocol = s
        .attributes()
        .key_value(&protocol_key, 0)
        .map(|v| v.to_string())
        .unwrap_or_default();
    if protocol != PROTOCOL_VERSION.to_string() {
        return Err(ClientError::Protocol { found: protocol });
    }
    s.attributes()
        .key_value(&k, 0)
        .and_then(|v| v.to_string().parse().ok())
        .ok_or_else(|| ClientError::Ipc(format!("topic attribute {key} missing")))
}

/// Publishes one source's observations on a streaming server's observation topic.
///
/// The samples live in this publisher's shared memory until the server reads them, and
/// iceoryx2 discards a dropped publisher's unread samples: keep it alive until its last
/// observations are answered (an estimator that exits right after publishing may lose them).
pub struct ObservationPublisher {
    // ports before the node: fields drop in order
    publisher: Publisher<ipc::Service, [f32], ObservationHeader>,
    service: publish_subscribe::PortFactory<ipc::Service, [f32], ObservationHeader>,
    wake: Notifier<ipc::Service>,
    wake_service: event::PortFactory<ipc::Service>,
    _node: Node<ipc::Service>,
    obs_dim: usize,
    source_id: u64,
    seq: u64,
    timeout: Duration,
}

impl std::fmt::Debug for ObservationPublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ObservationPublisher")
            .field("source_id", &self.source_id)
            .field("obs_dim", &self.obs_dim)
            .field("seq", &self.seq)
            .finish()
    }
}

impl ObservationPublisher {
    /// Connects to `topic` (the server's `--obs-topic`) as source `source_id`.
    pub fn connect(topic: &str, source_id: u64, opts: &ClientOptions) -> Result<Self, ClientError> {
        let node = node(opts)?;
        let service = open_topic::<ObservationHeader>(&node, topic, opts)?;
        // connected means a server takes the observations (it subscribes last when starting)
        wait_for(opts, topic, || {
            service.dynamic_config().number_of_subscribers() > 0
        })?;
        let obs_dim = dim(&service, attr::OBS_DIM)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(MAX_BATCH * obs_dim)
            .backpressure_strategy(
                iceoryx2::port::backpressure_strategy::BackpressureStrategy::DiscardData,
            )
            .create()
            .map_err(ipc("creating the observation publisher"))?;
        let wake_service = open_event(&node, &StreamNames::wake(topic))?;
        let wake = wake_service
            .notifier_builder()
            .create()
            .map_err(ipc("creating the notifier"))?;
        Ok(ObservationPublisher {
            publisher,
            service,
            wake,
            wake_service,
            _node: node,
            obs_dim,
            source_id,
            seq: 0,
            timeout: opts.timeout,
        })
    }

    /// Observation width the server takes.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Publishes one observation, or a batch of up to [`MAX_BATCH`] (`obs` row-major
    /// `[count, obs_dim]`), stamped now; returns its sequence number. If the server's buffer
    /// is full it retries (yielding, then sleeping up to 1 ms between tries) until the timeout
    /// ([`ClientError::Timeout`]): an observation is never dropped silently.
    /// [`ClientError::ServerGone`] if no server subscribes.
    pub fn publish(&mut self, obs: &[f32]) -> Result<u64, ClientError> {
        self.publish_at(obs, unix_now_ns())
    }

    /// [`publish`](Self::publish) with the caller's timestamp (ns since the Unix epoch).
    pub fn publish_at(&mut self, obs: &[f32], timestamp_unix_ns: u64) -> Result<u64, ClientError> {
        let count = obs.len() / self.obs_dim.max(1);
        if count == 0 || count > MAX_BATCH || count * self.obs_dim != obs.len() {
            return Err(ClientError::DimMismatch {
                what: "observations (a multiple of obs_dim, at most MAX_BATCH rows)",
                expected: self.obs_dim,
                found: obs.len(),
            });
        }
        self.seq += 1;
        let header = ObservationHeader {
            protocol: PROTOCOL_VERSION,
            count: count as u32,
            source_id: self.source_id,
            seq: self.seq,
            timestamp_unix_ns,
        };
        let start = Instant::now();
        let mut full = 0u32;
        loop {
            let mut sample = self
                .publisher
                .loan_slice_uninit(obs.len())
                .map_err(ipc("loaning an observation sample"))?;
            *sample.user_header_mut() = header;
            let delivered = sample
                .write_from_slice(obs)
                .send()
                .map_err(ipc("publishing"))?;
            if delivered > 0 {
                break;
            }
            if self.service.dynamic_config().number_of_subscribers() == 0 {
                return Err(ClientError::ServerGone(format!(
                    "source {}",
                    self.source_id
                )));
            }
            if start.elapsed() >= self.timeout {
                return Err(ClientError::Timeout(self.timeout));
            }
            // the server's buffer is full: let it catch up, yielding at first, then sleeping
            // (a publisher that only yields keeps a core busy that the server may need)
            full += 1;
            backoff(full);
        }
        if self.wake_service.dynamic_config().number_of_listeners() > 0 {
            self.wake.notify().map_err(ipc("waking the server"))?;
        }
        Ok(self.seq)
    }
}

/// The `n`-th wait for a full buffer: a few yields, then sleeps doubling from 20 µs to 1 ms.
fn backoff(n: u32) {
    const YIELDS: u32 = 8;
    if n <= YIELDS {
        std::thread::yield_now();
    } else {
        let micros = 20u64 << (n - YIELDS - 1).min(6);
        std::thread::sleep(Duration::from_micros(micros.min(1000)));
    }
}

/// One action sample from the action topic.
#[derive(Debug, Clone, PartialEq)]
pub struct StreamAction {
    /// The observation's source.
    pub source_id: u64,
    /// The observation's sequence number.
    pub seq: u64,
    /// The observation's timestamp, ns since the Unix epoch.
    pub timestamp_unix_ns: u64,
    /// Version of the model that computed the actions.
    pub model_version: u64,
    /// Server-side time from receiving the observation to publishing, ns.
    pub server_ns: u64,
    /// `Ok`, or why the observation was refused (then `actions` is empty).
    pub status: Status,
    /// `count × act_dim` values, row-major.
    pub actions: Vec<f32>,
    /// A replay of the source's last action for a subscriber that joined late.
    pub replay: bool,
}

/// Subscribes to a streaming server's action topic.
pub struct ActionSubscriber {
    subscriber: Subscriber<ipc::Service, [f32], ActionHeader>,
    listener: Option<Listener<ipc::Service>>,
    _service: publish_subscribe::PortFactory<ipc::Service, [f32], ActionHeader>,
    _node: Node<ipc::Service>,
    act_dim: usize,
    /// Highest sequence number seen per source (replays at or below it are dropped).
    seen: HashMap<u64, u64>,
    gaps: u64,
    timeout: Duration,
    block_spin: Duration,
}

impl std::fmt::Debug for ActionSubscriber {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ActionSubscriber")
            .field("act_dim", &self.act_dim)
            .field("sources", &self.seen.len())
            .field("gaps", &self.gaps)
            .finish()
    }
}

impl ActionSubscriber {
    /// Connects to `topic` (the server's `--action-topic`); in block mode waits sleep on the
    /// server's wake-up event.
    pub fn connect(topic: &str, opts: &ClientOptions) -> Result<Self, ClientError> {
        let node = node(opts)?;
        let service = open_topic::<ActionHeader>(&node, topic, opts)?;
        wait_for(opts, topic, || {
            service.dynamic_config().number_of_publishers() > 0
        })?;
        // a topic bridged from another host (the Zenoh link) has the type names, which carry
        // the protocol version, but not the attributes: the width comes with each sample
        let act_dim = match dim(&service, attr::ACT_DIM) {
            Err(ClientError::Protocol { found }) if found.is_empty() => 0,
            other => other?,
        };
        let subscriber = service
            .subscriber_builder()
            .create()
            .map_err(ipc("creating the action subscriber"))?;
        let listener = match opts.wait {
            WaitMode::Spin => None,
            WaitMode::Block => Some(
                open_event(&node, &StreamNames::wake(topic))?
                    .listener_builder()
                    .create()
                    .map_err(ipc("creating the listener"))?,
            ),
        };
        Ok(ActionSubscriber {
            subscriber,
            listener,
            _service: service,
            _node: node,
            act_dim,
            seen: HashMap::new(),
            gaps: 0,
            timeout: opts.timeout,
            block_spin: opts.block_spin,
        })
    }

    /// Width of one action (0 until the first sample on a topic bridged without attributes).
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// Actions missed so far: sequence numbers a source skipped (this subscriber fell so far
    /// behind that its buffer overflowed, or the source skipped them).
    pub fn gaps(&self) -> u64 {
        self.gaps
    }

    /// The next action sample, if one is waiting. Replays of actions already seen are
    /// skipped.
    pub fn try_receive(&mut self) -> Result<Option<StreamAction>, ClientError> {
        loop {
            let Some(sample) = self.subscriber.receive().map_err(ipc("receiving"))? else {
                return Ok(None);
            };
            let h = *sample.user_header();
            if self.act_dim == 0 {
                self.act_dim = h.act_dim as usize;
            }
            let replay = h.flags & ACTION_REPLAY != 0;
            let last = self.seen.get(&h.source_id).copied();
            if replay && last.is_some_and(|l| h.seq <= l) {
                continue;
            }
            if let Some(l) = last
                && h.seq > l + 1
            {
                self.gaps += h.seq - l - 1;
            }
            if last.is_none_or(|l| h.seq > l) {
                self.seen.insert(h.source_id, h.seq);
            }
            return Ok(Some(StreamAction {
                source_id: h.source_id,
                seq: h.seq,
                timestamp_unix_ns: h.timestamp_unix_ns,
                model_version: h.model_version,
                server_ns: h.server_ns,
                status: Status::from_u32(h.status),
                actions: sample.payload().to_vec(),
                replay,
            }));
        }
    }

    /// Waits up to the timeout for the next action sample: spinning, or in block mode polling
    /// `block_spin` first (an answer to an observation just published usually arrives within
    /// microseconds; a sleep costs a wake-up), then sleeping on the server's event.
    pub fn receive(&mut self) -> Result<StreamAction, ClientError> {
        let start = Instant::now();
        loop {
            if let Some(a) = self.try_receive()? {
                return Ok(a);
            }
            let left = self.timeout.saturating_sub(start.elapsed());
            if left.is_zero() {
                return Err(ClientError::Timeout(self.timeout));
            }
            match &self.listener {
                Some(_) if start.elapsed() < self.block_spin => core::hint::spin_loop(),
                Some(l) => {
                    l.timed_wait(|_| {}, left.min(Duration::from_millis(50)))
                        .map_err(ipc("waiting"))?;
                }
                None => core::hint::spin_loop(),
            }
        }
    }
}
