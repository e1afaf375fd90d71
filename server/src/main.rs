//! `srpo-server`: thin binary over [`srpo_server::run`].
#![forbid(unsafe_code)]

use std::ffi::OsString;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{CommandFactory, FromArgMatches, Parser};
use srpo_policy::KernelChoice;
use srpo_server::config_file::args_from_file;
use srpo_server::{ActorConfig, Config, PolicyKind, StreamConfig, WaitMode};

/// Serve an SRPO policy to controller processes over iceoryx2 shared memory.
///
/// Loads the highest valid model version in --models, then answers action requests on the
/// iceoryx2 service --service until SIGINT or SIGTERM. New versions written into --models
/// (atomically, e.g. by `srpo-model import` or `srpo-train`) are validated off the request
/// path and swapped in without dropping a request; invalid files, files of other dims, hidden
/// and temp files are never served, nor files owned by
/// another user, writable by everyone, or reached through a link out of --models. `srpo-client versions|pin|unpin|rollback` control it. Invalid requests (wrong length, NaN,
/// unknown protocol, expired deadline) get an error status; the server never stops on bad
/// input. Logs go to stderr (RUST_LOG=debug shows every rejected request).
///
/// --mode stream also serves topics: observations published on --obs-topic (with a source id
/// and sequence number, up to 64 per sample) are answered on --action-topic; a late
/// subscriber gets each source's last action. Batched requests (up to 64 observations) are
/// always served on SERVICE/batch.
///
/// --policy chooses what answers: SRPO's deterministic policy (one small MLP forward, the
/// default), or a diffusion-sampling baseline over the file's behaviour model and critic —
/// idql (DDPM T=5, N=64, argmax of min twin-Q), sfbc (DPM-Solver-3, 15 evaluations, N=32,
/// four of softmax(100·Q) averaged), dql (DDPM T=5 with the posterior variance, N=50, one
/// draw from softmax(Q)). Samplers need files with a behaviour model and critic (srpo-train
/// writes them); other files are rejected.
///
/// --config FILE reads every setting from a TOML file, one key per long flag
/// (`block-spin-us = 50`); a flag or its environment variable overrides the file. Unknown keys
/// and bad values are errors naming the file and the key, and the server does not start.
/// --check prints the effective settings (a valid config file) and exits. --metrics-addr
/// serves Prometheus metrics over HTTP (GET /metrics), off by default.
#[derive(Debug, Parser, serde::Serialize)]
#[command(name = "srpo-server", version, about, long_about)]
#[serde(rename_all = "kebab-case")]
struct Args {
    /// TOML file of settings, one key per long flag (`max-clients = 8`); flags and
    /// environment variables override it. Example: packaging/srpo-server.toml
    /// (installed as /etc/srpo-serve/example.toml).
    #[arg(long, value_name = "FILE")]
    #[serde(skip)]
    config: Option<PathBuf>,
    /// Check the settings (flags over --config over defaults) and the model directory, print
    /// the effective settings as a config file, and exit.
    #[arg(long)]
    #[serde(skip)]
    check: bool,
    /// Directory of model files (`srpo-model import` or `srpo-train` write them). Required,
    /// here or in --config.
    #[arg(long, env = "SRPO_MODELS", value_name = "DIR")]
    models: Option<PathBuf>,
    /// iceoryx2 service name that clients connect to.
    #[arg(long, env = "SRPO_SERVICE", default_value = "srpo/policy")]
    service: String,
    /// spin: busy-poll for the lowest latency (burns a core; give it a dedicated one).
    /// block: sleep until a client rings (a doorbell socket, or iceoryx2's event for clients
    /// without one), no CPU while idle.
    #[arg(long, value_enum, default_value_t = WaitMode::Block)]
    #[serde(serialize_with = "choice")]
    wait: WaitMode,
    /// Block mode: while requests arrive back to back (less than 4x this apart), keep polling
    /// this many µs after each before sleeping again, to catch the next one without a
    /// wake-up. Fixed-rate loops with larger gaps sleep at once. 0: never poll.
    #[arg(long, default_value_t = 50)]
    block_spin_us: u64,
    /// Pin the serving thread to this CPU (Linux).
    #[arg(long)]
    pin_cpu: Option<usize>,
    /// Most clients at once (sizes the shared memory).
    #[arg(long, default_value_t = 32)]
    max_clients: usize,
    /// Interval between dead-client cleanups, ms (on a thread of their own, off the request path).
    #[arg(long, default_value_t = 250)]
    cleanup_ms: u64,
    /// Rescan the model directory this often besides inotify events, ms (0: no hot reload).
    #[arg(long, default_value_t = 500)]
    poll_ms: u64,
    /// Interval between stats log lines, s (0: never).
    #[arg(long, default_value_t = 10)]
    stats_secs: u64,
    /// Log as JSON lines instead of human-readable text.
    #[arg(long)]
    log_json: bool,
    /// SRPO's forward kernel (auto: the fastest this CPU supports).
    #[arg(long, value_enum, default_value_t = KernelChoice::Auto)]
    #[serde(serialize_with = "choice")]
    kernel: KernelChoice,
    /// What answers requests: srpo (the policy), or a diffusion sampler idql, sfbc, dql.
    #[arg(long, value_enum, default_value_t = PolicyKind::Srpo)]
    #[serde(serialize_with = "choice")]
    policy: PolicyKind,
    /// Samplers: candidate actions per request (default: idql 64, sfbc 32, dql 50).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=4096))]
    candidates: Option<u32>,
    /// Samplers: DDPM steps (idql, dql; default 5) or DPM-Solver evaluations (sfbc; default 15).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=1000))]
    steps: Option<u32>,
    /// Samplers: threads the candidates are split over, the serving thread included.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=256))]
    sampler_threads: u32,
    /// Samplers: seed of the sampling noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// SRPO: threads a batched request of 16 or more observations is split over, the serving
    /// thread included. 2 takes about a third off a batch of 64 when batches come back to back
    /// and a second core is free; a batch more than 100 µs after the last stays on the serving
    /// thread (the helper, which polls for 100 µs after each batch and then sleeps, would cost
    /// its wake-up).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=256))]
    batch_threads: u32,
    /// request: answer request-response clients (always on, with batched requests on
    /// SERVICE/batch). stream: also subscribe to observations on --obs-topic and publish each
    /// action on --action-topic, with the observation's source id and sequence number.
    #[arg(long, value_enum, default_value_t = Mode::Request)]
    #[serde(serialize_with = "choice")]
    mode: Mode,
    /// Stream mode: the observation topic (default SERVICE/obs).
    #[arg(long)]
    obs_topic: Option<String>,
    /// Stream mode: the action topic (default SERVICE/actions).
    #[arg(long)]
    action_topic: Option<String>,
    /// Stream mode: sources whose last action a late subscriber is sent.
    #[arg(long, default_value_t = 64)]
    history: usize,
    /// Stream mode: observation samples buffered for the server; publishers see
    /// backpressure beyond it, never a silent overwrite.
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u32).range(1..=65536))]
    obs_buffer: u32,
    /// Also read model files owned by other users or writable by everyone. By default they are
    /// refused (a model file decides every action the robot takes); links must point inside
    /// --models either way.
    #[arg(long)]
    allow_foreign_files: bool,
    /// iceoryx2 domain: only clients with the same domain see this server.
    #[arg(long, env = "SRPO_DOMAIN")]
    domain: Option<String>,
    /// iceoryx2 root directory for its files (default: iceoryx2's own).
    #[arg(long, env = "SRPO_IOX_ROOT")]
    iox_root: Option<PathBuf>,
    /// Serve Prometheus metrics (GET /metrics) on this address, e.g. 127.0.0.1:9464 (port 0:
    /// any free port, logged). Off by default; keep it on loopback unless a scraper on
    /// another host needs it.
    #[arg(long, value_name = "ADDR")]
    metrics_addr: Option<SocketAddr>,
}

/// Long flags a config file may not set.
const NOT_IN_FILES: [&str; 2] = ["config", "check"];

/// The command line over the config file over the defaults. Bad flags exit like clap does;
/// a bad file is an error naming the file and the key.
fn settings() -> Result<Args, String> {
    let cmd = Args::command();
    let argv: Vec<OsString> = std::env::args_os().collect();
    let cli = cmd.clone().get_matches_from(&argv);
    let matches = match cli.get_one::<PathBuf>("config") {
        None => cli,
        Some(path) => {
            let file =
                args_from_file(&cmd, &cli, path, &NOT_IN_FILES).map_err(|e| e.to_string())?;
            let merged = argv
                .iter()
                .take(1)
                .cloned()
                .chain(file)
                .chain(argv.iter().skip(1).cloned());
            cmd.get_matches_from(merged)
        }
    };
    Args::from_arg_matches(&matches).map_err(|e| e.to_string())
}

fn main() -> ExitCode {
    let args = match settings() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
    };
    let Some(models) = args.models.clone() else {
        eprintln!(
            "error: no model directory: give --models DIR, SRPO_MODELS, or `models` in the --config file"
        );
        return ExitCode::from(2);
    };
    if args.check {
        return check(&args, &models);
    }
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    if args.log_json {
        builder.json().init();
    } else {
        builder.init();
    }
    let stream = (args.mode == Mode::Stream).then(|| {
        let mut s = StreamConfig::for_service(&args.service);
        if let Some(t) = &args.obs_topic {
            s.obs_topic = t.clone();
        }
        if let Some(t) = &args.action_topic {
            s.action_topic = t.clone();
        }
        s.history = args.history;
        s.obs_buffer = args.obs_buffer as usize;
        s.max_ports = args.max_clients;
        s
    });
    let config = Config {
        stream,
        wait: args.wait,
        block_spin: Duration::from_micros(args.block_spin_us),
        pin_cpu: args.pin_cpu,
        max_clients: args.max_clients,
        cleanup_interval: Duration::from_millis(args.cleanup_ms.max(1)),
        reload_poll: (args.poll_ms > 0).then(|| Duration::from_millis(args.poll_ms)),
        stats_interval: (args.stats_secs > 0).then(|| Duration::from_secs(args.stats_secs)),
        allow_foreign_files: args.allow_foreign_files,
        domain: args.domain,
        iox_root: args.iox_root,
        metrics_addr: args.metrics_addr,
        actor: ActorConfig {
            kind: args.policy,
            kernel: args.kernel.kernel(),
            candidates: args.candidates.map(|n| n as usize),
            steps: args.steps.map(|n| n as usize),
            threads: args.sampler_threads as usize,
            seed: args.seed,
            batch_threads: args.batch_threads as usize,
        },
        ..Config::new(models, args.service)
    };
    match srpo_server::run(&config) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e}");
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

/// `--check`: the model directory is there, and the effective settings, as a config file.
/// What the server serves besides request-response.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Mode {
    /// Request-response clients only (and batched requests).
    Request,
    /// Also the observation and action topics.
    Stream,
}

/// Writes a command-line choice as its name, the form the flag and the config file take.
fn choice<T: clap::ValueEnum, S: serde::Serializer>(v: &T, s: S) -> Result<S::Ok, S::Error> {
    match v.to_possible_value() {
        Some(p) => s.serialize_str(p.get_name()),
        None => Err(serde::ser::Error::custom("a choice without a name")),
    }
}

fn check(args: &Args, models: &std::path::Path) -> ExitCode {
    match std::fs::metadata(models) {
        Ok(m) if m.is_dir() => {}
        Ok(_) => {
            eprintln!("error: models {}: not a directory", models.display());
            return ExitCode::FAILURE;
        }
        Err(e) => {
            eprintln!("error: models {}: {e}", models.display());
            return ExitCode::FAILURE;
        }
    }
    match toml::to_string(args) {
        Ok(text) => {
            let from = args
                .config
                .as_ref()
                .map_or("the command line over the defaults".into(), |p| {
                    format!("the command line over {} over the defaults", p.display())
                });
            println!("# srpo-server: effective settings ({from})\n{text}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: printing the settings: {e}");
            ExitCode::FAILURE
        }
    }
}
