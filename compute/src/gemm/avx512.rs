//! The training GEMM's AVX-512 path: both operands packed in cache-sized blocks, a 32 × 12
//! register tile.
//!
//! Why its own kernel: matrixmultiply's AVX-512 tile (16 × 16) issues one load and sixteen
//! broadcasts for sixteen FMAs, so it waits on loads; a 32 × 12 tile issues two loads and
//! twelve broadcasts for twenty-four. Its packing also gathers strided operands one value at a
//! time, where the transposed operands here (op(a) = Wᵀ in the input gradients, op(b) = the
//! activations in the forward passes) go through 8 × 8 register transposes.
//!
//! Loop order: depth blocks of [`KC`] outermost; in each, [`MC`] rows of op(a) packed once and
//! kept in L2, then [`NC`] columns of op(b) at a time, each 12-column sliver (12 KB at `KC`)
//! staying in L1 while every 32-row sliver of op(a) streams past it. Every value of the result
//! is summed over one depth block in one register and the blocks are added in order, so the
//! bits do not depend on where a value falls in a tile, how the result is split over threads,
//! or `MC` and `NC`; only `KC` shapes them.

use std::arch::x86_64::*;
use std::cell::RefCell;

/// Rows of the register tile: two 16-lane vectors.
const MR: usize = 32;
/// Columns of the register tile: 24 accumulators, two op(a) vectors and a broadcast, 27 of
/// the 32 registers.
const NR: usize = 12;
/// Depth of a packed block: a 12-column sliver of op(b) is 12 KB, in L1 beside the streamed
/// op(a) slivers.
const KC: usize = 256;
/// Rows of op(a) packed at once: 512 KB at `KC`, half of the smallest L2 this runs on.
const MC: usize = 512;
/// Columns of op(b) packed at once.
const NC: usize = 96;

/// One cache line of floats: the packed buffers' unit, so vectors load aligned.
#[repr(C, align(64))]
#[derive(Clone, Copy)]
struct Line([f32; 16]);

thread_local! {
    /// The packed blocks of op(a) and op(b), per thread, grown once to their largest size
    /// (rayon's workers live as long as the pool, so steady-state steps allocate nothing).
    static PACKS: RefCell<(Vec<Line>, Vec<Line>)> = const { RefCell::new((Vec::new(), Vec::new())) };
}

/// `floats` aligned floats at the start of `buf`, growing it if needed.
fn aligned(buf: &mut Vec<Line>, floats: usize) -> *mut f32 {
    let lines = floats.div_ceil(16);
    if buf.len() < lines {
        buf.resize(lines, Line([0.0; 16]));
    }
    buf.as_mut_ptr().cast()
}

/// `c = alpha · op(a) · op(b) + beta · c` for `m × n` `c` (column-major, leading dimension
/// `ldc`), op(a) `m × k` and op(b) `k × n` given by their first value and `(row, column)`
/// strides. `beta == 0` never reads `c`.
///
/// # Safety
/// The CPU has AVX-512F; the pointers and strides address `m × k`, `k × n` and `m × n`
/// (leading dimension `ldc ≥ m`) values, the last writable and overlapping neither operand.
#[target_feature(enable = "avx512f,avx2,fma")]
pub(super) unsafe fn sgemm(
    (m, k, n): (usize, usize, usize),
    alpha: f32,
    (a, rsa, csa): (*const f32, usize, usize),
    (b, rsb, csb): (*const f32, usize, usize),
    beta: f32,
    c: *mut f32,
    ldc: usize,
) {
    if k == 0 {
        for j in 0..n {
            for i in 0..m {
                // SAFETY: (i, j) is inside `c` (the caller's contract).
                let v = unsafe { &mut *c.add(i + j * ldc) };
                *v = if beta == 0.0 { 0.0 } else { beta * *v };
            }
        }
        return;
    }
    PACKS.with_borrow_mut(|(a_buf, b_buf)| {
        let ap = aligned(a_buf, MC.min(m).next_multiple_of(MR) * KC.min(k));
        let bp = aligned(b_buf, NC.min(n).next_multiple_of(NR) * KC.min(k));
        for pc in (0..k).step_by(KC) {
            let kc = KC.min(k - pc);
            // later depth blocks add to what the first left
            let beta = if pc == 0 { beta } else { 1.0 };
            for ic in (0..m).step_by(MC) {
                let mc = MC.min(m - ic);
                // SAFETY: rows [ic, ic + mc) and depths [pc, pc + kc) are inside op(a); `ap`
                // holds mc rounded up to MR rows of kc values.
                unsafe { pack_a(mc, kc, a.add(ic * rsa + pc * csa), (rsa, csa), ap) };
                for jc in (0..n).step_by(NC) {
                    let nc = NC.min(n - jc);
                    // SAFETY: as above for op(b) and `bp`.
                    unsafe { pack_b(kc, nc, b.add(pc * rsb + jc * csb), (rsb, csb), bp) };
                    for jr in (0..nc).step_by(NR) {
                        let cols = NR.min(nc - jr);
                        for ir in (0..mc).step_by(MR) {
                            // SAFETY: the slivers at ir·kc and jr·kc are packed above; the
                            // tile at (ic + ir, jc + jr) is inside `c`, cut to its edges.
                            unsafe {
                                let at = (
                                    ap.add(ir * kc).cast_const(),
                                    bp.add(jr * kc).cast_const(),
                                    c.add(ic + ir + (jc + jr) * ldc),
                                );
                                let edge = (MR.min(mc - ir), cols);
                                // the last sliver's padding columns are not computed
                                match cols {
                                    9.. => tile::<NR>(kc, at, (alpha, beta), ldc, edge),
                                    5..=8 => tile::<8>(kc, at, (alpha, beta), ldc, edge),
                                    _ => tile::<4>(kc, at, (alpha, beta), ldc, edge),
                                }
                            };
                        }
                    }
                }
            }
        }
    });
}

/// One `rows × cols` tile (at most `MR × W`, `W ≤ NR`) of `c`: the product of a packed op(a)
/// sliver and the first `W` columns of a packed op(b) sliver over `kc`, scaled into `c`. An
/// edge tile is computed in full (the packs are zero-padded) and goes through the same vector
/// epilogue on a copy, so its values have the bits a full tile gives them; so does a narrower
/// `W`, which only leaves out columns.
///
/// # Safety
/// AVX-512F; `a` holds `kc · MR` and `b` `kc · NR` packed values; the tile is inside `c`.
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn tile<const W: usize>(
    kc: usize,
    (a, b, c): (*const f32, *const f32, *mut f32),
    (alpha, beta): (f32, f32),
    ldc: usize,
    (rows, cols): (usize, usize),
) {
    // the tile of `c` is read (or written) only after the depth loop: ask for its lines
    // now, so their misses overlap the loop instead of stalling the epilogue (a deep product
    // re-reads `c` once per depth block, too large for L2)
    for j in 0..cols {
        let col = c.wrapping_add(j * ldc).cast::<i8>();
        _mm_prefetch::<_MM_HINT_T0>(col);
        _mm_prefetch::<_MM_HINT_T0>(col.wrapping_add(4 * rows - 1));
    }
    let mut lo = [_mm512_setzero_ps(); W];
    let mut hi = [_mm512_setzero_ps(); W];
    for p in 0..kc {
        // SAFETY: depth p of the slivers is inside them; `a` is 64-byte aligned (packed in
        // `Line`s, slivers of MR floats a depth).
        let (a0, a1) = unsafe {
            (
                _mm512_load_ps(a.add(p * MR)),
                _mm512_load_ps(a.add(p * MR + 16)),
            )
        };
        for j in 0..W {
            // SAFETY: as above (W ≤ NR).
            let bj = _mm512_set1_ps(unsafe { *b.add(p * NR + j) });
            lo[j] = _mm512_fmadd_ps(a0, bj, lo[j]);
            hi[j] = _mm512_fmadd_ps(a1, bj, hi[j]);
        }
    }
    if rows == MR && cols == W {
        // SAFETY: the full tile is inside `c`.
        unsafe { epilogue(&lo, &hi, alpha, beta, c, ldc) };
        return;
    }
    let mut copy = [0.0f32; MR * NR];
    if beta != 0.0 {
        for j in 0..cols {
            for i in 0..rows {
                // SAFETY: (i, j) is inside the tile's part of `c`.
                copy[i + j * MR] = unsafe { *c.add(i + j * ldc) };
            }
        }
    }
    // SAFETY: `copy` holds MR × NR ≥ MR × W values.
    unsafe { epilogue(&lo, &hi, alpha, beta, copy.as_mut_ptr(), MR) };
    for j in 0..cols {
        for i in 0..rows {
            // SAFETY: as above.
            unsafe { *c.add(i + j * ldc) = copy[i + j * MR] };
        }
    }
}

/// `c = alpha · acc + beta · c` on a full `MR × W` tile (`beta == 0` does not read `c`).
///
/// # Safety
/// AVX-512F; `c` addresses `MR × W` values, leading dimension `ldc`.
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn epilogue<const W: usize>(
    lo: &[__m512; W],
    hi: &[__m512; W],
    alpha: f32,
    beta: f32,
    c: *mut f32,
    ldc: usize,
) {
    let al = _mm512_set1_ps(alpha);
    let be = _mm512_set1_ps(beta);
    for j in 0..W {
        // SAFETY: column j of the tile is MR values at c + j·ldc.
        unsafe {
            let col = c.add(j * ldc);
            let (o0, o1) = if beta == 0.0 {
                (_mm512_setzero_ps(), _mm512_setzero_ps())
            } else {
                (
                    _mm512_mul_ps(be, _mm512_loadu_ps(col)),
                    _mm512_mul_ps(be, _mm512_loadu_ps(col.add(16))),
                )
            };
            _mm512_storeu_ps(col, _mm512_fmadd_ps(al, lo[j], o0));
            _mm512_storeu_ps(col.add(16), _mm512_fmadd_ps(al, hi[j], o1));
        }
    }
}

/// The 8 × 8 block at `src` (row r at `src + r · ld`, 8 contiguous values each), transposed:
/// vector c holds value c of every row.
///
/// # Safety
/// AVX2; the 8 rows of 8 values are readable.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn transpose8(src: *const f32, ld: usize) -> [__m256; 8] {
    // SAFETY: the caller's rows.
    let r: [__m256; 8] = std::array::from_fn(|i| unsafe { _mm256_loadu_ps(src.add(i * ld)) });
    let t0 = _mm256_unpacklo_ps(r[0], r[1]);
    let t1 = _mm256_unpackhi_ps(r[0], r[1]);
    let t2 = _mm256_unpacklo_ps(r[2], r[3]);
    let t3 = _mm256_unpackhi_ps(r[2], r[3]);
    let t4 = _mm256_unpacklo_ps(r[4], r[5]);
    let t5 = _mm256_unpackhi_ps(r[4], r[5]);
    let t6 = _mm256_unpacklo_ps(r[6], r[7]);
    let t7 = _mm256_unpackhi_ps(r[6], r[7]);
    let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
    let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
    let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
    let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
    let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
    let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
    let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
    let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
    [
        _mm256_permute2f128_ps::<0x20>(u0, u4),
        _mm256_permute2f128_ps::<0x20>(u1, u5),
        _mm256_permute2f128_ps::<0x20>(u2, u6),
        _mm256_permute2f128_ps::<0x20>(u3, u7),
        _mm256_permute2f128_ps::<0x31>(u0, u4),
        _mm256_permute2f128_ps::<0x31>(u1, u5),
        _mm256_permute2f128_ps::<0x31>(u2, u6),
        _mm256_permute2f128_ps::<0x31>(u3, u7),
    ]
}

/// Packs `mc × kc` of op(a) (strides `(rs, cs)`) into `MR`-row slivers, depth-major within
/// each, zero-padded to whole slivers.
///
/// # Safety
/// AVX-512F; the block is readable; `dst` holds `mc` rounded up to `MR` rows of `kc`, aligned.
// called once per block: kept out of line, so a profile tells packing from the kernel
#[inline(never)]
#[target_feature(enable = "avx512f,avx2")]
unsafe fn pack_a(mc: usize, kc: usize, a: *const f32, (rs, cs): (usize, usize), dst: *mut f32) {
    let (full, slivers) = (mc / MR, mc.div_ceil(MR));
    // SAFETY (the whole body): reads stay in the caller's block (row < mc, depth < kc); writes
    // stay in the first `slivers` slivers of `dst`.
    unsafe {
        let at = |i: usize, p: usize| if i < mc { *a.add(i * rs + p * cs) } else { 0.0 };
        // where value (i, p) of the block goes
        let slot = |i: usize, p: usize| (i / MR) * MR * kc + p * MR + i % MR;
        if rs == 1 {
            // columns contiguous (W in the forward passes): each column read front to back,
            // its 32-row pieces copied to their slivers (sliver by sliver, every read would
            // jump a whole column ahead, a page apart at 1024 rows, where no prefetcher follows)
            for p in 0..kc {
                let src = a.add(p * cs);
                for s in 0..full {
                    let (from, to) = (src.add(s * MR), dst.add(slot(s * MR, p)));
                    _mm512_store_ps(to, _mm512_loadu_ps(from));
                    _mm512_store_ps(to.add(16), _mm512_loadu_ps(from.add(16)));
                }
                (full * MR..slivers * MR).for_each(|i| *dst.add(slot(i, p)) = at(i, p));
            }
        } else if cs == 1 {
            // rows contiguous along the depth (Wᵀ): 8 × 8 transposes, the edges by value
            let (full_rows, full_p) = (mc / 8 * 8, kc / 8 * 8);
            for r0 in (0..full_rows).step_by(8) {
                for p0 in (0..full_p).step_by(8) {
                    let t = transpose8(a.add(r0 * rs + p0), rs);
                    for (q, v) in t.iter().enumerate() {
                        // 8 rows from a multiple of 8 stay in one sliver
                        _mm256_store_ps(dst.add(slot(r0, p0 + q)), *v);
                    }
                }
            }
            for i in 0..slivers * MR {
                let from = if i < full_rows { full_p } else { 0 };
                (from..kc).for_each(|p| *dst.add(slot(i, p)) = at(i, p));
            }
        } else {
            for i in 0..slivers * MR {
                (0..kc).for_each(|p| *dst.add(slot(i, p)) = at(i, p));
            }
        }
    }
}

/// Packs `kc × nc` of op(b) (strides `(rs, cs)`) into `NR`-column slivers, depth-major within
/// each, zero-padded to whole slivers.
///
/// # Safety
/// AVX-512F; the block is readable; `dst` holds `nc` rounded up to `NR` columns of `kc`.
// called once per block: kept out of line, so a profile tells packing from the kernel
#[inline(never)]
#[target_feature(enable = "avx512f,avx2")]
unsafe fn pack_b(kc: usize, nc: usize, b: *const f32, (rs, cs): (usize, usize), dst: *mut f32) {
    // where value (p, j) of the block goes
    let slot = |p: usize, j: usize| (j / NR) * NR * kc + p * NR + j % NR;
    // SAFETY (the whole body): reads stay in the caller's block (depth < kc, column < nc);
    // writes go to `slot`s below nc rounded up to NR columns of kc.
    unsafe {
        let at = |p: usize, j: usize| if j < nc { *b.add(p * rs + j * cs) } else { 0.0 };
        let padded = nc.next_multiple_of(NR);
        if rs == 1 {
            // columns contiguous along the depth (the activations): 8 × 8 transposes; a
            // group of 8 columns starts at a multiple of 4 in its sliver, so each half of a
            // transposed row lands in one sliver
            let (full_cols, full_p) = (nc / 8 * 8, kc / 8 * 8);
            for j0 in (0..full_cols).step_by(8) {
                for p0 in (0..full_p).step_by(8) {
                    let t = transpose8(b.add(j0 * cs + p0), cs);
                    for (q, v) in t.iter().enumerate() {
                        let p = p0 + q;
                        _mm_storeu_ps(dst.add(slot(p, j0)), _mm256_castps256_ps128(*v));
                        _mm_storeu_ps(dst.add(slot(p, j0 + 4)), _mm256_extractf128_ps::<1>(*v));
                    }
                }
            }
            for j in 0..padded {
                let from = if j < full_cols { full_p } else { 0 };
                (from..kc).for_each(|p| *dst.add(slot(p, j)) = at(p, j));
            }
        } else if cs == 1 {
            // rows contiguous (xᵀ in the weight gradients): each row read front to back, its
            // 12-column pieces copied to their slivers
            let full = nc / NR * NR;
            for p in 0..kc {
                let src = b.add(p * rs);
                for j0 in (0..full).step_by(NR) {
                    std::ptr::copy_nonoverlapping(src.add(j0), dst.add(slot(p, j0)), NR);
                }
                (full..padded).for_each(|j| *dst.add(slot(p, j)) = at(p, j));
            }
        } else {
            for j in 0..padded {
                (0..kc).for_each(|p| *dst.add(slot(p, j)) = at(p, j));
            }
        }
    }
}
