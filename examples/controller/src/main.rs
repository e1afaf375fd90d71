//! A fixed-rate controller: every tick it reads the (simulated) robot state, asks
//! `srpo-server` for the action with the tick's end as the deadline, and applies it. At the
//! end it prints the action latency percentiles and how many ticks overran.
#![forbid(unsafe_code)]

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::Parser;
use srpo_client::{ClientError, ClientOptions, PolicyClient, Status, WaitMode};

/// Run a fixed-rate control loop against an srpo-server.
#[derive(Debug, Parser)]
#[command(name = "srpo-controller", version, about)]
struct Args {
    /// iceoryx2 service of the server.
    #[arg(long, default_value = "srpo/policy")]
    service: String,
    /// Control rate, Hz.
    #[arg(long, default_value_t = 1000)]
    rate_hz: u32,
    /// Ticks to run.
    #[arg(long, default_value_t = 3000)]
    ticks: u64,
    /// spin or block while waiting for each action.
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
    let period = Duration::from_secs_f64(1.0 / f64::from(args.rate_hz.max(1)));
    let opts = ClientOptions {
        wait: args.wait,
        timeout: period.max(Duration::from_millis(1)) * 4,
        domain: args.domain,
        iox_root: args.iox_root,
        ..ClientOptions::default()
    };
    let mut client = PolicyClient::connect(&args.service, &opts)
        .with_context(|| format!("connecting to {:?}", args.service))?;
    let (obs_dim, act_dim) = (client.obs_dim(), client.act_dim());
    println!(
        "controller: {} Hz, {} ticks, obs {obs_dim}, act {act_dim}, wait {}",
        args.rate_hz,
        args.ticks,
        args.wait.name()
    );
    // a toy plant: the state decays and is pushed by the action
    let mut state: Vec<f32> = (0..obs_dim).map(|i| (i as f32 * 0.37).sin()).collect();
    let mut action = vec![0.0f32; act_dim];
    let mut latency = hdrhistogram::Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3)?;
    // the server's share of it: receive to send, as the answer reports
    let mut server = latency.clone();
    let (mut overruns, mut failures, mut late) = (0u64, 0u64, 0u64);
    let mut versions = std::collections::BTreeSet::new();
    let start = Instant::now();
    for tick in 0..args.ticks {
        let tick_start = start + period * tick as u32;
        let deadline = srpo_wire_deadline(tick_start + period);
        let t = Instant::now();
        match client.act_with_deadline(&state, deadline, &mut action) {
            Ok(answer) => {
                latency.saturating_record(t.elapsed().as_nanos() as u64);
                server.saturating_record(answer.server_ns);
                versions.insert(answer.model_version);
            }
            // the tick itself started too late (the OS woke us late): the action is stale
            Err(ClientError::Rejected(Status::DeadlineExpired)) => late += 1,
            Err(ClientError::Timeout(_) | ClientError::Rejected(_)) => failures += 1,
            Err(e) => return Err(e.into()),
        }
        for (i, s) in state.iter_mut().enumerate() {
            *s = 0.95 * *s + 0.05 * action[i % act_dim];
        }
        let next = tick_start + period;
        let now = Instant::now();
        if now > next {
            overruns += 1;
        } else {
            std::thread::sleep(next - now);
        }
    }
    let us = |q: f64| latency.value_at_quantile(q) as f64 / 1e3;
    println!(
        "action latency: p50 {:.2} µs  p99 {:.2} µs  p99.9 {:.2} µs  max {:.2} µs over {} actions; of which in the server: p50 {:.2} µs  p99 {:.2} µs",
        us(0.5),
        us(0.99),
        us(0.999),
        latency.max() as f64 / 1e3,
        latency.len(),
        server.value_at_quantile(0.5) as f64 / 1e3,
        server.value_at_quantile(0.99) as f64 / 1e3,
    );
    println!(
        "ticks overrun: {overruns}, deadline expired before serving: {late}, failed requests: {failures}, model versions: {versions:?}, wall {:.2} s",
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

/// The absolute deadline of an `Instant`, as the wire's Unix-epoch nanoseconds.
fn srpo_wire_deadline(at: Instant) -> u64 {
    let now_unix = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    let ahead = at.saturating_duration_since(Instant::now()).as_nanos() as u64;
    now_unix + ahead
}
