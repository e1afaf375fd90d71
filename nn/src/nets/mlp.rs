//! A plain MLP (`mlp(dims)` upstream): Linear layers at state_dict indices 0, 2, 4, …, one
//! activation after every hidden layer and an output activation after the last.

use std::collections::BTreeMap;

use srpo_infer::nets::PackedMlp;
use srpo_infer::weights::MlpWeights;
use srpo_model_format::{Activation, PolicyWeights, Tensor};

use super::LoadError;
use crate::layers::{Grads, Linear, Param, Params, activation_backward, with_own_grads};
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
            h = l.forward_act(&h, self.act(i)).1;
        }
        h
    }

    /// Forward pass keeping what [`Mlp::backward`] needs.
    pub fn forward_tape(&self, x: Mat) -> MlpTape {
        let mut inputs = Vec::with_capacity(self.layers.len());
        let mut pre = Vec::with_capacity(self.layers.len());
        let mut h = x;
        for (i, l) in self.layers.iter().enumerate() {
            let (z, y) = l.forward_act(&h, self.act(i));
            inputs.push(h);
            h = y;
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
        with_own_grads(self, |net, grads| {
            net.backward_into(tape, dy, need_dx, grads)
        })
    }

    /// [`Mlp::backward`] into gradient buffers shaped like [`Mlp::params`] and kept apart from
    /// the network (a part of a batch run beside another on the same weights).
    ///
    /// # Panics
    /// If `grads` is not shaped like this network's parameters (a programming error).
    pub fn backward_into(
        &self,
        tape: &MlpTape,
        dy: &Mat,
        need_dx: bool,
        grads: &mut Grads,
    ) -> Option<Mat> {
        let mut g = dy.clone();
        for i in (0..self.layers.len()).rev() {
            let dz = activation_backward(self.act(i), &tape.pre[i], g);
            Linear::accumulate_grads(&tape.inputs[i], &dz, grads.pair(2 * i));
            if i == 0 && !need_dx {
                return None;
            }
            g = self.layers[i].backward_input(&dz);
        }
        need_dx.then_some(g)
    }

    /// d output / d input contracted with `dy`, without touching parameter gradients (for a
    /// frozen network, e.g. ∇ₐQ of the target critic).
    pub fn input_grad(&self, tape: &MlpTape, dy: &Mat) -> Mat {
        let mut g = dy.clone();
        for i in (0..self.layers.len()).rev() {
            let dz = activation_backward(self.act(i), &tape.pre[i], g);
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
        let w = MlpWeights::load(t, prefix, dims, activation, output_activation)?;
        Ok(Self::from_weights(&w))
    }

    /// Writes `{prefix}{0,2,..}.weight/bias`.
    pub fn store(&self, out: &mut BTreeMap<String, Tensor>, prefix: &str) {
        self.to_weights().store(out, prefix);
    }

    /// From plain weights.
    pub fn from_weights(w: &MlpWeights) -> Self {
        Mlp {
            layers: w.layers.iter().map(Linear::from_weights).collect(),
            activation: w.activation,
            output_activation: w.output_activation,
        }
    }

    /// The current values as plain weights.
    pub fn to_weights(&self) -> MlpWeights {
        MlpWeights {
            layers: self.layers.iter().map(Linear::to_weights).collect(),
            activation: self.activation,
            output_activation: self.output_activation,
        }
    }

    /// The network frozen and packed for inference.
    pub fn pack(&self) -> PackedMlp {
        PackedMlp::new(&self.to_weights())
    }

    /// The network as a servable policy's weights (no observation normalisation).
    pub fn to_policy_weights(&self) -> Result<PolicyWeights, srpo_model_format::WeightsError> {
        PolicyWeights::new(
            self.to_weights().layers,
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
            layers: p.layers().iter().map(Linear::from_weights).collect(),
            activation: p.activation(),
            output_activation: p.output_activation(),
        }
    }
}

impl Params for Mlp {
    fn params(&self) -> Vec<&Param> {
        Mlp::params(self)
    }

    fn params_mut(&mut self) -> Vec<&mut Param> {
        Mlp::params_mut(self)
    }
}
