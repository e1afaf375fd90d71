//! Stage 2: the IQL critic (§5), in upstream's order per step: V on the expectile of
//! min(target Q) − V, then twin Q on r + (1 − d)γV(s') with V(s') from before the V step, then
//! the Polyak target.

use srpo_model_format::CriticSpec;
use srpo_nn::nets::{IqlCritic, Mlp};
use srpo_nn::optim::Adam;
use srpo_nn::rng::Rng;
use srpo_nn::tensor::{Mat, vstack};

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
    let tape = v.forward_tape(s.clone());
    let b = s.ncols() as f32;
    let mut loss = 0.0f64;
    let grad = Mat::from_fn(1, s.ncols(), |_, j| {
        let u = target[(0, j)] - tape.output[(0, j)];
        let w = if u < 0.0 { 1.0 - tau } else { tau };
        loss += f64::from(w * u * u);
        // d/dV of w u² is −2 w u
        -2.0 * w * u / b
    });
    v.backward(&tape, &grad, false);
    (loss / f64::from(b)) as f32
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
        let input = vstack(&[&batch.a, &batch.s]);
        let (v_next, q_bar) = rayon::join(
            || self.critic.v.forward(&batch.s_next),
            || self.critic.q_target.min(&input),
        );
        let y = q_targets(&batch.r, &batch.d, &v_next, c.discount);
        let IqlCritic { q, v, .. } = &mut self.critic;
        let (v_loss, (l1, l2)) = rayon::join(
            || expectile_grad(v, &batch.s, &q_bar, c.tau),
            || {
                rayon::join(
                    || mse_grad(&mut q.q1, &input, &y),
                    || mse_grad(&mut q.q2, &input, &y),
                )
            },
        );
        let (opt_v, opt_q) = (&mut self.opt_v, &mut self.opt_q);
        rayon::join(
            || opt_v.step(v.params_mut(), c.lr),
            || opt_q.step(q.params_mut(), c.lr),
        );
        self.critic.update_target(c.target_rate);
        IqlLosses {
            v_loss,
            q_loss: (l1 + l2) / 2.0,
        }
    }
}
