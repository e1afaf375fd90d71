//! The policy stage's baseline objectives, trained from the same data, critic and network as
//! SRPO so a table can say what the score regularisation adds:
//! - behaviour cloning (BC): mean over the batch of ‖π(s) − a‖²;
//! - IQL's advantage-weighted regression (AWR), as upstream's `SRPO_IQL.update_iql` trains it
//!   next to its critic: the same error weighted per sample by min(exp(T·(Q̄(s, a) − V(s))), 100),
//!   Q̄ the minimum of the target heads, T = 3 (10 on AntMaze).
//!
//! Both are summed over action dimensions, as upstream's AWR loss is.

use srpo_nn::nets::{IqlCritic, Mlp};
use srpo_nn::tensor::{Mat, vstack};

/// AWR's advantage weighting.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AwrConfig {
    /// T in exp(T·advantage).
    pub temperature: f32,
    /// The largest weight (upstream clamps at 100).
    pub max_weight: f32,
}

impl AwrConfig {
    /// Upstream's: T = 10 on AntMaze, 3 elsewhere; weights clamped at 100.
    pub fn upstream(antmaze: bool) -> Self {
        AwrConfig {
            temperature: if antmaze { 10.0 } else { 3.0 },
            max_weight: 100.0,
        }
    }

    /// min(exp(T·adv), max) per sample.
    pub fn weights(&self, advantage: &[f32]) -> Vec<f32> {
        advantage
            .iter()
            .map(|&u| (self.temperature * u).exp().min(self.max_weight))
            .collect()
    }
}

/// Q̄(s, a) − V(s) per sample, Q̄ the minimum of the critic's target heads (the advantage
/// IQL's V is fitted to), for data pairs `s [S, B]`, `a [A, B]`.
pub fn advantages(critic: &IqlCritic, s: &Mat, a: &Mat) -> Vec<f32> {
    let q = critic.q_target.min(&vstack(&[a, s]));
    let v = critic.v.forward(s);
    q.iter().zip(v.iter()).map(|(q, v)| q - v).collect()
}

/// The weighted regression loss mean_b w_b ‖π(s_b) − a_b‖² (w = 1 for BC when `w` is `None`),
/// back-propagated into the policy's parameter gradients. Returns the loss and the policy's
/// actions `[A, B]`.
pub fn regression_grad(policy: &mut Mlp, s: &Mat, a: &Mat, w: Option<&[f32]>) -> (f32, Mat) {
    let tape = policy.forward_tape(s.clone());
    let b = s.ncols();
    let mut dy = &tape.output - a;
    let mut loss = 0.0f64;
    for (j, mut col) in dy.column_iter_mut().enumerate() {
        let wj = w.map_or(1.0, |w| w[j]);
        loss += f64::from(wj) * col.iter().map(|d| f64::from(d * d)).sum::<f64>();
        col *= 2.0 * wj / b as f32;
    }
    policy.backward(&tape, &dy, false);
    ((loss / b as f64) as f32, tape.output)
}

#[cfg(test)]
mod tests {
    use super::*;
    use srpo_model_format::{Activation, CriticSpec};
    use srpo_nn::layers::Param;
    use srpo_nn::optim::Adam;
    use srpo_nn::rng::Rng;

    fn randn(rows: usize, cols: usize, rng: &mut Rng) -> Mat {
        Mat::from_fn(rows, cols, |_, _| rng.normal())
    }

    fn policy(dims: &[usize], rng: &mut Rng) -> Mlp {
        Mlp::init(dims, Activation::Relu, Activation::Tanh, rng)
    }

    /// The loss alone, in f64, for central differences.
    fn loss(policy: &Mlp, s: &Mat, a: &Mat, w: Option<&[f32]>) -> f64 {
        let out = policy.forward(s);
        let b = s.ncols();
        (0..b)
            .map(|j| {
                let wj = f64::from(w.map_or(1.0, |w| w[j]));
                wj * (0..a.nrows())
                    .map(|i| f64::from(out[(i, j)] - a[(i, j)]).powi(2))
                    .sum::<f64>()
            })
            .sum::<f64>()
            / b as f64
    }

    #[test]
    fn bc_and_awr_gradients_match_finite_differences() {
        let mut rng = Rng::new(11);
        let (s_dim, a_dim, b) = (4, 3, 24);
        let net = policy(&[s_dim, 16, 16, a_dim], &mut rng);
        let s = randn(s_dim, b, &mut rng);
        let a = Mat::from_fn(a_dim, b, |_, _| rng.uniform() * 2.0 - 1.0);
        let w: Vec<f32> = (0..b).map(|_| rng.uniform() * 5.0).collect();
        for w in [None, Some(w.as_slice())] {
            let mut analytic = net.clone();
            let (l, _) = regression_grad(&mut analytic, &s, &a, w);
            assert!((f64::from(l) - loss(&net, &s, &a, w)).abs() < 1e-4);
            // small: a ReLU unit whose pre-activation is within h of 0 has no derivative there
            let h = 1e-3f32;
            let grads: Vec<Mat> = analytic.params().iter().map(|p| p.grad.clone()).collect();
            let nudge = |p: &mut Mlp, k: usize, i: usize, d: f32| {
                let mut params: Vec<&mut Param> = p.params_mut();
                params[k].value[i] += d;
            };
            for (k, g) in grads.iter().enumerate() {
                for i in (0..g.len()).step_by((g.len() / 7).max(1)) {
                    let (mut up, mut down) = (net.clone(), net.clone());
                    nudge(&mut up, k, i, h);
                    nudge(&mut down, k, i, -h);
                    let fd = (loss(&up, &s, &a, w) - loss(&down, &s, &a, w)) / (2.0 * f64::from(h));
                    let an = f64::from(g[i]);
                    assert!(
                        (fd - an).abs() <= 2e-2 * fd.abs().max(an.abs()) + 2e-3,
                        "weights {}: param {k}[{i}] fd {fd} backward {an}",
                        w.is_some()
                    );
                }
            }
        }
    }

    #[test]
    fn awr_weights_are_clamped_exponentials_of_the_target_advantage() {
        let cfg = AwrConfig::upstream(false);
        let w = cfg.weights(&[0.0, 0.5, -1.0, 2.0]);
        assert_eq!(w[0], 1.0);
        assert!((w[1] - 1.5f32.exp()).abs() < 1e-5);
        assert!((w[2] - (-3.0f32).exp()).abs() < 1e-7);
        assert_eq!(w[3], 100.0, "exp(6) is clamped");
        assert_eq!(AwrConfig::upstream(true).temperature, 10.0);

        let mut rng = Rng::new(5);
        let spec = CriticSpec {
            hidden: 8,
            layers: 2,
        };
        let mut critic = IqlCritic::init(spec, 3, 2, &mut rng);
        critic.q_target.q2 = IqlCritic::init(spec, 3, 2, &mut rng).q.q2;
        let (s, a) = (randn(3, 10, &mut rng), randn(2, 10, &mut rng));
        let (q1, q2) = critic.q_target.both(&vstack(&[&a, &s]));
        let v = critic.v.forward(&s);
        for (j, adv) in advantages(&critic, &s, &a).into_iter().enumerate() {
            assert_eq!(adv, q1[(0, j)].min(q2[(0, j)]) - v[(0, j)]);
        }
    }

    /// One state, two equally frequent actions ±0.5 whose advantages are ±1: BC settles on
    /// their mean, AWR on the weighted mean Σ w a / Σ w = 0.5·tanh(T).
    #[test]
    fn bc_averages_the_modes_and_awr_leans_to_the_better_one() {
        let mut rng = Rng::new(2);
        let b = 64;
        let s = Mat::from_element(1, b, 1.0);
        let a = Mat::from_fn(1, b, |_, j| if j % 2 == 0 { 0.5 } else { -0.5 });
        let adv: Vec<f32> = (0..b)
            .map(|j| if j % 2 == 0 { 1.0 } else { -1.0 })
            .collect();
        let cfg = AwrConfig {
            temperature: 1.0,
            max_weight: 100.0,
        };
        let awr = cfg.weights(&adv);
        for (w, want) in [(None, 0.0), (Some(awr.as_slice()), 0.5 * 1.0f32.tanh())] {
            let mut net = policy(&[1, 8, 1], &mut rng);
            let mut opt = Adam::new(&net.params(), 0.0);
            for _ in 0..1500 {
                regression_grad(&mut net, &s, &a, w);
                opt.step(net.params_mut(), 3e-3);
            }
            let got = net.forward(&s)[(0, 0)];
            assert!(
                (got - want).abs() < 0.01,
                "weighted {}: {got}, fixed point {want}",
                w.is_some()
            );
        }
    }
}
