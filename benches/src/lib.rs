//! What the benchmark binaries share: finding the workspace's other binaries, child servers
//! started and stopped, latency histograms, and Pendulum episodes through a server.
#![forbid(unsafe_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Result, anyhow, bail};
use hdrhistogram::Histogram;
use srpo_client::PolicyClient;
use srpo_wire::MAX_ACT;

/// `given`, or the binary `name` next to this one; an error naming the package that builds it
/// and the flag that replaces it when it is missing.
pub fn sibling_bin(given: Option<&Path>, name: &str, package: &str, flag: &str) -> Result<PathBuf> {
    let path = match given {
        Some(p) => p.to_path_buf(),
        None => std::env::current_exe()?.with_file_name(name),
    };
    if !path.exists() {
        bail!(
            "{} not found; build it with `cargo build --release -p {package}` or pass {flag}",
            path.display()
        );
    }
    Ok(path)
}

/// Spawns a child server: no stdin or stdout, its log on our stderr.
pub fn spawn(mut cmd: Command) -> Result<Child> {
    Ok(cmd
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()?)
}

/// SIGTERM, up to 3 s for a clean exit, then SIGKILL; always reaped.
pub fn stop(mut child: Child) {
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

/// A latency histogram in nanoseconds, 1 ns to 60 s at 3 significant digits.
pub fn new_hist() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("constant histogram bounds")
}

/// Per-step times of an evaluation, in nanoseconds.
pub struct StepTimes {
    /// The client's round trip (request to answer).
    pub round_trip: Histogram<u64>,
    /// The server's own time per request (its answers' `compute_ns`): what the policy costs,
    /// without the transport and the client's language.
    pub server: Histogram<u64>,
}

impl StepTimes {
    /// Empty histograms ([`new_hist`]).
    pub fn new() -> StepTimes {
        StepTimes {
            round_trip: new_hist(),
            server: new_hist(),
        }
    }
}

impl Default for StepTimes {
    fn default() -> Self {
        StepTimes::new()
    }
}

/// Pendulum-v1 episodes (Rust dynamics; episode i reset from seed 1001 + i) with every action
/// from `client`, scaled by `scale` (the model's `srpo.action_scale`); each step's times go
/// into `times`. Returns the mean and standard deviation of the return, or the first failed
/// request.
pub fn pendulum_episodes(
    client: &mut PolicyClient,
    episodes: usize,
    scale: f32,
    times: &mut StepTimes,
) -> Result<(f32, f32)> {
    let mut failure = None;
    let (mean, std) = srpo_train::envs::pendulum::evaluate(episodes, 1001, |o| {
        let mut act = [0f32; MAX_ACT];
        let t = Instant::now();
        match client.act_into(&o, &mut act) {
            Ok(answer) => {
                times
                    .round_trip
                    .saturating_record(t.elapsed().as_nanos() as u64);
                times.server.saturating_record(answer.server_ns.max(1));
                act[0] * scale
            }
            Err(e) => {
                failure.get_or_insert(e);
                0.0
            }
        }
    });
    match failure {
        Some(e) => Err(anyhow!("a request failed: {e}")),
        None => Ok((mean, std)),
    }
}
