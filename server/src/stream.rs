//! Streaming mode: observation samples arrive on a topic, actions leave on another with the
//! same source id and sequence number. A late subscriber is sent the last action of every
//! source (flag `ACTION_REPLAY`), for up to `history` sources.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Instant;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};
use srpo_wire::{ACTION_REPLAY, ActionHeader, MAX_BATCH, ObservationHeader, StreamNames};

use crate::ServeError;
use crate::answer::{Request, answer, received};
use crate::registry::Registry;
use crate::stats::{Counters, RequestKind, Stats};

/// The stream topics and their sizes.
#[derive(Debug, Clone)]
pub struct StreamConfig {
    /// Topic observations are published on.
    pub obs_topic: String,
    /// Topic actions are published on.
    pub action_topic: String,
    /// Sources whose last action is kept for late subscribers.
    pub history: usize,
    /// Observation samples the server's subscriber buffers (publishers see backpressure
    /// beyond it, never a silent overwrite).
    pub obs_buffer: usize,
    /// Action samples each subscriber buffers (a subscriber that falls further behind loses
    /// the oldest, which its helper reports as a gap).
    pub action_buffer: usize,
    /// Most publishers and subscribers.
    pub max_ports: usize,
}

impl StreamConfig {
    /// Default sizes for the topics of a server called `service`.
    pub fn for_service(service: &str) -> Self {
        let n = StreamNames::for_service(service);
        StreamConfig {
            obs_topic: n.obs,
            action_topic: n.actions,
            history: 64,
            obs_buffer: 256,
            action_buffer: 1024,
            max_ports: 32,
        }
    }
}

/// A source's last answer, kept for late subscribers.
struct Last {
    header: ActionHeader,
    actions: Vec<f32>,
    updated: Instant,
}

/// The stream's ports and per-source state.
pub(crate) struct Stream {
    subscriber: Subscriber<ipc::Service, [f32], ObservationHeader>,
    publisher: Publisher<ipc::Service, [f32], ActionHeader>,
    actions_service: Arc<publish_subscribe::PortFactory<ipc::Service, [f32], ActionHeader>>,
    obs_wake_service: Arc<event::PortFactory<ipc::Service>>,
    actions_wake_service: Arc<event::PortFactory<ipc::Service>>,
    wake_subscribers: Notifier<ipc::Service>,
    last: HashMap<u64, Last>,
    history: usize,
    subscribers: Vec<iceoryx2::identifiers::UniqueSubscriberId>,
    listed: Vec<iceoryx2::identifiers::UniqueSubscriberId>,
    act_dim: usize,
    actions: Vec<f32>,
    /// The observation queue's size: a drain that takes this many samples found it full.
    obs_buffer: usize,
    counters: Arc<Counters>,
}

fn ipc<E: std::fmt::Debug>(what: &str) -> impl FnOnce(E) -> ServeError + '_ {
    move |e| ServeError::Ipc(format!("{what}: {e:?}"))
}

impl Stream {
    /// Opens (or creates) the topics and their events, adding them to `watched` (the services
    /// whose dead ports the cleanup looks after: [`crate::cleanup::PortList`]).
    pub(crate) fn open(
        node: &Node<ipc::Service>,
        config: &StreamConfig,
        obs_dim: usize,
        act_dim: usize,
        counters: Arc<Counters>,
        watched: &mut crate::cleanup::Watched,
    ) -> Result<Self, ServeError> {
        let names = StreamNames::new(&config.obs_topic, &config.action_topic);
        let name = |s: &str| -> Result<ServiceName, ServeError> {
            s.try_into()
                .map_err(|e| ServeError::Config(format!("topic name {s:?}: {e:?}")))
        };
        let attrs = srpo_wire::policy_attributes(obs_dim, act_dim).map_err(ServeError::Config)?;
        let n = config.max_ports;
        // the events before the topics: a client that sees a topic finds its event too
        let event =
            |s: &str, ports| crate::serve::event_service(node, &name(s)?, ports, "a stream event");
        let obs_wake_service = watched.add(event(&names.obs_wake, (n, 4, n + 4))?);
        let actions_wake_service = watched.add(event(&names.actions_wake, (4, n, n + 4))?);
        let obs_service = watched.add(
            node.service_builder(&name(&names.obs)?)
                .publish_subscribe::<[f32]>()
                .user_header::<ObservationHeader>()
                .enable_safe_overflow(false)
                .subscriber_max_buffer_size(config.obs_buffer)
                .max_publishers(n)
                .max_subscribers(2)
                .max_nodes(n + 4)
                .open_or_create_with_attributes(&attrs)
                .map_err(ipc(
                    "opening the observation topic (another server's, of other dims?)",
                ))?,
        );
        let actions_service = watched.add(
            node.service_builder(&name(&names.actions)?)
                .publish_subscribe::<[f32]>()
                .user_header::<ActionHeader>()
                .subscriber_max_buffer_size(config.action_buffer)
                .max_publishers(2)
                .max_subscribers(n)
                .max_nodes(n + 4)
                .open_or_create_with_attributes(&attrs)
                .map_err(ipc("opening the action topic"))?,
        );
        let wake_subscribers = actions_wake_service
            .notifier_builder()
            .create()
            .map_err(ipc("creating the action notifier"))?;
        let publisher = actions_service
            .publisher_builder()
            .initial_max_slice_len(MAX_BATCH * act_dim)
            .create()
            .map_err(ipc("creating the action publisher"))?;
        // the observation subscriber last: a publisher that sees it finds everything else
        let subscriber = obs_service
            .subscriber_builder()
            .create()
            .map_err(ipc("creating the observation subscriber"))?;
        Ok(Stream {
            subscriber,
            publisher,
            actions_service,
            obs_wake_service,
            actions_wake_service,
            wake_subscribers,
            last: HashMap::new(),
            history: config.history,
            subscribers: Vec::new(),
            listed: Vec::new(),
            act_dim,
            actions: vec![0.0; MAX_BATCH * act_dim],
            obs_buffer: config.obs_buffer,
            counters,
        })
    }

    /// A listener publishers wake (block mode).
    pub(crate) fn listener(&self) -> Result<Listener<ipc::Service>, ServeError> {
        self.obs_wake_service
            .listener_builder()
            .create()
            .map_err(ipc("creating the observation listener"))
    }

    /// Answers every waiting observation sample; returns how many.
    pub(crate) fn serve_all(&mut self, registry: &Registry, stats: &mut Stats) -> usize {
        let mut n = 0;
        while self.serve_one(registry, stats) {
            n += 1;
        }
        if n >= self.obs_buffer {
            // the queue was full (or filled while we drained): publishers were held back
            self.counters.count_stream_full_drain();
        }
        if n > 0 {
            self.notify();
        }
        n
    }

    fn notify(&self) {
        if self
            .actions_wake_service
            .dynamic_config()
            .number_of_listeners()
            > 0
            && let Err(e) = self.wake_subscribers.notify()
        {
            tracing::debug!(error = ?e, "waking action subscribers failed");
        }
    }

    fn serve_one(&mut self, registry: &Registry, stats: &mut Stats) -> bool {
        let Some(sample) = received(self.subscriber.receive(), "an observation") else {
            return false;
        };
        let t0 = Instant::now();
        let h = *sample.user_header();
        let obs: &[f32] = sample.payload();
        let served = registry.current();
        let request = Request {
            protocol: h.protocol,
            count: h.count as usize,
            deadline_unix_ns: 0,
            seq: h.seq,
        };
        let (status, len) = answer(&served.actor, &request, obs, &mut self.actions);
        drop(sample);
        let header = ActionHeader {
            source_id: h.source_id,
            seq: h.seq,
            timestamp_unix_ns: h.timestamp_unix_ns,
            model_version: served.version,
            server_ns: 0,
            status: status as u32,
            count: (len / self.act_dim.max(1)) as u32,
            act_dim: self.act_dim as u32,
            flags: 0,
        };
        self.publish(header, len, t0);
        stats.record(
            RequestKind::Stream,
            status,
            request.count,
            t0.elapsed().as_nanos() as u64,
        );
        self.remember(header, len);
        true
    }

    /// Publishes `header` with the first `len` values of the action buffer.
    fn publish(&mut self, mut header: ActionHeader, len: usize, t0: Instant) {
        let sample = match self.publisher.loan_slice_uninit(len) {
            Ok(s) => s,
            Err(e) => {
                self.counters.count_stream_publish_failure();
                tracing::warn!(error = ?e, source = header.source_id, "no action sample to publish into");
                return;
            }
        };
        let mut sample = sample.write_from_slice(&self.actions[..len]);
        header.server_ns = t0.elapsed().as_nanos() as u64;
        *sample.user_header_mut() = header;
        if let Err(e) = sample.send() {
            self.counters.count_stream_publish_failure();
            tracing::warn!(error = ?e, source = header.source_id, "publishing an action failed");
        }
    }

    fn remember(&mut self, header: ActionHeader, len: usize) {
        if self.history == 0 {
            return;
        }
        if !self.last.contains_key(&header.source_id) && self.last.len() >= self.history {
            // forget the source heard from least recently
            if let Some(oldest) = self
                .last
                .iter()
                .min_by_key(|(_, l)| l.updated)
                .map(|(k, _)| *k)
            {
                self.last.remove(&oldest);
            }
        }
        let entry = self.last.entry(header.source_id).or_insert_with(|| Last {
            header,
            actions: Vec::with_capacity(MAX_BATCH * self.act_dim),
            updated: Instant::now(),
        });
        entry.header = header;
        entry.actions.clear();
        entry.actions.extend_from_slice(&self.actions[..len]);
        entry.updated = Instant::now();
    }

    /// Sends every source's last action again if a subscriber joined since the last call
    /// (off the request path: on the housekeeping tick).
    pub(crate) fn replay_for_new_subscribers(&mut self) {
        let mut listed = std::mem::take(&mut self.listed);
        listed.clear();
        self.actions_service.dynamic_config().list_subscribers(|s| {
            listed.push(s.subscriber_id);
            CallbackProgression::Continue
        });
        let joined = listed.iter().any(|id| !self.subscribers.contains(id));
        self.listed = std::mem::replace(&mut self.subscribers, listed);
        if !joined || self.last.is_empty() {
            return;
        }
        let replays: Vec<(ActionHeader, Vec<f32>)> = self
            .last
            .values()
            .map(|l| {
                (
                    ActionHeader {
                        flags: ACTION_REPLAY,
                        ..l.header
                    },
                    l.actions.clone(),
                )
            })
            .collect();
        tracing::debug!(
            sources = replays.len(),
            "replaying the last actions for a new subscriber"
        );
        for (header, actions) in replays {
            self.actions[..actions.len()].copy_from_slice(&actions);
            self.publish(header, actions.len(), Instant::now());
        }
        self.notify();
    }
}
