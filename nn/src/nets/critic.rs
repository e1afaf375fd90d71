//! SRPO's IQL critic: twin Q on `[a, s]`, its Polyak target, and V on `s`.

use std::collections::BTreeMap;

use srpo_model_format::{Activation, ComponentWeights, CriticSpec, Tensor, WeightsError};

use srpo_infer::weights::{CriticWeights, TwinQWeights, critic_widths};

use super::{LoadError, Mlp};
use crate::layers::Param;
use crate::rng::Rng;
use crate::tensor::Mat;

/// Two independent Q networks; the critic's value is their minimum.
#[derive(Debug, Clone, PartialEq)]
pub struct TwinQ {
    /// First head.
    pub q1: Mlp,
    /// Second head.
    pub q2: Mlp,
}

impl TwinQ {
    /// Every parameter, q1 then q2.
    pub fn params_mut(&mut self) -> Vec<&mut Param> {
        let mut p = self.q1.params_mut();
        p.extend(self.q2.params_mut());
        p
    }

    /// Every parameter, q1 then q2.
    pub fn params(&self) -> Vec<&Param> {
        let mut p = self.q1.params();
        p.extend(self.q2.params());
        p
    }

    /// The current values as plain weights.
    pub fn to_weights(&self) -> TwinQWeights {
        TwinQWeights {
            q1: self.q1.to_weights(),
            q2: self.q2.to_weights(),
        }
    }

    /// `(q1, q2)` as `[1, batch]` rows for the critic input `[a; s]`.
    pub fn both(&self, input: &Mat) -> (Mat, Mat) {
        (self.q1.forward(input), self.q2.forward(input))
    }

    /// `min(q1, q2)` per sample.
    pub fn min(&self, input: &Mat) -> Mat {
        let (a, b) = self.both(input);
        a.zip_map(&b, f32::min)
    }
}

/// Q, its target and V, with upstream's state_dict names (`q0.q1.0.weight`, `q0_target.*`,
/// `vf.v.*`).
#[derive(Debug, Clone, PartialEq)]
pub struct IqlCritic {
    /// Online twin Q.
    pub q: TwinQ,
    /// Polyak-averaged target twin Q (SRPO's policy stage differentiates this one).
    pub q_target: TwinQ,
    /// State value.
    pub v: Mlp,
    /// Widths.
    pub spec: CriticSpec,
}

impl IqlCritic {
    /// PyTorch-initialised critic; the target starts as a copy of Q.
    pub fn init(spec: CriticSpec, obs_dim: usize, act_dim: usize, rng: &mut Rng) -> Self {
        let mlp = |rng: &mut Rng, input| {
            Mlp::init(
                &critic_widths(&spec, input),
                Activation::Relu,
                Activation::Identity,
                rng,
            )
        };
        let q = TwinQ {
            q1: mlp(rng, act_dim + obs_dim),
            q2: mlp(rng, act_dim + obs_dim),
        };
        let v = mlp(rng, obs_dim);
        IqlCritic {
            q_target: q.clone(),
            q,
            v,
            spec,
        }
    }

    /// Polyak update `target ← rate·online + (1 − rate)·target`.
    pub fn update_target(&mut self, rate: f32) {
        for (t, o) in self.q_target.params_mut().into_iter().zip(self.q.params()) {
            t.value
                .zip_apply(&o.value, |t, o| *t = rate * o + (1.0 - rate) * *t);
        }
    }

    /// Loads a validated critic component.
    pub fn from_component(
        c: &ComponentWeights<CriticSpec>,
        obs_dim: usize,
        act_dim: usize,
    ) -> Result<Self, LoadError> {
        let w = CriticWeights::from_component(c, obs_dim, act_dim)?;
        let twin = |t: &TwinQWeights| TwinQ {
            q1: Mlp::from_weights(&t.q1),
            q2: Mlp::from_weights(&t.q2),
        };
        Ok(IqlCritic {
            q: twin(&w.q),
            q_target: twin(&w.q_target),
            v: Mlp::from_weights(&w.v),
            spec: w.spec,
        })
    }

    /// The current values as plain weights.
    pub fn to_weights(&self) -> CriticWeights {
        CriticWeights {
            spec: self.spec,
            q: self.q.to_weights(),
            q_target: self.q_target.to_weights(),
            v: self.v.to_weights(),
        }
    }

    /// The critic as a model file's `critic` component, for observation and action widths
    /// `obs_dim`, `act_dim`.
    pub fn to_component(
        &self,
        obs_dim: usize,
        act_dim: usize,
    ) -> Result<ComponentWeights<CriticSpec>, WeightsError> {
        let table = self.spec.tensors(obs_dim, act_dim);
        ComponentWeights::new("critic", self.spec, &table, self.to_tensors())
    }

    /// The tensors under upstream names (without the `critic.` prefix).
    pub fn to_tensors(&self) -> BTreeMap<String, Tensor> {
        self.to_weights().to_tensors()
    }
}
