//! Versioned SRPO model files.
//!
//! A model file is a [safetensors](https://github.com/huggingface/safetensors) container whose
//! `__metadata__` carries the srpo schema (format name and version, model version, dims,
//! activations, provenance, optional sha256) and whose tensors are named like PyTorch's
//! `state_dict` of SRPO's `Dirac_Policy` (`net.0.weight` `[out, in]`, ...). The normative
//! description is `docs/FORMAT.md`.
//!
//! Three stages, three types:
//! - [`ModelFile::parse`] / [`ModelFile::read`]: every check (container, schema, shapes,
//!   finiteness, checksum) runs before a [`ModelFile`] exists, so nothing unchecked is ever used;
//! - [`ModelFile`]: owned, validated weights, no I/O;
//! - the `srpo-policy` crate turns [`PolicyWeights`] into a prepared, runnable policy.
//!
//! [`write_atomic`] replaces a file so that a concurrent reader sees either the old or the new
//! file, never a partial one. [`import`] turns PyTorch state_dicts (`.safetensors` or `.pth`)
//! into model files. [`dir`] numbers new versions in a model directory ([`VersionLock`]) and
//! says which of its files a server considers ([`is_candidate`]).
#![forbid(unsafe_code)]
#![deny(missing_docs)]

pub mod dir;
mod error;
pub mod import;
mod read;
pub mod schema;
mod weights;
mod write;

pub use dir::{VersionLock, is_candidate};
pub use error::{FormatError, ParseError, WeightsError, WriteError};
pub use read::{ModelFile, hex_sha256};
pub use schema::{Activation, BehaviorSpec, CriticSpec, Limits, ModelInfo};
pub use weights::{ComponentWeights, Linear, ObsNorm, PolicyWeights, Tensor};
pub use write::{default_file_name, rfc3339_utc, state_dict_to_bytes, write_atomic};
