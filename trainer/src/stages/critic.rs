//! Stage 2: the IQL critic (§5), in upstream's order per step: V on the expectile of
//! min(target Q) − V, then twin Q on r + (1 − d)γV(s') with V(s') from before the V step, then
//! the Polyak target.

use srpo_model_format::CriticSpec;
use srpo_nn::layers::{Grads, in_two_parts, with_own_grads};
use srpo_nn::nets::{IqlCritic, Mlp};
use srpo_nn::optim::Adam;
use srpo_nn::rng::Rng;
use srpo_nn::tensor::{Mat, half_cut, hcat, split_cols, vstack};

use super::Batch;

/// IQL's hyperparameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IqlConfig {
    /// Expectile τ (0.7 locomotion, 0.9 AntMaze).
    pub tau: f32,
    /// Discount γ.
    pub discount: f32,
    /// Polyak rate of the target.
    pub target_rate: f32,
    /// Adam learning rate for Q and V.
    pub lr: f32,
}

impl Default for IqlConfig {
    fn default() -> Self {
        IqlConfig {
            tau: 0.7,
            discount: 0.99,
            target_rate: 0.005,
            lr: 3e-4,
        }
    }
}

/// Both losses of one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IqlLosses {
    /// Expectile loss of V.
    pub v_loss: f32,
    /// ½ (MSE(q1) + MSE(q2)).
    pub q_loss: f32,
}

/// The V loss mean(|τ − 𝟙(u < 0)| u²), u = min(target Q)(s, a) − V(s); accumulates V's
/// gradients.
pub fn v_loss(critic: &mut IqlCritic, s: &Mat, a: &Mat, tau: f32) -> f32 {
    let q_bar = critic.q_target.min(&vstack(&[a, s]));
    expectile_grad(&mut critic.v, s, &q_bar, tau)
}

/// Expectile regression of `v(s)` on `target`; accumulates `v`'s gradients, returns the loss.
fn expectile_grad(v: &mut Mlp, s: &Mat, target: &Mat, tau: f32) -> f32 {
    let sum = with_own_grads(v, |v, grads| {
        expectile_sum(v, grads, s, target, tau, s.ncols())
    });
    (sum / s.ncols() as f64) as f32
}

/// The part of a batch of `batch` samples that `s` holds: accumulates its share of the mean
/// expectile loss's gradient into `grads` (shaped like `v`'s), returns the loss summed over
/// `s` (not averaged).
fn expectile_sum(v: &Mlp, grads: &mut Grads, s: &Mat, target: &Mat, tau: f32, batch: usize) -> f64 {
    let tape = v.forward_tape(s.clone());
    let b = batch as f32;
    let mut loss = 0.0f64;
    let grad = Mat::from_fn(1, s.ncols(), |_, j| {
        let u = target[(0, j)] - tape.output[(0, j)];
        let w = if u < 0.0 { 1.0 - tau } else { tau };
        loss += f64::from(w * u * u);
        // d/dV of w u² is −2 w u
        -2.0 * w * u / b
    });
    v.backward_into(&tape, &grad, false, grads);
    loss
}

/// The targets r + (1 − d) γ v_next.
pub fn q_targets(r: &Mat, d: &Mat, v_next: &Mat, discount: f32) -> Mat {
    Mat::from_fn(1, r.ncols(), |_, j| {
        r[(0, j)] + (1.0 - d[(0, j)]) * discount * v_next[(0, j)]
    })
}

/// The Q loss ½(MSE(q1(s,a), y) + MSE(q2(s,a), y)); accumulates both heads' gradients.
pub fn q_loss(critic: &mut IqlCritic, s: &Mat, a: &Mat, y: &Mat) -> f32 {
    let input = vstack(&[a, s]);
    (mse_grad(&mut critic.q.q1, &input, y) + mse_grad(&mut critic.q.q2, &input, y)) / 2.0
}

/// MSE(q(input), y); accumulates the gradient of half of it (each head's share of the Q loss).
fn mse_grad(q: &mut Mlp, input: &Mat, y: &Mat) -> f32 {
    let b = input.ncols() as f32;
    let tape = q.forward_tape(input.clone());
    let diff = &tape.output - y;
    let mse = diff
        .iter()
        .map(|v| f64::from(*v) * f64::from(*v))
        .sum::<f64>()
        / f64::from(b);
    // d/dq of ½ · mean(diff²)
    q.backward(&tape, &(diff / b), false);
    mse as f32
}

/// Accumulates V's and both Q heads' gradients for one IQL step (V's on the expectile of the
/// target heads' min, Q's on targets from V(s') as it is), returns the losses.
fn accumulate_grads(critic: &mut IqlCritic, batch: &Batch, c: IqlConfig) -> IqlLosses {
    let input = vstack(&[&batch.a, &batch.s]);
    let n = batch.s.ncols();
    // V is one of three networks: in two halves beside each Q, both threads carry one and a
    // half networks (three whole ones leave one thread idle a third of the time)
    let cut = half_cut(n);
    let IqlCritic { q, q_target, v, .. } = critic;
    // each thread: one target Q and half of V(s')
    let (next_a, next_b) = split_cols(&batch.s_next, cut);
    let ((q1_bar, v_next_a), (q2_bar, v_next_b)) = rayon::join(
        || rayon::join(|| q_target.q1.forward(&input), || v.forward(&next_a)),
        || rayon::join(|| q_target.q2.forward(&input), || v.forward(&next_b)),
    );
    let q_bar = q1_bar.zip_map(&q2_bar, f32::min);
    let v_next = hcat(&v_next_a, &v_next_b);
    let y = q_targets(&batch.r, &batch.d, &v_next, c.discount);
    // each thread: one Q and V's gradient on half of the batch (both halves on V's weights)
    let (s_a, s_b) = split_cols(&batch.s, cut);
    let (bar_a, bar_b) = split_cols(&q_bar, cut);
    let ((l1, sum_a), (l2, sum_b)) = in_two_parts(v, &mut None, |v, own, spare| {
        rayon::join(
            || {
                rayon::join(
                    || mse_grad(&mut q.q1, &input, &y),
                    || expectile_sum(v, own, &s_a, &bar_a, c.tau, n),
                )
            },
            || {
                rayon::join(
                    || mse_grad(&mut q.q2, &input, &y),
                    || expectile_sum(v, spare, &s_b, &bar_b, c.tau, n),
                )
            },
        )
    });
    let v_loss = ((sum_a + sum_b) / n as f64) as f32;
    IqlLosses {
        v_loss,
        q_loss: (l1 + l2) / 2.0,
    }
}

/// The critic being trained and its two optimisers.
#[derive(Debug, Clone)]
pub struct CriticStage {
    /// Q, target and V.
    pub critic: IqlCritic,
    /// Adam for the twin Q.
    pub opt_q: Adam,
    /// Adam for V.
    pub opt_v: Adam,
    /// Hyperparameters.
    pub config: IqlConfig,
}

impl CriticStage {
    /// A fresh PyTorch-initialised critic.
    pub fn new(
        spec: CriticSpec,
        obs_dim: usize,
        act_dim: usize,
        config: IqlConfig,
        rng: &mut Rng,
    ) -> Self {
        Self::resume(IqlCritic::init(spec, obs_dim, act_dim, rng), config)
    }

    /// Continues from an existing critic (fresh optimiser state).
    pub fn resume(critic: IqlCritic, config: IqlConfig) -> Self {
        CriticStage {
            opt_q: Adam::new(&critic.q.params(), 0.0),
            opt_v: Adam::new(&critic.v.params(), 0.0),
            critic,
            config,
        }
    }

    /// One IQL step, equal to upstream's sequence (V step, then Q step on targets from the V of
    /// before the V step, then the target): the V and Q gradients depend only on the networks
    /// as they were at the start of the step, so they are computed side by side.
    pub fn step(&mut self, batch: &Batch) -> IqlLosses {
        let c = self.config;
        let losses = accumulate_grads(&mut self.critic, batch, c);
        let IqlCritic { q, v, .. } = &mut self.critic;
        let (opt_v, opt_q) = (&mut self.opt_v, &mut self.opt_q);
        rayon::join(
            || opt_v.step(v.params_mut(), c.lr),
            || opt_q.step(q.params_mut(), c.lr),
        );
        self.critic.update_target(c.target_rate);
        losses
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The step's gradients (V in two halves beside each Q) against upstream's order written
    /// out on the whole batch: same losses, same gradients, to f32 rounding.
    #[test]
    fn gradients_on_halves_equal_the_whole_batch_gradients() {
        let spec = CriticSpec {
            hidden: 32,
            layers: 2,
        };
        assert_eq!(half_cut(200), 128);
        assert_eq!(half_cut(64), 64, "too small to cut");
        // 200 samples: cut at 128, an uneven split; 10: not cut
        for n in [200, 10] {
            let mut rng = Rng::new(5);
            let batch = Batch::random((3, 2), n, &mut rng);
            let c = IqlConfig::default();
            let mut got = IqlCritic::init(spec, 3, 2, &mut rng);
            // the target starts as a copy of Q: make the heads differ so that the min matters
            got.q_target.q2 = IqlCritic::init(spec, 3, 2, &mut rng).q.q2;
            let mut want = got.clone();

            let v_next = want.v.forward(&batch.s_next);
            let v_loss = v_loss(&mut want, &batch.s, &batch.a, c.tau);
            let y = q_targets(&batch.r, &batch.d, &v_next, c.discount);
            let q_loss = q_loss(&mut want, &batch.s, &batch.a, &y);
            let losses = accumulate_grads(&mut got, &batch, c);

            let close = |x: f32, y: f32| (x - y).abs() <= 1e-5 * y.abs();
            assert!(
                close(losses.v_loss, v_loss),
                "{n}: {} vs {v_loss}",
                losses.v_loss
            );
            assert!(
                close(losses.q_loss, q_loss),
                "{n}: {} vs {q_loss}",
                losses.q_loss
            );
            let grads = |c: &IqlCritic| {
                let mut p = c.q.params();
                p.extend(c.v.params());
                p.iter().map(|p| p.grad.clone()).collect::<Vec<_>>()
            };
            for (i, (g, w)) in grads(&got).iter().zip(&grads(&want)).enumerate() {
                assert!(w.norm() > 0.0, "{n}: tensor {i} has no gradient");
                let err = (g - w).norm();
                assert!(
                    err <= 1e-5 * w.norm(),
                    "{n}: tensor {i}: error {err} of {}",
                    w.norm()
                );
            }
        }
    }
}
