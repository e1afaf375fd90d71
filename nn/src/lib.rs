//! SRPO's networks with explicit backward passes, on nalgebra matrices.
//!
//! - [`tensor`]: the `[features, batch]` layout and the one GEMM (matrixmultiply's SIMD sgemm,
//!   split over the rayon pool for large products);
//! - [`layers`]: Linear, activations, LayerNorm, Dropout, Gaussian Fourier features — each a
//!   forward and a backward, checked against finite differences;
//! - [`nets`]: the Dirac policy / Q / V MLPs, the IQL critic and the ScoreNet behaviour model,
//!   loadable from and storable to upstream state_dict names;
//! - [`optim`]: Adam/AdamW as PyTorch computes them, the cosine schedule;
//! - [`vp`]: the VP-SDE schedule;
//! - [`rng`]: the seedable, checkpointable random generator.
#![deny(missing_docs)]
// only `tensor::gemm` calls into matrixmultiply's SIMD kernel
#![deny(unsafe_code)]

pub mod layers;
pub mod mixture;
pub mod nets;
pub mod optim;
pub mod rng;
pub mod tensor;
pub mod vp;
