//! Element-wise activations (ReLU, tanh, Mish, identity) and their derivatives, split over the
//! rayon pool for large batches (the behaviour model's 1024-wide Mish layers at batch 2048 cost
//! as much as its GEMMs when run on one core).

use rayon::prelude::*;
use srpo_model_format::Activation;

use crate::tensor::Mat;

/// Below this many elements a map runs on the calling thread.
const PARALLEL_ELEMENTS: usize = 1 << 18;

/// Applies `act` to every element of the pre-activation `x`.
pub fn activation_forward(act: Activation, x: &Mat) -> Mat {
    if act == Activation::Identity {
        return x.clone();
    }
    if x.len() < PARALLEL_ELEMENTS {
        return x.map(|v| value(act, v));
    }
    let mut y = Mat::zeros(x.nrows(), x.ncols());
    y.as_mut_slice()
        .par_chunks_mut(PARALLEL_ELEMENTS / 4)
        .zip(x.as_slice().par_chunks(PARALLEL_ELEMENTS / 4))
        .for_each(|(y, x)| y.iter_mut().zip(x).for_each(|(y, &x)| *y = value(act, x)));
    y
}

/// `dx = dy ⊙ act'(x)` for the pre-activation `x` of the forward pass.
pub fn activation_backward(act: Activation, x: &Mat, dy: &Mat) -> Mat {
    let mut dx = dy.clone();
    if act != Activation::Identity {
        let xs = x.as_slice();
        let d = dx.as_mut_slice();
        if d.len() < PARALLEL_ELEMENTS {
            d.iter_mut()
                .zip(xs)
                .for_each(|(g, &x)| *g *= derivative(act, x));
        } else {
            d.par_chunks_mut(PARALLEL_ELEMENTS / 4)
                .zip(xs.par_chunks(PARALLEL_ELEMENTS / 4))
                .for_each(|(g, x)| {
                    g.iter_mut()
                        .zip(x)
                        .for_each(|(g, &x)| *g *= derivative(act, x))
                });
        }
    }
    dx
}

/// The activation; Mish with one exp: tanh(ln(1 + eˣ)) = n(n + 2)/(n(n + 2) + 2), n = eˣ
/// (equal to [`Activation::apply`] within f32 rounding; identity above PyTorch's softplus
/// threshold of 20).
fn value(act: Activation, x: f32) -> f32 {
    match act {
        Activation::Mish => {
            if x > 20.0 {
                x
            } else {
                let n = x.exp();
                let w = n * (n + 2.0);
                x * w / (w + 2.0)
            }
        }
        other => other.apply(x),
    }
}

fn derivative(act: Activation, x: f32) -> f32 {
    match act {
        Activation::Relu => {
            if x > 0.0 {
                1.0
            } else {
                0.0
            }
        }
        Activation::Tanh => {
            let t = x.tanh();
            1.0 - t * t
        }
        // d/dx x·tanh(sp(x)) = tanh(sp) + x·(1 − tanh²(sp))·sigmoid(x), sp' = sigmoid
        Activation::Mish => {
            if x > 20.0 {
                1.0
            } else {
                let n = x.exp();
                let w = n * (n + 2.0);
                let t = w / (w + 2.0);
                let sig = n / (1.0 + n);
                t + x * (1.0 - t * t) * sig
            }
        }
        Activation::Identity => 1.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_exp_mish_equals_the_reference_definition() {
        for i in -4000..4000 {
            let x = i as f32 * 0.01;
            let (fast, reference) = (value(Activation::Mish, x), Activation::Mish.apply(x));
            assert!(
                (fast - reference).abs() <= 2e-6 * (1.0 + reference.abs()),
                "{x}: {fast} vs {reference}"
            );
        }
        // eˣ underflows to 0 far left: mish → 0, no NaN
        assert_eq!(value(Activation::Mish, -200.0), 0.0);
        assert_eq!(derivative(Activation::Mish, -200.0), 0.0);
    }
}
