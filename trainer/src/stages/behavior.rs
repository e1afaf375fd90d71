//! Stage 1: the diffusion behaviour model, ε-prediction on the VP-SDE (§4).
//!
//! Per step: t ~ U[1e-3, 1), z ~ N(0, I), x_t = α_t a + σ_t z, loss = mean over the batch of
//! ‖ε_ψ(x_t, t, s) − z‖² (summed over action dims, as upstream), AdamW(3e-4, wd 0.01), dropout
//! on. Optionally an exponential moving average of the weights ([`Ema`]) is what the stage
//! publishes (`srpo-train --behavior-ema`); upstream publishes the last iterate.

use srpo_model_format::BehaviorSpec;
use srpo_nn::layers::{Grads, in_two_parts, with_own_grads};
use srpo_nn::nets::{Masks, ScoreNet};
use srpo_nn::optim::Adam;
use srpo_nn::rng::Rng;
use srpo_nn::tensor::{Mat, half_cut, on_this_thread, split_cols};
use srpo_nn::vp::VpSchedule;

use super::Batch;

/// The noised input x_t = α_t a + σ_t z for per-sample times.
pub fn diffuse(vp: &VpSchedule, a: &Mat, t: &[f32], z: &Mat) -> Mat {
    let mut x = a.clone();
    for (j, mut col) in x.column_iter_mut().enumerate() {
        let (al, si) = vp.alpha_sigma_f32(t[j]);
        for (v, zv) in col.iter_mut().zip(z.column(j).iter()) {
            *v = al * *v + si * zv;
        }
    }
    x
}

/// The ε-MSE loss for fixed `t` and `z`, in evaluation mode (no dropout, no gradients).
pub fn loss(net: &ScoreNet, s: &Mat, a: &Mat, t: &[f32], z: &Mat) -> f32 {
    let x_t = diffuse(&VpSchedule::default(), a, t, z);
    let output = net.forward_tape(&x_t, t, s, None).output;
    (squared_sum(&(output - z)) / s.ncols() as f64) as f32
}

/// The training loss for fixed `t` and `z`, dropout masks from `rng`; accumulates `net`'s
/// gradients. A batch of two blocks or more runs as two halves side by side, each with its
/// products on its own thread, both reading `net`'s weights ([`in_two_parts`]: the second
/// half's gradients go to `second`, kept between steps, and are added to `net`'s after).
/// Splitting each product instead leaves the second thread idle through every pass too small
/// to split; and a copy of the weights for the second half would have both threads pack the
/// same values from two places. The masks, and so the result up to the order of the
/// gradients' sums, are the whole batch's.
pub fn train_loss(
    net: &mut ScoreNet,
    second: &mut Option<Grads>,
    batch: (&Mat, &Mat),
    t: &[f32],
    z: &Mat,
    rng: &mut Rng,
) -> f32 {
    let (s, a) = batch;
    let x_t = diffuse(&VpSchedule::default(), a, t, z);
    let seeds = net.draw_masks(rng);
    let n = s.ncols();
    let scale = 2.0 / n as f32;
    // Σ‖ε̂ − z‖² over the samples from `first` on; their share of the mean's gradient into `grads`
    let part =
        |net: &ScoreNet, grads: &mut Grads, (x_t, t, s, z): (&Mat, &[f32], &Mat, &Mat), first| {
            let masks = Masks {
                seeds: &seeds,
                first_sample: first,
            };
            let tape = net.forward_tape_masked(x_t, t, s, Some(masks));
            let diff = &tape.output - z;
            let sum = squared_sum(&diff);
            net.backward_into(&tape, &(diff * scale), grads);
            sum
        };
    let cut = half_cut(n);
    let sum = if cut == n {
        with_own_grads(net, |net, own| part(net, own, (&x_t, t, s, z), 0))
    } else {
        let ((x_a, x_b), (s_a, s_b), (z_a, z_b)) = (
            split_cols(&x_t, cut),
            split_cols(s, cut),
            split_cols(z, cut),
        );
        let (t_a, t_b) = t.split_at(cut);
        let (first, rest) = in_two_parts(net, second, |net, own, spare| {
            rayon::join(
                || on_this_thread(|| part(net, own, (&x_a, t_a, &s_a, &z_a), 0)),
                || on_this_thread(|| part(net, spare, (&x_b, t_b, &s_b, &z_b), cut)),
            )
        });
        first + rest
    };
    (sum / n as f64) as f32
}

/// Σ v² in f64.
fn squared_sum(m: &Mat) -> f64 {
    m.iter().map(|v| f64::from(*v) * f64::from(*v)).sum()
}

/// An exponential moving average of the behaviour model's weights, `ψ̄ ← d_k ψ̄ + (1 − d_k) ψ`
/// after step k, with `d_k = min(decay, (1 + k)/(10 + k))` so that a short run is not
/// dominated by its initial weights. At a constant learning rate the last iterate carries the
/// noise of its last few hundred steps, and the policy stage follows that noise.
#[derive(Debug, Clone)]
pub struct Ema {
    /// The decay the ramp ends at.
    pub decay: f32,
    /// The averaged network (dropout unused: it is only evaluated).
    pub net: ScoreNet,
}

impl Ema {
    /// Folds in `net`'s weights after step `k` (1-based, as [`Adam::step`] counts).
    pub fn update(&mut self, net: &ScoreNet, k: u64) {
        let d = self.decay.min((1.0 + k as f32) / (10.0 + k as f32));
        for (e, p) in self.net.params_mut().into_iter().zip(net.params()) {
            let src = p.value.as_slice();
            for (e, p) in e.value.as_mut_slice().iter_mut().zip(src) {
                *e = d * *e + (1.0 - d) * p;
            }
        }
    }
}

/// The behaviour model being trained and its optimiser.
#[derive(Debug, Clone)]
pub struct BehaviorStage {
    /// The network.
    pub net: ScoreNet,
    /// AdamW.
    pub opt: Adam,
    /// Learning rate.
    pub lr: f32,
    /// The weights' moving average, if the stage publishes one.
    pub ema: Option<Ema>,
    /// The gradients of the second half of every batch ([`train_loss`]; made at the first
    /// batch large enough to cut), kept between steps so that they are not allocated anew
    /// each time.
    second: Option<Grads>,
}

impl BehaviorStage {
    /// A fresh PyTorch-initialised model.
    pub fn new(spec: BehaviorSpec, obs_dim: usize, act_dim: usize, lr: f32, rng: &mut Rng) -> Self {
        let net = ScoreNet::init(spec, obs_dim, act_dim, rng);
        Self::resume(net, lr)
    }

    /// Continues from an existing network (fresh optimiser state, no average).
    pub fn resume(net: ScoreNet, lr: f32) -> Self {
        let opt = Adam::new(&net.params(), 0.01);
        BehaviorStage {
            net,
            opt,
            lr,
            ema: None,
            second: None,
        }
    }

    /// Keeps an average with `decay`, starting from `start` (the current weights if `None`).
    pub fn with_ema(mut self, decay: f32, start: Option<ScoreNet>) -> Self {
        let net = start.unwrap_or_else(|| self.net.clone());
        self.ema = Some(Ema { decay, net });
        self
    }

    /// What the stage publishes: the average if it keeps one, else the last iterate.
    pub fn published(&self) -> &ScoreNet {
        self.ema.as_ref().map_or(&self.net, |e| &e.net)
    }

    /// [`BehaviorStage::published`], taken.
    pub fn into_published(self) -> ScoreNet {
        self.ema.map_or(self.net, |e| e.net)
    }

    /// One AdamW step on `batch`; returns the loss.
    pub fn step(&mut self, batch: &Batch, rng: &mut Rng) -> f32 {
        let n = batch.s.ncols();
        let t: Vec<f32> = (0..n)
            .map(|_| rng.uniform() * (1.0 - 1e-3) + 1e-3)
            .collect();
        let mut z = Mat::zeros(batch.a.nrows(), n);
        rng.fill_normal(z.as_mut_slice());
        let l = train_loss(
            &mut self.net,
            &mut self.second,
            (&batch.s, &batch.a),
            &t,
            &z,
            rng,
        );
        self.opt.step(self.net.params_mut(), self.lr);
        if let Some(e) = &mut self.ema {
            e.update(&self.net, self.opt.step);
        }
        l
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// [`train_loss`] on two halves against the whole batch in one pass: the same loss and
    /// gradients to f32 rounding (so the same dropout masks), also at a second step after the
    /// weights moved (the kept second half's gradients start from zero again), and the same
    /// bits on 1 and 3 threads.
    #[test]
    fn halves_train_like_the_whole_batch() {
        let spec = BehaviorSpec {
            hidden: 16,
            ff: 32,
            blocks: 2,
            cond: 8,
            fourier: 4,
        };
        // 200 samples: cut at 128, an uneven split; 10: not cut
        for n in [200, 10] {
            let mut rng = Rng::new(3);
            let mut got = ScoreNet::init(spec, 3, 2, &mut rng);
            let mut want = got.clone();
            let mut second = None;
            let batch = Batch::random((3, 2), n, &mut rng);
            for step in 0..2 {
                let t: Vec<f32> = (0..n).map(|_| rng.uniform() * 0.99 + 0.01).collect();
                let mut z = Mat::zeros(2, n);
                rng.fill_normal(z.as_mut_slice());
                let mut masks = rng.clone();
                let x_t = diffuse(&VpSchedule::default(), &batch.a, &t, &z);
                let tape = want.forward_tape(&x_t, &t, &batch.s, Some(&mut masks.clone()));
                let diff = &tape.output - &z;
                let whole = (squared_sum(&diff) / n as f64) as f32;
                want.backward(&tape, &(diff * (2.0 / n as f32)));
                let l = train_loss(
                    &mut got,
                    &mut second,
                    (&batch.s, &batch.a),
                    &t,
                    &z,
                    &mut masks,
                );
                assert!(
                    (l - whole).abs() <= 1e-6 * whole,
                    "{n}/{step}: {l} vs {whole}"
                );
                for (i, (g, w)) in got.params().iter().zip(want.params()).enumerate() {
                    assert!(
                        w.grad.norm() > 0.0,
                        "{n}/{step}: tensor {i} has no gradient"
                    );
                    let err = (&g.grad - &w.grad).norm();
                    assert!(
                        err <= 1e-5 * w.grad.norm(),
                        "{n}/{step}: tensor {i}: error {err} of {}",
                        w.grad.norm()
                    );
                }
                // move both networks' weights the same way before the next step
                for net in [&mut got, &mut want] {
                    for p in net.params_mut() {
                        p.value.iter_mut().for_each(|v| *v = 0.9 * *v + 0.01);
                    }
                }
            }
        }
        let bits = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("pool");
            let mut rng = Rng::new(4);
            let mut net = ScoreNet::init(spec, 3, 2, &mut rng);
            let mut second = None;
            let batch = Batch::random((3, 2), 200, &mut rng);
            let t = vec![0.5; 200];
            let z = Mat::from_fn(2, 200, |i, j| (i as f32 - 0.5) * (j as f32 / 100.0 - 1.0));
            let l = pool.install(|| {
                train_loss(
                    &mut net,
                    &mut second,
                    (&batch.s, &batch.a),
                    &t,
                    &z,
                    &mut rng,
                )
            });
            let mut out = vec![l.to_bits()];
            for p in net.params() {
                out.extend(p.grad.iter().map(|v| v.to_bits()));
            }
            out
        };
        assert_eq!(bits(1), bits(3), "the result depends on the thread count");
    }

    #[test]
    fn the_average_ramps_up_to_its_decay() {
        let spec = BehaviorSpec {
            hidden: 4,
            ff: 8,
            blocks: 1,
            cond: 4,
            fourier: 2,
        };
        let mut rng = Rng::new(1);
        let start = ScoreNet::init(spec, 3, 2, &mut rng);
        let mut ema = Ema {
            decay: 0.9,
            net: start.clone(),
        };
        let target = ScoreNet::init(spec, 3, 2, &mut rng);
        // step 1: d = min(0.9, 2/11); the ramp reaches 0.9 at step 80
        ema.update(&target, 1);
        let d1 = 2.0f32 / 11.0;
        for ((e, s), t) in ema
            .net
            .params()
            .iter()
            .zip(start.params())
            .zip(target.params())
        {
            for ((e, s), t) in e.value.iter().zip(s.value.iter()).zip(t.value.iter()) {
                assert!((e - (d1 * s + (1.0 - d1) * t)).abs() <= 1e-6, "{e} {s} {t}");
            }
        }
        // many updates towards a fixed target converge to it; the unused weights stay put
        for k in 2..400 {
            ema.update(&target, k);
        }
        for (e, t) in ema.net.params().iter().zip(target.params()) {
            assert!((&e.value - &t.value).abs().max() < 1e-6);
        }
        assert_eq!(
            ema.net.fourier_features(&[0.3]),
            start.fourier_features(&[0.3])
        );
    }
}
