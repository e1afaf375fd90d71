//! Gaussian Fourier time features: `[sin(2π t W), cos(2π t W)]` with a fixed random `W`.

use srpo_infer::ops::{fourier_into, fourier_phase};

use crate::rng::Rng;
use crate::tensor::Mat;

/// SRPO's `GaussianFourierProjection`: `W ~ 30·N(0, 1)`, drawn once and stored with the
/// model (it is never trained, and must be loaded rather than re-drawn).
#[derive(Debug, Clone, PartialEq)]
pub struct GaussianFourier {
    /// The frequencies.
    pub w: Vec<f32>,
}

impl GaussianFourier {
    /// Draws `n` frequencies with the given scale (SRPO: 30).
    pub fn init(n: usize, scale: f32, rng: &mut Rng) -> Self {
        GaussianFourier {
            w: (0..n).map(|_| rng.normal() * scale).collect(),
        }
    }

    /// `[2n, batch]` features for times `t` (sin rows first, then cos rows).
    pub fn forward(&self, t: &[f32]) -> Mat {
        let mut out = Mat::zeros(2 * self.w.len(), t.len());
        for (&tj, mut col) in t.iter().zip(out.column_iter_mut()) {
            self.forward_into(tj, col.as_mut_slice());
        }
        out
    }

    /// The `2n` features of one time into `out` (sin first, then cos).
    pub fn forward_into(&self, t: f32, out: &mut [f32]) {
        fourier_into(&self.w, t, out);
    }

    /// d loss / d t for each time, given d loss / d features.
    pub fn backward(&self, t: &[f32], dy: &Mat) -> Vec<f32> {
        let n = self.w.len();
        t.iter()
            .enumerate()
            .map(|(j, &tj)| {
                let col = dy.column(j);
                self.w
                    .iter()
                    .enumerate()
                    .map(|(i, &w)| {
                        let u = fourier_phase(tj, w);
                        let du_dt = w * 2.0 * std::f32::consts::PI;
                        du_dt * (col[i] * u.cos() - col[n + i] * u.sin())
                    })
                    .sum()
            })
            .collect()
    }
}
