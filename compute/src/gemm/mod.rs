//! The training GEMM: `c = alpha · op(a) · op(b) + beta · c` on column-major f32 matrices.
//!
//! Products go through our own packed 32 × 12 kernel where the CPU has AVX-512
//! (`gemm/avx512.rs`), and matrixmultiply's run-time-dispatched SIMD sgemm elsewhere (both pack
//! both operands in cache-sized blocks); large ones are split over the rayon pool by columns of
//! the result, or by rows when it has more rows than columns, at whole multiples of 64, so each
//! value is summed in the order one thread would sum it and results do not depend on the
//! thread count. One-row and rank-one products (the scalar heads of Q and V) use vectorised
//! loops instead, compiled per kernel.

use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

use crate::Kernel;

#[cfg(target_arch = "x86_64")]
mod avx512;

/// A column-major matrix operand, used as stored or transposed (no copy: only the strides
/// change).
#[derive(Debug, Clone, Copy)]
pub struct Operand<'a> {
    /// `rows × cols` values, column-major.
    pub data: &'a [f32],
    /// Stored rows.
    pub rows: usize,
    /// Stored columns.
    pub cols: usize,
    /// Whether the product uses the transpose.
    pub transposed: bool,
}

impl<'a> Operand<'a> {
    /// `data` as an operand the product sees as `rows × cols`: stored so, or stored as the
    /// transpose (`cols × rows`) when `transposed`.
    pub fn seen_as(data: &'a [f32], (rows, cols): (usize, usize), transposed: bool) -> Self {
        let (rows, cols) = if transposed {
            (cols, rows)
        } else {
            (rows, cols)
        };
        Operand {
            data,
            rows,
            cols,
            transposed,
        }
    }

    /// `(rows, cols)` of the operand as the product sees it.
    fn dims(&self) -> (usize, usize) {
        if self.transposed {
            (self.cols, self.rows)
        } else {
            (self.rows, self.cols)
        }
    }

    /// `(row stride, column stride)` of the operand as the product sees it.
    fn strides(&self) -> (usize, usize) {
        if self.transposed {
            (self.rows, 1)
        } else {
            (1, self.rows)
        }
    }

    /// Element `(i, j)` of the operand as the product sees it.
    #[cfg(test)]
    fn at(&self, i: usize, j: usize) -> f32 {
        let (rs, cs) = self.strides();
        self.data[i * rs + j * cs]
    }
}

/// Multiply-adds done by [`gemm`] in this process, for reporting a stage's GEMM rate.
static MACS: AtomicU64 = AtomicU64::new(0);

/// Multiply-adds done by [`gemm`] in this process so far (one relaxed atomic per product).
pub fn macs_done() -> u64 {
    MACS.load(Ordering::Relaxed)
}

/// Below this many multiply-adds (32M: the behaviour model's 1024-wide layers at batch ≥ 256)
/// a product runs on the calling thread — smaller ones are parallelised a level up, by running
/// independent networks (or halves of a batch) at once; above it the result is split across
/// the rayon pool.
const PARALLEL_MACS: usize = 1 << 25;

thread_local! {
    /// Set by [`on_this_thread`]: products stay on the calling thread whatever their size.
    static ON_CALLER: Cell<bool> = const { Cell::new(false) };
}

/// Runs `f` with every product it makes on the calling thread, however large. For a caller
/// that already keeps every thread busy (halves of a batch side by side): splitting a product
/// again would only queue its parts on the same busy thread, each packing the shared operand
/// anew. The results are the same bits either way.
pub fn on_this_thread<R>(f: impl FnOnce() -> R) -> R {
    /// Restores the flag on the way out, a panic included.
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            ON_CALLER.set(self.0);
        }
    }
    let _restore = Restore(ON_CALLER.replace(true));
    f()
}

/// The split's granularity (rows or columns of the result): a multiple of matrixmultiply's
/// tile sides and row block, so each thread blocks its part as one thread blocks the whole
/// (our AVX-512 kernel's bits do not depend on where a tile falls).
const SPLIT: usize = 64;

/// `c = alpha · op(a) · op(b) + beta · c` for `c` of `c_rows` rows, column-major.
///
/// # Panics
/// If the shapes do not chain or a slice is shorter than its shape (a programming error,
/// never input-dependent).
pub fn gemm(alpha: f32, a: Operand, b: Operand, beta: f32, c: &mut [f32], c_rows: usize) {
    gemm_with(Kernel::best(), alpha, a, b, beta, c, c_rows);
}

/// The name of the path [`gemm_with`] takes on `kernel`, for reports that compare them.
pub fn path_name(kernel: Kernel) -> &'static str {
    if kernel == Kernel::Avx512 {
        "ours-avx512"
    } else {
        "matrixmultiply"
    }
}

/// [`gemm`] on a chosen kernel, for comparing them: [`Kernel::Avx512`] runs our packed
/// kernel, the others matrixmultiply's (which picks its own SIMD level at run time).
///
/// # Panics
/// As [`gemm`]; and if the CPU does not run `kernel`.
#[allow(unsafe_code)]
pub fn gemm_with(
    kernel: Kernel,
    alpha: f32,
    a: Operand,
    b: Operand,
    beta: f32,
    c: &mut [f32],
    c_rows: usize,
) {
    assert!(kernel.is_available(), "gemm: {kernel} not on this CPU");
    let (m, k) = a.dims();
    let (kb, n) = b.dims();
    assert!(
        k == kb
            && c_rows == m
            && c.len() == m * n
            && a.data.len() == a.rows * a.cols
            && b.data.len() == b.rows * b.cols,
        "gemm shapes: op(a) {m}x{k}, op(b) {kb}x{n}, c {} values of {c_rows} rows",
        c.len()
    );
    if m == 0 || n == 0 {
        return;
    }
    MACS.fetch_add((m * n * k) as u64, Ordering::Relaxed);
    // a one-row or rank-one product wastes most of a packed SIMD kernel's tile; plain loops
    // over contiguous columns are several times faster there
    if m == 1 || k == 1 {
        thin_gemm(kernel, alpha, a, b, beta, c, m);
        return;
    }
    let (rsa, csa) = a.strides();
    let (rsb, csb) = b.strides();
    let threads = if m * n * k >= PARALLEL_MACS && !ON_CALLER.get() {
        rayon::current_num_threads()
    } else {
        1
    };
    // every thread packs all of the operand it shares and its part of the other: share the
    // smaller one (op(b) when m > n: split the rows of the result, otherwise its columns), at
    // whole multiples of the kernel's tiles, so each part is tiled as one thread tiles it (a
    // partial tile sums in another order)
    let part = |len: usize| len.div_ceil(threads).next_multiple_of(SPLIT).min(len);
    let (rows_per, cols_per) = if threads > 1 && m > n {
        (part(m), n)
    } else {
        (m, part(n))
    };
    #[cfg(target_arch = "x86_64")]
    let avx512 = kernel == Kernel::Avx512;
    let col_blocks = n.div_ceil(cols_per);
    let blocks = m.div_ceil(rows_per) * col_blocks;
    let base = SharedC(c.as_mut_ptr());
    let block = |i: usize| {
        let (r0, j0) = ((i / col_blocks) * rows_per, (i % col_blocks) * cols_per);
        let (rows, cols) = (rows_per.min(m - r0), cols_per.min(n - j0));
        // SAFETY: rows [r0, r0 + rows) of op(a) start at r0·rsa in `a` (m·k values) and
        // columns [j0, j0 + cols) of op(b) at j0·csb in `b` (k·n values), all asserted above;
        // that block of `c` (m × n, leading dimension m) starts at r0 + j0·m. The blocks tile
        // `c` without overlap, so each task writes values no other task touches, and `c` stays
        // mutably borrowed by this function until every task is done. The AVX-512 path runs
        // only where the CPU has it.
        unsafe {
            #[cfg(target_arch = "x86_64")]
            if avx512 {
                avx512::sgemm(
                    (rows, k, cols),
                    alpha,
                    (a.data.as_ptr().add(r0 * rsa), rsa, csa),
                    (b.data.as_ptr().add(j0 * csb), rsb, csb),
                    beta,
                    base.at(r0 + j0 * m),
                    m,
                );
                return;
            }
            matrixmultiply::sgemm(
                rows,
                k,
                cols,
                alpha,
                a.data.as_ptr().add(r0 * rsa),
                rsa as isize,
                csa as isize,
                b.data.as_ptr().add(j0 * csb),
                rsb as isize,
                csb as isize,
                beta,
                base.at(r0 + j0 * m),
                1,
                m as isize,
            );
        }
    };
    if blocks == 1 {
        block(0);
    } else {
        use rayon::prelude::*;
        (0..blocks).into_par_iter().for_each(block);
    }
}

/// `c`'s first value, shared by the tasks that write its disjoint blocks.
#[derive(Clone, Copy)]
struct SharedC(*mut f32);
// SAFETY: the tasks holding it write disjoint blocks of one matrix (see `gemm`), and the
// matrix stays mutably borrowed by `gemm` until they are done.
unsafe impl Send for SharedC {}
// SAFETY: as above.
unsafe impl Sync for SharedC {}

impl SharedC {
    /// The value `offset` places after the first (a method, so that closures capture the
    /// whole `SharedC`, which is `Sync`, not its raw pointer field, which is not).
    ///
    /// # Safety
    /// `offset` is inside the matrix.
    unsafe fn at(self, offset: usize) -> *mut f32 {
        // SAFETY: the caller keeps `offset` inside the matrix.
        unsafe { self.0.add(offset) }
    }
}

/// `gemm` for m == 1 or k == 1 on `kernel`, one the CPU runs (the loops give the same bits on
/// every kernel: each lane sums in the order the loop writes).
fn thin_gemm(
    kernel: Kernel,
    alpha: f32,
    a: Operand,
    b: Operand,
    beta: f32,
    c: &mut [f32],
    m: usize,
) {
    assert!(kernel.is_available(), "gemm: {kernel} not on this CPU");
    match kernel {
        // SAFETY: the caller passes a kernel this CPU runs; the loops index safely.
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 => unsafe { crate::simd::avx512::thin_gemm(alpha, a, b, beta, c, m) },
        // SAFETY: as above.
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2Fma => unsafe { crate::simd::avx2::thin_gemm(alpha, a, b, beta, c, m) },
        _ => thin_loops(alpha, a, b, beta, c, m),
    }
}

/// The thin loops compiled with a kernel's features (see `simd`).
#[cfg(target_arch = "x86_64")]
macro_rules! thin_kernel {
    ($(#[$attr:meta])*) => {
        /// # Safety
        /// The CPU supports the module's features.
        $(#[$attr])*
        pub(crate) unsafe fn thin_gemm(
            alpha: f32,
            a: $crate::gemm::Operand,
            b: $crate::gemm::Operand,
            beta: f32,
            c: &mut [f32],
            m: usize,
        ) {
            $crate::gemm::thin_loops(alpha, a, b, beta, c, m);
        }
    };
}
#[cfg(target_arch = "x86_64")]
pub(crate) use thin_kernel;

/// Lanes of a thin dot product: independent partial sums, so the adds do not wait on each
/// other (one running sum is bound by the add's latency, several times below the machine's
/// rate), summed in a fixed order at the end.
const DOT_LANES: usize = 32;
/// Columns of the result a transposed one-row product accumulates at once (on the stack).
const AXPY_COLS: usize = 64;

/// `gemm` for m == 1 or k == 1 with loops that vectorise, no allocation (inlined into each
/// kernel's build of `thin_gemm`). The scalar heads of Q and V are such products: a packed
/// SIMD kernel would waste most of its tile on them.
#[inline(always)]
pub(crate) fn thin_loops(alpha: f32, a: Operand, b: Operand, beta: f32, c: &mut [f32], m: usize) {
    let (_, k) = a.dims();
    let n = c.len() / m;
    let scale = |v: f32| if beta == 0.0 { 0.0 } else { beta * v };
    if k == 0 {
        c.iter_mut().for_each(|v| *v = scale(*v));
        return;
    }
    if k == 1 {
        // rank one: c[:, j] = beta c[:, j] + alpha a[:, 0] b[0, j]; op(a)'s one column and
        // op(b)'s one row are contiguous whether stored so or transposed
        for (cj, &bj) in c.chunks_exact_mut(m).zip(&b.data[..n]) {
            for (cv, &ai) in cj.iter_mut().zip(&a.data[..m]) {
                *cv = scale(*cv) + alpha * ai * bj;
            }
        }
        return;
    }
    // m == 1: a's single row is contiguous either way
    let row = &a.data[..k];
    if b.transposed {
        // op(b)'s rows are contiguous: c[j] sums a[p] · b[p, j] over p, a block of columns
        // at a time
        for (j0, cs) in (0..n).step_by(AXPY_COLS).zip(c.chunks_mut(AXPY_COLS)) {
            let mut acc = [0.0f32; AXPY_COLS];
            let acc = &mut acc[..cs.len()];
            for (p, &ap) in row.iter().enumerate() {
                let bp = &b.data[p * n + j0..][..acc.len()];
                for (s, &v) in acc.iter_mut().zip(bp) {
                    *s += v * ap;
                }
            }
            for (cv, &s) in cs.iter_mut().zip(acc.iter()) {
                *cv = scale(*cv) + alpha * s;
            }
        }
    } else {
        // op(b)'s columns are contiguous: one dot product per column
        for (cv, col) in c.iter_mut().zip(b.data.chunks_exact(k)) {
            *cv = scale(*cv) + alpha * dot(row, col);
        }
    }
}

/// `x · y` over [`DOT_LANES`] partial sums (equal lengths).
#[inline(always)]
fn dot(x: &[f32], y: &[f32]) -> f32 {
    let mut acc = [0.0f32; DOT_LANES];
    let (xs, ys) = (x.chunks_exact(DOT_LANES), y.chunks_exact(DOT_LANES));
    let tail: f32 = xs
        .remainder()
        .iter()
        .zip(ys.remainder())
        .map(|(a, b)| a * b)
        .sum();
    for (xc, yc) in xs.zip(ys) {
        for ((s, &a), &b) in acc.iter_mut().zip(xc).zip(yc) {
            *s += a * b;
        }
    }
    acc.iter().sum::<f32>() + tail
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fill(len: usize, s: f32) -> Vec<f32> {
        (0..len).map(|i| ((i * 7 % 101) as f32 * s).sin()).collect()
    }

    #[test]
    fn gemm_matches_naive_for_every_transpose_and_the_parallel_split() {
        for (m, k, n) in [
            (3, 5, 4),
            (130, 70, 300),
            (256, 64, 129),
            (1, 40, 33),
            (37, 1, 20),
            (1, 1, 5),
            // one-row products: a tail of the dot's lanes, of the transposed path's blocks
            (1, 300, 130),
            (1, 0, 7),
            (5, 0, 3),
            (512, 256, 260),
            // more rows than the AVX-512 path packs at once, edge tiles both ways
            (600, 70, 41),
            // deep, tall and wide enough for several of the packed blocks
            (300, 600, 50),
            (20, 300, 2100),
        ] {
            for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
                let (ad, bd) = (fill(m * k, 0.1), fill(k * n, 0.2));
                let a = Operand::seen_as(&ad, (m, k), ta);
                let b = Operand::seen_as(&bd, (k, n), tb);
                for kernel in Kernel::available() {
                    let mut c = fill(m * n, 0.3);
                    let c0 = c.clone();
                    gemm_with(kernel, 0.5, a, b, 2.0, &mut c, m);
                    // beta 0 never reads c
                    let mut fresh = vec![f32::NAN; m * n];
                    gemm_with(kernel, 0.5, a, b, 0.0, &mut fresh, m);
                    assert!(
                        fresh.iter().all(|v| v.is_finite()),
                        "{m}x{k}x{n} on {kernel}: c was read"
                    );
                    for j in 0..n {
                        for i in 0..m {
                            let dot: f64 = (0..k)
                                .map(|p| f64::from(a.at(i, p)) * f64::from(b.at(p, j)))
                                .sum();
                            let want = 0.5 * dot + 2.0 * f64::from(c0[j * m + i]);
                            let err = (f64::from(c[j * m + i]) - want).abs();
                            assert!(
                                err < 1e-3 * (1.0 + want.abs()),
                                "{m}x{k}x{n} {ta}{tb} on {kernel}: {err}"
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn thin_products_give_the_same_bits_on_every_kernel() {
        for (m, k, n) in [(1, 300, 130), (1, 2048, 70), (45, 1, 33)] {
            for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
                let (ad, bd) = (fill(m * k, 0.1), fill(k * n, 0.2));
                let a = Operand::seen_as(&ad, (m, k), ta);
                let b = Operand::seen_as(&bd, (k, n), tb);
                let run = |kernel: Kernel| {
                    let mut c = fill(m * n, 0.3);
                    thin_gemm(kernel, 0.5, a, b, 2.0, &mut c, m);
                    c.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
                };
                let portable = run(Kernel::Portable);
                for kernel in Kernel::available() {
                    assert_eq!(portable, run(kernel), "{m}x{k}x{n} {ta}{tb} on {kernel}");
                }
            }
        }
    }

    #[test]
    fn the_calling_thread_rule_ends_with_its_closure_even_on_a_panic() {
        assert!(on_this_thread(|| ON_CALLER.get()));
        let caught = std::panic::catch_unwind(|| on_this_thread(|| panic!("inside")));
        assert!(caught.is_err());
        assert!(!ON_CALLER.get(), "the rule outlived its closure");
        on_this_thread(|| {
            on_this_thread(|| ());
            assert!(ON_CALLER.get(), "a nested call ended the outer rule");
        });
        assert!(!ON_CALLER.get());
    }

    #[test]
    fn results_do_not_depend_on_the_thread_count() {
        // above PARALLEL_MACS, so the product is split; 401 columns split unevenly; the
        // second is split by rows (op(a) the dearer to pack), 700 rows unevenly
        for (m, k, n, ta) in [(300, 300, 401, true), (700, 300, 170, false)] {
            let (ad, bd) = (fill(m * k, 0.1), fill(k * n, 0.2));
            for kernel in Kernel::available() {
                let run = |threads: usize, caller: bool| {
                    let pool = rayon::ThreadPoolBuilder::new()
                        .num_threads(threads)
                        .build()
                        .expect("pool");
                    let mut c = fill(m * n, 0.3);
                    let a = Operand::seen_as(&ad, (m, k), ta);
                    let b = Operand::seen_as(&bd, (k, n), false);
                    let mut product = || gemm_with(kernel, 1.5, a, b, 0.5, &mut c, m);
                    pool.install(|| {
                        if caller {
                            on_this_thread(product)
                        } else {
                            product()
                        }
                    });
                    c.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
                };
                let one = run(1, false);
                assert_eq!(one, run(2, false), "{m}x{k}x{n} on {kernel}");
                assert_eq!(one, run(3, false), "{m}x{k}x{n} on {kernel}");
                assert_eq!(
                    one,
                    run(3, true),
                    "{m}x{k}x{n} on {kernel}, the calling thread"
                );
            }
        }
    }
}
