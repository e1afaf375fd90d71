//! The served model: found in the model directory, validated, prepared, held behind an
//! `ArcSwap` so that requests read it without locks.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arc_swap::ArcSwap;
use srpo_model_format::{FormatError, ModelFile};
use srpo_policy::{Kernel, Policy};

/// A prepared model and where it came from.
#[derive(Debug)]
pub struct Served {
    /// The runnable policy.
    pub policy: Policy,
    /// Its `model_version`.
    pub version: u64,
    /// The file it was loaded from.
    pub path: PathBuf,
}

/// Why no model could be loaded.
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
    /// The kernel asked for is not supported here.
    #[error(transparent)]
    Kernel(#[from] srpo_policy::KernelUnavailable),
}

/// Whether a directory entry can be a model file: not hidden (writers' temp files and editor
/// swap files start with `.`), not a temp file, and a `.safetensors` file.
pub fn is_candidate(path: &Path) -> bool {
    let Some(name) = path.file_name().map(|n| n.to_string_lossy()) else {
        return false;
    };
    !name.starts_with('.')
        && !name.ends_with(".tmp")
        && !name.ends_with('~')
        && name.ends_with(".safetensors")
}

/// Validates every candidate in `dir` and returns the valid model with the highest version;
/// every rejected file is logged with its reason.
pub fn load_newest(dir: &Path, kernel: Option<Kernel>) -> Result<Served, LoadError> {
    let entries = std::fs::read_dir(dir).map_err(|error| LoadError::Dir {
        path: dir.to_path_buf(),
        error,
    })?;
    let mut best: Option<(u64, PathBuf, ModelFile)> = None;
    let mut rejected = 0;
    for entry in entries.flatten() {
        let path = entry.path();
        if !is_candidate(&path) {
            continue;
        }
        match ModelFile::read(&path) {
            Ok(m) => {
                let v = m.info.model_version;
                if best.as_ref().is_none_or(|(bv, ..)| v > *bv) {
                    best = Some((v, path, m));
                }
            }
            Err(e) => {
                rejected += 1;
                let reason: &dyn std::fmt::Display = match &e {
                    FormatError::Invalid { error, .. } => error,
                    other => other,
                };
                tracing::warn!(file = %path.display(), %reason, "rejected model file");
            }
        }
    }
    let (version, path, model) = best.ok_or_else(|| LoadError::NoModel {
        path: dir.to_path_buf(),
        rejected,
    })?;
    let policy = match kernel {
        Some(k) => Policy::with_kernel(&model.policy, k)?,
        None => Policy::new(&model.policy),
    };
    Ok(Served {
        policy,
        version,
        path,
    })
}

/// The model being served; readers take a snapshot, a reload swaps the pointer.
#[derive(Debug)]
pub struct Registry {
    current: ArcSwap<Served>,
}

impl Registry {
    /// Holds `served`.
    pub fn new(served: Served) -> Self {
        Registry {
            current: ArcSwap::from_pointee(served),
        }
    }

    /// The current model; the snapshot stays valid however long it is held.
    pub fn current(&self) -> arc_swap::Guard<Arc<Served>> {
        self.current.load()
    }

    /// Replaces the served model; requests already holding a snapshot finish on the old one.
    pub fn swap(&self, served: Served) {
        self.current.store(Arc::new(served));
    }
}
