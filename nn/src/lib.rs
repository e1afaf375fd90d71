//! SRPO's networks with explicit backward passes, on nalgebra matrices.
//!
//! - [`tensor`]: the `[features, batch]` layout and the one GEMM (`srpo-compute`'s);
//! - [`layers`]: Linear, activations, LayerNorm, Dropout, Gaussian Fourier features — each a
//!   forward and a backward, checked against finite differences;
//! - [`nets`]: the Dirac policy / Q / V MLPs, the IQL critic and the ScoreNet behaviour model,
//!   loadable from and storable to upstream state_dict names;
//! - [`optim`]: Adam/AdamW as PyTorch computes them, the cosine schedule;
//! - [`packed`]: frozen Linear layers packed once for inference (`srpo-compute`'s panels);
//! - [`vp`]: the VP-SDE schedule;
//! - [`rng`]: the seedable, checkpointable random generator.
#![deny(missing_docs)]
// the SIMD kernels, and their unsafe, live in srpo-compute
#![forbid(unsafe_code)]

pub mod layers;
pub mod mixture;
pub mod nets;
pub mod optim;
pub mod packed;
pub mod rng;
pub mod tensor;
pub mod vp;
