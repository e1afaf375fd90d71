//! SRPO's deterministic ("Dirac") policy, prepared for serving.

use std::cell::RefCell;

use srpo_model_format::{Activation, ObsNorm, PolicyWeights};

use crate::kernel::{self, Kernel, KernelUnavailable, PackedLayer};

/// Wrong buffer sizes handed to [`Policy::act`] or [`Policy::act_batch`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum ActError {
    /// The observation has the wrong width.
    #[error("observation has {found} values, the policy takes {expected}")]
    ObsLen {
        /// The policy's observation width (times the batch size for batches).
        expected: usize,
        /// What was passed.
        found: usize,
    },
    /// The action buffer has the wrong width.
    #[error("action buffer has {found} values, the policy writes {expected}")]
    ActLen {
        /// The policy's action width (times the batch size for batches).
        expected: usize,
        /// What was passed.
        found: usize,
    },
    /// A batch whose observations are not a whole number of rows.
    #[error("batch of {found} values is not a multiple of the observation width {obs_dim}")]
    Ragged {
        /// The policy's observation width.
        obs_dim: usize,
        /// What was passed.
        found: usize,
    },
}

/// Working memory for one forward pass at a time; reused across calls without allocating.
#[derive(Debug, Default, Clone)]
pub struct Scratch {
    a: Vec<f32>,
    b: Vec<f32>,
    nz: Vec<u32>,
}

impl Scratch {
    /// Scratch sized for `policy`, so its first call does not allocate either.
    pub fn for_policy(policy: &Policy) -> Self {
        let mut s = Scratch::default();
        s.fit(policy);
        s
    }

    fn fit(&mut self, p: &Policy) {
        if self.a.len() < p.max_width {
            self.a.resize(p.max_width, 0.0);
            self.b.resize(p.max_width, 0.0);
        }
        if self.nz.len() < p.max_width {
            self.nz.resize(p.max_width, 0);
        }
    }
}

thread_local! {
    static THREAD_SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

/// A policy ready to act: immutable, `Send + Sync`, weights packed for one [`Kernel`].
#[derive(Debug, Clone)]
pub struct Policy {
    kernel: Kernel,
    layers: Vec<PackedLayer>,
    obs_norm: Option<ObsNorm>,
    output_activation: Activation,
    obs_dim: usize,
    act_dim: usize,
    /// Widest padded activation or input, for scratch sizing.
    max_width: usize,
}

impl Policy {
    /// Prepares `weights` for the fastest kernel this CPU runs.
    pub fn new(weights: &PolicyWeights) -> Self {
        Self::pack(weights, Kernel::best())
    }

    /// Prepares `weights` for a given kernel, if this CPU runs it.
    pub fn with_kernel(weights: &PolicyWeights, kernel: Kernel) -> Result<Self, KernelUnavailable> {
        if kernel.is_available() {
            Ok(Self::pack(weights, kernel))
        } else {
            Err(KernelUnavailable(kernel))
        }
    }

    fn pack(w: &PolicyWeights, kernel: Kernel) -> Self {
        let n = w.layers().len();
        let layers: Vec<PackedLayer> = w
            .layers()
            .iter()
            .enumerate()
            .map(|(i, l)| {
                let act = if i + 1 == n {
                    // the output activation runs on the act_dim values only, after the kernel
                    Activation::Identity
                } else {
                    w.activation()
                };
                PackedLayer::pack(l, act, kernel)
            })
            .collect();
        let max_width = layers
            .iter()
            .map(|l| l.out_pad.max(l.in_dim))
            .max()
            .unwrap_or(0);
        Policy {
            kernel,
            layers,
            obs_norm: w.obs_norm().cloned(),
            output_activation: w.output_activation(),
            obs_dim: w.obs_dim(),
            act_dim: w.act_dim(),
            max_width,
        }
    }

    /// The kernel the weights are packed for.
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }
    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }
    /// Action width.
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// One forward pass with this thread's scratch (allocated on the thread's first call or
    /// when a wider policy is used; never in steady state).
    pub fn act(&self, obs: &[f32], action: &mut [f32]) -> Result<(), ActError> {
        THREAD_SCRATCH.with(|s| match s.try_borrow_mut() {
            Ok(mut s) => self.act_with(&mut s, obs, action),
            // only reachable if `act` were re-entered on one thread; stay correct regardless
            Err(_) => self.act_with(&mut Scratch::for_policy(self), obs, action),
        })
    }

    /// One forward pass with caller-owned scratch. Inputs are used as given: callers that take
    /// observations from outside check them for NaN first.
    pub fn act_with(
        &self,
        scratch: &mut Scratch,
        obs: &[f32],
        action: &mut [f32],
    ) -> Result<(), ActError> {
        if obs.len() != self.obs_dim {
            return Err(ActError::ObsLen {
                expected: self.obs_dim,
                found: obs.len(),
            });
        }
        if action.len() != self.act_dim {
            return Err(ActError::ActLen {
                expected: self.act_dim,
                found: action.len(),
            });
        }
        scratch.fit(self);
        self.forward(scratch, obs, action);
        Ok(())
    }

    /// Forward passes for a batch of row-major observations `[n, obs_dim]` into `[n, act_dim]`.
    pub fn act_batch(
        &self,
        scratch: &mut Scratch,
        obs: &[f32],
        actions: &mut [f32],
    ) -> Result<(), ActError> {
        if !obs.len().is_multiple_of(self.obs_dim) {
            return Err(ActError::Ragged {
                obs_dim: self.obs_dim,
                found: obs.len(),
            });
        }
        let n = obs.len() / self.obs_dim;
        if actions.len() != n * self.act_dim {
            return Err(ActError::ActLen {
                expected: n * self.act_dim,
                found: actions.len(),
            });
        }
        scratch.fit(self);
        for (o, a) in obs
            .chunks_exact(self.obs_dim)
            .zip(actions.chunks_exact_mut(self.act_dim))
        {
            self.forward(scratch, o, a);
        }
        Ok(())
    }

    fn forward(&self, s: &mut Scratch, obs: &[f32], action: &mut [f32]) {
        let (mut x, mut y) = (&mut s.a, &mut s.b);
        match &self.obs_norm {
            Some(n) => {
                for (((dst, v), m), sd) in x.iter_mut().zip(obs).zip(&n.mean).zip(&n.std) {
                    *dst = (v - m) / sd;
                }
            }
            None => x[..self.obs_dim].copy_from_slice(obs),
        }
        for layer in &self.layers {
            kernel::dense(self.kernel, layer, &x[..layer.in_dim], &mut s.nz, y);
            std::mem::swap(&mut x, &mut y);
        }
        for (a, v) in action.iter_mut().zip(x.iter()) {
            *a = self.output_activation.apply(*v);
        }
    }
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;
    use crate::reference;

    fn weights(dims: &[usize], seed: u64, act: Activation, norm: bool) -> PolicyWeights {
        srpo_test_kit::random_policy_with(dims, &mut srpo_test_kit::Rng(seed), act, norm)
    }

    fn close(a: &[f32], b: &[f32]) -> Result<(), TestCaseError> {
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            prop_assert!(
                (x - y).abs() <= 1e-5 * (1.0 + y.abs()),
                "index {i}: {x} vs {y}"
            );
        }
        Ok(())
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        /// Every kernel this CPU runs agrees with the nalgebra reference and with the portable
        /// kernel, on arbitrary widths (tiles, padding and split accumulators all exercised).
        #[test]
        fn kernels_match_reference(
            obs_dim in 1usize..40,
            hidden in proptest::collection::vec(1usize..300, 0..3),
            act_dim in 1usize..20,
            seed in any::<u64>(),
            act in prop_oneof![Just(Activation::Relu), Just(Activation::Tanh), Just(Activation::Mish)],
            norm in any::<bool>(),
        ) {
            let mut dims = vec![obs_dim];
            dims.extend(&hidden);
            dims.push(act_dim);
            let w = weights(&dims, seed, act, norm);
            let obs: Vec<f32> = (0..obs_dim).map(|i| ((i as f32 + seed as f32 % 7.0) * 0.37).sin()).collect();
            let want = reference::forward(&w, &obs);
            let portable = Policy::with_kernel(&w, Kernel::Portable).expect("portable");
            let mut base = vec![0.0; act_dim];
            portable.act(&obs, &mut base).expect("sizes");
            close(&base, &want)?;
            for k in Kernel::available() {
                let p = Policy::with_kernel(&w, k).expect("available");
                let mut got = vec![0.0; act_dim];
                p.act(&obs, &mut got).expect("sizes");
                close(&got, &base)?;
                prop_assert!(got.iter().all(|v| (-1.0..=1.0).contains(v)));
            }
        }

        /// A batch gives exactly the single-observation results, row by row.
        #[test]
        fn batch_equals_single(n in 1usize..6, seed in any::<u64>()) {
            let w = weights(&[11, 64, 64, 3], seed, Activation::Relu, false);
            let p = Policy::new(&w);
            let obs: Vec<f32> = (0..n * 11).map(|i| (i as f32 * 0.13 + seed as f32 % 5.0).cos()).collect();
            let mut batch = vec![0.0; n * 3];
            p.act_batch(&mut Scratch::for_policy(&p), &obs, &mut batch).expect("sizes");
            for (o, a) in obs.chunks(11).zip(batch.chunks(3)) {
                let mut one = [0.0; 3];
                p.act(o, &mut one).expect("sizes");
                prop_assert_eq!(&one[..], a);
            }
        }
    }

    #[test]
    fn wrong_sizes_are_errors() {
        let p = Policy::new(&weights(&[4, 8, 2], 1, Activation::Relu, false));
        let mut a = [0.0; 2];
        assert_eq!(
            p.act(&[0.0; 3], &mut a),
            Err(ActError::ObsLen {
                expected: 4,
                found: 3
            })
        );
        assert_eq!(
            p.act(&[0.0; 4], &mut [0.0; 3]),
            Err(ActError::ActLen {
                expected: 2,
                found: 3
            })
        );
        let mut s = Scratch::for_policy(&p);
        assert_eq!(
            p.act_batch(&mut s, &[0.0; 7], &mut [0.0; 2]),
            Err(ActError::Ragged {
                obs_dim: 4,
                found: 7
            })
        );
    }
}
