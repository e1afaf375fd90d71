//! The served model and every version the model directory holds.
//!
//! The request path reads the current model through an `ArcSwap` (no lock; a snapshot stays
//! valid however long a request holds it). The control plane (directory rescans, pin, unpin,
//! rollback) takes a mutex, validates and prepares a new model entirely off the request path,
//! then swaps the pointer in one store.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Instant, SystemTime};

use arc_swap::ArcSwap;
use srpo_model_format::{FormatError, ModelFile, is_candidate};

use crate::access::Access;
use crate::actor::{Actor, ActorConfig, PrepareError};

/// A prepared model and where it came from.
#[derive(Debug)]
pub struct Served {
    /// What computes the actions.
    pub actor: Actor,
    /// Its `model_version`.
    pub version: u64,
    /// The file it was loaded from.
    pub path: PathBuf,
    /// When its file was first seen valid (for the swap-latency counter).
    pub noticed: Instant,
}

/// Why no model could be loaded at start.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LoadError {
    /// The directory could not be listed.
    #[error("model directory {}: {error}", path.display())]
    Dir {
        /// The directory.
        path: PathBuf,
        /// The I/O error.
        error: std::io::Error,
    },
    /// No valid model file in the directory.
    #[error("no valid model file in {} ({rejected} rejected; see the log)", path.display())]
    NoModel {
        /// The directory.
        path: PathBuf,
        /// Files that failed validation.
        rejected: usize,
    },
    /// The newest model could not be prepared.
    #[error("preparing {}: {error}", path.display())]
    Prepare {
        /// The model file.
        path: PathBuf,
        /// Why.
        error: PrepareError,
    },
}

/// Why a control command was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum ControlError {
    /// No valid file of that version is known.
    #[error("version {0} is not a valid model in the directory")]
    UnknownVersion(u64),
    /// No earlier version was served.
    #[error("no earlier version to roll back to")]
    NothingToRollBack,
    /// The file changed or vanished between validation and loading.
    #[error("loading version {version}: {reason}")]
    Load {
        /// The version.
        version: u64,
        /// What went wrong.
        reason: String,
    },
}

/// What identifies a file's content cheaply: a rewrite changes at least one of these; owner
/// and mode are in it because access depends on them (a `chmod o-w` makes a refused file
/// servable).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Fingerprint {
    len: u64,
    modified: Option<SystemTime>,
    inode: u64,
    owner_mode: (u32, u32),
}

fn fingerprint(path: &Path) -> Option<Fingerprint> {
    let m = std::fs::metadata(path).ok()?;
    use std::os::unix::fs::MetadataExt;
    Some(Fingerprint {
        len: m.len(),
        modified: m.modified().ok(),
        inode: m.ino(),
        owner_mode: (m.uid(), m.mode()),
    })
}

/// One file of the directory as last validated.
#[derive(Debug, Clone)]
enum Outcome {
    Valid {
        version: u64,
        dims: (usize, usize),
        noticed: Instant,
    },
    Rejected {
        version: Option<u64>,
    },
}

/// Why a file cannot be served: its version if it could be read, a counter category, the
/// reason for the log.
#[derive(Debug)]
struct Rejection {
    version: Option<u64>,
    kind: RejectKind,
    reason: String,
}

/// The category a rejected file is counted under.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum RejectKind {
    /// Not allowed to be read (owner, mode, a link out of the directory) or not opened.
    Access,
    /// Cut short: the header or the data ends early.
    Truncated,
    /// The data does not match its checksum.
    Checksum,
    /// A NaN or infinite weight.
    NonFinite,
    /// Missing, unexpected or misshapen tensors.
    Tensors,
    /// Missing or invalid metadata, another format or format version.
    Metadata,
    /// Valid, but without what the `--policy` needs (a sampler's behaviour model and critic).
    Components,
    /// Valid, but of other dims than the service's.
    Dims,
    /// Could not be read.
    Io,
    /// Any other validation failure.
    Other,
}

impl RejectKind {
    /// Every kind, in counter order.
    pub const ALL: [RejectKind; 10] = [
        RejectKind::Access,
        RejectKind::Truncated,
        RejectKind::Checksum,
        RejectKind::NonFinite,
        RejectKind::Tensors,
        RejectKind::Metadata,
        RejectKind::Components,
        RejectKind::Dims,
        RejectKind::Io,
        RejectKind::Other,
    ];

    /// The name in logs and counters.
    pub fn name(self) -> &'static str {
        match self {
            RejectKind::Access => "access",
            RejectKind::Truncated => "truncated",
            RejectKind::Checksum => "checksum",
            RejectKind::NonFinite => "non_finite",
            RejectKind::Tensors => "tensors",
            RejectKind::Metadata => "metadata",
            RejectKind::Components => "components",
            RejectKind::Dims => "dims",
            RejectKind::Io => "io",
            RejectKind::Other => "other",
        }
    }
}

fn dims_of(m: &ModelFile) -> (usize, usize) {
    (m.policy.obs_dim(), m.policy.act_dim())
}

/// Reads and validates a file, and checks `actor` can serve it (a sampler needs the
/// behaviour model and critic); dims are checked by the caller.
fn read_servable(
    path: &Path,
    access: &Access,
    actor: &ActorConfig,
) -> Result<ModelFile, Rejection> {
    let m = read_checked(path, access)?;
    match actor.unservable(&m) {
        Some(why) => Err(Rejection {
            version: Some(m.info.model_version),
            kind: RejectKind::Components,
            reason: why.to_string(),
        }),
        None => Ok(m),
    }
}

/// Opens a file under the directory's access rules, reads and validates it.
fn read_checked(path: &Path, access: &Access) -> Result<ModelFile, Rejection> {
    let file = access.open(path).map_err(|e| Rejection {
        version: None,
        kind: RejectKind::Access,
        reason: e.to_string(),
    })?;
    ModelFile::read_open_file(file, path, &srpo_model_format::Limits::default())
        .map_err(|e| rejection_of(&e))
}

fn dims_rejection(version: u64, (s, a): (usize, usize), (so, ao): (usize, usize)) -> Rejection {
    Rejection {
        version: Some(version),
        kind: RejectKind::Dims,
        reason: format!("dims obs {s} / act {a} do not match the service's obs {so} / act {ao}"),
    }
}

#[derive(Debug)]
struct Known {
    fingerprint: Fingerprint,
    outcome: Outcome,
}

/// A row of [`Registry::versions`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VersionInfo {
    /// The version (0 if the file was too broken to tell).
    pub version: u64,
    /// Valid, serving or rejected.
    pub state: srpo_wire::VersionState,
}

#[derive(Debug, Default)]
struct Control {
    known: BTreeMap<PathBuf, Known>,
    pinned: Option<u64>,
    /// Versions served, in order, for rollback.
    history: Vec<u64>,
}

/// The model being served, the directory's versions, and the operator's pin.
#[derive(Debug)]
pub struct Registry {
    current: ArcSwap<Served>,
    control: Mutex<Control>,
    dir: PathBuf,
    access: Access,
    actor: ActorConfig,
    obs_dim: usize,
    act_dim: usize,
    swaps: AtomicU64,
    rejected: AtomicU64,
    rejected_by_reason: Mutex<BTreeMap<RejectKind, u64>>,
    last_swap_ns: AtomicU64,
}

impl Registry {
    /// Scans `dir` and serves its highest valid version, prepared as `actor` says. That model
    /// fixes the service's dims; files of other dims, and files `actor` cannot serve (a sampler
    /// needs the behaviour model and critic), are rejected, now and later. Every file is read
    /// once, under `access`'s rules (owner, mode, inside the directory).
    pub fn open(dir: &Path, access: Access, actor: ActorConfig) -> Result<Self, LoadError> {
        std::fs::read_dir(dir).map_err(|error| LoadError::Dir {
            path: dir.to_path_buf(),
            error,
        })?;
        let mut control = Control::default();
        let mut rejections = Vec::new();
        // the service's dims are those of the model served first: checked after the scan
        let best = scan(
            dir,
            &mut control.known,
            |p| read_servable(p, &access, &actor),
            |p, r| rejections.push((p.to_path_buf(), r)),
        );
        let (path, model) = best.ok_or_else(|| LoadError::NoModel {
            path: dir.to_path_buf(),
            rejected: rejections.len(),
        })?;
        let actor_now = Actor::prepare(&model, &actor).map_err(|error| LoadError::Prepare {
            path: path.clone(),
            error,
        })?;
        let service_dims = (actor_now.obs_dim(), actor_now.act_dim());
        for (p, k) in &mut control.known {
            if let Outcome::Valid { version, dims, .. } = k.outcome
                && dims != service_dims
            {
                rejections.push((p.clone(), dims_rejection(version, dims, service_dims)));
                k.outcome = Outcome::Rejected {
                    version: Some(version),
                };
            }
        }
        let version = model.info.model_version;
        control.history.push(version);
        let registry = Registry {
            current: ArcSwap::from_pointee(Served {
                actor: actor_now,
                version,
                path,
                noticed: Instant::now(),
            }),
            control: Mutex::new(control),
            dir: dir.to_path_buf(),
            access,
            actor,
            obs_dim: service_dims.0,
            act_dim: service_dims.1,
            swaps: AtomicU64::new(0),
            rejected: AtomicU64::new(0),
            rejected_by_reason: Mutex::new(BTreeMap::new()),
            last_swap_ns: AtomicU64::new(0),
        };
        for (p, r) in &rejections {
            registry.count_rejection(p, r);
        }
        Ok(registry)
    }

    /// The current model; the snapshot stays valid however long it is held.
    pub fn current(&self) -> arc_swap::Guard<Arc<Served>> {
        self.current.load()
    }

    /// The model directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Swaps so far.
    pub fn swaps(&self) -> u64 {
        self.swaps.load(Ordering::Relaxed)
    }
    /// Rejected files so far (each rejected content counted once).
    pub fn rejected(&self) -> u64 {
        self.rejected.load(Ordering::Relaxed)
    }
    /// Rejected files by [`RejectKind`].
    pub fn rejected_by_reason(&self) -> BTreeMap<RejectKind, u64> {
        self.rejected_by_reason
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }
    /// Time from noticing the newest swapped-in file to its first answer, ns.
    pub fn last_swap_ns(&self) -> u64 {
        self.last_swap_ns.load(Ordering::Relaxed)
    }
    /// Records the first answer of a newly swapped model.
    pub fn record_first_answer(&self, served: &Served) {
        let ns = served.noticed.elapsed().as_nanos() as u64;
        self.last_swap_ns.store(ns, Ordering::Relaxed);
        tracing::info!(
            model_version = served.version,
            ms = ns as f64 / 1e6,
            "first answer on the new version"
        );
    }
    /// The pinned version, if any.
    pub fn pinned(&self) -> Option<u64> {
        self.lock().pinned
    }

    fn lock(&self) -> MutexGuard<'_, Control> {
        // a panic while holding it cannot leave the map inconsistent in a way that matters
        self.control.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Looks at the directory again: new or changed files are validated (unchanged ones are
    /// not retried), vanished ones forgotten, and the target version (the pin, else the highest
    /// valid one if it is newer than the one served) is swapped in.
    pub fn rescan(&self) {
        let mut control = self.lock();
        let fresh = scan(
            &self.dir,
            &mut control.known,
            |p| self.examine(p),
            |p, r| self.count_rejection(p, &r),
        );
        // without a pin only a newer version moves the server: files vanishing (a directory
        // being removed, the newest file deleted) never roll it back to an older one
        let serving = self.current().version;
        let target = control
            .pinned
            .or_else(|| highest_valid(&control).filter(|v| *v > serving));
        if let Some(v) = target
            && v != serving
        {
            let preloaded = fresh.filter(|(_, m)| m.info.model_version == v);
            if let Err(e) = self.swap_to(&mut control, v, preloaded) {
                tracing::warn!(error = %e, "keeping version {} serving", self.current().version);
            }
        }
    }

    /// Reads a file and checks it fits the service.
    fn examine(&self, path: &Path) -> Result<ModelFile, Rejection> {
        let m = read_servable(path, &self.access, &self.actor)?;
        let service = (self.obs_dim, self.act_dim);
        if dims_of(&m) != service {
            return Err(dims_rejection(m.info.model_version, dims_of(&m), service));
        }
        Ok(m)
    }

    fn count_rejection(&self, path: &Path, r: &Rejection) {
        self.rejected.fetch_add(1, Ordering::Relaxed);
        *self
            .rejected_by_reason
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .entry(r.kind)
            .or_insert(0) += 1;
        tracing::warn!(file = %path.display(), reason = %r.reason, "rejected model file");
    }

    /// Prepares and swaps in `version` (off the request path), from `preloaded` when it is
    /// that version's freshly validated file, else reading the file again.
    fn swap_to(
        &self,
        control: &mut Control,
        version: u64,
        preloaded: Option<(PathBuf, ModelFile)>,
    ) -> Result<(), ControlError> {
        let (known_path, noticed) = control
            .known
            .iter()
            .filter_map(|(p, k)| match k.outcome {
                Outcome::Valid {
                    version: v,
                    noticed,
                    ..
                } if v == version => Some((p.clone(), noticed)),
                _ => None,
            })
            .next_back()
            .ok_or(ControlError::UnknownVersion(version))?;
        let load = |reason: String| ControlError::Load { version, reason };
        let (path, model) = match preloaded {
            Some(p) => p,
            None => {
                let m = read_checked(&known_path, &self.access).map_err(|r| load(r.reason))?;
                (known_path, m)
            }
        };
        if model.info.model_version != version {
            return Err(load(format!("{} changed its version", path.display())));
        }
        let actor = Actor::prepare(&model, &self.actor).map_err(|e| load(e.to_string()))?;
        let old = self.current().version;
        self.current.store(Arc::new(Served {
            actor,
            version,
            path: path.clone(),
            noticed,
        }));
        control.history.push(version);
        self.swaps.fetch_add(1, Ordering::Relaxed);
        tracing::info!(file = %path.display(), from = old, to = version, pinned = ?control.pinned, "swapped model");
        Ok(())
    }

    /// Serves `version` until [`unpin`](Self::unpin), whatever newer files arrive.
    pub fn pin(&self, version: u64) -> Result<(), ControlError> {
        let mut control = self.lock();
        if !control
            .known
            .values()
            .any(|k| matches!(k.outcome, Outcome::Valid { version: v, .. } if v == version))
        {
            return Err(ControlError::UnknownVersion(version));
        }
        if self.current().version != version {
            self.swap_to(&mut control, version, None)?;
        }
        control.pinned = Some(version);
        tracing::info!(model_version = version, "pinned");
        Ok(())
    }

    /// Drops the pin and serves the highest valid version again.
    pub fn unpin(&self) {
        let mut control = self.lock();
        control.pinned = None;
        tracing::info!("unpinned");
        if let Some(v) = highest_valid(&control)
            && v != self.current().version
            && let Err(e) = self.swap_to(&mut control, v, None)
        {
            tracing::warn!(error = %e, "unpin: keeping the current version");
        }
    }

    /// Pins the version served before the current one; returns it.
    pub fn rollback(&self) -> Result<u64, ControlError> {
        let current = self.current().version;
        let previous = {
            let control = self.lock();
            let valid = |v: u64| {
                control
                    .known
                    .values()
                    .any(|k| matches!(k.outcome, Outcome::Valid { version, .. } if version == v))
            };
            control
                .history
                .iter()
                .rev()
                .copied()
                .find(|&v| v != current && valid(v))
                .ok_or(ControlError::NothingToRollBack)?
        };
        self.pin(previous)?;
        Ok(previous)
    }

    /// Known versions, rejected files first, then newest first; at most `max`.
    pub fn versions(&self, max: usize) -> Vec<VersionInfo> {
        let control = self.lock();
        let serving = self.current().version;
        let mut rows: Vec<VersionInfo> = control
            .known
            .values()
            .map(|k| match k.outcome {
                Outcome::Valid { version, .. } => VersionInfo {
                    version,
                    state: if version == serving {
                        srpo_wire::VersionState::Serving
                    } else {
                        srpo_wire::VersionState::Valid
                    },
                },
                Outcome::Rejected { version } => VersionInfo {
                    version: version.unwrap_or(0),
                    state: srpo_wire::VersionState::Rejected,
                },
            })
            .collect();
        // rejected files first (they want an operator's attention), then newest first
        rows.sort_by_key(|r| {
            (
                r.state != srpo_wire::VersionState::Rejected,
                std::cmp::Reverse(r.version),
            )
        });
        rows.truncate(max);
        rows
    }
}

/// The one directory scan, at start-up and on every rescan: forgets files that vanished,
/// examines new or changed ones (an unchanged file is not read again, whatever its outcome),
/// records each outcome in `known` and returns the newest valid model this scan read (kept, so
/// swapping to it needs no second read). `rejected` hears of every rejection.
fn scan(
    dir: &Path,
    known: &mut BTreeMap<PathBuf, Known>,
    examine: impl Fn(&Path) -> Result<ModelFile, Rejection>,
    mut rejected: impl FnMut(&Path, Rejection),
) -> Option<(PathBuf, ModelFile)> {
    let paths = candidates(dir);
    known.retain(|p, _| paths.contains(p));
    let mut fresh: Option<(PathBuf, ModelFile)> = None;
    for path in paths {
        let Some(fp) = fingerprint(&path) else {
            continue;
        };
        if known.get(&path).is_some_and(|k| k.fingerprint == fp) {
            continue;
        }
        let outcome = match examine(&path) {
            Ok(m) => {
                let version = m.info.model_version;
                tracing::info!(file = %path.display(), model_version = version, "new model file");
                let outcome = Outcome::Valid {
                    version,
                    dims: dims_of(&m),
                    noticed: Instant::now(),
                };
                if fresh
                    .as_ref()
                    .is_none_or(|(_, f)| version > f.info.model_version)
                {
                    fresh = Some((path.clone(), m));
                }
                outcome
            }
            Err(r) => {
                let version = r.version;
                rejected(&path, r);
                Outcome::Rejected { version }
            }
        };
        known.insert(
            path,
            Known {
                fingerprint: fp,
                outcome,
            },
        );
    }
    fresh
}

fn candidates(dir: &Path) -> Vec<PathBuf> {
    match std::fs::read_dir(dir) {
        Ok(entries) => {
            let mut v: Vec<PathBuf> = entries
                .flatten()
                .map(|e| e.path())
                .filter(|p| is_candidate(p))
                .collect();
            v.sort();
            v
        }
        Err(e) => {
            tracing::warn!(dir = %dir.display(), error = %e, "model directory unreadable; keeping the current model");
            Vec::new()
        }
    }
}

fn highest_valid(control: &Control) -> Option<u64> {
    control
        .known
        .values()
        .filter_map(|k| match k.outcome {
            Outcome::Valid { version, .. } => Some(version),
            Outcome::Rejected { .. } => None,
        })
        .max()
}

/// The rejected-files counter a validation failure goes under.
fn category(e: &FormatError) -> RejectKind {
    use srpo_model_format::ParseError as P;
    match e.parse_error() {
        None => RejectKind::Io,
        Some(P::DataTruncated { .. } | P::HeaderTruncated { .. } | P::TooShort { .. }) => {
            RejectKind::Truncated
        }
        Some(P::ChecksumMismatch { .. }) => RejectKind::Checksum,
        Some(P::NonFinite { .. }) => RejectKind::NonFinite,
        Some(P::ShapeMismatch { .. } | P::MissingTensor { .. } | P::UnexpectedTensor { .. }) => {
            RejectKind::Tensors
        }
        Some(
            P::NoMetadata
            | P::MissingKey { .. }
            | P::InvalidValue { .. }
            | P::WrongFormat { .. }
            | P::UnsupportedFormatVersion { .. },
        ) => RejectKind::Metadata,
        Some(_) => RejectKind::Other,
    }
}

fn rejection_of(e: &FormatError) -> Rejection {
    Rejection {
        version: None,
        kind: category(e),
        reason: reason_of(e),
    }
}

fn reason_of(e: &FormatError) -> String {
    match e {
        FormatError::Invalid { error, .. } => error.to_string(),
        other => other.to_string(),
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use srpo_model_format::{Activation, Limits, Linear, ModelInfo, PolicyWeights};

    use super::*;

    fn model(version: u64, dims: &[usize], bias: f32) -> ModelFile {
        let layers = dims
            .windows(2)
            .map(|d| Linear {
                out_dim: d[1],
                in_dim: d[0],
                weight: vec![0.1; d[0] * d[1]],
                bias: vec![bias; d[1]],
            })
            .collect();
        let policy = PolicyWeights::new(
            layers,
            Activation::Relu,
            Activation::Tanh,
            None,
            &Limits::default(),
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let info = ModelInfo {
            model_version: version,
            ..ModelInfo::default()
        };
        ModelFile::new(info, policy)
    }

    fn bytes(m: &ModelFile) -> Vec<u8> {
        m.to_bytes().unwrap_or_else(|e| panic!("{e}"))
    }

    /// A registry of `dir` holding one small model, version 1.
    pub(crate) fn registry_with_one_model(dir: &Path) -> Registry {
        std::fs::write(
            dir.join("v1.safetensors"),
            bytes(&model(1, &[3, 4, 2], 0.1)),
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let access = Access::new(dir, false).unwrap_or_else(|e| panic!("{e}"));
        Registry::open(dir, access, ActorConfig::default()).unwrap_or_else(|e| panic!("{e}"))
    }

    /// Each rejected file is counted under the kind of its fault, at start-up and on rescans.
    #[test]
    fn rejected_files_are_counted_by_kind() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let d = dir.path();
        let write = |name: &str, b: &[u8]| {
            std::fs::write(d.join(name), b).unwrap_or_else(|e| panic!("{e}"));
        };
        write("v1.safetensors", &bytes(&model(1, &[3, 4, 2], 0.1)));
        let v2 = bytes(&model(2, &[3, 4, 2], 0.1));
        write("v2.safetensors", &v2[..v2.len() - 5]);
        // (written around the checked writer, which would refuse it)
        write("v3.safetensors", &bytes(&model(3, &[3, 4, 2], f32::NAN)));
        let access = Access::new(d, false).unwrap_or_else(|e| panic!("{e}"));
        let registry =
            Registry::open(d, access, ActorConfig::default()).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(registry.current().version, 1);
        write("v4.safetensors", &bytes(&model(4, &[5, 4, 2], 0.1)));
        registry.rescan();
        assert_eq!(registry.current().version, 1);
        let counted = registry.rejected_by_reason();
        assert_eq!(
            counted,
            BTreeMap::from([
                (RejectKind::Truncated, 1),
                (RejectKind::NonFinite, 1),
                (RejectKind::Dims, 1),
            ]),
            "{counted:?}"
        );
        assert_eq!(registry.rejected(), 3);
    }
}
