//! The SRPO policy forward pass, the one implementation the server, the trainer's evaluation
//! and the benches share.
//!
//! [`Policy`] is prepared once from validated [`PolicyWeights`]: weights are re-packed
//! input-major into output tiles for the [`Kernel`] chosen at run time (AVX-512, AVX2+FMA or
//! portable), so [`Policy::act`] is one pass over the weights with no allocation. The hidden
//! ReLU outputs that are exactly zero are skipped, which halves the weight traffic of a
//! typical layer without changing the result. [`reference`](mod@reference) is a plain nalgebra forward used to
//! check and benchmark the kernels.

#![deny(missing_docs)]

mod dirac;
pub mod kernel;
pub mod observation;
pub mod reference;

pub use dirac::{ActError, Policy, Scratch};
pub use kernel::{Kernel, KernelChoice, KernelUnavailable};
pub use srpo_model_format::PolicyWeights;
