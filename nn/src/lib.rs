//! SRPO's networks with explicit backward passes, on nalgebra matrices.
//!
//! - [`tensor`]: the `[features, batch]` layout and the one GEMM (matrixmultiply's SIMD sgemm,
//!   split over the rayon pool for large products);
//! - [`layers`]: Linear, activations, LayerNorm, Dropout, Gaussian Fourier features — each a
//!   forward and a backward, checked against finite differences;
//! - [`nets`]: the Dirac policy / Q / V MLPs, the IQL critic and the ScoreNet behaviour model,
//!   loadable from and storable to upstream state_dict names;
//! - [`optim`]: Adam/AdamW as PyTorch computes them, the cosine schedule;
//! - [`packed`]: frozen Linear layers packed once for inference, with their SIMD kernel;
//! - [`vp`]: the VP-SDE schedule;
//! - [`rng`]: the seedable, checkpointable random generator.
#![deny(missing_docs)]
// only `tensor::gemm` (matrixmultiply's SIMD kernel) and `packed` (the inference kernel)
// use unsafe
#![deny(unsafe_code)]

pub mod layers;
pub mod mixture;
pub mod nets;
pub mod optim;
pub mod packed;
pub mod rng;
pub mod tensor;
pub mod vp;
