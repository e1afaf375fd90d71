//! `srpo-bench`: SRPO's deterministic policy against the diffusion-sampling baselines (IDQL,
//! SfBC-style, Diffusion-QL-style) served by the same `srpo-server`, and the transports the
//! server is measured against, in one run: variants interleaved over rounds, bounded in count
//! and time; a markdown table, a JSON file and PNG plots.
//!
//! Rows:
//! - `forward`: the in-process computation of an action (SRPO's forward; a sampler's N
//!   candidates, T steps and selection) on 1 and on `--sampler-threads` threads;
//! - `end_to_end`: client → `srpo-server --policy KIND` → client over iceoryx2 (spin; block),
//!   and SRPO over a blocking Unix-domain socket with the same forward;
//! - transport only (`policy` = `echo`): a server without a model over iceoryx2, UDS and TCP
//!   at several observation sizes.
#![forbid(unsafe_code)]

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Barrier;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use clap::{Parser, Subcommand};
use hdrhistogram::Histogram;
use iceoryx2::prelude::*;
use indicatif::{ProgressBar, ProgressStyle};
use srpo_benches::{
    StepTimes, new_hist, output, pendulum_episodes, remove_on_signal_exit, server_bin, spawn, stop,
    stop_children_on_signal, wait_if_stopping,
};
use srpo_client::{ActionSubscriber, ClientOptions, ObservationPublisher, PolicyClient, WaitMode};
use srpo_model_format::{BehaviorSpec, CriticSpec, ModelFile, ModelInfo, default_file_name};
use srpo_plots::{Scale, Series, bar_chart_log, line_chart};
use srpo_policy::{Policy, SPLIT_MIN_ROWS};
use srpo_server::actor::{Actor, ActorConfig, PolicyKind};
use srpo_wire::{
    Doorbell, DoorbellNames, FLAG_DOORBELL, MAX_ACT, PROTOCOL_VERSION, PolicyResponse,
    RequestHeader, Ringer, ServiceNames, iceoryx_config, policy_attributes,
};

/// SRPO vs diffusion-sampling baselines, in-process and through the server, plus transports.
///
/// With no arguments it benchmarks a built-in model of HalfCheetah dims (obs 17, act 6; the
/// paper's networks: policy 256×256, behaviour ScoreNet 3 blocks of 256→1024, twin Q 256×256)
/// with random weights, which is fine for latency, and finishes in about two minutes. Every
/// end-to-end measurement starts its own server process, warms up, times requests one at a
/// time from this process and stops the server, so no idle spinning server steals CPU from the
/// next variant. Variants are interleaved over the rounds (order rotated, reversed every other
/// round). Samplers are served with --sampler-threads threads in block mode and one thread in
/// spin mode (a spinning client, a spinning server thread and a helper would oversubscribe two
/// cores). Writes report.md, report.json and the plots into --out. With --eval it also runs
/// episodes with every policy kind and reports the return next to the latency (quality.json).
#[derive(Debug, Parser)]
#[command(name = "srpo-bench", version, long_about)]
struct Cli {
    /// A trained model file (needs the behaviour model and critic for the sampler rows);
    /// default: the built-in random model of HalfCheetah dims.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Policy kinds to measure.
    #[arg(long, value_delimiter = ',', default_value = "srpo,idql,sfbc,dql")]
    policies: Vec<String>,
    /// Timed requests per round for SRPO and transport-only variants.
    #[arg(long, default_value_t = 10_000)]
    n: u64,
    /// Timed actions per round for sampler variants (each takes milliseconds).
    #[arg(long, default_value_t = 40)]
    n_sampler: u64,
    /// Rounds over all variants.
    #[arg(long, default_value_t = 3)]
    rounds: usize,
    /// Batch sizes K of SRPO's batched rows (K observations per request or stream sample;
    /// the report gives the cost per observation); `--batches ''` for none.
    #[arg(long, value_delimiter = ',', default_value = "8,64")]
    batches: Vec<String>,
    /// Observation sizes (floats) of the transport-only rows; `--sizes ''` for none.
    #[arg(long, value_delimiter = ',', default_value = "17,1024,65536")]
    sizes: Vec<String>,
    /// Threads a sampler splits its candidates over (in-process rows and block-mode server).
    #[arg(long, default_value_t = 2)]
    sampler_threads: usize,
    /// Also measure SRPO's batches of 16 or more split over this many threads (in-process,
    /// and through a block-mode server with --batch-threads, next to the same server on one
    /// thread); 1: no such rows. Not with --pin, which leaves each side one core.
    #[arg(long, default_value_t = 2)]
    batch_threads: usize,
    /// Pin the server's serving thread to CPU 1 and this client to CPU 0.
    #[arg(long)]
    pin: bool,
    /// Server's --block-spin-us in the adaptive SRPO block variant.
    #[arg(long, default_value_t = 50)]
    server_block_spin_us: u64,
    /// Client's block_spin in the adaptive SRPO block variant, µs.
    #[arg(long, default_value_t = 20)]
    client_block_spin_us: u64,
    /// Sleep this many µs between requests (1000 = a 1 kHz control loop; 0 = back to back).
    #[arg(long, default_value_t = 0)]
    gap_us: u64,
    /// Also measure SRPO in block mode with this many clients at once (threads of this
    /// process, each its own connection, each a fixed-rate loop with one request every
    /// --gap-us): with doorbell wake-ups, their ticks staggered evenly over one gap
    /// (independent controllers) and aligned (controllers on one clock, every tick's requests
    /// at once), and with iceoryx2's broadcast event, staggered; the rows give every
    /// request's latency. 0: no such rows.
    #[arg(long, default_value_t = 0)]
    clients: usize,
    /// Stop starting new measurements after this many seconds.
    #[arg(long, default_value_t = 100)]
    max_seconds: u64,
    /// Directory for report.md, report.json, latency_cdf.png and p50_by_policy.png.
    #[arg(long, default_value = "bench-report")]
    out: PathBuf,
    /// Also write the JSON rows to this file.
    #[arg(long)]
    json: Option<PathBuf>,
    /// The srpo-server binary (default: next to this one).
    #[arg(long)]
    server_bin: Option<PathBuf>,
    /// The C++ client example (examples/cpp-controller, built by scripts/build-c-examples.sh)
    /// for the C++ rows (SRPO through the C ABI, spin and block). Default: target/c-examples/
    /// of this binary's target directory, when it is there; without it the rows are skipped.
    #[arg(long)]
    cpp_client: Option<PathBuf>,
    /// No progress bar (log lines instead).
    #[arg(long)]
    no_progress: bool,
    /// Also evaluate every policy kind through the server on this environment and report the
    /// return next to the per-step latency (pendulum: Pendulum-v1's dynamics in Rust; needs a
    /// model trained on it, e.g. `srpo-train --dataset pendulum-medium.npz`).
    #[arg(long, value_parser = ["pendulum"])]
    eval: Option<String>,
    /// Episodes per policy kind for --eval (seeds 1001, 1002, …).
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    #[command(subcommand)]
    role: Option<Role>,
}

#[derive(Debug, Subcommand)]
enum Role {
    /// (internal) A baseline server process.
    #[command(hide = true)]
    Serve {
        /// echo-iox, uds or tcp.
        #[arg(long)]
        kind: String,
        /// Observation floats per request.
        #[arg(long)]
        obs: usize,
        /// spin or block (echo-iox).
        #[arg(long, default_value = "spin")]
        wait: String,
        /// Socket path, TCP port or iceoryx2 service.
        #[arg(long)]
        addr: String,
        /// iceoryx2 domain.
        #[arg(long)]
        domain: Option<String>,
        /// iceoryx2 root.
        #[arg(long)]
        iox_root: Option<PathBuf>,
        /// Run this model's forward for every request (UDS/TCP).
        #[arg(long)]
        model: Option<PathBuf>,
        /// Pin to this CPU.
        #[arg(long)]
        pin: Option<usize>,
    },
}

/// Action width of the echo servers (HalfCheetah's).
const ACT: usize = 6;
const RESPONSE_BYTES: usize = 32 + 4 * MAX_ACT;

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.role {
        Some(Role::Serve {
            kind,
            obs,
            wait,
            addr,
            domain,
            iox_root,
            model,
            pin,
        }) => {
            if let Some(cpu) = pin {
                pin_to(cpu);
            }
            let policy = match model {
                Some(m) => Some(Policy::new(&ModelFile::read(&m)?.policy)),
                None => None,
            };
            match kind.as_str() {
                "uds" => {
                    let _ = std::fs::remove_file(&addr);
                    let l = UnixListener::bind(&addr)?;
                    let (s, _) = l.accept()?;
                    serve_stream(s, obs, policy.as_ref())
                }
                "tcp" => {
                    let l = TcpListener::bind(("127.0.0.1", addr.parse::<u16>()?))?;
                    let (s, _) = l.accept()?;
                    s.set_nodelay(true)?;
                    serve_stream(s, obs, policy.as_ref())
                }
                "echo-iox" => {
                    serve_echo_iox(&addr, obs, &wait, domain.as_deref(), iox_root.as_deref())
                }
                other => bail!("unknown server kind {other}"),
            }
        }
        None => {
            stop_children_on_signal("srpo-bench", "")?;
            let done = orchestrate(&cli);
            if done.is_err() {
                wait_if_stopping();
            }
            done
        }
    }
}

#[cfg(target_os = "linux")]
fn pin_to(cpu: usize) {
    // any CPU the kernel allows: the echo servers are children of this process, which pinned
    // itself to CPU 0, and get_core_ids would list only that one
    if !core_affinity::set_for_current(core_affinity::CoreId { id: cpu }) {
        eprintln!("warning: could not pin to CPU {cpu}");
    }
}

#[cfg(not(target_os = "linux"))]
fn pin_to(_: usize) {}

// ---------- the byte encoding shared by the socket baselines (same sizes as the shm types) ----

fn encode_request(buf: &mut Vec<u8>, seq: u64, obs: &[f32]) {
    buf.clear();
    buf.extend(PROTOCOL_VERSION.to_le_bytes());
    buf.extend(0u32.to_le_bytes());
    buf.extend(seq.to_le_bytes());
    buf.extend(0u64.to_le_bytes());
    for v in obs {
        buf.extend(v.to_le_bytes());
    }
}

fn serve_stream<S: Read + Write>(mut s: S, obs_len: usize, policy: Option<&Policy>) -> Result<()> {
    let mut req = vec![0u8; 24 + 4 * obs_len];
    let mut obs = vec![0f32; obs_len];
    let mut resp = [0u8; RESPONSE_BYTES];
    let mut action = vec![0f32; policy.map_or(ACT, Policy::act_dim)];
    loop {
        if s.read_exact(&mut req).is_err() {
            return Ok(()); // client closed
        }
        let t0 = Instant::now();
        for (o, c) in obs.iter_mut().zip(req[24..].chunks_exact(4)) {
            *o = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
        }
        if let Some(p) = policy {
            p.act(&obs, &mut action)?;
        } else {
            for (a, o) in action
                .iter_mut()
                .zip(obs.iter().chain(std::iter::repeat(&0.0)))
            {
                *a = *o;
            }
        }
        resp[..8].copy_from_slice(&req[8..16]);
        resp[16..24].copy_from_slice(&(t0.elapsed().as_nanos() as u64).to_le_bytes());
        resp[28..32].copy_from_slice(&(action.len() as u32).to_le_bytes());
        for (i, a) in action.iter().enumerate() {
            resp[32 + 4 * i..36 + 4 * i].copy_from_slice(&a.to_le_bytes());
        }
        s.write_all(&resp)?;
    }
}

/// An iceoryx2 server speaking the srpo wire protocol that answers without a model.
fn serve_echo_iox(
    service: &str,
    obs: usize,
    wait: &str,
    domain: Option<&str>,
    root: Option<&Path>,
) -> Result<()> {
    let e = |x: &dyn std::fmt::Debug| anyhow!("{x:?}");
    let config = iceoryx_config(domain, root).map_err(|x| anyhow!(x))?;
    let node = NodeBuilder::new()
        .config(&config)
        .create::<ipc::Service>()
        .map_err(|x| e(&x))?;
    let names = ServiceNames::new(service);
    let attrs = policy_attributes(obs, ACT).map_err(|x| anyhow!(x))?;
    let sname = |s: &str| -> Result<ServiceName> { s.try_into().map_err(|x| e(&x)) };
    let svc = node
        .service_builder(&sname(&names.policy)?)
        .request_response::<[f32], PolicyResponse>()
        .request_user_header::<RequestHeader>()
        .open_or_create_with_attributes(&attrs)
        .map_err(|x| e(&x))?;
    let wake_server = node
        .service_builder(&sname(&names.wake_server)?)
        .event()
        .open_or_create()
        .map_err(|x| e(&x))?;
    let wake_clients = node
        .service_builder(&sname(&names.wake_clients)?)
        .event()
        .open_or_create()
        .map_err(|x| e(&x))?;
    let notifier = wake_clients
        .notifier_builder()
        .create()
        .map_err(|x| e(&x))?;
    // the server port last, so a client that sees it finds the events too
    let server = svc.server_builder().create().map_err(|x| e(&x))?;
    // block mode: sleep on the doorbell, as srpo-server does; the listener only tells
    // clients that this server blocks (they ring when the wake-server event has one)
    let (listener, bell) = match wait {
        "block" => {
            let doorbells = DoorbellNames::new(&config, &names.policy);
            let bell = Doorbell::bind(&doorbells.server()?)?;
            let l = wake_server.listener_builder().create().map_err(|x| e(&x))?;
            (Some(l), Some((bell, doorbells, Ringer::new()?)))
        }
        _ => (None, None),
    };
    loop {
        if let Some((bell, _, _)) = &bell {
            bell.wait(Duration::from_millis(100))?;
        }
        while let Some(active) = server.receive().map_err(|x| e(&x))? {
            let t0 = Instant::now();
            let o = active.payload();
            let mut r = PolicyResponse {
                seq: active.user_header().seq,
                act_len: ACT as u32,
                ..PolicyResponse::default()
            };
            for (a, v) in r.action.iter_mut().zip(o.iter()).take(ACT) {
                *a = *v;
            }
            r.compute_ns = t0.elapsed().as_nanos() as u64;
            let origin = active.origin().value();
            let rings = active.user_header().flags & FLAG_DOORBELL != 0;
            active.send_copy(r).map_err(|x| e(&x))?;
            match &bell {
                Some((_, doorbells, ringer)) if rings => {
                    let _ = ringer.ring(&doorbells.client(origin)?);
                }
                _ if wake_clients.dynamic_config().number_of_listeners() > 0 => {
                    let _ = notifier.notify();
                }
                _ => {}
            }
        }
        if listener.is_none() {
            std::hint::spin_loop();
        }
        if node.wait(Duration::ZERO).is_err() {
            return Ok(());
        }
    }
}

// ---------- the orchestrator ----------

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Transport {
    InProcess,
    IoxSpin,
    IoxBlock,
    /// Block mode waking through iceoryx2's broadcast event instead of the doorbell.
    IoxBlockEvent,
    Uds,
    Tcp,
    /// Publish an observation, receive the action (`srpo-server --mode stream`).
    StreamSpin,
    StreamBlock,
    /// The C++ client (`examples/cpp-controller --ping`) over the C ABI.
    CppSpin,
    CppBlock,
}

impl Transport {
    fn name(self) -> &'static str {
        match self {
            Transport::InProcess => "in-process",
            Transport::IoxSpin => "iceoryx2 spin",
            Transport::IoxBlock => "iceoryx2 block",
            Transport::IoxBlockEvent => "iceoryx2 block, iceoryx2 event wake-ups, no spin",
            Transport::Uds => "UDS blocking",
            Transport::Tcp => "TCP loopback blocking",
            Transport::StreamSpin => "iceoryx2 stream spin",
            Transport::StreamBlock => "iceoryx2 stream block",
            Transport::CppSpin => "C++ client, iceoryx2 spin",
            Transport::CppBlock => "C++ client, iceoryx2 block",
        }
    }
}

#[derive(Debug, Clone)]
struct Variant {
    /// `None`: a transport-only echo server.
    policy: Option<PolicyKind>,
    transport: Transport,
    obs: usize,
    /// Block mode with short spins before sleeping (SRPO's adaptive variant).
    adaptive: bool,
    /// Threads one request's work is split over: a sampler's candidates, an SRPO batch's rows.
    threads: usize,
    /// Observations per request (or stream sample).
    batch: usize,
    /// Clients sending at once (threads of the benchmark, each its own connection).
    clients: usize,
    /// Several clients: all tick at the same instants (else their ticks are spread evenly
    /// over one gap).
    aligned: bool,
}

impl Variant {
    /// Whether `other` goes the same way (transport and wait variant), whatever its batch.
    fn same_path(&self, other: &Variant) -> bool {
        self.transport == other.transport && self.adaptive == other.adaptive
    }

    fn policy_name(&self) -> &'static str {
        self.policy.map_or("echo", PolicyKind::name)
    }

    fn path(&self) -> &'static str {
        if self.transport == Transport::InProcess {
            "forward"
        } else {
            "end_to_end"
        }
    }

    fn is_sampler(&self) -> bool {
        matches!(self.policy, Some(PolicyKind::Sampler(_)))
    }

    fn label(&self, cli: &Cli) -> String {
        let mut label = self.base_label(cli);
        if self.batch > 1 {
            label = format!("{label}, batch of {}", self.batch);
            if self.threads > 1 {
                label = format!("{label} on {} threads", self.threads);
            }
        }
        if self.clients > 1 {
            let ticks = if self.aligned { "aligned" } else { "staggered" };
            label = format!("{label}, {} clients, ticks {ticks}", self.clients);
        }
        label
    }

    fn base_label(&self, cli: &Cli) -> String {
        let threads = if self.threads == 1 {
            "thread"
        } else {
            "threads"
        };
        match (self.transport, self.policy) {
            (Transport::InProcess, Some(PolicyKind::Sampler(_))) => {
                format!("in-process, {} {threads}", self.threads)
            }
            (Transport::Uds, Some(_)) => "UDS blocking + same forward".into(),
            (
                Transport::IoxBlock | Transport::StreamBlock | Transport::CppBlock,
                Some(PolicyKind::Srpo),
            ) if self.adaptive => {
                format!(
                    "{}, polling window: server {} µs, client {} µs",
                    self.transport.name(),
                    cli.server_block_spin_us,
                    cli.client_block_spin_us
                )
            }
            (Transport::IoxBlock, Some(PolicyKind::Srpo)) => {
                "iceoryx2 block, doorbell wake-ups, no spin".into()
            }
            (Transport::StreamBlock, Some(PolicyKind::Srpo)) => {
                "iceoryx2 stream block, no spin".into()
            }
            (t, Some(PolicyKind::Sampler(_))) => {
                format!("{}, {} {threads}", t.name(), self.threads)
            }
            (t, _) => t.name().into(),
        }
    }
}

struct Row {
    variant: Variant,
    hist: Histogram<u64>,
    round_p50: Vec<f64>,
}

struct Ctx {
    me: PathBuf,
    server_bin: PathBuf,
    cpp_client: Option<PathBuf>,
    pin: bool,
    dir: tempfile::TempDir,
    models: PathBuf,
    model_file: PathBuf,
    model: ModelFile,
    domain: String,
    counter: u32,
}

impl Ctx {
    /// A fresh service name and the (shared) iceoryx2 root for the next server.
    fn next_service(&mut self, tag: &str) -> Result<(String, PathBuf)> {
        self.counter += 1;
        let root = self.dir.path().join("iox");
        std::fs::create_dir_all(&root)?;
        Ok((format!("bench/{tag}{}", self.counter), root))
    }

    /// `srpo-server` serving the benchmark's model as `kind` on `service`.
    fn server(
        &self,
        service: &str,
        root: &Path,
        wait: &str,
        kind: PolicyKind,
        threads: usize,
    ) -> Command {
        let mut cmd = Command::new(&self.server_bin);
        cmd.arg("--models")
            .arg(&self.models)
            .args(["--service", service, "--wait", wait, "--stats-secs", "0"])
            .args(["--policy", kind.name()])
            .args(["--sampler-threads", &threads.max(1).to_string()])
            .args(["--batch-threads", &threads.max(1).to_string()]);
        self.iox_args(&mut cmd, root);
        cmd
    }

    /// The server of an SRPO or sampler row: block mode's polling window as the variant says,
    /// pinned to CPU 1 with --pin.
    fn policy_server(
        &self,
        v: &Variant,
        kind: PolicyKind,
        service: &str,
        root: &Path,
        wait: &str,
        cli: &Cli,
    ) -> Command {
        let mut cmd = self.server(service, root, wait, kind, v.threads);
        let spin = if v.adaptive {
            cli.server_block_spin_us
        } else {
            0
        };
        cmd.args(["--block-spin-us", &spin.to_string()]);
        cmd.args(["--max-clients", &(v.clients + 8).max(32).to_string()]);
        if self.pin {
            cmd.args(["--pin-cpu", "1"]);
        }
        cmd
    }

    /// The domain and root every process of this run shares, and quiet logs.
    fn iox_args(&self, cmd: &mut Command, root: &Path) {
        cmd.args(["--domain", &self.domain])
            .arg("--iox-root")
            .arg(root)
            .env("RUST_LOG", "warn");
    }

    /// Client options for a server of this run.
    fn client_options(&self, root: &Path, wait: WaitMode, block_spin: Duration) -> ClientOptions {
        ClientOptions {
            wait,
            block_spin,
            connect_timeout: Duration::from_secs(10),
            timeout: Duration::from_secs(5),
            domain: Some(self.domain.clone()),
            iox_root: Some(root.to_path_buf()),
            ..ClientOptions::default()
        }
    }
}

/// The built-in model: HalfCheetah dims, the paper's networks, random weights.
fn builtin_model() -> Result<ModelFile> {
    let info = ModelInfo {
        model_version: 1,
        dataset: Some("built-in benchmark model (random weights)".into()),
        ..ModelInfo::default()
    };
    srpo_nn::nets::initial_model(
        info,
        (17, ACT),
        256,
        BehaviorSpec::default(),
        CriticSpec::default(),
        &mut srpo_nn::rng::Rng::new(7),
    )
    .map_err(|e| anyhow!("building the benchmark model: {e}"))
}

/// `cpp`: the C++ client is there, so SRPO gets its C++ rows.
fn variants(cli: &Cli, model: &ModelFile, cpp: bool) -> Result<Vec<Variant>> {
    let obs = model.policy.obs_dim();
    let mut kinds = Vec::new();
    for name in &cli.policies {
        let kind = PolicyKind::from_name(name)
            .ok_or_else(|| anyhow!("--policies: unknown kind `{name}` (srpo, idql, sfbc, dql)"))?;
        let probe = ActorConfig {
            kind,
            ..ActorConfig::default()
        };
        match probe.unservable(model) {
            Some(why) => eprintln!("warning: skipping {name}: the model has {why}"),
            None => kinds.push(kind),
        }
    }
    let threads = cli.sampler_threads.max(1);
    let v = |policy, transport, adaptive, threads| Variant {
        policy: Some(policy),
        transport,
        obs,
        adaptive,
        threads,
        batch: 1,
        clients: 1,
        aligned: false,
    };
    let batches = cli
        .batches
        .iter()
        .filter(|b| !b.trim().is_empty())
        .map(|b| match b.trim().parse::<usize>() {
            Ok(k) if (1..=srpo_wire::MAX_BATCH).contains(&k) => Ok(k),
            _ => Err(anyhow!(
                "--batches: `{b}` is not 1..={}",
                srpo_wire::MAX_BATCH
            )),
        })
        .collect::<Result<Vec<_>>>()?;
    let mut out = Vec::new();
    for &kind in &kinds {
        if kind == PolicyKind::Srpo {
            out.push(v(kind, Transport::InProcess, false, 1));
            out.push(v(kind, Transport::IoxSpin, false, 1));
            out.push(v(kind, Transport::IoxBlock, true, 1));
            out.push(v(kind, Transport::IoxBlock, false, 1));
            out.push(v(kind, Transport::IoxBlockEvent, false, 1));
            if cli.clients > 1 {
                for (t, aligned) in [
                    (Transport::IoxBlock, false),
                    (Transport::IoxBlock, true),
                    (Transport::IoxBlockEvent, false),
                ] {
                    out.push(Variant {
                        clients: cli.clients,
                        aligned,
                        ..v(kind, t, false, 1)
                    });
                }
            }
            if cpp {
                out.push(v(kind, Transport::CppSpin, false, 1));
                out.push(v(kind, Transport::CppBlock, true, 1));
            }
            out.push(v(kind, Transport::Uds, false, 1));
            out.push(v(kind, Transport::StreamSpin, false, 1));
            out.push(v(kind, Transport::StreamBlock, true, 1));
            out.push(v(kind, Transport::StreamBlock, false, 1));
            for &k in &batches {
                for t in [
                    Transport::InProcess,
                    Transport::IoxSpin,
                    Transport::StreamSpin,
                ] {
                    out.push(Variant {
                        batch: k,
                        ..v(kind, t, false, 1)
                    });
                }
                // the split needs the client's core free while it waits (block mode) and the
                // batches back to back (the polling windows: no sleeping thread between them)
                if k >= SPLIT_MIN_ROWS && cli.batch_threads > 1 && !cli.pin {
                    for (t, adaptive, n) in [
                        (Transport::InProcess, false, cli.batch_threads),
                        (Transport::IoxBlock, true, 1),
                        (Transport::IoxBlock, true, cli.batch_threads),
                    ] {
                        out.push(Variant {
                            batch: k,
                            ..v(kind, t, adaptive, n)
                        });
                    }
                }
            }
        } else {
            out.push(v(kind, Transport::InProcess, false, 1));
            if threads > 1 {
                out.push(v(kind, Transport::InProcess, false, threads));
            }
            out.push(v(kind, Transport::IoxSpin, false, 1));
            out.push(v(kind, Transport::IoxBlock, false, threads));
        }
    }
    for size in cli.sizes.iter().filter(|s| !s.trim().is_empty()) {
        let size: usize = size
            .trim()
            .parse()
            .map_err(|e| anyhow!("--sizes: `{size}`: {e}"))?;
        for t in [
            Transport::IoxSpin,
            Transport::IoxBlock,
            Transport::Uds,
            Transport::Tcp,
        ] {
            out.push(Variant {
                policy: None,
                transport: t,
                obs: size,
                adaptive: false,
                threads: 1,
                batch: 1,
                clients: 1,
                aligned: false,
            });
        }
    }
    if out.is_empty() {
        bail!("nothing to measure");
    }
    Ok(out)
}

fn orchestrate(cli: &Cli) -> Result<()> {
    let me = std::env::current_exe()?;
    let server_bin = server_bin(cli.server_bin.as_deref())?;
    if cli.pin {
        pin_to(0);
    }
    let model = match &cli.model {
        Some(p) => ModelFile::read(p).with_context(|| format!("--model {}", p.display()))?,
        None => builtin_model()?,
    };
    let dir = tempfile::tempdir()?;
    let models = dir.path().join("models");
    std::fs::create_dir(&models)?;
    let model_file = models.join(default_file_name(model.info.model_version));
    model.write_atomic(&model_file)?;
    let cpp_client = match &cli.cpp_client {
        Some(p) if p.is_file() => Some(p.clone()),
        Some(p) => bail!("--cpp-client {}: not a file", p.display()),
        None => {
            // target/<profile>/srpo-bench -> target/c-examples/cpp-controller
            let auto = me
                .parent()
                .and_then(Path::parent)
                .map(|t| t.join("c-examples/cpp-controller"));
            let found = auto.filter(|p| p.is_file());
            if found.is_none() {
                eprintln!(
                    "note: no C++ rows (build the C++ client with scripts/build-c-examples.sh, or pass --cpp-client)"
                );
            }
            found
        }
    };
    let variants = variants(cli, &model, cpp_client.is_some())?;
    let mut ctx = Ctx {
        me,
        server_bin,
        cpp_client,
        pin: cli.pin,
        domain: format!("bench{}", std::process::id()),
        dir,
        models,
        model_file,
        model,
        counter: 0,
    };
    remove_on_signal_exit(ctx.dir.path(), &ctx.domain);
    let mut rows: Vec<Row> = variants
        .into_iter()
        .map(|variant| Row {
            variant,
            hist: new_hist(),
            round_p50: Vec::new(),
        })
        .collect();
    let total = (rows.len() * cli.rounds) as u64;
    let bar = if cli.no_progress {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(total)
    };
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} {elapsed} (ETA {eta}) {msg}")
            .expect("constant template"),
    );
    let started = Instant::now();
    let budget = Duration::from_secs(cli.max_seconds);
    'rounds: for round in 0..cli.rounds {
        for k in 0..rows.len() {
            // rotate the order each round and reverse it every other round, so no variant
            // always runs first or always follows the same neighbour (a spinning server
            // measurably slows the next blocking variant on this VM)
            let rotated = (k + round) % rows.len();
            let i = if round % 2 == 1 {
                rows.len() - 1 - rotated
            } else {
                rotated
            };
            if started.elapsed() > budget {
                bar.println("time budget reached; reporting what was measured");
                break 'rounds;
            }
            let v = rows[i].variant.clone();
            let what = format!(
                "round {}/{}: {} {} {} obs={}",
                round + 1,
                cli.rounds,
                v.policy_name(),
                v.path(),
                v.label(cli),
                v.obs
            );
            if cli.no_progress {
                eprintln!("{what}");
            }
            bar.set_message(what);
            if v.transport != Transport::InProcess {
                // let the previous server's CPU settle
                std::thread::sleep(Duration::from_millis(200));
            }
            let h = measure(&mut ctx, &v, cli, Duration::from_micros(cli.gap_us))
                .with_context(|| format!("{v:?}"))?;
            rows[i]
                .round_p50
                .push(h.value_at_quantile(0.5) as f64 / 1e3);
            rows[i].hist.add(&h).map_err(|e| anyhow!("{e:?}"))?;
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    srpo_tests::procs::remove_shm_leftovers(&ctx.domain);
    let quality = match cli.eval.as_deref() {
        Some(env) => evaluate(&mut ctx, &rows, cli, env)?,
        None => Vec::new(),
    };
    report(&rows, &quality, cli, &ctx.model)
}

/// One policy kind's episodes through the server.
struct Quality {
    policy: PolicyKind,
    env: String,
    mean: f32,
    std: f32,
    episodes: usize,
    /// Per-step client → server → client latency.
    hist: Histogram<u64>,
}

/// Runs `--episodes` episodes of `env` for every policy kind measured, each action from a
/// freshly started server in block mode (samplers on --sampler-threads).
fn evaluate(ctx: &mut Ctx, rows: &[Row], cli: &Cli, env: &str) -> Result<Vec<Quality>> {
    let (s, a) = (ctx.model.policy.obs_dim(), ctx.model.policy.act_dim());
    if (s, a) != (3, 1) {
        bail!("--eval {env}: the model has obs {s} / act {a}; Pendulum-v1 has obs 3 / act 1");
    }
    let scale: f32 = match ctx.model.info.extra.get(srpo_train::run::ACTION_SCALE_KEY) {
        Some(v) => v
            .parse()
            .map_err(|e| anyhow!("model metadata {}: {e}", srpo_train::run::ACTION_SCALE_KEY))?,
        None => 1.0,
    };
    let mut kinds: Vec<PolicyKind> = Vec::new();
    for r in rows {
        if let Some(k) = r.variant.policy
            && !kinds.contains(&k)
        {
            kinds.push(k);
        }
    }
    let mut out = Vec::new();
    for kind in kinds {
        eprintln!(
            "evaluating {} on {env}: {} episodes",
            kind.name(),
            cli.episodes
        );
        let (service, root) = ctx.next_service("eval")?;
        let child = spawn(ctx.server(&service, &root, "block", kind, cli.sampler_threads))?;
        let opts = ctx.client_options(&root, WaitMode::Block, ClientOptions::default().block_spin);
        let mut times = StepTimes::new();
        let result = PolicyClient::connect(&service, &opts)
            .map_err(anyhow::Error::from)
            .and_then(|mut c| pendulum_episodes(&mut c, cli.episodes, scale, &mut times))
            .with_context(|| format!("{} on {env}", kind.name()));
        stop(child);
        let (mean, std) = result?;
        out.push(Quality {
            policy: kind,
            env: env.to_string(),
            mean,
            std,
            episodes: cli.episodes,
            hist: times.round_trip,
        });
    }
    Ok(out)
}

fn measure(ctx: &mut Ctx, v: &Variant, cli: &Cli, gap: Duration) -> Result<Histogram<u64>> {
    let (n, warm) = if v.is_sampler() {
        (cli.n_sampler, 3)
    } else {
        (cli.n, 1000)
    };
    if v.transport == Transport::InProcess {
        return measure_forward(ctx, v, n, warm, gap);
    }
    let (service, root) = ctx.next_service("")?;
    let pin_args: Vec<String> = if ctx.pin {
        vec!["--pin".into(), "1".into()]
    } else {
        vec![]
    };
    let wait = match v.transport {
        Transport::IoxSpin | Transport::StreamSpin | Transport::CppSpin => "spin",
        _ => "block",
    };
    let obs: Vec<f32> = (0..v.obs * v.batch)
        .map(|i| (i as f32 * 0.1).sin())
        .collect();
    let mut hist = new_hist();
    match v.transport {
        Transport::InProcess => unreachable!("handled above"),
        Transport::IoxSpin | Transport::IoxBlock | Transport::IoxBlockEvent => {
            let mut cmd;
            if let Some(kind) = v.policy {
                cmd = ctx.policy_server(v, kind, &service, &root, wait, cli);
            } else {
                cmd = Command::new(&ctx.me);
                cmd.args([
                    "serve",
                    "--kind",
                    "echo-iox",
                    "--obs",
                    &v.obs.to_string(),
                    "--wait",
                    wait,
                    "--addr",
                    &service,
                ]);
                cmd.args(&pin_args);
                ctx.iox_args(&mut cmd, &root);
            }
            let child = spawn(cmd)?;
            let block_spin = if v.adaptive {
                Duration::from_micros(cli.client_block_spin_us)
            } else {
                Duration::ZERO
            };
            let mode = if wait == "spin" {
                WaitMode::Spin
            } else {
                WaitMode::Block
            };
            let opts = ClientOptions {
                doorbell: v.transport != Transport::IoxBlockEvent,
                ..ctx.client_options(&root, mode, block_spin)
            };
            // one client's run: warm up, then n requests `gap` apart; with `ticks` (several
            // clients), each request at its tick, the first at the shared start + offset
            let run = |hist: &mut Histogram<u64>,
                       ticks: Option<(&Barrier, Duration)>|
             -> Result<()> {
                let mut out = vec![0f32; MAX_ACT * v.batch];
                let mut once = |c: &mut PolicyClient| -> Result<()> {
                    if v.batch > 1 {
                        c.act_batch(&obs, &mut out)?;
                    } else {
                        c.act_into(&obs, &mut out)?;
                    }
                    Ok(())
                };
                let ready = PolicyClient::connect(&service, &opts)
                    .map_err(anyhow::Error::from)
                    .and_then(|mut c| {
                        for _ in 0..warm {
                            once(&mut c)?;
                        }
                        Ok(c)
                    });
                // every client passes the start line, one that failed too, so none waits forever
                let mut tick = ticks.map(|(start, offset)| {
                    start.wait();
                    Instant::now() + offset
                });
                let mut c = ready?;
                for _ in 0..n {
                    match tick {
                        Some(t) => std::thread::sleep(t.saturating_duration_since(Instant::now())),
                        None if !gap.is_zero() => std::thread::sleep(gap),
                        None => {}
                    }
                    let t = Instant::now();
                    once(&mut c)?;
                    hist.saturating_record(t.elapsed().as_nanos() as u64);
                    if let Some(t) = &mut tick {
                        // the next tick; those this answer overran are skipped, as a control
                        // loop skips them
                        *t += gap;
                        let now = Instant::now();
                        while *t < now && !gap.is_zero() {
                            *t += gap;
                        }
                    }
                }
                Ok(())
            };
            let result = if v.clients > 1 {
                let start = Barrier::new(v.clients);
                std::thread::scope(|s| -> Result<()> {
                    let threads: Vec<_> = (0..v.clients)
                        .map(|i| {
                            let offset = if v.aligned {
                                Duration::ZERO
                            } else {
                                gap * i as u32 / v.clients as u32
                            };
                            let start = &start;
                            s.spawn(move || {
                                let mut h = new_hist();
                                run(&mut h, Some((start, offset))).map(|()| h)
                            })
                        })
                        .collect();
                    for t in threads {
                        let h = t
                            .join()
                            .map_err(|_| anyhow!("a client thread panicked"))??;
                        hist.add(&h)?;
                    }
                    Ok(())
                })
            } else {
                run(&mut hist, None)
            };
            stop(child);
            result?;
        }
        Transport::CppSpin | Transport::CppBlock => {
            let kind = v.policy.unwrap_or(PolicyKind::Srpo);
            let cpp = ctx
                .cpp_client
                .clone()
                .ok_or_else(|| anyhow!("no C++ client for {}", v.label(cli)))?;
            let child = spawn(ctx.policy_server(v, kind, &service, &root, wait, cli))?;
            let block_spin = if v.adaptive {
                cli.client_block_spin_us
            } else {
                0
            };
            // the C++ process inherits this one's CPU affinity (--pin)
            let mut cmd = Command::new(&cpp);
            cmd.args(["--service", &service, "--domain", &ctx.domain])
                .arg("--iox-root")
                .arg(&root)
                .args(["--wait", wait, "--timeout-ms", "5000"])
                .args(["--block-spin-us", &block_spin.to_string()])
                .args(["--ping", &n.to_string(), "--warmup", &warm.to_string()])
                .args(["--gap-us", &gap.as_micros().to_string(), "--samples"]);
            let out = output(cmd);
            stop(child);
            let out = out.with_context(|| cpp.display().to_string())?;
            if !out.status.success() {
                bail!(
                    "{} failed ({}); its messages are above",
                    cpp.display(),
                    out.status
                );
            }
            for line in String::from_utf8_lossy(&out.stdout).lines() {
                let ns: u64 = line
                    .trim()
                    .parse()
                    .with_context(|| format!("{}: {line:?}", cpp.display()))?;
                hist.saturating_record(ns);
            }
        }
        Transport::StreamSpin | Transport::StreamBlock => {
            let kind = v.policy.unwrap_or(PolicyKind::Srpo);
            let (server_spin, client_spin) = if v.adaptive {
                (cli.server_block_spin_us, cli.client_block_spin_us)
            } else {
                (0, 0)
            };
            let mut cmd = ctx.server(&service, &root, wait, kind, v.threads);
            cmd.args([
                "--mode",
                "stream",
                "--block-spin-us",
                &server_spin.to_string(),
            ]);
            if ctx.pin {
                cmd.args(["--pin-cpu", "1"]);
            }
            let child = spawn(cmd)?;
            let mode = if wait == "spin" {
                WaitMode::Spin
            } else {
                WaitMode::Block
            };
            let opts = ctx.client_options(&root, mode, Duration::from_micros(client_spin));
            let result = (|| -> Result<()> {
                let mut sub = ActionSubscriber::connect(&format!("{service}/actions"), &opts)?;
                let mut publisher =
                    ObservationPublisher::connect(&format!("{service}/obs"), 1, &opts)?;
                for i in 0..(warm + n) {
                    if i >= warm && !gap.is_zero() {
                        std::thread::sleep(gap);
                    }
                    let t = Instant::now();
                    let seq = publisher.publish(&obs)?;
                    // a replay for this new subscriber may come first: wait for this one
                    while sub.receive()?.seq != seq {}
                    if i >= warm {
                        hist.saturating_record(t.elapsed().as_nanos() as u64);
                    }
                }
                Ok(())
            })();
            stop(child);
            result?;
        }
        Transport::Uds | Transport::Tcp => {
            let addr = match v.transport {
                Transport::Uds => ctx
                    .dir
                    .path()
                    .join(format!("s{}.sock", ctx.counter))
                    .display()
                    .to_string(),
                _ => {
                    (40_000 + (std::process::id() % 10_000) as u16 + ctx.counter as u16).to_string()
                }
            };
            let kind = if v.transport == Transport::Uds {
                "uds"
            } else {
                "tcp"
            };
            let mut cmd = Command::new(&ctx.me);
            cmd.args([
                "serve",
                "--kind",
                kind,
                "--obs",
                &v.obs.to_string(),
                "--addr",
                &addr,
            ]);
            cmd.args(&pin_args);
            if v.policy.is_some() {
                cmd.arg("--model").arg(&ctx.model_file);
            }
            let child = spawn(cmd)?;
            let result = (|| -> Result<()> {
                let deadline = Instant::now() + Duration::from_secs(10);
                let mut run = |s: &mut dyn ReadWrite| -> Result<()> {
                    let mut buf = Vec::new();
                    let mut resp = [0u8; RESPONSE_BYTES];
                    for i in 0..(warm + n) {
                        if i >= warm && !gap.is_zero() {
                            std::thread::sleep(gap);
                        }
                        let t = Instant::now();
                        encode_request(&mut buf, i, &obs);
                        s.write_all(&buf)?;
                        s.read_exact(&mut resp)?;
                        if i >= warm {
                            hist.saturating_record(t.elapsed().as_nanos() as u64);
                        }
                    }
                    Ok(())
                };
                loop {
                    let conn: Result<Box<dyn ReadWrite>> = match v.transport {
                        Transport::Uds => UnixStream::connect(&addr)
                            .map(|s| Box::new(s) as Box<dyn ReadWrite>)
                            .map_err(Into::into),
                        _ => TcpStream::connect(("127.0.0.1", addr.parse::<u16>()?))
                            .and_then(|s| {
                                s.set_nodelay(true)?;
                                Ok(Box::new(s) as Box<dyn ReadWrite>)
                            })
                            .map_err(Into::into),
                    };
                    match conn {
                        Ok(mut s) => return run(s.as_mut()),
                        Err(_) if Instant::now() < deadline => {
                            std::thread::sleep(Duration::from_millis(10))
                        }
                        Err(e) => return Err(e),
                    }
                }
            })();
            stop(child);
            result?;
        }
    }
    Ok(hist)
}

/// The action computed in this process, as the server computes it (same `Actor`).
fn measure_forward(
    ctx: &Ctx,
    v: &Variant,
    n: u64,
    warm: u64,
    gap: Duration,
) -> Result<Histogram<u64>> {
    let config = ActorConfig {
        kind: v.policy.unwrap_or(PolicyKind::Srpo),
        threads: v.threads,
        batch_threads: v.threads,
        ..ActorConfig::default()
    };
    let actor = Actor::prepare(&ctx.model, &config)?;
    let obs: Vec<f32> = (0..actor.obs_dim() * v.batch)
        .map(|i| (i as f32 * 0.1).sin())
        .collect();
    let mut out = vec![0f32; actor.act_dim() * v.batch];
    let mut hist = new_hist();
    for i in 0..(warm + n) {
        if i >= warm && !gap.is_zero() {
            std::thread::sleep(gap);
        }
        let t = Instant::now();
        actor.act_batch(&obs, &mut out).map_err(|e| anyhow!(e))?;
        if i >= warm {
            hist.saturating_record(t.elapsed().as_nanos() as u64);
        }
    }
    Ok(hist)
}

trait ReadWrite: Read + Write {}
impl<T: Read + Write> ReadWrite for T {}

fn us(h: &Histogram<u64>, q: f64) -> f64 {
    h.value_at_quantile(q) as f64 / 1e3
}

fn report(rows: &[Row], quality: &[Quality], cli: &Cli, model: &ModelFile) -> Result<()> {
    let rows: Vec<&Row> = rows.iter().filter(|r| !r.hist.is_empty()).collect();
    let mut md = String::new();
    let dims = format!(
        "obs {} → act {}",
        model.policy.obs_dim(),
        model.policy.act_dim()
    );
    md.push_str(&format!(
        "# srpo-bench\n\nModel: {} ({dims}).\n\n",
        cli.model.as_ref().map_or_else(
            || "built-in, HalfCheetah dims, paper networks, random weights".to_string(),
            |p| p.display().to_string()
        )
    ));
    md.push_str("| policy | path | transport | obs floats | p50 µs | p99 µs | p99.9 µs | p50 per round µs | n |\n");
    md.push_str("|---|---|---|---:|---:|---:|---:|---|---:|\n");
    let mut json = Vec::new();
    for r in &rows {
        let v = &r.variant;
        let label = v.label(cli);
        let rounds: Vec<String> = r.round_p50.iter().map(|p| format!("{p:.2}")).collect();
        md.push_str(&format!(
            "| {} | {} | {label} | {} | {:.2} | {:.2} | {:.2} | {} | {} |\n",
            v.policy_name(),
            v.path(),
            v.obs,
            us(&r.hist, 0.5),
            us(&r.hist, 0.99),
            us(&r.hist, 0.999),
            rounds.join(" / "),
            r.hist.len()
        ));
        json.push(serde_json::json!({
            "policy": v.policy_name(), "path": v.path(), "transport": label, "obs": v.obs,
            "threads": v.threads, "batch": v.batch, "clients": v.clients,
            "p50_us_per_obs": us(&r.hist, 0.5) / v.batch as f64,
            "p50_us": us(&r.hist, 0.5), "p99_us": us(&r.hist, 0.99), "p999_us": us(&r.hist, 0.999),
            "n": r.hist.len(),
        }));
    }
    md.push_str(&ratios(&rows));
    md.push_str(&clients_table(&rows));
    md.push_str(&batch_table(&rows, cli));
    let mut quality_json = Vec::new();
    if !quality.is_empty() {
        md.push_str("\n| policy | environment | return (mean ± std) | episodes | end-to-end p50 µs per step | p99 µs |\n|---|---|---:|---:|---:|---:|\n");
        for q in quality {
            md.push_str(&format!(
                "| {} | {} | {:.1} ± {:.1} | {} | {:.2} | {:.2} |\n",
                q.policy.name(),
                q.env,
                q.mean,
                q.std,
                q.episodes,
                us(&q.hist, 0.5),
                us(&q.hist, 0.99)
            ));
            quality_json.push(serde_json::json!({
                "policy": q.policy.name(), "env": q.env, "return_mean": q.mean,
                "return_std": q.std, "episodes": q.episodes,
                "latency_us": {"p50": us(&q.hist, 0.5), "p99": us(&q.hist, 0.99)},
            }));
        }
    }
    md.push_str(&format!(
        "\n{} requests per SRPO/transport variant and round, {} per sampler variant, {} rounds, gap {} µs, pinned: {}, load average at the end: {}\n",
        cli.n,
        cli.n_sampler,
        cli.rounds,
        cli.gap_us,
        cli.pin,
        std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default()
            .trim()
    ));
    print!("{md}");
    std::fs::create_dir_all(&cli.out).with_context(|| format!("--out {}", cli.out.display()))?;
    let write = |name: &str, text: &str| -> Result<()> {
        let p = cli.out.join(name);
        std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))
    };
    write("report.md", &md)?;
    let json = serde_json::to_string_pretty(&json)?;
    write("report.json", &json)?;
    if !quality_json.is_empty() {
        write(
            "quality.json",
            &serde_json::to_string_pretty(&quality_json)?,
        )?;
    }
    if let Some(path) = &cli.json {
        std::fs::write(path, &json).with_context(|| format!("--json {}", path.display()))?;
    }
    plots(&rows, cli)?;
    eprintln!(
        "wrote {}/{{report.md, report.json, latency_cdf.png, p50_by_policy.png}}",
        cli.out.display()
    );
    Ok(())
}

/// SRPO's cost per observation against the batch size K, per path.
fn batch_table(rows: &[&Row], cli: &Cli) -> String {
    let srpo: Vec<&&Row> = rows
        .iter()
        .filter(|r| r.variant.policy == Some(PolicyKind::Srpo))
        .filter(|r| {
            let v = &r.variant;
            v.batch > 1
                || (v.clients == 1
                    && rows
                        .iter()
                        .any(|b| b.variant.batch > 1 && v.same_path(&b.variant)))
        })
        .collect();
    if srpo.is_empty() {
        return String::new();
    }
    let mut md = String::from(
        "\nSRPO batched: K observations per request or stream sample, one batched evaluation \
         (batches of 16 or more split over the threads); the last column divides the cost per \
         observation by the same path's at K = 1.\n\n\
         | path | transport | K | threads | p50 µs per request | p50 µs per observation | over K = 1 |\n\
         |---|---|---:|---:|---:|---:|---:|\n",
    );
    for r in &srpo {
        let v = &r.variant;
        let per_obs = us(&r.hist, 0.5) / v.batch as f64;
        let single = srpo
            .iter()
            .find(|b| b.variant.batch == 1 && b.variant.same_path(v))
            .map(|b| us(&b.hist, 0.5));
        md.push_str(&format!(
            "| {} | {} | {} | {} | {:.2} | {per_obs:.3} | {} |\n",
            v.path(),
            v.base_label(cli),
            v.batch,
            v.threads,
            us(&r.hist, 0.5),
            single.map_or("–".into(), |s| format!("{:.2}", per_obs / s))
        ));
    }
    md
}

/// p50 of the first row matching `policy`, `path` and a transport predicate.
fn p50(rows: &[&Row], policy: &str, pred: impl Fn(&Variant) -> bool) -> Option<f64> {
    rows.iter()
        .find(|r| r.variant.policy_name() == policy && pred(&r.variant))
        .map(|r| us(&r.hist, 0.5))
}

/// The C++ client (C ABI) against the Rust client on the same server settings, SRPO.
fn clients_table(rows: &[&Row]) -> String {
    let pairs = [
        ("spin", Transport::IoxSpin, Transport::CppSpin, false),
        (
            "block, polling window",
            Transport::IoxBlock,
            Transport::CppBlock,
            true,
        ),
    ];
    let mut out = String::new();
    for (mode, rust, cpp, adaptive) in pairs {
        let find = |t: Transport| {
            rows.iter().find(|r| {
                r.variant.policy == Some(PolicyKind::Srpo)
                    && r.variant.transport == t
                    && r.variant.adaptive == adaptive
                    && r.variant.batch == 1
            })
        };
        let (Some(r), Some(c)) = (find(rust), find(cpp)) else {
            continue;
        };
        if out.is_empty() {
            out.push_str("\n| SRPO end to end | Rust client p50 µs | C++ client p50 µs | C++ − Rust µs | Rust p99 µs | C++ p99 µs |\n|---|---:|---:|---:|---:|---:|\n");
        }
        let (rp, cp) = (us(&r.hist, 0.5), us(&c.hist, 0.5));
        out.push_str(&format!(
            "| iceoryx2 {mode} | {rp:.2} | {cp:.2} | {:+.2} | {:.2} | {:.2} |\n",
            cp - rp,
            us(&r.hist, 0.99),
            us(&c.hist, 0.99)
        ));
    }
    out
}

/// How many times faster SRPO answers than each sampler, per path and transport.
fn ratios(rows: &[&Row]) -> String {
    let mut out = String::from(
        "\n| SRPO is faster than | forward (1 thread) | forward (sampler threads) | end to end, iceoryx2 spin | end to end, iceoryx2 block (SRPO with polling window) |\n|---|---:|---:|---:|---:|\n",
    );
    let fwd = |t: usize| {
        move |v: &Variant| {
            v.transport == Transport::InProcess && (v.threads == t || !v.is_sampler())
        }
    };
    let srpo_fwd = p50(rows, "srpo", |v| v.transport == Transport::InProcess);
    let srpo_spin = p50(rows, "srpo", |v| v.transport == Transport::IoxSpin);
    // the server's and client's default block mode (with the polling window)
    let srpo_block = p50(rows, "srpo", |v| {
        v.transport == Transport::IoxBlock && v.adaptive
    });
    let cell = |a: Option<f64>, b: Option<f64>| match (a, b) {
        (Some(a), Some(b)) if a > 0.0 => format!("{:.0}×", b / a),
        _ => "–".into(),
    };
    for kind in ["idql", "sfbc", "dql"] {
        if !rows.iter().any(|r| r.variant.policy_name() == kind) {
            continue;
        }
        let max_threads = rows
            .iter()
            .filter(|r| r.variant.policy_name() == kind)
            .map(|r| r.variant.threads)
            .max()
            .unwrap_or(1);
        out.push_str(&format!(
            "| {kind} | {} | {} | {} | {} |\n",
            cell(srpo_fwd, p50(rows, kind, fwd(1))),
            cell(srpo_fwd, p50(rows, kind, fwd(max_threads))),
            cell(
                srpo_spin,
                p50(rows, kind, |v| v.transport == Transport::IoxSpin)
            ),
            cell(
                srpo_block,
                p50(rows, kind, |v| v.transport == Transport::IoxBlock)
            ),
        ));
    }
    out
}

fn plots(rows: &[&Row], cli: &Cli) -> Result<()> {
    let quantiles: Vec<f64> = (1..200).map(|i| i as f64 / 200.0).collect();
    let series: Vec<Series> = rows
        .iter()
        .filter(|r| r.variant.policy.is_some())
        .map(|r| Series {
            name: format!(
                "{} {} {}",
                r.variant.policy_name(),
                r.variant.path(),
                r.variant.label(cli)
            ),
            points: quantiles.iter().map(|&q| (us(&r.hist, q), q)).collect(),
        })
        .collect();
    if !series.is_empty() {
        line_chart(
            &cli.out.join("latency_cdf.png"),
            "latency CDF per policy kind",
            ("latency, µs (log)", "fraction of requests"),
            &series,
            (Scale::Log, Scale::Linear),
        )?;
    }
    let mut bars = Vec::new();
    for r in rows
        .iter()
        .filter(|r| r.variant.policy.is_some() && r.variant.batch == 1)
    {
        let v = &r.variant;
        // one forward and one end-to-end bar per kind: the most threads, iceoryx2 block
        let keep = match v.transport {
            Transport::InProcess => !rows.iter().any(|o| {
                o.variant.policy == v.policy
                    && o.variant.transport == Transport::InProcess
                    && o.variant.threads > v.threads
            }),
            Transport::IoxBlock => v.adaptive || v.is_sampler(),
            _ => false,
        };
        if keep {
            let tag = if v.transport == Transport::InProcess {
                "forward"
            } else {
                "e2e block"
            };
            bars.push((format!("{} {tag}", v.policy_name()), us(&r.hist, 0.5)));
        }
    }
    if !bars.is_empty() {
        bar_chart_log(
            &cli.out.join("p50_by_policy.png"),
            "p50 latency per policy kind",
            "p50, µs (log)",
            &bars,
        )?;
    }
    Ok(())
}
