//! Who can put a model in front of the server. A model file is code-equivalent (it decides
//! every action), so it is read only if it is a regular file inside the model directory (a
//! symlink must resolve there, and the file is opened without following links, so no swap
//! between the check and the open can redirect it), owned by the server's user and not
//! writable by everyone — unless the operator says otherwise (`--allow-foreign-files`).
//! Owner and mode are checked on the open handle, not on the path.

use std::fs::File;
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};

use rustix::fs::{Mode, OFlags};

/// Why a file in the model directory is not read.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum AccessError {
    /// The file, or its link target, is not directly inside the model directory.
    #[error("{} resolves to {}, outside the model directory {}", path.display(), target.display(), dir.display())]
    Outside {
        /// The directory entry.
        path: PathBuf,
        /// Where it leads.
        target: PathBuf,
        /// The model directory.
        dir: PathBuf,
    },
    /// Not a regular file (a FIFO, a device, a directory).
    #[error("{} is not a regular file", path.display())]
    NotAFile {
        /// The file.
        path: PathBuf,
    },
    /// Owned by another user.
    #[error("{} is owned by uid {owner}, not by the server's uid {uid} (--allow-foreign-files reads it anyway)", path.display())]
    NotOwned {
        /// The file.
        path: PathBuf,
        /// Its owner.
        owner: u32,
        /// The server's effective uid.
        uid: u32,
    },
    /// Anyone may write it.
    #[error("{} is world-writable (mode {mode:o}; --allow-foreign-files reads it anyway)", path.display())]
    WorldWritable {
        /// The file.
        path: PathBuf,
        /// Its permission bits.
        mode: u32,
    },
    /// It could not be opened or inspected.
    #[error("{}: {error}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        error: std::io::Error,
    },
}

/// The rules for one model directory.
#[derive(Debug, Clone)]
pub struct Access {
    /// The model directory, canonical (symlinks resolved).
    dir: PathBuf,
    /// Skip the owner and mode checks.
    allow_foreign: bool,
    /// The owner files must have: the server's effective uid.
    uid: u32,
}

impl Access {
    /// Rules for `dir`; warns once if the directory itself is writable by everyone.
    pub fn new(dir: &Path, allow_foreign: bool) -> std::io::Result<Self> {
        let dir = dir.canonicalize()?;
        if let Ok(m) = std::fs::metadata(&dir)
            && m.mode() & 0o002 != 0
        {
            tracing::warn!(dir = %dir.display(), "the model directory is world-writable: anyone can delete or replace its files (files of other users are still refused)");
        }
        Ok(Access {
            dir,
            allow_foreign,
            uid: rustix::process::geteuid().as_raw(),
        })
    }

    /// Opens a model file after the checks above; the handle is what was checked.
    pub fn open(&self, path: &Path) -> Result<File, AccessError> {
        let io = |error: std::io::Error| AccessError::Io {
            path: path.to_path_buf(),
            error,
        };
        let link = std::fs::symlink_metadata(path).map_err(io)?;
        let target = if link.file_type().is_symlink() {
            path.canonicalize().map_err(io)?
        } else {
            path.to_path_buf()
        };
        let inside = target.parent().and_then(|p| p.canonicalize().ok()) == Some(self.dir.clone());
        if !inside {
            return Err(AccessError::Outside {
                path: path.to_path_buf(),
                target,
                dir: self.dir.clone(),
            });
        }
        // NOFOLLOW: a link put there since the check fails instead of being followed;
        // NONBLOCK: opening a FIFO planted as a model file must not hang the reload thread
        let fd = rustix::fs::open(
            &target,
            OFlags::RDONLY | OFlags::NOFOLLOW | OFlags::NONBLOCK | OFlags::CLOEXEC,
            Mode::empty(),
        )
        .map_err(|e| io(e.into()))?;
        let file = File::from(fd);
        let meta = file.metadata().map_err(io)?;
        if !meta.is_file() {
            return Err(AccessError::NotAFile {
                path: path.to_path_buf(),
            });
        }
        if !self.allow_foreign {
            if meta.uid() != self.uid {
                return Err(AccessError::NotOwned {
                    path: path.to_path_buf(),
                    owner: meta.uid(),
                    uid: self.uid,
                });
            }
            if meta.mode() & 0o002 != 0 {
                return Err(AccessError::WorldWritable {
                    path: path.to_path_buf(),
                    mode: meta.mode() & 0o7777,
                });
            }
        }
        Ok(file)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    fn dir() -> tempfile::TempDir {
        tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"))
    }

    #[test]
    fn own_files_inside_the_directory_open() {
        let d = dir();
        let f = d.path().join("m.safetensors");
        std::fs::write(&f, b"x").unwrap_or_else(|e| panic!("{e}"));
        let a = Access::new(d.path(), false).unwrap_or_else(|e| panic!("{e}"));
        assert!(a.open(&f).is_ok());
        // a link to a file of the same directory is fine too
        let l = d.path().join("current.safetensors");
        std::os::unix::fs::symlink(&f, &l).unwrap_or_else(|e| panic!("{e}"));
        assert!(a.open(&l).is_ok());
    }

    #[test]
    fn links_out_of_the_directory_are_refused() {
        let (d, other) = (dir(), dir());
        let outside = other.path().join("evil.safetensors");
        std::fs::write(&outside, b"x").unwrap_or_else(|e| panic!("{e}"));
        let l = d.path().join("m.safetensors");
        std::os::unix::fs::symlink(&outside, &l).unwrap_or_else(|e| panic!("{e}"));
        let a = Access::new(d.path(), true).unwrap_or_else(|e| panic!("{e}"));
        assert!(matches!(a.open(&l), Err(AccessError::Outside { .. })));
        // and a path that names another directory
        assert!(matches!(a.open(&outside), Err(AccessError::Outside { .. })));
        let sub = d.path().join("sub");
        std::fs::create_dir(&sub).unwrap_or_else(|e| panic!("{e}"));
        std::fs::write(sub.join("x.safetensors"), b"x").unwrap_or_else(|e| panic!("{e}"));
        let up = sub
            .join("..")
            .join("..")
            .join(other.path().file_name().unwrap_or_default());
        assert!(a.open(&up.join("evil.safetensors")).is_err());
    }

    #[test]
    fn world_writable_files_are_refused_unless_allowed() {
        let d = dir();
        let f = d.path().join("m.safetensors");
        std::fs::write(&f, b"x").unwrap_or_else(|e| panic!("{e}"));
        std::fs::set_permissions(&f, std::fs::Permissions::from_mode(0o666))
            .unwrap_or_else(|e| panic!("{e}"));
        let strict = Access::new(d.path(), false).unwrap_or_else(|e| panic!("{e}"));
        let err = strict.open(&f).expect_err("world-writable");
        assert!(
            err.to_string().contains("world-writable (mode 666"),
            "{err}"
        );
        let lax = Access::new(d.path(), true).unwrap_or_else(|e| panic!("{e}"));
        assert!(lax.open(&f).is_ok());
    }

    #[test]
    fn files_of_other_users_are_refused_unless_allowed() {
        let d = dir();
        let f = d.path().join("m.safetensors");
        std::fs::write(&f, b"x").unwrap_or_else(|e| panic!("{e}"));
        // the same file seen by a server running as another user
        let mut other = Access::new(d.path(), false).unwrap_or_else(|e| panic!("{e}"));
        other.uid = other.uid.wrapping_add(1);
        let err = other.open(&f).expect_err("not owned");
        assert!(matches!(err, AccessError::NotOwned { .. }), "{err}");
        assert!(err.to_string().contains("--allow-foreign-files"), "{err}");
        other.allow_foreign = true;
        assert!(other.open(&f).is_ok());
    }

    #[test]
    fn a_fifo_named_like_a_model_does_not_hang() {
        let d = dir();
        let f = d.path().join("m.safetensors");
        rustix::fs::mkfifoat(rustix::fs::CWD, &f, Mode::RUSR | Mode::WUSR)
            .unwrap_or_else(|e| panic!("{e}"));
        let a = Access::new(d.path(), false).unwrap_or_else(|e| panic!("{e}"));
        assert!(matches!(a.open(&f), Err(AccessError::NotAFile { .. })));
    }
}
