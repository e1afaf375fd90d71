//! The policy's layer for one observation: `out = act(W x + b)` as a mat-vec that skips zeros.
//!
//! Every instruction set runs the same algorithm:
//! 1. compact the indices of the non-zero inputs (branch-free); after a ReLU about half are
//!    zero, and skipping them is exact since `0 · w` adds nothing;
//! 2. for each output tile of `NV` vectors, keep the tile's accumulators in registers and, for
//!    each non-zero input `i`, broadcast `x[i]` and FMA it with the tile's row `i`, which the
//!    packing put contiguous (input-major), so the weights stream through once.
//!
//! The algorithm is written once, in the `matvec_kernel!` macro, and instantiated per
//! instruction set in `simd`.

use crate::Kernel;

/// Tile widths in vectors, widest first; bounded by the registers each set has.
fn tile_widths(kernel: Kernel) -> &'static [usize] {
    match kernel {
        Kernel::Avx512 => &[16, 8, 4, 2, 1],
        Kernel::Avx2Fma => &[8, 4, 2, 1],
        Kernel::Portable => &[4, 2, 1],
    }
}

/// One output tile: `nv` vectors starting at output `out0`, its weights `[in][nv·lanes]` at
/// `w_off` in the layer's buffer.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Tile {
    pub nv: usize,
    pub out0: usize,
    pub w_off: usize,
}

/// A layer packed for one kernel: tiles of input-major weights, outputs padded to whole
/// vectors with zero weights and bias.
#[derive(Debug, Clone)]
pub struct MatVecLayer {
    kernel: Kernel,
    in_dim: usize,
    out_dim: usize,
    out_pad: usize,
    pub(crate) relu: bool,
    pub(crate) tiles: Vec<Tile>,
    pub(crate) bias: Vec<f32>,
    buf: Vec<f32>,
    /// Offset in `buf` of the first 64-byte-aligned element.
    start: usize,
}

const ALIGN_FLOATS: usize = 16;

impl MatVecLayer {
    /// Packs the row-major `[out_dim][in_dim]` `weight` and `bias` for `kernel`, with a ReLU
    /// fused into the store if `relu`.
    ///
    /// # Panics
    /// If the lengths do not match the dimensions, or the CPU does not run `kernel` (both
    /// programming errors).
    pub fn pack(
        kernel: Kernel,
        (out_dim, in_dim): (usize, usize),
        weight: &[f32],
        bias: &[f32],
        relu: bool,
    ) -> Self {
        assert!(
            weight.len() == out_dim * in_dim && bias.len() == out_dim,
            "matvec pack: {} weights and {} biases for {out_dim}x{in_dim}",
            weight.len(),
            bias.len()
        );
        // checked here, once, so that `run` (every request, every layer) need not
        assert!(
            kernel.is_available(),
            "matvec pack: {kernel} not on this CPU"
        );
        let lanes = kernel.lanes();
        let out_pad = out_dim.div_ceil(lanes) * lanes;
        let mut tiles = Vec::new();
        let (mut left, mut out0, mut w_off) = (out_pad / lanes, 0, 0);
        while left > 0 {
            let nv = tile_widths(kernel)
                .iter()
                .copied()
                .find(|&w| w <= left)
                .unwrap_or(1);
            tiles.push(Tile { nv, out0, w_off });
            w_off += in_dim * nv * lanes;
            out0 += nv * lanes;
            left -= nv;
        }
        let mut buf = vec![0.0f32; w_off + ALIGN_FLOATS];
        // aligned loads never split a cache line; the Vec is never grown, so this holds
        let start = buf.as_ptr().align_offset(64).min(ALIGN_FLOATS - 1);
        for t in &tiles {
            let width = t.nv * lanes;
            for i in 0..in_dim {
                for c in 0..width {
                    let o = t.out0 + c;
                    if o < out_dim {
                        buf[start + t.w_off + i * width + c] = weight[o * in_dim + i];
                    }
                }
            }
        }
        let mut bias = bias.to_vec();
        bias.resize(out_pad, 0.0);
        MatVecLayer {
            kernel,
            in_dim,
            out_dim,
            out_pad,
            relu,
            tiles,
            bias,
            buf,
            start,
        }
    }

    /// Input width.
    pub fn in_dim(&self) -> usize {
        self.in_dim
    }

    /// Output width.
    pub fn out_dim(&self) -> usize {
        self.out_dim
    }

    /// Output width padded to whole vectors: what [`MatVecLayer::run`] writes.
    pub fn out_pad(&self) -> usize {
        self.out_pad
    }

    /// The kernel the layer is packed for.
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    pub(crate) fn weights(&self) -> &[f32] {
        &self.buf[self.start..]
    }
}

/// Writes the indices of the non-zero entries of `x` to the front of `nz`; returns how many.
#[inline(always)]
fn nonzero_indices(x: &[f32], nz: &mut [u32]) -> usize {
    let mut n = 0;
    for (i, &v) in x.iter().enumerate() {
        // store unconditionally, advance only past non-zeros: no branch to mispredict
        nz[n] = i as u32;
        n += usize::from(v != 0.0);
    }
    n
}

impl MatVecLayer {
    /// `out[..out_pad] = W x + b`, ReLU'd if packed so; `nz` is working memory.
    ///
    /// # Panics
    /// If `x.len() != in_dim`, `nz.len() < in_dim` or `out.len() < out_pad`, so that no
    /// kernel can read or write out of bounds.
    pub fn run(&self, x: &[f32], nz: &mut [u32], out: &mut [f32]) {
        assert!(
            x.len() == self.in_dim && nz.len() >= self.in_dim && out.len() >= self.out_pad,
            "matvec: buffer sizes do not match the packed layer"
        );
        let n = nonzero_indices(x, nz);
        let idx = &nz[..n];
        match self.kernel {
            // SAFETY: the CPU runs the kernel (checked once, in `pack`); sizes asserted above.
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 => unsafe { crate::simd::avx512::matvec(self, x, idx, out) },
            // SAFETY: as above.
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2Fma => unsafe { crate::simd::avx2::matvec(self, x, idx, out) },
            // SAFETY: sizes are asserted above; the portable kernel needs no CPU feature.
            _ => unsafe { crate::simd::portable::matvec(self, x, idx, out) },
        }
    }
}

/// The mat-vec algorithm, instantiated once per instruction set. Expects in scope: the
/// vector type `V`, its lane count `W`, and `unsafe fn`s `zero`, `splat`, `load`, `store`,
/// `fma(a, b, c) = a·b + c`, `add`, `max0`. The attributes (target features) are applied to
/// every generated function.
macro_rules! matvec_kernel {
    ($(#[$attr:meta])*) => {
        /// # Safety
        /// The CPU supports the module's features; `idx` holds indices `< layer.in_dim`,
        /// `x.len() == layer.in_dim` and `out.len() >= layer.out_pad`.
        $(#[$attr])*
        pub(crate) unsafe fn matvec(
            layer: &$crate::matvec::MatVecLayer,
            x: &[f32],
            idx: &[u32],
            out: &mut [f32],
        ) {
            let w = layer.weights();
            let relu = layer.relu;
            for t in &layer.tiles {
                let stride = t.nv * W;
                // SAFETY: the tile's block `[in_dim][stride]` lies inside `w` (packing), bias
                // and out have `out_pad >= t.out0 + stride` entries, caller upholds the rest.
                unsafe {
                    let wp = w.as_ptr().add(t.w_off);
                    let bp = layer.bias.as_ptr().add(t.out0);
                    let op = out.as_mut_ptr().add(t.out0);
                    match t.nv {
                        16 => tile::<16, 1>(wp, stride, x, idx, bp, op, relu),
                        8 => tile::<8, 1>(wp, stride, x, idx, bp, op, relu),
                        4 => tile::<4, 2>(wp, stride, x, idx, bp, op, relu),
                        2 => tile::<2, 4>(wp, stride, x, idx, bp, op, relu),
                        nv => {
                            for j in 0..nv {
                                tile::<1, 8>(
                                    wp.add(j * W), stride, x, idx, bp.add(j * W),
                                    op.add(j * W), relu,
                                )
                            }
                        }
                    }
                }
            }
        }

        /// `NV` vectors of outputs; `SPLIT` independent accumulator sets so that narrow tiles
        /// are not bound by the FMA latency chain.
        ///
        /// # Safety
        /// `w` points at `in_dim` rows of `stride >= NV·W` floats, `b` and `out` at `NV·W`
        /// floats, every index in `idx` is `< x.len()` and `< in_dim`.
        #[inline]
        $(#[$attr])*
        unsafe fn tile<const NV: usize, const SPLIT: usize>(
            w: *const f32,
            stride: usize,
            x: &[f32],
            idx: &[u32],
            b: *const f32,
            out: *mut f32,
            relu: bool,
        ) {
            // SAFETY: pointer ranges as documented above.
            unsafe {
                let mut acc = [[zero(); NV]; SPLIT];
                for j in 0..NV {
                    acc[0][j] = load(b.add(j * W));
                }
                let mut chunks = idx.chunks_exact(SPLIT);
                for c in &mut chunks {
                    for s in 0..SPLIT {
                        let i = c[s] as usize;
                        let xv = splat(*x.get_unchecked(i));
                        let row = w.add(i * stride);
                        for j in 0..NV {
                            acc[s][j] = fma(xv, load(row.add(j * W)), acc[s][j]);
                        }
                    }
                }
                for &i in chunks.remainder() {
                    let i = i as usize;
                    let xv = splat(*x.get_unchecked(i));
                    let row = w.add(i * stride);
                    for j in 0..NV {
                        acc[0][j] = fma(xv, load(row.add(j * W)), acc[0][j]);
                    }
                }
                for s in 1..SPLIT {
                    for j in 0..NV {
                        acc[0][j] = add(acc[0][j], acc[s][j]);
                    }
                }
                for j in 0..NV {
                    let v = if relu { max0(acc[0][j]) } else { acc[0][j] };
                    store(out.add(j * W), v);
                }
            }
        }
    };
}
pub(crate) use matvec_kernel;
