//! The SRPO policy forward pass, the one implementation the server, the trainer's evaluation
//! and the benches share.
//!
//! [`Policy`] is prepared once from validated [`PolicyWeights`]: each layer is packed twice
//! for the [`Kernel`] chosen at run time (AVX-512, AVX2+FMA or portable), by `srpo-compute`.
//! [`Policy::act`] runs one observation as mat-vecs that skip the hidden ReLU outputs that are
//! exactly zero (about half: it halves the weight traffic without changing the result);
//! [`Policy::act_batch`] multiplies the whole batch by each layer's panels at once, so each
//! weight is loaded once per tile of observations instead of once per observation;
//! [`SplitPolicy`] splits large batches over helper threads. [`reference`](mod@reference) is a plain nalgebra forward used to
//! check and benchmark the kernels.

#![deny(missing_docs)]
#![forbid(unsafe_code)]

mod dirac;
pub mod observation;
pub mod reference;
mod split;

pub use dirac::{ActError, Policy, Scratch};
pub use split::{SPLIT_MIN_ROWS, SplitError, SplitPolicy};
pub use srpo_compute::{Kernel, KernelChoice, KernelUnavailable};
pub use srpo_model_format::PolicyWeights;
