//! From a flat `name -> tensor` state_dict to a validated [`ModelFile`].

use std::collections::BTreeMap;
use std::path::Path;

use safetensors::{Dtype, SafeTensors};

use super::ImportError;
use crate::read::{ModelFile, duplicate_top_level_key};
use crate::schema::{
    Activation, BEHAVIOR_PREFIX, BehaviorSpec, CRITIC_PREFIX, CriticSpec, Limits, ModelInfo,
    SRPO_POLICY_PREFIX,
};
use crate::weights::{ComponentWeights, Linear, ObsNorm, PolicyWeights, Tensor};

/// What the state_dict cannot tell: activations and the model's identity.
#[derive(Debug, Clone)]
pub struct ImportOptions {
    /// Version and provenance of the new model file.
    pub info: ModelInfo,
    /// Hidden activation (SRPO: ReLU).
    pub activation: Activation,
    /// Output activation (SRPO: tanh).
    pub output_activation: Activation,
}

impl Default for ImportOptions {
    fn default() -> Self {
        ImportOptions {
            info: ModelInfo::default(),
            activation: Activation::Relu,
            output_activation: Activation::Tanh,
        }
    }
}

/// Free-form string metadata of a safetensors file.
pub type Metadata = BTreeMap<String, String>;

/// Reads a plain safetensors state_dict and its free-form metadata. Only F32 tensors.
pub fn read_safetensors_with_metadata(
    path: &Path,
    bytes: &[u8],
) -> Result<(BTreeMap<String, Tensor>, Metadata), ImportError> {
    let container = |reason: String| ImportError::Container {
        path: path.to_path_buf(),
        reason,
    };
    let (header_len, header) = SafeTensors::read_metadata(bytes)
        .map_err(|e| container(format!("not a safetensors or .pth file: {e}")))?;
    // safetensors keeps the last of two equal names, PyTorch's loader may keep another: a
    // file that two tools read differently is refused
    let json = bytes.get(8..8 + header_len).unwrap_or_default();
    match duplicate_top_level_key(json) {
        Ok(Some(name)) => {
            return Err(container(format!(
                "tensor `{name}` appears more than once in the header"
            )));
        }
        Ok(None) => {}
        Err(e) => return Err(container(format!("header: {e}"))),
    }
    let meta: BTreeMap<String, String> = header
        .metadata()
        .as_ref()
        .map(|m| m.iter().map(|(k, v)| (k.clone(), v.clone())).collect())
        .unwrap_or_default();
    let st = SafeTensors::deserialize(bytes)
        .map_err(|e| container(format!("not a safetensors or .pth file: {e}")))?;
    let mut out = BTreeMap::new();
    for (name, view) in st.iter() {
        if view.dtype() != Dtype::F32 {
            return Err(container(format!(
                "tensor `{name}` has dtype {}; only F32 is supported (convert with `.float()`)",
                view.dtype()
            )));
        }
        let data = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        out.insert(
            name.to_string(),
            Tensor {
                shape: view.shape().to_vec(),
                data,
            },
        );
    }
    Ok((out, meta))
}

/// Builds a model from a state_dict of SRPO's policy (`net.{0,2,..}.weight/bias`, optionally
/// prefixed `SRPO_policy.`), optionally with `obs_mean`/`obs_std`, the behaviour model
/// (`diffusion_behavior.*`) and the critic (`q0.*`, `q0_target.*`, `vf.*`, optionally prefixed
/// `critic.`). Dims are inferred from the shapes; any other tensor is an error.
pub fn model_from_state_dict(
    path: &Path,
    tensors: BTreeMap<String, Tensor>,
    opts: &ImportOptions,
) -> Result<ModelFile, ImportError> {
    let layout = |reason: String| ImportError::Layout {
        path: path.to_path_buf(),
        reason,
    };
    let mut policy: BTreeMap<usize, (Option<Tensor>, Option<Tensor>)> = BTreeMap::new();
    let (mut mean, mut std) = (None, None);
    let mut behavior = BTreeMap::new();
    let mut critic = BTreeMap::new();
    for (name, t) in tensors {
        let n = name.strip_prefix(SRPO_POLICY_PREFIX).unwrap_or(&name);
        if let Some(rest) = n.strip_prefix("net.") {
            let (idx, kind) = rest
                .split_once('.')
                .ok_or_else(|| layout(format!("tensor `{name}` is not `net.N.weight|bias`")))?;
            let idx: usize = idx
                .parse()
                .map_err(|_| layout(format!("tensor `{name}`: `{idx}` is not a layer index")))?;
            let slot = policy.entry(idx).or_default();
            let dst = match kind {
                "weight" => &mut slot.0,
                "bias" => &mut slot.1,
                _ => {
                    return Err(layout(format!(
                        "tensor `{name}` is not `net.N.weight|bias`"
                    )));
                }
            };
            if dst.replace(t).is_some() {
                return Err(layout(format!("tensor `{name}` appears twice")));
            }
        } else if n == "obs_mean" {
            mean = Some(t);
        } else if n == "obs_std" {
            std = Some(t);
        } else if let Some(rest) = n.strip_prefix(BEHAVIOR_PREFIX) {
            behavior.insert(rest.to_string(), t);
        } else if let Some(rest) = n.strip_prefix(CRITIC_PREFIX) {
            critic.insert(rest.to_string(), t);
        } else if ["q0.", "q0_target.", "vf."]
            .iter()
            .any(|p| n.starts_with(p))
        {
            critic.insert(n.to_string(), t);
        } else {
            return Err(layout(format!(
                "tensor `{name}` is not part of an SRPO policy, behaviour model or critic"
            )));
        }
    }
    if policy.is_empty() {
        return Err(layout(
            "no policy tensors (`net.0.weight`, ...) found".into(),
        ));
    }
    let mut layers = Vec::new();
    for (i, (idx, (w, b))) in policy.into_iter().enumerate() {
        if idx != 2 * i {
            return Err(layout(format!(
                "policy layers must be net.0, net.2, net.4, ...; found net.{idx} at position {i}"
            )));
        }
        let w = w.ok_or_else(|| layout(format!("tensor `net.{idx}.weight` is missing")))?;
        let b = b.ok_or_else(|| layout(format!("tensor `net.{idx}.bias` is missing")))?;
        let [out_dim, in_dim] = w.shape[..] else {
            return Err(layout(format!(
                "tensor `net.{idx}.weight` has shape {:?}, expected [out, in]",
                w.shape
            )));
        };
        layers.push(Linear {
            out_dim,
            in_dim,
            weight: w.data,
            bias: b.data,
        });
    }
    let obs_norm = match (mean, std) {
        (None, None) => None,
        (Some(m), Some(s)) => Some(ObsNorm {
            mean: m.data,
            std: s.data,
        }),
        _ => return Err(layout("`obs_mean` and `obs_std` come together".into())),
    };
    let weights = |error| ImportError::Weights {
        path: path.to_path_buf(),
        error,
    };
    let policy = PolicyWeights::new(
        layers,
        opts.activation,
        opts.output_activation,
        obs_norm,
        &Limits::default(),
    )
    .map_err(weights)?;
    let (s, a) = (policy.obs_dim(), policy.act_dim());
    let mut model = ModelFile::new(opts.info.clone(), policy);
    if !behavior.is_empty() {
        let spec = infer_behavior(&behavior).map_err(layout)?;
        model.behavior = Some(
            ComponentWeights::new("behavior", spec, &spec.tensors(s, a), behavior)
                .map_err(weights)?,
        );
    }
    if !critic.is_empty() {
        let spec = infer_critic(&critic).map_err(layout)?;
        model.critic = Some(
            ComponentWeights::new("critic", spec, &spec.tensors(s, a), critic).map_err(weights)?,
        );
    }
    Ok(model)
}

/// Reads a behaviour-model checkpoint on its own (upstream `behavior_ckpt*.pth`: the
/// `SRPO_Behavior` state_dict, keys `diffusion_behavior.*`; the prefix is optional). Returns
/// the validated component and its `(obs_dim, act_dim)`, inferred from the shapes.
pub fn behavior_from_state_dict(
    path: &Path,
    tensors: BTreeMap<String, Tensor>,
) -> Result<(ComponentWeights<BehaviorSpec>, usize, usize), ImportError> {
    let layout = |reason: String| ImportError::Layout {
        path: path.to_path_buf(),
        reason,
    };
    let t = strip_prefix(BEHAVIOR_PREFIX, tensors);
    let spec = infer_behavior(&t).map_err(layout)?;
    let act = dim(&t, "main.out_fc.weight", 0).map_err(layout)?;
    let obs = dim(&t, "main.fc.weight", 1)
        .map_err(layout)?
        .checked_sub(act + spec.cond)
        .filter(|s| *s > 0)
        .ok_or_else(|| layout("`main.fc.weight` is narrower than [x_t, s, t_emb]".into()))?;
    let c = ComponentWeights::new("behavior", spec, &spec.tensors(obs, act), t)
        .map_err(|error| weights_error(path, error))?;
    Ok((c, obs, act))
}

/// Reads an IQL critic checkpoint on its own (upstream `critic_ckpt*.pth`: the `IQL_Critic`
/// state_dict, keys `q0.*`, `q0_target.*`, `vf.*`; a `critic.` prefix is optional). Returns the
/// validated component and its `(obs_dim, act_dim)`, inferred from the shapes.
pub fn critic_from_state_dict(
    path: &Path,
    tensors: BTreeMap<String, Tensor>,
) -> Result<(ComponentWeights<CriticSpec>, usize, usize), ImportError> {
    let layout = |reason: String| ImportError::Layout {
        path: path.to_path_buf(),
        reason,
    };
    let t = strip_prefix(CRITIC_PREFIX, tensors);
    let spec = infer_critic(&t).map_err(layout)?;
    let obs = dim(&t, "vf.v.0.weight", 1).map_err(layout)?;
    let act = dim(&t, "q0.q1.0.weight", 1)
        .map_err(layout)?
        .checked_sub(obs)
        .filter(|a| *a > 0)
        .ok_or_else(|| layout("`q0.q1.0.weight` is narrower than [a, s]".into()))?;
    let c = ComponentWeights::new("critic", spec, &spec.tensors(obs, act), t)
        .map_err(|error| weights_error(path, error))?;
    Ok((c, obs, act))
}

/// The tensors with `prefix` removed from the names that carry it.
fn strip_prefix(prefix: &str, tensors: BTreeMap<String, Tensor>) -> BTreeMap<String, Tensor> {
    tensors
        .into_iter()
        .map(|(k, v)| (k.strip_prefix(prefix).unwrap_or(&k).to_string(), v))
        .collect()
}

fn weights_error(path: &Path, error: crate::error::WeightsError) -> ImportError {
    ImportError::Weights {
        path: path.to_path_buf(),
        error,
    }
}

fn dim(t: &BTreeMap<String, Tensor>, name: &str, axis: usize) -> Result<usize, String> {
    t.get(name)
        .and_then(|t| t.shape.get(axis).copied())
        .ok_or_else(|| format!("tensor `{name}` is missing or has too few dimensions"))
}

fn infer_behavior(t: &BTreeMap<String, Tensor>) -> Result<BehaviorSpec, String> {
    let blocks = t
        .keys()
        .filter_map(|k| {
            k.strip_prefix("main.blocks.")?
                .split('.')
                .next()?
                .parse::<usize>()
                .ok()
        })
        .max()
        .map_or(0, |m| m + 1);
    Ok(BehaviorSpec {
        fourier: dim(t, "embed.0.W", 0)?,
        cond: dim(t, "cond_model.0.weight", 0)?,
        hidden: dim(t, "main.fc.weight", 0)?,
        blocks,
        ff: dim(t, "main.blocks.0.fc1.weight", 0)?,
    })
}

fn infer_critic(t: &BTreeMap<String, Tensor>) -> Result<CriticSpec, String> {
    let weights = t
        .keys()
        .filter(|k| k.starts_with("q0.q1.") && k.ends_with(".weight"))
        .count();
    Ok(CriticSpec {
        hidden: dim(t, "q0.q1.0.weight", 0)?,
        layers: weights.saturating_sub(1),
    })
}
