//! Element-wise activations (ReLU, tanh, Mish, identity) and their derivatives on matrices:
//! `srpo-compute`'s vectorised loops, split over the rayon pool for large batches (the
//! behaviour model's 1024-wide Mish layers at batch 2048 cost as much as its GEMMs when run
//! on one core).

use rayon::prelude::*;
use srpo_compute::Kernel;
use srpo_compute::elementwise::{apply as apply_kernel, scale_by_derivative as derivative_kernel};
use srpo_infer::ops::elementwise;
use srpo_model_format::Activation;

use crate::tensor::{Mat, col_blocks_mut, min_blocks};

/// Below this many elements a map runs on the calling thread.
const PARALLEL_ELEMENTS: usize = 1 << 18;

/// Applies `act` to every element of the pre-activation `x`.
pub fn activation_forward(act: Activation, x: &Mat) -> Mat {
    let mut y = x.clone();
    activation_in_place(act, &mut y);
    y
}

/// Applies `act` to every element of `x` in place (large matrices split over the rayon pool).
pub fn activation_in_place(act: Activation, x: &mut Mat) {
    let x = x.as_mut_slice();
    if x.len() < PARALLEL_ELEMENTS {
        apply(act, x);
    } else {
        x.par_chunks_mut(PARALLEL_ELEMENTS / 4)
            .for_each(|x| apply(act, x));
    }
}

/// `dx = dy ⊙ act'(x)` for the pre-activation `x` of the forward pass, in `dy`'s buffer.
pub fn activation_backward(act: Activation, x: &Mat, dy: Mat) -> Mat {
    let mut dx = dy;
    if act != Activation::Identity {
        let xs = x.as_slice();
        let d = dx.as_mut_slice();
        if d.len() < PARALLEL_ELEMENTS {
            scale_by_derivative(act, d, xs);
        } else {
            d.par_chunks_mut(PARALLEL_ELEMENTS / 4)
                .zip(xs.par_chunks(PARALLEL_ELEMENTS / 4))
                .for_each(|(g, x)| scale_by_derivative(act, g, x));
        }
    }
    dx
}

/// `z += bias` for every column, then `y = act(z)`: a Linear layer's bias and activation in one
/// pass over blocks of samples (split over the rayon pool for large batches) instead of a bias
/// broadcast, a copy and a map.
pub fn bias_activation(act: Activation, bias: &[f32], z: &mut Mat, y: &mut Mat) {
    let rows = z.nrows();
    assert!(
        bias.len() == rows && y.shape() == z.shape(),
        "bias_activation: shapes"
    );
    if rows == 0 {
        return;
    }
    col_blocks_mut(z)
        .zip(col_blocks_mut(y))
        .with_min_len(min_blocks(rows))
        .for_each(|(zb, yb)| {
            for zc in zb.chunks_exact_mut(rows) {
                zc.iter_mut().zip(bias).for_each(|(v, b)| *v += b);
            }
            yb.copy_from_slice(zb);
            apply(act, yb);
        });
}

/// `act` over a buffer.
fn apply(act: Activation, x: &mut [f32]) {
    apply_kernel(Kernel::best(), elementwise(act), x);
}

/// `g ⊙= act'(x)`.
fn scale_by_derivative(act: Activation, g: &mut [f32], x: &[f32]) {
    derivative_kernel(Kernel::best(), elementwise(act), g, x);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn derivatives_match_finite_differences() {
        for act in [Activation::Relu, Activation::Tanh, Activation::Mish] {
            let x = Mat::from_fn(1, 64, |_, j| j as f32 * 0.17 - 5.3);
            let g = activation_backward(act, &x, Mat::from_element(1, 64, 1.0));
            for j in 0..64 {
                let (h, v) = (1e-3, x[(0, j)]);
                let num = (act.apply(v + h) - act.apply(v - h)) / (2.0 * h);
                assert!(
                    (g[(0, j)] - num).abs() < 1e-2,
                    "{act:?} at {v}: {} vs {num}",
                    g[(0, j)]
                );
            }
            assert!(
                activation_forward(act, &x)
                    .iter()
                    .zip(x.iter())
                    .all(|(y, &v)| (y - act.apply(v)).abs() < 1e-5)
            );
        }
    }
}
