//! SRPO's three networks, built from [`crate::layers`], with the state_dict names of the
//! official code so that checkpoints move between PyTorch and Rust unchanged.

mod critic;
mod mlp;
mod score_net;

pub use critic::{IqlCritic, TwinQ};
pub use mlp::{Mlp, MlpScratch, MlpTape, PackedMlp};
pub use score_net::{PackedScoreNet, ScoreNet, ScoreNetScratch, ScoreNetTape};

use std::collections::BTreeMap;

use srpo_model_format::{
    Activation, BehaviorSpec, CriticSpec, ModelFile, ModelInfo, Tensor, WeightsError,
};

use crate::layers::Linear;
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

/// Why a state_dict does not fit a network.
#[derive(Debug, thiserror::Error)]
#[error("tensor `{name}`: {reason}")]
pub struct LoadError {
    /// The tensor (full name).
    pub name: String,
    /// What is wrong.
    pub reason: String,
}

/// Reads `{name}.weight` / `{name}.bias` as a Linear of the given shape.
pub(crate) fn load_linear(
    t: &BTreeMap<String, Tensor>,
    name: &str,
    out_dim: usize,
    in_dim: usize,
) -> Result<Linear, LoadError> {
    let w = tensor(t, &format!("{name}.weight"), &[out_dim, in_dim])?;
    let b = tensor(t, &format!("{name}.bias"), &[out_dim])?;
    Ok(Linear::from_torch(out_dim, in_dim, &w.data, &b.data))
}

/// Looks a tensor up and checks its shape.
pub(crate) fn tensor<'a>(
    t: &'a BTreeMap<String, Tensor>,
    name: &str,
    shape: &[usize],
) -> Result<&'a Tensor, LoadError> {
    let err = |reason: String| LoadError {
        name: name.to_string(),
        reason,
    };
    let x = t.get(name).ok_or_else(|| err("missing".into()))?;
    if x.shape != shape || x.data.len() != shape.iter().product::<usize>() {
        return Err(err(format!("shape {:?}, expected {shape:?}", x.shape)));
    }
    Ok(x)
}

/// Writes a Linear as `{name}.weight` / `{name}.bias`.
pub(crate) fn store_linear(out: &mut BTreeMap<String, Tensor>, name: &str, l: &Linear) {
    out.insert(
        format!("{name}.weight"),
        Tensor {
            shape: vec![l.out_dim(), l.in_dim()],
            data: l.torch_weight(),
        },
    );
    out.insert(
        format!("{name}.bias"),
        Tensor {
            shape: vec![l.out_dim()],
            data: l.torch_bias(),
        },
    );
}
