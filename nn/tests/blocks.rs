//! The per-sample passes split over the rayon pool in blocks of samples (LayerNorm, dropout,
//! bias sums) give the same bits on any number of threads, and the values of a plain loop.

use srpo_nn::layers::{Dropout, LayerNorm, Linear};
use srpo_nn::rng::Rng;
use srpo_nn::tensor::Mat;

fn on_threads<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("a rayon pool")
        .install(f)
}

fn randn(rows: usize, cols: usize, rng: &mut Rng) -> Mat {
    Mat::from_fn(rows, cols, |_, _| rng.normal())
}

/// Σ over columns of `f(i, j)` per row, in f64.
fn row_sums(rows: usize, cols: usize, f: impl Fn(usize, usize) -> f64) -> Vec<f64> {
    (0..rows)
        .map(|i| (0..cols).map(|j| f(i, j)).sum())
        .collect()
}

fn assert_close(got: &[f32], want: &[f64], what: &str) {
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let tol = 1e-4 * w.abs().max(1.0);
        assert!((f64::from(*g) - w).abs() <= tol, "{what}[{i}]: {g} vs {w}");
    }
}

// 256 features × 1100 samples: 18 blocks, several rayon tasks, a narrower last block
const ROWS: usize = 256;
const COLS: usize = 1100;

#[test]
fn layer_norm_is_the_same_on_any_number_of_threads_and_sums_every_block() {
    let mut rng = Rng::new(11);
    let x = randn(ROWS, COLS, &mut rng) * 3.0;
    let dy = randn(ROWS, COLS, &mut rng);
    let mut ln = LayerNorm::new(ROWS);
    ln.weight.value = randn(ROWS, 1, &mut rng);
    ln.bias.value = randn(ROWS, 1, &mut rng);
    let run = |threads| {
        let mut ln = ln.clone();
        on_threads(threads, || {
            let (y, cache) = ln.forward(&x);
            let dx = ln.backward(&cache, &dy);
            (y, dx, ln.weight.grad, ln.bias.grad)
        })
    };
    let one = run(1);
    assert_eq!(one, run(3), "LayerNorm on 1 and 3 threads");

    let n = ROWS as f64;
    let xhat = |i: usize, j: usize| {
        let col = x.column(j);
        let mean = col.iter().map(|v| f64::from(*v)).sum::<f64>() / n;
        let var = col
            .iter()
            .map(|v| (f64::from(*v) - mean).powi(2))
            .sum::<f64>()
            / n;
        (f64::from(col[i]) - mean) / (var + 1e-5).sqrt()
    };
    let dy64 = |i: usize, j: usize| f64::from(dy[(i, j)]);
    assert_close(one.3.as_slice(), &row_sums(ROWS, COLS, dy64), "dβ (Σ dy)");
    let dgamma = row_sums(ROWS, COLS, |i, j| dy64(i, j) * xhat(i, j));
    assert_close(one.2.as_slice(), &dgamma, "dγ (Σ dy x̂)");
    let y_want: Vec<f64> = (0..COLS)
        .flat_map(|j| (0..ROWS).map(move |i| (i, j)))
        .map(|(i, j)| xhat(i, j) * f64::from(ln.weight.value[i]) + f64::from(ln.bias.value[i]))
        .collect();
    assert_close(one.0.as_slice(), &y_want, "y");
}

#[test]
fn bias_gradients_sum_every_sample_the_same_way_on_any_number_of_threads() {
    let mut rng = Rng::new(12);
    let layer = Linear::init(ROWS, 7, &mut rng);
    let (x, dy) = (randn(7, COLS, &mut rng), randn(ROWS, COLS, &mut rng));
    let run = |threads| {
        let mut l = layer.clone();
        on_threads(threads, || {
            l.backward_params(&x, &dy);
            l.b.grad
        })
    };
    let one = run(1);
    assert_eq!(one, run(3), "bias gradient on 1 and 3 threads");
    let want = row_sums(ROWS, COLS, |i, j| f64::from(dy[(i, j)]));
    assert_close(one.as_slice(), &want, "db");
}

#[test]
fn dropout_masks_do_not_depend_on_the_thread_count() {
    let mut rng = Rng::new(13);
    let x = randn(ROWS, COLS, &mut rng);
    let d = Dropout { p: 0.1 };
    let run = |threads| {
        let mut r = Rng::new(5);
        on_threads(threads, || {
            let (y, mask) = d.forward_train(&x, &mut r);
            (y, mask, r)
        })
    };
    let (y, mask, after) = run(1);
    assert_eq!(
        (y.clone(), mask.clone(), after),
        run(3),
        "dropout on 1 and 3 threads"
    );
    assert_eq!(y, x.component_mul(&mask));
    let dropped = mask.iter().filter(|m| **m == 0.0).count() as f64 / mask.len() as f64;
    assert!((0.09..0.11).contains(&dropped), "dropped {dropped}");
    // blocks draw from different streams: no two blocks share a mask
    let block = |b: usize| mask.columns(b * 64, 64).into_owned();
    assert_ne!(block(0), block(1));
}
