//! The diffusion behaviour model ε_ψ(x_t, t, s): SRPO's `ScoreNet_IDQL`.
//!
//! Fourier time features → cond MLP (Mish) → concat `[x_t, s, t_emb]` → Linear → residual
//! blocks `h + fc2(mish(fc1(LN(dropout(h)))))` → Mish → Linear. Each block also owns an unused
//! `residual` Linear that upstream checkpoints carry; it is kept so files round-trip.

use std::collections::BTreeMap;

use srpo_model_format::{Activation, BehaviorSpec, ComponentWeights, Tensor, WeightsError};

use srpo_infer::nets::PackedScoreNet;
use srpo_infer::weights::{BlockWeights, ScoreNetWeights};

use super::LoadError;
use crate::layers::{
    Dropout, GaussianFourier, Grads, LayerNorm, LayerNormCache, Linear, Param, Params,
    activation_backward, activation_forward, activation_in_place, with_own_grads,
};
use crate::rng::Rng;
use crate::tensor::{BLOCK_COLS, Mat, vstack};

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

/// The dropout masks of one training pass: a seed per residual block
/// ([`ScoreNet::draw_masks`]) and the batch column of the pass's first sample, so that a part
/// of a batch is masked as the same columns of the whole batch would be.
#[derive(Debug, Clone, Copy)]
pub struct Masks<'a> {
    /// One seed per residual block.
    pub seeds: &'a [u64],
    /// The column of the pass's first sample in the whole batch (a multiple of
    /// [`BLOCK_COLS`]).
    pub first_sample: usize,
}

#[derive(Debug, Clone)]
struct BlockTape {
    mask: Option<Mat>,
    ln: LayerNormCache,
    ln_out: Mat,
    f1: Mat,
    g: Mat,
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
        let m1 = self.cond0.forward_act(&self.embed.forward(t), MISH).1;
        self.cond2.forward(&m1)
    }

    /// ε̂ in evaluation mode (dropout off) for `x_t [act, B]`, `t [B]`, `s [obs, B]`: what the
    /// policy stage asks the frozen model every step. Keeps no tape (two activation buffers
    /// reused across the blocks); equal to [`ScoreNet::forward_tape`]'s output up to summation
    /// rounding.
    pub fn forward(&self, x_t: &Mat, t: &[f32], s: &Mat) -> Mat {
        let c = self.cond0.forward_act(&self.embed.forward(t), MISH).1;
        let input = vstack(&[x_t, s, &self.cond2.forward(&c)]);
        let mut h = self.fc.forward(&input);
        let mut ln = Mat::zeros(h.nrows(), h.ncols());
        let mut f1 = Mat::zeros(self.spec.ff, h.ncols());
        let mut g = Mat::zeros(self.spec.ff, h.ncols());
        for b in &self.blocks {
            b.layer_norm.forward_into(&h, &mut ln);
            b.fc1.forward_act_into(&ln, MISH, &mut f1, &mut g);
            b.fc2.forward_add(&g, &mut h);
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
        let seeds = train.map(|rng| self.draw_masks(rng));
        let masks = seeds.as_deref().map(|seeds| Masks {
            seeds,
            first_sample: 0,
        });
        self.forward_tape_masked(x_t, t, s, masks)
    }

    /// The seeds of one training pass's dropout masks, drawn from `rng` as
    /// [`ScoreNet::forward_tape`] draws them.
    pub fn draw_masks(&self, rng: &mut Rng) -> Vec<u64> {
        self.blocks.iter().map(|_| rng.next_u64()).collect()
    }

    /// [`ScoreNet::forward_tape`] with the masks drawn already (`None`: evaluation mode).
    ///
    /// # Panics
    /// If `masks` has not one seed per block or its first sample is not at a block of
    /// [`BLOCK_COLS`] (a programming error).
    pub fn forward_tape_masked(
        &self,
        x_t: &Mat,
        t: &[f32],
        s: &Mat,
        masks: Option<Masks>,
    ) -> ScoreNetTape {
        if let Some(m) = masks {
            assert!(
                m.seeds.len() == self.blocks.len() && m.first_sample % BLOCK_COLS == 0,
                "dropout masks for {} blocks from sample {}",
                m.seeds.len(),
                m.first_sample
            );
        }
        let emb = self.embed.forward(t);
        let (c1, m1) = self.cond0.forward_act(&emb, MISH);
        let temb = self.cond2.forward(&m1);
        let input = vstack(&[x_t, s, &temb]);
        let mut h = self.fc.forward(&input);
        let mut blocks = Vec::with_capacity(self.blocks.len());
        for (i, b) in self.blocks.iter().enumerate() {
            let (d, mask) = match masks {
                Some(m) => {
                    let first_block = m.first_sample / BLOCK_COLS;
                    let (d, m) = self.dropout.forward_seeded(&h, m.seeds[i], first_block);
                    (d, Some(m))
                }
                None => (h.clone(), None),
            };
            let (ln_out, ln) = b.layer_norm.forward(&d);
            let (f1, g) = b.fc1.forward_act(&ln_out, MISH);
            b.fc2.forward_add(&g, &mut h);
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
        with_own_grads(self, |net, grads| net.backward_into(tape, dy, grads));
    }

    /// [`ScoreNet::backward`] into gradient buffers shaped like [`ScoreNet::params`] and kept
    /// apart from the network: a second part of a batch, run on another thread on the same
    /// weights.
    ///
    /// # Panics
    /// If `grads` is not shaped like this network's parameters (a programming error).
    pub fn backward_into(&self, tape: &ScoreNetTape, dy: &Mat, grads: &mut Grads) {
        // where each layer's two tensors sit in `params()`' order
        let block = |i: usize| 6 + 6 * i;
        let out = block(self.blocks.len());
        Linear::accumulate_grads(&tape.o, dy, grads.pair(out));
        let do_ = self.out_fc.backward_input(dy);
        let mut dh = activation_backward(MISH, &tape.h, do_);
        // each block is h + f(h): the identity path passes dh through, f adds its own term
        for (i, (b, bt)) in self.blocks.iter().zip(&tape.blocks).enumerate().rev() {
            Linear::accumulate_grads(&bt.g, &dh, grads.pair(block(i) + 4));
            let dg = b.fc2.backward_input(&dh);
            let df1 = activation_backward(MISH, &bt.f1, dg);
            Linear::accumulate_grads(&bt.ln_out, &df1, grads.pair(block(i) + 2));
            let dln = b.fc1.backward_input(&df1);
            let dd = b
                .layer_norm
                .backward_into(&bt.ln, &dln, grads.pair(block(i)));
            let dd = match &bt.mask {
                Some(m) => Dropout::backward(m, dd),
                None => dd,
            };
            dh += dd;
        }
        Linear::accumulate_grads(&tape.input, &dh, grads.pair(4));
        let dinput = self.fc.backward_input(&dh);
        let skip = self.act_dim + self.obs_dim;
        let dtemb = dinput.rows(skip, self.spec.cond).into_owned();
        Linear::accumulate_grads(&tape.m1, &dtemb, grads.pair(2));
        let dm1 = self.cond2.backward_input(&dtemb);
        let dc1 = activation_backward(MISH, &tape.c1, dm1);
        Linear::accumulate_grads(&tape.emb, &dc1, grads.pair(0));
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
        Ok(Self::from_weights(&ScoreNetWeights::from_component(
            c, obs_dim, act_dim,
        )?))
    }

    /// From plain weights.
    pub fn from_weights(w: &ScoreNetWeights) -> Self {
        ScoreNet {
            spec: w.spec,
            obs_dim: w.obs_dim,
            act_dim: w.act_dim,
            embed: GaussianFourier {
                w: w.fourier.clone(),
            },
            cond0: Linear::from_weights(&w.cond0),
            cond2: Linear::from_weights(&w.cond2),
            fc: Linear::from_weights(&w.fc),
            blocks: w
                .blocks
                .iter()
                .map(|b| Block {
                    layer_norm: LayerNorm::from_weights(&b.layer_norm),
                    fc1: Linear::from_weights(&b.fc1),
                    fc2: Linear::from_weights(&b.fc2),
                    residual: Linear::from_weights(&b.residual),
                })
                .collect(),
            out_fc: Linear::from_weights(&w.out_fc),
            dropout: Dropout { p: 0.1 },
        }
    }

    /// The current values as plain weights.
    pub fn to_weights(&self) -> ScoreNetWeights {
        ScoreNetWeights {
            spec: self.spec,
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            fourier: self.embed.w.clone(),
            cond0: self.cond0.to_weights(),
            cond2: self.cond2.to_weights(),
            fc: self.fc.to_weights(),
            blocks: self
                .blocks
                .iter()
                .map(|b| BlockWeights {
                    layer_norm: b.layer_norm.to_weights(),
                    fc1: b.fc1.to_weights(),
                    fc2: b.fc2.to_weights(),
                    residual: b.residual.to_weights(),
                })
                .collect(),
            out_fc: self.out_fc.to_weights(),
        }
    }

    /// The network in evaluation mode, frozen and packed for inference.
    pub fn pack(&self) -> PackedScoreNet {
        PackedScoreNet::new(&self.to_weights())
    }

    /// The network as a model file's `behavior` component.
    pub fn to_component(&self) -> Result<ComponentWeights<BehaviorSpec>, WeightsError> {
        let table = self.spec.tensors(self.obs_dim, self.act_dim);
        ComponentWeights::new("behavior", self.spec, &table, self.to_tensors())
    }

    /// The tensors under upstream names (without the `diffusion_behavior.` prefix).
    pub fn to_tensors(&self) -> BTreeMap<String, Tensor> {
        self.to_weights().to_tensors()
    }
}

impl Params for ScoreNet {
    fn params(&self) -> Vec<&Param> {
        ScoreNet::params(self)
    }

    fn params_mut(&mut self) -> Vec<&mut Param> {
        ScoreNet::params_mut(self)
    }
}
