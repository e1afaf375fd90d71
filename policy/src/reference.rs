//! A straightforward nalgebra forward pass: the readable definition the kernels are tested
//! against, and a baseline in the benchmarks.

use nalgebra::{DMatrix, DVector};
use srpo_model_format::PolicyWeights;

/// The policy as nalgebra matrices with preallocated activations (`gemv` into buffers).
#[derive(Debug, Clone)]
pub struct ReferencePolicy {
    weights: Vec<DMatrix<f32>>,
    biases: Vec<DVector<f32>>,
    buffers: Vec<DVector<f32>>,
    source: PolicyWeights,
}

impl ReferencePolicy {
    /// Copies the weights into nalgebra matrices.
    pub fn new(w: &PolicyWeights) -> Self {
        let weights = w
            .layers()
            .iter()
            .map(|l| DMatrix::from_row_slice(l.out_dim, l.in_dim, &l.weight))
            .collect();
        let biases = w
            .layers()
            .iter()
            .map(|l| DVector::from_column_slice(&l.bias))
            .collect();
        let mut buffers = vec![DVector::zeros(w.obs_dim())];
        buffers.extend(w.layers().iter().map(|l| DVector::zeros(l.out_dim)));
        ReferencePolicy {
            weights,
            biases,
            buffers,
            source: w.clone(),
        }
    }

    /// One forward pass; `obs.len()` must be the observation width, `out.len()` the action
    /// width (checked with assertions: this is test and benchmark code).
    pub fn act(&mut self, obs: &[f32], out: &mut [f32]) {
        assert_eq!(obs.len(), self.source.obs_dim(), "observation width");
        assert_eq!(out.len(), self.source.act_dim(), "action width");
        let x = &mut self.buffers[0];
        x.copy_from_slice(obs);
        if let Some(n) = self.source.obs_norm() {
            for ((v, m), s) in x.iter_mut().zip(&n.mean).zip(&n.std) {
                *v = (*v - m) / s;
            }
        }
        let last = self.weights.len() - 1;
        for i in 0..self.weights.len() {
            let (done, rest) = self.buffers.split_at_mut(i + 1);
            let (input, output) = (&done[i], &mut rest[0]);
            output.copy_from(&self.biases[i]);
            output.gemv(1.0, &self.weights[i], input, 1.0);
            let act = if i == last {
                self.source.output_activation()
            } else {
                self.source.activation()
            };
            output.apply(|v| *v = act.apply(*v));
        }
        out.copy_from_slice(self.buffers[last + 1].as_slice());
    }
}

/// One allocating forward pass through [`ReferencePolicy`].
pub fn forward(w: &PolicyWeights, obs: &[f32]) -> Vec<f32> {
    let mut out = vec![0.0; w.act_dim()];
    ReferencePolicy::new(w).act(obs, &mut out);
    out
}
