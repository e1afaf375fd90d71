//! Adam / AdamW exactly as PyTorch computes them, and the cosine learning-rate schedule.

use rayon::prelude::*;

use crate::layers::Param;
use crate::tensor::Mat;

/// Parameter tensors below this many elements are updated on the calling thread.
const PARALLEL_ELEMENTS: usize = 1 << 16;
/// Elements per rayon task in a large tensor's update.
const CHUNK: usize = 1 << 14;

/// Adam (weight_decay 0) or AdamW (decoupled weight decay), PyTorch's update rule:
/// `p ← p(1 − lr·wd)`, `m ← β1 m + (1−β1) g`, `v ← β2 v + (1−β2) g²`,
/// `p ← p − lr/(1−β1ᵗ) · m / (√v/√(1−β2ᵗ) + eps)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Adam {
    /// First-moment decay.
    pub beta1: f32,
    /// Second-moment decay.
    pub beta2: f32,
    /// Added to the denominator.
    pub eps: f32,
    /// Decoupled weight decay (0 for Adam; PyTorch AdamW's default is 0.01).
    pub weight_decay: f32,
    /// Steps taken.
    pub step: u64,
    /// First moments, one per parameter.
    pub m: Vec<Mat>,
    /// Second moments, one per parameter.
    pub v: Vec<Mat>,
}

impl Adam {
    /// Zero moments for the given parameters, PyTorch's default betas and eps.
    pub fn new(params: &[&Param], weight_decay: f32) -> Self {
        let zeros = || {
            params
                .iter()
                .map(|p| Mat::zeros(p.value.nrows(), p.value.ncols()))
                .collect::<Vec<_>>()
        };
        Adam {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay,
            step: 0,
            m: zeros(),
            v: zeros(),
        }
    }

    /// One update of `params` (same order as at construction) with learning rate `lr`, then
    /// their gradients are cleared.
    pub fn step(&mut self, params: Vec<&mut Param>, lr: f32) {
        assert_eq!(params.len(), self.m.len(), "Adam: parameter count changed");
        self.step += 1;
        let t = self.step as i32;
        let bc1 = 1.0 - self.beta1.powi(t);
        let bc2_sqrt = (1.0 - self.beta2.powi(t)).sqrt();
        let step_size = lr / bc1;
        let decay = 1.0 - lr * self.weight_decay;
        let (b1, b2, eps) = (self.beta1, self.beta2, self.eps);
        let update = |x: &mut [f32], g: &mut [f32], m: &mut [f32], v: &mut [f32]| {
            for (((x, g), m), v) in x.iter_mut().zip(g).zip(m).zip(v) {
                if decay != 1.0 {
                    *x *= decay;
                }
                *m = b1 * *m + (1.0 - b1) * *g;
                *v = b2 * *v + (1.0 - b2) * *g * *g;
                *x -= step_size * *m / (v.sqrt() / bc2_sqrt + eps);
                *g = 0.0;
            }
        };
        for ((p, m), v) in params.into_iter().zip(&mut self.m).zip(&mut self.v) {
            let (x, g) = (p.value.as_mut_slice(), p.grad.as_mut_slice());
            let (m, v) = (m.as_mut_slice(), v.as_mut_slice());
            // each element's update is independent: large tensors split over the rayon pool
            if x.len() < PARALLEL_ELEMENTS {
                update(x, g, m, v);
            } else {
                x.par_chunks_mut(CHUNK)
                    .zip(g.par_chunks_mut(CHUNK))
                    .zip(m.par_chunks_mut(CHUNK))
                    .zip(v.par_chunks_mut(CHUNK))
                    .for_each(|(((x, g), m), v)| update(x, g, m, v));
            }
        }
    }
}

/// `lr_k = lr_min + (lr_0 − lr_min)(1 + cos(πk/T))/2` (PyTorch's CosineAnnealingLR in closed
/// form); constant after T.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cosine {
    /// Initial rate.
    pub lr: f64,
    /// Final rate.
    pub lr_min: f64,
    /// Steps to the final rate.
    pub t_max: u64,
}

impl Cosine {
    /// The rate for step `k` (0-based: the first update uses k = 0).
    pub fn at(&self, k: u64) -> f32 {
        let k = k.min(self.t_max) as f64;
        let frac = if self.t_max == 0 {
            1.0
        } else {
            k / self.t_max as f64
        };
        (self.lr_min + (self.lr - self.lr_min) * (1.0 + (std::f64::consts::PI * frac).cos()) / 2.0)
            as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tensor large enough to be split over the pool gets, element for element, the update
    /// a one-element tensor gets on the calling thread (every chunk, the tail included).
    #[test]
    fn a_large_tensor_split_over_the_pool_updates_every_element_alike() {
        let n = PARALLEL_ELEMENTS * 2 + 3;
        let mut big = Param::new(Mat::from_element(n, 1, 0.5));
        let mut one = Param::new(Mat::from_element(1, 1, 0.5));
        let mut opt_big = Adam::new(&[&big], 0.01);
        let mut opt_one = Adam::new(&[&one], 0.01);
        for k in 0..3 {
            big.grad.fill(0.1 * k as f32 - 0.07);
            one.grad.fill(0.1 * k as f32 - 0.07);
            opt_big.step(vec![&mut big], 1e-2);
            opt_one.step(vec![&mut one], 1e-2);
        }
        let want = one.value[0];
        assert_ne!(want, 0.5);
        assert!(big.value.iter().all(|v| *v == want));
        assert!(big.grad.iter().all(|g| *g == 0.0));
        assert!(opt_big.v[0].iter().all(|v| *v == opt_one.v[0][0]));
    }

    /// Adam on one scalar with a constant gradient g has the closed form m̂ = g, v̂ = g², so
    /// every step moves by exactly lr·g/(|g| + eps).
    #[test]
    fn adam_matches_its_closed_form_for_a_constant_gradient() {
        let mut p = Param::new(Mat::from_element(1, 1, 1.0));
        let mut opt = Adam::new(&[&p], 0.0);
        let (g, lr) = (0.5f32, 0.01f32);
        for _ in 0..50 {
            p.grad.fill(g);
            opt.step(vec![&mut p], lr);
        }
        let want = 1.0 - 50.0 * f64::from(lr) * (0.5 / (0.5 + 1e-8));
        assert!(
            (f64::from(p.value[(0, 0)]) - want).abs() < 1e-5,
            "{}",
            p.value[(0, 0)]
        );
        assert!(p.grad[(0, 0)] == 0.0, "gradients are cleared");
    }

    #[test]
    fn adamw_decays_decoupled_from_the_gradient() {
        // zero gradient: Adam's step is 0, only the decay p(1 − lr·wd) acts
        let mut p = Param::new(Mat::from_element(1, 1, 2.0));
        let mut opt = Adam::new(&[&p], 0.01);
        for _ in 0..10 {
            opt.step(vec![&mut p], 3e-4);
        }
        let want = 2.0 * (1.0 - 3e-4f64 * 0.01).powi(10);
        assert!((f64::from(p.value[(0, 0)]) - want).abs() < 1e-6);
    }

    #[test]
    fn adam_first_steps_match_hand_computed_values() {
        // g1 = 1, g2 = −2 on p0 = 0, lr 0.1, PyTorch's update
        let mut p = Param::new(Mat::zeros(1, 1));
        let mut opt = Adam::new(&[&p], 0.0);
        let mut want = 0.0f64;
        let (mut m, mut v) = (0.0f64, 0.0f64);
        for (k, g) in [1.0f64, -2.0, 0.5].into_iter().enumerate() {
            p.grad.fill(g as f32);
            opt.step(vec![&mut p], 0.1);
            let t = (k + 1) as i32;
            m = 0.9 * m + 0.1 * g;
            v = 0.999 * v + 0.001 * g * g;
            want -= 0.1 / (1.0 - 0.9f64.powi(t)) * m
                / (v.sqrt() / (1.0 - 0.999f64.powi(t)).sqrt() + 1e-8);
            assert!((f64::from(p.value[(0, 0)]) - want).abs() < 1e-6, "step {t}");
        }
    }

    #[test]
    fn cosine_matches_the_closed_form() {
        let c = Cosine {
            lr: 3e-4,
            lr_min: 0.0,
            t_max: 1_000_000,
        };
        assert_eq!(c.at(0), 3e-4);
        assert!((c.at(500_000) - 1.5e-4).abs() < 1e-10);
        assert!(c.at(1_000_000).abs() < 1e-12);
        assert!(c.at(2_000_000).abs() < 1e-12);
        let k = 123_456u64;
        let want = 3e-4 * (1.0 + (std::f64::consts::PI * k as f64 / 1e6).cos()) / 2.0;
        assert!((f64::from(c.at(k)) - want).abs() < 1e-10);
    }
}
