//! Stage 1: the diffusion behaviour model, ε-prediction on the VP-SDE (§4).
//!
//! Per step: t ~ U[1e-3, 1), z ~ N(0, I), x_t = α_t a + σ_t z, loss = mean over the batch of
//! ‖ε_ψ(x_t, t, s) − z‖² (summed over action dims, as upstream), AdamW(3e-4, wd 0.01), dropout
//! on. Optionally an exponential moving average of the weights ([`Ema`]) is what the stage
//! publishes (`srpo-train --behavior-ema`); upstream publishes the last iterate.

use srpo_model_format::BehaviorSpec;
use srpo_nn::nets::ScoreNet;
use srpo_nn::optim::Adam;
use srpo_nn::rng::Rng;
use srpo_nn::tensor::Mat;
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

/// The ε-MSE loss for fixed `t` and `z`; with `train` (dropout masks) it also accumulates the
/// network's gradients.
pub fn loss(
    net: &mut ScoreNet,
    s: &Mat,
    a: &Mat,
    t: &[f32],
    z: &Mat,
    train: Option<&mut Rng>,
) -> f32 {
    let vp = VpSchedule::default();
    let x_t = diffuse(&vp, a, t, z);
    let training = train.is_some();
    let tape = net.forward_tape(&x_t, t, s, train);
    let diff = &tape.output - z;
    let b = s.ncols() as f32;
    let loss = diff
        .iter()
        .map(|d| f64::from(*d) * f64::from(*d))
        .sum::<f64>()
        / f64::from(b);
    if training {
        net.backward(&tape, &(diff * (2.0 / b)));
    }
    loss as f32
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
        let l = loss(&mut self.net, &batch.s, &batch.a, &t, &z, Some(rng));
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
