//! Element-wise activations and their derivatives, vectorised: each loop is written once and
//! compiled per [`Kernel`] (AVX-512 runs it 16 lanes wide, AVX2 8, the baseline build 4). Rust
//! never fuses a multiply and an add on its own, so every kernel gives the same bits.

use crate::Kernel;

/// An element-wise function (the activations of the model format, by the same names).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Elementwise {
    /// `x`.
    Identity,
    /// `max(x, 0)`.
    Relu,
    /// `tanh(x)`.
    Tanh,
    /// `x · tanh(softplus(x))`, softplus the identity above 20 as in PyTorch.
    Mish,
}

/// `x = f(x)` on `kernel`.
///
/// # Panics
/// If the CPU does not run `kernel`.
pub fn apply(kernel: Kernel, f: Elementwise, x: &mut [f32]) {
    assert!(
        kernel.is_available(),
        "elementwise: {kernel} not on this CPU"
    );
    match kernel {
        // SAFETY: the CPU runs the kernel (asserted above); the loops index safely.
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 => unsafe { crate::simd::avx512::apply(f, x) },
        // SAFETY: as above.
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2Fma => unsafe { crate::simd::avx2::apply(f, x) },
        _ => apply_loops(f, x),
    }
}

/// `g ⊙= f'(x)` on `kernel`, for the pre-activation `x`.
///
/// # Panics
/// If the lengths differ or the CPU does not run `kernel`.
pub fn scale_by_derivative(kernel: Kernel, f: Elementwise, g: &mut [f32], x: &[f32]) {
    assert!(
        kernel.is_available(),
        "elementwise: {kernel} not on this CPU"
    );
    assert_eq!(g.len(), x.len(), "elementwise: gradient and input lengths");
    match kernel {
        // SAFETY: the CPU runs the kernel (asserted above); the loops index safely.
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 => unsafe { crate::simd::avx512::scale_by_derivative(f, g, x) },
        // SAFETY: as above.
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2Fma => unsafe { crate::simd::avx2::scale_by_derivative(f, g, x) },
        _ => derivative_loop(f, g, x),
    }
}

/// The element-wise loops compiled with a kernel's features (see `simd`).
#[cfg(target_arch = "x86_64")]
macro_rules! elementwise_kernel {
    ($(#[$attr:meta])*) => {
        /// # Safety
        /// The CPU supports the module's features.
        $(#[$attr])*
        pub(crate) unsafe fn apply(f: $crate::elementwise::Elementwise, x: &mut [f32]) {
            $crate::elementwise::apply_loops(f, x);
        }

        /// # Safety
        /// The CPU supports the module's features.
        $(#[$attr])*
        pub(crate) unsafe fn scale_by_derivative(
            f: $crate::elementwise::Elementwise,
            g: &mut [f32],
            x: &[f32],
        ) {
            $crate::elementwise::derivative_loop(f, g, x);
        }
    };
}
#[cfg(target_arch = "x86_64")]
pub(crate) use elementwise_kernel;

/// One loop per activation, so each vectorises (inlined into each kernel's build of [`apply`]).
#[inline(always)]
pub(crate) fn apply_loops(act: Elementwise, x: &mut [f32]) {
    match act {
        Elementwise::Identity => {}
        Elementwise::Mish => x.iter_mut().for_each(|v| *v = mish(*v)),
        Elementwise::Relu => x
            .iter_mut()
            .for_each(|v| *v = if *v > 0.0 { *v } else { 0.0 }),
        Elementwise::Tanh => x.iter_mut().for_each(|v| *v = v.tanh()),
    }
}

/// One loop per activation's derivative (inlined into each kernel's build of [`scale_by_derivative`]).
#[inline(always)]
pub(crate) fn derivative_loop(act: Elementwise, g: &mut [f32], x: &[f32]) {
    match act {
        Elementwise::Mish => g
            .iter_mut()
            .zip(x)
            .for_each(|(g, &x)| *g *= derivative(Elementwise::Mish, x)),
        Elementwise::Relu => g
            .iter_mut()
            .zip(x)
            .for_each(|(g, &x)| *g *= derivative(Elementwise::Relu, x)),
        other => g
            .iter_mut()
            .zip(x)
            .for_each(|(g, &x)| *g *= derivative(other, x)),
    }
}

/// Mish with one exp: tanh(ln(1 + eˣ)) = n(n + 2)/(n(n + 2) + 2), n = eˣ (equal to
/// [`Elementwise::apply`] within f32 rounding; identity above PyTorch's softplus threshold of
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
fn derivative(act: Elementwise, x: f32) -> f32 {
    match act {
        Elementwise::Relu => {
            if x > 0.0 {
                1.0
            } else {
                0.0
            }
        }
        Elementwise::Tanh => {
            let t = x.tanh();
            1.0 - t * t
        }
        // d/dx x·tanh(sp(x)) = tanh(sp) + x·(1 − tanh²(sp))·sigmoid(x), sp' = sigmoid
        Elementwise::Mish => {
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
        Elementwise::Identity => 1.0,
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
            let (fast, reference) = (mish(x), {
                let sp = if x > 20.0 { x } else { x.exp().ln_1p() };
                x * sp.tanh()
            });
            assert!(
                (fast - reference).abs() <= 2e-6 * (1.0 + reference.abs()),
                "{x}: {fast} vs {reference}"
            );
        }
        // eˣ underflows to 0 far left: mish → 0, no NaN
        assert_eq!(mish(-200.0), 0.0);
        assert_eq!(derivative(Elementwise::Mish, -200.0), 0.0);
    }
}
