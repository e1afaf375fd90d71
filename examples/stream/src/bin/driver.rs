//! A motor driver: subscribes to a streaming server's action topic and "applies" each action
//! (here: counts it per source and measures observation-to-action latency). Stops after
//! `--n` actions per source for `--sources` sources, or after `--idle-s` without one, and
//! prints `{"received", "per_source", "out_of_order", "gaps", "errors", "p50_us", "p99_us"}`.
#![forbid(unsafe_code)]

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::Parser;
use hdrhistogram::Histogram;
use srpo_client::{ActionSubscriber, ClientError, ClientOptions, Status, WaitMode};

/// Subscribe to the actions an srpo-server running with --mode stream publishes.
#[derive(Debug, Parser)]
#[command(name = "srpo-driver", version, long_about)]
struct Args {
    /// The server's action topic.
    #[arg(long, default_value = "srpo/policy/actions")]
    topic: String,
    /// Sources to expect.
    #[arg(long, default_value_t = 1)]
    sources: usize,
    /// Actions to expect per source.
    #[arg(long, default_value_t = 1000)]
    n: u64,
    /// Stop after this many seconds without an action.
    #[arg(long, default_value_t = 5.0)]
    idle_s: f64,
    /// spin or block while waiting.
    #[arg(long, value_enum, default_value_t = WaitMode::Block)]
    wait: WaitMode,
    /// iceoryx2 domain of the server.
    #[arg(long)]
    domain: Option<String>,
    /// iceoryx2 root directory of the server.
    #[arg(long)]
    iox_root: Option<PathBuf>,
}

fn main() -> Result<()> {
    let args = Args::parse();
    let opts = ClientOptions {
        wait: args.wait,
        timeout: Duration::from_millis(100),
        domain: args.domain.clone(),
        iox_root: args.iox_root.clone(),
        ..ClientOptions::default()
    };
    let mut sub = ActionSubscriber::connect(&args.topic, &opts)
        .with_context(|| format!("connecting to {}", args.topic))?;
    // a supervisor (or a test) starts the estimators once the driver listens
    eprintln!("srpo-driver: subscribed to {}", args.topic);
    let mut per_source: BTreeMap<u64, (u64, u64)> = BTreeMap::new(); // (count, last seq)
    let (mut out_of_order, mut errors) = (0u64, 0u64);
    let mut latency = Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3)?;
    let mut last_action = Instant::now();
    let done = |m: &BTreeMap<u64, (u64, u64)>| {
        m.len() >= args.sources && m.values().all(|(c, _)| *c >= args.n)
    };
    while !done(&per_source) && last_action.elapsed().as_secs_f64() < args.idle_s {
        let a = match sub.receive() {
            Ok(a) => a,
            Err(ClientError::Timeout(_)) => continue,
            Err(e) => return Err(e).context("receiving"),
        };
        last_action = Instant::now();
        if a.replay {
            continue;
        }
        if a.status != Status::Ok {
            errors += 1;
        }
        let now_ns = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        latency.saturating_record(now_ns.saturating_sub(a.timestamp_unix_ns).max(1));
        let entry = per_source.entry(a.source_id).or_insert((0, 0));
        if a.seq <= entry.1 {
            out_of_order += 1;
        }
        *entry = (entry.0 + 1, entry.1.max(a.seq));
    }
    let received: u64 = per_source.values().map(|(c, _)| c).sum();
    let per: BTreeMap<String, u64> = per_source
        .iter()
        .map(|(k, (c, _))| (k.to_string(), *c))
        .collect();
    println!(
        "{}",
        serde_json::json!({
            "received": received,
            "per_source": per,
            "out_of_order": out_of_order,
            "gaps": sub.gaps(),
            "errors": errors,
            "p50_us": latency.value_at_quantile(0.5) as f64 / 1e3,
            "p99_us": latency.value_at_quantile(0.99) as f64 / 1e3,
        })
    );
    if done(&per_source) && out_of_order == 0 && errors == 0 {
        Ok(())
    } else {
        anyhow::bail!(
            "expected {} actions from each of {} sources",
            args.n,
            args.sources
        )
    }
}
