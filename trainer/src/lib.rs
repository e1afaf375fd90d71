//! The offline SRPO trainer: datasets, the three stages, presets, checkpoints and the model
//! versions it writes. The binary `srpo-train` is a thin CLI over this library.
#![deny(missing_docs)]

pub mod data;
pub mod stages;
