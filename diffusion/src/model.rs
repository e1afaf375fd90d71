//! What a sampler needs from its networks: a noise predictor evaluated on all candidates at one
//! time and one state, and a critic scoring all candidates, both into preallocated buffers.
//! Implemented for the learned networks packed for inference ([`PackedScoreNet`],
//! [`PackedTwinQ`]) and for the analytic [`GaussianMixture`] and [`QuadraticQ`] the tests use.

use srpo_infer::Mat;
use srpo_infer::mixture::GaussianMixture;
use srpo_infer::nets::{MlpScratch, PackedMlp, PackedScoreNet, ScoreNetScratch};
use srpo_infer::weights::TwinQWeights;

/// A noise predictor ε(x_t, t, s).
pub trait EpsModel: Send + Sync + 'static {
    /// Buffers for one batch size.
    type Scratch: Send + 'static;
    /// Buffers for `batch` candidates.
    fn scratch(&self, batch: usize) -> Self::Scratch;
    /// ε̂ `[A, B]` for the candidates `x [A, B]` at time `t`, all for the state `obs`.
    fn eps_into(&self, x: &Mat, t: f32, obs: &[f32], scratch: &mut Self::Scratch, out: &mut Mat);
}

/// A critic Q(s, a).
pub trait ActionValue: Send + Sync + 'static {
    /// Buffers for one batch size.
    type Scratch: Send + 'static;
    /// Buffers for `batch` candidates.
    fn scratch(&self, batch: usize) -> Self::Scratch;
    /// Q of each candidate column of `actions [A, B]` at `obs`, into `out [B]`.
    fn values_into(&self, obs: &[f32], actions: &Mat, scratch: &mut Self::Scratch, out: &mut [f32]);
}

impl EpsModel for PackedScoreNet {
    type Scratch = ScoreNetScratch;

    fn scratch(&self, batch: usize) -> ScoreNetScratch {
        ScoreNetScratch::new(self, batch)
    }

    fn eps_into(&self, x: &Mat, t: f32, obs: &[f32], scratch: &mut ScoreNetScratch, out: &mut Mat) {
        out.copy_from(self.forward_into(x, t, obs, scratch));
    }
}

/// The critic's twin Q packed for inference; its value is min(Q1, Q2), what every baseline
/// selects with (spec §10).
#[derive(Debug, Clone, PartialEq)]
pub struct PackedTwinQ {
    q1: PackedMlp,
    q2: PackedMlp,
}

impl PackedTwinQ {
    /// Packs both heads (the sampler uses the critic's target twin).
    pub fn new(q: &TwinQWeights) -> Self {
        PackedTwinQ {
            q1: PackedMlp::new(&q.q1),
            q2: PackedMlp::new(&q.q2),
        }
    }
}

/// Buffers for [`PackedTwinQ`]: the critic input `[a; s]` and each head's layers.
#[derive(Debug)]
pub struct TwinQScratch {
    input: Mat,
    q1: MlpScratch,
    q2: MlpScratch,
}

impl ActionValue for PackedTwinQ {
    type Scratch = TwinQScratch;

    fn scratch(&self, batch: usize) -> TwinQScratch {
        TwinQScratch {
            input: Mat::zeros(self.q1.in_dim(), batch),
            q1: MlpScratch::new(&self.q1, batch),
            q2: MlpScratch::new(&self.q2, batch),
        }
    }

    fn values_into(&self, obs: &[f32], actions: &Mat, w: &mut TwinQScratch, out: &mut [f32]) {
        let a = actions.nrows();
        for (j, mut col) in w.input.column_iter_mut().enumerate() {
            let col = col.as_mut_slice();
            col[..a].copy_from_slice(actions.column(j).as_slice());
            col[a..].copy_from_slice(obs);
        }
        let q1 = self.q1.forward_into(&w.input, &mut w.q1);
        let q2 = self.q2.forward_into(&w.input, &mut w.q2);
        for ((o, x), y) in out.iter_mut().zip(q1.iter()).zip(q2.iter()) {
            *o = x.min(*y);
        }
    }
}

impl EpsModel for GaussianMixture {
    type Scratch = ();

    fn scratch(&self, _batch: usize) {}

    /// The exact ε* (allocates per call: for tests, not for serving).
    fn eps_into(&self, x: &Mat, t: f32, _obs: &[f32], _: &mut (), out: &mut Mat) {
        for (j, col) in x.column_iter().enumerate() {
            let p: Vec<f64> = col.iter().map(|v| f64::from(*v)).collect();
            for (i, e) in self.eps(&p, f64::from(t)).into_iter().enumerate() {
                out[(i, j)] = e as f32;
            }
        }
    }
}

/// An analytic critic Q(a) = −scale·‖a − target‖² (state ignored), for selection tests.
#[derive(Debug, Clone, PartialEq)]
pub struct QuadraticQ {
    /// The best action.
    pub target: Vec<f32>,
    /// How steeply Q falls off.
    pub scale: f32,
}

impl ActionValue for QuadraticQ {
    type Scratch = ();

    fn scratch(&self, _batch: usize) {}

    fn values_into(&self, _obs: &[f32], actions: &Mat, _: &mut (), out: &mut [f32]) {
        for (o, col) in out.iter_mut().zip(actions.column_iter()) {
            *o = -self.scale
                * col
                    .iter()
                    .zip(&self.target)
                    .map(|(a, b)| (a - b) * (a - b))
                    .sum::<f32>();
        }
    }
}
