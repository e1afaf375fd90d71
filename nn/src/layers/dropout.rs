//! Inverted dropout: in training each element is zeroed with probability p and the survivors
//! are scaled by 1/(1 − p); in evaluation it is the identity.

use rayon::prelude::*;

use crate::rng::Rng;
use crate::tensor::{Mat, col_blocks, col_blocks_mut, min_blocks};

/// Dropout with drop probability `p`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dropout {
    /// Probability of zeroing an element.
    pub p: f32,
}

impl Dropout {
    /// Draws a mask (0 or 1/(1 − p) per element) and applies it; returns output and mask.
    /// Each block of samples draws from its own stream, seeded by one draw from `rng`, so the
    /// mask is the same whether the blocks run on one thread or several.
    pub fn forward_train(&self, x: &Mat, rng: &mut Rng) -> (Mat, Mat) {
        self.forward_seeded(x, rng.next_u64(), 0)
    }

    /// [`Dropout::forward_train`] with its seed drawn already, for the columns of a batch that
    /// start at block `first_block` (of [`crate::tensor::BLOCK_COLS`] samples): a part of a
    /// batch gets the same mask columns as the whole batch.
    pub fn forward_seeded(&self, x: &Mat, seed: u64, first_block: usize) -> (Mat, Mat) {
        let (rows, cols) = x.shape();
        let (p, keep) = (self.p, 1.0 / (1.0 - self.p));
        let mut mask = Mat::zeros(rows, cols);
        let mut y = Mat::zeros(rows, cols);
        col_blocks(x)
            .zip(col_blocks_mut(&mut mask))
            .zip(col_blocks_mut(&mut y))
            .enumerate()
            // a draw per value costs several times a plain pass's work: every block is worth a
            // task (the mask is the same however the blocks are shared out)
            .with_min_len(1)
            .for_each(|(i, ((xb, mb), yb))| {
                let mut r = Rng::new(seed.wrapping_add((first_block + i) as u64));
                for ((m, y), x) in mb.iter_mut().zip(yb).zip(xb) {
                    *m = if r.uniform() < p { 0.0 } else { keep };
                    *y = x * *m;
                }
            });
        (y, mask)
    }

    /// `dx = dy ⊙ mask`, in `dy`'s buffer.
    pub fn backward(mask: &Mat, mut dy: Mat) -> Mat {
        col_blocks_mut(&mut dy)
            .zip(col_blocks(mask))
            .with_min_len(min_blocks(mask.nrows()))
            .for_each(|(d, m)| d.iter_mut().zip(m).for_each(|(d, m)| *d *= m));
        dy
    }
}
