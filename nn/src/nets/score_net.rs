//! The diffusion behaviour model ε_ψ(x_t, t, s): SRPO's `ScoreNet_IDQL`.
//!
//! Fourier time features → cond MLP (Mish) → concat `[x_t, s, t_emb]` → Linear → residual
//! blocks `h + fc2(mish(fc1(LN(dropout(h)))))` → Mish → Linear. Each block also owns an unused
//! `residual` Linear that upstream checkpoints carry; it is kept so files round-trip.

use std::collections::BTreeMap;

use srpo_model_format::{Activation, BehaviorSpec, ComponentWeights, Tensor, WeightsError};

use super::{LoadError, load_linear, store_linear, tensor};
use crate::layers::{
    Dropout, GaussianFourier, LayerNorm, LayerNormCache, Linear, Param, activation_backward,
    activation_forward, activation_in_place,
};
use crate::packed::PackedLinear;
use crate::rng::Rng;
use crate::tensor::{Mat, vstack};

const MISH: Activation = Activation::Mish;

/// One residual block.
#[derive(Debug, Clone, PartialEq)]
struct Block {
    layer_norm: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    residual: Linear,
}

/// The behaviour model.
#[derive(Debug, Clone, PartialEq)]
pub struct ScoreNet {
    /// Widths.
    pub spec: BehaviorSpec,
    obs_dim: usize,
    act_dim: usize,
    embed: GaussianFourier,
    cond0: Linear,
    cond2: Linear,
    fc: Linear,
    blocks: Vec<Block>,
    out_fc: Linear,
    dropout: Dropout,
}

/// Saved forward pass of a [`ScoreNet`].
#[derive(Debug, Clone)]
pub struct ScoreNetTape {
    emb: Mat,
    c1: Mat,
    m1: Mat,
    input: Mat,
    blocks: Vec<BlockTape>,
    h: Mat,
    o: Mat,
    /// ε̂ `[act, batch]`.
    pub output: Mat,
}

#[derive(Debug, Clone)]
struct BlockTape {
    mask: Option<Mat>,
    ln: LayerNormCache,
    ln_out: Mat,
    f1: Mat,
    g: Mat,
}

/// A frozen [`ScoreNet`] in evaluation mode, its layers packed for inference: what a
/// diffusion sampler evaluates on its N candidates, at one time and one state.
#[derive(Debug, Clone, PartialEq)]
pub struct PackedScoreNet {
    spec: BehaviorSpec,
    obs_dim: usize,
    act_dim: usize,
    embed: GaussianFourier,
    cond0: PackedLinear,
    cond2: PackedLinear,
    fc: PackedLinear,
    blocks: Vec<(LayerNorm, PackedLinear, PackedLinear)>,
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
    /// Packs `net`'s current weights (the unused `residual` layers are left out).
    pub fn new(net: &ScoreNet) -> Self {
        PackedScoreNet {
            spec: net.spec,
            obs_dim: net.obs_dim,
            act_dim: net.act_dim,
            embed: net.embed.clone(),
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
    /// into preallocated buffers: nothing is allocated. Equal to [`ScoreNet::forward`] with
    /// `t` and `s` repeated, up to summation rounding.
    pub fn forward_into<'s>(
        &self,
        x_t: &Mat,
        t: f32,
        s: &[f32],
        scratch: &'s mut ScoreNetScratch,
    ) -> &'s Mat {
        let w = &mut *scratch;
        self.embed.forward_into(t, w.emb.as_mut_slice());
        // the time embedding is the same for every column: one column's worth of work
        self.cond0.forward_into(&w.emb, &mut w.c1);
        activation_in_place(MISH, &mut w.c1);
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
            ln.forward_into(&w.h, &mut w.ln);
            fc1.forward_into(&w.ln, &mut w.f1);
            activation_in_place(MISH, &mut w.f1);
            fc2.forward_add(&w.f1, &mut w.h);
        }
        activation_in_place(MISH, &mut w.h);
        self.out_fc.forward_into(&w.h, &mut w.output);
        &w.output
    }
}

impl ScoreNet {
    /// PyTorch-initialised network; Fourier frequencies 30·N(0, 1).
    pub fn init(spec: BehaviorSpec, obs_dim: usize, act_dim: usize, rng: &mut Rng) -> Self {
        let (h, c) = (spec.hidden, spec.cond);
        let embed = GaussianFourier::init(spec.fourier, 30.0, rng);
        let cond0 = Linear::init(c, 2 * spec.fourier, rng);
        let cond2 = Linear::init(c, c, rng);
        let fc = Linear::init(h, act_dim + obs_dim + c, rng);
        let blocks = (0..spec.blocks)
            .map(|_| Block {
                fc1: Linear::init(spec.ff, h, rng),
                fc2: Linear::init(h, spec.ff, rng),
                residual: Linear::init(h, h, rng),
                layer_norm: LayerNorm::new(h),
            })
            .collect();
        let out_fc = Linear::init(act_dim, h, rng);
        ScoreNet {
            spec,
            obs_dim,
            act_dim,
            embed,
            cond0,
            cond2,
            fc,
            blocks,
            out_fc,
            dropout: Dropout { p: 0.1 },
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

    /// The 2·fourier time features `[sin, cos]` for times `t`.
    pub fn fourier_features(&self, t: &[f32]) -> Mat {
        self.embed.forward(t)
    }

    /// The time embedding (output of the cond MLP) for times `t`.
    pub fn time_embedding(&self, t: &[f32]) -> Mat {
        let c1 = self.cond0.forward(&self.embed.forward(t));
        self.cond2.forward(&activation_forward(MISH, &c1))
    }

    /// ε̂ in evaluation mode (dropout off) for `x_t [act, B]`, `t [B]`, `s [obs, B]`: what the
    /// policy stage asks the frozen model every step. Keeps no tape (two activation buffers
    /// reused across the blocks); equal to [`ScoreNet::forward_tape`]'s output up to summation
    /// rounding.
    pub fn forward(&self, x_t: &Mat, t: &[f32], s: &Mat) -> Mat {
        let mut c = self.cond0.forward(&self.embed.forward(t));
        activation_in_place(MISH, &mut c);
        let input = vstack(&[x_t, s, &self.cond2.forward(&c)]);
        let mut h = self.fc.forward(&input);
        let mut ln = Mat::zeros(h.nrows(), h.ncols());
        let mut f1 = Mat::zeros(self.spec.ff, h.ncols());
        for b in &self.blocks {
            b.layer_norm.forward_into(&h, &mut ln);
            b.fc1.forward_into(&ln, &mut f1);
            activation_in_place(MISH, &mut f1);
            b.fc2.forward_add(&f1, &mut h);
        }
        activation_in_place(MISH, &mut h);
        self.out_fc.forward(&h)
    }

    /// Forward pass keeping what [`ScoreNet::backward`] needs; `train` draws dropout masks.
    pub fn forward_tape(
        &self,
        x_t: &Mat,
        t: &[f32],
        s: &Mat,
        train: Option<&mut Rng>,
    ) -> ScoreNetTape {
        self.run(x_t, t, s, train)
    }

    fn run(&self, x_t: &Mat, t: &[f32], s: &Mat, mut train: Option<&mut Rng>) -> ScoreNetTape {
        let emb = self.embed.forward(t);
        let c1 = self.cond0.forward(&emb);
        let m1 = activation_forward(MISH, &c1);
        let temb = self.cond2.forward(&m1);
        let input = vstack(&[x_t, s, &temb]);
        let mut h = self.fc.forward(&input);
        let mut blocks = Vec::with_capacity(self.blocks.len());
        for b in &self.blocks {
            let (d, mask) = match train.as_deref_mut() {
                Some(rng) => {
                    let (d, m) = self.dropout.forward_train(&h, rng);
                    (d, Some(m))
                }
                None => (h.clone(), None),
            };
            let (ln_out, ln) = b.layer_norm.forward(&d);
            let f1 = b.fc1.forward(&ln_out);
            let g = activation_forward(MISH, &f1);
            h += b.fc2.forward(&g);
            blocks.push(BlockTape {
                mask,
                ln,
                ln_out,
                f1,
                g,
            });
        }
        let o = activation_forward(MISH, &h);
        let output = self.out_fc.forward(&o);
        ScoreNetTape {
            emb,
            c1,
            m1,
            input,
            blocks,
            h,
            o,
            output,
        }
    }

    /// Accumulates every parameter gradient for d loss / d ε̂ = `dy`.
    pub fn backward(&mut self, tape: &ScoreNetTape, dy: &Mat) {
        self.out_fc.backward_params(&tape.o, dy);
        let do_ = self.out_fc.backward_input(dy);
        let mut dh = activation_backward(MISH, &tape.h, &do_);
        // each block is h + f(h): the identity path passes dh through, f adds its own term
        for (b, bt) in self.blocks.iter_mut().zip(&tape.blocks).rev() {
            b.fc2.backward_params(&bt.g, &dh);
            let dg = b.fc2.backward_input(&dh);
            let df1 = activation_backward(MISH, &bt.f1, &dg);
            b.fc1.backward_params(&bt.ln_out, &df1);
            let dln = b.fc1.backward_input(&df1);
            let dd = b.layer_norm.backward(&bt.ln, &dln);
            let dd = match &bt.mask {
                Some(m) => Dropout::backward(m, &dd),
                None => dd,
            };
            dh += dd;
        }
        self.fc.backward_params(&tape.input, &dh);
        let dinput = self.fc.backward_input(&dh);
        let skip = self.act_dim + self.obs_dim;
        let dtemb = dinput.rows(skip, self.spec.cond).into_owned();
        self.cond2.backward_params(&tape.m1, &dtemb);
        let dm1 = self.cond2.backward_input(&dtemb);
        let dc1 = activation_backward(MISH, &tape.c1, &dm1);
        self.cond0.backward_params(&tape.emb, &dc1);
    }

    /// Every trainable parameter (the Fourier frequencies and the unused `residual` layers
    /// are not trainable).
    pub fn params_mut(&mut self) -> Vec<&mut Param> {
        let mut p: Vec<&mut Param> = Vec::new();
        p.extend(self.cond0.params_mut());
        p.extend(self.cond2.params_mut());
        p.extend(self.fc.params_mut());
        for b in &mut self.blocks {
            p.extend(b.layer_norm.params_mut());
            p.extend(b.fc1.params_mut());
            p.extend(b.fc2.params_mut());
        }
        p.extend(self.out_fc.params_mut());
        p
    }

    /// Every trainable parameter, in the order of [`ScoreNet::params_mut`].
    pub fn params(&self) -> Vec<&Param> {
        let mut p: Vec<&Param> = Vec::new();
        p.extend(self.cond0.params());
        p.extend(self.cond2.params());
        p.extend(self.fc.params());
        for b in &self.blocks {
            p.extend(b.layer_norm.params());
            p.extend(b.fc1.params());
            p.extend(b.fc2.params());
        }
        p.extend(self.out_fc.params());
        p
    }

    /// Loads a validated behaviour component.
    pub fn from_component(
        c: &ComponentWeights<BehaviorSpec>,
        obs_dim: usize,
        act_dim: usize,
    ) -> Result<Self, LoadError> {
        let spec = *c.spec();
        let t = c.tensors();
        let (h, cd) = (spec.hidden, spec.cond);
        let w = tensor(t, "embed.0.W", &[spec.fourier])?;
        let mut blocks = Vec::with_capacity(spec.blocks);
        for i in 0..spec.blocks {
            let p = format!("main.blocks.{i}.");
            let mut layer_norm = LayerNorm::new(h);
            layer_norm
                .weight
                .value
                .copy_from_slice(&tensor(t, &format!("{p}layer_norm.weight"), &[h])?.data);
            layer_norm
                .bias
                .value
                .copy_from_slice(&tensor(t, &format!("{p}layer_norm.bias"), &[h])?.data);
            blocks.push(Block {
                layer_norm,
                fc1: load_linear(t, &format!("{p}fc1"), spec.ff, h)?,
                fc2: load_linear(t, &format!("{p}fc2"), h, spec.ff)?,
                residual: load_linear(t, &format!("{p}residual"), h, h)?,
            });
        }
        Ok(ScoreNet {
            spec,
            obs_dim,
            act_dim,
            embed: GaussianFourier { w: w.data.clone() },
            cond0: load_linear(t, "cond_model.0", cd, 2 * spec.fourier)?,
            cond2: load_linear(t, "cond_model.2", cd, cd)?,
            fc: load_linear(t, "main.fc", h, act_dim + obs_dim + cd)?,
            blocks,
            out_fc: load_linear(t, "main.out_fc", act_dim, h)?,
            dropout: Dropout { p: 0.1 },
        })
    }

    /// The network as a model file's `behavior` component.
    pub fn to_component(&self) -> Result<ComponentWeights<BehaviorSpec>, WeightsError> {
        let table = self.spec.tensors(self.obs_dim, self.act_dim);
        ComponentWeights::new("behavior", self.spec, &table, self.to_tensors())
    }

    /// The tensors under upstream names (without the `diffusion_behavior.` prefix).
    pub fn to_tensors(&self) -> BTreeMap<String, Tensor> {
        let mut out = BTreeMap::new();
        out.insert(
            "embed.0.W".into(),
            Tensor {
                shape: vec![self.embed.w.len()],
                data: self.embed.w.clone(),
            },
        );
        store_linear(&mut out, "cond_model.0", &self.cond0);
        store_linear(&mut out, "cond_model.2", &self.cond2);
        store_linear(&mut out, "main.fc", &self.fc);
        for (i, b) in self.blocks.iter().enumerate() {
            let p = format!("main.blocks.{i}.");
            for (name, v) in [
                ("weight", &b.layer_norm.weight),
                ("bias", &b.layer_norm.bias),
            ] {
                out.insert(
                    format!("{p}layer_norm.{name}"),
                    Tensor {
                        shape: vec![v.value.nrows()],
                        data: v.value.as_slice().to_vec(),
                    },
                );
            }
            store_linear(&mut out, &format!("{p}fc1"), &b.fc1);
            store_linear(&mut out, &format!("{p}fc2"), &b.fc2);
            store_linear(&mut out, &format!("{p}residual"), &b.residual);
        }
        store_linear(&mut out, "main.out_fc", &self.out_fc);
        out
    }
}
