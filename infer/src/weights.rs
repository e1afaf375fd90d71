//! The networks' weights as plain data under upstream's state_dict names (SRPO's
//! `ScoreNet_IDQL`, `mlp(dims)`, the IQL critic): the one place the names are written, read by
//! the frozen nets of this crate and by the trainer's networks in `srpo-nn`. Linear layers are
//! the model format's [`Linear`] (PyTorch's row-major `[out, in]` weight and `[out]` bias).

use std::collections::BTreeMap;

pub use srpo_model_format::Linear;
use srpo_model_format::{Activation, BehaviorSpec, ComponentWeights, CriticSpec, Tensor};

/// Why a state_dict does not fit a network.
#[derive(Debug, thiserror::Error)]
#[error("tensor `{name}`: {reason}")]
pub struct LoadError {
    /// The tensor (full name).
    pub name: String,
    /// What is wrong.
    pub reason: String,
}

/// Looks a tensor up and checks its shape.
pub fn tensor<'a>(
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

/// Reads `{name}.weight` / `{name}.bias` as a Linear of the given shape.
pub fn load_linear(
    t: &BTreeMap<String, Tensor>,
    name: &str,
    out_dim: usize,
    in_dim: usize,
) -> Result<Linear, LoadError> {
    let w = tensor(t, &format!("{name}.weight"), &[out_dim, in_dim])?;
    let b = tensor(t, &format!("{name}.bias"), &[out_dim])?;
    Ok(Linear {
        out_dim,
        in_dim,
        weight: w.data.clone(),
        bias: b.data.clone(),
    })
}

/// Writes a Linear as `{name}.weight` / `{name}.bias`.
pub fn store_linear(out: &mut BTreeMap<String, Tensor>, name: &str, l: &Linear) {
    out.insert(
        format!("{name}.weight"),
        Tensor {
            shape: vec![l.out_dim, l.in_dim],
            data: l.weight.clone(),
        },
    );
    out.insert(
        format!("{name}.bias"),
        Tensor {
            shape: vec![l.out_dim],
            data: l.bias.clone(),
        },
    );
}

/// An MLP (`mlp(dims)` upstream): Linear layers at state_dict indices 0, 2, 4, …
#[derive(Debug, Clone, PartialEq)]
pub struct MlpWeights {
    /// Layers, first to last.
    pub layers: Vec<Linear>,
    /// After every layer but the last.
    pub activation: Activation,
    /// After the last layer.
    pub output_activation: Activation,
}

impl MlpWeights {
    /// Loads `{prefix}{0,2,..}.weight/bias` for the widths `dims`.
    pub fn load(
        t: &BTreeMap<String, Tensor>,
        prefix: &str,
        dims: &[usize],
        activation: Activation,
        output_activation: Activation,
    ) -> Result<Self, LoadError> {
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, d)| load_linear(t, &format!("{prefix}{}", 2 * i), d[1], d[0]))
            .collect::<Result<_, _>>()?;
        Ok(MlpWeights {
            layers,
            activation,
            output_activation,
        })
    }

    /// Writes `{prefix}{0,2,..}.weight/bias`.
    pub fn store(&self, out: &mut BTreeMap<String, Tensor>, prefix: &str) {
        for (i, l) in self.layers.iter().enumerate() {
            store_linear(out, &format!("{prefix}{}", 2 * i), l);
        }
    }
}

/// LayerNorm's affine parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerNormWeights {
    /// Scale γ.
    pub weight: Vec<f32>,
    /// Shift β.
    pub bias: Vec<f32>,
}

/// One residual block of the behaviour model. `residual` is unused upstream but carried by
/// its checkpoints; it is kept so files round-trip.
#[derive(Debug, Clone, PartialEq)]
pub struct BlockWeights {
    /// The block's LayerNorm.
    pub layer_norm: LayerNormWeights,
    /// hidden → ff.
    pub fc1: Linear,
    /// ff → hidden.
    pub fc2: Linear,
    /// hidden → hidden, unused.
    pub residual: Linear,
}

/// The behaviour model ε_ψ(x_t, t, s) (`ScoreNet_IDQL`).
#[derive(Debug, Clone, PartialEq)]
pub struct ScoreNetWeights {
    /// Widths.
    pub spec: BehaviorSpec,
    /// Observation width.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// The Gaussian Fourier frequencies (`embed.0.W`).
    pub fourier: Vec<f32>,
    /// `cond_model.0`.
    pub cond0: Linear,
    /// `cond_model.2`.
    pub cond2: Linear,
    /// `main.fc`.
    pub fc: Linear,
    /// `main.blocks.{i}`.
    pub blocks: Vec<BlockWeights>,
    /// `main.out_fc`.
    pub out_fc: Linear,
}

impl ScoreNetWeights {
    /// Loads a validated behaviour component.
    pub fn from_component(
        c: &ComponentWeights<BehaviorSpec>,
        obs_dim: usize,
        act_dim: usize,
    ) -> Result<Self, LoadError> {
        let spec = *c.spec();
        let t = c.tensors();
        let (h, cd) = (spec.hidden, spec.cond);
        let vector = |name: String, len: usize| Ok(tensor(t, &name, &[len])?.data.clone());
        let blocks = (0..spec.blocks)
            .map(|i| {
                let p = format!("main.blocks.{i}.");
                Ok(BlockWeights {
                    layer_norm: LayerNormWeights {
                        weight: vector(format!("{p}layer_norm.weight"), h)?,
                        bias: vector(format!("{p}layer_norm.bias"), h)?,
                    },
                    fc1: load_linear(t, &format!("{p}fc1"), spec.ff, h)?,
                    fc2: load_linear(t, &format!("{p}fc2"), h, spec.ff)?,
                    residual: load_linear(t, &format!("{p}residual"), h, h)?,
                })
            })
            .collect::<Result<_, LoadError>>()?;
        Ok(ScoreNetWeights {
            spec,
            obs_dim,
            act_dim,
            fourier: vector("embed.0.W".into(), spec.fourier)?,
            cond0: load_linear(t, "cond_model.0", cd, 2 * spec.fourier)?,
            cond2: load_linear(t, "cond_model.2", cd, cd)?,
            fc: load_linear(t, "main.fc", h, act_dim + obs_dim + cd)?,
            blocks,
            out_fc: load_linear(t, "main.out_fc", act_dim, h)?,
        })
    }

    /// The tensors under upstream names (without the `diffusion_behavior.` prefix).
    pub fn to_tensors(&self) -> BTreeMap<String, Tensor> {
        let mut out = BTreeMap::new();
        let vector = |v: &[f32]| Tensor {
            shape: vec![v.len()],
            data: v.to_vec(),
        };
        out.insert("embed.0.W".into(), vector(&self.fourier));
        store_linear(&mut out, "cond_model.0", &self.cond0);
        store_linear(&mut out, "cond_model.2", &self.cond2);
        store_linear(&mut out, "main.fc", &self.fc);
        for (i, b) in self.blocks.iter().enumerate() {
            let p = format!("main.blocks.{i}.");
            out.insert(
                format!("{p}layer_norm.weight"),
                vector(&b.layer_norm.weight),
            );
            out.insert(format!("{p}layer_norm.bias"), vector(&b.layer_norm.bias));
            store_linear(&mut out, &format!("{p}fc1"), &b.fc1);
            store_linear(&mut out, &format!("{p}fc2"), &b.fc2);
            store_linear(&mut out, &format!("{p}residual"), &b.residual);
        }
        store_linear(&mut out, "main.out_fc", &self.out_fc);
        out
    }
}

/// Two Q heads on `[a, s]`; the critic's value is their minimum.
#[derive(Debug, Clone, PartialEq)]
pub struct TwinQWeights {
    /// First head.
    pub q1: MlpWeights,
    /// Second head.
    pub q2: MlpWeights,
}

/// SRPO's IQL critic: Q, its Polyak target and V (`q0.*`, `q0_target.*`, `vf.v.*`).
#[derive(Debug, Clone, PartialEq)]
pub struct CriticWeights {
    /// Widths.
    pub spec: CriticSpec,
    /// Online twin Q.
    pub q: TwinQWeights,
    /// Target twin Q (what SRPO's policy stage and the samplers use).
    pub q_target: TwinQWeights,
    /// State value.
    pub v: MlpWeights,
}

impl CriticWeights {
    /// Loads a validated critic component.
    pub fn from_component(
        c: &ComponentWeights<CriticSpec>,
        obs_dim: usize,
        act_dim: usize,
    ) -> Result<Self, LoadError> {
        let spec = *c.spec();
        let t = c.tensors();
        let load = |prefix: &str, input| {
            MlpWeights::load(
                t,
                prefix,
                &critic_widths(&spec, input),
                Activation::Relu,
                Activation::Identity,
            )
        };
        let sa = act_dim + obs_dim;
        Ok(CriticWeights {
            spec,
            q: TwinQWeights {
                q1: load("q0.q1.", sa)?,
                q2: load("q0.q2.", sa)?,
            },
            q_target: TwinQWeights {
                q1: load("q0_target.q1.", sa)?,
                q2: load("q0_target.q2.", sa)?,
            },
            v: load("vf.v.", obs_dim)?,
        })
    }

    /// The tensors under upstream names (without the `critic.` prefix).
    pub fn to_tensors(&self) -> BTreeMap<String, Tensor> {
        let mut out = BTreeMap::new();
        self.q.q1.store(&mut out, "q0.q1.");
        self.q.q2.store(&mut out, "q0.q2.");
        self.q_target.q1.store(&mut out, "q0_target.q1.");
        self.q_target.q2.store(&mut out, "q0_target.q2.");
        self.v.store(&mut out, "vf.v.");
        out
    }
}

/// Widths of one critic network: input, `layers` × hidden, 1.
pub fn critic_widths(spec: &CriticSpec, input: usize) -> Vec<usize> {
    let mut d = vec![input];
    d.extend(std::iter::repeat_n(spec.hidden, spec.layers));
    d.push(1);
    d
}
