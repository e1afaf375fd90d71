//! `nn.LayerNorm` over the feature axis (each sample normalised on its own).

use srpo_infer::ops::{LAYER_NORM_EPS, layer_norm_sample, moments};
use srpo_infer::weights::LayerNormWeights;

use rayon::prelude::*;

use super::{Param, Params, with_own_grads};
use crate::tensor::{BLOCK_COLS, Mat, col_blocks, col_blocks_mut, min_blocks};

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

    /// Normalises every column of `x` (biased variance, as PyTorch); blocks of samples split
    /// over the rayon pool for large batches.
    pub fn forward(&self, x: &Mat) -> (Mat, LayerNormCache) {
        let (rows, cols) = x.shape();
        let n = rows as f32;
        let mut xhat = Mat::zeros(rows, cols);
        let mut y = Mat::zeros(rows, cols);
        let mut inv_std = vec![0.0f32; cols];
        if rows > 0 {
            let (g, b, eps) = (
                self.weight.value.as_slice(),
                self.bias.value.as_slice(),
                self.eps,
            );
            col_blocks(x)
                .zip(col_blocks_mut(&mut xhat))
                .zip(col_blocks_mut(&mut y))
                .zip(inv_std.par_chunks_mut(BLOCK_COLS))
                .with_min_len(min_blocks(rows))
                .for_each(|(((xb, hb), yb), isb)| {
                    let cols = xb
                        .chunks_exact(rows)
                        .zip(hb.chunks_exact_mut(rows))
                        .zip(yb.chunks_exact_mut(rows));
                    for (((xc, hc), yc), is) in cols.zip(isb) {
                        let (mean, s) = moments(xc, n, eps);
                        *is = s;
                        for ((((h, y), x), g), b) in hc.iter_mut().zip(yc).zip(xc).zip(g).zip(b) {
                            *h = (*x - mean) * s;
                            *y = *h * g + b;
                        }
                    }
                });
        }
        (y, LayerNormCache { xhat, inv_std })
    }

    /// Normalises every column of `x` into `y` (same shape), keeping nothing for a backward
    /// pass; equal to [`LayerNorm::forward`]'s output.
    pub fn forward_into(&self, x: &Mat, y: &mut Mat) {
        let rows = x.nrows();
        assert_eq!(x.shape(), y.shape(), "layer norm shapes");
        if rows == 0 {
            return;
        }
        let (g, b) = (self.weight.value.as_slice(), self.bias.value.as_slice());
        col_blocks(x)
            .zip(col_blocks_mut(y))
            .with_min_len(min_blocks(rows))
            .for_each(|(xb, yb)| {
                for (xc, yc) in xb.chunks_exact(rows).zip(yb.chunks_exact_mut(rows)) {
                    layer_norm_sample(g, b, self.eps, xc, yc);
                }
            });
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

    /// Accumulates dγ, dβ and returns dx; blocks of samples split over the rayon pool for
    /// large batches, their partial dγ, dβ added in block order.
    pub fn backward(&mut self, cache: &LayerNormCache, dy: &Mat) -> Mat {
        with_own_grads(self, |ln, grads| ln.backward_into(cache, dy, grads.pair(0)))
    }

    /// [`LayerNorm::backward`] with dγ and dβ accumulated into buffers kept apart from the
    /// layer (a part of a batch run beside another on the same weights).
    pub fn backward_into(
        &self,
        cache: &LayerNormCache,
        dy: &Mat,
        (dgamma, dbeta): (&mut Mat, &mut Mat),
    ) -> Mat {
        let (rows, cols) = dy.shape();
        let n = rows as f32;
        let mut dx = Mat::zeros(rows, cols);
        if rows == 0 {
            return dx;
        }
        let g = self.weight.value.as_slice();
        let partials: Vec<(Vec<f32>, Vec<f32>)> = col_blocks(dy)
            .zip(col_blocks(&cache.xhat))
            .zip(cache.inv_std.par_chunks(BLOCK_COLS))
            .zip(col_blocks_mut(&mut dx))
            .with_min_len(min_blocks(rows))
            .map(|(((dyb, xhb), isb), dxb)| {
                let (mut dgamma, mut dbeta) = (vec![0.0f32; rows], vec![0.0f32; rows]);
                let cols = dyb
                    .chunks_exact(rows)
                    .zip(xhb.chunks_exact(rows))
                    .zip(dxb.chunks_exact_mut(rows));
                for (((dyc, xh), out), &is) in cols.zip(isb) {
                    let (mut sum_d, mut sum_dx) = (0.0f32, 0.0f32);
                    for i in 0..rows {
                        dgamma[i] += dyc[i] * xh[i];
                        dbeta[i] += dyc[i];
                        let d = dyc[i] * g[i];
                        sum_d += d;
                        sum_dx += d * xh[i];
                    }
                    let (mean_d, mean_dx) = (sum_d / n, sum_dx / n);
                    for i in 0..rows {
                        out[i] = is * (dyc[i] * g[i] - mean_d - xh[i] * mean_dx);
                    }
                }
                (dgamma, dbeta)
            })
            .collect();
        let (dgamma, dbeta) = (dgamma.as_mut_slice(), dbeta.as_mut_slice());
        for (pg, pb) in partials {
            dgamma.iter_mut().zip(&pg).for_each(|(a, v)| *a += v);
            dbeta.iter_mut().zip(&pb).for_each(|(a, v)| *a += v);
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

impl Params for LayerNorm {
    fn params(&self) -> Vec<&Param> {
        LayerNorm::params(self).into()
    }

    fn params_mut(&mut self) -> Vec<&mut Param> {
        LayerNorm::params_mut(self).into()
    }
}
