//! SRPO's networks with explicit backward passes, on nalgebra matrices.
//!
//! - [`tensor`]: the `[features, batch]` layout and the one GEMM (`srpo-compute`'s);
//! - [`layers`]: Linear, activations, LayerNorm, Dropout, Gaussian Fourier features — each a
//!   forward and a backward, checked against finite differences;
//! - [`nets`]: the Dirac policy / Q / V MLPs, the IQL critic and the ScoreNet behaviour model,
//!   loadable from and storable to upstream state_dict names (through `srpo-infer`'s plain
//!   weights, where the names are written once), and packable into `srpo-infer`'s frozen nets;
//! - [`optim`]: Adam/AdamW as PyTorch computes them, the cosine schedule;
//! - [`vp`], [`rng`], [`mixture`]: re-exported from `srpo-infer`.
#![deny(missing_docs)]
// the SIMD kernels, and their unsafe, live in srpo-compute
#![forbid(unsafe_code)]

pub mod layers;
pub mod nets;
pub mod optim;
pub mod tensor;

/// The analytic Gaussian-mixture ε* (from `srpo-infer`).
pub use srpo_infer::mixture;
/// The seedable, checkpointable generator (from `srpo-infer`).
pub use srpo_infer::rng;
/// The VP-SDE schedule (from `srpo-infer`).
pub use srpo_infer::vp;
