//! `srpo-quality`: the quality counterpart of `srpo-bench`. For one dataset it trains the
//! behaviour model and critic once, then every policy objective (SRPO and the BC / AWR
//! baselines) for each seed on them, evaluates every policy through a real `srpo-server` next
//! to the diffusion samplers served from the same file, and writes `report.md`, `report.json`
//! and a bar chart. Every finished training run and evaluation is kept in the output directory,
//! so a second invocation (after a crash, Ctrl-C, or with more seeds) does only what is missing.
#![forbid(unsafe_code)]

use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use clap::Parser;
use serde_json::{Value, json};
use srpo_benches::{
    StepTimes, output, pendulum_episodes, remove_on_signal_exit, server_bin, sibling_bin, spawn,
    stop, stop_children_on_signal, wait_if_stopping,
};
use srpo_client::{ClientOptions, PolicyClient, WaitMode};
use srpo_model_format::ModelFile;
use srpo_plots::{Bar, Scale, bar_chart};
use srpo_server::actor::PolicyKind;
use srpo_train::config::Preset;
use srpo_train::run::ACTION_SCALE_KEY;
use srpo_train::stages::policy::Objective;

/// How long a client waits for one answer before it calls the server hung. Only a hang
/// should trip it: a sampler's answer (tens of ms) on a machine busy with training, behind a
/// niced server, took more than 10 s once and cost the whole invocation.
const ANSWER_TIMEOUT: Duration = Duration::from_secs(120);

/// Train SRPO and its baselines on one dataset and compare their returns through the server.
///
/// Steps, each kept under --out and skipped when already there: the behaviour model and the
/// critic (`srpo-train --stage behavior`, `--stage critic` into OUT/shared, seed 0); for every
/// objective and seed, the policy on those two stages (`srpo-train --stage policy --objective O
/// --seed S` into OUT/runs/O-seedS, resumed from its snapshot if a run was cut off); then each
/// policy's episodes through `srpo-server` (block mode), and the diffusion samplers (IDQL, SfBC,
/// Diffusion-QL) served from the first policy run's model file, which holds the same behaviour
/// model and critic. Episodes are deterministic, episode i reset from seed 1001 + i.
///
/// Evaluation: `--env pendulum` runs Pendulum-v1's dynamics in Rust (this binary is the
/// client); any other value is a gymnasium id run by `srpo-eval` (the Python client: `pip
/// install ./client/python "gymnasium[mujoco]"`), which also gives the D4RL-normalized score.
///
/// Output: OUT/report.md (a table per policy: mean ± std over seeds of the per-seed mean
/// return, the normalized score, the per-step latency through the server, training seconds),
/// OUT/report.json (one row per policy and seed: dataset, policy, seed, return_mean,
/// return_std, normalized_score, train_s, latency_p50_us, server_p50_us, and beta: SRPO's β,
/// null for the others) and OUT/quality.png (one bar per policy, error bars over seeds).
#[derive(Debug, Parser)]
#[command(name = "srpo-quality", version, long_about)]
struct Cli {
    /// Dataset in D4RL layout (.npz, .hdf5), as srpo-train reads it.
    #[arg(long, required_unless_present = "builtin", conflicts_with = "builtin")]
    dataset: Option<PathBuf>,
    /// A dataset srpo-train generates (pendulum-medium).
    #[arg(long, value_parser = ["pendulum-medium"])]
    builtin: Option<String>,
    /// Where the policies are evaluated: `pendulum` (Rust dynamics), or a gymnasium id through
    /// srpo-eval (e.g. HalfCheetah-v5). Default: from the dataset's name (pendulum*,
    /// halfcheetah*, hopper*, walker2d*).
    #[arg(long)]
    env: Option<String>,
    /// Seeds of the policy stage (0, 1, …); the behaviour model and critic are shared.
    #[arg(long, default_value_t = 3)]
    seeds: u64,
    /// Policy objectives to train.
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [Objective::Srpo, Objective::Bc, Objective::Awr])]
    objectives: Vec<Objective>,
    /// Diffusion samplers to evaluate from the same file (idql, sfbc, dql); `--samplers ''`
    /// for none.
    #[arg(long, value_delimiter = ',', default_value = "idql,sfbc,dql")]
    samplers: Vec<String>,
    /// Episodes per policy and seed.
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    /// srpo-train's preset (step counts and sizes).
    #[arg(long, value_enum, default_value_t = Preset::Small)]
    preset: Preset,
    /// srpo-train's worker threads (default: every core).
    #[arg(long)]
    threads: Option<usize>,
    /// Threads each diffusion sampler splits its candidates over.
    #[arg(long, default_value_t = 2)]
    sampler_threads: usize,
    /// Output directory (the runs, the evaluations and the report).
    #[arg(long, default_value = "quality-report")]
    out: PathBuf,
    /// The srpo-train binary (default: next to this one).
    #[arg(long)]
    train_bin: Option<PathBuf>,
    /// The srpo-server binary (default: next to this one).
    #[arg(long)]
    server_bin: Option<PathBuf>,
    /// The srpo-eval command for gymnasium environments.
    #[arg(long, default_value = "srpo-eval")]
    eval_bin: PathBuf,
    /// No progress bars in srpo-train.
    #[arg(long)]
    no_progress: bool,
    /// Further srpo-train flags for every run, after `--` (e.g. `-- --reward-factor 0.178
    /// --policy-steps 20000`).
    #[arg(last = true)]
    train_args: Vec<String>,
}

/// One policy's evaluation.
#[derive(Debug, Clone)]
struct Eval {
    return_mean: f64,
    return_std: f64,
    normalized: Option<f64>,
    latency_p50_us: f64,
    /// The server's own p50 time per request (None in records written before it was kept).
    server_p50_us: Option<f64>,
}

impl Eval {
    fn to_json(&self) -> Value {
        json!({
            "return_mean": self.return_mean,
            "return_std": self.return_std,
            "normalized_score": self.normalized,
            "latency_p50_us": self.latency_p50_us,
            "server_p50_us": self.server_p50_us,
        })
    }

    fn from_json(v: &Value) -> Option<Eval> {
        Some(Eval {
            return_mean: v["return_mean"].as_f64()?,
            return_std: v["return_std"].as_f64()?,
            normalized: v["normalized_score"].as_f64(),
            latency_p50_us: v["latency_p50_us"].as_f64()?,
            server_p50_us: v["server_p50_us"].as_f64(),
        })
    }
}

/// One row of the report.
struct Row {
    policy: String,
    seed: u64,
    eval: Eval,
    train_s: f64,
    /// SRPO's β as its model file records it (`srpo.beta`); none for the other policies.
    beta: Option<f64>,
}

struct Ctx<'a> {
    cli: &'a Cli,
    train_bin: PathBuf,
    server_bin: PathBuf,
    env: String,
    dataset: String,
    iox_root: tempfile::TempDir,
    domain: String,
    services: u32,
}

impl Drop for Ctx<'_> {
    /// The servers it started are stopped by now; iceoryx2 keeps a domain's management
    /// segment in /dev/shm after its last process, one per invocation otherwise.
    fn drop(&mut self) {
        srpo_tests::procs::remove_shm_leftovers(&self.domain);
    }
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    if let Err(e) =
        stop_children_on_signal("srpo-quality", " (run the same command again to continue)")
    {
        eprintln!("srpo-quality: {e:#}");
        return std::process::ExitCode::FAILURE;
    }
    match run(&cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            wait_if_stopping();
            eprintln!("srpo-quality: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// Writes `value` to `path` through a temporary file, so a crash never leaves half a record.
fn write_json(path: &Path, value: &Value) -> Result<()> {
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(value)?)
        .with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
}

/// The record at `path` if a previous invocation finished it.
fn read_json(path: &Path) -> Result<Option<Value>> {
    match std::fs::read(path) {
        Ok(b) => {
            Ok(Some(serde_json::from_slice(&b).with_context(|| {
                format!("{} is not JSON", path.display())
            })?))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
    }
}

/// The evaluation environment for a dataset name, when --env is not given.
fn default_env(dataset: &str) -> Option<&'static str> {
    let d = dataset.to_ascii_lowercase();
    [
        ("pendulum", "pendulum"),
        ("halfcheetah", "HalfCheetah-v5"),
        ("hopper", "Hopper-v5"),
        ("walker2d", "Walker2d-v5"),
    ]
    .into_iter()
    .find(|(prefix, _)| d.starts_with(prefix))
    .map(|(_, env)| env)
}

impl Ctx<'_> {
    /// srpo-train on the dataset with `args` into `out`; its report, kept as `record`.
    fn train(&self, what: &str, args: &[OsString], out: &Path, record: &Path) -> Result<Value> {
        if let Some(v) = read_json(record)? {
            eprintln!("srpo-quality: {what}: done before ({})", record.display());
            return Ok(v);
        }
        eprintln!("srpo-quality: {what}");
        let c = self.cli;
        let mut cmd = Command::new(&self.train_bin);
        match (&c.dataset, &c.builtin) {
            (Some(p), _) => cmd.arg("--dataset").arg(p),
            (None, Some(b)) => cmd.args(["--builtin", b]),
            (None, None) => bail!("give --dataset FILE or --builtin NAME"),
        };
        cmd.args(["--preset", &preset_name(c.preset)])
            .arg("--out")
            .arg(out)
            .args(["--resume", "--json"])
            .args(args)
            .args(&c.train_args);
        if let Some(t) = c.threads {
            cmd.args(["--threads", &t.to_string()]);
        }
        if c.no_progress {
            cmd.arg("--no-progress");
        }
        let o = output(cmd).with_context(|| format!("running {}", self.train_bin.display()))?;
        if !o.status.success() {
            bail!("{what}: srpo-train failed ({})", o.status);
        }
        let report: Value = serde_json::from_slice(&o.stdout)
            .with_context(|| format!("{what}: srpo-train's report is not JSON"))?;
        write_json(record, &report)?;
        Ok(report)
    }

    /// The policy `kind` of the newest model in `models` through a fresh server: its episodes,
    /// kept as `record`.
    fn evaluate(
        &mut self,
        what: &str,
        models: &Path,
        kind: PolicyKind,
        record: &Path,
    ) -> Result<Eval> {
        if let Some(e) = read_json(record)?.as_ref().and_then(Eval::from_json) {
            eprintln!(
                "srpo-quality: {what}: evaluated before ({})",
                record.display()
            );
            return Ok(e);
        }
        eprintln!(
            "srpo-quality: evaluating {what} on {}: {} episodes",
            self.env, self.cli.episodes
        );
        self.services += 1;
        let service = format!("quality/{}/{}", std::process::id(), self.services);
        let root = self.iox_root.path().to_path_buf();
        let mut cmd = Command::new(&self.server_bin);
        cmd.arg("--models")
            .arg(models)
            .args([
                "--service",
                &service,
                "--wait",
                "block",
                "--stats-secs",
                "0",
            ])
            .args(["--policy", kind.name()])
            .args([
                "--sampler-threads",
                &self.cli.sampler_threads.max(1).to_string(),
            ])
            .args(["--domain", &self.domain])
            .arg("--iox-root")
            .arg(&root)
            .env("RUST_LOG", "warn");
        let child =
            spawn(cmd).with_context(|| format!("starting {}", self.server_bin.display()))?;
        let opts = ClientOptions {
            wait: WaitMode::Block,
            connect_timeout: Duration::from_secs(30),
            timeout: ANSWER_TIMEOUT,
            domain: Some(self.domain.clone()),
            iox_root: Some(root.clone()),
            ..ClientOptions::default()
        };
        let result = self.episodes(&service, &opts, models);
        stop(child);
        let e = result.with_context(|| format!("evaluating {what}"))?;
        write_json(record, &e.to_json())?;
        Ok(e)
    }

    fn episodes(&self, service: &str, opts: &ClientOptions, models: &Path) -> Result<Eval> {
        // connecting waits for the server to come up; srpo-eval then finds it there
        let mut client = PolicyClient::connect(service, opts)?;
        if self.env != "pendulum" {
            drop(client);
            return self.gym_episodes(service);
        }
        let scale = meta_number(&newest_model(models)?, ACTION_SCALE_KEY)?.unwrap_or(1.0) as f32;
        let mut times = StepTimes::new();
        let (mean, std) = pendulum_episodes(&mut client, self.cli.episodes, scale, &mut times)?;
        Ok(Eval {
            return_mean: f64::from(mean),
            return_std: f64::from(std),
            normalized: None,
            latency_p50_us: times.round_trip.value_at_quantile(0.5) as f64 / 1e3,
            server_p50_us: Some(times.server.value_at_quantile(0.5) as f64 / 1e3),
        })
    }

    fn gym_episodes(&self, service: &str) -> Result<Eval> {
        let mut cmd = Command::new(&self.cli.eval_bin);
        cmd.args(["--service", service, "--env", &self.env, "--json"])
            .args([
                "--episodes",
                &self.cli.episodes.to_string(),
                "--seed",
                "1001",
            ])
            .args([
                "--wait",
                "block",
                "--timeout",
                &ANSWER_TIMEOUT.as_secs().to_string(),
                "--domain",
                &self.domain,
            ])
            .arg("--iox-root")
            .arg(self.iox_root.path());
        let o = output(cmd).with_context(|| {
            format!(
                "running {} (pip install ./client/python \"gymnasium[mujoco]\", or --eval-bin)",
                self.cli.eval_bin.display()
            )
        })?;
        if !o.status.success() {
            bail!("{} failed ({})", self.cli.eval_bin.display(), o.status);
        }
        let v: Value =
            serde_json::from_slice(&o.stdout).context("srpo-eval's report is not JSON")?;
        let field = |k: &str| {
            v[k].as_f64()
                .ok_or_else(|| anyhow!("srpo-eval's report has no {k}"))
        };
        Ok(Eval {
            return_mean: field("return_mean")?,
            return_std: field("return_std")?,
            normalized: v["normalized_score"].as_f64(),
            latency_p50_us: v["latency_us"]["p50"]
                .as_f64()
                .ok_or_else(|| anyhow!("srpo-eval's report has no latency"))?,
            server_p50_us: v["server_compute_us"]["p50"].as_f64(),
        })
    }
}

/// A sentence comparing each policy's server time with SRPO's, or nothing without SRPO's.
fn server_ratios(servers: &[(String, f64)]) -> String {
    let Some(&(_, srpo)) = servers.iter().find(|(p, _)| p == "srpo") else {
        return String::new();
    };
    let others: Vec<String> = servers
        .iter()
        .filter(|(p, _)| p != "srpo")
        .map(|(p, v)| format!("{p} {:.0}×", v / srpo.max(1e-3)))
        .collect();
    if others.is_empty() {
        return String::new();
    }
    format!(
        "\nServer time per request against SRPO's: {}.\n",
        others.join(", ")
    )
}

/// The preset as srpo-train's command line spells it.
fn preset_name(p: Preset) -> String {
    clap::ValueEnum::to_possible_value(&p).map_or_else(String::new, |v| v.get_name().to_string())
}

/// The highest-numbered model file in a run's directory (what its server serves).
fn newest_model(dir: &Path) -> Result<ModelFile> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("model-v") && n.ends_with(".safetensors"))
        })
        .collect();
    files.sort();
    let path = files
        .pop()
        .ok_or_else(|| anyhow!("{} holds no model file", dir.display()))?;
    ModelFile::read(&path).with_context(|| format!("reading {}", path.display()))
}

/// A number in a model file's metadata, if the file has `key`.
fn meta_number(model: &ModelFile, key: &str) -> Result<Option<f64>> {
    model
        .info
        .extra
        .get(key)
        .map(|v| {
            v.parse()
                .map_err(|e| anyhow!("model metadata {key} = {v:?}: {e}"))
        })
        .transpose()
}

/// Seconds the report says a stage took to train, over every invocation that trained it (what
/// its file records when it was reused; 0 for a given checkpoint).
fn stage_seconds(report: &Value, stage: &str) -> f64 {
    report["stages"]
        .as_array()
        .into_iter()
        .flatten()
        .filter(|s| s["stage"] == stage)
        .filter_map(|s| s["train_seconds"].as_f64())
        .sum()
}

fn run(cli: &Cli) -> Result<()> {
    if cli.seeds == 0 || cli.objectives.is_empty() {
        bail!("nothing to train: give --seeds ≥ 1 and at least one --objectives");
    }
    let samplers: Vec<PolicyKind> = cli
        .samplers
        .iter()
        .filter(|s| !s.is_empty())
        .map(|s| {
            PolicyKind::from_name(s)
                .filter(|k| *k != PolicyKind::Srpo)
                .ok_or_else(|| anyhow!("--samplers: unknown sampler {s:?} (idql, sfbc, dql)"))
        })
        .collect::<Result<_>>()?;
    let dataset = match (&cli.dataset, &cli.builtin) {
        (Some(p), _) => p
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("dataset")
            .to_string(),
        (None, Some(b)) => b.clone(),
        (None, None) => bail!("give --dataset FILE or --builtin NAME"),
    };
    let env = match (&cli.env, default_env(&dataset)) {
        (Some(e), _) => e.clone(),
        (None, Some(e)) => e.to_string(),
        (None, None) => bail!("--env: no default evaluation environment for {dataset}; give one"),
    };
    std::fs::create_dir_all(&cli.out).with_context(|| format!("creating {}", cli.out.display()))?;
    let mut ctx = Ctx {
        cli,
        train_bin: sibling_bin(
            cli.train_bin.as_deref(),
            "srpo-train",
            "srpo-train",
            "--train-bin",
        )?,
        server_bin: server_bin(cli.server_bin.as_deref())?,
        env,
        dataset,
        iox_root: tempfile::tempdir()?,
        domain: format!("quality{}", std::process::id()),
        services: 0,
    };
    remove_on_signal_exit(ctx.iox_root.path(), &ctx.domain);
    let started = Instant::now();

    let shared = cli.out.join("shared");
    let mut shared_s = Vec::new();
    for stage in ["behavior", "critic"] {
        let report = ctx.train(
            &format!("the {stage} stage (shared)"),
            &["--stage".into(), stage.into()],
            &shared,
            &shared.join(format!("{stage}.json")),
        )?;
        shared_s.push((stage, stage_seconds(&report, stage)));
    }
    let shared_total: f64 = shared_s.iter().map(|s| s.1).sum();
    let stages = shared.join("stages");
    let ckpt = |flag: &str, stage: &str| -> [OsString; 2] {
        [
            flag.into(),
            stages.join(format!("{stage}.safetensors")).into(),
        ]
    };

    let mut rows = Vec::new();
    let mut policy_s: Vec<(Objective, f64)> = Vec::new();
    let mut first_run = None;
    for seed in 0..cli.seeds {
        for &objective in &cli.objectives {
            let name = format!("{}-seed{seed}", objective.name());
            let dir = cli.out.join("runs").join(&name);
            let mut args: Vec<OsString> = vec!["--stage".into(), "policy".into()];
            args.extend(["--objective".into(), objective.name().into()]);
            args.extend(["--seed".into(), seed.to_string().into()]);
            args.extend(ckpt("--behavior-ckpt", "behavior"));
            args.extend(ckpt("--critic-ckpt", "critic"));
            let report = ctx.train(
                &format!("training {name}"),
                &args,
                &dir,
                &dir.join("train.json"),
            )?;
            let secs = stage_seconds(&report, "policy");
            policy_s.push((objective, secs));
            let eval = ctx.evaluate(&name, &dir, PolicyKind::Srpo, &dir.join("eval.json"))?;
            first_run.get_or_insert(dir.clone());
            rows.push(Row {
                policy: objective.name().into(),
                seed,
                eval,
                train_s: shared_total + secs,
                beta: recorded_beta(&dir)?,
            });
        }
    }
    let served_from = first_run.ok_or_else(|| anyhow!("no policy run"))?;
    for kind in samplers {
        let dir = cli.out.join("samplers");
        std::fs::create_dir_all(&dir)?;
        let record = dir.join(format!("{}.json", kind.name()));
        let eval = ctx.evaluate(kind.name(), &served_from, kind, &record)?;
        rows.push(Row {
            policy: kind.name().into(),
            seed: 0,
            eval,
            train_s: shared_total,
            beta: None,
        });
    }
    report(&ctx, &rows, &shared_s, &policy_s, started.elapsed())
}

/// `srpo.beta` of the newest model file in a run's directory (the default β follows from the
/// data, so the report says what it was); none when the file records no β.
fn recorded_beta(dir: &Path) -> Result<Option<f64>> {
    meta_number(&newest_model(dir)?, "srpo.beta")
}

/// Mean and (population) standard deviation.
fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let m = v.iter().sum::<f64>() / n;
    (
        m,
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt(),
    )
}

fn report(
    ctx: &Ctx,
    rows: &[Row],
    shared_s: &[(&str, f64)],
    policy_s: &[(Objective, f64)],
    elapsed: Duration,
) -> Result<()> {
    let cli = ctx.cli;
    let json_rows: Vec<Value> = rows
        .iter()
        .map(|r| {
            json!({
                "dataset": ctx.dataset,
                "policy": r.policy,
                "seed": r.seed,
                "return_mean": r.eval.return_mean,
                "return_std": r.eval.return_std,
                "normalized_score": r.eval.normalized,
                "train_s": r.train_s,
                "latency_p50_us": r.eval.latency_p50_us,
                "server_p50_us": r.eval.server_p50_us,
                "beta": r.beta,
            })
        })
        .collect();
    write_json(&cli.out.join("report.json"), &Value::Array(json_rows))?;

    let mut policies: Vec<&str> = Vec::new();
    for r in rows {
        if !policies.contains(&r.policy.as_str()) {
            policies.push(&r.policy);
        }
    }
    let normalized = rows.iter().all(|r| r.eval.normalized.is_some());
    let mut md = format!(
        "# Quality: {} on {}\n\n{} episodes per policy and seed (seeds 1001 + i), through \
         srpo-server in block mode; `--preset {}`{}. Mean ± std over seeds of each seed's mean \
         return{}. Per step: the p50 of the client's round trip (environment step excluded) and of \
         the server's own time per request (the answers' compute time).\n\n| policy | seeds | \
         return | {}p50 µs per step | server µs per request | train s |\n\
         |---|---:|---:|{}---:|---:|---:|\n",
        ctx.dataset,
        ctx.env,
        cli.episodes,
        preset_name(cli.preset),
        if cli.train_args.is_empty() {
            String::new()
        } else {
            format!(", srpo-train {}", cli.train_args.join(" "))
        },
        if normalized {
            " (and of the D4RL-normalized score)"
        } else {
            ""
        },
        if normalized { "normalized | " } else { "" },
        if normalized { "---:|" } else { "" },
    );
    let mut bars = Vec::new();
    let mut servers: Vec<(String, f64)> = Vec::new();
    for p in &policies {
        let mine: Vec<&Row> = rows.iter().filter(|r| r.policy == *p).collect();
        let (ret, ret_sd) = mean_std(&mine.iter().map(|r| r.eval.return_mean).collect::<Vec<_>>());
        let (lat, _) = mean_std(
            &mine
                .iter()
                .map(|r| r.eval.latency_p50_us)
                .collect::<Vec<_>>(),
        );
        let server = mine
            .iter()
            .map(|r| r.eval.server_p50_us)
            .collect::<Option<Vec<f64>>>()
            .map(|v| mean_std(&v).0);
        let (train, _) = mean_std(&mine.iter().map(|r| r.train_s).collect::<Vec<_>>());
        let norm = mine
            .iter()
            .map(|r| r.eval.normalized)
            .collect::<Option<Vec<f64>>>()
            .map(|v| mean_std(&v));
        md.push_str(&format!(
            "| {p} | {} | {ret:.1} ± {ret_sd:.1} | ",
            mine.len()
        ));
        if let Some((n, sd)) = norm.filter(|_| normalized) {
            md.push_str(&format!("{n:.1} ± {sd:.1} | "));
        }
        let server_cell = server.map_or_else(|| "—".to_string(), |v| format!("{v:.1}"));
        md.push_str(&format!("{lat:.1} | {server_cell} | {train:.0} |\n"));
        if let Some(v) = server {
            servers.push((p.to_string(), v));
        }
        let (value, error) = norm.filter(|_| normalized).unwrap_or((ret, ret_sd));
        bars.push(Bar {
            label: p.to_string(),
            value,
            error,
        });
    }
    md.push_str(&server_ratios(&servers));
    let betas: Vec<String> = rows
        .iter()
        .filter_map(|r| r.beta.map(|b| format!("{b:.4} (seed {})", r.seed)))
        .collect();
    if !betas.is_empty() {
        md.push_str(&format!(
            "\nSRPO's β, as its model files record it (by default from the data's coverage of \
             the action box, docs/TRAINING.md): {}.\n",
            betas.join(", ")
        ));
    }
    md.push_str("\nWall time per stage (seconds): ");
    let mut parts: Vec<String> = shared_s
        .iter()
        .map(|(s, t)| format!("{s} {t:.0} (shared)"))
        .collect();
    for o in &cli.objectives {
        let (m, _) = mean_std(
            &policy_s
                .iter()
                .filter(|(p, _)| p == o)
                .map(|p| p.1)
                .collect::<Vec<_>>(),
        );
        parts.push(format!("{} policy {m:.0} per seed", o.name()));
    }
    md.push_str(&parts.join(", "));
    md.push_str(&format!(
        ". Samplers are served from the first run's file (its behaviour model and critic are \
         the shared ones) and evaluated once; their train s is the shared stages'. This \
         invocation took {:.0} s (stages and evaluations done before are reused).\n",
        elapsed.as_secs_f64()
    ));
    std::fs::write(cli.out.join("report.md"), &md)
        .with_context(|| format!("writing {}", cli.out.join("report.md").display()))?;
    let y = if normalized {
        "D4RL-normalized score"
    } else {
        "return"
    };
    bar_chart(
        &cli.out.join("quality.png"),
        &format!("{} on {}", ctx.dataset, ctx.env),
        y,
        &bars,
        Scale::Linear,
    )?;
    print!("{md}");
    Ok(())
}
