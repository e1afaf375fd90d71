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
    read_safetensors_with_metadata,
};

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::schema::keys;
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

/// Reads a state_dict from `.safetensors` or `.pth` (PyTorch zip), told apart by content. A
/// `.safetensors` file whose metadata has model-file keys must be a valid model file.
pub fn read_state_dict(path: &Path) -> Result<BTreeMap<String, Tensor>, ImportError> {
    let bytes = std::fs::read(path).map_err(|error| ImportError::Io {
        path: path.to_path_buf(),
        error,
    })?;
    if bytes.starts_with(b"PK\x03\x04") {
        return read_pth(path, &bytes);
    }
    let (tensors, meta) = read_safetensors_with_metadata(path, &bytes)?;
    // a model file (or a state_dict that says it is one) is read as one: import never takes
    // a file that a server and `srpo-model inspect` refuse, e.g. one whose checksum fails
    if let Some(key) = meta.keys().find(|k| keys::RESERVED.contains(&k.as_str())) {
        crate::ModelFile::parse(&bytes).map_err(|e| ImportError::Container {
            path: path.to_path_buf(),
            reason: format!(
                "its metadata has the model-file key `{key}`, but it is not a valid model file: {e}"
            ),
        })?;
    }
    Ok(tensors)
}
