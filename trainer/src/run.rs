//! A training run: the three stages in order, each reused when already finished, resumed from
//! its snapshot when asked, snapshotted periodically and on Ctrl-C; the policy stage writes a
//! model version into the output directory every K steps and at the end.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use srpo_model_format::import::{
    behavior_from_state_dict, critic_from_state_dict, read_state_dict,
};
use srpo_model_format::{
    ComponentWeights, ModelFile, ModelInfo, VersionLock, default_file_name, hex_sha256, rfc3339_utc,
};
use srpo_nn::nets::{IqlCritic, Mlp, ScoreNet};
use srpo_nn::optim::Cosine;
use srpo_nn::rng::Rng;

use crate::TrainError;
use crate::checkpoint::{StageFile, finished_path, lock_stage, resume_path};
use crate::config::{Beta, COVERAGE_BETA_MAX, StagePlan, TrainConfig, beta_from_coverage};
use crate::data::{Dataset, Sampler};
use crate::report::StageLog;
use crate::stages::Batch;
use crate::stages::behavior::BehaviorStage;
use crate::stages::critic::{CriticStage, IqlConfig};
use crate::stages::policy::{Objective, PolicyStage, eps_levels};

/// Which stages a run trains.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum StageSel {
    /// Behaviour model, critic, policy (finished stages in the output directory are reused).
    All,
    /// Only the behaviour model.
    Behavior,
    /// Only the critic.
    Critic,
    /// Only the policy (the behaviour model and critic must exist or be given).
    Policy,
}

/// How a run behaves, beyond what it trains.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Output directory: model versions at the top, `stages/` and `train/` inside.
    pub out: PathBuf,
    /// Stages to run.
    pub stage: StageSel,
    /// Continue unfinished stages from their snapshots.
    pub resume: bool,
    /// Train stages again even when a finished one or a snapshot exists.
    pub retrain: bool,
    /// Use this behaviour checkpoint (upstream `.pth` or safetensors) instead of training.
    pub behavior_ckpt: Option<PathBuf>,
    /// Use this critic checkpoint instead of training.
    pub critic_ckpt: Option<PathBuf>,
    /// Draw progress bars (on a terminal).
    pub progress: bool,
    /// Set by Ctrl-C: snapshot and stop.
    pub stop: Arc<AtomicBool>,
    /// Seconds between snapshots of a running stage.
    pub snapshot_secs: f64,
}

/// What one stage did.
#[derive(Debug, Clone, PartialEq)]
pub struct StageReport {
    /// `behavior`, `critic` or `policy`.
    pub stage: &'static str,
    /// Where the weights came from: `trained`, `reused <file>`, `loaded <file>`.
    pub source: String,
    /// What the weights are, as the model files' provenance records them: `STEPSxBATCH` when
    /// trained by this run, `reused STEPSxBATCH seed N` for a finished stage of an earlier run,
    /// `loaded <file>` for a given checkpoint.
    pub weights: String,
    /// Steps run in this invocation.
    pub steps: u64,
    /// Wall time of those steps.
    pub seconds: f64,
    /// Wall time of the stage's training over every invocation (resumed runs included; for a
    /// reused stage, what its file records; 0 for a given checkpoint).
    pub train_seconds: f64,
    /// The last logged mean of each loss.
    pub final_losses: Vec<(&'static str, f64)>,
}

impl StageReport {
    /// Steps per second in this invocation.
    pub fn steps_per_sec(&self) -> f64 {
        self.steps as f64 / self.seconds.max(1e-9)
    }
}

/// What a run did.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RunReport {
    /// Per stage, in order.
    pub stages: Vec<StageReport>,
    /// Model versions written, in order.
    pub versions: Vec<(u64, PathBuf)>,
}

/// Runs the selected stages on `data`.
pub fn train(
    data: &Dataset,
    cfg: &TrainConfig,
    opts: &RunOptions,
) -> Result<RunReport, TrainError> {
    std::fs::create_dir_all(&opts.out).map_err(|e| TrainError::io(&opts.out, e))?;
    let mut report = RunReport::default();
    let need_behavior = matches!(
        opts.stage,
        StageSel::All | StageSel::Behavior | StageSel::Policy
    );
    let need_critic = matches!(
        opts.stage,
        StageSel::All | StageSel::Critic | StageSel::Policy
    );
    let behavior = if need_behavior {
        let (net, r) = behavior_stage(data, cfg, opts, &fingerprint(data, "behavior"))?;
        report.stages.push(r);
        Some(net)
    } else {
        None
    };
    let critic = if need_critic {
        let (c, r) = critic_stage(data, cfg, opts, &fingerprint(data, "critic"))?;
        report.stages.push(r);
        Some(c)
    } else {
        None
    };
    if let (StageSel::All | StageSel::Policy, Some(b), Some(c)) = (opts.stage, &behavior, &critic) {
        let weights = |stage| {
            let r = report.stages.iter().find(|r| r.stage == stage);
            r.map_or("?", |r| r.weights.as_str()).to_owned()
        };
        let upstream = format!(
            "behavior {}; critic {}",
            weights("behavior"),
            weights("critic")
        );
        let fp = fingerprint(data, "policy");
        let (r, versions) = policy_stage(data, cfg, opts, &fp, (b, c), upstream)?;
        report.stages.push(r);
        report.versions = versions;
    }
    Ok(report)
}

/// Identifies a dataset by content, so a stage is never reused on other data. The behaviour
/// model sees only observations and actions, so its fingerprint leaves out rewards and
/// terminals: a run that changes only the reward scaling reuses it.
pub fn fingerprint(data: &Dataset, stage: &str) -> String {
    let behavior_only = stage == "behavior";
    let (rew, done): (&[f32], &[f32]) = if behavior_only {
        (&[], &[])
    } else {
        (&data.rew, &data.done)
    };
    let mut bytes = Vec::with_capacity(4 * (data.obs.len() + data.act.len() + 2 * data.len()));
    for v in data.obs.iter().chain(&data.act).chain(rew).chain(done) {
        bytes.extend(v.to_le_bytes());
    }
    hex_sha256(&bytes)
}

fn stage_rng(seed: u64, stage: u64) -> Rng {
    Rng::new(seed ^ stage.wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

/// The common metadata of a stage file.
fn stage_meta(
    stage: &str,
    cfg: &TrainConfig,
    plan: &StagePlan,
    fp: &str,
    step: u64,
) -> BTreeMap<String, String> {
    let mut meta = BTreeMap::from([
        ("srpo.stage".into(), stage.into()),
        ("srpo.dataset_sha256".into(), fp.into()),
        ("srpo.steps".into(), plan.steps.to_string()),
        ("srpo.batch".into(), plan.batch.to_string()),
        ("srpo.seed".into(), cfg.seed.to_string()),
        ("srpo.step".into(), step.to_string()),
        ("srpo.tool".into(), tool()),
    ]);
    meta.extend(settings_meta(stage, cfg));
    meta
}

/// [`stage_settings`] as metadata entries: stage files and model files record them alike.
fn settings_meta(stage: &str, cfg: &TrainConfig) -> impl Iterator<Item = (String, String)> {
    stage_settings(stage, cfg)
        .into_iter()
        .map(|(key, value, _)| (key.to_owned(), value))
}

/// The settings a stage's weights depend on besides the dataset, as (metadata key, value,
/// flag): a finished stage or a snapshot made with other values is not reused.
fn stage_settings(stage: &str, cfg: &TrainConfig) -> Vec<(&'static str, String, &'static str)> {
    match stage {
        "behavior" => vec![(
            "srpo.behavior_ema",
            cfg.behavior_ema.to_string(),
            "--behavior-ema",
        )],
        "critic" => vec![("srpo.expectile", cfg.expectile.to_string(), "--expectile")],
        "policy" => {
            let mut v = vec![("srpo.objective", cfg.objective.name().into(), "--objective")];
            match cfg.objective {
                Objective::Srpo => v.extend([
                    (
                        "srpo.beta",
                        cfg.beta
                            .value()
                            .map_or_else(|| cfg.beta.to_string(), |b| b.to_string()),
                        "--beta",
                    ),
                    (
                        "srpo.weighting",
                        format!("{:?}", cfg.weighting),
                        "--weighting",
                    ),
                    ("srpo.twin", format!("{:?}", cfg.twin), "--twin"),
                    ("srpo.baseline", cfg.baseline.to_string(), "--baseline"),
                    (
                        "srpo.guidance_norm",
                        format!("{:?}", cfg.guidance_norm),
                        "--guidance-norm",
                    ),
                ]),
                Objective::Bc => {}
                Objective::Awr => v.push((
                    "srpo.awr_temperature",
                    cfg.awr.temperature.to_string(),
                    "--awr-temperature",
                )),
            }
            v
        }
        _ => Vec::new(),
    }
}

fn tool() -> String {
    format!(
        "srpo-train {} (git {})",
        env!("CARGO_PKG_VERSION"),
        env!("SRPO_GIT_REV")
    )
}

/// Checks that a stage file was made from this dataset and with this run's settings for the
/// stage (files written before a setting was recorded are taken as they are).
fn check_origin(
    file: &StageFile,
    path: &Path,
    stage: &str,
    cfg: &TrainConfig,
    fp: &str,
) -> Result<(), TrainError> {
    let retrain =
        format!("use another --out, or --stage {stage} --retrain to retrain only this stage");
    let got = file.meta(path, "srpo.dataset_sha256")?;
    if got != fp {
        return Err(TrainError::Stage(format!(
            "{} was trained on another dataset (sha256 {got}, this one is {fp}); {retrain}",
            path.display()
        )));
    }
    for (key, want, flag) in stage_settings(stage, cfg) {
        if let Some(got) = file.meta.get(key)
            && *got != want
        {
            return Err(TrainError::Stage(format!(
                "{} was trained with {flag} {got}, this run asks for {want}; give {flag} {got} to use it, or {retrain}",
                path.display()
            )));
        }
    }
    Ok(())
}

/// One stage's state as the step loop sees it.
trait Runner {
    /// Runs step `k` (0-based); returns the losses and the learning rate used.
    fn step(&mut self, k: u64) -> Result<(Vec<f32>, f32), TrainError>;
    /// Writes the resumable snapshot after `k` steps.
    fn snapshot(&self, k: u64) -> Result<(), TrainError>;
    /// The stage's data stream.
    fn stream(&self) -> &Stream<'_>;
}

/// The state every stage carries besides its networks.
struct Stream<'a> {
    data: &'a Dataset,
    rng: Rng,
    sampler: Sampler,
    out: &'a Path,
    meta: BTreeMap<String, String>,
    /// Training seconds of earlier invocations (from the snapshot resumed).
    prior_s: f64,
    started: Instant,
}

impl Stream<'_> {
    /// Training seconds so far, earlier invocations included.
    fn train_seconds(&self) -> f64 {
        self.prior_s + self.started.elapsed().as_secs_f64()
    }

    /// The common metadata with the training seconds so far.
    fn meta_now(&self) -> BTreeMap<String, String> {
        let mut meta = self.meta.clone();
        meta.insert(
            TRAIN_SECONDS_KEY.into(),
            format!("{:.1}", self.train_seconds()),
        );
        meta
    }

    /// A snapshot file with the stream state and the common metadata at step `k`.
    fn file(&self, k: u64) -> StageFile {
        let mut f = StageFile {
            tensors: BTreeMap::new(),
            meta: self.meta_now(),
        };
        f.meta.insert("srpo.step".into(), k.to_string());
        f.put_stream(&self.rng, &self.sampler);
        f
    }

    fn next_batch(&mut self) -> &[u32] {
        self.sampler.next_batch(&mut self.rng)
    }
}

/// The step loop shared by the stages: progress, CSV, snapshots, Ctrl-C, divergence.
fn drive(
    stage: &'static str,
    columns: &'static [&'static str],
    plan: &StagePlan,
    start: u64,
    opts: &RunOptions,
    log_y: bool,
    runner: &mut impl Runner,
) -> Result<StageReport, TrainError> {
    let train_dir = opts.out.join("train");
    let mut log = StageLog::new(&train_dir, stage, columns, plan.steps, start, opts.progress)?;
    let mut last_snapshot = Instant::now();
    for k in start..plan.steps {
        let (losses, lr) = runner.step(k)?;
        debug_assert_eq!(losses.len(), columns.len(), "{stage}: one value per column");
        if let Some((i, _)) = losses.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(TrainError::Diverged {
                stage,
                step: k + 1,
                loss: columns[i],
            });
        }
        log.record(k + 1, &losses, lr)?;
        let stopping = opts.stop.load(Ordering::Relaxed);
        if stopping || last_snapshot.elapsed().as_secs_f64() >= opts.snapshot_secs {
            runner.snapshot(k + 1)?;
            last_snapshot = Instant::now();
        }
        if stopping {
            log.finish(&train_dir, log_y)?;
            return Err(TrainError::Interrupted {
                stage,
                step: k + 1,
                snapshot: resume_path(&opts.out, stage),
            });
        }
    }
    log.finish(&train_dir, log_y)?;
    let steps = plan.steps.saturating_sub(start);
    let seconds = log.elapsed();
    let final_losses = log
        .last()
        .map(|v| columns.iter().copied().zip(v.iter().copied()).collect())
        .unwrap_or_default();
    log.println(&format!(
        "{stage}: {steps} steps in {seconds:.1} s ({:.1} steps/s)",
        log.steps_per_sec(plan.steps)
    ));
    Ok(StageReport {
        stage,
        source: "trained".into(),
        weights: format!("{}x{}", plan.steps, plan.batch),
        steps,
        seconds,
        train_seconds: runner.stream().train_seconds(),
        final_losses,
    })
}

fn reused(
    stage: &'static str,
    how: &str,
    path: &Path,
    weights: String,
    train_seconds: f64,
) -> StageReport {
    StageReport {
        stage,
        source: format!("{how} {}", path.display()),
        weights,
        steps: 0,
        seconds: 0.0,
        train_seconds,
        final_losses: Vec::new(),
    }
}

/// A resumable snapshot and where it was read from.
type Snapshot = (StageFile, PathBuf);

/// Starts a stage's stream fresh, or from its snapshot with `--resume`; returns the stream,
/// the first step and the snapshot (for the stage's own tensors). A snapshot with neither
/// `--resume` nor `--retrain` is an error, not silently discarded.
fn open_stream<'a>(
    stage: &str,
    data: &'a Dataset,
    cfg: &TrainConfig,
    plan: &StagePlan,
    opts: &'a RunOptions,
    fp: &str,
    mut rng: Rng,
) -> Result<(Stream<'a>, u64, Option<Snapshot>), TrainError> {
    let sampler = Sampler::new(data.len(), plan.batch, &mut rng);
    let mut stream = Stream {
        data,
        rng,
        sampler,
        out: &opts.out,
        meta: stage_meta(stage, cfg, plan, fp, 0),
        prior_s: 0.0,
        started: Instant::now(),
    };
    let path = resume_path(&opts.out, stage);
    if !path.exists() || (opts.retrain && !opts.resume) {
        return Ok((stream, 0, None));
    }
    if !opts.resume {
        // Starting fresh would overwrite the snapshot at its first save: hours lost to a
        // forgotten flag.
        return Err(TrainError::Stage(format!(
            "{} holds an unfinished {stage} stage: give --resume to continue it, or --retrain to start the stage over",
            path.display()
        )));
    }
    let file = StageFile::load(&path)?;
    check_origin(&file, &path, stage, cfg, fp)?;
    let (rng, sampler) = file.take_stream(&path, data.len())?;
    stream.rng = rng;
    if let Some(s) = sampler {
        stream.sampler = s;
    }
    let start = file.meta_parse(&path, "srpo.step")?;
    stream.prior_s = recorded_seconds(&file);
    Ok((stream, start, Some((file, path))))
}

/// Stage-file metadata: wall seconds the stage has trained, over every invocation.
const TRAIN_SECONDS_KEY: &str = "srpo.train_seconds";

/// The training seconds a stage file records (0 for files written before they were recorded).
fn recorded_seconds(file: &StageFile) -> f64 {
    file.meta
        .get(TRAIN_SECONDS_KEY)
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.0)
}

/// Writes the finished stage and removes its snapshot.
fn finish_stage(
    out: &Path,
    stage: &str,
    mut file: StageFile,
    steps: u64,
) -> Result<(), TrainError> {
    file.meta.insert("srpo.step".into(), steps.to_string());
    file.save(&finished_path(out, stage))?;
    let _ = std::fs::remove_file(resume_path(out, stage));
    Ok(())
}

/// `--stage policy` needs the other two stages finished (or given).
fn missing_stage(stage: &str, out: &Path, flag: &str) -> TrainError {
    TrainError::Stage(format!(
        "--stage policy needs a finished {stage} stage: {} does not exist (run --stage {stage}, or --stage all, or give {flag} FILE)",
        finished_path(out, stage).display()
    ))
}

fn stage_err(path: &Path, e: impl std::fmt::Display) -> TrainError {
    TrainError::Stage(format!("{}: {e}", path.display()))
}

fn load_behavior(
    path: &Path,
    tensors: BTreeMap<String, srpo_model_format::Tensor>,
    dims: (usize, usize),
) -> Result<ScoreNet, TrainError> {
    let (c, s, a) =
        behavior_from_state_dict(path, tensors).map_err(|e| TrainError::Stage(e.to_string()))?;
    check_dims(path, (s, a), dims)?;
    ScoreNet::from_component(&c, s, a).map_err(|e| stage_err(path, e))
}

fn load_critic(
    path: &Path,
    tensors: BTreeMap<String, srpo_model_format::Tensor>,
    dims: (usize, usize),
) -> Result<IqlCritic, TrainError> {
    let (c, s, a) =
        critic_from_state_dict(path, tensors).map_err(|e| TrainError::Stage(e.to_string()))?;
    check_dims(path, (s, a), dims)?;
    IqlCritic::from_component(&c, s, a).map_err(|e| stage_err(path, e))
}

/// A given checkpoint, or the finished stage in the output directory (unless `--retrain`).
fn existing<T>(
    stage: &'static str,
    given: Option<&PathBuf>,
    cfg: &TrainConfig,
    opts: &RunOptions,
    fp: &str,
    load: impl Fn(&Path, BTreeMap<String, srpo_model_format::Tensor>) -> Result<T, TrainError>,
) -> Result<Option<(T, StageReport)>, TrainError> {
    if let Some(path) = given {
        let sd = read_state_dict(path).map_err(|e| TrainError::Stage(e.to_string()))?;
        let weights = format!("loaded {}", path.display());
        return Ok(Some((
            load(path, sd)?,
            reused(stage, "loaded", path, weights, 0.0),
        )));
    }
    let finished = finished_path(&opts.out, stage);
    if !finished.exists() || opts.retrain {
        return Ok(None);
    }
    let file = StageFile::load(&finished)?;
    check_origin(&file, &finished, stage, cfg, fp)?;
    let key = |k: &str| file.meta.get(k).map_or("?", String::as_str).to_owned();
    let weights = format!(
        "reused {}x{} seed {}",
        key("srpo.step"),
        key("srpo.batch"),
        key("srpo.seed")
    );
    let report = reused(stage, "reused", &finished, weights, recorded_seconds(&file));
    Ok(Some((load(&finished, file.tensors)?, report)))
}

/// Only the tensors of the stage's networks (a snapshot also holds optimiser and sampler).
fn network_tensors(file: &StageFile) -> BTreeMap<String, srpo_model_format::Tensor> {
    file.tensors
        .iter()
        .filter(|(k, _)| !k.starts_with("opt") && !k.starts_with("sampler.") && !k.starts_with(EMA))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect()
}

/// A behaviour snapshot's moving average is its network's tensors under this prefix.
const EMA: &str = "ema.";

/// The tensors a snapshot holds under `prefix`, without it (`None` if it holds none).
fn tensors_under(
    file: &StageFile,
    prefix: &str,
) -> Option<BTreeMap<String, srpo_model_format::Tensor>> {
    let t: BTreeMap<_, _> = file
        .tensors
        .iter()
        .filter_map(|(k, v)| Some((k.strip_prefix(prefix)?.to_owned(), v.clone())))
        .collect();
    (!t.is_empty()).then_some(t)
}

/// A behaviour network's tensors under upstream's names.
fn behavior_tensors(net: &ScoreNet) -> BTreeMap<String, srpo_model_format::Tensor> {
    prefixed(srpo_model_format::schema::BEHAVIOR_PREFIX, net.to_tensors())
}

struct BehaviorRunner<'a> {
    st: BehaviorStage,
    stream: Stream<'a>,
}

impl BehaviorRunner<'_> {
    /// The stage file: the published network (the average, if the stage keeps one).
    fn weights(&self) -> StageFile {
        StageFile {
            tensors: behavior_tensors(self.st.published()),
            meta: self.stream.meta_now(),
        }
    }
}

impl Runner for BehaviorRunner<'_> {
    fn step(&mut self, _k: u64) -> Result<(Vec<f32>, f32), TrainError> {
        let batch = Batch::gather(self.stream.data, self.stream.next_batch());
        Ok((vec![self.st.step(&batch, &mut self.stream.rng)], self.st.lr))
    }

    fn snapshot(&self, k: u64) -> Result<(), TrainError> {
        let mut f = self.stream.file(k);
        f.tensors.extend(behavior_tensors(&self.st.net));
        if let Some(e) = &self.st.ema {
            f.tensors.extend(prefixed(EMA, behavior_tensors(&e.net)));
        }
        f.put_adam("opt", &self.st.opt);
        f.save(&resume_path(self.stream.out, "behavior"))
    }

    fn stream(&self) -> &Stream<'_> {
        &self.stream
    }
}

fn behavior_stage(
    data: &Dataset,
    cfg: &TrainConfig,
    opts: &RunOptions,
    fp: &str,
) -> Result<(ScoreNet, StageReport), TrainError> {
    const NAME: &str = "behavior";
    let dims = (data.obs_dim, data.act_dim);
    if let Some(found) = existing(NAME, opts.behavior_ckpt.as_ref(), cfg, opts, fp, |p, t| {
        load_behavior(p, t, dims)
    })? {
        return Ok(found);
    }
    if opts.stage == StageSel::Policy {
        return Err(missing_stage(NAME, &opts.out, "--behavior-ckpt"));
    }
    let _lock = lock_stage(&opts.out, NAME)?;
    let plan = cfg.preset.behavior;
    let mut rng = stage_rng(cfg.seed, 1);
    let mut st = BehaviorStage::new(cfg.preset.behavior_spec, dims.0, dims.1, 3e-4, &mut rng);
    let (stream, start, snap) = open_stream(NAME, data, cfg, &plan, opts, fp, rng)?;
    let mut ema_start = None;
    if let Some((file, path)) = snap {
        st = BehaviorStage::resume(load_behavior(&path, network_tensors(&file), dims)?, st.lr);
        file.take_adam(&path, "opt", &mut st.opt)?;
        ema_start = tensors_under(&file, EMA)
            .map(|t| load_behavior(&path, t, dims))
            .transpose()?;
    }
    if cfg.behavior_ema > 0.0 {
        st = st.with_ema(cfg.behavior_ema, ema_start);
    }
    let mut runner = BehaviorRunner { st, stream };
    let report = drive(NAME, &["loss"], &plan, start, opts, true, &mut runner)?;
    finish_stage(&opts.out, NAME, runner.weights(), plan.steps)?;
    Ok((runner.st.into_published(), report))
}

struct CriticRunner<'a> {
    st: CriticStage,
    stream: Stream<'a>,
}

impl CriticRunner<'_> {
    fn weights(&self) -> StageFile {
        let mut meta = self.stream.meta_now();
        meta.insert("srpo.expectile".into(), self.st.config.tau.to_string());
        StageFile {
            tensors: self.st.critic.to_tensors(),
            meta,
        }
    }
}

impl Runner for CriticRunner<'_> {
    fn step(&mut self, _k: u64) -> Result<(Vec<f32>, f32), TrainError> {
        let batch = Batch::gather(self.stream.data, self.stream.next_batch());
        let l = self.st.step(&batch);
        Ok((vec![l.v_loss, l.q_loss], self.st.config.lr))
    }

    fn snapshot(&self, k: u64) -> Result<(), TrainError> {
        let mut f = self.stream.file(k);
        f.tensors.extend(self.weights().tensors);
        f.put_adam("opt_q", &self.st.opt_q);
        f.put_adam("opt_v", &self.st.opt_v);
        f.save(&resume_path(self.stream.out, "critic"))
    }

    fn stream(&self) -> &Stream<'_> {
        &self.stream
    }
}

fn critic_stage(
    data: &Dataset,
    cfg: &TrainConfig,
    opts: &RunOptions,
    fp: &str,
) -> Result<(IqlCritic, StageReport), TrainError> {
    const NAME: &str = "critic";
    let dims = (data.obs_dim, data.act_dim);
    if let Some(found) = existing(NAME, opts.critic_ckpt.as_ref(), cfg, opts, fp, |p, t| {
        load_critic(p, t, dims)
    })? {
        return Ok(found);
    }
    if opts.stage == StageSel::Policy {
        return Err(missing_stage(NAME, &opts.out, "--critic-ckpt"));
    }
    let _lock = lock_stage(&opts.out, NAME)?;
    let plan = cfg.preset.critic;
    let iql = IqlConfig {
        tau: cfg.expectile,
        ..IqlConfig::default()
    };
    let mut rng = stage_rng(cfg.seed, 2);
    let mut st = CriticStage::new(cfg.preset.critic_spec, dims.0, dims.1, iql, &mut rng);
    let (stream, start, snap) = open_stream(NAME, data, cfg, &plan, opts, fp, rng)?;
    if let Some((file, path)) = snap {
        st = CriticStage::resume(load_critic(&path, network_tensors(&file), dims)?, iql);
        file.take_adam(&path, "opt_q", &mut st.opt_q)?;
        file.take_adam(&path, "opt_v", &mut st.opt_v)?;
    }
    let mut runner = CriticRunner { st, stream };
    let report = drive(
        NAME,
        &["v_loss", "q_loss"],
        &plan,
        start,
        opts,
        true,
        &mut runner,
    )?;
    finish_stage(&opts.out, NAME, runner.weights(), plan.steps)?;
    Ok((runner.st.critic, report))
}

/// Writes policy versions as complete model files (policy, behaviour model, critic).
struct VersionWriter<'a> {
    out: &'a Path,
    data: &'a Dataset,
    cfg: &'a TrainConfig,
    /// The behaviour model's and critic's provenance (`StageReport::weights`).
    upstream: String,
    behavior: ComponentWeights<srpo_model_format::BehaviorSpec>,
    critic: ComponentWeights<srpo_model_format::CriticSpec>,
    written: Vec<(u64, PathBuf)>,
}

impl VersionWriter<'_> {
    /// Writes the next version: numbered above every version in the directory (another writer's
    /// too) under the directory's [`VersionLock`].
    fn write(&mut self, policy: &Mlp, step: u64) -> Result<(), TrainError> {
        let (cfg, p) = (self.cfg, &self.cfg.preset);
        let lock = VersionLock::acquire(self.out)?;
        let version = lock.next_version()?;
        let weights = policy
            .to_policy_weights()
            .map_err(|e| TrainError::Write(e.to_string()))?;
        let provenance = format!(
            "{}; task {}; seed {}; {}; {}; policy {}/{}x{}",
            tool(),
            cfg.task,
            cfg.seed,
            cfg.describe_objective(),
            self.upstream,
            step,
            p.policy.steps,
            p.policy.batch
        );
        let mut info = ModelInfo {
            model_version: version,
            created_at: Some(rfc3339_utc(std::time::SystemTime::now())),
            dataset: Some(self.data.name.clone()),
            provenance: Some(provenance),
            extra: BTreeMap::from([
                (ACTION_SCALE_KEY.into(), self.data.action_scale.to_string()),
                ("srpo.policy_step".into(), step.to_string()),
                // the critic inside is in these units (β and Q values are relative to it)
                (
                    "srpo.reward_factor".into(),
                    self.data.reward_factor.to_string(),
                ),
                ("srpo.seed".into(), cfg.seed.to_string()),
                ("srpo.task".into(), cfg.task.clone()),
            ]),
        };
        // the policy stage's own settings, written where its stage file writes them
        info.extra.extend(settings_meta("policy", cfg));
        let mut model = ModelFile::new(info, weights);
        model.behavior = Some(self.behavior.clone());
        model.critic = Some(self.critic.clone());
        let path = self.out.join(default_file_name(version));
        model.write_atomic(&path)?;
        self.written.push((version, path));
        Ok(())
    }
}

/// Metadata key of the factor that maps the policy's (−1, 1) output to dataset actions.
pub const ACTION_SCALE_KEY: &str = "srpo.action_scale";

struct PolicyRunner<'a> {
    st: PolicyStage,
    stream: Stream<'a>,
    behavior: &'a ScoreNet,
    critic: &'a IqlCritic,
    writer: VersionWriter<'a>,
    save_every: u64,
    total: u64,
}

impl Runner for PolicyRunner<'_> {
    fn step(&mut self, k: u64) -> Result<(Vec<f32>, f32), TrainError> {
        let batch = Batch::gather(self.stream.data, self.stream.next_batch());
        let lr = self.st.schedule.at(self.st.opt.step);
        let out = self.st.step(
            &batch.s,
            &batch.a,
            self.behavior,
            self.critic,
            &mut self.stream.rng,
        );
        if (k + 1).is_multiple_of(self.save_every) && k + 1 < self.total {
            self.writer.write(&self.st.policy, k + 1)?;
        }
        Ok((out.values(), lr))
    }

    fn snapshot(&self, k: u64) -> Result<(), TrainError> {
        let mut f = self.stream.file(k);
        self.st.policy.store(&mut f.tensors, "net.");
        f.put_adam("opt", &self.st.opt);
        f.save(&resume_path(self.stream.out, "policy"))
    }

    fn stream(&self) -> &Stream<'_> {
        &self.stream
    }
}

fn policy_stage(
    data: &Dataset,
    cfg: &TrainConfig,
    opts: &RunOptions,
    fp: &str,
    (behavior, critic): (&ScoreNet, &IqlCritic),
    upstream: String,
) -> Result<(StageReport, Vec<(u64, PathBuf)>), TrainError> {
    const NAME: &str = "policy";
    let _lock = lock_stage(&opts.out, NAME)?;
    // a version is written in milliseconds: an older temporary is a crashed write's
    VersionLock::acquire(&opts.out)?
        .remove_stale_temporaries(std::time::Duration::from_secs(60))?;
    let measured;
    let cfg = if cfg.objective == Objective::Srpo {
        measured = with_measured_beta(cfg, behavior, data);
        &measured
    } else {
        cfg
    };
    let (s, a) = (data.obs_dim, data.act_dim);
    let plan = cfg.preset.policy;
    let loss = cfg
        .policy_loss()
        .ok_or_else(|| TrainError::Stage("SRPO's β was not measured".into()))?;
    let schedule = Cosine {
        lr: 3e-4,
        lr_min: 0.0,
        t_max: plan.steps,
    };
    let hidden = vec![cfg.preset.policy_hidden; cfg.policy_layers];
    let mut rng = stage_rng(cfg.seed, 3);
    let mut st = PolicyStage::new(s, &hidden, a, schedule, loss, &mut rng);
    let (stream, start, snap) = open_stream(NAME, data, cfg, &plan, opts, fp, rng)?;
    if let Some((file, path)) = snap {
        let mut dims = vec![s];
        dims.extend(&hidden);
        dims.push(a);
        st.policy = Mlp::load(
            &file.tensors,
            "net.",
            &dims,
            st.policy.activation,
            st.policy.output_activation,
        )
        .map_err(|e| stage_err(&path, e))?;
        file.take_adam(&path, "opt", &mut st.opt)?;
    }
    let writer = VersionWriter {
        out: &opts.out,
        data,
        cfg,
        upstream,
        behavior: behavior
            .to_component()
            .map_err(|e| TrainError::Write(e.to_string()))?,
        critic: critic
            .to_component(s, a)
            .map_err(|e| TrainError::Write(e.to_string()))?,
        written: Vec::new(),
    };
    let mut runner = PolicyRunner {
        st,
        stream,
        behavior,
        critic,
        writer,
        save_every: cfg.preset.save_every.max(1),
        total: plan.steps,
    };
    let columns = runner.st.columns();
    let report = drive(NAME, columns, &plan, start, opts, false, &mut runner)?;
    runner.writer.write(&runner.st.policy, plan.steps)?;
    let _ = std::fs::remove_file(resume_path(&opts.out, NAME));
    Ok((report, runner.writer.written))
}

/// `cfg` with SRPO's β measured if the rule asks for it ([`Beta::Coverage`]), after printing
/// the behaviour model's ε-loss levels the policy log is read against.
fn with_measured_beta(cfg: &TrainConfig, behavior: &ScoreNet, data: &Dataset) -> TrainConfig {
    // its own stream: the training's draws are the same with or without it
    let levels = eps_levels(behavior, data, &mut stage_rng(cfg.seed, 4));
    let coverage = levels.coverage();
    eprintln!(
        "srpo-train: the behaviour model's ε-loss at the data's own actions is {:.4}; the \
         log's eps_loss is the same at the policy's (lower: more typical of the data). At \
         uniform actions in the box it is {:.4}: coverage {coverage:.3}",
        levels.data, levels.uniform
    );
    let mut cfg = cfg.clone();
    if cfg.beta == Beta::Coverage {
        let beta = beta_from_coverage(coverage);
        eprintln!("srpo-train: β = 1/(coverage − 1), at most {COVERAGE_BETA_MAX}: {beta:.4}");
        cfg.beta = Beta::Measured { coverage, beta };
    }
    cfg
}

fn prefixed(
    prefix: &str,
    t: BTreeMap<String, srpo_model_format::Tensor>,
) -> BTreeMap<String, srpo_model_format::Tensor> {
    t.into_iter()
        .map(|(k, v)| (format!("{prefix}{k}"), v))
        .collect()
}

fn check_dims(path: &Path, got: (usize, usize), want: (usize, usize)) -> Result<(), TrainError> {
    if got != want {
        return Err(TrainError::Stage(format!(
            "{} has obs/act dims {}/{}, the dataset {}/{}",
            path.display(),
            got.0,
            got.1,
            want.0,
            want.1
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::bandit::Bandit;

    #[test]
    fn only_the_reward_reading_stages_see_a_reward_change() {
        let data = Bandit::EightGaussians.dataset(64, &mut Rng::new(1));
        let mut scaled = data.clone();
        scaled.multiply_rewards(0.5);
        assert_eq!(
            fingerprint(&data, "behavior"),
            fingerprint(&scaled, "behavior")
        );
        for stage in ["critic", "policy"] {
            assert_ne!(fingerprint(&data, stage), fingerprint(&scaled, stage));
        }
        let mut moved = data.clone();
        moved.act[0] += 0.1;
        assert_ne!(
            fingerprint(&data, "behavior"),
            fingerprint(&moved, "behavior")
        );
    }
}
