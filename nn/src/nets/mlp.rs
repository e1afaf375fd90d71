//! A plain MLP (`mlp(dims)` upstream): Linear layers at state_dict indices 0, 2, 4, …, one
//! activation after every hidden layer and an output activation after the last.

use std::collections::BTreeMap;

use srpo_model_format::{Activation, Linear as LinearWeights, PolicyWeights, Tensor};

use super::{LoadError, load_linear, store_linear};
use crate::layers::{Linear, Param, activation_backward, activation_forward, activation_in_place};
use crate::packed::PackedLinear;
use crate::rng::Rng;
use crate::tensor::Mat;

/// An MLP; SRPO's policy (ReLU, tanh), Q and V networks (ReLU, identity).
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    /// Layers, first to last.
    pub layers: Vec<Linear>,
    /// After every layer but the last.
    pub activation: Activation,
    /// After the last layer.
    pub output_activation: Activation,
}

/// Saved forward pass of an [`Mlp`].
#[derive(Debug, Clone)]
pub struct MlpTape {
    /// Input of every layer.
    inputs: Vec<Mat>,
    /// Pre-activation of every layer.
    pre: Vec<Mat>,
    /// The network's output.
    pub output: Mat,
}

/// A frozen [`Mlp`], its layers packed for inference.
#[derive(Debug, Clone, PartialEq)]
pub struct PackedMlp {
    layers: Vec<PackedLinear>,
    activation: Activation,
    output_activation: Activation,
}

/// Every layer's output buffer for [`PackedMlp::forward_into`] at one batch size.
#[derive(Debug, Clone)]
pub struct MlpScratch {
    outputs: Vec<Mat>,
}

impl MlpScratch {
    /// Buffers for `net` at `batch` columns.
    pub fn new(net: &PackedMlp, batch: usize) -> Self {
        MlpScratch {
            outputs: net
                .layers
                .iter()
                .map(|l| Mat::zeros(l.out_dim(), batch))
                .collect(),
        }
    }
}

impl PackedMlp {
    /// Packs `net`'s current weights.
    pub fn new(net: &Mlp) -> Self {
        PackedMlp {
            layers: net.layers.iter().map(PackedLinear::new).collect(),
            activation: net.activation,
            output_activation: net.output_activation,
        }
    }

    /// Input width.
    pub fn in_dim(&self) -> usize {
        self.layers.first().map_or(0, PackedLinear::in_dim)
    }

    /// Output for a `[in, batch]` input into preallocated buffers; nothing is allocated.
    /// Equal to [`Mlp::forward`] up to summation rounding.
    pub fn forward_into<'s>(&self, x: &Mat, scratch: &'s mut MlpScratch) -> &'s Mat {
        let outs = &mut scratch.outputs;
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            let (done, rest) = outs.split_at_mut(i);
            let input = if i == 0 { x } else { &done[i - 1] };
            l.forward_into(input, &mut rest[0]);
            let act = if i == last {
                self.output_activation
            } else {
                self.activation
            };
            activation_in_place(act, &mut rest[0]);
        }
        &outs[last]
    }
}

impl Mlp {
    /// PyTorch-initialised MLP with widths `dims` (input first).
    pub fn init(
        dims: &[usize],
        activation: Activation,
        output_activation: Activation,
        rng: &mut Rng,
    ) -> Self {
        Mlp {
            layers: dims
                .windows(2)
                .map(|d| Linear::init(d[1], d[0], rng))
                .collect(),
            activation,
            output_activation,
        }
    }

    fn act(&self, i: usize) -> Activation {
        if i + 1 == self.layers.len() {
            self.output_activation
        } else {
            self.activation
        }
    }

    /// Output for a `[in, batch]` input, nothing saved.
    pub fn forward(&self, x: &Mat) -> Mat {
        let mut h = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = activation_forward(self.act(i), &l.forward(&h));
        }
        h
    }

    /// Forward pass keeping what [`Mlp::backward`] needs.
    pub fn forward_tape(&self, x: Mat) -> MlpTape {
        let mut inputs = Vec::with_capacity(self.layers.len());
        let mut pre = Vec::with_capacity(self.layers.len());
        let mut h = x;
        for (i, l) in self.layers.iter().enumerate() {
            let z = l.forward(&h);
            inputs.push(h);
            h = activation_forward(self.act(i), &z);
            pre.push(z);
        }
        MlpTape {
            inputs,
            pre,
            output: h,
        }
    }

    /// Accumulates parameter gradients for d loss / d output = `dy`; returns d loss / d input
    /// when `need_dx`.
    pub fn backward(&mut self, tape: &MlpTape, dy: &Mat, need_dx: bool) -> Option<Mat> {
        let mut g = dy.clone();
        for i in (0..self.layers.len()).rev() {
            let dz = activation_backward(self.act(i), &tape.pre[i], &g);
            self.layers[i].backward_params(&tape.inputs[i], &dz);
            if i > 0 || need_dx {
                g = self.layers[i].backward_input(&dz);
            }
        }
        need_dx.then_some(g)
    }

    /// d output / d input contracted with `dy`, without touching parameter gradients (for a
    /// frozen network, e.g. ∇ₐQ of the target critic).
    pub fn input_grad(&self, tape: &MlpTape, dy: &Mat) -> Mat {
        let mut g = dy.clone();
        for i in (0..self.layers.len()).rev() {
            let dz = activation_backward(self.act(i), &tape.pre[i], &g);
            g = self.layers[i].backward_input(&dz);
        }
        g
    }

    /// Every parameter, layer by layer, weight before bias.
    pub fn params_mut(&mut self) -> Vec<&mut Param> {
        self.layers
            .iter_mut()
            .flat_map(|l| l.params_mut())
            .collect()
    }

    /// Every parameter, layer by layer, weight before bias.
    pub fn params(&self) -> Vec<&Param> {
        self.layers.iter().flat_map(|l| l.params()).collect()
    }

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
        Ok(Mlp {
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

    /// The network as a servable policy's weights (no observation normalisation).
    pub fn to_policy_weights(&self) -> Result<PolicyWeights, srpo_model_format::WeightsError> {
        let layers = self
            .layers
            .iter()
            .map(|l| LinearWeights {
                out_dim: l.out_dim(),
                in_dim: l.in_dim(),
                weight: l.torch_weight(),
                bias: l.torch_bias(),
            })
            .collect();
        PolicyWeights::new(
            layers,
            self.activation,
            self.output_activation,
            None,
            &srpo_model_format::Limits::default(),
        )
    }

    /// A trainable copy of a policy's weights (its observation normalisation, if any, is not
    /// part of the MLP and is dropped).
    pub fn from_policy_weights(p: &PolicyWeights) -> Self {
        Mlp {
            layers: p
                .layers()
                .iter()
                .map(|l| Linear::from_torch(l.out_dim, l.in_dim, &l.weight, &l.bias))
                .collect(),
            activation: p.activation(),
            output_activation: p.output_activation(),
        }
    }
}
