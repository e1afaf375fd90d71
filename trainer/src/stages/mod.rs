//! The three SRPO stages (§4–§6 of the spec), each a struct holding its networks and
//! optimisers with a `step` that draws its own batch, and the pure loss/gradient functions the
//! parity tests call with fixed inputs.

pub mod baselines;
pub mod behavior;
pub mod critic;
pub mod policy;

use srpo_nn::rng::Rng;
use srpo_nn::tensor::{Mat, from_samples};

use crate::data::Dataset;

/// One batch of transitions as `[features, batch]` matrices.
#[derive(Debug, Clone)]
pub struct Batch {
    /// States `[S, B]`.
    pub s: Mat,
    /// Actions `[A, B]`.
    pub a: Mat,
    /// Rewards `[1, B]`.
    pub r: Mat,
    /// Next states `[S, B]`.
    pub s_next: Mat,
    /// Terminal flags `[1, B]`.
    pub d: Mat,
}

impl Batch {
    /// Gathers the transitions `idx` of `data`.
    pub fn gather(data: &Dataset, idx: &[u32]) -> Batch {
        let rows = |src: &[f32], w: usize| {
            let mut out = Vec::with_capacity(idx.len() * w);
            for &i in idx {
                let i = i as usize;
                out.extend_from_slice(&src[i * w..(i + 1) * w]);
            }
            from_samples(w, &out)
        };
        Batch {
            s: rows(&data.obs, data.obs_dim),
            a: rows(&data.act, data.act_dim),
            r: rows(&data.rew, 1),
            s_next: rows(&data.next_obs, data.obs_dim),
            d: rows(&data.done, 1),
        }
    }

    /// `n` random transitions of the given widths (standard-normal states and rewards,
    /// uniform actions in [−1, 1], no terminals): what the step benchmarks train on.
    pub fn random((obs_dim, act_dim): (usize, usize), n: usize, rng: &mut Rng) -> Batch {
        let mut randn = |rows: usize| Mat::from_fn(rows, n, |_, _| rng.normal());
        let (s, r, s_next) = (randn(obs_dim), randn(1), randn(obs_dim));
        Batch {
            s,
            a: Mat::from_fn(act_dim, n, |_, _| rng.uniform() * 2.0 - 1.0),
            r,
            s_next,
            d: Mat::zeros(1, n),
        }
    }
}
