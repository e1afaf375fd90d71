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

/// A network whose parameters a [`Grads`] stands in for, in one fixed order.
pub trait Params {
    /// Every trainable parameter.
    fn params(&self) -> Vec<&Param>;
    /// Every trainable parameter, in the order of [`Params::params`].
    fn params_mut(&mut self) -> Vec<&mut Param>;
}

/// Two parts of a batch side by side on one network's weights: `run(net, own, spare)`, where
/// the first part accumulates into `own` (the network's own gradients, moved out for the call)
/// and the second into `spare` (made on first use and kept by the caller, zeroed here), which
/// is added to the network's gradients after. `run` starts the two parts (`rayon::join`).
pub fn in_two_parts<N: Params, R>(
    net: &mut N,
    spare: &mut Option<Grads>,
    run: impl FnOnce(&N, &mut Grads, &mut Grads) -> R,
) -> R {
    // a kept buffer is cleared; a new one is zero already
    let spare = match spare {
        Some(kept) => {
            kept.zero();
            kept
        }
        None => spare.insert(Grads::zeros_like(&net.params())),
    };
    let out = with_own_grads(net, |net, own| run(net, own, spare));
    spare.add_to(net.params_mut());
    out
}

/// `run(net, own)` with the network's own gradients moved out into `own` for the call (so that
/// a `backward_into` on the shared network can accumulate into them), put back after.
pub fn with_own_grads<N: Params, R>(net: &mut N, run: impl FnOnce(&N, &mut Grads) -> R) -> R {
    let mut own = Grads::take(net.params_mut());
    let out = run(net, &mut own);
    own.restore(net.params_mut());
    out
}

/// Gradient buffers shaped like a network's parameters, in its [`Params`] order, kept apart
/// from the network: a part of a batch accumulates into them on another thread while reading
/// the network's own weights (so the weights are neither copied nor read from a second place),
/// and [`Grads::add_to`] adds them to the network's gradients after ([`in_two_parts`]).
#[derive(Debug, Clone, Default)]
pub struct Grads(Vec<Mat>);

impl Grads {
    /// Zero buffers shaped like `params`.
    pub fn zeros_like(params: &[&Param]) -> Self {
        Grads(
            params
                .iter()
                .map(|p| Mat::zeros(p.value.nrows(), p.value.ncols()))
                .collect(),
        )
    }

    /// The gradients of `params`, moved out (each left an empty matrix, which allocates
    /// nothing) until [`Grads::restore`] puts them back.
    fn take(params: Vec<&mut Param>) -> Self {
        Grads(
            params
                .into_iter()
                .map(|p| std::mem::replace(&mut p.grad, Mat::zeros(0, 0)))
                .collect(),
        )
    }

    /// Puts gradients moved out by [`Grads::take`] back into the same `params`.
    ///
    /// # Panics
    /// If `params` are not the ones taken from (a programming error).
    fn restore(self, params: Vec<&mut Param>) {
        assert_eq!(
            self.0.len(),
            params.len(),
            "Grads::restore: other parameters"
        );
        for (p, g) in params.into_iter().zip(self.0) {
            p.grad = g;
        }
    }

    /// Sets every buffer to zero, one task per tensor.
    pub fn zero(&mut self) {
        self.0.par_iter_mut().for_each(|g| g.fill(0.0));
    }

    /// `params[i].grad += self[i]`, one task per tensor.
    ///
    /// # Panics
    /// If `params` are not shaped like these buffers (a programming error).
    pub fn add_to(&self, params: Vec<&mut Param>) {
        assert_eq!(
            self.0.len(),
            params.len(),
            "Grads::add_to: other parameters"
        );
        params
            .into_par_iter()
            .zip(&self.0)
            .for_each(|(p, g)| p.grad += g);
    }

    /// The buffers of the parameters at `first` and `first + 1` (a layer's two tensors).
    ///
    /// # Panics
    /// If `first + 1` is past the last buffer (a programming error).
    pub fn pair(&mut self, first: usize) -> (&mut Mat, &mut Mat) {
        let (a, b) = self.0[first..first + 2].split_at_mut(1);
        (&mut a[0], &mut b[0])
    }
}
