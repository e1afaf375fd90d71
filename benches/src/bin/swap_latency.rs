//! `srpo-swap-latency`: how long a new model version takes to serve. Writes N versions into
//! a running `srpo-server`'s model directory (atomic rename, as `srpo-model import` and
//! `srpo-train` do) while a client queries back to back, and reports the time from the rename
//! returning to the first answer computed by the new version: p50 and max.
#![forbid(unsafe_code)]

use std::path::PathBuf;
use std::process::Command;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::{Result, bail};
use clap::Parser;
use srpo_benches::{remove_on_signal_exit, server_bin, spawn, stop, stop_children_on_signal};
use srpo_client::{ClientOptions, PolicyClient, WaitMode};
use srpo_model_format::{ModelFile, ModelInfo, default_file_name};

/// Rename-to-first-answer latency of hot reload, over N swaps.
#[derive(Debug, Parser)]
#[command(name = "srpo-swap-latency", version)]
struct Cli {
    /// Versions to write (at least 1).
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..))]
    swaps: u64,
    /// Pause between versions, ms.
    #[arg(long, default_value_t = 100)]
    interval_ms: u64,
    /// The server's wait mode.
    #[arg(long, value_enum, default_value_t = WaitMode::Block)]
    wait: WaitMode,
    /// The server's --poll-ms (inotify does the work; this is the fallback).
    #[arg(long, default_value_t = 500)]
    poll_ms: u64,
    /// The srpo-server binary (default: next to this one).
    #[arg(long)]
    server_bin: Option<PathBuf>,
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    let server_bin = server_bin(cli.server_bin.as_deref())?;
    stop_children_on_signal("srpo-swap-latency", "")?;
    let dir = tempfile::tempdir()?;
    let models = dir.path().join("models");
    std::fs::create_dir(&models)?;
    let write = |v: u64| -> Result<()> {
        let w = srpo_tests::random_policy(&[17, 256, 256, 6], &mut srpo_tests::Rng(v), false);
        let info = ModelInfo {
            model_version: v,
            ..ModelInfo::default()
        };
        ModelFile::new(info, w).write_atomic(models.join(default_file_name(v)))?;
        Ok(())
    };
    write(1)?;
    let domain = format!("swap{}", std::process::id());
    remove_on_signal_exit(dir.path(), &domain);
    let shm_domain = domain.clone();
    let root = dir.path().join("iox");
    let mut cmd = Command::new(&server_bin);
    cmd.arg("--models")
        .arg(&models)
        .args([
            "--service",
            "swap",
            "--wait",
            cli.wait.name(),
            "--stats-secs",
            "0",
        ])
        .args(["--poll-ms", &cli.poll_ms.to_string(), "--domain", &domain])
        .arg("--iox-root")
        .arg(&root)
        .env("RUST_LOG", "warn");
    let server = spawn(cmd)?;
    let opts = ClientOptions {
        wait: WaitMode::Spin,
        connect_timeout: Duration::from_secs(10),
        domain: Some(domain),
        iox_root: Some(root),
        ..ClientOptions::default()
    };
    let (tx, rx) = mpsc::channel::<(u64, Instant)>();
    let stop_at = cli.swaps + 1;
    let querier = std::thread::spawn(move || -> Result<()> {
        let mut c = PolicyClient::connect("swap", &opts)?;
        let obs = vec![0.1f32; c.obs_dim()];
        let mut out = vec![0.0f32; c.act_dim()];
        let mut last = 0;
        let deadline = Instant::now() + Duration::from_secs(600);
        while last < stop_at && Instant::now() < deadline {
            let a = c.act_into(&obs, &mut out)?;
            if a.model_version != last {
                last = a.model_version;
                let _ = tx.send((last, Instant::now()));
            }
        }
        Ok(())
    });
    // the first answer (version 1) tells us the querier is up
    let _ = rx.recv_timeout(Duration::from_secs(15));
    let measured = (2..=stop_at)
        .map(|v| -> Result<f64> {
            std::thread::sleep(Duration::from_millis(cli.interval_ms));
            write(v)?;
            let renamed = Instant::now();
            loop {
                match rx.recv_timeout(Duration::from_secs(10)) {
                    Ok((seen, at)) if seen == v => {
                        return Ok(at.saturating_duration_since(renamed).as_secs_f64() * 1e3);
                    }
                    Ok(_) => {}
                    Err(_) => bail!("version {v} was not served within 10 s"),
                }
            }
        })
        .collect::<Result<Vec<f64>>>();
    // stopped on every path, so a failed swap leaves no server behind
    stop(server);
    let _ = querier.join();
    srpo_tests::procs::remove_shm_leftovers(&shm_domain);
    let mut lat_ms = measured?;
    lat_ms.sort_by(f64::total_cmp);
    let q = |p: f64| lat_ms[((lat_ms.len() - 1) as f64 * p) as usize];
    println!(
        "{} swaps (server --wait {}): rename -> first answer on the new version: p50 {:.2} ms, p90 {:.2} ms, max {:.2} ms",
        lat_ms.len(),
        cli.wait.name(),
        q(0.5),
        q(0.9),
        q(1.0)
    );
    Ok(())
}
