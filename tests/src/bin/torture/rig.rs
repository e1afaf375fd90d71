//! What every scenario sets up: a private iceoryx2 domain, a model directory, the server, good
//! clients that check every answer, and an observer for the server's status.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use srpo_client::{PolicyClient, WaitMode};
use srpo_model_format::{ModelFile, ModelInfo, default_file_name};
use srpo_tests::procs::{IoxEnv, Proc, cargo_bin, spawn_server, wait_for_server};
use srpo_tests::{Rng, random_policy};

/// Widths of the generated models: a small MLP, 11 → 3.
pub const DIMS: [usize; 4] = [11, 64, 64, 3];
/// The service every scenario serves.
pub const SERVICE: &str = "torture/policy";

/// One scenario's processes and files.
pub struct Rig {
    /// The iceoryx2 domain (declared first: dropped after every process).
    pub env: IoxEnv,
    /// The model directory the server watches.
    pub models: PathBuf,
    /// Where processes log.
    pub logs: PathBuf,
    /// The file good clients stop at.
    pub stop_file: PathBuf,
    /// Server wait mode.
    pub wait: String,
    _tmp: tempfile::TempDir,
}

/// What a good client (`check_client`) printed.
#[derive(Debug, Default, Clone, Serialize, Deserialize)]
pub struct Good {
    /// Answers equal to the forward of the version they name.
    pub ok: u64,
    /// Answers that were not: must be 0.
    pub wrong: u64,
    /// Failures that ended the client's run: must be 0.
    pub errors: u64,
    /// Failed attempts sent again (a retrying client, through an outage).
    #[serde(default)]
    pub retried: u64,
    /// Median latency of answered attempts, µs.
    pub p50_us: f64,
    /// 99th percentile, µs.
    pub p99_us: f64,
    /// 99.9th percentile, µs.
    pub p999_us: f64,
    /// Slowest answer, µs.
    pub max_us: f64,
    /// Outages (failed attempts followed by an answer).
    pub outages: u64,
    /// Longest outage, ms.
    pub max_outage_ms: f64,
    /// Whether the client exited 0 (every request answered, none wrong).
    #[serde(default)]
    pub exit_ok: bool,
}

impl Rig {
    /// A fresh domain and model directory; logs under `out/logs/<tag>`.
    pub fn new(tag: &str, out: &Path, wait: &str) -> Result<Rig, String> {
        let tmp = tempfile::tempdir().map_err(|e| format!("temp dir: {e}"))?;
        let models = tmp.path().join("models");
        std::fs::create_dir(&models).map_err(|e| format!("{}: {e}", models.display()))?;
        let logs = out.join("logs").join(tag);
        std::fs::create_dir_all(&logs).map_err(|e| format!("{}: {e}", logs.display()))?;
        Ok(Rig {
            env: IoxEnv::new(tag),
            stop_file: tmp.path().join("stop"),
            models,
            logs,
            wait: wait.to_string(),
            _tmp: tmp,
        })
    }

    /// Writes a random model of [`DIMS`] as `version` (atomically, as a trainer would).
    pub fn write_model(&self, version: u64, seed: u64) -> Result<PathBuf, String> {
        let info = ModelInfo {
            model_version: version,
            ..ModelInfo::default()
        };
        let m = ModelFile::new(info, random_policy(&DIMS, &mut Rng(seed), true));
        let path = self.models.join(default_file_name(version));
        m.write_atomic(&path).map_err(|e| e.to_string())?;
        Ok(path)
    }

    /// Starts the server and waits until it answers.
    pub fn server(&self, log: &str) -> Proc {
        let mut p = self.spawn_server(log);
        wait_for_server(&self.env, SERVICE, &mut p, &self.logs.join(log));
        p
    }

    /// Starts the server without waiting.
    pub fn spawn_server(&self, log: &str) -> Proc {
        spawn_server(
            &self.env,
            &self.models,
            SERVICE,
            &self.wait,
            &["--stats-secs", "0"],
            &self.logs.join(log),
        )
    }

    /// A good client checking every answer against the directory's versions, until the stop
    /// file exists; `retry` makes it ride out server restarts.
    pub fn good_client(&self, name: &str, seed: u64, wait: &str, retry: bool) -> Proc {
        let mut cmd = Command::new(cargo_bin("srpo-tests", "check_client"));
        cmd.args([
            "--service",
            SERVICE,
            "--wait",
            wait,
            "--seed",
            &seed.to_string(),
        ])
        .arg("--models")
        .arg(&self.models)
        .arg("--until-file")
        .arg(&self.stop_file)
        .args(["--budget-s", "100000"])
        .args(self.env.args());
        if retry {
            cmd.arg("--retry");
        }
        Proc::spawn(name, cmd, &self.logs.join(format!("{name}.log")))
    }

    /// A client process that runs forever (to be killed).
    pub fn doomed_client(&self, i: u64) -> Proc {
        let dir = self.logs.join("doomed");
        let _ = std::fs::create_dir_all(&dir);
        let mut cmd = Command::new(cargo_bin("srpo-tests", "check_client"));
        cmd.args([
            "--service",
            SERVICE,
            "--wait",
            if i.is_multiple_of(2) { "spin" } else { "block" },
        ])
        .args(["--seed", &i.to_string(), "--n", "1000000000"])
        .arg("--models")
        .arg(&self.models)
        .args(self.env.args())
        .env("IOX2_LOG_LEVEL", "Debug");
        Proc::spawn("doomed client", cmd, &self.doomed_log(i))
    }

    /// Where doomed client `i` logs (kept: what iceoryx2 did before the kill).
    pub fn doomed_log(&self, i: u64) -> PathBuf {
        self.logs.join("doomed").join(format!("{i}.log"))
    }

    /// Stops the good clients and collects what they printed.
    pub fn finish_good(&self, clients: Vec<Proc>) -> Vec<Good> {
        let _ = std::fs::write(&self.stop_file, b"");
        clients
            .into_iter()
            .map(|p| {
                let (exit_ok, out) = p.finish(srpo_tests::HANG);
                let mut g: Good = serde_json::from_str(out.trim()).unwrap_or_default();
                g.exit_ok = exit_ok;
                g
            })
            .collect()
    }

    /// A client for status requests.
    pub fn observer(&self) -> Result<PolicyClient, String> {
        self.observer_with_timeout(Duration::from_secs(1))
    }

    /// An observer whose requests time out after `timeout` (a prober that notices a server
    /// coming up within milliseconds).
    pub fn observer_with_timeout(&self, timeout: Duration) -> Result<PolicyClient, String> {
        let opts = srpo_client::ClientOptions {
            timeout,
            ..self.env.client_options(WaitMode::Block)
        };
        PolicyClient::connect(SERVICE, &opts).map_err(|e| format!("observer: {e}"))
    }
}

/// Polls `f` every millisecond until it returns true or `limit` passes; the time it took.
pub fn time_until(limit: Duration, mut f: impl FnMut() -> bool) -> Option<Duration> {
    let start = Instant::now();
    while start.elapsed() < limit {
        if f() {
            return Some(start.elapsed());
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    None
}

/// A `[lo, hi)` uniform draw.
pub fn between(rng: &mut Rng, lo: Duration, hi: Duration) -> Duration {
    lo + (hi - lo).mul_f32(rng.uniform().abs().min(1.0))
}
