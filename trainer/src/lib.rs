//! The offline SRPO trainer: datasets, the three stages, presets, stage files and the model
//! versions it writes. The binary `srpo-train` is a thin CLI over [`run::train`].
//!
//! - [`data`]: D4RL-layout datasets (`.npz`), Q-learning transitions, reward scaling, the batch
//!   sampler, the 2D bandit generators;
//! - [`stages`]: the behaviour model (ε-MSE), the IQL critic, SRPO policy extraction — the
//!   losses and gradients, on [`srpo_nn`]'s explicit backward passes;
//! - [`config`]: presets and upstream's per-task defaults;
//! - [`run`]: the pipeline, snapshots, reuse of finished stages, model versions;
//! - [`checkpoint`], [`report`]: stage files; progress bars, CSV and PNG loss curves.
#![forbid(unsafe_code)]
#![deny(missing_docs)]

pub mod checkpoint;
pub mod config;
pub mod data;
pub mod envs;
pub mod report;
pub mod run;
pub mod stages;

use std::path::{Path, PathBuf};

/// Why a run stopped before the end.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A file or directory could not be read or written.
    #[error("{}: {error}", path.display())]
    Io {
        /// The path.
        path: PathBuf,
        /// The I/O error.
        error: std::io::Error,
    },
    /// The dataset is unusable.
    #[error(transparent)]
    Data(#[from] data::DataError),
    /// A checkpoint or stage file is unusable (names the file).
    #[error("{0}")]
    Stage(String),
    /// A model version or stage file could not be written.
    #[error("writing: {0}")]
    Write(String),
    /// A loss-curve image could not be drawn.
    #[error("plotting: {0}")]
    Plot(String),
    /// Ctrl-C: the stage was snapshotted and can be resumed.
    #[error("interrupted in the {stage} stage at step {step}; snapshot {} (continue with --resume)", snapshot.display())]
    Interrupted {
        /// The stage.
        stage: &'static str,
        /// Steps done.
        step: u64,
        /// The snapshot.
        snapshot: PathBuf,
    },
    /// A loss became NaN or infinite.
    #[error(
        "the {stage} stage diverged at step {step}: `{loss}` is not finite (try a smaller --beta or learning rate)"
    )]
    Diverged {
        /// The stage.
        stage: &'static str,
        /// The step.
        step: u64,
        /// The loss column.
        loss: &'static str,
    },
}

impl From<srpo_model_format::WriteError> for TrainError {
    fn from(e: srpo_model_format::WriteError) -> Self {
        TrainError::Write(e.to_string())
    }
}

impl TrainError {
    /// An I/O error at `path`.
    pub fn io(path: &Path, error: std::io::Error) -> Self {
        TrainError::Io {
            path: path.to_path_buf(),
            error,
        }
    }
}
