//! Seeded random data for tests at every level: a small generator and random policies. Its own
//! crate, on the model format alone, so the bottom crates' unit tests need not build the
//! integration-test crate (which builds the whole workspace).

use srpo_model_format::{Activation, Limits, Linear, ObsNorm, PolicyWeights};

/// SplitMix64, for seeded corpora and weights.
#[derive(Debug, Clone)]
pub struct Rng(pub u64);

impl Rng {
    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in `0..n` (`n > 0`).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
    /// Uniform in [-1, 1).
    pub fn uniform(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 23) as f32 - 1.0
    }
    /// `n` uniform values scaled by `scale`.
    pub fn vec(&mut self, n: usize, scale: f32) -> Vec<f32> {
        (0..n).map(|_| self.uniform() * scale).collect()
    }
}

/// A random policy `dims[0] → … → dims[last]` (ReLU, tanh), optionally normalised, scaled
/// like PyTorch's default init so about half the hidden ReLU outputs are zero.
pub fn random_policy(dims: &[usize], rng: &mut Rng, obs_norm: bool) -> PolicyWeights {
    random_policy_with(dims, rng, Activation::Relu, obs_norm)
}

/// [`random_policy`] with another hidden activation.
pub fn random_policy_with(
    dims: &[usize],
    rng: &mut Rng,
    activation: Activation,
    obs_norm: bool,
) -> PolicyWeights {
    let layers = dims
        .windows(2)
        .map(|d| Linear {
            out_dim: d[1],
            in_dim: d[0],
            weight: rng.vec(d[0] * d[1], 1.0 / (d[0] as f32).sqrt()),
            bias: rng.vec(d[1], 1.0 / (d[0] as f32).sqrt()),
        })
        .collect();
    let norm = obs_norm.then(|| ObsNorm {
        mean: rng.vec(dims[0], 1.0),
        std: (0..dims[0]).map(|_| 0.5 + rng.uniform().abs()).collect(),
    });
    PolicyWeights::new(
        layers,
        activation,
        Activation::Tanh,
        norm,
        &Limits::default(),
    )
    .unwrap_or_else(|e| panic!("random policy {dims:?}: {e}"))
}
