//! Linear layers packed once for inference, and the micro-kernel that multiplies them.
//!
//! A diffusion sampler evaluates the same frozen weights on 32–64 candidates, tens of times per
//! action. A general GEMM packs its operands on every call; for these shapes packing the
//! weights cost a third of the time (measured with perf on the 1024×256 × 256×32 product).
//! Here the weights are packed once into panels of 16 output rows, contiguous along the
//! input, and each call streams them once: for every panel, tiles of up to 6 candidates
//! accumulate 16 × 6 outputs in registers over the whole input, starting from the bias.
//! An AVX2+FMA kernel is chosen at run time when the CPU has it; the portable loop gives the
//! same results up to summation rounding.

use crate::layers::Linear;
use crate::tensor::Mat;

/// Output rows per panel (two 8-lane registers).
const MR: usize = 16;
/// Candidates per register tile.
const NR: usize = 6;

/// Which multiply loop this CPU runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kernel {
    #[cfg(target_arch = "x86_64")]
    Avx2Fma,
    Portable,
}

fn detect() -> Kernel {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        return Kernel::Avx2Fma;
    }
    Kernel::Portable
}

/// A frozen [`Linear`] in panel layout.
#[derive(Debug, Clone, PartialEq)]
pub struct PackedLinear {
    out_dim: usize,
    in_dim: usize,
    /// `[panel][input][MR]`, rows past `out_dim` zero.
    panels: Vec<f32>,
    /// The bias, zero-padded to whole panels.
    bias: Vec<f32>,
    kernel: Kernel,
}

impl PackedLinear {
    /// Packs `l`'s current weights.
    pub fn new(l: &Linear) -> Self {
        let (m, k) = (l.out_dim(), l.in_dim());
        let np = m.div_ceil(MR);
        let mut panels = vec![0.0; np * k * MR];
        for (i, v) in panels.iter_mut().enumerate() {
            let (p, rest) = (i / (k * MR), i % (k * MR));
            let (kk, r) = (rest / MR, rest % MR);
            let row = p * MR + r;
            if row < m {
                *v = l.w.value[(row, kk)];
            }
        }
        let mut bias = vec![0.0; np * MR];
        bias[..m].copy_from_slice(l.b.value.as_slice());
        PackedLinear {
            out_dim: m,
            in_dim: k,
            panels,
            bias,
            kernel: detect(),
        }
    }

    /// Output width.
    pub fn out_dim(&self) -> usize {
        self.out_dim
    }

    /// Input width.
    pub fn in_dim(&self) -> usize {
        self.in_dim
    }

    /// `y = W x + b` for `x [in, n]` into `y [out, n]`.
    pub fn forward_into(&self, x: &Mat, y: &mut Mat) {
        self.run(x, y, false);
    }

    /// `y += W x + b` (a residual branch).
    pub fn forward_add(&self, x: &Mat, y: &mut Mat) {
        self.run(x, y, true);
    }

    #[allow(unsafe_code)]
    fn run(&self, x: &Mat, y: &mut Mat, add: bool) {
        assert!(
            x.nrows() == self.in_dim && y.nrows() == self.out_dim && x.ncols() == y.ncols(),
            "packed linear {}x{}: x {}x{}, y {}x{}",
            self.out_dim,
            self.in_dim,
            x.nrows(),
            x.ncols(),
            y.nrows(),
            y.ncols()
        );
        let n = x.ncols();
        let (x, y) = (x.as_slice(), y.as_mut_slice());
        match self.kernel {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Avx2Fma` is only chosen when the CPU reports AVX2 and FMA; the shapes
            // were checked above, which is what the kernel's indexing relies on.
            Kernel::Avx2Fma => unsafe { avx2::run(self, x, y, n, add) },
            Kernel::Portable => self.portable(x, y, n, add),
        }
    }

    fn portable(&self, x: &[f32], y: &mut [f32], n: usize, add: bool) {
        let (m, k) = (self.out_dim, self.in_dim);
        for p in 0..m.div_ceil(MR) {
            let w = &self.panels[p * k * MR..(p + 1) * k * MR];
            let rows = MR.min(m - p * MR);
            for j in 0..n {
                let mut acc = [0.0f32; MR];
                acc.copy_from_slice(&self.bias[p * MR..(p + 1) * MR]);
                for (kk, xv) in x[j * k..(j + 1) * k].iter().enumerate() {
                    for (a, wv) in acc.iter_mut().zip(&w[kk * MR..(kk + 1) * MR]) {
                        *a += wv * xv;
                    }
                }
                let out = &mut y[j * m + p * MR..j * m + p * MR + rows];
                for (o, a) in out.iter_mut().zip(acc) {
                    *o = if add { *o + a } else { a };
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod avx2 {
    use std::arch::x86_64::*;

    use super::{MR, NR, PackedLinear};

    /// # Safety
    /// The CPU must support AVX2 and FMA; `x` holds `in × n` and `y` holds `out × n` values,
    /// column-major.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn run(l: &PackedLinear, x: &[f32], y: &mut [f32], n: usize, add: bool) {
        for p in 0..l.out_dim.div_ceil(MR) {
            let mut j = 0;
            while j + NR <= n {
                // SAFETY: j + NR <= n columns, panel p < the panel count (caller's contract)
                unsafe { tile::<NR>(l, x, y, p, j, add) };
                j += NR;
            }
            // SAFETY: as above, for the remaining n − j < NR columns
            unsafe {
                match n - j {
                    1 => tile::<1>(l, x, y, p, j, add),
                    2 => tile::<2>(l, x, y, p, j, add),
                    3 => tile::<3>(l, x, y, p, j, add),
                    4 => tile::<4>(l, x, y, p, j, add),
                    5 => tile::<5>(l, x, y, p, j, add),
                    _ => {}
                }
            }
        }
    }

    /// Rows `[p·MR, p·MR + MR)` of columns `[j, j + C)`.
    ///
    /// # Safety
    /// AVX2 and FMA available; `p` < panel count; `j + C` ≤ the column count of `x` and `y`.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn tile<const C: usize>(
        l: &PackedLinear,
        x: &[f32],
        y: &mut [f32],
        p: usize,
        j: usize,
        add: bool,
    ) {
        let (m, k) = (l.out_dim, l.in_dim);
        let w = l.panels[p * k * MR..(p + 1) * k * MR].as_ptr();
        let xs = x[j * k..(j + C) * k].as_ptr();
        // SAFETY: the bias holds whole panels, so 16 values from p·MR are in bounds; every
        // panel read is below (k − 1)·MR + 16 = k·MR within this panel's slice; every x read
        // is below C·k within the columns' slice.
        unsafe {
            let b0 = _mm256_loadu_ps(l.bias.as_ptr().add(p * MR));
            let b1 = _mm256_loadu_ps(l.bias.as_ptr().add(p * MR + 8));
            let mut lo = [b0; C];
            let mut hi = [b1; C];
            for kk in 0..k {
                let w0 = _mm256_loadu_ps(w.add(kk * MR));
                let w1 = _mm256_loadu_ps(w.add(kk * MR + 8));
                for c in 0..C {
                    let xv = _mm256_broadcast_ss(&*xs.add(c * k + kk));
                    lo[c] = _mm256_fmadd_ps(w0, xv, lo[c]);
                    hi[c] = _mm256_fmadd_ps(w1, xv, hi[c]);
                }
            }
            let rows = MR.min(m - p * MR);
            for c in 0..C {
                let mut tmp = [0.0f32; MR];
                _mm256_storeu_ps(tmp.as_mut_ptr(), lo[c]);
                _mm256_storeu_ps(tmp.as_mut_ptr().add(8), hi[c]);
                let at = (j + c) * m + p * MR;
                let out = &mut y[at..at + rows];
                for (o, t) in out.iter_mut().zip(tmp) {
                    *o = if add { *o + t } else { t };
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn packed_equals_the_plain_layer_for_every_shape_and_kernel() {
        let mut rng = Rng::new(9);
        for (m, k, n) in [
            (1, 3, 1),
            (16, 8, 6),
            (17, 5, 7),
            (40, 33, 13),
            (6, 256, 64),
        ] {
            let l = Linear::init(m, k, &mut rng);
            let x = Mat::from_fn(k, n, |_, _| rng.normal());
            let want = l.forward(&x);
            let mut packed = PackedLinear::new(&l);
            let mut kernels = vec![Kernel::Portable];
            if detect() != Kernel::Portable {
                kernels.push(detect());
            }
            for kernel in kernels {
                packed.kernel = kernel;
                let mut y = Mat::from_element(m, n, 0.5);
                packed.forward_into(&x, &mut y);
                let mut z = Mat::from_element(m, n, 0.5);
                packed.forward_add(&x, &mut z);
                for ((a, b), c) in y.iter().zip(want.iter()).zip(z.iter()) {
                    assert!(
                        (a - b).abs() <= 1e-5 * (1.0 + b.abs()),
                        "{m}x{k}x{n} {kernel:?}"
                    );
                    assert!(
                        (c - 0.5 - b).abs() <= 1e-5 * (1.0 + b.abs()),
                        "add {kernel:?}"
                    );
                }
            }
        }
    }
}
