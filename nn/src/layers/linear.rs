//! `nn.Linear`: `y = W x + b`.

use srpo_model_format::Activation;

use super::{Param, bias_activation};
use crate::rng::Rng;
use crate::tensor::{Mat, Op, add_row_sums, from_row_major, gemm, to_row_major};

/// A fully connected layer with weight `[out, in]` and bias `[out, 1]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Linear {
    /// Weight `[out, in]`.
    pub w: Param,
    /// Bias `[out, 1]`.
    pub b: Param,
}

impl Linear {
    /// PyTorch's default initialisation: weight and bias uniform in ±1/√in.
    pub fn init(out_dim: usize, in_dim: usize, rng: &mut Rng) -> Self {
        let bound = 1.0 / (in_dim as f32).sqrt();
        let mut u = || (2.0 * rng.uniform() - 1.0) * bound;
        let w = Mat::from_fn(out_dim, in_dim, |_, _| u());
        let b = Mat::from_fn(out_dim, 1, |_, _| u());
        Linear {
            w: Param::new(w),
            b: Param::new(b),
        }
    }

    /// From PyTorch's row-major `[out, in]` weight and `[out]` bias.
    pub fn from_torch(out_dim: usize, in_dim: usize, weight: &[f32], bias: &[f32]) -> Self {
        Linear {
            w: Param::new(from_row_major(out_dim, in_dim, weight)),
            b: Param::new(Mat::from_column_slice(out_dim, 1, bias)),
        }
    }

    /// From plain weights.
    pub fn from_weights(l: &srpo_infer::weights::Linear) -> Self {
        Self::from_torch(l.out_dim, l.in_dim, &l.weight, &l.bias)
    }

    /// The current values as plain weights.
    pub fn to_weights(&self) -> srpo_infer::weights::Linear {
        srpo_infer::weights::Linear {
            out_dim: self.out_dim(),
            in_dim: self.in_dim(),
            weight: self.torch_weight(),
            bias: self.torch_bias(),
        }
    }

    /// The weight as PyTorch's row-major `[out, in]` buffer.
    pub fn torch_weight(&self) -> Vec<f32> {
        to_row_major(&self.w.value)
    }

    /// The bias as a flat buffer.
    pub fn torch_bias(&self) -> Vec<f32> {
        self.b.value.as_slice().to_vec()
    }

    /// Output width.
    pub fn out_dim(&self) -> usize {
        self.w.value.nrows()
    }

    /// Input width.
    pub fn in_dim(&self) -> usize {
        self.w.value.ncols()
    }

    /// `y = W x + b` for a `[in, batch]` input.
    pub fn forward(&self, x: &Mat) -> Mat {
        let mut y = Mat::zeros(self.out_dim(), x.ncols());
        self.forward_into(x, &mut y);
        y
    }

    /// `y = W x + b` into a preallocated `[out, batch]` matrix.
    pub fn forward_into(&self, x: &Mat, y: &mut Mat) {
        // start from the broadcast bias and accumulate the product into it (one pass fewer)
        let b = self.b.value.as_slice();
        for mut col in y.column_iter_mut() {
            col.as_mut_slice().copy_from_slice(b);
        }
        gemm(1.0, &self.w.value, Op::N, x, Op::N, 1.0, y);
    }

    /// `(z, act(z))` with `z = W x + b`: what a hidden layer's backward pass needs and what
    /// the next layer reads; the bias and the activation in one pass after the product.
    pub fn forward_act(&self, x: &Mat, act: Activation) -> (Mat, Mat) {
        let mut z = Mat::zeros(self.out_dim(), x.ncols());
        let mut y = Mat::zeros(self.out_dim(), x.ncols());
        self.forward_act_into(x, act, &mut z, &mut y);
        (z, y)
    }

    /// [`Linear::forward_act`] into preallocated `[out, batch]` matrices.
    pub fn forward_act_into(&self, x: &Mat, act: Activation, z: &mut Mat, y: &mut Mat) {
        gemm(1.0, &self.w.value, Op::N, x, Op::N, 0.0, z);
        bias_activation(act, self.b.value.as_slice(), z, y);
    }

    /// `y += W x + b` (a residual connection without a temporary).
    pub fn forward_add(&self, x: &Mat, y: &mut Mat) {
        gemm(1.0, &self.w.value, Op::N, x, Op::N, 1.0, y);
        let b = self.b.value.as_slice();
        for mut col in y.column_iter_mut() {
            col.iter_mut().zip(b).for_each(|(v, b)| *v += b);
        }
    }

    /// Accumulates `dW += dy xᵀ` and `db += Σ dy` for the input `x` of the forward pass.
    pub fn backward_params(&mut self, x: &Mat, dy: &Mat) {
        Self::accumulate_grads(x, dy, (&mut self.w.grad, &mut self.b.grad));
    }

    /// [`Linear::backward_params`] into gradient buffers kept apart from the layer (the
    /// parameter gradients do not read the weights).
    pub fn accumulate_grads(x: &Mat, dy: &Mat, (dw, db): (&mut Mat, &mut Mat)) {
        gemm(1.0, dy, Op::N, x, Op::T, 1.0, dw);
        add_row_sums(db, dy);
    }

    /// `dx = Wᵀ dy` (no parameter gradient; also what a frozen layer needs).
    pub fn backward_input(&self, dy: &Mat) -> Mat {
        let mut dx = Mat::zeros(self.in_dim(), dy.ncols());
        gemm(1.0, &self.w.value, Op::T, dy, Op::N, 0.0, &mut dx);
        dx
    }

    /// The layer's parameters, weight first.
    pub fn params_mut(&mut self) -> [&mut Param; 2] {
        [&mut self.w, &mut self.b]
    }

    /// The layer's parameters, weight first.
    pub fn params(&self) -> [&Param; 2] {
        [&self.w, &self.b]
    }
}
