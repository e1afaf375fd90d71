//! What answers a request: the SRPO policy (one forward pass) or one of the diffusion-sampling
//! baselines over the model file's behaviour model and critic (`--policy idql|sfbc|dql`), so
//! both are served, and measured, through the same server.

use srpo_diffusion::{LearnedSampler, SampleError, SamplerConfig, SamplerKind};
use srpo_model_format::ModelFile;
use srpo_policy::{Kernel, KernelUnavailable, Policy, SPLIT_MIN_ROWS, SplitPolicy};

/// Which policy the server computes from a model file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PolicyKind {
    /// SRPO's deterministic policy: one MLP forward.
    Srpo,
    /// A diffusion sampler (spec §10).
    Sampler(SamplerKind),
}

impl PolicyKind {
    /// Every kind, SRPO first.
    pub const ALL: [PolicyKind; 4] = [
        PolicyKind::Srpo,
        PolicyKind::Sampler(SamplerKind::Idql),
        PolicyKind::Sampler(SamplerKind::Sfbc),
        PolicyKind::Sampler(SamplerKind::Dql),
    ];

    /// The command-line name: `srpo`, `idql`, `sfbc`, `dql`.
    pub fn name(self) -> &'static str {
        match self {
            PolicyKind::Srpo => "srpo",
            PolicyKind::Sampler(k) => k.name(),
        }
    }

    /// The kind of a command-line name.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == name)
    }
}

impl clap::ValueEnum for PolicyKind {
    fn value_variants<'a>() -> &'a [Self] {
        &PolicyKind::ALL
    }
    fn to_possible_value(&self) -> Option<clap::builder::PossibleValue> {
        Some(clap::builder::PossibleValue::new(self.name()))
    }
}

/// How the server turns a model file into what it runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ActorConfig {
    /// SRPO or a sampler.
    pub kind: PolicyKind,
    /// SRPO's forward kernel; `None` picks the fastest this CPU runs.
    pub kernel: Option<Kernel>,
    /// Samplers: candidates per state (`None`: the spec's N for the kind).
    pub candidates: Option<usize>,
    /// Samplers: DDPM steps or DPM-Solver evaluations (`None`: the spec's).
    pub steps: Option<usize>,
    /// Samplers: threads the candidates are split over, the serving thread included.
    pub threads: usize,
    /// Samplers: seed of the random stream.
    pub seed: u64,
    /// SRPO: threads a batch of [`SPLIT_MIN_ROWS`] or more observations is split over, the
    /// serving thread included.
    pub batch_threads: usize,
}

impl Default for ActorConfig {
    fn default() -> Self {
        ActorConfig {
            kind: PolicyKind::Srpo,
            kernel: None,
            candidates: None,
            steps: None,
            threads: 1,
            seed: 0,
            batch_threads: 1,
        }
    }
}

impl ActorConfig {
    /// The sampler configuration, for a sampler kind.
    pub fn sampler(&self) -> Option<SamplerConfig> {
        let PolicyKind::Sampler(kind) = self.kind else {
            return None;
        };
        let d = SamplerConfig::new(kind);
        Some(SamplerConfig {
            candidates: self.candidates.unwrap_or(d.candidates),
            steps: self.steps.unwrap_or(d.steps),
            threads: self.threads.max(1),
            seed: self.seed,
            ..d
        })
    }

    /// Why a valid model file cannot be served this way (a sampler needs the behaviour model
    /// and the critic), if it cannot.
    pub fn unservable(&self, model: &ModelFile) -> Option<&'static str> {
        match self.kind {
            PolicyKind::Srpo => None,
            PolicyKind::Sampler(_) if model.behavior.is_none() => {
                Some("no behaviour model (needed by the diffusion sampler)")
            }
            PolicyKind::Sampler(_) if model.critic.is_none() => {
                Some("no critic (needed by the diffusion sampler)")
            }
            PolicyKind::Sampler(_) => None,
        }
    }
}

/// Why a model could not be prepared.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PrepareError {
    /// The requested SRPO kernel does not run here.
    #[error(transparent)]
    Kernel(#[from] KernelUnavailable),
    /// The sampler could not be built.
    #[error(transparent)]
    Sampler(#[from] SampleError),
    /// The threads SRPO's batches are split over could not be started.
    #[error("starting the batch threads: {0}")]
    Spawn(#[source] std::io::Error),
}

/// A prepared model, ready for requests.
#[derive(Debug)]
pub enum Actor {
    /// SRPO's policy, its large batches split over `batch_threads`.
    Srpo(SplitPolicy),
    /// A diffusion sampler, with its buffers and threads.
    Sampler(LearnedSampler),
}

impl Actor {
    /// Prepares `model` as `config` says (off the request path: packing, threads).
    pub fn prepare(model: &ModelFile, config: &ActorConfig) -> Result<Self, PrepareError> {
        Ok(match config.sampler() {
            None => {
                let policy = match config.kernel {
                    Some(k) => Policy::with_kernel(&model.policy, k)?,
                    None => Policy::new(&model.policy),
                };
                let split = SplitPolicy::new(policy, config.batch_threads, "srpo-batch");
                Actor::Srpo(split.map_err(PrepareError::Spawn)?)
            }
            Some(s) => Actor::Sampler(LearnedSampler::from_model(model, s)?),
        })
    }

    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        match self {
            Actor::Srpo(p) => p.policy().obs_dim(),
            Actor::Sampler(s) => s.obs_dim(),
        }
    }

    /// Action width.
    pub fn act_dim(&self) -> usize {
        match self {
            Actor::Srpo(p) => p.policy().act_dim(),
            Actor::Sampler(s) => s.act_dim(),
        }
    }

    /// The action for `obs` into `action` (both of the model's widths; the caller checked
    /// them). An error is a bug to log, never the client's fault.
    pub fn act(&self, obs: &[f32], action: &mut [f32]) -> Result<(), String> {
        match self {
            Actor::Srpo(p) => p.policy().act(obs, action).map_err(|e| e.to_string()),
            Actor::Sampler(s) => s.act(obs, action).map_err(|e| e.to_string()),
        }
    }

    /// The actions of `count` observations, row-major `[count, obs_dim]` into
    /// `[count, act_dim]`, in one call: the SRPO policy multiplies the whole batch by each
    /// layer at once (split over its batch threads when large); the samplers take the rows in
    /// turn (what a batch saves them is the per-request transport).
    pub fn act_batch(&self, obs: &[f32], actions: &mut [f32]) -> Result<(), String> {
        let (o, a) = (self.obs_dim(), self.act_dim());
        if obs.len() / o.max(1) != actions.len() / a.max(1) {
            return Err(format!(
                "{} observation values for {} action values",
                obs.len(),
                actions.len()
            ));
        }
        match self {
            Actor::Srpo(p) => p.act_batch(obs, actions).map_err(|e| e.to_string()),
            Actor::Sampler(_) => {
                for (row, out) in obs.chunks_exact(o).zip(actions.chunks_exact_mut(a)) {
                    self.act(row, out)?;
                }
                Ok(())
            }
        }
    }

    /// What runs, for the log: the kernel, or the sampler and its N, steps and threads.
    pub fn describe(&self) -> String {
        match self {
            Actor::Srpo(p) => format!(
                "srpo, kernel {}, batches of {SPLIT_MIN_ROWS}+ on {} threads",
                p.policy().kernel(),
                p.threads()
            ),
            Actor::Sampler(s) => {
                let c = s.config();
                format!(
                    "{}, {} candidates, {} steps, {} threads",
                    c.kind.name(),
                    c.candidates,
                    c.steps,
                    c.threads
                )
            }
        }
    }
}
