//! The forward pieces the frozen nets and the trainer's networks share: LayerNorm over the
//! feature axis, Gaussian Fourier time features, the activations on `srpo-compute`'s kernels.

use srpo_compute::Kernel;
use srpo_compute::elementwise::{self, Elementwise};
use srpo_model_format::Activation;

use crate::Mat;

/// PyTorch's LayerNorm epsilon.
pub const LAYER_NORM_EPS: f32 = 1e-5;

/// The compute layer's name for `act`.
pub fn elementwise(act: Activation) -> Elementwise {
    match act {
        Activation::Identity => Elementwise::Identity,
        Activation::Relu => Elementwise::Relu,
        Activation::Tanh => Elementwise::Tanh,
        Activation::Mish => Elementwise::Mish,
    }
}

/// `act` over `x` in place, on the fastest kernel this CPU runs, on the calling thread.
pub fn activate(act: Activation, x: &mut [f32]) {
    elementwise::apply(Kernel::best(), elementwise(act), x);
}

/// Normalises every column of `x` into `y` (biased variance, as PyTorch), then `· γ + β`.
///
/// # Panics
/// If the shapes differ or γ, β are not one value per row (a programming error).
pub fn layer_norm_into(gamma: &[f32], beta: &[f32], eps: f32, x: &Mat, y: &mut Mat) {
    assert!(
        x.shape() == y.shape() && gamma.len() == x.nrows() && beta.len() == x.nrows(),
        "layer norm shapes"
    );
    for (xc, mut yc) in x.column_iter().zip(y.column_iter_mut()) {
        layer_norm_sample(gamma, beta, eps, xc.as_slice(), yc.as_mut_slice());
    }
}

/// One sample of [`layer_norm_into`]: `y = (x − mean) / √(var + eps) · γ + β`.
pub fn layer_norm_sample(gamma: &[f32], beta: &[f32], eps: f32, x: &[f32], y: &mut [f32]) {
    let (mean, is) = moments(x, x.len() as f32, eps);
    for (((y, x), g), b) in y.iter_mut().zip(x).zip(gamma).zip(beta) {
        *y = (*x - mean) * is * g + b;
    }
}

/// The mean of `x` and `1 / √(var + eps)` (biased variance), `n = x.len()`.
pub fn moments(x: &[f32], n: f32, eps: f32) -> (f32, f32) {
    let mean = lane_sum(x, |v| v) / n;
    let var = lane_sum(x, |v| (v - mean) * (v - mean)) / n;
    (mean, 1.0 / (var + eps).sqrt())
}

/// Σ f(x) with eight partial sums, so the loop vectorises (a single running sum is a chain of
/// dependent adds); rounds differently from a sequential sum, within f32 precision.
#[inline(always)]
fn lane_sum(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0.0f32; 8];
    let chunks = x.chunks_exact(8);
    let tail: f32 = chunks.remainder().iter().map(|v| f(*v)).sum();
    for c in chunks {
        for (a, v) in acc.iter_mut().zip(c) {
            *a += f(*v);
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// The `2n` Gaussian Fourier features `[sin(2π t W), cos(2π t W)]` of one time into `out`.
pub fn fourier_into(w: &[f32], t: f32, out: &mut [f32]) {
    let n = w.len();
    for (i, &wi) in w.iter().enumerate() {
        let u = fourier_phase(t, wi);
        out[i] = u.sin();
        out[n + i] = u.cos();
    }
}

/// `t · W · 2 · π` rounded in that order in f32, as upstream computes it (at |u| in the
/// hundreds a different order changes sin/cos in the fifth digit).
pub fn fourier_phase(t: f32, w: f32) -> f32 {
    t * w * 2.0 * std::f32::consts::PI
}
