//! SRPO's numeric kernels, behind one run-time CPU dispatch.
//!
//! - [`Kernel`]: the instruction set (AVX-512, AVX2+FMA, portable), detected once; every
//!   kernel below is instantiated for each, from one definition, in `simd`;
//! - [`matvec`]: one observation through a layer, skipping the zero inputs a ReLU leaves (the
//!   policy's single-request path);
//! - [`panel`]: frozen weights packed once, multiplied by a batch (the policy's batches, the
//!   diffusion samplers' networks);
//! - [`gemm`]: the training GEMM, general strides, split over threads for large products;
//! - [`elementwise`]: the activations and their derivatives, vectorised per kernel;
//! - [`peak`]: the machine's FMA limit, measured, for reporting kernels as a share of it;
//! - [`team`]: helper threads that take a share of one request's work beside the caller.
//!
//! All of the workspace's SIMD `unsafe` lives here.
#![deny(missing_docs)]

pub mod elementwise;
pub mod gemm;
mod kernel;
pub mod matvec;
pub mod panel;
pub mod peak;
mod simd;
pub mod team;

pub use kernel::{Kernel, KernelChoice, KernelUnavailable};
