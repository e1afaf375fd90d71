//! Presets (how long and how big), upstream's per-task defaults (β, expectile, AntMaze
//! switches), and the resolved configuration of a run.

use srpo_model_format::{BehaviorSpec, CriticSpec};

use crate::data::RewardScale;
use crate::stages::baselines::AwrConfig;
use crate::stages::policy::{GuidanceNorm, Objective, PolicyLoss, SrpoConfig, Twin, Weighting};

/// Steps and batch size of one stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StagePlan {
    /// Gradient steps.
    pub steps: u64,
    /// Batch size.
    pub batch: usize,
}

/// A named bundle of stage lengths and network sizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Preset {
    /// Small networks, a few thousand steps: seconds to a minute, for tests and demos.
    Tiny,
    /// The paper's networks, step counts cut to under an hour on a 2-core CPU (47 min measured).
    Small,
    /// The official code's networks, batch sizes and step counts (2M / 1.5M / 1M).
    Paper,
}

/// Everything a preset decides.
#[derive(Debug, Clone, PartialEq)]
pub struct PresetValues {
    /// Stage 1.
    pub behavior: StagePlan,
    /// Stage 2.
    pub critic: StagePlan,
    /// Stage 3.
    pub policy: StagePlan,
    /// Behaviour-model widths.
    pub behavior_spec: BehaviorSpec,
    /// Critic widths.
    pub critic_spec: CriticSpec,
    /// Policy hidden widths (locomotion; AntMaze doubles the depth as upstream).
    pub policy_hidden: usize,
    /// A model version is written every this many policy steps (and at the end).
    pub save_every: u64,
}

impl Preset {
    /// The values of the preset.
    pub fn values(self) -> PresetValues {
        match self {
            Preset::Tiny => PresetValues {
                behavior: StagePlan {
                    steps: 3_000,
                    batch: 256,
                },
                critic: StagePlan {
                    steps: 3_000,
                    batch: 256,
                },
                policy: StagePlan {
                    steps: 2_000,
                    batch: 256,
                },
                behavior_spec: BehaviorSpec {
                    fourier: 16,
                    cond: 64,
                    hidden: 128,
                    blocks: 2,
                    ff: 256,
                },
                critic_spec: CriticSpec {
                    hidden: 128,
                    layers: 2,
                },
                policy_hidden: 128,
                save_every: 500,
            },
            Preset::Small => PresetValues {
                behavior: StagePlan {
                    steps: 40_000,
                    batch: 256,
                },
                critic: StagePlan {
                    steps: 200_000,
                    batch: 256,
                },
                policy: StagePlan {
                    steps: 60_000,
                    batch: 256,
                },
                behavior_spec: BehaviorSpec::default(),
                critic_spec: CriticSpec::default(),
                policy_hidden: 256,
                save_every: 10_000,
            },
            Preset::Paper => PresetValues {
                behavior: StagePlan {
                    steps: 2_000_000,
                    batch: 2048,
                },
                critic: StagePlan {
                    steps: 1_500_000,
                    batch: 256,
                },
                policy: StagePlan {
                    steps: 1_000_000,
                    batch: 256,
                },
                behavior_spec: BehaviorSpec::default(),
                critic_spec: CriticSpec::default(),
                policy_hidden: 256,
                save_every: 20_000,
            },
        }
    }
}

/// Upstream's β per D4RL task (`temperature_coefficients`); the `-v2` suffix is optional.
const BETA_TABLE: &[(&str, f32)] = &[
    ("halfcheetah-medium-expert", 0.01),
    ("hopper-medium-expert", 0.01),
    ("walker2d-medium-expert", 0.1),
    ("halfcheetah-medium-replay", 0.2),
    ("hopper-medium-replay", 0.2),
    ("walker2d-medium-replay", 0.5),
    ("halfcheetah-medium", 0.2),
    ("hopper-medium", 0.05),
    ("walker2d-medium", 0.05),
    ("antmaze-umaze-diverse", 0.04),
    ("antmaze-umaze", 0.02),
    ("antmaze-medium-play", 0.08),
    ("antmaze-medium-diverse", 0.05),
    ("antmaze-large-play", 0.06),
    ("antmaze-large-diverse", 0.05),
];

/// β in Q units (no guidance normalisation) when the task is not in upstream's table.
pub const DEFAULT_BETA: f32 = 0.05;

/// The largest β [`beta_from_coverage`] gives. Data whose actions fill the action box at
/// every state (coverage near 1) would otherwise get an unbounded β, a policy that follows
/// the critic alone. On the five broad sets measured (coverage 1.0–2.7: Hopper's and
/// Walker2d's replay buffers, three Pendulum sets) 0.5 is within 1.1 normalized points of the
/// best β tried on each, where 1 was 3.3 under on Hopper's buffer (docs/QUALITY.md).
pub const COVERAGE_BETA_MAX: f32 = 0.5;

/// β of the default outside AntMaze, where ∇ₐQ is divided by its batch RMS
/// ([`GuidanceNorm::Batch`]): 1 ÷ (coverage − 1), the inverse of how much more the behaviour
/// model's ε-loss is at actions drawn uniformly from the box than at the data's own
/// ([`crate::stages::policy::EpsLevels::coverage`]), at most [`COVERAGE_BETA_MAX`].
///
/// ∇ₐQ is fitted on the data's actions only, so how far it can be followed depends on how
/// much of the box the data leave out at a state: for a Gaussian behaviour, coverage − 1 is
/// about the box's mean square distance from the mode over the data's spread, minus one. One
/// policy's data (halfcheetah-medium, coverage 12–14) get about 0.08, a replay buffer (6)
/// 0.2, half-random data (2.6) 0.6, random actions the maximum (docs/QUALITY.md).
pub fn beta_from_coverage(coverage: f32) -> f32 {
    if coverage > 1.0 {
        (1.0 / (coverage - 1.0)).min(COVERAGE_BETA_MAX)
    } else {
        COVERAGE_BETA_MAX
    }
}

/// How the policy stage's β is set.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Beta {
    /// This number: `--beta`, or upstream's table under `--guidance-norm off|sample`.
    Given(f32),
    /// [`beta_from_coverage`], measured on the behaviour model when the policy stage starts:
    /// the default under `--guidance-norm batch`.
    Coverage,
    /// [`Beta::Coverage`] once measured: the coverage and the β it gave.
    Measured {
        /// The behaviour model's coverage of the action box.
        coverage: f32,
        /// [`beta_from_coverage`] of it.
        beta: f32,
    },
}

impl Beta {
    /// The number, once known.
    pub fn value(self) -> Option<f32> {
        match self {
            Beta::Given(b) | Beta::Measured { beta: b, .. } => Some(b),
            Beta::Coverage => None,
        }
    }
}

impl std::fmt::Display for Beta {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Beta::Given(b) => write!(f, "{b}"),
            Beta::Coverage => write!(f, "from the data's coverage"),
            Beta::Measured { coverage, beta } => write!(f, "{beta} (coverage {coverage})"),
        }
    }
}

/// β of the generated 2D bandits (`bandit-*`; not upstream's): their rewards lie in [0, 1],
/// so ∇ₐQ is small next to the score term and a larger β lets the policy pick the best mode.
pub const BANDIT_BETA: f32 = 0.2;

/// Upstream's β for a task name (exact match after removing a `-v<N>` suffix); the bandits'
/// [`BANDIT_BETA`].
pub fn beta_for_task(task: &str) -> Option<f32> {
    if task.starts_with("bandit-") {
        return Some(BANDIT_BETA);
    }
    let base = match task.rsplit_once("-v") {
        Some((b, v)) if v.chars().all(|c| c.is_ascii_digit()) => b,
        _ => task,
    };
    BETA_TABLE.iter().find(|(t, _)| *t == base).map(|(_, b)| *b)
}

/// Where a default β came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BetaOrigin {
    /// [`Beta::Coverage`]: batch-normalised guidance needs no table.
    Coverage,
    /// Upstream's table, or the bandits' β.
    Table,
    /// [`DEFAULT_BETA`]: the task is not in upstream's table (worth a warning).
    NotInTable,
}

/// β when none is given and where it came from: [`Beta::Coverage`] for batch-normalised
/// guidance, else upstream's table (its units: Q without normalisation, or
/// per-sample-normalised ∇ₐQ on AntMaze), [`DEFAULT_BETA`] for a task not in it.
pub fn default_beta(task: &str, norm: GuidanceNorm) -> (Beta, BetaOrigin) {
    match norm {
        GuidanceNorm::Batch => (Beta::Coverage, BetaOrigin::Coverage),
        GuidanceNorm::Off | GuidanceNorm::Sample => match beta_for_task(task) {
            Some(b) => (Beta::Given(b), BetaOrigin::Table),
            None => (Beta::Given(DEFAULT_BETA), BetaOrigin::NotInTable),
        },
    }
}

/// Whether upstream treats the task as AntMaze (τ 0.9, 4 policy layers, RMS-normalised ∇Q,
/// r − 1).
pub fn is_antmaze(task: &str) -> bool {
    task.contains("maze")
}

/// A fully resolved run.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainConfig {
    /// Task name (the dataset file stem unless given).
    pub task: String,
    /// Lengths and sizes.
    pub preset: PresetValues,
    /// Seed of every random draw.
    pub seed: u64,
    /// What the policy stage minimises.
    pub objective: Objective,
    /// AWR's weighting (used when the objective is AWR).
    pub awr: AwrConfig,
    /// β.
    pub beta: Beta,
    /// ω(t).
    pub weighting: Weighting,
    /// How ∇ₐQ combines the twin heads.
    pub twin: Twin,
    /// Subtract the noise from ε̂.
    pub baseline: bool,
    /// How ∇ₐQ is normalised.
    pub guidance_norm: GuidanceNorm,
    /// Decay of the behaviour weights' moving average that the behaviour stage publishes; 0:
    /// the last iterate, as upstream.
    pub behavior_ema: f32,
    /// IQL expectile.
    pub expectile: f32,
    /// Reward rescaling.
    pub reward_scale: RewardScale,
    /// Policy hidden layers.
    pub policy_layers: usize,
}

impl TrainConfig {
    /// The defaults for `task` under `preset`: upstream's on AntMaze; elsewhere upstream's but
    /// for the reward scale ([`RewardScale::Spread`]), batch-normalised guidance and the score
    /// weighting, which follow from the data rather than from a task name.
    pub fn for_task(task: &str, preset: Preset, seed: u64) -> Self {
        let maze = is_antmaze(task);
        let guidance_norm = if maze {
            GuidanceNorm::Sample
        } else {
            GuidanceNorm::Batch
        };
        TrainConfig {
            task: task.to_string(),
            preset: preset.values(),
            seed,
            objective: Objective::Srpo,
            awr: AwrConfig::upstream(maze),
            beta: default_beta(task, guidance_norm).0,
            weighting: if maze {
                Weighting::Vds
            } else {
                Weighting::Score
            },
            twin: Twin::Mean,
            baseline: false,
            guidance_norm,
            behavior_ema: 0.0,
            expectile: if maze { 0.9 } else { 0.7 },
            reward_scale: RewardScale::for_task(task),
            policy_layers: if maze { 4 } else { 2 },
        }
    }

    /// The policy stage's loss under this configuration; `None` for SRPO while β is still
    /// to be measured ([`Beta::Coverage`]).
    pub fn policy_loss(&self) -> Option<PolicyLoss> {
        Some(match self.objective {
            Objective::Srpo => PolicyLoss::Srpo(SrpoConfig {
                beta: self.beta.value()?,
                weighting: self.weighting,
                twin: self.twin,
                baseline: self.baseline,
                guidance_norm: self.guidance_norm,
            }),
            Objective::Bc => PolicyLoss::Bc,
            Objective::Awr => PolicyLoss::Awr(self.awr),
        })
    }

    /// The objective and the settings it depends on, for the model files' provenance.
    pub fn describe_objective(&self) -> String {
        match self.objective {
            Objective::Srpo => format!(
                "objective srpo; beta {}; guidance norm {:?}; weighting {:?}; twin {:?}; baseline {}",
                self.beta, self.guidance_norm, self.weighting, self.twin, self.baseline
            ),
            Objective::Bc => "objective bc".into(),
            Objective::Awr => format!(
                "objective awr; temperature {}; max weight {}",
                self.awr.temperature, self.awr.max_weight
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn upstream_task_defaults() {
        assert_eq!(beta_for_task("halfcheetah-medium-v2"), Some(0.2));
        assert_eq!(beta_for_task("halfcheetah-medium"), Some(0.2));
        assert_eq!(beta_for_task("halfcheetah-medium-replay-v2"), Some(0.2));
        assert_eq!(beta_for_task("hopper-medium-expert-v2"), Some(0.01));
        assert_eq!(beta_for_task("antmaze-umaze-v2"), Some(0.02));
        assert_eq!(beta_for_task("antmaze-umaze-diverse-v2"), Some(0.04));
        assert_eq!(beta_for_task("pendulum-medium"), None);
        assert_eq!(beta_for_task("bandit-rings"), Some(BANDIT_BETA));
        let c = TrainConfig::for_task("antmaze-large-play-v2", Preset::Paper, 0);
        assert!(
            c.guidance_norm == GuidanceNorm::Sample && c.expectile == 0.9 && c.policy_layers == 4
        );
        assert_eq!(c.reward_scale, RewardScale::Antmaze);
        assert_eq!((c.beta, c.weighting), (Beta::Given(0.06), Weighting::Vds));
        let c = TrainConfig::for_task("hopper-medium-v2", Preset::Paper, 0);
        assert!(c.expectile == 0.7 && c.policy_layers == 2);
        assert_eq!(
            (c.guidance_norm, c.weighting, c.beta, c.reward_scale),
            (
                GuidanceNorm::Batch,
                Weighting::Score,
                Beta::Coverage,
                RewardScale::Spread
            )
        );
        // upstream's locomotion β is reached by turning the normalisation off
        assert_eq!(
            default_beta("hopper-medium-v2", GuidanceNorm::Off),
            (Beta::Given(0.05), BetaOrigin::Table)
        );
        assert_eq!(
            default_beta("halfcheetah-medium", GuidanceNorm::Off),
            (Beta::Given(0.2), BetaOrigin::Table)
        );
        assert_eq!(
            default_beta("pendulum-medium", GuidanceNorm::Off),
            (Beta::Given(DEFAULT_BETA), BetaOrigin::NotInTable)
        );
        assert_eq!(
            default_beta("pendulum-medium", GuidanceNorm::Batch),
            (Beta::Coverage, BetaOrigin::Coverage)
        );
        assert_eq!(
            c.preset.behavior,
            StagePlan {
                steps: 2_000_000,
                batch: 2048
            }
        );
    }

    #[test]
    fn beta_from_coverage_is_the_inverse_excess_up_to_its_maximum() {
        assert!((beta_from_coverage(11.0) - 0.1).abs() < 1e-6);
        assert!((beta_from_coverage(3.0) - 0.5).abs() < 1e-6);
        // full coverage, and a noisy estimate at or below it
        for c in [1.5, 1.01, 1.0, 0.98, f32::NAN] {
            assert_eq!(beta_from_coverage(c), COVERAGE_BETA_MAX, "{c}");
        }
        assert!(beta_from_coverage(40.0) < beta_from_coverage(12.0));
    }
}
