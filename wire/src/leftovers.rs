//! What a `kill -9` at the wrong instant leaves in a domain that iceoryx2 0.10's own dead-node
//! cleanup never finishes (docs/RELIABILITY.md), found by name so the server can finish it.
//!
//! **Unsized shared memory.** A process killed between creating a shared-memory object and
//! sizing it leaves an empty one (a connection to a server, or a port's data segment). Opening
//! it loops forever: iceoryx2 0.10's `DynamicStorage` open retries a zero-size mapping every
//! millisecond without checking its timeout, so the first dead-node cleanup that meets it
//! hangs, and with it every later one. [`unsized_segments`] finds them; one whose name holds a
//! port id of a process that is gone can only be a dead port's and is removed.
//!
//! **Half-removed nodes.** Each node has a directory `NODE_DIR/<id>/` holding
//! `<prefix>node.details` and one tag file per port and service, and a monitor,
//! `NODE_DIR/<prefix><id>.node_monitor` with its `_context` and `_owner_lock`. iceoryx2 lists
//! nodes by their monitors and cleans a dead one with the configuration in its details, which it
//! removes before the rest:
//! - killed inside another process's cleanup of a dead node, that node keeps its monitor and
//!   some tags but has lost its details. It is listed as dead for good and every cleanup reports
//!   it cleaned (without details iceoryx2 looks for it under the global configuration's names)
//!   and leaves it. Its ports and services were already cleaned: they go first.
//! - killed in its own creation, after its details and before its monitor, nothing lists it.
//!
//! Such a node is [`NodeFiles::incomplete`]; once its creator process is gone as well, its files
//! are inert and only cost every later listing a look.

use std::collections::BTreeMap;
use std::ffi::OsStr;
use std::io::{self, ErrorKind};
use std::os::unix::ffi::OsStrExt;
use std::path::{Path, PathBuf};

use iceoryx2::prelude::{Config, SemanticString};
use iceoryx2_bb_posix::unique_system_id::UniqueSystemId;

/// What one node of the domain has on disk.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NodeFiles {
    /// The node's id (its directory's name).
    pub id: u128,
    /// Whether its details file is there.
    pub details: bool,
    /// Whether its monitor file is there.
    pub monitor: bool,
    /// The domain's files of this node: its directory (if any) and the monitor's files.
    pub paths: Vec<PathBuf>,
}

impl NodeFiles {
    fn empty(id: u128) -> Self {
        NodeFiles {
            id,
            details: false,
            monitor: false,
            paths: Vec::new(),
        }
    }

    /// Details or monitor missing: a node between them in its own creation or removal, or one
    /// that a kill left so for good.
    pub fn incomplete(&self) -> bool {
        !(self.details && self.monitor)
    }

    /// The process that created the node still exists ([`creator_exists`]).
    pub fn creator_exists(&self) -> bool {
        creator_exists(self.id)
    }

    /// Removes every file of the node (already removed ones are no error).
    pub fn remove(&self) -> io::Result<()> {
        for p in &self.paths {
            let removed = if p.is_dir() {
                std::fs::remove_dir_all(p)
            } else {
                std::fs::remove_file(p)
            };
            match removed {
                Err(e) if e.kind() != ErrorKind::NotFound => return Err(e),
                _ => {}
            }
        }
        Ok(())
    }
}

/// Every node of `config`'s domain (its prefix) found in the node directory. Directories of
/// other domains sharing the root are left out: a directory counts as ours if it holds a file
/// with our prefix or, empty, if one of our monitors names it.
pub fn nodes(config: &Config) -> io::Result<Vec<NodeFiles>> {
    let dir = PathBuf::from(OsStr::from_bytes(config.global.node_dir().as_bytes()));
    let prefix = config.global.prefix.as_bytes();
    let details_name = [
        prefix,
        b"node",
        config.global.node.static_config_suffix.as_bytes(),
    ]
    .concat();
    let monitor_suffix = config.global.node.monitor_suffix.as_bytes();

    let mut nodes: BTreeMap<u128, NodeFiles> = BTreeMap::new();
    let mut empty_dirs = Vec::new();
    let entries = match std::fs::read_dir(&dir) {
        Err(e) if e.kind() == ErrorKind::NotFound => return Ok(Vec::new()),
        r => r?,
    };
    for entry in entries.flatten() {
        let name = entry.file_name();
        let name = name.as_bytes();
        let path = entry.path();
        if path.is_dir() {
            let Some(id) = parse_id(name) else { continue };
            let mut ours = false;
            let mut details = false;
            for f in std::fs::read_dir(&path).into_iter().flatten().flatten() {
                let f = f.file_name();
                ours |= f.as_bytes().starts_with(prefix);
                details |= f.as_bytes() == details_name.as_slice();
            }
            if ours {
                let node = nodes.entry(id).or_insert_with(|| NodeFiles::empty(id));
                node.details = details;
                node.paths.push(path);
            } else {
                empty_dirs.push((id, path));
            }
        } else if let Some(rest) = name.strip_prefix(prefix) {
            let Some(at) = find(rest, monitor_suffix) else {
                continue;
            };
            let Some(id) = parse_id(&rest[..at]) else {
                continue;
            };
            let node = nodes.entry(id).or_insert_with(|| NodeFiles::empty(id));
            node.monitor |= at + monitor_suffix.len() == rest.len();
            node.paths.push(path);
        }
    }
    for (id, path) in empty_dirs {
        if let Some(node) = nodes.get_mut(&id)
            && std::fs::read_dir(&path).is_ok_and(|mut d| d.next().is_none())
        {
            node.paths.push(path);
        }
    }
    Ok(nodes.into_values().collect())
}

/// Where iceoryx2 keeps the tag of port `port` of node `node`:
/// `NODE_DIR/<node>/<prefix><port><port_tag_suffix>`. A node's cleanup removes a port from its
/// services only if it can remove this tag (below).
pub fn port_tag_path(config: &Config, node: u128, port: u128) -> PathBuf {
    let name = [
        config.global.prefix.as_bytes(),
        port.to_string().as_bytes(),
        config.global.node.port_tag_suffix.as_bytes(),
    ]
    .concat();
    node_details_dir(config, node).join(OsStr::from_bytes(&name))
}

/// `NODE_DIR/<node>/`: node `node`'s details and tags.
fn node_details_dir(config: &Config, node: u128) -> PathBuf {
    PathBuf::from(OsStr::from_bytes(config.global.node_dir().as_bytes())).join(node.to_string())
}

/// Puts back the tag of a port that a service still lists for node `node` after the tag went
/// (an earlier cleaner removed it and was killed before it removed the port).
///
/// **Why.** iceoryx2 0.10's cleanup of a dead node skips every port whose tag it cannot remove
/// (`PortCleanupAction::SkipPort`, an `AlreadyRemoved` tag included), leaves it registered, and
/// removes the node all the same: the port's slot is lost for the service's lifetime. Only the
/// name counts (the cleanup lists and removes tags by name), so an empty file does. Returns
/// whether it put one back; `false` when the tag is there or the node's directory is gone (its
/// cleanup is over; nothing on disk can bring the slot back).
pub fn restore_port_tag(config: &Config, node: u128, port: u128) -> io::Result<bool> {
    if !node_details_dir(config, node).is_dir() {
        return Ok(false);
    }
    let tag = port_tag_path(config, node, port);
    match std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&tag)
    {
        Ok(_) => Ok(true),
        Err(e) if e.kind() == ErrorKind::AlreadyExists => Ok(false),
        Err(e) => Err(e),
    }
}

/// The pid an iceoryx2 id (a node's or a port's) was made by: its `UniqueSystemId` holds it.
pub fn creator_pid(id: u128) -> i32 {
    UniqueSystemId::from(id).pid().value()
}

/// Whether the process whose iceoryx2 id is `id` ([`creator_pid`]) still exists. Linux: a look
/// at `/proc/PID`, so a zombie and a process of another user count as existing. A process in
/// another PID namespace than ours cannot be told from a gone one.
pub fn creator_exists(id: u128) -> bool {
    Path::new(&format!("/proc/{}", creator_pid(id))).exists()
}

/// Where POSIX shared memory lives on Linux.
const SHM_DIR: &str = "/dev/shm";

/// An empty shared-memory object of the domain, with the iceoryx2 ids its name holds.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UnsizedSegment {
    /// The object's file.
    pub path: PathBuf,
    /// The ids in its name (`_`- or `.`-separated decimal numbers: ports' ids).
    pub ids: Vec<u128>,
}

impl UnsizedSegment {
    /// One of the ports it names belongs to a process that is gone, so nothing will ever size
    /// it: if that process was creating it, it died doing so; if a living one is, it connects
    /// to a dead port.
    pub fn orphaned(&self) -> bool {
        self.ids.iter().any(|&id| !creator_exists(id))
    }
}

/// The domain's empty shared-memory objects (`/dev/shm/<prefix>*` of size 0).
pub fn unsized_segments(config: &Config) -> io::Result<Vec<UnsizedSegment>> {
    let prefix = config.global.prefix.as_bytes();
    let mut out = Vec::new();
    for entry in std::fs::read_dir(SHM_DIR)?.flatten() {
        let name = entry.file_name();
        let Some(rest) = name.as_bytes().strip_prefix(prefix) else {
            continue;
        };
        if entry.metadata().is_ok_and(|m| m.is_file() && m.len() == 0) {
            // an iceoryx2 id holds a pid above its low 64 bits; other numbers are versions
            let ids = rest
                .split(|&b| b == b'_' || b == b'.')
                .filter_map(parse_id)
                .filter(|id| id >> 64 != 0)
                .collect();
            out.push(UnsizedSegment {
                path: entry.path(),
                ids,
            });
        }
    }
    Ok(out)
}

/// Removes every file of the domain `config` from `/dev/shm` (by its prefix), including the
/// 16-byte management segment iceoryx2 keeps there after the domain's last process; how many
/// it removed. Only for a domain with no process left: their shared memory goes too.
pub fn remove_domain_shm(config: &Config) -> io::Result<usize> {
    let prefix = config.global.prefix.as_bytes();
    let mut removed = 0;
    for entry in std::fs::read_dir(SHM_DIR)?.flatten() {
        if entry.file_name().as_bytes().starts_with(prefix) {
            match std::fs::remove_file(entry.path()) {
                Ok(()) => removed += 1,
                Err(e) if e.kind() == ErrorKind::NotFound => {}
                Err(e) => return Err(e),
            }
        }
    }
    Ok(removed)
}

fn parse_id(name: &[u8]) -> Option<u128> {
    std::str::from_utf8(name).ok()?.parse().ok()
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

#[cfg(test)]
mod tests {
    use super::*;
    use iceoryx2::prelude::*;

    /// A test's private domain: its root directory, and its files in /dev/shm removed when
    /// it is dropped (after the test's nodes, which the tuples below hold after it).
    struct Root {
        _dir: tempfile::TempDir,
        config: Config,
    }

    impl Drop for Root {
        fn drop(&mut self) {
            let _ = remove_domain_shm(&self.config);
        }
    }

    fn domain(tag: &str) -> (Root, Config) {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let config =
            crate::iceoryx_config(Some(tag), Some(dir.path())).unwrap_or_else(|e| panic!("{e}"));
        let root = Root {
            _dir: dir,
            config: config.clone(),
        };
        (root, config)
    }

    /// A domain with one live node in it, and what [`nodes`] finds.
    fn one_node(tag: &str) -> (Root, Config, Node<ipc::Service>, Vec<NodeFiles>) {
        let (root, config) = domain(tag);
        let node = NodeBuilder::new()
            .config(&config)
            .create::<ipc::Service>()
            .unwrap_or_else(|e| panic!("{e:?}"));
        let found = nodes(&config).unwrap_or_else(|e| panic!("{e}"));
        (root, config, node, found)
    }

    #[test]
    fn a_live_node_is_complete_and_its_creator_exists() {
        let (_root, config, node, found) = one_node("nodefiles1");
        assert_eq!(found.len(), 1, "{found:?}");
        assert_eq!(found[0].id, node.id().value());
        assert!(!found[0].incomplete(), "{found:?}");
        assert!(found[0].creator_exists());
        // another domain on the same root sees none of it
        let mut other = config.clone();
        other.global.prefix = "srpo_other_".try_into().unwrap_or_else(|e| panic!("{e:?}"));
        assert!(nodes(&other).unwrap_or_else(|e| panic!("{e}")).is_empty());
        drop(node);
        assert!(nodes(&config).unwrap_or_else(|e| panic!("{e}")).is_empty());
    }

    #[test]
    fn a_domain_without_processes_leaves_shared_memory_that_can_be_removed() {
        let (_root, config, node, _) = one_node("leftovers4");
        drop(node);
        let prefix = config.global.prefix.as_bytes().to_vec();
        let ours = || {
            std::fs::read_dir(SHM_DIR)
                .into_iter()
                .flatten()
                .flatten()
                .filter(|e| e.file_name().as_bytes().starts_with(&prefix))
                .count()
        };
        assert!(ours() > 0, "iceoryx2 kept nothing in {SHM_DIR}");
        let removed = remove_domain_shm(&config).unwrap_or_else(|e| panic!("{e}"));
        assert!(removed > 0);
        assert_eq!(ours(), 0);
    }

    #[test]
    fn a_node_without_its_details_is_incomplete_and_removable() {
        let (_root, config, node, found) = one_node("nodefiles2");
        let dir = found[0]
            .paths
            .iter()
            .find(|p| p.is_dir())
            .cloned()
            .unwrap_or_else(|| panic!("no directory in {found:?}"));
        let details: Vec<_> = std::fs::read_dir(&dir)
            .into_iter()
            .flatten()
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.to_string_lossy().ends_with("node.details"))
            .collect();
        assert_eq!(details.len(), 1, "{dir:?}");
        std::fs::remove_file(&details[0]).unwrap_or_else(|e| panic!("{e}"));
        let found = nodes(&config).unwrap_or_else(|e| panic!("{e}"));
        assert!(found[0].incomplete() && found[0].monitor, "{found:?}");
        found[0].remove().unwrap_or_else(|e| panic!("{e}"));
        assert!(nodes(&config).unwrap_or_else(|e| panic!("{e}")).is_empty());
        std::mem::forget(node); // its files are gone; its drop would only report that
    }

    #[test]
    fn an_empty_segment_naming_a_gone_process_is_orphaned() {
        let (_root, config) = domain("leftovers3");
        // ids of this process and of a child that has exited, laid out as iceoryx2 does
        let id_of = |pid: u32| u128::from(pid) << 64;
        let mut child = std::process::Command::new("true")
            .spawn()
            .unwrap_or_else(|e| panic!("{e}"));
        let gone = child.id();
        child.wait().unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(creator_pid(id_of(gone)), gone as i32);
        assert!(!creator_exists(id_of(gone)));
        assert!(creator_exists(id_of(std::process::id())));

        let prefix = "srpo_leftovers3_";
        let ours = id_of(std::process::id());
        let shm = |name: String, len: u64| {
            let p = std::path::Path::new(SHM_DIR).join(name);
            let f = std::fs::File::create(&p).unwrap_or_else(|e| panic!("{e}"));
            f.set_len(len).unwrap_or_else(|e| panic!("{e}"));
            p
        };
        let dead_peer = shm(format!("{prefix}ab12_{}_{ours}.connection", id_of(gone)), 0);
        let live = shm(format!("{prefix}ab12_{ours}_{ours}.connection"), 0);
        let sized = shm(format!("{prefix}ab12_{}_{ours}.data", id_of(gone)), 64);
        let found = unsized_segments(&config).unwrap_or_else(|e| panic!("{e}"));
        for p in [&dead_peer, &live, &sized] {
            let _ = std::fs::remove_file(p);
        }
        assert_eq!(found.len(), 2, "{found:?}");
        let by_path = |p: &PathBuf| {
            found
                .iter()
                .find(|s| &s.path == p)
                .unwrap_or_else(|| panic!("{p:?} not in {found:?}"))
        };
        assert_eq!(by_path(&dead_peer).ids, vec![id_of(gone), ours]);
        assert!(by_path(&dead_peer).orphaned());
        assert!(!by_path(&live).orphaned());
    }

    #[test]
    fn a_port_tag_is_where_iceoryx2_keeps_it_and_can_be_put_back() {
        let (_root, config, node, _) = one_node("porttag1");
        let event = node
            .service_builder(&"porttag".try_into().unwrap_or_else(|e| panic!("{e:?}")))
            .event()
            .open_or_create()
            .unwrap_or_else(|e| panic!("{e:?}"));
        let notifier = event
            .notifier_builder()
            .create()
            .unwrap_or_else(|e| panic!("{e:?}"));
        let (n, p) = (node.id().value(), notifier.id().value());
        let tag = port_tag_path(&config, n, p);
        assert!(tag.is_file(), "{tag:?} is not the notifier's tag");
        assert!(!restore_port_tag(&config, n, p).unwrap_or_else(|e| panic!("{e}")));
        std::fs::remove_file(&tag).unwrap_or_else(|e| panic!("{e}"));
        assert!(restore_port_tag(&config, n, p).unwrap_or_else(|e| panic!("{e}")));
        assert!(tag.is_file());
        // a node whose directory is gone gets nothing back
        assert!(!restore_port_tag(&config, n + 1, p).unwrap_or_else(|e| panic!("{e}")));
        // the port's own drop removes the put-back tag as it would its own
        drop(notifier);
        assert!(!tag.exists());
    }
}
