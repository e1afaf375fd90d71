//! `nn.LayerNorm` over the feature axis (each sample normalised on its own).

use srpo_infer::ops::{LAYER_NORM_EPS, layer_norm_into, moments};
use srpo_infer::weights::LayerNormWeights;

use super::Param;
use crate::tensor::Mat;

/// LayerNorm with affine weight and bias, PyTorch's eps 1e-5 by default.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerNorm {
    /// Scale γ `[features, 1]`.
    pub weight: Param,
    /// Shift β `[features, 1]`.
    pub bias: Param,
    /// Added to the variance.
    pub eps: f32,
}

/// What the backward pass needs from the forward pass.
#[derive(Debug, Clone)]
pub struct LayerNormCache {
    /// Normalised input `(x − mean) / √(var + eps)`.
    xhat: Mat,
    /// `1 / √(var + eps)` per sample.
    inv_std: Vec<f32>,
}

impl LayerNorm {
    /// γ = 1, β = 0 (PyTorch's initialisation).
    pub fn new(features: usize) -> Self {
        LayerNorm {
            weight: Param::new(Mat::from_element(features, 1, 1.0)),
            bias: Param::new(Mat::zeros(features, 1)),
            eps: LAYER_NORM_EPS,
        }
    }

    /// Normalises every column of `x` (biased variance, as PyTorch).
    pub fn forward(&self, x: &Mat) -> (Mat, LayerNormCache) {
        let n = x.nrows() as f32;
        let mut xhat = x.clone();
        let mut inv_std = Vec::with_capacity(x.ncols());
        for mut col in xhat.column_iter_mut() {
            let (mean, is) = moments(col.as_slice(), n, self.eps);
            for v in col.iter_mut() {
                *v = (*v - mean) * is;
            }
            inv_std.push(is);
        }
        let g = self.weight.value.as_slice();
        let b = self.bias.value.as_slice();
        let mut y = xhat.clone();
        for mut col in y.column_iter_mut() {
            for ((v, g), b) in col.iter_mut().zip(g).zip(b) {
                *v = *v * g + b;
            }
        }
        (y, LayerNormCache { xhat, inv_std })
    }

    /// Normalises every column of `x` into `y` (same shape), keeping nothing for a backward
    /// pass; equal to [`LayerNorm::forward`]'s output.
    pub fn forward_into(&self, x: &Mat, y: &mut Mat) {
        layer_norm_into(
            self.weight.value.as_slice(),
            self.bias.value.as_slice(),
            self.eps,
            x,
            y,
        );
    }

    /// The affine parameters as plain weights.
    pub fn to_weights(&self) -> LayerNormWeights {
        LayerNormWeights {
            weight: self.weight.value.as_slice().to_vec(),
            bias: self.bias.value.as_slice().to_vec(),
        }
    }

    /// From plain weights (PyTorch's eps).
    pub fn from_weights(w: &LayerNormWeights) -> Self {
        let mut ln = LayerNorm::new(w.weight.len());
        ln.weight.value.copy_from_slice(&w.weight);
        ln.bias.value.copy_from_slice(&w.bias);
        ln
    }

    /// Accumulates dγ, dβ and returns dx.
    pub fn backward(&mut self, cache: &LayerNormCache, dy: &Mat) -> Mat {
        let n = dy.nrows() as f32;
        let g = self.weight.value.as_slice().to_vec();
        let dgamma = self.weight.grad.as_mut_slice();
        let dbeta = self.bias.grad.as_mut_slice();
        let mut dx = Mat::zeros(dy.nrows(), dy.ncols());
        for j in 0..dy.ncols() {
            let dyc = dy.column(j);
            let xh = cache.xhat.column(j);
            let (mut sum_d, mut sum_dx) = (0.0f32, 0.0f32);
            for i in 0..dy.nrows() {
                dgamma[i] += dyc[i] * xh[i];
                dbeta[i] += dyc[i];
                let d = dyc[i] * g[i];
                sum_d += d;
                sum_dx += d * xh[i];
            }
            let (mean_d, mean_dx) = (sum_d / n, sum_dx / n);
            let is = cache.inv_std[j];
            let mut out = dx.column_mut(j);
            for i in 0..dy.nrows() {
                out[i] = is * (dyc[i] * g[i] - mean_d - xh[i] * mean_dx);
            }
        }
        dx
    }

    /// γ then β.
    pub fn params_mut(&mut self) -> [&mut Param; 2] {
        [&mut self.weight, &mut self.bias]
    }

    /// γ then β.
    pub fn params(&self) -> [&Param; 2] {
        [&self.weight, &self.bias]
    }
}
