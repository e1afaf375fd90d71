//! Dead-node cleanup on its own thread. A cleanup lists every node of the domain and reads each
//! one's files: 0.6–2.5 ms with ten nodes (measured, docs/BENCHMARKS.md), during which a serving
//! thread that ran it answered nothing, so every 250 ms the requests that arrived meanwhile
//! waited. A dead node's slots live in shared memory built for other processes to clean
//! concurrently, so a thread of ours does it as well as the serving thread did.

use std::collections::HashSet;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use iceoryx2::identifiers::UniqueNodeId as NodeId;
use iceoryx2::node::{NodeCleanupFailure, NodeState, NodeView};
use iceoryx2::prelude::*;

/// Cleans up once on the caller's thread (a killed predecessor still holds its port slots:
/// call this before opening services), then starts the thread: a cleanup every `every` until
/// `stop` is set and the thread unparked (it sleeps parked, so an idle server is not woken
/// more often than it cleans). `None` (logged) if the thread cannot be started; the server
/// then serves without reclaiming dead clients' slots.
pub fn start(
    config: iceoryx2::config::Config,
    every: Duration,
    stop: Arc<AtomicBool>,
) -> Option<JoinHandle<()>> {
    let known = clean(&config, &HashSet::new());
    std::thread::Builder::new()
        .name("srpo-cleanup".into())
        .spawn(move || run(&config, every, &stop, known))
        .map_err(|e| {
            tracing::error!(error = %e, "could not start the dead-client cleanup; dead clients keep their slots");
        })
        .ok()
}

/// The thread's loop; `known` are the nodes already reported dead: one that died inside
/// another's cleanup stays listed as dead however often it is cleaned (docs/RELIABILITY.md),
/// so only a new one is news.
fn run(
    config: &iceoryx2::config::Config,
    every: Duration,
    stop: &AtomicBool,
    mut known: HashSet<NodeId>,
) {
    let mut next = Instant::now() + every;
    while !stop.load(Ordering::Relaxed) {
        let now = Instant::now();
        if now < next {
            std::thread::park_timeout(next - now);
            continue;
        }
        next = now + every;
        known = clean(config, &known);
    }
}

/// One cleanup; returns the nodes seen dead in it.
fn clean(config: &iceoryx2::config::Config, known: &HashSet<NodeId>) -> HashSet<NodeId> {
    let mut dead = HashSet::new();
    let (mut new, mut failed) = (0usize, 0usize);
    let listed = Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Dead(node) = state {
            let id = *node.id();
            new += usize::from(!known.contains(&id));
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
    if new > 0 {
        tracing::info!(new, failed, "removed dead nodes");
    } else if !dead.is_empty() {
        tracing::debug!(nodes = dead.len(), failed, "dead nodes cleaned again");
    }
    dead
}
