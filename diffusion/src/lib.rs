//! Diffusion-sampling policies (spec §10), served next to SRPO's deterministic policy so the
//! two can be compared through the same server: each draws N candidate actions from the
//! behaviour model ε_ψ stored in the model file and picks among them with the stored critic.
//!
//! - [`schedule`]: the discrete DDPM schedule of IDQL and Diffusion-QL, mapped onto the
//!   continuous VP-SDE the behaviour model was trained on;
//! - [`ddpm`]: the two ancestral reverse steps (IDQL's √β noise, Diffusion-QL's posterior);
//! - [`dpm_solver`]: DPM-Solver, singlestep, orders 1–3 (SfBC's sampler);
//! - [`select`]: the three ways of choosing among candidates;
//! - [`model`]: what a sampler needs from a noise predictor and a critic, for the learned
//!   networks and for analytic test models;
//! - [`DiffusionPolicy`]: one sampler with its buffers allocated once, the candidates split
//!   over worker threads, seeded.
#![deny(missing_docs)]
#![forbid(unsafe_code)]

pub mod ddpm;
pub mod dpm_solver;
pub mod model;
mod policy;
pub mod schedule;
pub mod select;

pub use policy::{DiffusionPolicy, LearnedSampler, SampleError, SamplerConfig, SamplerKind};
