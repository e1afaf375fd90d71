//! Element-wise activations (ReLU, tanh, Mish, identity) and their derivatives, split over the
//! rayon pool for large batches (the behaviour model's 1024-wide Mish layers at batch 2048 cost
//! as much as its GEMMs when run on one core).

use rayon::prelude::*;
use srpo_model_format::Activation;

use crate::tensor::Mat;

/// Below this many elements a map runs on the calling thread.
const PARALLEL_ELEMENTS: usize = 1 << 18;

/// Applies `act` to every element of the pre-activation `x`.
pub fn activation_forward(act: Activation, x: &Mat) -> Mat {
    let mut y = x.clone();
    activation_in_place(act, &mut y);
    y
}

/// Applies `act` to every element of `x` in place (large matrices split over the rayon pool).
pub fn activation_in_place(act: Activation, x: &mut Mat) {
    let x = x.as_mut_slice();
    if x.len() < PARALLEL_ELEMENTS {
        apply(act, x);
    } else {
        x.par_chunks_mut(PARALLEL_ELEMENTS / 4)
            .for_each(|x| apply(act, x));
    }
}

/// `dx = dy ⊙ act'(x)` for the pre-activation `x` of the forward pass.
pub fn activation_backward(act: Activation, x: &Mat, dy: &Mat) -> Mat {
    let mut dx = dy.clone();
    if act != Activation::Identity {
        let xs = x.as_slice();
        let d = dx.as_mut_slice();
        if d.len() < PARALLEL_ELEMENTS {
            scale_by_derivative(act, d, xs);
        } else {
            d.par_chunks_mut(PARALLEL_ELEMENTS / 4)
                .zip(xs.par_chunks(PARALLEL_ELEMENTS / 4))
                .for_each(|(g, x)| scale_by_derivative(act, g, x));
        }
    }
    dx
}

/// Whether the element-wise loops run in AVX2 registers (8 lanes instead of the baseline
/// build's 4; Mish and its derivative are a tenth of a training step on the baseline loops).
/// Rust never fuses a multiply and an add on its own, so both builds give the same bits.
fn wide() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static WIDE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *WIDE.get_or_init(|| {
            std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
        })
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// `act` over a buffer.
#[allow(unsafe_code)]
fn apply(act: Activation, x: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if wide() {
        // SAFETY: the CPU reports AVX2 and FMA.
        unsafe { avx2::apply(act, x) };
        return;
    }
    apply_loops(act, x);
}

/// `g ⊙= act'(x)`.
#[allow(unsafe_code)]
fn scale_by_derivative(act: Activation, g: &mut [f32], x: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    if wide() {
        // SAFETY: the CPU reports AVX2 and FMA.
        unsafe { avx2::scale_by_derivative(act, g, x) };
        return;
    }
    derivative_loop(act, g, x);
}

#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod avx2 {
    use super::{Activation, apply_loops, derivative_loop};

    /// # Safety
    /// The CPU must support AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn apply(act: Activation, x: &mut [f32]) {
        apply_loops(act, x);
    }

    /// # Safety
    /// The CPU must support AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn scale_by_derivative(act: Activation, g: &mut [f32], x: &[f32]) {
        derivative_loop(act, g, x);
    }
}

/// One loop per activation, so each vectorises (inlined into each build of [`apply`]).
#[inline(always)]
fn apply_loops(act: Activation, x: &mut [f32]) {
    match act {
        Activation::Identity => {}
        Activation::Mish => x.iter_mut().for_each(|v| *v = mish(*v)),
        Activation::Relu => x
            .iter_mut()
            .for_each(|v| *v = if *v > 0.0 { *v } else { 0.0 }),
        other => x.iter_mut().for_each(|v| *v = other.apply(*v)),
    }
}

/// One loop per activation's derivative (inlined into each build of [`scale_by_derivative`]).
#[inline(always)]
fn derivative_loop(act: Activation, g: &mut [f32], x: &[f32]) {
    match act {
        Activation::Mish => g
            .iter_mut()
            .zip(x)
            .for_each(|(g, &x)| *g *= derivative(Activation::Mish, x)),
        Activation::Relu => g
            .iter_mut()
            .zip(x)
            .for_each(|(g, &x)| *g *= derivative(Activation::Relu, x)),
        other => g
            .iter_mut()
            .zip(x)
            .for_each(|(g, &x)| *g *= derivative(other, x)),
    }
}

/// Mish with one exp: tanh(ln(1 + eˣ)) = n(n + 2)/(n(n + 2) + 2), n = eˣ (equal to
/// [`Activation::apply`] within f32 rounding; identity above PyTorch's softplus threshold of
/// 20).
#[inline(always)]
fn mish(x: f32) -> f32 {
    let n = exp(x.min(20.0));
    let w = n * (n + 2.0);
    if x > 20.0 { x } else { x * w / (w + 2.0) }
}

/// eˣ in f32 to about one ulp (Cephes' expf: round x·log₂e to k by the 1.5·2²³ trick,
/// reduce by k·ln 2 in two parts, degree-6 polynomial, scale by 2ᵏ through the exponent
/// bits), 0 below −87.3. Written without branches or calls so that the element-wise loops
/// vectorise; libm's expf is a call per element and made Mish cost as much as the GEMMs.
#[inline(always)]
fn exp(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0; // 1.5 · 2²³
    let xc = x.clamp(-87.3, 88.3);
    let t = xc * std::f32::consts::LOG2_E + MAGIC;
    let k = t - MAGIC;
    let r = xc - k * 0.693_359_4 - k * -2.121_944_4e-4;
    let mut p = 1.987_569_1e-4_f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let e = p * r * r + r + 1.0;
    // k = t's low mantissa bits minus the magic's
    let ki = t.to_bits().wrapping_sub(MAGIC.to_bits()) as i32;
    let scale = f32::from_bits(((ki + 127) as u32) << 23);
    if x < -87.3 { 0.0 } else { e * scale }
}

#[inline(always)]
fn derivative(act: Activation, x: f32) -> f32 {
    match act {
        Activation::Relu => {
            if x > 0.0 {
                1.0
            } else {
                0.0
            }
        }
        Activation::Tanh => {
            let t = x.tanh();
            1.0 - t * t
        }
        // d/dx x·tanh(sp(x)) = tanh(sp) + x·(1 − tanh²(sp))·sigmoid(x), sp' = sigmoid
        Activation::Mish => {
            if x > 20.0 {
                1.0
            } else {
                let n = exp(x);
                let w = n * (n + 2.0);
                let t = w / (w + 2.0);
                let sig = n / (1.0 + n);
                t + x * (1.0 - t * t) * sig
            }
        }
        Activation::Identity => 1.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polynomial_exp_is_within_two_ulp_of_libm() {
        for i in -87_000..88_000 {
            let x = i as f32 * 1e-3 + 1.234e-4;
            let (fast, libm) = (exp(x), x.exp());
            assert!(
                (fast - libm).abs() <= 2.5e-7 * libm,
                "{x}: {fast} vs {libm}"
            );
        }
        assert_eq!(exp(-100.0), 0.0);
        assert_eq!(exp(0.0), 1.0);
    }

    #[test]
    fn one_exp_mish_equals_the_reference_definition() {
        for i in -4000..4000 {
            let x = i as f32 * 0.01;
            let (fast, reference) = (mish(x), Activation::Mish.apply(x));
            assert!(
                (fast - reference).abs() <= 2e-6 * (1.0 + reference.abs()),
                "{x}: {fast} vs {reference}"
            );
        }
        // eˣ underflows to 0 far left: mish → 0, no NaN
        assert_eq!(mish(-200.0), 0.0);
        assert_eq!(derivative(Activation::Mish, -200.0), 0.0);
    }
}
