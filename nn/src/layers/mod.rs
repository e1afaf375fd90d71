//! Layers, each with its forward pass and its explicit backward pass.
//!
//! A forward pass returns what its backward pass needs (a small cache struct or the saved
//! input); a backward pass takes the gradient of the loss with respect to the layer's output,
//! accumulates the parameter gradients into the layer's [`Param`]s and returns the gradient with
//! respect to its input when asked. Every backward is checked against finite differences in
//! `tests/gradcheck.rs`.

mod activation;
mod dropout;
mod fourier;
mod layer_norm;
mod linear;

pub use activation::{
    activation_backward, activation_forward, activation_in_place, bias_activation,
};
pub use dropout::Dropout;
pub use fourier::GaussianFourier;
pub use layer_norm::{LayerNorm, LayerNormCache};
pub use linear::Linear;

use rayon::prelude::*;

use crate::tensor::Mat;

/// A trainable tensor and its accumulated gradient (same shape).
#[derive(Debug, Clone, PartialEq)]
pub struct Param {
    /// The value.
    pub value: Mat,
    /// d loss / d value, accumulated by backward passes until [`Param::zero_grad`].
    pub grad: Mat,
}

impl Param {
    /// A parameter with a zero gradient.
    pub fn new(value: Mat) -> Self {
        let grad = Mat::zeros(value.nrows(), value.ncols());
        Param { value, grad }
    }

    /// Clears the gradient.
    pub fn zero_grad(&mut self) {
        self.grad.fill(0.0);
    }
}

/// `into[i].grad += from[i].grad` for two networks' parameter lists in the same order (a
/// second half of a batch's gradients, added to the first's); one task per tensor.
pub fn add_grads(into: Vec<&mut Param>, from: Vec<&Param>) {
    assert_eq!(into.len(), from.len(), "add_grads: parameter lists differ");
    into.into_par_iter()
        .zip(from)
        .for_each(|(p, q)| p.grad += &q.grad);
}

/// `into[i]` takes `from[i]`'s value and a zero gradient, in its own buffers: a network kept
/// for a second half of a batch made again the copy of `from` it has to be at every step,
/// without allocating it anew.
pub fn copy_for_gradients(into: Vec<&mut Param>, from: Vec<&Param>) {
    assert_eq!(
        into.len(),
        from.len(),
        "copy_for_gradients: parameter lists differ"
    );
    into.into_par_iter().zip(from).for_each(|(p, q)| {
        p.value.copy_from(&q.value);
        p.grad.fill(0.0);
    });
}
