//! Shared workloads for the benchmarks: deterministic random policies of given dims.
#![forbid(unsafe_code)]

use srpo_model_format::{Activation, Limits, Linear, ModelFile, ModelInfo, PolicyWeights};

/// A deterministic pseudo-random policy `dims[0] → … → dims[last]`, ReLU/tanh, weights scaled
/// like PyTorch's default init so hidden activations are about half zeros, as in a real model.
pub fn random_policy(dims: &[usize], seed: u64) -> PolicyWeights {
    let mut rng = SplitMix(seed);
    let layers = dims
        .windows(2)
        .map(|d| {
            let bound = 1.0 / (d[0] as f32).sqrt();
            Linear {
                out_dim: d[1],
                in_dim: d[0],
                weight: (0..d[0] * d[1]).map(|_| rng.uniform() * bound).collect(),
                bias: (0..d[1]).map(|_| rng.uniform() * bound).collect(),
            }
        })
        .collect();
    match PolicyWeights::new(
        layers,
        Activation::Relu,
        Activation::Tanh,
        None,
        &Limits::default(),
    ) {
        Ok(w) => w,
        Err(e) => panic!("benchmark dims {dims:?} are invalid: {e}"),
    }
}

/// A deterministic observation of width `n` in [-1, 1].
pub fn random_obs(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = SplitMix(seed ^ 0xA5A5);
    (0..n).map(|_| rng.uniform()).collect()
}

/// A serialised model file of the given policy.
pub fn model_bytes(w: &PolicyWeights) -> Vec<u8> {
    let info = ModelInfo {
        model_version: 1,
        ..ModelInfo::default()
    };
    match ModelFile::new(info, w.clone()).to_bytes() {
        Ok(b) => b,
        Err(e) => panic!("serialising the benchmark model: {e}"),
    }
}

/// SplitMix64: tiny, seedable, good enough for weights.
struct SplitMix(u64);

impl SplitMix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [-1, 1).
    fn uniform(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 23) as f32 - 1.0
    }
}
