//! The soak: client processes at full rate for a fixed time while new versions land every few
//! seconds; the server's memory and file descriptors are sampled once a second.

use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use crate::rig::{Good, Rig};

/// The soak's figures.
#[derive(Debug, Default, Serialize)]
pub struct SoakReport {
    /// Client processes.
    pub clients: usize,
    /// Seconds of load.
    pub seconds: f64,
    /// Requests answered, all clients.
    pub requests: u64,
    /// Answers per second, all clients.
    pub throughput_per_s: f64,
    /// Worst client's median / 99th / 99.9th percentile latency, µs.
    pub client_p50_us: f64,
    /// See `client_p50_us`.
    pub client_p99_us: f64,
    /// See `client_p50_us`.
    pub client_p999_us: f64,
    /// Slowest answer of any client, µs.
    pub client_max_us: f64,
    /// The server's own service time (receive to send), ns.
    pub server_p50_ns: u64,
    /// See `server_p50_ns`.
    pub server_p99_ns: u64,
    /// See `server_p50_ns`.
    pub server_p999_ns: u64,
    /// Versions written during the soak.
    pub versions_written: u64,
    /// Swaps the server made.
    pub swaps: u64,
    /// Server resident memory once warm (after a tenth of the run) and at the end, KiB.
    pub rss_kib_warm: u64,
    /// See `rss_kib_warm`.
    pub rss_kib_end: u64,
    /// Largest sample, KiB.
    pub rss_kib_max: u64,
    /// Open file descriptors of the server once warm and at the end.
    pub fds_warm: usize,
    /// See `fds_warm`.
    pub fds_end: usize,
    /// The settled count at the end: the lowest of the last three samples (the one `pass`
    /// compares with `fds_warm`).
    pub fds_settled: usize,
    /// One (seconds, RSS KiB, fds) sample per second.
    pub samples: Vec<(f64, u64, usize)>,
    /// Requests that got no right answer (errors or wrong): must be 0.
    pub lost: u64,
    /// The clients' own results.
    pub good: Vec<Good>,
    /// Whether the soak passed: nothing lost, no wrong answer, the server alive and exiting
    /// cleanly, RSS growth after warm-up under 1 MiB + 1 %, fds flat (the lowest of the last
    /// three samples, as a model file is open while a version is read).
    pub pass: bool,
}

/// Runs `clients` full-rate clients for `seconds`, a new version every `swap_every`.
pub fn run(
    rig: &Rig,
    clients: usize,
    seconds: f64,
    swap_every: Duration,
) -> Result<SoakReport, String> {
    rig.write_model(1, 1)?;
    let mut server = rig.server("server.log");
    let pid = server.child.id();
    let waits = ["spin", "block"];
    let good: Vec<_> = (0..clients)
        .map(|i| rig.good_client(&format!("client-{i}"), i as u64 + 1, waits[i % 2], false))
        .collect();
    let bar = ProgressBar::new(seconds.ceil() as u64).with_style(
        ProgressStyle::with_template("soak {bar:30} {pos}/{len} s  {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let start = Instant::now();
    let (mut next_swap, mut version) = (start + swap_every, 1u64);
    let mut next_sample = start;
    let mut samples = Vec::new();
    while start.elapsed().as_secs_f64() < seconds {
        let now = Instant::now();
        if now >= next_swap {
            version += 1;
            rig.write_model(version, version)?;
            next_swap += swap_every;
        }
        if now >= next_sample {
            let t = start.elapsed().as_secs_f64();
            let rss = srpo_tests::procs::rss_kib(pid).unwrap_or(0);
            let fds = srpo_tests::procs::open_fds(pid).unwrap_or(0);
            samples.push((t, rss, fds));
            bar.set_position(t as u64);
            bar.set_message(format!("v{version}  rss {rss} KiB  fds {fds}"));
            next_sample += Duration::from_secs(1);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    bar.finish_and_clear();
    let elapsed = start.elapsed().as_secs_f64();
    let mut observer = rig.observer()?;
    let status = observer.status().map_err(|e| format!("status: {e}"))?;
    drop(observer);
    let good = rig.finish_good(good);
    let alive =
        matches!(server.child.try_wait(), Ok(None)) && server.terminate(Duration::from_secs(10));
    let warm = samples
        .iter()
        .find(|s| s.0 >= seconds / 10.0)
        .or(samples.first())
        .copied()
        .unwrap_or_default();
    let end = samples.last().copied().unwrap_or_default();
    let requests: u64 = good.iter().map(|g| g.ok).sum();
    let worst = |f: fn(&Good) -> f64| good.iter().map(f).fold(0.0, f64::max);
    let lost = good.iter().map(|g| g.errors + g.wrong).sum();
    let rss_growth = end.1.saturating_sub(warm.1);
    // the reload thread holds a model file open for the moment it reads a new version, so one
    // sample can catch it; a leak raises every later sample, so the settled count is the
    // lowest of the last three (CI caught 47 -> 48 on the very last sample of a 6 s soak)
    let settled_fds = samples
        .iter()
        .rev()
        .take(3)
        .map(|s| s.2)
        .min()
        .unwrap_or_default();
    let pass = alive
        && lost == 0
        && good.iter().all(|g| g.exit_ok && g.ok > 0)
        && rss_growth <= 1024 + warm.1 / 100
        && settled_fds <= warm.2;
    Ok(SoakReport {
        clients,
        seconds: elapsed,
        requests,
        throughput_per_s: requests as f64 / elapsed,
        client_p50_us: worst(|g| g.p50_us),
        client_p99_us: worst(|g| g.p99_us),
        client_p999_us: worst(|g| g.p999_us),
        client_max_us: worst(|g| g.max_us),
        server_p50_ns: status.p50_ns,
        server_p99_ns: status.p99_ns,
        server_p999_ns: status.p999_ns,
        versions_written: version,
        swaps: status.swaps,
        rss_kib_warm: warm.1,
        rss_kib_end: end.1,
        rss_kib_max: samples.iter().map(|s| s.1).max().unwrap_or(0),
        fds_warm: warm.2,
        fds_end: end.2,
        fds_settled: settled_fds,
        samples,
        lost,
        good,
        pass,
    })
}
