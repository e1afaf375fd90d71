//! Activations and parameters as nalgebra matrices, and the one GEMM everything goes through
//! (`srpo-compute`'s).
//!
//! Layout: a batch is a `[features, batch]` column-major matrix, so each sample is one
//! contiguous column (LayerNorm and the per-sample losses read it in order). A Linear weight is
//! `[out, in]`, PyTorch's shape, so `y = W x + b` is a plain product.

use nalgebra::DVector;
use rayon::prelude::*;
pub use srpo_compute::gemm::on_this_thread;

/// A dense f32 matrix, column-major (`srpo-infer`'s, shared with the frozen nets).
pub use srpo_infer::Mat;
/// A dense f32 vector.
pub type Vector = DVector<f32>;

/// Whether an operand enters a product as stored or transposed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Op {
    /// As stored.
    N,
    /// Transposed (no copy: only the strides change).
    T,
}

/// `c = alpha * op(a) * op(b) + beta * c`, through `srpo-compute`'s training GEMM. Panics if
/// the shapes do not chain (a programming error, never input-dependent).
pub fn gemm(alpha: f32, a: &Mat, op_a: Op, b: &Mat, op_b: Op, beta: f32, c: &mut Mat) {
    let c_rows = c.nrows();
    srpo_compute::gemm::gemm(
        alpha,
        operand(a, op_a),
        operand(b, op_b),
        beta,
        c.as_mut_slice(),
        c_rows,
    );
}

fn operand(x: &Mat, op: Op) -> srpo_compute::gemm::Operand<'_> {
    srpo_compute::gemm::Operand {
        data: x.as_slice(),
        rows: x.nrows(),
        cols: x.ncols(),
        transposed: op == Op::T,
    }
}

/// Samples per block when a per-sample pass (LayerNorm, dropout, bias sums) is split over the
/// rayon pool. Fixed, so every block's partial sums, and so every result, are the same on any
/// number of threads.
pub const BLOCK_COLS: usize = 64;

/// Elements below which a per-sample pass is not worth handing to a second thread.
const PARALLEL_ELEMENTS: usize = 1 << 16;

/// The fewest blocks one rayon task takes for a matrix of `rows` rows: a small pass stays on
/// the calling thread (same blocks, same results).
pub fn min_blocks(rows: usize) -> usize {
    (PARALLEL_ELEMENTS / (rows * BLOCK_COLS).max(1)).max(1)
}

/// The matrix's blocks of [`BLOCK_COLS`] columns (the last may be narrower), to read in
/// parallel. A matrix without rows has no blocks.
pub fn col_blocks(m: &Mat) -> rayon::slice::Chunks<'_, f32> {
    let len = m.nrows() * BLOCK_COLS;
    m.as_slice().par_chunks(len.max(1))
}

/// The matrix's blocks of [`BLOCK_COLS`] columns, to write in parallel.
pub fn col_blocks_mut(m: &mut Mat) -> rayon::slice::ChunksMut<'_, f32> {
    let len = m.nrows() * BLOCK_COLS;
    m.as_mut_slice().par_chunks_mut(len.max(1))
}

/// `acc[r] += sum over columns of dy[r, :]` (the bias gradient): a partial sum per block of
/// samples, split over the pool for large batches, added in block order.
pub fn add_row_sums(acc: &mut Mat, dy: &Mat) {
    let rows = dy.nrows();
    if rows == 0 {
        return;
    }
    let partials: Vec<Vec<f32>> = col_blocks(dy)
        .with_min_len(min_blocks(rows))
        .map(|block| {
            let mut sums = vec![0.0f32; rows];
            for col in block.chunks_exact(rows) {
                sums.iter_mut().zip(col).for_each(|(s, v)| *s += v);
            }
            sums
        })
        .collect();
    let acc = acc.as_mut_slice();
    for sums in partials {
        acc.iter_mut().zip(&sums).for_each(|(a, s)| *a += s);
    }
}

/// Where a batch of `n` samples is cut in two to run one network's passes on both threads at
/// once (when the step has an odd number of equal networks to run side by side): the half
/// rounded up to whole [`BLOCK_COLS`] blocks, so each half's per-sample blocks are the whole
/// batch's; `n` (no cut) when too small for two blocks.
pub fn half_cut(n: usize) -> usize {
    let cut = (n / 2).next_multiple_of(BLOCK_COLS);
    if cut < n { cut } else { n }
}

/// Columns `[0, cut)` and `[cut, ncols)` of `m`.
pub fn split_cols(m: &Mat, cut: usize) -> (Mat, Mat) {
    (
        m.columns(0, cut).into_owned(),
        m.columns(cut, m.ncols() - cut).into_owned(),
    )
}

/// `[a, b]`: the columns of `a`, then those of `b` (same rows).
pub fn hcat(a: &Mat, b: &Mat) -> Mat {
    assert_eq!(a.nrows(), b.nrows(), "hcat: row counts differ");
    Mat::from_iterator(
        a.nrows(),
        a.ncols() + b.ncols(),
        a.iter().chain(b.iter()).copied(),
    )
}

/// Stacks matrices with the same number of columns on top of each other (feature concat).
pub fn vstack(parts: &[&Mat]) -> Mat {
    let cols = parts.first().map_or(0, |p| p.ncols());
    let rows: usize = parts.iter().map(|p| p.nrows()).sum();
    let mut out = Mat::zeros(rows, cols);
    for j in 0..cols {
        let mut r = 0;
        for p in parts {
            assert_eq!(p.ncols(), cols, "vstack: column counts differ");
            out.view_mut((r, j), (p.nrows(), 1))
                .copy_from(&p.view((0, j), (p.nrows(), 1)));
            r += p.nrows();
        }
    }
    out
}

/// Builds a `[features, batch]` matrix from row-major samples (`batch` rows of `features`).
pub fn from_samples(features: usize, samples: &[f32]) -> Mat {
    Mat::from_column_slice(features, samples.len() / features.max(1), samples)
}

/// Converts a PyTorch row-major `[rows, cols]` buffer into a matrix.
pub fn from_row_major(rows: usize, cols: usize, data: &[f32]) -> Mat {
    Mat::from_row_slice(rows, cols, data)
}

/// The matrix as a PyTorch row-major buffer.
pub fn to_row_major(m: &Mat) -> Vec<f32> {
    m.transpose().as_slice().to_vec()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(a: &Mat, oa: Op, b: &Mat, ob: Op) -> Mat {
        let a = if oa == Op::T {
            a.transpose()
        } else {
            a.clone()
        };
        let b = if ob == Op::T {
            b.transpose()
        } else {
            b.clone()
        };
        let mut c = Mat::zeros(a.nrows(), b.ncols());
        for i in 0..a.nrows() {
            for j in 0..b.ncols() {
                let mut s = 0.0f64;
                for k in 0..a.ncols() {
                    s += f64::from(a[(i, k)]) * f64::from(b[(k, j)]);
                }
                c[(i, j)] = s as f32;
            }
        }
        c
    }

    #[test]
    fn gemm_matches_naive_for_every_transpose_and_the_parallel_split() {
        let fill = |r: usize, c: usize, s: f32| {
            Mat::from_fn(r, c, |i, j| ((i * 7 + j * 3) as f32 * s).sin())
        };
        for (m, k, n) in [
            (3, 5, 4),
            (130, 70, 300),
            (256, 64, 129),
            (1, 40, 33),
            (37, 1, 20),
            (1, 1, 5),
        ] {
            for (oa, ob) in [
                (Op::N, Op::N),
                (Op::T, Op::N),
                (Op::N, Op::T),
                (Op::T, Op::T),
            ] {
                let a = if oa == Op::N {
                    fill(m, k, 0.1)
                } else {
                    fill(k, m, 0.1)
                };
                let b = if ob == Op::N {
                    fill(k, n, 0.2)
                } else {
                    fill(n, k, 0.2)
                };
                let mut c = fill(m, n, 0.3);
                let c0 = c.clone();
                gemm(0.5, &a, oa, &b, ob, 2.0, &mut c);
                let want = naive(&a, oa, &b, ob) * 0.5 + c0 * 2.0;
                let err = (&c - &want).abs().max();
                assert!(err < 1e-3, "{m}x{k}x{n} {oa:?}{ob:?}: {err}");
            }
        }
    }

    #[test]
    fn row_major_round_trip() {
        let data: Vec<f32> = (0..6).map(|v| v as f32).collect();
        let m = from_row_major(2, 3, &data);
        assert_eq!(m[(0, 2)], 2.0);
        assert_eq!(m[(1, 0)], 3.0);
        assert_eq!(to_row_major(&m), data);
    }
}
