//! Stage 3: SRPO policy extraction (§6), the core of the method.
//!
//! Per step, for states s: a = π_θ(s); t ~ U[0.02, 0.98); a_t = α_t a + σ_t z;
//! ε̂ = ε_ψ(a_t, t, s) from the frozen behaviour model in evaluation mode (optionally ε̂ − z,
//! the SDS baseline); g = ∇ₐ ½(Q̄1 + Q̄2)(a, s) (or ∇ₐ min, `--twin min`) from the frozen *target* twin Q (optionally
//! RMS-normalised per sample, forced on for AntMaze upstream); the gradient reaching the
//! policy's output is (w_t ε̂ − β g)/B, back-propagated through tanh and the MLP.
//!
//! The same stage trains the baselines of [`super::baselines`] instead (`--objective`).

use srpo_nn::layers::in_two_parts;
use srpo_nn::nets::{IqlCritic, Mlp, NoisePredictor, ScoreNet};
use srpo_nn::optim::{Adam, Cosine};
use srpo_nn::rng::Rng;
use srpo_nn::tensor::{Mat, half_cut, hcat, split_cols, vstack};
use srpo_nn::vp::VpSchedule;

use super::Batch;
use super::baselines::{AwrConfig, advantages, regression_grad};
use super::behavior::diffuse;
use crate::data::Dataset;

/// The weight ω(t) of the score term (upstream `--WT`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Weighting {
    /// ω = σ_t² (upstream default `VDS`).
    Vds,
    /// ω = 1 (`stable`).
    Stable,
    /// ω = α_t/σ_t (`score`): the small diffusion times dominate, which holds a deterministic
    /// policy to one mode of a multi-modal (e.g. bang-bang) behaviour instead of between modes.
    Score,
}

impl Weighting {
    /// ω for diffusion time t.
    pub fn weight(self, alpha: f32, sigma: f32) -> f32 {
        match self {
            Weighting::Vds => sigma * sigma,
            Weighting::Stable => 1.0,
            Weighting::Score => alpha / sigma,
        }
    }
}

/// How ∇ₐQ combines the critic's twin target heads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Twin {
    /// ½(Q̄1 + Q̄2), upstream's choice.
    Mean,
    /// min(Q̄1, Q̄2) per sample: the pessimistic head's gradient, as IQL's own Q target uses.
    Min,
}

/// How ∇ₐQ is scaled before β multiplies it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum GuidanceNorm {
    /// As the critic gives it: β is in the units of Q, so it depends on the reward scale.
    Off,
    /// Each sample's ∇ₐQ divided by its own RMS (upstream's `--regq`, its AntMaze default):
    /// only the direction is kept.
    Sample,
    /// The batch's ∇ₐQ divided by the batch RMS: β is the critic's push relative to the
    /// unit-variance score term whatever the reward scale, and states where Q is steeper are
    /// still pushed harder.
    Batch,
}

/// What the SRPO gradient depends on besides the networks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SrpoConfig {
    /// Temperature β multiplying ∇ₐQ.
    pub beta: f32,
    /// ω(t).
    pub weighting: Weighting,
    /// Subtract z from ε̂ (the SDS baseline; off in upstream's default).
    pub baseline: bool,
    /// How ∇ₐQ is normalised.
    pub guidance_norm: GuidanceNorm,
    /// How the twin heads combine.
    pub twin: Twin,
}

/// One step's loss and the quantities the parity tests compare.
#[derive(Debug, Clone)]
pub struct SrpoGrad {
    /// mean_b [w_b ⟨ε̂_b, a_b⟩ − β ⟨g_b, a_b⟩].
    pub loss: f32,
    /// The actions `[A, B]` the gradient was taken at.
    pub action: Mat,
    /// ε̂ at the noised action (after the optional baseline).
    pub eps: Mat,
    /// ∇ₐQ (after the optional normalisation).
    pub dq_da: Mat,
    /// ω per sample.
    pub w: Vec<f32>,
    /// Per-sample action-space gradient w ε̂ − β g (not divided by B).
    pub action_grad: Mat,
    /// Mean Q over the batch (for logging).
    pub q_mean: f32,
    /// RMS of ∇ₐQ over the batch before any normalisation: how hard the critic pushes, in
    /// the units β multiplies (for logging).
    pub dq_rms: f32,
    /// The behaviour model's ε-loss Σₐ(ε̂ − z)² at the actions (before the baseline): how
    /// typical of the data they are ([`EpsLevels::data`] is the data's own level).
    pub eps_loss: f32,
}

/// What SRPO needs from a critic: ∇ₐQ(s, a) and the mean Q, per sample.
pub trait ActionCritic {
    /// `(∇ₐQ [A, B], mean Q)` at actions `a [A, B]`, states `s [S, B]`; `twin` says how a
    /// critic with twin heads combines them (others ignore it).
    fn dq_da(&self, a: &Mat, s: &Mat, twin: Twin) -> (Mat, f32);
}

/// The *target* twin heads, combined per `twin` (upstream: the mean).
impl ActionCritic for IqlCritic {
    fn dq_da(&self, a: &Mat, s: &Mat, twin: Twin) -> (Mat, f32) {
        let input = vstack(&[a, s]);
        let b = s.ncols();
        let ones = Mat::from_element(1, b, 1.0);
        let heads = [&self.q_target.q1, &self.q_target.q2].map(|q| {
            let tape = q.forward_tape(input.clone());
            let g = q.input_grad(&tape, &ones).rows(0, a.nrows()).into_owned();
            (tape.output, g)
        });
        let [(q1, g1), (q2, g2)] = heads;
        let (g, q) = match twin {
            Twin::Mean => ((g1 + g2) * 0.5, q1.zip_map(&q2, |x, y| 0.5 * (x + y))),
            Twin::Min => {
                let low = q1.zip_map(&q2, f32::min);
                let mut g = g1;
                for j in 0..b {
                    if q2[(0, j)] < q1[(0, j)] {
                        g.set_column(j, &g2.column(j));
                    }
                }
                (g, low)
            }
        };
        let q_sum: f64 = q.iter().map(|v| f64::from(*v)).sum();
        (g, (q_sum / b as f64) as f32)
    }
}

/// ω(t) for each time under a weighting.
pub fn weights(weighting: Weighting, t: &[f32]) -> Vec<f32> {
    let vp = VpSchedule::default();
    t.iter()
        .map(|&t| {
            let (al, si) = vp.alpha_sigma_f32(t);
            weighting.weight(al, si)
        })
        .collect()
}

/// The SRPO action-space gradient w ε̂(α a + σ z, t, s) − β ∇ₐQ(s, a) at fixed actions, times
/// `t`, noise `z` and weights `w` — the whole method, without the policy network (the §12 toy
/// tests optimise a free point with it).
#[allow(clippy::too_many_arguments)]
pub fn action_grad(
    a: &Mat,
    s: &Mat,
    t: &[f32],
    z: &Mat,
    w: &[f32],
    behavior: &(impl NoisePredictor + Sync),
    critic: &(impl ActionCritic + Sync),
    cfg: &SrpoConfig,
) -> SrpoGrad {
    let vp = VpSchedule::default();
    let b = s.ncols();
    let a_t = diffuse(&vp, a, t, z);
    // the two frozen networks are independent: one core each
    let (mut eps, (mut g, q_mean)) = rayon::join(
        || behavior.predict_noise(&a_t, t, s),
        || critic.dq_da(a, s, cfg.twin),
    );
    let eps_loss = eps_error(&eps, z);
    if cfg.baseline {
        eps -= z;
    }
    let batch_ms = mean_square(g.iter());
    // upstream divides without an epsilon (NaN for a zero gradient); ours adds 1e-12
    match cfg.guidance_norm {
        GuidanceNorm::Off => {}
        GuidanceNorm::Sample => {
            for mut col in g.column_iter_mut() {
                col /= (mean_square(col.iter()) + 1e-12).sqrt();
            }
        }
        GuidanceNorm::Batch => g /= (batch_ms + 1e-12).sqrt(),
    }
    let mut grad = Mat::zeros(a.nrows(), b);
    let mut loss = 0.0f64;
    for j in 0..b {
        for i in 0..a.nrows() {
            let v = w[j] * eps[(i, j)] - cfg.beta * g[(i, j)];
            grad[(i, j)] = v;
            loss += f64::from(v) * f64::from(a[(i, j)]);
        }
    }
    SrpoGrad {
        loss: (loss / b as f64) as f32,
        action: a.clone(),
        eps,
        dq_da: g,
        w: w.to_vec(),
        action_grad: grad,
        q_mean,
        dq_rms: batch_ms.sqrt(),
        eps_loss,
    }
}

/// Σₐ (ε̂ − z)² averaged over the batch: the denoising loss of a noise prediction.
fn eps_error(eps: &Mat, z: &Mat) -> f32 {
    let sum: f64 = eps
        .iter()
        .zip(z.iter())
        .map(|(e, z)| f64::from(e - z).powi(2))
        .sum();
    (sum / eps.ncols().max(1) as f64) as f32
}

/// A policy step's diffusion times, t ~ U[0.02, 0.98) (upstream's range), and noise z for
/// actions of `act_dim`.
fn draw_noise(act_dim: usize, b: usize, rng: &mut Rng) -> (Vec<f32>, Mat) {
    let t: Vec<f32> = (0..b).map(|_| rng.uniform() * 0.96 + 0.02).collect();
    let mut z = Mat::zeros(act_dim, b);
    rng.fill_normal(z.as_mut_slice());
    (t, z)
}

/// Rows of the data [`eps_levels`] averages over (about 1.5 % standard error on a Gaussian
/// behaviour; a few seconds of behaviour-model passes).
pub const DATA_ROWS: usize = 256 * 256;

/// The behaviour model's ε-loss Σₐ(ε̂ − z)² at two kinds of action, on the same states, times
/// and noise ([`eps_levels`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpsLevels {
    /// At the data's own actions: the level the log's `eps_loss` (the same at the policy's
    /// actions) is read against.
    ///
    /// Below it, the policy's actions are more typical of the behaviour than the data's own.
    /// For a Gaussian behaviour N(m, s² I) over A action dimensions and the exact denoiser,
    /// the ε-loss at m + d equals this level exactly when ‖d‖² = A·s² (as far from the mode
    /// as a typical data action), at every diffusion time. Holding the policy to this level
    /// with β as a dual variable was tried and left the data on both HalfCheetah files
    /// (docs/QUALITY.md): the critic's slope is not to be followed that far.
    pub data: f32,
    /// At actions drawn uniformly from the action box [−1, 1]^A.
    pub uniform: f32,
}

impl EpsLevels {
    /// How much of the action box the behaviour model leaves out: `uniform ÷ data`, about 1
    /// when the data's actions fill the box at every state, larger the narrower they are.
    ///
    /// For a Gaussian behaviour and the exact denoiser, the ε-loss at a distance d from the
    /// mode exceeds the data's by σ²α²(‖d‖² − A·s²) ÷ (α²s² + σ²)² at each time, so the ratio
    /// minus one is the box's mean square distance from the mode over the data's, minus one,
    /// weighted toward the noisy times.
    pub fn coverage(&self) -> f32 {
        self.uniform / self.data
    }
}

/// The behaviour model's [`EpsLevels`] on [`DATA_ROWS`] random rows, with the policy stage's
/// times and noise; the uniform actions share each row's state, time and noise.
pub fn eps_levels(
    behavior: &(impl NoisePredictor + Sync),
    data: &Dataset,
    rng: &mut Rng,
) -> EpsLevels {
    let chunk = 256;
    let (mut at_data, mut at_uniform) = (0.0f64, 0.0f64);
    for _ in 0..DATA_ROWS / chunk {
        let idx: Vec<u32> = (0..chunk).map(|_| rng.below(data.len()) as u32).collect();
        let batch = Batch::gather(data, &idx);
        let (t, z) = draw_noise(data.act_dim, chunk, rng);
        let uniform = Mat::from_fn(data.act_dim, chunk, |_, _| 2.0 * rng.uniform() - 1.0);
        at_data += f64::from(eps_loss_with(behavior, &batch.a, &batch.s, &t, &z));
        at_uniform += f64::from(eps_loss_with(behavior, &uniform, &batch.s, &t, &z));
    }
    let rounds = (DATA_ROWS / chunk) as f64;
    EpsLevels {
        data: (at_data / rounds) as f32,
        uniform: (at_uniform / rounds) as f32,
    }
}

/// The behaviour model's ε-loss at actions `a` for states `s`, at times `t` with noise `z`.
fn eps_loss_with(behavior: &impl NoisePredictor, a: &Mat, s: &Mat, t: &[f32], z: &Mat) -> f32 {
    let a_t = diffuse(&VpSchedule::default(), a, t, z);
    eps_error(&behavior.predict_noise(&a_t, t, s), z)
}

/// The mean of the squares, summed in f64 (a batch's gradient has thousands of entries).
fn mean_square<'a>(v: impl ExactSizeIterator<Item = &'a f32>) -> f32 {
    let n = v.len().max(1);
    (v.map(|x| f64::from(*x).powi(2)).sum::<f64>() / n as f64) as f32
}

/// The SRPO surrogate loss for fixed `t` and `z` at the policy's actions; back-propagates
/// (w ε̂ − β g)/B through the policy, accumulating its parameter gradients.
pub fn srpo_grad(
    policy: &mut Mlp,
    behavior: &(impl NoisePredictor + Sync),
    critic: &(impl ActionCritic + Sync),
    s: &Mat,
    t: &[f32],
    z: &Mat,
    cfg: &SrpoConfig,
) -> SrpoGrad {
    // the policy's own passes, before and after the two frozen networks run side by side,
    // would leave one thread idle: they run on two halves of the batch at once (both on the
    // policy's weights, the second half's gradient added after)
    let cut = half_cut(s.ncols());
    let (s_a, s_b) = split_cols(s, cut);
    let (tape_a, tape_b) = rayon::join(|| policy.forward_tape(s_a), || policy.forward_tape(s_b));
    let w = weights(cfg.weighting, t);
    let a = hcat(&tape_a.output, &tape_b.output);
    let out = action_grad(&a, s, t, z, &w, behavior, critic, cfg);
    let (dy_a, dy_b) = split_cols(&(&out.action_grad / s.ncols() as f32), cut);
    in_two_parts(policy, &mut None, |policy, own, spare| {
        rayon::join(
            || policy.backward_into(&tape_a, &dy_a, false, own),
            || policy.backward_into(&tape_b, &dy_b, false, spare),
        )
    });
    out
}

/// What the policy stage minimises (`srpo-train --objective`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Objective {
    /// SRPO's score-regularised gradient ω(t)·ε̂ − β·∇ₐQ (the method).
    Srpo,
    /// Behaviour cloning: ‖π(s) − a‖² to the data's actions (a baseline).
    Bc,
    /// IQL's advantage-weighted regression from the same critic (a baseline).
    Awr,
}

impl Objective {
    /// The name the CLI and the model files' metadata use.
    pub fn name(self) -> &'static str {
        match self {
            Objective::Srpo => "srpo",
            Objective::Bc => "bc",
            Objective::Awr => "awr",
        }
    }
}

/// A policy step's loss with what it depends on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PolicyLoss {
    /// SRPO.
    Srpo(SrpoConfig),
    /// Behaviour cloning.
    Bc,
    /// Advantage-weighted regression.
    Awr(AwrConfig),
}

impl PolicyLoss {
    /// Which objective this is.
    pub fn objective(&self) -> Objective {
        match self {
            PolicyLoss::Srpo(_) => Objective::Srpo,
            PolicyLoss::Bc => Objective::Bc,
            PolicyLoss::Awr(_) => Objective::Awr,
        }
    }
}

/// What one policy step reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolicyStep {
    /// The objective's loss.
    pub loss: f32,
    /// Mean over the batch of the target heads' mean Q at the policy's actions.
    pub q_mean: f32,
    /// SRPO only: the batch RMS of ∇ₐQ before normalisation ([`SrpoGrad::dq_rms`]).
    pub dq_rms: Option<f32>,
    /// SRPO only: the behaviour model's ε-loss at the policy's actions
    /// ([`SrpoGrad::eps_loss`]).
    pub eps_loss: Option<f32>,
}

impl PolicyStep {
    /// The values in the order of [`PolicyStage::columns`].
    pub fn values(&self) -> Vec<f32> {
        let mut v = vec![self.loss, self.q_mean];
        v.extend(self.dq_rms);
        v.extend(self.eps_loss);
        v
    }
}

/// The policy being extracted, its optimiser and schedule.
#[derive(Debug, Clone)]
pub struct PolicyStage {
    /// π_θ.
    pub policy: Mlp,
    /// Adam.
    pub opt: Adam,
    /// Cosine learning rate over the stage's steps.
    pub schedule: Cosine,
    /// What it minimises.
    pub loss: PolicyLoss,
}

impl PolicyStage {
    /// A fresh PyTorch-initialised ReLU/tanh policy with `hidden` widths.
    pub fn new(
        obs_dim: usize,
        hidden: &[usize],
        act_dim: usize,
        schedule: Cosine,
        loss: PolicyLoss,
        rng: &mut Rng,
    ) -> Self {
        let mut dims = vec![obs_dim];
        dims.extend_from_slice(hidden);
        dims.push(act_dim);
        let policy = Mlp::init(
            &dims,
            srpo_model_format::Activation::Relu,
            srpo_model_format::Activation::Tanh,
            rng,
        );
        PolicyStage {
            opt: Adam::new(&policy.params(), 0.0),
            policy,
            schedule,
            loss,
        }
    }

    /// Upstream's locomotion stage with its defaults (two hidden layers of 256, cosine over 1M
    /// steps, ω = σ², the heads' mean, no baseline) and β `beta`: what the step benchmarks time.
    pub fn upstream(obs_dim: usize, act_dim: usize, beta: f32, rng: &mut Rng) -> Self {
        let schedule = Cosine {
            lr: 3e-4,
            lr_min: 0.0,
            t_max: 1_000_000,
        };
        let config = SrpoConfig {
            beta,
            weighting: Weighting::Vds,
            baseline: false,
            guidance_norm: GuidanceNorm::Off,
            twin: Twin::Mean,
        };
        Self::new(
            obs_dim,
            &[256, 256],
            act_dim,
            schedule,
            PolicyLoss::Srpo(config),
            rng,
        )
    }

    /// The names of [`PolicyStep::values`] for this objective (the training log's columns):
    /// SRPO's steps carry `dq_rms` and `eps_loss`, the regressions' do not.
    pub fn columns(&self) -> &'static [&'static str] {
        match self.loss {
            PolicyLoss::Srpo(_) => &["loss", "q_mean", "dq_rms", "eps_loss"],
            PolicyLoss::Bc | PolicyLoss::Awr(_) => &["loss", "q_mean"],
        }
    }

    /// One Adam step on the states `s` and the data's actions `a` for them (the baselines
    /// regress on `a`; SRPO does not read it).
    pub fn step(
        &mut self,
        s: &Mat,
        a: &Mat,
        behavior: &ScoreNet,
        critic: &IqlCritic,
        rng: &mut Rng,
    ) -> PolicyStep {
        let b = s.ncols();
        let out = match &self.loss {
            PolicyLoss::Srpo(cfg) => {
                let act_dim = self.policy.layers.last().map_or(0, |l| l.out_dim());
                let (t, z) = draw_noise(act_dim, b, rng);
                let g = srpo_grad(&mut self.policy, behavior, critic, s, &t, &z, cfg);
                PolicyStep {
                    loss: g.loss,
                    q_mean: g.q_mean,
                    dq_rms: Some(g.dq_rms),
                    eps_loss: Some(g.eps_loss),
                }
            }
            PolicyLoss::Bc => regression_step(&mut self.policy, critic, s, a, None),
            PolicyLoss::Awr(cfg) => {
                let w = cfg.weights(&advantages(critic, s, a));
                regression_step(&mut self.policy, critic, s, a, Some(&w))
            }
        };
        let lr = self.schedule.at(self.opt.step);
        self.opt.step(self.policy.params_mut(), lr);
        out
    }
}

/// A BC or AWR gradient, with the target heads' mean Q at the policy's actions for the log.
fn regression_step(
    policy: &mut Mlp,
    critic: &IqlCritic,
    s: &Mat,
    a: &Mat,
    w: Option<&[f32]>,
) -> PolicyStep {
    let (loss, pi) = regression_grad(policy, s, a, w);
    let (q1, q2) = critic.q_target.both(&vstack(&[&pi, s]));
    let q_sum: f64 = q1
        .iter()
        .zip(q2.iter())
        .map(|(x, y)| 0.5 * f64::from(x + y))
        .sum();
    PolicyStep {
        loss,
        q_mean: (q_sum / s.ncols() as f64) as f32,
        dq_rms: None,
        eps_loss: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use srpo_model_format::{Activation, CriticSpec};
    use srpo_nn::mixture::GaussianMixture;

    /// `n` actions of width 2 drawn from N(m, sd² I) at one state, as a dataset.
    fn gaussian_data(m: [f32; 2], sd: f32, n: usize, rng: &mut Rng) -> Dataset {
        let act = (0..2 * n).map(|i| m[i % 2] + sd * rng.normal()).collect();
        Dataset {
            name: "gaussian".into(),
            obs_dim: 1,
            act_dim: 2,
            obs: vec![0.0; n],
            act,
            rew: vec![0.0; n],
            next_obs: vec![0.0; n],
            done: vec![0.0; n],
            action_scale: 1.0,
            reward_factor: 1.0,
        }
    }

    /// The ε-loss of the exact denoiser at one fixed action, with the policy stage's draws.
    fn eps_loss_fixed(mix: &GaussianMixture, a: [f32; 2], rng: &mut Rng) -> f32 {
        let (b, rounds) = (256, 4 * DATA_ROWS / 256);
        let (at, s) = (Mat::from_fn(2, b, |i, _| a[i]), Mat::zeros(1, b));
        let sum: f32 = (0..rounds)
            .map(|_| {
                let (t, z) = draw_noise(2, b, rng);
                eps_loss_with(mix, &at, &s, &t, &z)
            })
            .sum();
        sum / rounds as f32
    }

    /// The data's level on a Gaussian behaviour with its exact denoiser: the data's mean
    /// ε-loss is the ε-loss at an action as far from the mode as a typical data action
    /// (‖d‖² = A·sd², the doc's claim), above the mode's and below twice that distance.
    #[test]
    fn the_data_level_is_a_typical_data_actions_distance_from_a_gaussian_mode() {
        let (m, sd) = ([0.3f32, -0.2], 0.15f32);
        let data = gaussian_data(m, sd, 20_000, &mut Rng::new(3));
        let mix = GaussianMixture {
            means: vec![m.iter().map(|v| f64::from(*v)).collect()],
            weights: vec![1.0],
            std: f64::from(sd),
        };
        let level = eps_levels(&mix, &data, &mut Rng::new(4)).data;
        // offsets along (1, 1)/√2 of length k·√2·sd
        let at = |k: f32| eps_loss_fixed(&mix, [m[0] + k * sd, m[1] + k * sd], &mut Rng::new(5));
        let (mode, one, two) = (at(0.0), at(1.0), at(2.0));
        assert!(
            (one / level - 1.0).abs() < 0.04,
            "data {level} against {one} at a typical distance"
        );
        assert!(mode < 0.9 * level && two > 1.1 * level, "{mode} {two}");
    }

    /// The coverage of a Gaussian behaviour with its exact denoiser against its closed form:
    /// per time, the ε-loss at a data action is A·α²s² ÷ (α²s² + σ²) and at an action d from
    /// the mode (σ²α²‖d‖² + A·α⁴s⁴) ÷ (α²s² + σ²)², with E‖d‖² = A/3 + ‖m‖² over the box;
    /// the ratio of their means over t ~ U[0.02, 0.98) is the coverage. Narrow data leave more
    /// of the box out than broad data.
    #[test]
    fn coverage_is_the_closed_form_on_a_gaussian_behaviour() {
        let m = [0.3f32, -0.2];
        let expected = |sd: f64| {
            let vp = VpSchedule::default();
            let (a, s2) = (2.0, sd * sd);
            let d2 = a / 3.0 + m.iter().map(|v| f64::from(*v).powi(2)).sum::<f64>();
            let n = 100_000;
            let (mut data, mut uniform) = (0.0, 0.0);
            for i in 0..n {
                let t = 0.02 + 0.96 * (i as f64 + 0.5) / n as f64;
                let (al, si) = (vp.alpha(t), vp.sigma(t));
                let den = al * al * s2 + si * si;
                data += a * al * al * s2 / den;
                uniform += (si * si * al * al * d2 + a * al.powi(4) * s2 * s2) / (den * den);
            }
            uniform / data
        };
        let mut got = Vec::new();
        for sd in [0.1f32, 0.4] {
            let data = gaussian_data(m, sd, 20_000, &mut Rng::new(3));
            let mix = GaussianMixture {
                means: vec![m.iter().map(|v| f64::from(*v)).collect()],
                weights: vec![1.0],
                std: f64::from(sd),
            };
            let c = eps_levels(&mix, &data, &mut Rng::new(4)).coverage();
            let want = expected(f64::from(sd));
            assert!(
                (f64::from(c) / want - 1.0).abs() < 0.05,
                "sd {sd}: coverage {c}, closed form {want}"
            );
            got.push(c);
        }
        assert!(got[0] > 2.0 * got[1] && got[1] > 1.0, "{got:?}");
    }

    /// The policy's passes on two halves of the batch against the whole batch's: same loss,
    /// same gradients, to f32 rounding (200 samples: cut at 128; 10: not cut).
    #[test]
    fn srpo_gradients_on_halves_equal_the_whole_batch_gradients() {
        let spec = CriticSpec {
            hidden: 16,
            layers: 2,
        };
        let cfg = SrpoConfig {
            beta: 0.3,
            weighting: Weighting::Vds,
            baseline: false,
            guidance_norm: GuidanceNorm::Batch,
            twin: Twin::Mean,
        };
        for n in [200, 10] {
            let mut rng = Rng::new(8);
            let (s_dim, a_dim) = (3, 2);
            let critic = IqlCritic::init(spec, s_dim, a_dim, &mut rng);
            let mut got = Mlp::init(
                &[s_dim, 16, a_dim],
                Activation::Relu,
                Activation::Tanh,
                &mut rng,
            );
            let mut want = got.clone();
            let mut s = Mat::zeros(s_dim, n);
            let mut z = Mat::zeros(a_dim, n);
            rng.fill_normal(s.as_mut_slice());
            rng.fill_normal(z.as_mut_slice());
            let t: Vec<f32> = (0..n).map(|_| rng.uniform() * 0.96 + 0.02).collect();
            let g = srpo_grad(&mut got, &Silent, &critic, &s, &t, &z, &cfg);

            let tape = want.forward_tape(s.clone());
            let w = weights(cfg.weighting, &t);
            let out = action_grad(&tape.output, &s, &t, &z, &w, &Silent, &critic, &cfg);
            want.backward(&tape, &(&out.action_grad / n as f32), false);
            assert!(
                (g.loss - out.loss).abs() <= 1e-5 * out.loss.abs(),
                "{n}: loss"
            );
            for (i, (p, q)) in got.params().iter().zip(want.params()).enumerate() {
                assert!(q.grad.norm() > 0.0, "{n}: tensor {i} has no gradient");
                let err = (&p.grad - &q.grad).norm();
                assert!(err <= 1e-5 * q.grad.norm(), "{n}: tensor {i}: error {err}");
            }
        }
    }

    /// ∇ₐ of the combined target heads against central differences of that combination.
    #[test]
    fn twin_gradients_match_finite_differences_of_their_combination() {
        let mut rng = Rng::new(3);
        let (s_dim, a_dim, b) = (3, 2, 16);
        let spec = CriticSpec {
            hidden: 16,
            layers: 2,
        };
        let mut critic = IqlCritic::init(spec, s_dim, a_dim, &mut rng);
        // the target starts as a copy of Q: make the heads differ so min and mean differ
        critic.q_target.q2 = IqlCritic::init(spec, s_dim, a_dim, &mut rng).q.q2;
        let mut a = Mat::zeros(a_dim, b);
        let mut s = Mat::zeros(s_dim, b);
        rng.fill_normal(a.as_mut_slice());
        rng.fill_normal(s.as_mut_slice());
        let value = |twin: Twin, a: &Mat| {
            let (q1, q2) = critic.q_target.both(&vstack(&[a, &s]));
            q1.zip_map(&q2, |x, y| match twin {
                Twin::Mean => 0.5 * (x + y),
                Twin::Min => x.min(y),
            })
        };
        for twin in [Twin::Mean, Twin::Min] {
            let (g, q_mean) = critic.dq_da(&a, &s, twin);
            assert!((q_mean - value(twin, &a).mean()).abs() < 1e-5);
            let h = 1e-2;
            for i in 0..a_dim {
                let (mut up, mut down) = (a.clone(), a.clone());
                up.row_mut(i).add_scalar_mut(h);
                down.row_mut(i).add_scalar_mut(-h);
                let fd = (value(twin, &up) - value(twin, &down)) / (2.0 * h);
                for j in 0..b {
                    assert!(
                        (fd[(0, j)] - g[(i, j)]).abs() < 1e-2,
                        "{twin:?} dim {i} sample {j}: fd {} analytic {}",
                        fd[(0, j)],
                        g[(i, j)]
                    );
                }
            }
        }
        let (mean, _) = critic.dq_da(&a, &s, Twin::Mean);
        let (min, _) = critic.dq_da(&a, &s, Twin::Min);
        assert!((mean - min).abs().max() > 1e-3, "the heads differ");
    }

    /// A critic whose Q is `scale`·Σ c_ij a_ij: ∇ₐQ = scale · c, with per-sample magnitudes
    /// that differ.
    struct Linear {
        c: Mat,
        scale: f32,
    }

    impl ActionCritic for Linear {
        fn dq_da(&self, _a: &Mat, _s: &Mat, _twin: Twin) -> (Mat, f32) {
            (&self.c * self.scale, 0.0)
        }
    }

    /// A noise predictor that always predicts zero, so the action gradient is −β g alone.
    struct Silent;

    impl NoisePredictor for Silent {
        fn predict_noise(&self, a_t: &Mat, _t: &[f32], _s: &Mat) -> Mat {
            Mat::zeros(a_t.nrows(), a_t.ncols())
        }
    }

    #[test]
    fn batch_normalised_guidance_ignores_the_reward_scale_and_keeps_relative_strengths() {
        let c = Mat::from_row_slice(2, 3, &[1.0, 0.0, 3.0, 1.0, 2.0, -4.0]);
        let (a, s, z) = (Mat::zeros(2, 3), Mat::zeros(1, 3), Mat::zeros(2, 3));
        let grad = |norm, scale| {
            let cfg = SrpoConfig {
                beta: 0.5,
                weighting: Weighting::Vds,
                baseline: false,
                guidance_norm: norm,
                twin: Twin::Mean,
            };
            let critic = Linear {
                c: c.clone(),
                scale,
            };
            action_grad(&a, &s, &[0.5; 3], &z, &[1.0; 3], &Silent, &critic, &cfg)
        };
        let rms = (c.iter().map(|v| v * v).sum::<f32>() / 6.0).sqrt();
        for norm in [GuidanceNorm::Off, GuidanceNorm::Sample, GuidanceNorm::Batch] {
            let (one, many) = (grad(norm, 1.0), grad(norm, 1000.0));
            assert!((one.dq_rms - rms).abs() < 1e-5 && (many.dq_rms - 1000.0 * rms).abs() < 1e-2);
            let invariant = (one.action_grad.clone() - many.action_grad.clone())
                .abs()
                .max()
                < 1e-5;
            assert_eq!(invariant, norm != GuidanceNorm::Off, "{norm:?}");
        }
        let batch = grad(GuidanceNorm::Batch, 7.0).action_grad;
        let sample = grad(GuidanceNorm::Sample, 7.0).action_grad;
        for j in 0..3 {
            // batch: −β c / rms(c), so sample 2 (|c| = 5) is still pushed hardest
            for i in 0..2 {
                assert!((batch[(i, j)] + 0.5 * c[(i, j)] / rms).abs() < 1e-5);
            }
            // sample: each column has unit RMS
            let col_rms = (sample.column(j).norm_squared() / 2.0).sqrt();
            assert!((col_rms - 0.5).abs() < 1e-5, "column {j}: {col_rms}");
        }
    }
}
