//! SRPO's three networks, built from [`crate::layers`], with the state_dict names of the
//! official code so that checkpoints move between PyTorch and Rust unchanged.

mod critic;
mod mlp;
mod score_net;

pub use critic::{IqlCritic, TwinQ};
pub use mlp::{Mlp, MlpTape};
pub use score_net::{Masks, ScoreNet, ScoreNetTape};
pub use srpo_infer::weights::LoadError;

use srpo_model_format::{Activation, BehaviorSpec, CriticSpec, ModelFile, ModelInfo, WeightsError};

use crate::rng::Rng;
use crate::tensor::Mat;

/// A complete model file with freshly initialised networks (PyTorch's initialisation): the
/// Dirac policy `obs → hidden → hidden → act` (ReLU, tanh), the behaviour model and the
/// critic of the given widths. Latency benchmarks and tests serve it; its actions mean nothing.
pub fn initial_model(
    info: ModelInfo,
    (obs_dim, act_dim): (usize, usize),
    policy_hidden: usize,
    behavior: BehaviorSpec,
    critic: CriticSpec,
    rng: &mut Rng,
) -> Result<ModelFile, WeightsError> {
    let policy = Mlp::init(
        &[obs_dim, policy_hidden, policy_hidden, act_dim],
        Activation::Relu,
        Activation::Tanh,
        rng,
    );
    let mut m = ModelFile::new(info, policy.to_policy_weights()?);
    m.behavior = Some(ScoreNet::init(behavior, obs_dim, act_dim, rng).to_component()?);
    m.critic = Some(IqlCritic::init(critic, obs_dim, act_dim, rng).to_component(obs_dim, act_dim)?);
    Ok(m)
}

/// A diffusion noise predictor ε(x_t, t, s): the learned [`ScoreNet`] (in evaluation mode) or
/// an analytic one ([`crate::mixture::GaussianMixture`]) for tests.
pub trait NoisePredictor {
    /// ε̂ `[A, B]` for noised actions `x_t [A, B]`, times `t [B]`, states `s [S, B]`.
    fn predict_noise(&self, x_t: &Mat, t: &[f32], s: &Mat) -> Mat;
}

impl NoisePredictor for ScoreNet {
    fn predict_noise(&self, x_t: &Mat, t: &[f32], s: &Mat) -> Mat {
        self.forward(x_t, t, s)
    }
}

impl NoisePredictor for crate::mixture::GaussianMixture {
    fn predict_noise(&self, x_t: &Mat, t: &[f32], _s: &Mat) -> Mat {
        let mut out = Mat::zeros(x_t.nrows(), x_t.ncols());
        for (j, &tj) in t.iter().enumerate() {
            let x: Vec<f64> = x_t.column(j).iter().map(|v| f64::from(*v)).collect();
            for (i, e) in self.eps(&x, f64::from(tj)).into_iter().enumerate() {
                out[(i, j)] = e as f32;
            }
        }
        out
    }
}
