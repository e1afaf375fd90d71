//! `srpo-client`: ask an `srpo-server` for actions, its status, or its latency.
#![forbid(unsafe_code)]

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use srpo_client::{
    ClientOptions, ControlOp, ControlResponse, PolicyClient, VersionState, WaitMode,
};

/// Query an srpo-server over iceoryx2 shared memory.
///
/// act, status and ping query the policy; versions, pin, unpin and rollback control which
/// model version the server serves. Exit status: 0 success, 1 error (no server, timeout,
/// rejected request or command), 2 bad usage.
#[derive(Debug, Parser)]
#[command(name = "srpo-client", version, about, long_about)]
struct Cli {
    /// iceoryx2 service name of the server.
    #[arg(
        long,
        env = "SRPO_SERVICE",
        default_value = "srpo/policy",
        global = true
    )]
    service: String,
    /// spin: busy-poll for the answer (lowest latency); block: sleep until woken.
    #[arg(long, value_enum, default_value_t = WaitMode::Block, global = true)]
    wait: WaitMode,
    /// Block mode: while requests go back to back, poll this many µs for each answer before
    /// sleeping (0: always sleep at once).
    #[arg(long, default_value_t = 20, global = true)]
    block_spin_us: u64,
    /// Longest wait for one answer, ms.
    #[arg(long, default_value_t = 1000, global = true)]
    timeout_ms: u64,
    /// How long to wait for the server to appear, ms.
    #[arg(long, default_value_t = 5000, global = true)]
    connect_timeout_ms: u64,
    /// iceoryx2 domain; must match the server's.
    #[arg(long, env = "SRPO_DOMAIN", global = true)]
    domain: Option<String>,
    /// iceoryx2 root directory; must match the server's.
    #[arg(long, env = "SRPO_IOX_ROOT", global = true)]
    iox_root: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// One action for an observation.
    Act {
        /// The observation, comma-separated (`--obs=-0.1,0.2,...`).
        #[arg(long, allow_hyphen_values = true, value_name = "V,V,...")]
        obs: String,
        /// Print `{"action": [...], "model_version": N}`.
        #[arg(long)]
        json: bool,
    },
    /// The server's model version, dims, uptime and counters.
    Status {
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// The model versions the server knows, with their state, the pin and the counters.
    Versions {
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Serve VERSION until `unpin`, whatever newer files arrive.
    Pin {
        /// A valid version in the server's model directory.
        version: u64,
    },
    /// Serve the highest valid version again.
    Unpin,
    /// Pin the version served before the current one.
    Rollback,
    /// Prints the wire types' layout (size, alignment, field offsets) and protocol constants
    /// as JSON, without connecting: what another language's mirror of the types must match
    /// (the Python package's test compares its ctypes structures with it).
    WireLayout,
    /// Client-side round-trip latency over N requests (zero observations).
    Ping {
        /// Requests to send.
        #[arg(short = 'n', long, default_value_t = 10_000)]
        count: u64,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Size, alignment and field offsets of the `#[repr(C)]` wire types, and the constants.
fn wire_layout() -> serde_json::Value {
    use srpo_wire::{ActionHeader, ObservationHeader, PolicyResponse, RequestHeader};
    use std::mem::{align_of, offset_of, size_of};
    serde_json::json!({
        "protocol_version": srpo_wire::PROTOCOL_VERSION,
        "max_act": srpo_wire::MAX_ACT,
        "max_obs": srpo_wire::MAX_OBS,
        "max_batch": srpo_wire::MAX_BATCH,
        "action_replay": srpo_wire::ACTION_REPLAY,
        "server_node_name": srpo_wire::SERVER_NODE_NAME,
        "attributes": {
            "obs_dim": srpo_wire::attr::OBS_DIM,
            "act_dim": srpo_wire::attr::ACT_DIM,
            "protocol": srpo_wire::attr::PROTOCOL,
        },
        "statuses": srpo_wire::Status::ALL.iter().map(|s| (s.name(), *s as u32)).collect::<std::collections::BTreeMap<_, _>>(),
        "service_suffixes": {
            "wake_server": srpo_wire::ServiceNames::new("").wake_server,
            "wake_clients": srpo_wire::ServiceNames::new("").wake_clients,
        },
        "types": {
            "RequestHeader": {
                "size": size_of::<RequestHeader>(),
                "align": align_of::<RequestHeader>(),
                "fields": {
                    "protocol": offset_of!(RequestHeader, protocol),
                    "flags": offset_of!(RequestHeader, flags),
                    "seq": offset_of!(RequestHeader, seq),
                    "deadline_unix_ns": offset_of!(RequestHeader, deadline_unix_ns),
                },
            },
            "PolicyResponse": {
                "size": size_of::<PolicyResponse>(),
                "align": align_of::<PolicyResponse>(),
                "fields": {
                    "seq": offset_of!(PolicyResponse, seq),
                    "model_version": offset_of!(PolicyResponse, model_version),
                    "compute_ns": offset_of!(PolicyResponse, compute_ns),
                    "status": offset_of!(PolicyResponse, status),
                    "act_len": offset_of!(PolicyResponse, act_len),
                    "action": offset_of!(PolicyResponse, action),
                },
            },
            "ObservationHeader": {
                "size": size_of::<ObservationHeader>(),
                "align": align_of::<ObservationHeader>(),
                "fields": {
                    "protocol": offset_of!(ObservationHeader, protocol),
                    "count": offset_of!(ObservationHeader, count),
                    "source_id": offset_of!(ObservationHeader, source_id),
                    "seq": offset_of!(ObservationHeader, seq),
                    "timestamp_unix_ns": offset_of!(ObservationHeader, timestamp_unix_ns),
                },
            },
            "ActionHeader": {
                "size": size_of::<ActionHeader>(),
                "align": align_of::<ActionHeader>(),
                "fields": {
                    "source_id": offset_of!(ActionHeader, source_id),
                    "seq": offset_of!(ActionHeader, seq),
                    "timestamp_unix_ns": offset_of!(ActionHeader, timestamp_unix_ns),
                    "model_version": offset_of!(ActionHeader, model_version),
                    "server_ns": offset_of!(ActionHeader, server_ns),
                    "status": offset_of!(ActionHeader, status),
                    "count": offset_of!(ActionHeader, count),
                    "act_dim": offset_of!(ActionHeader, act_dim),
                    "flags": offset_of!(ActionHeader, flags),
                },
            },
        },
    })
}

fn run(cli: Cli) -> Result<()> {
    if matches!(cli.command, Command::WireLayout) {
        println!("{}", serde_json::to_string_pretty(&wire_layout())?);
        return Ok(());
    }
    let opts = ClientOptions {
        timeout: Duration::from_millis(cli.timeout_ms),
        connect_timeout: Duration::from_millis(cli.connect_timeout_ms),
        wait: cli.wait,
        block_spin: Duration::from_micros(cli.block_spin_us),
        domain: cli.domain,
        iox_root: cli.iox_root,
        ..ClientOptions::default()
    };
    let mut client = PolicyClient::connect(&cli.service, &opts)
        .with_context(|| format!("connecting to service {:?}", cli.service))?;
    match cli.command {
        Command::Act { obs, json } => {
            let obs =
                srpo_policy::observation::parse_observation(&obs).map_err(anyhow::Error::msg)?;
            let a = client.act(&obs)?;
            if json {
                println!(
                    "{}",
                    serde_json::json!({"action": a.values, "model_version": a.model_version})
                );
            } else {
                let v: Vec<String> = a.values.iter().map(|x| format!("{x:.7}")).collect();
                println!(
                    "action {}  (model version {})",
                    v.join(","),
                    a.model_version
                );
            }
        }
        Command::Status { json } => {
            let s = client.status()?;
            let v = serde_json::json!({
                "model_version": s.model_version,
                "obs_dim": s.obs_dim,
                "act_dim": s.act_dim,
                "wait": WaitMode::from_u32(s.wait_mode).map_or("unknown", WaitMode::name),
                "uptime_s": s.uptime_ns as f64 / 1e9,
                "clients": s.clients,
                "requests": s.requests,
                "errors": s.errors,
                "errors_by_kind": {
                    "bad_protocol": s.errors_bad_protocol,
                    "wrong_obs_len": s.errors_wrong_obs_len,
                    "non_finite": s.errors_non_finite,
                    "deadline_expired": s.errors_deadline,
                },
                "service_us": {
                    "p50": s.p50_ns as f64 / 1e3,
                    "p99": s.p99_ns as f64 / 1e3,
                    "p999": s.p999_ns as f64 / 1e3,
                },
            });
            if json {
                println!("{v}");
            } else {
                println!("{}", serde_json::to_string_pretty(&v)?);
            }
        }
        Command::Versions { json } => print_versions(&client.control(ControlOp::List, 0)?, json),
        Command::Pin { version } => {
            print_versions(&client.control(ControlOp::Pin, version)?, false)
        }
        Command::Unpin => print_versions(&client.control(ControlOp::Unpin, 0)?, false),
        Command::Rollback => print_versions(&client.control(ControlOp::Rollback, 0)?, false),
        Command::WireLayout => unreachable!("answered before connecting"),
        Command::Ping { count, json } => {
            let obs = vec![0.0f32; client.obs_dim()];
            let mut action = vec![0.0f32; client.act_dim()];
            let mut h = hdrhistogram::Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3)
                .context("histogram")?;
            let t_all = Instant::now();
            for _ in 0..count {
                let t = Instant::now();
                client.act_into(&obs, &mut action)?;
                h.saturating_record(t.elapsed().as_nanos() as u64);
            }
            let wall = t_all.elapsed();
            let us = |q: f64| h.value_at_quantile(q) as f64 / 1e3;
            if json {
                println!(
                    "{}",
                    serde_json::json!({"n": count, "p50_us": us(0.5), "p99_us": us(0.99),
                        "p999_us": us(0.999), "max_us": h.max() as f64 / 1e3,
                        "rate_per_s": count as f64 / wall.as_secs_f64()})
                );
            } else {
                println!(
                    "{count} requests: p50 {:.2} µs  p99 {:.2} µs  p99.9 {:.2} µs  max {:.2} µs  ({:.0} req/s)",
                    us(0.5),
                    us(0.99),
                    us(0.999),
                    h.max() as f64 / 1e3,
                    count as f64 / wall.as_secs_f64()
                );
            }
        }
    }
    Ok(())
}

fn print_versions(r: &ControlResponse, json: bool) {
    let rows: Vec<(u64, &str)> = r.versions[..(r.count as usize).min(r.versions.len())]
        .iter()
        .map(|e| (e.version, VersionState::from_u32(e.state).name()))
        .collect();
    if json {
        let versions: Vec<_> = rows
            .iter()
            .map(|(v, s)| serde_json::json!({"version": v, "state": s}))
            .collect();
        println!(
            "{}",
            serde_json::json!({
                "serving": r.serving,
                "pinned": (r.pinned != 0).then_some(r.pinned),
                "swaps": r.swaps,
                "rejected_files": r.rejected_files,
                "versions": versions,
            })
        );
        return;
    }
    println!(
        "serving {}{}  (swaps {}, rejected files {})",
        r.serving,
        if r.pinned != 0 {
            format!(", pinned to {}", r.pinned)
        } else {
            String::new()
        },
        r.swaps,
        r.rejected_files
    );
    for (v, s) in rows {
        println!("  {v:>10}  {s}");
    }
}
