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
