//! `srpo-train`: the offline SRPO pipeline (behaviour model → IQL critic → policy) on a D4RL
//! dataset, writing versioned model files a running `srpo-server --models DIR` swaps in live.
#![forbid(unsafe_code)]

use std::path::PathBuf;

/// Training allocates and frees megabyte-sized matrices every step; glibc returns them to the
/// kernel and page-faults them back (a third of a behaviour step in perf), mimalloc purges them
/// after 10 ms (still a tenth); jemalloc, with the options compiled in by `.cargo/config.toml`
/// (no oversize arena, no decay), keeps them, so every step reuses the previous step's.
#[global_allocator]
static ALLOC: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, bail};
use clap::Parser;
use srpo_nn::rng::Rng;
use srpo_train::TrainError;
use srpo_train::config::{Beta, BetaOrigin, Preset, TrainConfig, default_beta};
use srpo_train::data::bandit::Bandit;
use srpo_train::data::{Dataset, RewardScale};
use srpo_train::envs::pendulum;
use srpo_train::run::{RunOptions, StageSel, train};
use srpo_train::stages::policy::{GuidanceNorm, Objective, Twin, Weighting};

/// Datasets generated in Rust.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Builtin {
    /// Pendulum-v1, 150 episodes, half noisy expert, half random actions.
    PendulumMedium,
}

/// Train an SRPO policy offline and write it as versioned model files.
///
/// Stages (SRPO_SPEC §4–§6): a diffusion behaviour model (ScoreNet, ε-MSE on the VP-SDE), an
/// IQL critic (twin Q, V, expectile, Polyak target), then the deterministic policy extracted
/// with the score-regularized gradient ω(t)·ε̂ − β·∇ₐQ. The defaults are the official code's
/// (AdamW 3e-4 wd 0.01 / Adam 3e-4 / Adam 3e-4 with cosine decay; t ~ U[0.02, 0.98],
/// target twin-Q mean, no ε baseline; τ 0.7, or 0.9 and RMS-normalised ∇Q and 4 policy layers
/// when the task name contains "maze"). Three defaults follow from the data instead of
/// upstream's task names (docs/TRAINING.md): rewards divided by the per-step spread
/// (--reward-scale), ∇ₐQ by its batch RMS (--guidance-norm) with β from how much of the
/// action box the data's actions cover (--beta), ω = α/σ (--weighting); AntMaze keeps
/// upstream's. Presets only change
/// step counts, batch sizes and (tiny) network widths; every flag below that changes the
/// algorithm says so. --objective bc|awr trains a baseline policy in place of SRPO's (same
/// data, critic, network and schedule), for tables that show what SRPO adds.
///
/// Output in --out DIR: model-vNNNNNNNN.safetensors (policy + behaviour model + critic), a new
/// version every --save-every policy steps and at the end, numbered above every version already
/// in DIR (whoever wrote it; under DIR/.srpo-versions.lock, which srpo-model import takes too,
/// so the two never pick the same number); stages/{behavior,critic}.safetensors (finished stages, reused by later runs
/// on the same data with the same stage settings: a β sweep trains only the policy);
/// stages/*.resume.safetensors (snapshots, also written on Ctrl-C, SIGTERM or SIGHUP; continue with --resume);
/// stages/*.lock (held while a run trains that stage: two runs never train the same stage of
/// one DIR); train/*.csv and train/*.png (losses).
#[derive(Debug, Parser)]
#[command(name = "srpo-train", version, about, long_about)]
struct Cli {
    /// Dataset in D4RL layout (.npz, or .hdf5/.h5 as D4RL ships them): observations, actions,
    /// rewards, terminals, timeouts (next_observations is not needed).
    #[arg(long, required_unless_present_any = ["bandit", "builtin"], conflicts_with_all = ["bandit", "builtin"])]
    dataset: Option<PathBuf>,
    /// Generate a dataset in Rust instead of reading one: pendulum-medium is 150 episodes of
    /// Pendulum-v1 (gymnasium's dynamics and reward), half from a noisy expert, half random
    /// actions (the README's demo trains on it; nothing to download).
    #[arg(long, value_enum, conflicts_with = "bandit")]
    builtin: Option<Builtin>,
    /// Generate a 2D bandit task instead of reading a dataset (SRPO's toy setting).
    #[arg(long, value_enum)]
    bandit: Option<Bandit>,
    /// Samples drawn for --bandit.
    #[arg(long, default_value_t = 50_000)]
    bandit_samples: usize,
    /// Output directory (created if missing; a server may be watching it).
    #[arg(long)]
    out: PathBuf,
    /// Step counts and sizes: tiny (seconds, small networks), small (the paper's networks,
    /// 47 minutes measured on 2 cores for halfcheetah-medium), paper (the official 2M / 1.5M
    /// / 1M steps).
    #[arg(long, value_enum, default_value_t = Preset::Small)]
    preset: Preset,
    /// Which stages to run.
    #[arg(long, value_enum, default_value_t = StageSel::All)]
    stage: StageSel,
    /// Seed of every random draw (same seed, same data, same threads count or not: same model).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Task name for upstream's defaults (β table, AntMaze switches, reward scaling); default:
    /// the dataset's file stem.
    #[arg(long)]
    task: Option<String>,
    /// What the policy stage minimises: srpo (the method), or a baseline trained on the same
    /// data from the same critic with the same network, optimiser and schedule: bc (‖π(s) − a‖²
    /// to the data's actions) or awr (IQL's advantage-weighted regression, as upstream trains it
    /// beside its critic: weights min(exp(T·(Q̄ − V)), 100)). Recorded in every model file
    /// (srpo.objective); a finished behaviour model and critic in --out are reused, so a
    /// baseline after an SRPO run trains only its policy.
    #[arg(long, value_enum, default_value_t = Objective::Srpo)]
    objective: Objective,
    /// AWR's temperature T (default 3, 10 for AntMaze, as upstream).
    #[arg(long)]
    awr_temperature: Option<f32>,
    /// Temperature β. With --guidance-norm batch (the default outside AntMaze) β is the
    /// critic's push relative to the score term, and by default it follows from the data:
    /// 1 ÷ (coverage − 1), at most 0.5, where the coverage is how much more the behaviour
    /// model's ε-loss is at actions drawn uniformly from the action box than at the data's own
    /// (about 1 when the data's actions fill the box, 12–14 on one policy's halfcheetah-medium,
    /// so β 0.08 there; measured at the start of the policy stage and printed). With `off` or
    /// `sample`, upstream's per-task table (0.2 for halfcheetah-medium, 0.05 for tasks not in
    /// it, 0.2 for --bandit).
    #[arg(long)]
    beta: Option<f32>,
    /// ω(t) of the score term (upstream --WT, whose default is vds = σ²; ours: score = α/σ,
    /// vds on AntMaze). `score` weighs the nearly noise-free times most, so the pull back to
    /// the data grows with how concentrated the data's actions are: on one policy's
    /// halfcheetah-medium.npz it kept the policy at the data's level where vds left it.
    #[arg(long, value_enum)]
    weighting: Option<Weighting>,
    /// How ∇ₐQ combines the critic's twin target heads (upstream: mean).
    #[arg(long, value_enum, default_value_t = Twin::Mean)]
    twin: Twin,
    /// Subtract the noise from ε̂ (the SDS baseline; off upstream by default).
    #[arg(long)]
    baseline: bool,
    /// How ∇ₐQ is scaled before β: off (upstream's locomotion), sample (upstream's --regq,
    /// its AntMaze default) or batch, the default elsewhere: divided by the batch RMS, so β
    /// means the same whatever the rewards' units. Upstream's D4RL locomotion settings are
    /// `--reward-scale locomotion --guidance-norm off --weighting vds`.
    #[arg(long, value_enum)]
    guidance_norm: Option<GuidanceNorm>,
    /// Publish an exponential moving average of the behaviour model's weights with this decay
    /// (e.g. 0.999) instead of the last iterate; 0 (the default) is upstream's last iterate.
    /// At upstream's constant learning rate the last iterate is noisy, and the policy stage
    /// follows that noise (docs/TRAINING.md).
    #[arg(long, value_name = "DECAY")]
    behavior_ema: Option<f32>,
    /// IQL expectile τ (default 0.7, 0.9 for AntMaze).
    #[arg(long)]
    expectile: Option<f32>,
    /// Reward scaling. Default: `spread`, r / (p99 − p1 of the per-step rewards), so one
    /// step's rewards span about a unit, the scale IQL's defaults were tuned at; AntMaze
    /// (by name) gets upstream's r − 1. `locomotion` is upstream's r·1000/(max − min episode
    /// return): right for D4RL's wide sets (×0.178 on halfcheetah-medium-v2), far too large on
    /// one policy's narrow returns (×2.91 on halfcheetah-medium.npz, where spread gives ×0.168).
    #[arg(long, value_enum)]
    reward_scale: Option<RewardScale>,
    /// Multiply the stored rewards by this number instead of --reward-scale's rule (e.g.
    /// 0.178, what upstream's rule gives D4RL halfcheetah-medium-v2).
    #[arg(long, conflicts_with = "reward_scale")]
    reward_factor: Option<f32>,
    /// Divide dataset actions by this to fit the policy's tanh range (default: the largest
    /// |action| if above 1, else 1); stored in the model as srpo.action_scale.
    #[arg(long)]
    action_scale: Option<f32>,
    /// Steps of the behaviour stage (overrides the preset).
    #[arg(long)]
    behavior_steps: Option<u64>,
    /// Batch of the behaviour stage (overrides the preset).
    #[arg(long)]
    behavior_batch: Option<usize>,
    /// Steps of the critic stage (overrides the preset).
    #[arg(long)]
    critic_steps: Option<u64>,
    /// Batch of the critic stage (overrides the preset).
    #[arg(long)]
    critic_batch: Option<usize>,
    /// Steps of the policy stage (overrides the preset).
    #[arg(long)]
    policy_steps: Option<u64>,
    /// Batch of the policy stage (overrides the preset).
    #[arg(long)]
    policy_batch: Option<usize>,
    /// Write a model version every this many policy steps (and at the end).
    #[arg(long)]
    save_every: Option<u64>,
    /// Use this behaviour checkpoint (upstream behavior_ckpt*.pth, or a safetensors export)
    /// instead of training one.
    #[arg(long)]
    behavior_ckpt: Option<PathBuf>,
    /// Use this critic checkpoint (upstream critic_ckpt*.pth, or a safetensors export) instead
    /// of training one.
    #[arg(long)]
    critic_ckpt: Option<PathBuf>,
    /// Continue unfinished stages from their snapshots in DIR/stages.
    #[arg(long)]
    resume: bool,
    /// Train every selected stage again even if DIR/stages holds a finished one or a snapshot
    /// (an unfinished stage's snapshot is otherwise an error without --resume).
    #[arg(long)]
    retrain: bool,
    /// Seconds between snapshots of a running stage.
    #[arg(long, default_value_t = 60.0)]
    snapshot_secs: f64,
    /// Worker threads for the batched products (default: every core).
    #[arg(long)]
    threads: Option<usize>,
    /// No progress bars (they are also off when stderr is not a terminal).
    #[arg(long)]
    no_progress: bool,
    /// Print the run report as JSON on stdout.
    #[arg(long)]
    json: bool,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("srpo-train: {e:#}");
            let interrupted = e
                .downcast_ref::<TrainError>()
                .is_some_and(|e| matches!(e, TrainError::Interrupted { .. }));
            ExitCode::from(if interrupted { 130 } else { 1 })
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    if let Some(n) = cli.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n.max(1))
            .build_global()
            .context("starting the worker threads")?;
    }
    let task = match (&cli.task, &cli.dataset, cli.bandit, cli.builtin) {
        (Some(t), ..) => t.clone(),
        (None, Some(p), ..) => p
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("dataset")
            .to_string(),
        (None, None, Some(b), _) => format!("bandit-{}", b.name()),
        (None, None, None, Some(Builtin::PendulumMedium)) => "pendulum-medium".to_string(),
        (None, None, None, None) => bail!("give --dataset FILE, --builtin NAME or --bandit NAME"),
    };
    let mut cfg = TrainConfig::for_task(&task, cli.preset, cli.seed);
    let p = &mut cfg.preset;
    for (dst, v) in [
        (&mut p.behavior.steps, cli.behavior_steps),
        (&mut p.critic.steps, cli.critic_steps),
        (&mut p.policy.steps, cli.policy_steps),
    ] {
        if let Some(v) = v {
            *dst = v;
        }
    }
    for (dst, v) in [
        (&mut p.behavior.batch, cli.behavior_batch),
        (&mut p.critic.batch, cli.critic_batch),
        (&mut p.policy.batch, cli.policy_batch),
    ] {
        if let Some(v) = v {
            *dst = v.max(1);
        }
    }
    if let Some(k) = cli.save_every {
        p.save_every = k.max(1);
    }
    if let Some(b) = cli.beta {
        if !(b.is_finite() && b >= 0.0) {
            bail!("--beta must be a finite number ≥ 0, got {b}");
        }
        cfg.beta = Beta::Given(b);
    }
    cfg.objective = cli.objective;
    if let Some(t) = cli.awr_temperature {
        if !(t.is_finite() && t >= 0.0) {
            bail!("--awr-temperature must be a finite number ≥ 0, got {t}");
        }
        cfg.awr.temperature = t;
    }
    if let Some(w) = cli.weighting {
        cfg.weighting = w;
    }
    cfg.twin = cli.twin;
    cfg.baseline = cli.baseline;
    if let Some(n) = cli.guidance_norm {
        cfg.guidance_norm = n;
        if cli.beta.is_none() {
            cfg.beta = default_beta(&task, n).0;
        }
    }
    if let Some(d) = cli.behavior_ema {
        if !(0.0..1.0).contains(&d) {
            bail!("--behavior-ema must be in [0, 1), got {d}");
        }
        cfg.behavior_ema = d;
    }
    if let Some(t) = cli.expectile {
        if !(0.0..1.0).contains(&t) {
            bail!("--expectile must be in [0, 1), got {t}");
        }
        cfg.expectile = t;
    }
    if let Some(f) = cli.reward_factor
        && !(f.is_finite() && f > 0.0)
    {
        bail!("--reward-factor must be a positive number, got {f}");
    }
    // an explicit factor replaces the rule (applied below, on the stored rewards)
    let scale = match cli.reward_factor {
        Some(_) => RewardScale::None,
        None => cli.reward_scale.unwrap_or(cfg.reward_scale),
    };
    cfg.reward_scale = scale;
    let mut data = match (&cli.dataset, cli.bandit, cli.builtin) {
        (Some(path), ..) => Dataset::load(path, scale, cli.action_scale)?,
        (None, Some(b), _) => {
            cfg.reward_scale = RewardScale::None;
            b.dataset(cli.bandit_samples.max(2), &mut Rng::new(cli.seed))
        }
        (None, None, Some(Builtin::PendulumMedium)) => {
            // the dataset's own seed, so the data stay the same whatever --seed trains with
            let (arrays, _) = pendulum::dataset(150, &mut Rng::new(11), pendulum::medium_action);
            Dataset::from_arrays(
                std::path::Path::new("builtin:pendulum-medium"),
                &arrays,
                scale,
                cli.action_scale,
            )?
        }
        (None, None, None) => bail!("give --dataset FILE, --builtin NAME or --bandit NAME"),
    };
    if let Some(f) = cli.reward_factor {
        data.multiply_rewards(f);
    }
    eprintln!(
        "srpo-train: {} — {} transitions, obs {} act {}, reward scale {:?} (×{:.4}), action scale {}; {}, τ {}, preset {:?}",
        data.name,
        data.len(),
        data.obs_dim,
        data.act_dim,
        cfg.reward_scale,
        data.reward_factor,
        data.action_scale,
        cfg.describe_objective(),
        cfg.expectile,
        cli.preset
    );
    if cfg.reward_scale == RewardScale::Locomotion && data.reward_factor > 1.0 {
        // D4RL's locomotion sets get ×0.09–0.34 from this rule; a narrower range usually means
        // one policy's data, whose Q then lives on a scale upstream's β was not tuned for
        eprintln!(
            "srpo-train: the episode returns span less than 1000, so the locomotion rule \
             multiplies rewards by {:.2}; on data from one policy the default --reward-scale \
             spread trained better (docs/TRAINING.md)",
            data.reward_factor
        );
    }
    if cfg.objective == Objective::Srpo
        && cli.beta.is_none()
        && default_beta(&task, cfg.guidance_norm).1 == BetaOrigin::NotInTable
    {
        eprintln!(
            "srpo-train: task `{task}` is not in upstream's β table; using β = {} (set --beta)",
            cfg.beta
        );
    }
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || {
            if stop.swap(true, Ordering::SeqCst) {
                std::process::exit(130);
            }
            eprintln!("\nsrpo-train: stopping after this step (snapshot is written; a second Ctrl-C or SIGTERM quits now)");
        })
        .context("installing the Ctrl-C/SIGTERM handler")?;
    }
    let opts = RunOptions {
        out: cli.out.clone(),
        stage: cli.stage,
        resume: cli.resume,
        retrain: cli.retrain,
        behavior_ckpt: cli.behavior_ckpt.clone(),
        critic_ckpt: cli.critic_ckpt.clone(),
        progress: !cli.no_progress,
        stop,
        snapshot_secs: cli.snapshot_secs.max(1.0),
    };
    let report = train(&data, &cfg, &opts)?;
    for s in &report.stages {
        let losses: Vec<String> = s
            .final_losses
            .iter()
            .map(|(k, v)| format!("{k} {v:.5}"))
            .collect();
        if s.steps > 0 {
            eprintln!(
                "  {:<8} {} steps, {:.1} s, {:.1} steps/s; final {}",
                s.stage,
                s.steps,
                s.seconds,
                s.steps_per_sec(),
                losses.join(", ")
            );
        } else {
            eprintln!("  {:<8} {}", s.stage, s.source);
        }
    }
    for (v, p) in &report.versions {
        eprintln!("  version {v}: {}", p.display());
    }
    if cli.json {
        let stages: Vec<serde_json::Value> = report
            .stages
            .iter()
            .map(|s| {
                serde_json::json!({
                    "stage": s.stage,
                    "source": s.source,
                    "steps": s.steps,
                    "seconds": s.seconds,
                    "train_seconds": s.train_seconds,
                    "steps_per_sec": s.steps_per_sec(),
                    "final_losses": s.final_losses.iter().map(|(k, v)| (k.to_string(), *v)).collect::<std::collections::BTreeMap<_, _>>(),
                })
            })
            .collect();
        let versions: Vec<serde_json::Value> = report
            .versions
            .iter()
            .map(|(v, p)| serde_json::json!({"version": v, "path": p}))
            .collect();
        println!(
            "{}",
            serde_json::json!({"task": task, "stages": stages, "versions": versions})
        );
    }
    Ok(())
}
