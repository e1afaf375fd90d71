//! `srpo-latency`: cross-process round-trip latency of the SRPO server and of the transports it
//! is measured against, in one run, variants interleaved, bounded in count and time.
//!
//! Two tables:
//! - transport only: an echo server (no model) answering the same request and response bytes
//!   over iceoryx2 (spin and block), a blocking Unix-domain socket and TCP loopback, at several
//!   observation sizes;
//! - the full SRPO round trip (obs 17 → act 6, HalfCheetah dims, the real `srpo-server` with
//!   the forward pass), spin and block, next to a UDS server running the same forward.
#![forbid(unsafe_code)]

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use clap::{Parser, Subcommand};
use hdrhistogram::Histogram;
use iceoryx2::prelude::*;
use srpo_client::{ClientOptions, PolicyClient, WaitMode};
use srpo_model_format::{ModelFile, ModelInfo, default_file_name};
use srpo_policy::Policy;
use srpo_wire::{
    MAX_ACT, PROTOCOL_VERSION, PolicyResponse, RequestHeader, ServiceNames, iceoryx_config,
    policy_attributes,
};

/// Cross-process round-trip latency: SRPO server (spin, block) vs UDS and TCP baselines.
///
/// Every measurement block starts its server process, warms up, times N requests one at a
/// time from this process, and stops the server, so no idle spinning server steals CPU from
/// another variant. Variants are interleaved over the rounds, the order rotated and reversed
/// every other round; report the per-round medians next to the pooled percentiles.
#[derive(Debug, Parser)]
#[command(name = "srpo-latency", version, about, long_about)]
struct Cli {
    /// Timed requests per variant and round.
    #[arg(long, default_value_t = 20_000)]
    n: u64,
    /// Rounds over all variants.
    #[arg(long, default_value_t = 3)]
    rounds: usize,
    /// Observation sizes (floats) for the transport-only table.
    #[arg(long, value_delimiter = ',', default_value = "17,1024,65536")]
    sizes: Vec<usize>,
    /// Pin the server to CPU 1 and this client to CPU 0.
    #[arg(long)]
    pin: bool,
    /// Server's --block-spin-us in the adaptive block variant.
    #[arg(long, default_value_t = 50)]
    server_block_spin_us: u64,
    /// Client's block_spin in the adaptive block variant, µs.
    #[arg(long, default_value_t = 20)]
    client_block_spin_us: u64,
    /// Sleep this many µs between requests (1000 = a 1 kHz control loop; 0 = back to back).
    #[arg(long, default_value_t = 0)]
    gap_us: u64,
    /// Stop starting new measurements after this many seconds.
    #[arg(long, default_value_t = 600)]
    max_seconds: u64,
    /// Also write the rows as JSON to this file.
    #[arg(long)]
    json: Option<PathBuf>,
    /// The srpo-server binary (default: next to this one).
    #[arg(long)]
    server_bin: Option<PathBuf>,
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
        None => orchestrate(&cli),
    }
}

#[cfg(target_os = "linux")]
fn pin_to(cpu: usize) {
    let ok = core_affinity::get_core_ids()
        .and_then(|ids| ids.into_iter().find(|c| c.id == cpu))
        .map(core_affinity::set_for_current);
    if ok != Some(true) {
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
    let mut action = [0f32; ACT];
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
        resp[28..32].copy_from_slice(&(ACT as u32).to_le_bytes());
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
    let listener = match wait {
        "block" => Some(wake_server.listener_builder().create().map_err(|x| e(&x))?),
        _ => None,
    };
    loop {
        // a wait interrupted by SIGTERM is the orchestrator stopping us
        if let Some(l) = &listener
            && l.timed_wait(|_| {}, Duration::from_millis(100)).is_err()
        {
            return Ok(());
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
            active.send_copy(r).map_err(|x| e(&x))?;
            if wake_clients.dynamic_config().number_of_listeners() > 0 {
                let _ = notifier.notify();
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
    IoxSpin,
    IoxBlock,
    Uds,
    Tcp,
}

impl Transport {
    fn name(self) -> &'static str {
        match self {
            Transport::IoxSpin => "iceoryx2 spin",
            Transport::IoxBlock => "iceoryx2 block",
            Transport::Uds => "UDS blocking",
            Transport::Tcp => "TCP loopback blocking",
        }
    }
}

#[derive(Debug, Clone)]
struct Variant {
    path: &'static str, // "transport" | "srpo"
    transport: Transport,
    obs: usize,
    /// Block mode with short spins before sleeping (`--server-block-spin-us`, `--client-block-spin-us`).
    adaptive: bool,
}

struct Row {
    variant: Variant,
    hist: Histogram<u64>,
    round_p50: Vec<f64>,
}

struct Ctx {
    me: PathBuf,
    server_bin: PathBuf,
    pin: bool,
    dir: tempfile::TempDir,
    models: PathBuf,
    model_file: PathBuf,
    domain: String,
    counter: u32,
}

fn orchestrate(cli: &Cli) -> Result<()> {
    let me = std::env::current_exe()?;
    let server_bin = match &cli.server_bin {
        Some(p) => p.clone(),
        None => me.with_file_name("srpo-server"),
    };
    if !server_bin.exists() {
        bail!(
            "{} not found; build it with `cargo build --release -p srpo-server` or pass --server-bin",
            server_bin.display()
        );
    }
    if cli.pin {
        pin_to(0);
    }
    let dir = tempfile::tempdir()?;
    let models = dir.path().join("models");
    std::fs::create_dir(&models)?;
    let w = srpo_tests::random_policy(&[17, 256, 256, ACT], &mut srpo_tests::Rng(7), false);
    let model_file = models.join(default_file_name(1));
    ModelFile::new(
        ModelInfo {
            model_version: 1,
            ..ModelInfo::default()
        },
        w,
    )
    .write_atomic(&model_file)?;
    let mut ctx = Ctx {
        me,
        server_bin,
        pin: cli.pin,
        domain: format!("lat{}", std::process::id()),
        dir,
        models,
        model_file,
        counter: 0,
    };
    let mut variants = Vec::new();
    for &obs in &cli.sizes {
        for t in [
            Transport::IoxSpin,
            Transport::IoxBlock,
            Transport::Uds,
            Transport::Tcp,
        ] {
            variants.push(Variant {
                path: "transport",
                transport: t,
                obs,
                adaptive: false,
            });
        }
    }
    for (t, adaptive) in [
        (Transport::IoxSpin, false),
        (Transport::IoxBlock, true),
        (Transport::IoxBlock, false),
        (Transport::Uds, false),
    ] {
        variants.push(Variant {
            path: "srpo",
            transport: t,
            obs: 17,
            adaptive,
        });
    }
    let mut rows: Vec<Row> = variants
        .iter()
        .map(|v| Row {
            variant: v.clone(),
            hist: Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("constant bounds"),
            round_p50: Vec::new(),
        })
        .collect();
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
                eprintln!("time budget reached; reporting what was measured");
                break 'rounds;
            }
            let v = rows[i].variant.clone();
            eprintln!(
                "round {}/{}: {} {} obs={}",
                round + 1,
                cli.rounds,
                v.path,
                v.transport.name(),
                v.obs
            );
            std::thread::sleep(Duration::from_millis(200)); // let the previous server's CPU settle
            let h = measure(&mut ctx, &v, cli, Duration::from_micros(cli.gap_us))
                .with_context(|| format!("{v:?}"))?;
            rows[i]
                .round_p50
                .push(h.value_at_quantile(0.5) as f64 / 1e3);
            rows[i].hist.add(&h).map_err(|e| anyhow!("{e:?}"))?;
        }
    }
    srpo_tests::procs::remove_shm_leftovers(&ctx.domain);
    report(&rows, cli)?;
    Ok(())
}

fn spawn(mut cmd: Command) -> Result<Child> {
    Ok(cmd
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()?)
}

fn stop(mut child: Child) {
    let _ = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status();
    let deadline = Instant::now() + Duration::from_secs(3);
    while Instant::now() < deadline {
        if let Ok(Some(_)) = child.try_wait() {
            return;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let _ = child.kill();
    let _ = child.wait();
}

fn measure(ctx: &mut Ctx, v: &Variant, cli: &Cli, gap: Duration) -> Result<Histogram<u64>> {
    let n = cli.n;
    ctx.counter += 1;
    let service = format!("lat/{}", ctx.counter);
    let root = ctx.dir.path().join("iox");
    std::fs::create_dir_all(&root)?;
    let pin_args: Vec<String> = if ctx.pin {
        vec!["--pin".into(), "1".into()]
    } else {
        vec![]
    };
    let wait = match v.transport {
        Transport::IoxSpin => "spin",
        _ => "block",
    };
    let mut hist = Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("constant bounds");
    match (v.path, v.transport) {
        (_, Transport::IoxSpin | Transport::IoxBlock) => {
            let mut cmd;
            if v.path == "srpo" {
                cmd = Command::new(&ctx.server_bin);
                cmd.arg("--models").arg(&ctx.models).args([
                    "--service",
                    &service,
                    "--wait",
                    wait,
                    "--stats-secs",
                    "0",
                ]);
                let spin = if v.adaptive {
                    cli.server_block_spin_us
                } else {
                    0
                };
                cmd.args(["--block-spin-us", &spin.to_string()]);
                if ctx.pin {
                    cmd.args(["--pin-cpu", "1"]);
                }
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
            }
            cmd.args(["--domain", &ctx.domain])
                .arg("--iox-root")
                .arg(&root);
            cmd.env("RUST_LOG", "warn");
            let child = spawn(cmd)?;
            let opts = ClientOptions {
                wait: if wait == "spin" {
                    WaitMode::Spin
                } else {
                    WaitMode::Block
                },
                block_spin: if v.adaptive {
                    Duration::from_micros(cli.client_block_spin_us)
                } else {
                    Duration::ZERO
                },
                connect_timeout: Duration::from_secs(10),
                timeout: Duration::from_secs(5),
                domain: Some(ctx.domain.clone()),
                iox_root: Some(root.clone()),
                ..ClientOptions::default()
            };
            let result = (|| -> Result<()> {
                let mut c = PolicyClient::connect(&service, &opts)?;
                let obs: Vec<f32> = (0..v.obs).map(|i| (i as f32 * 0.1).sin()).collect();
                let mut out = [0f32; ACT];
                for _ in 0..1000 {
                    c.act_into(&obs, &mut out)?;
                }
                for _ in 0..n {
                    if !gap.is_zero() {
                        std::thread::sleep(gap);
                    }
                    let t = Instant::now();
                    c.act_into(&obs, &mut out)?;
                    hist.saturating_record(t.elapsed().as_nanos() as u64);
                }
                Ok(())
            })();
            stop(child);
            result?;
        }
        (_, Transport::Uds | Transport::Tcp) => {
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
            if v.path == "srpo" {
                cmd.arg("--model").arg(&ctx.model_file);
            }
            let child = spawn(cmd)?;
            let result = (|| -> Result<()> {
                let deadline = Instant::now() + Duration::from_secs(10);
                let obs: Vec<f32> = (0..v.obs).map(|i| (i as f32 * 0.1).sin()).collect();
                let mut run = |s: &mut dyn ReadWrite| -> Result<()> {
                    let mut buf = Vec::new();
                    let mut resp = [0u8; RESPONSE_BYTES];
                    for i in 0..(1000 + n) {
                        if i >= 1000 && !gap.is_zero() {
                            std::thread::sleep(gap);
                        }
                        let t = Instant::now();
                        encode_request(&mut buf, i, &obs);
                        s.write_all(&buf)?;
                        s.read_exact(&mut resp)?;
                        if i >= 1000 {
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

trait ReadWrite: Read + Write {}
impl<T: Read + Write> ReadWrite for T {}

fn report(rows: &[Row], cli: &Cli) -> Result<()> {
    let us = |h: &Histogram<u64>, q: f64| h.value_at_quantile(q) as f64 / 1e3;
    println!(
        "| path | transport | obs floats | p50 µs | p99 µs | p99.9 µs | p50 per round µs | n |"
    );
    println!("|---|---|---:|---:|---:|---:|---|---:|");
    let mut json = Vec::new();
    for r in rows.iter().filter(|r| !r.hist.is_empty()) {
        let v = &r.variant;
        let label = match (v.path, v.transport) {
            ("srpo", Transport::Uds) => "UDS blocking + same forward".to_string(),
            ("srpo", Transport::IoxBlock) if v.adaptive => format!(
                "iceoryx2 block, polling window: server {} µs, client {} µs",
                cli.server_block_spin_us, cli.client_block_spin_us
            ),
            ("srpo", Transport::IoxBlock) => "iceoryx2 block, no spin".to_string(),
            (_, t) => t.name().to_string(),
        };
        let rounds: Vec<String> = r.round_p50.iter().map(|p| format!("{p:.2}")).collect();
        println!(
            "| {} | {label} | {} | {:.2} | {:.2} | {:.2} | {} | {} |",
            if v.path == "srpo" {
                "SRPO round trip (17→256→256→6)"
            } else {
                "transport only"
            },
            v.obs,
            us(&r.hist, 0.5),
            us(&r.hist, 0.99),
            us(&r.hist, 0.999),
            rounds.join(" / "),
            r.hist.len()
        );
        json.push(serde_json::json!({
            "path": v.path, "transport": label, "obs": v.obs,
            "p50_us": us(&r.hist, 0.5), "p99_us": us(&r.hist, 0.99), "p999_us": us(&r.hist, 0.999),
            "n": r.hist.len(),
        }));
    }
    println!(
        "\n{} requests per variant and round, {} rounds, gap between requests {} µs, pinned: {}, load average: {}",
        cli.n,
        cli.rounds,
        cli.gap_us,
        cli.pin,
        std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default()
            .trim()
    );
    if let Some(path) = &cli.json {
        std::fs::write(path, serde_json::to_string_pretty(&json)?)?;
    }
    Ok(())
}
