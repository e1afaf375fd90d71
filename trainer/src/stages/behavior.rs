//! Stage 1: the diffusion behaviour model, ε-prediction on the VP-SDE (§4).
//!
//! Per step: t ~ U[1e-3, 1), z ~ N(0, I), x_t = α_t a + σ_t z, loss = mean over the batch of
//! ‖ε_ψ(x_t, t, s) − z‖² (summed over action dims, as upstream), AdamW(3e-4, wd 0.01), dropout
//! on.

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

/// The behaviour model being trained and its optimiser.
#[derive(Debug, Clone)]
pub struct BehaviorStage {
    /// The network.
    pub net: ScoreNet,
    /// AdamW.
    pub opt: Adam,
    /// Learning rate.
    pub lr: f32,
}

impl BehaviorStage {
    /// A fresh PyTorch-initialised model.
    pub fn new(spec: BehaviorSpec, obs_dim: usize, act_dim: usize, lr: f32, rng: &mut Rng) -> Self {
        let net = ScoreNet::init(spec, obs_dim, act_dim, rng);
        Self::resume(net, lr)
    }

    /// Continues from an existing network (fresh optimiser state).
    pub fn resume(net: ScoreNet, lr: f32) -> Self {
        let opt = Adam::new(&net.params(), 0.01);
        BehaviorStage { net, opt, lr }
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
        l
    }
}
