//! The reload watcher: a thread that rescans the model directory when inotify reports a
//! change (through `notify`), and on a polling interval as a fallback (network filesystems,
//! a missed event, a directory removed and restored). The directory is watched, not the
//! files: models arrive by atomic rename, which replaces the inode.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::thread::JoinHandle;
use std::time::Duration;

use notify::{RecursiveMode, Watcher};

use crate::registry::Registry;

/// Events closer together than this are one change (a writer's create + write + rename).
const DEBOUNCE: Duration = Duration::from_millis(2);

/// Watches `registry`'s directory until `stop` is set.
pub fn spawn(registry: Arc<Registry>, poll: Duration, stop: Arc<AtomicBool>) -> JoinHandle<()> {
    std::thread::Builder::new()
        .name("srpo-reload".into())
        .spawn(move || run(&registry, poll, &stop))
        .unwrap_or_else(|e| {
            tracing::error!(error = %e, "could not start the reload watcher; no hot reload");
            std::thread::spawn(|| {})
        })
}

/// The directory's inode: a directory removed and recreated is a new one, and the old watch
/// went with the old one.
fn inode(dir: &std::path::Path) -> Option<u64> {
    Some(std::os::unix::fs::MetadataExt::ino(
        &std::fs::metadata(dir).ok()?,
    ))
}

fn watch(
    dir: &std::path::Path,
    tx: mpsc::Sender<()>,
) -> notify::Result<notify::RecommendedWatcher> {
    let mut w = notify::recommended_watcher(move |event: notify::Result<notify::Event>| {
        // opening or reading is no change, and the rescan itself opens the directory: counted
        // as changes, every rescan would trigger the next (an idle server scanning ~400 times
        // a second)
        if event.is_ok_and(|e| !matches!(e.kind, notify::EventKind::Access(_))) {
            let _ = tx.send(());
        }
    })?;
    w.watch(dir, RecursiveMode::NonRecursive)?;
    Ok(w)
}

fn run(registry: &Registry, poll: Duration, stop: &AtomicBool) {
    let dir: PathBuf = registry.dir().to_path_buf();
    let (tx, rx) = mpsc::channel();
    let mut watched = inode(&dir);
    let mut watcher = match watch(&dir, tx.clone()) {
        Ok(w) => {
            tracing::info!(dir = %dir.display(), poll_ms = poll.as_millis() as u64, "watching the model directory");
            Some(w)
        }
        Err(e) => {
            tracing::warn!(dir = %dir.display(), error = %e, "inotify unavailable; polling only");
            None
        }
    };
    while !stop.load(Ordering::Relaxed) {
        match rx.recv_timeout(poll) {
            Ok(()) => {
                // coalesce the burst of events one write makes
                while rx.recv_timeout(DEBOUNCE).is_ok() {}
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => std::thread::sleep(poll),
        }
        let now = inode(&dir);
        if now != watched {
            match now {
                None => {
                    tracing::warn!(dir = %dir.display(), "model directory gone; serving the current model until it is back")
                }
                Some(_) => {
                    // removed and restored (the poll found it): watch the new directory
                    tracing::info!(dir = %dir.display(), "model directory back; watching it");
                    watcher = watch(&dir, tx.clone()).ok();
                }
            }
            watched = now;
        }
        if now.is_none() {
            continue;
        }
        registry.rescan();
    }
    drop(watcher);
}
