//! Dense-layer kernels and their run-time dispatch.
//!
//! Every kernel computes `out = act(W x + b)` for one layer with the same algorithm:
//! 1. compact the indices of the non-zero inputs (branch-free); after a ReLU about half are
//!    zero, and skipping them is exact since `0 · w` adds nothing;
//! 2. for each output tile of `NV` vectors, keep the tile's accumulators in registers and, for
//!    each non-zero input `i`, broadcast `x[i]` and FMA it with the tile's row `i`, which the
//!    packing put contiguous (input-major), so the weights stream through once.
//!
//! The algorithm is written once, in the `dense_kernel!` macro, and instantiated per instruction set
//! with that set's vector type and operations; the portable instantiation uses plain arrays the
//! compiler vectorises for the baseline target.

use std::fmt;

use srpo_model_format::{Activation, Linear};

#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
mod portable;

/// An implementation of the dense layer, chosen at run time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Kernel {
    /// 512-bit vectors, tiles of up to 256 outputs (x86-64 with AVX-512F).
    Avx512,
    /// 256-bit vectors with FMA, tiles of up to 64 outputs (x86-64 with AVX2 and FMA).
    Avx2Fma,
    /// Plain Rust arrays for any target (vectorised for the baseline instruction set).
    Portable,
}

/// The requested kernel needs CPU features this machine lacks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("kernel `{0}` is not supported by this CPU")]
pub struct KernelUnavailable(pub Kernel);

impl Kernel {
    /// Every kernel, fastest first.
    pub const ALL: [Kernel; 3] = [Kernel::Avx512, Kernel::Avx2Fma, Kernel::Portable];

    /// The fastest kernel this CPU runs (checked once per call with `cpuid`, cached by std).
    pub fn best() -> Kernel {
        Kernel::ALL
            .into_iter()
            .find(|k| k.is_available())
            .unwrap_or(Kernel::Portable)
    }

    /// The kernels this CPU runs, fastest first.
    pub fn available() -> Vec<Kernel> {
        Kernel::ALL
            .into_iter()
            .filter(|k| k.is_available())
            .collect()
    }

    /// Whether this CPU has the features the kernel needs.
    pub fn is_available(self) -> bool {
        match self {
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2Fma => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            Kernel::Portable => true,
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// The name used on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Avx512 => "avx512",
            Kernel::Avx2Fma => "avx2",
            Kernel::Portable => "portable",
        }
    }

    /// Parses a name from [`Kernel::name`].
    pub fn from_name(name: &str) -> Option<Kernel> {
        Kernel::ALL.into_iter().find(|k| k.name() == name)
    }

    /// f32 lanes per vector.
    fn lanes(self) -> usize {
        match self {
            Kernel::Avx512 => 16,
            Kernel::Avx2Fma | Kernel::Portable => 8,
        }
    }

    /// Tile widths in vectors, widest first; bounded by the registers each set has.
    fn tile_widths(self) -> &'static [usize] {
        match self {
            Kernel::Avx512 => &[16, 8, 4, 2, 1],
            Kernel::Avx2Fma => &[8, 4, 2, 1],
            Kernel::Portable => &[4, 2, 1],
        }
    }
}

impl fmt::Display for Kernel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A kernel as a user picks it: `auto` (the fastest this CPU runs) or one by name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KernelChoice {
    /// [`Kernel::best`].
    Auto,
    /// This kernel (refused where the CPU lacks it).
    Named(Kernel),
}

impl KernelChoice {
    /// Every choice, `auto` first.
    pub const ALL: [KernelChoice; 4] = [
        KernelChoice::Auto,
        KernelChoice::Named(Kernel::ALL[0]),
        KernelChoice::Named(Kernel::ALL[1]),
        KernelChoice::Named(Kernel::ALL[2]),
    ];

    /// `auto` or the kernel's name.
    pub fn name(self) -> &'static str {
        match self {
            KernelChoice::Auto => "auto",
            KernelChoice::Named(k) => k.name(),
        }
    }

    /// The named kernel; `None` for `auto`.
    pub fn kernel(self) -> Option<Kernel> {
        match self {
            KernelChoice::Auto => None,
            KernelChoice::Named(k) => Some(k),
        }
    }
}

#[cfg(feature = "clap")]
impl clap::ValueEnum for KernelChoice {
    fn value_variants<'a>() -> &'a [Self] {
        &KernelChoice::ALL
    }
    fn to_possible_value(&self) -> Option<clap::builder::PossibleValue> {
        Some(clap::builder::PossibleValue::new(self.name()))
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
pub(crate) struct PackedLayer {
    pub in_dim: usize,
    pub out_dim: usize,
    pub out_pad: usize,
    pub activation: Activation,
    pub tiles: Vec<Tile>,
    pub bias: Vec<f32>,
    buf: Vec<f32>,
    /// Offset in `buf` of the first 64-byte-aligned element.
    start: usize,
}

const ALIGN_FLOATS: usize = 16;

impl PackedLayer {
    pub fn pack(l: &Linear, activation: Activation, kernel: Kernel) -> Self {
        let lanes = kernel.lanes();
        let out_pad = l.out_dim.div_ceil(lanes) * lanes;
        let mut tiles = Vec::new();
        let (mut left, mut out0, mut w_off) = (out_pad / lanes, 0, 0);
        while left > 0 {
            let nv = kernel
                .tile_widths()
                .iter()
                .copied()
                .find(|&w| w <= left)
                .unwrap_or(1);
            tiles.push(Tile { nv, out0, w_off });
            w_off += l.in_dim * nv * lanes;
            out0 += nv * lanes;
            left -= nv;
        }
        let mut buf = vec![0.0f32; w_off + ALIGN_FLOATS];
        // aligned loads never split a cache line; the Vec is never grown, so this holds
        let start = buf.as_ptr().align_offset(64).min(ALIGN_FLOATS - 1);
        for t in &tiles {
            let width = t.nv * lanes;
            for i in 0..l.in_dim {
                for c in 0..width {
                    let o = t.out0 + c;
                    if o < l.out_dim {
                        buf[start + t.w_off + i * width + c] = l.weight[o * l.in_dim + i];
                    }
                }
            }
        }
        let mut bias = l.bias.clone();
        bias.resize(out_pad, 0.0);
        PackedLayer {
            in_dim: l.in_dim,
            out_dim: l.out_dim,
            out_pad,
            activation,
            tiles,
            bias,
            buf,
            start,
        }
    }

    /// ReLU is fused into the kernel's store; other activations run after it.
    pub fn relu(&self) -> bool {
        self.activation == Activation::Relu
    }

    pub fn weights(&self) -> &[f32] {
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

/// Runs one packed layer: `out[..out_pad] = act(W x + b)` (ReLU fused, others applied after).
///
/// `x.len()` must be `layer.in_dim`, `nz.len() >= layer.in_dim`, `out.len() >= layer.out_pad`;
/// the layer must have been packed for `kernel`. These are the policy's own invariants,
/// checked here so that no kernel can read or write out of bounds.
pub(crate) fn dense(
    kernel: Kernel,
    layer: &PackedLayer,
    x: &[f32],
    nz: &mut [u32],
    out: &mut [f32],
) {
    assert!(
        x.len() == layer.in_dim && nz.len() >= layer.in_dim && out.len() >= layer.out_pad,
        "dense: buffer sizes do not match the packed layer"
    );
    let n = nonzero_indices(x, nz);
    let idx = &nz[..n];
    match kernel {
        // SAFETY: a `Kernel::Avx512`/`Avx2Fma` policy is only built after `is_available`
        // confirmed the CPU features (see `Policy::with_kernel`); sizes are asserted above.
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 => unsafe { avx512::dense(layer, x, idx, out) },
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2Fma => unsafe { avx2::dense(layer, x, idx, out) },
        // SAFETY: sizes are asserted above; the portable kernel needs no CPU feature.
        _ => unsafe { portable::dense(layer, x, idx, out) },
    }
    if !layer.relu() && layer.activation != Activation::Identity {
        for v in &mut out[..layer.out_dim] {
            *v = layer.activation.apply(*v);
        }
    }
}

/// The dense-layer algorithm, instantiated once per instruction set. Expects in scope: the
/// vector type `V`, its lane count `W`, and `unsafe fn`s `zero`, `splat`, `load`, `store`,
/// `fma(a, b, c) = a·b + c`, `add`, `max0`. The attributes (target features) are applied to
/// every generated function.
macro_rules! dense_kernel {
    ($(#[$attr:meta])*) => {
        /// # Safety
        /// The CPU supports the module's features; `idx` holds indices `< layer.in_dim`,
        /// `x.len() == layer.in_dim` and `out.len() >= layer.out_pad`.
        $(#[$attr])*
        pub(super) unsafe fn dense(
            layer: &super::PackedLayer,
            x: &[f32],
            idx: &[u32],
            out: &mut [f32],
        ) {
            let w = layer.weights();
            let relu = layer.relu();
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
pub(crate) use dense_kernel;

/// The vector operations of one x86 instruction set as the `unsafe fn`s [`dense_kernel!`]
/// expects, then the kernel itself, all compiled with `$features` enabled.
#[cfg(target_arch = "x86_64")]
macro_rules! x86_kernel {
    ($features:literal, $V:ident, $W:literal, $setzero:ident, $set1:ident, $loadu:ident,
     $storeu:ident, $fmadd:ident, $add:ident, $max:ident) => {
        use std::arch::x86_64::*;

        type V = $V;
        const W: usize = $W;

        #[inline]
        #[target_feature(enable = $features)]
        unsafe fn zero() -> V {
            $setzero()
        }
        #[inline]
        #[target_feature(enable = $features)]
        unsafe fn splat(x: f32) -> V {
            $set1(x)
        }
        /// # Safety
        /// `p` is valid for reading `W` floats.
        #[inline]
        #[target_feature(enable = $features)]
        unsafe fn load(p: *const f32) -> V {
            // SAFETY: caller guarantees `W` readable floats; the load is unaligned.
            unsafe { $loadu(p) }
        }
        /// # Safety
        /// `p` is valid for writing `W` floats.
        #[inline]
        #[target_feature(enable = $features)]
        unsafe fn store(p: *mut f32, v: V) {
            // SAFETY: caller guarantees `W` writable floats; the store is unaligned.
            unsafe { $storeu(p, v) }
        }
        #[inline]
        #[target_feature(enable = $features)]
        unsafe fn fma(a: V, b: V, c: V) -> V {
            $fmadd(a, b, c)
        }
        #[inline]
        #[target_feature(enable = $features)]
        unsafe fn add(a: V, b: V) -> V {
            $add(a, b)
        }
        #[inline]
        #[target_feature(enable = $features)]
        unsafe fn max0(a: V) -> V {
            $max(a, $setzero())
        }

        super::dense_kernel!(#[target_feature(enable = $features)]);
    };
}
#[cfg(target_arch = "x86_64")]
pub(crate) use x86_kernel;
