//! Dead-node cleanup on its own thread. A cleanup lists every node of the domain and reads each
//! one's files: 0.6–2.5 ms with ten nodes (measured, docs/BENCHMARKS.md), during which a serving
//! thread that ran it answered nothing, so every 250 ms the requests that arrived meanwhile
//! waited. A dead node's slots live in shared memory built for other processes to clean
//! concurrently, so a thread of ours does it as well as the serving thread did. It also removes
//! what iceoryx2's cleanup never finishes ([`srpo_wire::leftovers`]): unsized shared memory,
//! on which that cleanup would wait forever (and no dead client would get its slot back after),
//! and half-removed nodes, which would pile up with every crash-looping client. Before a dead
//! node's cleanup it puts back the tags of the node's ports that our services still list and
//! whose tags are gone ([`srpo_wire::leftovers::restore_port_tag`]): iceoryx2 would skip
//! those ports and lose their slots for good.

use std::collections::HashSet;
use std::fmt::Debug;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use iceoryx2::identifiers::UniqueNodeId as NodeId;
use iceoryx2::node::{NodeCleanupFailure, NodeState, NodeView};
use iceoryx2::prelude::*;
use iceoryx2::service::dynamic_config::event::{ListenerDetails, NotifierDetails};
use iceoryx2::service::dynamic_config::publish_subscribe::{PublisherDetails, SubscriberDetails};
use iceoryx2::service::dynamic_config::request_response::{ClientDetails, ServerDetails};
use iceoryx2::service::port_factory::{event, publish_subscribe, request_response};

/// A service of ours whose ports a dead node can hold: its ports listed by node, so that their
/// tags can be put back before the node's cleanup.
pub trait PortList: Send + Sync {
    /// Calls `port` with the id of every port of `node` the service lists.
    fn ports_of(&self, node: &NodeId, port: &mut dyn FnMut(u128));
}

/// A port list's callback that hands `port` the id of each entry of `node`; `entry` reads an
/// entry's node and port ids.
fn of_node<'a, D: 'a>(
    node: &'a NodeId,
    port: &'a mut dyn FnMut(u128),
    entry: fn(&D) -> (NodeId, u128),
) -> impl FnMut(&D) -> CallbackProgression + 'a {
    move |d| {
        let (owner, id) = entry(d);
        if owner == *node {
            port(id);
        }
        CallbackProgression::Continue
    }
}

impl<Req, ReqH, Resp, RespH> PortList
    for request_response::PortFactory<ipc::Service, Req, ReqH, Resp, RespH>
where
    Req: Debug + IceoryxSend + ?Sized,
    ReqH: Debug + ZeroCopySend,
    Resp: Debug + IceoryxSend + ?Sized,
    RespH: Debug + ZeroCopySend,
{
    fn ports_of(&self, node: &NodeId, port: &mut dyn FnMut(u128)) {
        let dynamic = self.dynamic_config();
        dynamic.list_clients(of_node(node, port, |c: &ClientDetails| {
            (c.node_id, c.client_id.value())
        }));
        dynamic.list_servers(of_node(node, port, |s: &ServerDetails| {
            (s.node_id, s.server_id.value())
        }));
    }
}

impl PortList for event::PortFactory<ipc::Service> {
    fn ports_of(&self, node: &NodeId, port: &mut dyn FnMut(u128)) {
        let dynamic = self.dynamic_config();
        dynamic.list_notifiers(of_node(node, port, |n: &NotifierDetails| {
            (n.node_id, n.notifier_id.value())
        }));
        dynamic.list_listeners(of_node(node, port, |l: &ListenerDetails| {
            (l.node_id, l.listener_id.value())
        }));
    }
}

impl<Payload, Header> PortList for publish_subscribe::PortFactory<ipc::Service, Payload, Header>
where
    Payload: Debug + IceoryxSend + ?Sized,
    Header: Debug + ZeroCopySend,
{
    fn ports_of(&self, node: &NodeId, port: &mut dyn FnMut(u128)) {
        let dynamic = self.dynamic_config();
        dynamic.list_publishers(of_node(node, port, |p: &PublisherDetails| {
            (p.node_id, p.publisher_id.value())
        }));
        dynamic.list_subscribers(of_node(node, port, |s: &SubscriberDetails| {
            (s.node_id, s.subscriber_id.value())
        }));
    }
}

/// The server's services, given to the cleanup thread once they are open.
pub type Services = Arc<OnceLock<Vec<Arc<dyn PortList>>>>;

/// The services a server opens, collected as they open so that none is left unwatched.
#[derive(Default)]
pub struct Watched(Vec<Arc<dyn PortList>>);

impl Watched {
    /// `service`, shared, its ports looked after from [`Watched::publish`] on.
    pub fn add<S: PortList + 'static>(&mut self, service: S) -> Arc<S> {
        let service = Arc::new(service);
        self.0.push(service.clone());
        service
    }

    /// Gives the collected services to the cleanup thread (once: a second call is ignored).
    pub fn publish(self, services: &Services) {
        let _ = services.set(self.0);
    }
}

/// Cleans up once on the caller's thread (call this once the services are open and in
/// `services`, so that this first cleanup already puts back the port tags a cleaner killed
/// mid-way took), then starts the thread: a cleanup every `every` until `stop` is set and the
/// thread unparked (it sleeps parked, so an idle server is not woken more often than it
/// cleans). `None` (logged) if the thread cannot be started; the server then serves without
/// reclaiming dead clients' slots.
pub fn start(
    config: iceoryx2::config::Config,
    every: Duration,
    services: Services,
    stop: Arc<AtomicBool>,
) -> Option<JoinHandle<()>> {
    let known = clean(&config, &services, &Seen::default());
    std::thread::Builder::new()
        .name("srpo-cleanup".into())
        .spawn(move || run(&config, every, &services, &stop, known))
        .map_err(|e| {
            tracing::error!(error = %e, "could not start the dead-client cleanup; dead clients keep their slots");
        })
        .ok()
}

/// One cleanup on the caller's thread with no services to put port tags back for: for a
/// server whose services cannot open while dead nodes hold their slots (a predecessor killed
/// before its first cleanup, again and again). A dead node whose port tags a killed cleaner
/// took loses those ports' slots here; opening first is what avoids that.
pub fn clean_before_opening(config: &iceoryx2::config::Config) {
    clean(config, &Services::default(), &Seen::default());
}

/// The thread's loop; `known` is what the last cleanup saw.
fn run(
    config: &iceoryx2::config::Config,
    every: Duration,
    services: &Services,
    stop: &AtomicBool,
    mut known: Seen,
) {
    let mut next = Instant::now() + every;
    while !stop.load(Ordering::Relaxed) {
        let now = Instant::now();
        if now < next {
            std::thread::park_timeout(next - now);
            continue;
        }
        next = now + every;
        known = clean(config, services, &known);
    }
}

/// What one cleanup saw, for the next.
#[derive(Debug, Default)]
struct Seen {
    /// Nodes listed dead: only a new one is news (one iceoryx2 cannot finish stays listed until
    /// its files are removed).
    dead: HashSet<NodeId>,
    /// Incomplete nodes whose creator is gone, by id: removed when the next cleanup finds them
    /// so still, so that a cleanup another process is in the middle of is left to finish.
    orphans: HashSet<u128>,
    /// Orphans whose removal failed (logged once; not tried again).
    stuck: HashSet<u128>,
}

/// One cleanup; returns what it saw.
fn clean(config: &iceoryx2::config::Config, services: &Services, known: &Seen) -> Seen {
    let mut dead = HashSet::new();
    let (mut new, mut failed, mut restored) = (0usize, 0usize, 0usize);
    let mut emptied = remove_unsized(config);
    let listed = Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Dead(node) = state {
            let id = *node.id();
            new += usize::from(!known.dead.contains(&id));
            // again right before: the node may have died since the look above, and its
            // cleanup would hang on what it left unsized
            emptied += remove_unsized(config);
            restored += restore_port_tags(config, services, &id);
            // without waiting: a node another process is cleaning is that one's to finish,
            // and if it dies doing so, the next round takes over
            match node.try_remove_stale_resources() {
                Ok(())
                | Err(NodeCleanupFailure::ResourcesAlreadyCleanedUp)
                | Err(NodeCleanupFailure::AnotherInstanceIsCleaningUpTheNode) => {}
                Err(_) => failed += 1,
            }
            dead.insert(id);
        }
        CallbackProgression::Continue
    });
    if let Err(e) = listed {
        tracing::debug!(error = ?e, "could not list every node; the next cleanup tries again");
    }
    if emptied > 0 {
        tracing::info!(
            emptied,
            "removed shared memory that dead processes left unsized"
        );
    }
    if restored > 0 {
        tracing::info!(
            restored,
            "put back port tags a killed cleanup had removed, so that their slots come back"
        );
    }
    if new > 0 {
        tracing::info!(new, failed, "removed dead nodes");
    } else if !dead.is_empty() {
        tracing::debug!(nodes = dead.len(), failed, "dead nodes cleaned again");
    }
    let (orphans, stuck) = remove_orphans(config, known);
    Seen {
        dead,
        orphans,
        stuck,
    }
}

/// Puts back the tags of the ports that `services` list for the dead node `node` and whose tags
/// are gone; returns how many.
fn restore_port_tags(
    config: &iceoryx2::config::Config,
    services: &Services,
    node: &NodeId,
) -> usize {
    let Some(services) = services.get() else {
        return 0;
    };
    let mut restored = 0;
    for service in services {
        service.ports_of(
            node,
            &mut |port| match srpo_wire::leftovers::restore_port_tag(config, node.value(), port) {
                Ok(put_back) => restored += usize::from(put_back),
                Err(e) => {
                    tracing::debug!(port, error = %e, "could not put a dead port's tag back");
                }
            },
        );
    }
    restored
}

/// Removes the domain's unsized shared memory that names a gone process's port
/// ([`srpo_wire::leftovers`]): iceoryx2's cleanup would wait for it forever. Returns how many.
fn remove_unsized(config: &iceoryx2::config::Config) -> usize {
    let segments = match srpo_wire::leftovers::unsized_segments(config) {
        Ok(s) => s,
        Err(e) => {
            tracing::debug!(error = %e, "could not read the shared memory directory");
            return 0;
        }
    };
    let mut removed = 0;
    for s in segments.iter().filter(|s| s.orphaned()) {
        match std::fs::remove_file(&s.path) {
            Ok(()) => removed += 1,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => {
                tracing::warn!(path = %s.path.display(), error = %e, "could not remove unsized shared memory; the dead-node cleanup will wait for it");
            }
        }
    }
    removed
}

/// Removes the files of the incomplete nodes whose creator is gone that the last cleanup saw
/// so too; returns the orphans left and the ones that cannot be removed.
fn remove_orphans(
    config: &iceoryx2::config::Config,
    known: &Seen,
) -> (HashSet<u128>, HashSet<u128>) {
    let mut stuck = known.stuck.clone();
    let nodes = match srpo_wire::leftovers::nodes(config) {
        Ok(n) => n,
        Err(e) => {
            tracing::debug!(error = %e, "could not read the node directory; the next cleanup tries again");
            return (HashSet::new(), stuck);
        }
    };
    let mut orphans = HashSet::new();
    let mut removed = 0usize;
    let candidates = nodes
        .iter()
        .filter(|n| n.incomplete() && !known.stuck.contains(&n.id) && !n.creator_exists());
    for node in candidates {
        if !known.orphans.contains(&node.id) {
            orphans.insert(node.id);
            continue;
        }
        match node.remove() {
            Ok(()) => removed += 1,
            Err(e) => {
                tracing::warn!(node = node.id, error = %e, "could not remove a dead node's leftover files; not trying again");
                stuck.insert(node.id);
            }
        }
    }
    if removed > 0 {
        tracing::info!(
            removed,
            "removed nodes that iceoryx2's cleanup left half removed"
        );
    }
    (orphans, stuck)
}
