//! SRPO's deterministic ("Dirac") policy, prepared for serving.

use std::cell::RefCell;

use srpo_compute::matvec::MatVecLayer;
use srpo_compute::panel::{Epilogue, PanelLinear};
use srpo_compute::{Kernel, KernelUnavailable};
use srpo_model_format::{Activation, Linear, ObsNorm, PolicyWeights};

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

/// Batches smaller than this run row by row: the mat-vec skips the zeros a ReLU leaves, which
/// beats loading each weight once for two rows (criterion, AVX2: 2 rows as a GEMM took
/// 2.5× one row, 4 rows 2.7×).
const BATCH_GEMM_MIN: usize = 3;

/// Working memory for one forward pass at a time; reused across calls without allocating
/// (a batch larger than any before grows it once).
#[derive(Debug, Default, Clone)]
pub struct Scratch {
    a: Vec<f32>,
    b: Vec<f32>,
    nz: Vec<u32>,
}

impl Scratch {
    /// Scratch sized for `policy`, so its first call does not allocate either.
    pub fn for_policy(policy: &Policy) -> Self {
        Self::for_batch(policy, 1)
    }

    /// Scratch sized for batches of up to `rows` observations of `policy`.
    pub fn for_batch(policy: &Policy, rows: usize) -> Self {
        let mut s = Scratch::default();
        s.fit_rows(policy, rows);
        s
    }

    fn fit(&mut self, p: &Policy) {
        self.fit_rows(p, 1);
    }

    /// Room for `rows` observations' activations.
    fn fit_rows(&mut self, p: &Policy, rows: usize) {
        let len = p.max_width * rows;
        if self.a.len() < len {
            self.a.resize(len, 0.0);
            self.b.resize(len, 0.0);
        }
        if self.nz.len() < p.max_width {
            self.nz.resize(p.max_width, 0);
        }
    }
}

thread_local! {
    static THREAD_SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

/// One layer packed both ways: for one observation and for batches.
#[derive(Debug, Clone)]
struct Layer {
    single: MatVecLayer,
    batch: PanelLinear,
    /// The activation after the layer; ReLU is fused into both kernels' stores.
    activation: Activation,
}

impl Layer {
    fn pack(l: &Linear, activation: Activation, kernel: Kernel) -> Self {
        let relu = activation == Activation::Relu;
        let dims = (l.out_dim, l.in_dim);
        Layer {
            single: MatVecLayer::pack(kernel, dims, &l.weight, &l.bias, relu),
            batch: PanelLinear::pack(kernel, dims, |r, c| l.weight[r * l.in_dim + c], &l.bias),
            activation,
        }
    }

    /// The activation the kernels do not fuse, applied to `v`.
    fn finish(&self, v: &mut [f32]) {
        if !matches!(self.activation, Activation::Relu | Activation::Identity) {
            for x in v {
                *x = self.activation.apply(*x);
            }
        }
    }
}

/// A policy ready to act: immutable, `Send + Sync`, weights packed for one [`Kernel`].
#[derive(Debug, Clone)]
pub struct Policy {
    kernel: Kernel,
    layers: Vec<Layer>,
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
        Ok(Self::pack(weights, kernel.checked()?))
    }

    fn pack(w: &PolicyWeights, kernel: Kernel) -> Self {
        let n = w.layers().len();
        let layers: Vec<Layer> = w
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
                Layer::pack(l, act, kernel)
            })
            .collect();
        let max_width = layers
            .iter()
            .map(|l| l.single.out_pad().max(l.single.in_dim()))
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

    /// Forward passes for a batch of row-major observations `[n, obs_dim]` into `[n, act_dim]`
    /// with this thread's scratch (grown on the thread's first batch of a new size; never in
    /// steady state). See [`Policy::act_batch_with`].
    pub fn act_batch(&self, obs: &[f32], actions: &mut [f32]) -> Result<(), ActError> {
        THREAD_SCRATCH.with(|s| match s.try_borrow_mut() {
            Ok(mut s) => self.act_batch_with(&mut s, obs, actions),
            Err(_) => self.act_batch_with(&mut Scratch::default(), obs, actions),
        })
    }

    /// Forward passes for a batch with caller-owned scratch: one product of the batch with
    /// each layer (one or two observations take [`Policy::act`]'s path). Equal to `act` row
    /// by row up to the order of summation.
    pub fn act_batch_with(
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
        if n < BATCH_GEMM_MIN {
            scratch.fit(self);
            for (o, a) in obs
                .chunks_exact(self.obs_dim)
                .zip(actions.chunks_exact_mut(self.act_dim))
            {
                self.forward(scratch, o, a);
            }
        } else {
            scratch.fit_rows(self, n);
            self.forward_batch(scratch, obs, actions, n);
        }
        Ok(())
    }

    /// Writes the normalised observations to the front of `x`.
    fn normalise(&self, obs: &[f32], x: &mut [f32]) {
        match &self.obs_norm {
            Some(norm) => {
                for (row, out) in obs
                    .chunks_exact(self.obs_dim)
                    .zip(x.chunks_exact_mut(self.obs_dim))
                {
                    for (((dst, v), m), sd) in
                        out.iter_mut().zip(row).zip(&norm.mean).zip(&norm.std)
                    {
                        *dst = (v - m) / sd;
                    }
                }
            }
            None => x[..obs.len()].copy_from_slice(obs),
        }
    }

    fn forward_batch(&self, s: &mut Scratch, obs: &[f32], actions: &mut [f32], n: usize) {
        let (mut x, mut y) = (&mut s.a, &mut s.b);
        self.normalise(obs, x);
        for layer in &self.layers {
            let l = &layer.batch;
            let epi = if layer.activation == Activation::Relu {
                Epilogue::Relu
            } else {
                Epilogue::Set
            };
            let out = &mut y[..n * l.out_dim()];
            l.run(&x[..n * l.in_dim()], out, n, epi);
            layer.finish(out);
            std::mem::swap(&mut x, &mut y);
        }
        for (a, v) in actions.iter_mut().zip(x.iter()) {
            *a = self.output_activation.apply(*v);
        }
    }

    fn forward(&self, s: &mut Scratch, obs: &[f32], action: &mut [f32]) {
        let (mut x, mut y) = (&mut s.a, &mut s.b);
        self.normalise(obs, x);
        for layer in &self.layers {
            let l = &layer.single;
            l.run(&x[..l.in_dim()], &mut s.nz, y);
            layer.finish(&mut y[..l.out_dim()]);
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

        /// A batch gives the single-observation results row by row, for every kernel, batch
        /// size (every remainder tile) and activation; up to summation order.
        #[test]
        fn batch_equals_single(
            n in 1usize..30,
            hidden in 1usize..80,
            seed in any::<u64>(),
            act in prop_oneof![Just(Activation::Relu), Just(Activation::Tanh), Just(Activation::Mish)],
            norm in any::<bool>(),
        ) {
            let w = weights(&[11, hidden, 37, 3], seed, act, norm);
            let obs: Vec<f32> = (0..n * 11).map(|i| (i as f32 * 0.13 + seed as f32 % 5.0).cos()).collect();
            for k in Kernel::available() {
                let p = Policy::with_kernel(&w, k).expect("available");
                let mut batch = vec![0.0; n * 3];
                p.act_batch(&obs, &mut batch).expect("sizes");
                for (o, a) in obs.chunks(11).zip(batch.chunks(3)) {
                    let mut one = [0.0; 3];
                    p.act(o, &mut one).expect("sizes");
                    close(a, &one)?;
                }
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
            p.act_batch_with(&mut s, &[0.0; 7], &mut [0.0; 2]),
            Err(ActError::Ragged {
                obs_dim: 4,
                found: 7
            })
        );
    }
}
