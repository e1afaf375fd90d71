//! A state estimator: publishes one source's observations on a streaming server's observation
//! topic at a fixed rate (or as fast as the server takes them), then prints
//! `{"source", "published"}`.
#![forbid(unsafe_code)]

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::Parser;
use srpo_client::{ClientOptions, ObservationPublisher, WaitMode};

/// Publish observations to an srpo-server running with --mode stream.
///
/// The observations are a smooth synthetic state (each coordinate a sine of its own
/// frequency), standing in for what a real estimator would fuse from sensors.
#[derive(Debug, Parser)]
#[command(name = "srpo-estimator", version, long_about)]
struct Args {
    /// The server's observation topic.
    #[arg(long, default_value = "srpo/policy/obs")]
    topic: String,
    /// This estimator's source id (echoed in every action).
    #[arg(long, default_value_t = 1)]
    source: u64,
    /// Observations to publish.
    #[arg(long, default_value_t = 1000)]
    n: u64,
    /// Publishing rate, Hz (0: as fast as the server takes them).
    #[arg(long, default_value_t = 500)]
    rate_hz: u32,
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
        wait: WaitMode::Block,
        domain: args.domain.clone(),
        iox_root: args.iox_root.clone(),
        ..ClientOptions::default()
    };
    let mut publisher = ObservationPublisher::connect(&args.topic, args.source, &opts)
        .with_context(|| format!("connecting to {}", args.topic))?;
    let mut obs = vec![0.0f32; publisher.obs_dim()];
    let period = (args.rate_hz > 0).then(|| Duration::from_secs_f64(1.0 / f64::from(args.rate_hz)));
    let start = Instant::now();
    for i in 0..args.n {
        let t = i as f32 * 0.01 + args.source as f32;
        for (j, v) in obs.iter_mut().enumerate() {
            *v = (t * (1.0 + j as f32 * 0.37)).sin();
        }
        publisher
            .publish(&obs)
            .with_context(|| format!("publishing observation {i}"))?;
        if let Some(p) = period {
            let next = start + p * (i as u32 + 1);
            if let Some(wait) = next.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
        }
    }
    // the server reads the last observations out of this process's shared memory, and a
    // publisher's unread samples go with it: stay a moment before exiting (the server reads
    // within microseconds; the margin is for a loaded machine)
    std::thread::sleep(Duration::from_millis(500));
    println!(
        "{}",
        serde_json::json!({"source": args.source, "published": args.n})
    );
    Ok(())
}
