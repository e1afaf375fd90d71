//! Frozen linear layers packed once for batches: `y = W x + b` for many inputs at a time.
//!
//! A diffusion sampler evaluates the same frozen weights on 32–64 candidates, tens of times per
//! action, and a batched policy request multiplies one observation batch by each layer. A
//! general GEMM packs its operands on every call; for these shapes packing the weights cost a
//! third of the time (measured with perf on the 1024×256 × 256×32 product). Here the weights
//! are packed once into panels of `MR = 2` vectors of output rows, contiguous along the input,
//! and each call streams them once: for every panel, tiles of up to `NR` inputs accumulate
//! `MR × NR` outputs in registers over the whole input width, starting from the bias.
//!
//! The algorithm is written once, in `panel_kernel!`, and instantiated per instruction set in
//! `simd` (`NR` = 12 for AVX-512's 32 registers, 6 for AVX2's 16, 4 portable).

use crate::Kernel;

/// What the kernel does with each finished output.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Epilogue {
    /// `y = W x + b`.
    Set,
    /// `y += W x + b` (a residual branch).
    Add,
    /// `y = max(W x + b, 0)`.
    Relu,
}

/// A frozen linear layer in panel layout for one [`Kernel`].
#[derive(Debug, Clone, PartialEq)]
pub struct PanelLinear {
    kernel: Kernel,
    pub(crate) out_dim: usize,
    pub(crate) in_dim: usize,
    /// `[panel][input][MR]`, rows past `out_dim` zero.
    pub(crate) panels: Vec<f32>,
    /// The bias, zero-padded to whole panels.
    pub(crate) bias: Vec<f32>,
}

impl PanelLinear {
    /// Packs the `out_dim × in_dim` weights `w(row, col)` and `bias` for `kernel`.
    ///
    /// # Panics
    /// If `bias.len() != out_dim`, or the CPU does not run `kernel` (both programming
    /// errors).
    pub fn pack(
        kernel: Kernel,
        (out_dim, in_dim): (usize, usize),
        w: impl Fn(usize, usize) -> f32,
        bias: &[f32],
    ) -> Self {
        assert_eq!(bias.len(), out_dim, "panel pack: bias length");
        // checked here, once, so that `run` (every layer of every batch) need not
        assert!(
            kernel.is_available(),
            "panel pack: {kernel} not on this CPU"
        );
        let mr = 2 * kernel.lanes();
        let np = out_dim.div_ceil(mr);
        let mut panels = vec![0.0; np * in_dim * mr];
        for p in 0..np {
            for r in 0..mr.min(out_dim - p * mr) {
                for k in 0..in_dim {
                    panels[(p * in_dim + k) * mr + r] = w(p * mr + r, k);
                }
            }
        }
        let mut padded = vec![0.0; np * mr];
        padded[..out_dim].copy_from_slice(bias);
        PanelLinear {
            kernel,
            out_dim,
            in_dim,
            panels,
            bias: padded,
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

    /// The kernel the layer is packed for.
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// `y_j = epi(W x_j + b)` for the `n` inputs `x = [x_0 … x_{n−1}]` (each `in_dim`
    /// contiguous values) into `y` (each `out_dim` contiguous values).
    ///
    /// # Panics
    /// If `x` or `y` is not `n` whole inputs or outputs.
    pub fn run(&self, x: &[f32], y: &mut [f32], n: usize, epi: Epilogue) {
        assert!(
            x.len() == n * self.in_dim && y.len() == n * self.out_dim,
            "panel {}x{}: {} inputs and {} outputs for n = {n}",
            self.out_dim,
            self.in_dim,
            x.len(),
            y.len()
        );
        match self.kernel {
            // SAFETY: the CPU runs the kernel (checked once, in `pack`); the sizes match
            // (asserted above).
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 => unsafe { crate::simd::avx512::panel(self, x, y, n, epi) },
            // SAFETY: as above.
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2Fma => unsafe { crate::simd::avx2::panel(self, x, y, n, epi) },
            // SAFETY: sizes asserted above; the portable kernel needs no CPU feature.
            _ => unsafe { crate::simd::portable::panel(self, x, y, n, epi) },
        }
    }
}

/// The panel algorithm for `NR`-input tiles (`$rem`: every remainder width `1..NR`), with the
/// vector operations in scope (see `simd`); the attributes apply to every function.
macro_rules! panel_kernel {
    ($nr:literal; [$($rem:literal),*]; $(#[$attr:meta])*) => {
        /// Output rows per panel: two vectors.
        const MR: usize = 2 * W;

        /// # Safety
        /// The CPU supports the module's features; `l` is packed for this module's kernel;
        /// `x` holds `n · in_dim` values and `y` holds `n · out_dim`.
        $(#[$attr])*
        pub(crate) unsafe fn panel(
            l: &$crate::panel::PanelLinear,
            x: &[f32],
            y: &mut [f32],
            n: usize,
            epi: $crate::panel::Epilogue,
        ) {
            // the inputs spread evenly over the fewest tiles: a narrow tile has too few
            // independent accumulators to hide the FMA latency (8 inputs as 6 + 2 took as
            // long as 6 + 4), so 8 runs as 4 + 4
            let tiles = n.div_ceil($nr);
            for p in 0..l.out_dim.div_ceil(MR) {
                let mut j = 0;
                for t in 0..tiles {
                    let c = n / tiles + usize::from(t < n % tiles);
                    // SAFETY: j + c <= n inputs (the tiles' widths sum to n), panel p < the
                    // panel count (caller's contract), c <= NR
                    unsafe {
                        match c {
                            $nr => panel_tile::<$nr>(l, x, y, p, j, epi),
                            $($rem => panel_tile::<$rem>(l, x, y, p, j, epi),)*
                            _ => {}
                        }
                    }
                    j += c;
                }
            }
        }

        /// Rows `[p·MR, p·MR + MR)` of inputs `[j, j + C)`.
        ///
        /// # Safety
        /// As [`panel`]; `p` < panel count; `j + C` ≤ `n`.
        #[inline]
        $(#[$attr])*
        unsafe fn panel_tile<const C: usize>(
            l: &$crate::panel::PanelLinear,
            x: &[f32],
            y: &mut [f32],
            p: usize,
            j: usize,
            epi: $crate::panel::Epilogue,
        ) {
            use $crate::panel::Epilogue;
            let (m, k) = (l.out_dim, l.in_dim);
            // SAFETY: the panels and the bias hold whole panels, so every weight read is
            // below (p + 1)·k·MR and every bias read below (p + 1)·MR; every x read is below
            // (j + C)·k ≤ n·k; every direct y write is below (j + C − 1)·m + p·MR + MR ≤ n·m
            // when the panel is whole (p·MR + MR ≤ m), and partial panels go through `tmp`.
            unsafe {
                let w = l.panels.as_ptr().add(p * k * MR);
                let xs = x.as_ptr().add(j * k);
                let b = l.bias.as_ptr().add(p * MR);
                let mut lo = [load(b); C];
                let mut hi = [load(b.add(W)); C];
                for kk in 0..k {
                    let w0 = load(w.add(kk * MR));
                    let w1 = load(w.add(kk * MR + W));
                    for c in 0..C {
                        let xv = splat(*xs.add(c * k + kk));
                        lo[c] = fma(w0, xv, lo[c]);
                        hi[c] = fma(w1, xv, hi[c]);
                    }
                }
                let rows = MR.min(m - p * MR);
                for c in 0..C {
                    let at = (j + c) * m + p * MR;
                    let (mut v0, mut v1) = (lo[c], hi[c]);
                    if rows == MR {
                        let o = y.as_mut_ptr().add(at);
                        match epi {
                            Epilogue::Set => {}
                            Epilogue::Add => {
                                v0 = add(v0, load(o));
                                v1 = add(v1, load(o.add(W)));
                            }
                            Epilogue::Relu => {
                                v0 = max0(v0);
                                v1 = max0(v1);
                            }
                        }
                        store(o, v0);
                        store(o.add(W), v1);
                    } else {
                        if epi == Epilogue::Relu {
                            v0 = max0(v0);
                            v1 = max0(v1);
                        }
                        let mut tmp = [0.0f32; MR];
                        store(tmp.as_mut_ptr(), v0);
                        store(tmp.as_mut_ptr().add(W), v1);
                        let out = &mut y[at..at + rows];
                        for (o, t) in out.iter_mut().zip(tmp) {
                            *o = if epi == Epilogue::Add { *o + t } else { t };
                        }
                    }
                }
            }
        }
    };
}
pub(crate) use panel_kernel;

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]
        /// Every kernel this CPU runs equals a plain f64 product for every epilogue, on widths
        /// that exercise partial panels and every remainder tile.
        #[test]
        fn panels_equal_the_plain_product(m in 1usize..80, k in 1usize..70, n in 1usize..30, seed in 0u32..1000) {
            let w = |r: usize, c: usize| ((r * 31 + c * 17 + seed as usize) as f32 * 0.013).sin();
            let bias: Vec<f32> = (0..m).map(|r| (r as f32 * 0.7).cos()).collect();
            let x: Vec<f32> = (0..n * k).map(|i| (i as f32 * 0.29 + seed as f32).sin()).collect();
            for kernel in Kernel::available() {
                let l = PanelLinear::pack(kernel, (m, k), w, &bias);
                for epi in [Epilogue::Set, Epilogue::Add, Epilogue::Relu] {
                    let mut y = vec![0.5f32; n * m];
                    l.run(&x, &mut y, n, epi);
                    for j in 0..n {
                        for r in 0..m {
                            let dot: f64 = (0..k).map(|c| f64::from(w(r, c)) * f64::from(x[j * k + c])).sum::<f64>() + f64::from(bias[r]);
                            let want = match epi {
                                Epilogue::Set => dot,
                                Epilogue::Add => dot + 0.5,
                                Epilogue::Relu => dot.max(0.0),
                            };
                            let got = f64::from(y[j * m + r]);
                            prop_assert!((got - want).abs() <= 1e-4 * (1.0 + want.abs()), "{kernel} {epi:?} {m}x{k}x{n} [{j},{r}]: {got} vs {want}");
                        }
                    }
                }
            }
        }
    }
}
