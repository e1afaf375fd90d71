//! Upstream's batch sampler (§4): a random permutation of the dataset, read in contiguous
//! batches; when the next batch would run past the end the permutation is redrawn and the tail
//! is dropped. Without replacement within a pass, the same in every stage.

use srpo_nn::rng::Rng;

/// Index batches over `n` samples.
#[derive(Debug, Clone, PartialEq)]
pub struct Sampler {
    perm: Vec<u32>,
    pos: usize,
    batch: usize,
}

impl Sampler {
    /// A sampler over `n` samples with batches of `batch` (clamped to `n`).
    pub fn new(n: usize, batch: usize, rng: &mut Rng) -> Self {
        let mut perm: Vec<u32> = (0..n as u32).collect();
        rng.shuffle(&mut perm);
        Sampler {
            perm,
            pos: 0,
            batch: batch.clamp(1, n.max(1)),
        }
    }

    /// The batch size.
    pub fn batch(&self) -> usize {
        self.batch
    }

    /// The next batch of indices.
    pub fn next_batch(&mut self, rng: &mut Rng) -> &[u32] {
        if self.pos + self.batch > self.perm.len() {
            rng.shuffle(&mut self.perm);
            self.pos = 0;
        }
        let out = &self.perm[self.pos..self.pos + self.batch];
        self.pos += self.batch;
        out
    }

    /// Position and permutation, for a checkpoint.
    pub fn state(&self) -> (usize, &[u32]) {
        (self.pos, &self.perm)
    }

    /// Restores [`Sampler::state`]; `None` if it does not fit `n` samples.
    pub fn restore(pos: usize, perm: Vec<u32>, batch: usize) -> Option<Self> {
        let n = perm.len();
        let valid = pos <= n && perm.iter().all(|i| (*i as usize) < n);
        valid.then(|| Sampler {
            perm,
            pos,
            batch: batch.clamp(1, n.max(1)),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_pass_is_without_replacement_and_drops_the_tail() {
        let mut rng = Rng::new(1);
        let mut s = Sampler::new(10, 4, &mut rng);
        let a: Vec<u32> = s.next_batch(&mut rng).to_vec();
        let b: Vec<u32> = s.next_batch(&mut rng).to_vec();
        let mut seen: Vec<u32> = a.iter().chain(&b).copied().collect();
        seen.sort_unstable();
        seen.dedup();
        assert_eq!(seen.len(), 8, "no repeats within a pass");
        // the third batch would overrun (8 + 4 > 10): reshuffle, start over
        let _ = s.next_batch(&mut rng);
        assert_eq!(s.state().0, 4);
    }
}
