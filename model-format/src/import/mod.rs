//! Turning PyTorch state_dicts into model files.
//!
//! A user of the official SRPO code exports `policy.state_dict()` (or `SRPO.state_dict()`,
//! whose keys carry `SRPO_policy.` and `diffusion_behavior.` prefixes) either with
//! `safetensors.torch.save_file` or with `torch.save`. Both are read here without Python:
//! [`read_state_dict`] detects the container, [`model_from_state_dict`] infers the dims from
//! the shapes and builds a validated [`ModelFile`](crate::ModelFile).

mod pickle;
mod pth;
mod state_dict;

pub use pth::read_pth;
pub use state_dict::{
    ImportOptions, behavior_from_state_dict, critic_from_state_dict, model_from_state_dict,
    read_safetensors_state_dict, read_safetensors_with_metadata,
};

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::weights::Tensor;

/// Why a state_dict could not be imported.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ImportError {
    /// The file could not be read.
    #[error("{}: {error}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        error: std::io::Error,
    },
    /// The container (zip, pickle or safetensors) is malformed or uses something unsupported.
    #[error("{}: {reason}", path.display())]
    Container {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The tensors do not form an SRPO policy.
    #[error("{}: {reason}", path.display())]
    Layout {
        /// The file.
        path: PathBuf,
        /// What is wrong, naming the tensor.
        reason: String,
    },
    /// The resulting weights fail validation.
    #[error("{}: {error}", path.display())]
    Weights {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        error: crate::error::WeightsError,
    },
}

/// Reads a state_dict from `.safetensors` or `.pth` (PyTorch zip), told apart by content.
pub fn read_state_dict(path: &Path) -> Result<BTreeMap<String, Tensor>, ImportError> {
    let bytes = std::fs::read(path).map_err(|error| ImportError::Io {
        path: path.to_path_buf(),
        error,
    })?;
    if bytes.starts_with(b"PK\x03\x04") {
        read_pth(path, &bytes)
    } else {
        read_safetensors_state_dict(path, &bytes)
    }
}
