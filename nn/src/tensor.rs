//! Activations and parameters as nalgebra matrices, and the one GEMM everything goes through.
//!
//! Layout: a batch is a `[features, batch]` column-major matrix, so each sample is one
//! contiguous column (LayerNorm and the per-sample losses read it in order). A Linear weight is
//! `[out, in]`, PyTorch's shape, so `y = W x + b` is a plain product.

use nalgebra::{DMatrix, DVector};

/// A dense f32 matrix, column-major.
pub type Mat = DMatrix<f32>;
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

/// Below this many multiply-adds (32M: the behaviour model's 1024-wide layers at batch ≥ 256)
/// a product runs on the calling thread — smaller ones are parallelised a level up, by running
/// independent networks at once; above it the columns of the result are split across the rayon
/// pool (each column is written by one thread in one
/// order, so results do not depend on the thread count).
const PARALLEL_MACS: usize = 1 << 25;

/// `c = alpha * op(a) * op(b) + beta * c`, through matrixmultiply's runtime-dispatched SIMD
/// sgemm. Panics if the shapes do not chain (a programming error, never input-dependent).
#[allow(unsafe_code)]
pub fn gemm(alpha: f32, a: &Mat, op_a: Op, b: &Mat, op_b: Op, beta: f32, c: &mut Mat) {
    let (m, k) = dims(a, op_a);
    let (kb, n) = dims(b, op_b);
    assert!(
        k == kb && c.nrows() == m && c.ncols() == n,
        "gemm shapes: op(a) {m}x{k}, op(b) {kb}x{n}, c {}x{}",
        c.nrows(),
        c.ncols()
    );
    if m == 0 || n == 0 {
        return;
    }
    // a one-row or rank-one product (the scalar heads of Q and V) wastes most of a packed SIMD
    // kernel's tile; plain loops over contiguous columns are several times faster there
    if m == 1 || k == 1 {
        thin_gemm(alpha, a, op_a, b, op_b, beta, c);
        return;
    }
    let (rsa, csa) = strides(a, op_a);
    let (rsb, csb) = strides(b, op_b);
    let ldc = c.nrows();
    let a = a.as_slice();
    let b = b.as_slice();
    let chunks = if m * n * k >= PARALLEL_MACS && n >= 2 {
        rayon::current_num_threads().min(n)
    } else {
        1
    };
    let cols_per = n.div_ceil(chunks);
    let run = |col0: usize, c_cols: &mut [f32]| {
        let cols = c_cols.len() / ldc;
        let b_off = col0 * csb;
        // SAFETY: `a` holds m*k values addressed by (rsa, csa); `b[b_off..]` holds the k x cols
        // block addressed by (rsb, csb) because col0 + cols <= n; `c_cols` is exactly m x cols
        // column-major with leading dimension ldc = m. The slices do not alias (c is borrowed
        // mutably and disjointly per chunk, a and b immutably).
        unsafe {
            matrixmultiply::sgemm(
                m,
                k,
                cols,
                alpha,
                a.as_ptr(),
                rsa as isize,
                csa as isize,
                b[b_off..].as_ptr(),
                rsb as isize,
                csb as isize,
                beta,
                c_cols.as_mut_ptr(),
                1,
                ldc as isize,
            );
        }
    };
    if chunks == 1 {
        run(0, c.as_mut_slice());
    } else {
        use rayon::prelude::*;
        c.as_mut_slice()
            .par_chunks_mut(cols_per * ldc)
            .enumerate()
            .for_each(|(i, part)| run(i * cols_per, part));
    }
}

/// `gemm` for m == 1 or k == 1 with explicit loops (no allocation: a one-row or one-column
/// operand is contiguous whichever way it is transposed).
fn thin_gemm(alpha: f32, a: &Mat, op_a: Op, b: &Mat, op_b: Op, beta: f32, c: &mut Mat) {
    let av = a.as_slice();
    let n = c.ncols();
    let scale = |v: f32| if beta == 0.0 { 0.0 } else { beta * v };
    if dims(a, op_a).1 == 1 {
        for j in 0..n {
            let bj = if op_b == Op::N { b[(0, j)] } else { b[(j, 0)] };
            for (cv, av) in c.column_mut(j).iter_mut().zip(av) {
                *cv = scale(*cv) + alpha * av * bj;
            }
        }
        return;
    }
    // m == 1: one dot product per column of op(b)
    for j in 0..n {
        let dot: f32 = if op_b == Op::N {
            b.column(j).iter().zip(av).map(|(x, y)| x * y).sum()
        } else {
            av.iter().enumerate().map(|(p, y)| b[(j, p)] * y).sum()
        };
        c[(0, j)] = scale(c[(0, j)]) + alpha * dot;
    }
}

fn dims(x: &Mat, op: Op) -> (usize, usize) {
    match op {
        Op::N => (x.nrows(), x.ncols()),
        Op::T => (x.ncols(), x.nrows()),
    }
}

fn strides(x: &Mat, op: Op) -> (usize, usize) {
    match op {
        Op::N => (1, x.nrows()),
        Op::T => (x.nrows(), 1),
    }
}

/// `acc[r] += sum over columns of dy[r, :]` (the bias gradient).
pub fn add_row_sums(acc: &mut Mat, dy: &Mat) {
    let acc = acc.as_mut_slice();
    for col in dy.column_iter() {
        for (a, v) in acc.iter_mut().zip(col.iter()) {
            *a += v;
        }
    }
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
