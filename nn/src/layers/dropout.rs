//! Inverted dropout: in training each element is zeroed with probability p and the survivors
//! are scaled by 1/(1 − p); in evaluation it is the identity.

use crate::rng::Rng;
use crate::tensor::Mat;

/// Dropout with drop probability `p`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dropout {
    /// Probability of zeroing an element.
    pub p: f32,
}

impl Dropout {
    /// Draws a mask (0 or 1/(1 − p) per element) and applies it; returns output and mask.
    pub fn forward_train(&self, x: &Mat, rng: &mut Rng) -> (Mat, Mat) {
        let keep = 1.0 / (1.0 - self.p);
        let mask = Mat::from_fn(x.nrows(), x.ncols(), |_, _| {
            if rng.uniform() < self.p { 0.0 } else { keep }
        });
        (x.component_mul(&mask), mask)
    }

    /// `dx = dy ⊙ mask`.
    pub fn backward(mask: &Mat, dy: &Mat) -> Mat {
        dy.component_mul(mask)
    }
}
