//! SRPO's frozen networks, forward only: what a diffusion sampler evaluates, and nothing of
//! training (no gradients, no optimiser), so that a server links none of it.
//!
//! - [`weights`]: the networks' weights as plain data under upstream's state_dict names — the
//!   one place those names are written, read here and by the trainer's networks (`srpo-nn`);
//! - [`nets`]: the behaviour model and the MLPs packed once on `srpo-compute`'s panels, with
//!   allocation-free batched forward passes;
//! - [`packed`]: a frozen Linear on the panels;
//! - [`ops`]: the forward pieces both sides share (LayerNorm, Fourier features, activations);
//! - [`vp`]: the VP-SDE schedule; [`rng`]: the seedable, checkpointable generator;
//!   [`mixture`]: the analytic Gaussian-mixture ε* the tests use.
#![deny(missing_docs)]
#![forbid(unsafe_code)]

pub mod mixture;
pub mod nets;
pub mod ops;
pub mod packed;
pub mod rng;
pub mod vp;
pub mod weights;

/// A dense f32 matrix, column-major: a batch is `[features, batch]`, one sample per column.
pub type Mat = nalgebra::DMatrix<f32>;
