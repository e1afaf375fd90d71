//! A diffusion-sampling policy: N candidates drawn from ε_ψ, scored by the critic, one
//! picked — with every buffer allocated once and the candidates split over worker threads.

use std::sync::{Arc, Mutex};

use srpo_infer::Mat;
use srpo_infer::nets::PackedScoreNet;
use srpo_infer::rng::Rng;
use srpo_infer::weights::{CriticWeights, LoadError, ScoreNetWeights};
use srpo_model_format::ModelFile;

use crate::ddpm::{self, Variant};
use crate::dpm_solver::Plan;
use crate::model::{ActionValue, EpsModel, PackedTwinQ};
use crate::schedule::Ddpm;
use crate::select;
use srpo_compute::team::{Job, Team, lock};

/// SfBC's softmax temperature on Q (spec §10.2).
const SFBC_SCALE: f64 = 100.0;
/// Candidates SfBC averages for locomotion.
const SFBC_PICKS: usize = 4;
/// DPM-Solver's order for SfBC.
const SFBC_ORDER: usize = 3;

/// The diffusion baselines of spec §10.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SamplerKind {
    /// IDQL: DDPM with √β noise, argmax of min twin-Q.
    Idql,
    /// SfBC-style: DPM-Solver-3 singlestep, 4 of softmax(100·Q) without replacement, averaged.
    Sfbc,
    /// Diffusion-QL-style: DDPM with the posterior variance, one draw from softmax(Q).
    Dql,
}

impl SamplerKind {
    /// Every kind.
    pub const ALL: [SamplerKind; 3] = [SamplerKind::Idql, SamplerKind::Sfbc, SamplerKind::Dql];

    /// The command-line name.
    pub fn name(self) -> &'static str {
        match self {
            SamplerKind::Idql => "idql",
            SamplerKind::Sfbc => "sfbc",
            SamplerKind::Dql => "dql",
        }
    }

    /// The kind of a command-line name.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == name)
    }

    /// The spec's candidates per state: IDQL 64, SfBC 32, Diffusion-QL 50.
    pub fn default_candidates(self) -> usize {
        match self {
            SamplerKind::Idql => 64,
            SamplerKind::Sfbc => 32,
            SamplerKind::Dql => 50,
        }
    }

    /// The spec's steps: DDPM T = 5 for IDQL and Diffusion-QL, 15 NFE for SfBC.
    pub fn default_steps(self) -> usize {
        match self {
            SamplerKind::Sfbc => 15,
            SamplerKind::Idql | SamplerKind::Dql => 5,
        }
    }
}

/// How a sampler runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SamplerConfig {
    /// Which baseline.
    pub kind: SamplerKind,
    /// Candidates per state (N).
    pub candidates: usize,
    /// DDPM steps T, or DPM-Solver model evaluations.
    pub steps: usize,
    /// Threads the candidates are split over (the caller's included).
    pub threads: usize,
    /// Seed of the sampler's random stream.
    pub seed: u64,
    /// IDQL only: clip x to [−1, 1] after every DDPM step (IDQL's `clip_sampler`, default on).
    pub clip_sampler: bool,
}

impl SamplerConfig {
    /// The spec's N and steps for `kind`, one thread, seed 0.
    pub fn new(kind: SamplerKind) -> Self {
        SamplerConfig {
            kind,
            candidates: kind.default_candidates(),
            steps: kind.default_steps(),
            threads: 1,
            seed: 0,
            clip_sampler: true,
        }
    }
}

/// Why a sampler cannot be built or cannot answer.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SampleError {
    /// The model file stores no behaviour model.
    #[error("the model file has no behaviour model; a diffusion sampler needs one")]
    NoBehavior,
    /// The model file stores no critic.
    #[error("the model file has no critic; a diffusion sampler needs one to select with")]
    NoCritic,
    /// A stored network does not fit.
    #[error("loading the {what}: {error}")]
    Load {
        /// Which network.
        what: &'static str,
        /// The tensor at fault.
        error: LoadError,
    },
    /// Zero candidates, steps or threads.
    #[error("invalid sampler configuration: {0}")]
    Config(&'static str),
    /// A worker thread could not be started.
    #[error("starting the sampler's threads: {0}")]
    Spawn(std::io::Error),
    /// The observation has the wrong length.
    #[error("observation has {got} values, the model takes {expected}")]
    ObsLen {
        /// Expected length.
        expected: usize,
        /// Given length.
        got: usize,
    },
    /// The action buffer has the wrong length.
    #[error("action buffer has {got} values, the model gives {expected}")]
    ActLen {
        /// Expected length.
        expected: usize,
        /// Given length.
        got: usize,
    },
    /// A worker thread panicked (a bug); the sampler keeps working.
    #[error("a sampler thread panicked")]
    Worker,
}

/// The networks and the precomputed schedule, shared by every chunk.
#[derive(Debug)]
struct Shared<E, Q> {
    eps: E,
    q: Q,
    kind: SamplerKind,
    clip_sampler: bool,
    ddpm: Ddpm,
    plan: Plan,
}

/// One thread's share of the candidates and all its buffers.
struct Chunk<E: EpsModel, Q: ActionValue> {
    shared: Arc<Shared<E, Q>>,
    obs: Vec<f32>,
    /// The candidates `[A, n]`: x_T on input, the samples on output.
    x: Mat,
    /// Standard normals for every DDPM step, `steps × A × n`.
    noise: Vec<f32>,
    evals: Vec<Mat>,
    tmp: Mat,
    eps_scratch: E::Scratch,
    q_scratch: Q::Scratch,
    q: Vec<f32>,
}

impl<E: EpsModel, Q: ActionValue> Job for Chunk<E, Q> {
    fn run(&mut self) {
        let Chunk {
            shared,
            obs,
            x,
            noise,
            evals,
            tmp,
            eps_scratch,
            q_scratch,
            q,
        } = self;
        let sh = &**shared;
        match sh.kind {
            SamplerKind::Idql | SamplerKind::Dql => {
                let variant = if sh.kind == SamplerKind::Idql {
                    Variant::Idql {
                        clip: sh.clip_sampler,
                    }
                } else {
                    Variant::DiffusionQl
                };
                let len = x.len();
                for k in (0..sh.ddpm.steps()).rev() {
                    let t = sh.ddpm.times[k] as f32;
                    sh.eps.eps_into(x, t, obs, eps_scratch, &mut evals[0]);
                    let z = &noise[k * len..(k + 1) * len];
                    ddpm::step(&sh.ddpm, variant, k, x, &evals[0], z);
                }
            }
            SamplerKind::Sfbc => {
                sh.plan.run(x, evals, tmp, |x, t, out| {
                    sh.eps.eps_into(x, t, obs, eps_scratch, out)
                });
            }
        }
        ddpm::finish(x);
        sh.q.values_into(obs, x, q_scratch, q);
    }
}

/// The mutable side of a sampler: its threads' chunks, random stream and selection scratch.
struct Runtime<E: EpsModel, Q: ActionValue> {
    team: Team<Chunk<E, Q>>,
    rng: Rng,
    q: Vec<f32>,
    weights: Vec<f64>,
    sorted: Vec<f64>,
    picks: Vec<usize>,
    uniforms: Vec<f64>,
}

/// A diffusion-sampling policy over a noise predictor `E` and a critic `Q`.
pub struct DiffusionPolicy<E: EpsModel, Q: ActionValue> {
    config: SamplerConfig,
    obs_dim: usize,
    act_dim: usize,
    runtime: Mutex<Runtime<E, Q>>,
}

impl<E: EpsModel, Q: ActionValue> std::fmt::Debug for DiffusionPolicy<E, Q> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DiffusionPolicy")
            .field("config", &self.config)
            .field("obs_dim", &self.obs_dim)
            .field("act_dim", &self.act_dim)
            .finish_non_exhaustive()
    }
}

/// The sampler the server runs: the stored behaviour model and the critic's target twin Q.
pub type LearnedSampler = DiffusionPolicy<PackedScoreNet, PackedTwinQ>;

impl LearnedSampler {
    /// The sampler over a model file's behaviour model and critic.
    pub fn from_model(model: &ModelFile, config: SamplerConfig) -> Result<Self, SampleError> {
        let (s, a) = (model.policy.obs_dim(), model.policy.act_dim());
        let b = model.behavior.as_ref().ok_or(SampleError::NoBehavior)?;
        let c = model.critic.as_ref().ok_or(SampleError::NoCritic)?;
        let load = |what| move |error| SampleError::Load { what, error };
        let eps = ScoreNetWeights::from_component(b, s, a).map_err(load("behaviour model"))?;
        let critic = CriticWeights::from_component(c, s, a).map_err(load("critic"))?;
        let (eps, q) = (
            PackedScoreNet::new(&eps),
            PackedTwinQ::new(&critic.q_target),
        );
        DiffusionPolicy::new(eps, q, s, a, config)
    }
}

impl<E: EpsModel, Q: ActionValue> DiffusionPolicy<E, Q> {
    /// A sampler with all its buffers and threads; nothing is allocated per request after this.
    pub fn new(
        eps: E,
        q: Q,
        obs_dim: usize,
        act_dim: usize,
        config: SamplerConfig,
    ) -> Result<Self, SampleError> {
        if config.candidates == 0 {
            return Err(SampleError::Config("candidates must be at least 1"));
        }
        if config.steps == 0 {
            return Err(SampleError::Config("steps must be at least 1"));
        }
        if config.threads == 0 {
            return Err(SampleError::Config("threads must be at least 1"));
        }
        let n = config.candidates;
        let threads = config.threads.min(n);
        let plan = Plan::singlestep(config.steps, SFBC_ORDER);
        let shared = Arc::new(Shared {
            eps,
            q,
            kind: config.kind,
            clip_sampler: config.clip_sampler,
            ddpm: Ddpm::vp(config.steps),
            plan,
        });
        let order = shared.plan.max_order();
        let chunks = (0..threads)
            .map(|c| {
                let size = n / threads + usize::from(c < n % threads);
                Chunk {
                    obs: vec![0.0; obs_dim],
                    x: Mat::zeros(act_dim, size),
                    noise: vec![0.0; config.steps * act_dim * size],
                    evals: (0..order).map(|_| Mat::zeros(act_dim, size)).collect(),
                    tmp: Mat::zeros(act_dim, size),
                    eps_scratch: shared.eps.scratch(size),
                    q_scratch: shared.q.scratch(size),
                    q: vec![0.0; size],
                    shared: shared.clone(),
                }
            })
            .collect();
        let team = Team::new(chunks, "srpo-sampler").map_err(SampleError::Spawn)?;
        let picks = if config.kind == SamplerKind::Sfbc {
            SFBC_PICKS.min(n)
        } else {
            1
        };
        Ok(DiffusionPolicy {
            config: SamplerConfig { threads, ..config },
            obs_dim,
            act_dim,
            runtime: Mutex::new(Runtime {
                team,
                rng: Rng::new(config.seed),
                q: vec![0.0; n],
                weights: vec![0.0; n],
                sorted: vec![0.0; n],
                picks: vec![0; picks],
                uniforms: vec![0.0; picks],
            }),
        })
    }

    /// How it runs (threads capped at the candidates).
    pub fn config(&self) -> &SamplerConfig {
        &self.config
    }

    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Action width.
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// Draws the candidates for `obs` and scores them; the caller reads them from the chunks.
    fn sample(&self, rt: &mut Runtime<E, Q>, obs: &[f32]) -> Result<(), SampleError> {
        if obs.len() != self.obs_dim {
            return Err(SampleError::ObsLen {
                expected: self.obs_dim,
                got: obs.len(),
            });
        }
        let Runtime { team, rng, .. } = rt;
        // every random number is drawn here in one order (x_T, then each step's noise, over
        // all candidates), so the samples do not depend on the thread count
        for c in team.jobs() {
            let mut c = lock(c);
            c.obs.copy_from_slice(obs);
            rng.fill_normal(c.x.as_mut_slice());
        }
        if self.config.kind != SamplerKind::Sfbc {
            for k in (0..self.config.steps).rev() {
                for c in team.jobs() {
                    let mut c = lock(c);
                    let len = c.x.len();
                    rng.fill_normal(&mut c.noise[k * len..(k + 1) * len]);
                }
            }
        }
        team.run().map_err(|_| SampleError::Worker)
    }

    /// The action for `obs` into `action` (both of the model's widths).
    pub fn act(&self, obs: &[f32], action: &mut [f32]) -> Result<(), SampleError> {
        if action.len() != self.act_dim {
            return Err(SampleError::ActLen {
                expected: self.act_dim,
                got: action.len(),
            });
        }
        let mut guard = lock(&self.runtime);
        let rt = &mut *guard;
        self.sample(rt, obs)?;
        let mut at = 0;
        for c in rt.team.jobs() {
            let c = lock(c);
            rt.q[at..at + c.q.len()].copy_from_slice(&c.q);
            at += c.q.len();
        }
        for u in &mut rt.uniforms {
            *u = rt.rng.uniform_f64();
        }
        match self.config.kind {
            SamplerKind::Idql => rt.picks[0] = select::argmax(&rt.q),
            SamplerKind::Dql => {
                rt.picks[0] = select::softmax_sample(&rt.q, rt.uniforms[0], &mut rt.weights)
            }
            SamplerKind::Sfbc => select::softmax_without_replacement(
                &rt.q,
                SFBC_SCALE,
                &rt.uniforms,
                &mut rt.weights,
                &mut rt.sorted,
                &mut rt.picks,
            ),
        }
        action.fill(0.0);
        for &p in &rt.picks {
            self.candidate(rt, p, |i, v| action[i] += v);
        }
        let inv = 1.0 / rt.picks.len() as f32;
        action.iter_mut().for_each(|a| *a *= inv);
        Ok(())
    }

    /// Calls `f(dim, value)` for every value of candidate `index` of the last sample.
    fn candidate(&self, rt: &Runtime<E, Q>, mut index: usize, mut f: impl FnMut(usize, f32)) {
        for c in rt.team.jobs() {
            let c = lock(c);
            if index < c.x.ncols() {
                c.x.column(index)
                    .iter()
                    .enumerate()
                    .for_each(|(i, v)| f(i, *v));
                return;
            }
            index -= c.x.ncols();
        }
    }

    /// All N candidates for `obs` before selection, `[A, N]`, and their Q values (for tests
    /// and for looking at what the sampler proposes).
    pub fn candidates(&self, obs: &[f32]) -> Result<(Mat, Vec<f32>), SampleError> {
        let mut guard = lock(&self.runtime);
        let rt = &mut *guard;
        self.sample(rt, obs)?;
        let n = self.config.candidates;
        let mut out = Mat::zeros(self.act_dim, n);
        let mut q = Vec::with_capacity(n);
        let mut at = 0;
        for c in rt.team.jobs() {
            let c = lock(c);
            out.columns_mut(at, c.x.ncols()).copy_from(&c.x);
            q.extend_from_slice(&c.q);
            at += c.x.ncols();
        }
        Ok((out, q))
    }
}
