//! The subcommands.

use std::path::{Path, PathBuf};
use std::time::{Instant, SystemTime};

use anyhow::{Context, Result, bail};
use srpo_model_format::import::{ImportOptions, model_from_state_dict, read_pth, read_state_dict};
use srpo_model_format::{
    Activation, FormatError, ModelFile, ModelInfo, VersionLock, default_file_name, hex_sha256,
    rfc3339_utc,
};
use srpo_policy::{Kernel, KernelChoice, Policy};

pub fn inspect(path: &Path, json: bool) -> Result<()> {
    let limit = srpo_model_format::Limits::default().max_file_bytes;
    let len = std::fs::metadata(path)
        .with_context(|| format!("reading {}", path.display()))?
        .len();
    if len > limit {
        bail!(
            "{}: {len} bytes, over the {limit}-byte model file limit",
            path.display()
        );
    }
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let file_sha = hex_sha256(&bytes);
    // validate the bytes already read (one read, and the checksum is of what was validated)
    let m = ModelFile::parse(&bytes).map_err(|error| FormatError::Invalid {
        path: path.to_path_buf(),
        error,
    })?;
    let p = &m.policy;
    let components: Vec<&str> = [
        m.behavior.as_ref().map(|_| "behavior"),
        m.critic.as_ref().map(|_| "critic"),
    ]
    .into_iter()
    .flatten()
    .collect();
    let params: usize = p
        .layers()
        .iter()
        .map(|l| l.weight.len() + l.bias.len())
        .sum();
    if json {
        let v = serde_json::json!({
            "file": path.display().to_string(),
            "valid": true,
            "bytes": bytes.len(),
            "file_sha256": file_sha,
            "data_sha256": m.data_sha256,
            "format_version": m.format_version,
            "model_version": m.info.model_version,
            "obs_dim": p.obs_dim(),
            "act_dim": p.act_dim(),
            "hidden": p.hidden(),
            "activation": p.activation().as_str(),
            "output_activation": p.output_activation().as_str(),
            "obs_norm": p.obs_norm().is_some(),
            "policy_parameters": params,
            "components": components,
            "created_at": m.info.created_at,
            "dataset": m.info.dataset,
            "provenance": m.info.provenance,
            "extra": m.info.extra,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    let or_dash = |s: &Option<String>| s.clone().unwrap_or_else(|| "-".into());
    println!("file            {} ({} bytes)", path.display(), bytes.len());
    println!("validation      ok");
    println!("file sha256     {file_sha}");
    println!(
        "data sha256     {}",
        m.data_sha256
            .as_deref()
            .map_or("absent (not verified)".to_string(), |s| format!(
                "{s} (verified)"
            ))
    );
    println!("format version  {}", m.format_version);
    println!("model version   {}", m.info.model_version);
    println!(
        "policy          {} -> {} -> {}  ({params} parameters)",
        p.obs_dim(),
        p.hidden()
            .iter()
            .map(usize::to_string)
            .collect::<Vec<_>>()
            .join(" -> "),
        p.act_dim()
    );
    println!(
        "activations     hidden {}, output {}",
        p.activation(),
        p.output_activation()
    );
    println!(
        "obs norm        {}",
        if p.obs_norm().is_some() {
            "mean/std tensors"
        } else {
            "none"
        }
    );
    println!(
        "components      {}",
        if components.is_empty() {
            "-".to_string()
        } else {
            components.join(", ")
        }
    );
    println!("created at      {}", or_dash(&m.info.created_at));
    println!("dataset         {}", or_dash(&m.info.dataset));
    println!("provenance      {}", or_dash(&m.info.provenance));
    for (k, v) in &m.info.extra {
        println!("extra           {k} = {v}");
    }
    Ok(())
}

fn parse_obs(text: &str, want: usize) -> Result<Vec<f32>> {
    let obs = srpo_policy::observation::parse_observation(text).map_err(anyhow::Error::msg)?;
    if obs.len() != want {
        bail!("--obs has {} values, the model takes {want}", obs.len());
    }
    Ok(obs)
}

fn policy_for(m: &ModelFile, kernel: KernelChoice) -> Result<Policy> {
    match kernel.kernel() {
        None => Ok(Policy::new(&m.policy)),
        Some(k) => Ok(Policy::with_kernel(&m.policy, k)?),
    }
}

pub fn act(path: &Path, obs: &str, json: bool, kernel: KernelChoice) -> Result<()> {
    let m = ModelFile::read(path)?;
    let obs = parse_obs(obs, m.policy.obs_dim())?;
    let policy = policy_for(&m, kernel)?;
    let mut action = vec![0.0f32; policy.act_dim()];
    policy.act(&obs, &mut action)?;
    if json {
        let v = serde_json::json!({ "action": action, "model_version": m.info.model_version });
        println!("{v}");
    } else {
        let values: Vec<String> = action.iter().map(|v| format!("{v:.7}")).collect();
        println!(
            "action {}  (model version {}, kernel {})",
            values.join(","),
            m.info.model_version,
            policy.kernel()
        );
    }
    Ok(())
}

/// Arguments of `import`.
#[derive(Debug, clap::Args)]
pub struct ImportArgs {
    /// The state_dict file.
    state_dict: PathBuf,
    /// Directory to write `model-vNNNNNNNN.safetensors` into (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// Model version; default: one above every version already in DIR (any model file's header,
    /// any model-vN name), so a server watching DIR serves it. Numbered under DIR's version
    /// lock, which srpo-train takes too.
    #[arg(long)]
    version: Option<u64>,
    /// Hidden-layer activation (SRPO: relu).
    #[arg(long, value_enum, default_value_t = Activation::Relu)]
    activation: Activation,
    /// Output activation (SRPO: tanh).
    #[arg(long, value_enum, default_value_t = Activation::Tanh)]
    output_activation: Activation,
    /// Dataset name recorded in the file's provenance.
    #[arg(long)]
    dataset: Option<String>,
    /// Replace an existing file of the same version.
    #[arg(long)]
    force: bool,
}

pub fn import(a: &ImportArgs) -> Result<()> {
    let sd = read_state_dict(&a.state_dict)?;
    let opts = ImportOptions {
        info: ModelInfo {
            // numbered below, under the directory's lock, once every check has passed
            model_version: a.version.unwrap_or(1),
            created_at: Some(rfc3339_utc(SystemTime::now())),
            dataset: a.dataset.clone(),
            provenance: Some(format!(
                "srpo-model {} import {}",
                env!("CARGO_PKG_VERSION"),
                a.state_dict.display()
            )),
            ..ModelInfo::default()
        },
        activation: a.activation,
        output_activation: a.output_activation,
    };
    let mut model = model_from_state_dict(&a.state_dict, sd, &opts)?;
    // every check a server makes, in memory, before DIR, its lock or a version number is
    // touched: a refused import leaves DIR exactly as it was
    model
        .to_checked_bytes()
        .with_context(|| format!("{}", a.state_dict.display()))?;
    let exists = |version| {
        let dest = a.out.join(default_file_name(version));
        if dest.exists() && !a.force {
            bail!(
                "{} already exists (version {version}); pass --force to replace it or --version to pick another",
                dest.display()
            );
        }
        Ok(dest)
    };
    if let Some(v) = a.version {
        exists(v)?;
    }
    // held until the file is in place, so a trainer writing into the same directory never
    // picks the same number
    let lock = VersionLock::acquire(&a.out)?;
    let version = match a.version {
        Some(v) => v,
        None => lock.next_version()?,
    };
    model.info.model_version = version;
    let dest = exists(version)?;
    model.write_atomic(&dest)?;
    drop(lock);
    // read back through the full validator: what we wrote is what a server will load
    let back = ModelFile::read(&dest)?;
    let p = &back.policy;
    println!(
        "wrote {} (model version {version}, policy {} -> {:?} -> {}{})",
        dest.display(),
        p.obs_dim(),
        p.hidden(),
        p.act_dim(),
        match (&back.behavior, &back.critic) {
            (Some(_), Some(_)) => ", with behaviour model and critic",
            (Some(_), None) => ", with behaviour model",
            (None, Some(_)) => ", with critic",
            (None, None) => "",
        }
    );
    Ok(())
}

pub fn kernels() -> Result<()> {
    let best = Kernel::best();
    for k in Kernel::ALL {
        let state = if !k.is_available() {
            "not supported by this CPU"
        } else if k == best {
            "available (default)"
        } else {
            "available"
        };
        println!("{:<9} {state}", k.name());
    }
    Ok(())
}

/// The hopper policy made with the official PyTorch modules (seed 0), as `torch.save` wrote it.
const BUNDLED_PTH: &[u8] = include_bytes!("../../testdata/srpo-hopper/policy_hopper_seed0.pth");

pub fn demo(iterations: usize) -> Result<()> {
    let dir = tempfile::tempdir().context("creating a temporary model directory")?;
    let src = Path::new("bundled/policy_hopper_seed0.pth");
    println!(
        "1. import the bundled PyTorch state_dict ({} bytes, torch.save format)",
        BUNDLED_PTH.len()
    );
    let sd = read_pth(src, BUNDLED_PTH)?;
    let opts = ImportOptions {
        info: ModelInfo {
            model_version: 1,
            created_at: Some(rfc3339_utc(SystemTime::now())),
            dataset: Some("hopper fixture (random weights, seed 0)".into()),
            provenance: Some("srpo-model demo".into()),
            ..ModelInfo::default()
        },
        ..ImportOptions::default()
    };
    let model = model_from_state_dict(src, sd, &opts)?;
    let path = dir.path().join(default_file_name(1));
    model.write_atomic(&path)?;
    println!("2. wrote {} atomically; validating it:", path.display());
    inspect(&path, false)?;
    let m = ModelFile::read(&path)?;
    let obs: Vec<f32> = (0..m.policy.obs_dim())
        .map(|i| (i as f32 * 0.7).sin() * 0.5)
        .collect();
    println!("3. act on obs {:?}", obs);
    let policy = Policy::new(&m.policy);
    let mut action = vec![0.0f32; policy.act_dim()];
    policy.act(&obs, &mut action)?;
    println!(
        "   action {action:?} (model version {})",
        m.info.model_version
    );
    let mut times = Vec::with_capacity(iterations.max(1));
    for _ in 0..iterations.max(1) {
        let t = Instant::now();
        policy.act(std::hint::black_box(&obs), &mut action)?;
        times.push(t.elapsed().as_nanos() as u64);
    }
    times.sort_unstable();
    let pct = |q: f64| times[((times.len() - 1) as f64 * q) as usize] as f64 / 1000.0;
    println!(
        "4. {} forward passes on kernel {}: p50 {:.2} µs, p99 {:.2} µs, max {:.2} µs (includes clock reads)",
        times.len(),
        policy.kernel(),
        pct(0.5),
        pct(0.99),
        pct(1.0)
    );
    Ok(())
}
