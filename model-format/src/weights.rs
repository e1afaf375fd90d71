//! Owned, shape-checked weights: what a validated file holds and what producers hand in.

use std::collections::BTreeMap;

use crate::error::WeightsError;
use crate::schema::{Activation, Limits, policy_layer_names};

/// A dense f32 tensor, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    /// Dimensions, outermost first.
    pub shape: Vec<usize>,
    /// `shape.iter().product()` values.
    pub data: Vec<f32>,
}

/// One `nn.Linear`: `y = W x + b` with `W` stored `[out, in]` row-major, as PyTorch does.
#[derive(Debug, Clone, PartialEq)]
pub struct Linear {
    /// Output width.
    pub out_dim: usize,
    /// Input width.
    pub in_dim: usize,
    /// `out_dim * in_dim` values, row `o` holds the weights of output `o`.
    pub weight: Vec<f32>,
    /// `out_dim` values.
    pub bias: Vec<f32>,
}

/// Observation normalisation applied before the first layer: `(obs - mean) / std`.
#[derive(Debug, Clone, PartialEq)]
pub struct ObsNorm {
    /// Per-dimension mean.
    pub mean: Vec<f32>,
    /// Per-dimension standard deviation, > 0.
    pub std: Vec<f32>,
}

/// The weights of SRPO's deterministic policy: an MLP with one hidden activation and an output
/// activation (ReLU and tanh in SRPO).
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyWeights {
    layers: Vec<Linear>,
    activation: Activation,
    output_activation: Activation,
    obs_norm: Option<ObsNorm>,
}

impl PolicyWeights {
    /// Checks that the layers chain, every length matches, dims are within `limits`, and
    /// `obs_norm` (if any) has the observation width and positive std.
    pub fn new(
        layers: Vec<Linear>,
        activation: Activation,
        output_activation: Activation,
        obs_norm: Option<ObsNorm>,
        limits: &Limits,
    ) -> Result<Self, WeightsError> {
        let first = layers.first().ok_or(WeightsError::NoLayers)?;
        let in_range = |field, value: usize| {
            if value == 0 || value > limits.max_dim {
                Err(WeightsError::DimOutOfRange {
                    field,
                    value,
                    max: limits.max_dim,
                })
            } else {
                Ok(())
            }
        };
        in_range("obs_dim", first.in_dim)?;
        if layers.len() - 1 > limits.max_hidden_layers {
            return Err(WeightsError::DimOutOfRange {
                field: "hidden layers",
                value: layers.len() - 1,
                max: limits.max_hidden_layers,
            });
        }
        let mut fan_in = first.in_dim;
        for (i, layer) in layers.iter().enumerate() {
            let (w_name, b_name) = policy_layer_names(i);
            let field = if i + 1 == layers.len() {
                "act_dim"
            } else {
                "hidden"
            };
            in_range(field, layer.out_dim)?;
            if layer.in_dim != fan_in {
                return Err(WeightsError::Chain {
                    tensor: w_name,
                    expected: fan_in,
                    found: layer.in_dim,
                });
            }
            check_len(&w_name, layer.weight.len(), layer.out_dim * layer.in_dim)?;
            check_len(&b_name, layer.bias.len(), layer.out_dim)?;
            fan_in = layer.out_dim;
        }
        if let Some(norm) = &obs_norm {
            check_len("obs_mean", norm.mean.len(), first.in_dim)?;
            check_len("obs_std", norm.std.len(), first.in_dim)?;
            if let Some((index, v)) = norm
                .std
                .iter()
                .enumerate()
                .find(|(_, v)| !(v.is_finite() && **v > 0.0))
            {
                return Err(WeightsError::NonPositiveStd {
                    index,
                    value: v.to_string(),
                });
            }
        }
        Ok(PolicyWeights {
            layers,
            activation,
            output_activation,
            obs_norm,
        })
    }

    /// The layers, first to last.
    pub fn layers(&self) -> &[Linear] {
        &self.layers
    }
    /// Activation after every hidden layer.
    pub fn activation(&self) -> Activation {
        self.activation
    }
    /// Activation after the last layer.
    pub fn output_activation(&self) -> Activation {
        self.output_activation
    }
    /// Observation normalisation, if the model has one.
    pub fn obs_norm(&self) -> Option<&ObsNorm> {
        self.obs_norm.as_ref()
    }
    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.layers[0].in_dim
    }
    /// Action width.
    pub fn act_dim(&self) -> usize {
        self.layers[self.layers.len() - 1].out_dim
    }
    /// Hidden widths (all outputs but the last).
    pub fn hidden(&self) -> Vec<usize> {
        self.layers[..self.layers.len() - 1]
            .iter()
            .map(|l| l.out_dim)
            .collect()
    }
}

fn check_len(tensor: &str, found: usize, expected: usize) -> Result<(), WeightsError> {
    if found == expected {
        Ok(())
    } else {
        Err(WeightsError::Len {
            tensor: tensor.to_string(),
            expected,
            found,
        })
    }
}

/// The tensors of an optional component (behaviour model or critic), keyed by their name
/// without the component prefix, each checked against the component's table.
#[derive(Debug, Clone, PartialEq)]
pub struct ComponentWeights<S> {
    spec: S,
    tensors: BTreeMap<String, Tensor>,
}

impl<S> ComponentWeights<S> {
    /// Checks `tensors` against `table` (the spec's expected names and shapes): every name
    /// present with its shape and length, nothing else.
    pub fn new(
        component: &'static str,
        spec: S,
        table: &[(String, Vec<usize>)],
        tensors: BTreeMap<String, Tensor>,
    ) -> Result<Self, WeightsError> {
        let err = |reason: String| WeightsError::Component { component, reason };
        for (name, shape) in table {
            let t = tensors
                .get(name)
                .ok_or_else(|| err(format!("tensor `{name}` is missing")))?;
            if &t.shape != shape || t.data.len() != shape.iter().product::<usize>() {
                return Err(err(format!(
                    "tensor `{name}` has shape {:?}, expected {shape:?}",
                    t.shape
                )));
            }
        }
        if let Some(extra) = tensors.keys().find(|k| !table.iter().any(|(n, _)| n == *k)) {
            return Err(err(format!(
                "tensor `{extra}` is not part of the component"
            )));
        }
        Ok(ComponentWeights { spec, tensors })
    }

    /// The component's hyperparameters.
    pub fn spec(&self) -> &S {
        &self.spec
    }
    /// All tensors, by name without prefix.
    pub fn tensors(&self) -> &BTreeMap<String, Tensor> {
        &self.tensors
    }
    /// One tensor by name without prefix.
    pub fn get(&self, name: &str) -> Option<&Tensor> {
        self.tensors.get(name)
    }
}
