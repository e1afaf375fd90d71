//! A model directory: the files a server watches, and how writers number new versions in it.
//!
//! A server serves the highest valid `model_version` among the [candidate](is_candidate) files
//! of its directory, so a writer must number a new file above every version already there,
//! whatever the file names; two writers (a trainer and `srpo-model import`) must not pick the
//! same number. [`VersionLock`] does both.

use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::Duration;

use crate::error::WriteError;
use crate::schema::{Limits, keys};

/// Name of the lock file inside a model directory (hidden, so never a candidate).
pub const VERSION_LOCK_FILE: &str = ".srpo-versions.lock";

/// Whether a directory entry can be a model file: not hidden (writers' temp files and editor
/// swap files start with `.`), not a temp or backup file, and a `.safetensors` file.
pub fn is_candidate(path: &Path) -> bool {
    let Some(name) = path.file_name().map(|n| n.to_string_lossy()) else {
        return false;
    };
    !name.starts_with('.')
        && !name.ends_with(".tmp")
        && !name.ends_with('~')
        && name.ends_with(".safetensors")
}

/// The `model_version` a file's header claims, from its header alone (nothing else is read or
/// checked: this is for numbering above it, not for loading it). `None` if the file has no
/// readable header or no such key.
pub fn claimed_version(path: &Path) -> Option<u64> {
    let mut file = File::open(path).ok()?;
    let mut prefix = [0u8; 8];
    file.read_exact(&mut prefix).ok()?;
    let n = u64::from_le_bytes(prefix);
    if n > Limits::default().max_header_bytes {
        return None;
    }
    let mut header = Vec::new();
    file.take(n).read_to_end(&mut header).ok()?;
    let json: serde_json::Value = serde_json::from_slice(&header).ok()?;
    json.get("__metadata__")?
        .get(keys::MODEL_VERSION)?
        .as_str()?
        .parse()
        .ok()
}

/// Holds a model directory's version lock (an advisory lock on [`VERSION_LOCK_FILE`] that the
/// kernel drops when the process ends, however it ends). Every writer that numbers a version
/// holds it from [`VersionLock::next_version`] until the file is in place.
#[derive(Debug)]
pub struct VersionLock {
    dir: PathBuf,
    _file: File,
}

impl VersionLock {
    /// Creates `dir` if needed and waits for its lock. Writers hold it for one numbering and one
    /// write, so the wait is short.
    pub fn acquire(dir: &Path) -> Result<Self, WriteError> {
        let io = WriteError::at;
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let path = dir.join(VERSION_LOCK_FILE);
        let file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .map_err(io(&path))?;
        file.lock().map_err(io(&path))?;
        Ok(VersionLock {
            dir: dir.to_path_buf(),
            _file: file,
        })
    }

    /// One above the highest version in the directory (1 if none): over every candidate file's
    /// [claimed version](claimed_version) and every `model-vN.safetensors` name, so a server
    /// watching the directory serves the new file.
    pub fn next_version(&self) -> Result<u64, WriteError> {
        let mut top = 0u64;
        for entry in std::fs::read_dir(&self.dir).map_err(WriteError::at(&self.dir))? {
            let path = entry.map_err(WriteError::at(&self.dir))?.path();
            if !is_candidate(&path) {
                continue;
            }
            let named = path
                .file_name()
                .and_then(|n| n.to_str())
                .and_then(|n| n.strip_prefix("model-v")?.strip_suffix(".safetensors"))
                .and_then(|v| v.parse::<u64>().ok());
            top = top
                .max(named.unwrap_or(0))
                .max(claimed_version(&path).unwrap_or(0));
        }
        top.checked_add(1).ok_or_else(|| WriteError::Metadata {
            key: keys::MODEL_VERSION.into(),
            reason: format!("{} already holds version {}", self.dir.display(), u64::MAX),
        })
    }

    /// Removes the temporary files (`.model-vN.safetensors.XXXX.tmp`) of versions whose write a
    /// crash cut off. Only those older than `age`: a writer that does not take this lock (a
    /// library user calling [`crate::write_atomic`] directly) may still be writing a younger one.
    pub fn remove_stale_temporaries(&self, age: Duration) -> Result<usize, WriteError> {
        let io = WriteError::at;
        let mut removed = 0;
        for entry in std::fs::read_dir(&self.dir).map_err(io(&self.dir))? {
            let entry = entry.map_err(io(&self.dir))?;
            let name = entry.file_name();
            let name = name.to_string_lossy();
            if !(name.starts_with(".model-v") && name.ends_with(".tmp")) {
                continue;
            }
            let stale = entry
                .metadata()
                .and_then(|m| m.modified())
                .is_ok_and(|t| t.elapsed().is_ok_and(|a| a > age));
            if stale {
                std::fs::remove_file(entry.path()).map_err(io(&entry.path()))?;
                removed += 1;
            }
        }
        Ok(removed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Activation, Linear, ModelFile, ModelInfo, PolicyWeights, default_file_name};

    /// A valid model file of one 1 → 1 layer.
    fn model(version: u64) -> ModelFile {
        let layer = Linear {
            out_dim: 1,
            in_dim: 1,
            weight: vec![0.5],
            bias: vec![0.0],
        };
        let policy = PolicyWeights::new(
            vec![layer],
            Activation::Relu,
            Activation::Tanh,
            None,
            &Limits::default(),
        )
        .unwrap();
        let info = ModelInfo {
            model_version: version,
            ..ModelInfo::default()
        };
        ModelFile::new(info, policy)
    }

    #[test]
    fn temp_swap_and_hidden_files_are_never_candidates() {
        for name in ["model-v00000001.safetensors", "policy.safetensors"] {
            assert!(is_candidate(Path::new(name)), "{name}");
        }
        for name in [
            ".model-v00000002.safetensors.Xy12.tmp", // write_atomic's temp file
            ".model.safetensors.swp",                // vim
            "model.safetensors~",                    // emacs backup
            "model.safetensors.tmp",
            "model.safetensors.part",
            ".hidden.safetensors",
            "notes.txt",
            VERSION_LOCK_FILE,
        ] {
            assert!(!is_candidate(Path::new(name)), "{name}");
        }
    }

    #[test]
    fn the_next_version_is_above_every_claimed_version_and_every_name() {
        let dir = tempfile::tempdir().unwrap();
        let lock = VersionLock::acquire(dir.path()).unwrap();
        assert_eq!(lock.next_version().unwrap(), 1);
        // a file whose name says nothing, holding version 9: a server would serve it over 1..8
        model(9)
            .write_atomic(dir.path().join("policy.safetensors"))
            .unwrap();
        assert_eq!(lock.next_version().unwrap(), 10);
        // a name above every header (its content is not even a model file)
        std::fs::write(dir.path().join(default_file_name(12)), b"junk").unwrap();
        assert_eq!(lock.next_version().unwrap(), 13);
        // hidden and temporary files do not count
        model(40)
            .write_atomic(dir.path().join(".model-v00000040.safetensors.ab.tmp"))
            .unwrap();
        assert_eq!(lock.next_version().unwrap(), 13);
        assert_eq!(
            claimed_version(&dir.path().join("policy.safetensors")),
            Some(9)
        );
        assert_eq!(
            claimed_version(&dir.path().join(default_file_name(12))),
            None
        );
    }

    #[test]
    fn a_second_holder_waits_for_the_first() {
        let dir = tempfile::tempdir().unwrap();
        let first = VersionLock::acquire(dir.path()).unwrap();
        let path = dir.path().to_path_buf();
        let (tx, rx) = std::sync::mpsc::channel();
        let waiter = std::thread::spawn(move || {
            let second = VersionLock::acquire(&path).unwrap();
            tx.send(second.next_version().unwrap()).unwrap();
        });
        // the waiter must still be blocked while the first holder writes
        assert!(rx.recv_timeout(Duration::from_millis(200)).is_err());
        model(first.next_version().unwrap())
            .write_atomic(dir.path().join(default_file_name(1)))
            .unwrap();
        drop(first);
        assert_eq!(rx.recv_timeout(Duration::from_secs(10)).unwrap(), 2);
        waiter.join().unwrap();
    }

    #[test]
    fn only_old_temporaries_of_model_versions_are_removed() {
        let dir = tempfile::tempdir().unwrap();
        let lock = VersionLock::acquire(dir.path()).unwrap();
        let young = dir.path().join(".model-v00000003.safetensors.young.tmp");
        let other = dir.path().join(".notes.txt.old.tmp");
        std::fs::write(&young, b"x").unwrap();
        std::fs::write(&other, b"x").unwrap();
        assert_eq!(
            lock.remove_stale_temporaries(Duration::from_secs(60))
                .unwrap(),
            0
        );
        assert_eq!(lock.remove_stale_temporaries(Duration::ZERO).unwrap(), 1);
        assert!(!young.exists() && other.exists());
    }
}
