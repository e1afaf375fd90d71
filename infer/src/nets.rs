//! The frozen networks a diffusion sampler evaluates on its candidates: an MLP (the critic's Q
//! heads) and the behaviour model ε_ψ in evaluation mode, each packed once and run into
//! preallocated buffers.

use srpo_model_format::{Activation, BehaviorSpec};

use crate::Mat;
use crate::ops::{LAYER_NORM_EPS, activate, fourier_into, layer_norm_into};
use crate::packed::{Epilogue, PackedLinear};
use crate::weights::{LayerNormWeights, MlpWeights, ScoreNetWeights};

/// A frozen MLP, its layers packed for inference.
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
    /// Packs `net`.
    pub fn new(net: &MlpWeights) -> Self {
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
    pub fn forward_into<'s>(&self, x: &Mat, scratch: &'s mut MlpScratch) -> &'s Mat {
        let outs = &mut scratch.outputs;
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            let (done, rest) = outs.split_at_mut(i);
            let input = if i == 0 { x } else { &done[i - 1] };
            let act = if i == last {
                self.output_activation
            } else {
                self.activation
            };
            if act == Activation::Relu {
                l.run(input, &mut rest[0], Epilogue::Relu);
            } else {
                l.forward_into(input, &mut rest[0]);
                activate(act, rest[0].as_mut_slice());
            }
        }
        &outs[last]
    }
}

/// The behaviour model in evaluation mode (dropout off), its layers packed for inference: what a
/// diffusion sampler evaluates on its N candidates, at one time and one state.
#[derive(Debug, Clone, PartialEq)]
pub struct PackedScoreNet {
    spec: BehaviorSpec,
    obs_dim: usize,
    act_dim: usize,
    fourier: Vec<f32>,
    cond0: PackedLinear,
    cond2: PackedLinear,
    fc: PackedLinear,
    blocks: Vec<(LayerNormWeights, PackedLinear, PackedLinear)>,
    out_fc: PackedLinear,
}

/// Buffers for [`PackedScoreNet::forward_into`] at one batch size.
#[derive(Debug, Clone)]
pub struct ScoreNetScratch {
    emb: Mat,
    c1: Mat,
    temb: Mat,
    input: Mat,
    h: Mat,
    ln: Mat,
    f1: Mat,
    output: Mat,
}

impl ScoreNetScratch {
    /// Buffers for `net` at `batch` columns.
    pub fn new(net: &PackedScoreNet, batch: usize) -> Self {
        let (s, a) = (net.spec, net.act_dim);
        ScoreNetScratch {
            emb: Mat::zeros(2 * s.fourier, 1),
            c1: Mat::zeros(s.cond, 1),
            temb: Mat::zeros(s.cond, 1),
            input: Mat::zeros(a + net.obs_dim + s.cond, batch),
            h: Mat::zeros(s.hidden, batch),
            ln: Mat::zeros(s.hidden, batch),
            f1: Mat::zeros(s.ff, batch),
            output: Mat::zeros(a, batch),
        }
    }

    /// The batch size the buffers hold.
    pub fn batch(&self) -> usize {
        self.h.ncols()
    }
}

impl PackedScoreNet {
    /// Packs `net` (the unused `residual` layers are left out).
    pub fn new(net: &ScoreNetWeights) -> Self {
        PackedScoreNet {
            spec: net.spec,
            obs_dim: net.obs_dim,
            act_dim: net.act_dim,
            fourier: net.fourier.clone(),
            cond0: PackedLinear::new(&net.cond0),
            cond2: PackedLinear::new(&net.cond2),
            fc: PackedLinear::new(&net.fc),
            blocks: net
                .blocks
                .iter()
                .map(|b| {
                    (
                        b.layer_norm.clone(),
                        PackedLinear::new(&b.fc1),
                        PackedLinear::new(&b.fc2),
                    )
                })
                .collect(),
            out_fc: PackedLinear::new(&net.out_fc),
        }
    }

    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Action width.
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// ε̂ for `x_t [act, B]` at one time `t` and one state `s [obs]` shared by every column,
    /// into preallocated buffers: nothing is allocated. Equal to the trainer's evaluation-mode
    /// forward with `t` and `s` repeated, up to summation rounding.
    pub fn forward_into<'s>(
        &self,
        x_t: &Mat,
        t: f32,
        s: &[f32],
        scratch: &'s mut ScoreNetScratch,
    ) -> &'s Mat {
        const MISH: Activation = Activation::Mish;
        let w = &mut *scratch;
        fourier_into(&self.fourier, t, w.emb.as_mut_slice());
        // the time embedding is the same for every column: one column's worth of work
        self.cond0.forward_into(&w.emb, &mut w.c1);
        activate(MISH, w.c1.as_mut_slice());
        self.cond2.forward_into(&w.c1, &mut w.temb);
        let (a, o) = (self.act_dim, self.obs_dim);
        for (j, mut col) in w.input.column_iter_mut().enumerate() {
            let col = col.as_mut_slice();
            col[..a].copy_from_slice(x_t.column(j).as_slice());
            col[a..a + o].copy_from_slice(s);
            col[a + o..].copy_from_slice(w.temb.as_slice());
        }
        self.fc.forward_into(&w.input, &mut w.h);
        for (ln, fc1, fc2) in &self.blocks {
            layer_norm_into(&ln.weight, &ln.bias, LAYER_NORM_EPS, &w.h, &mut w.ln);
            fc1.forward_into(&w.ln, &mut w.f1);
            activate(MISH, w.f1.as_mut_slice());
            fc2.forward_add(&w.f1, &mut w.h);
        }
        activate(MISH, w.h.as_mut_slice());
        self.out_fc.forward_into(&w.h, &mut w.output);
        &w.output
    }
}
