//! Real processes for end-to-end tests: the workspace's binaries, an isolated iceoryx2
//! domain per test, and children that are always killed and reaped.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use srpo_client::{ClientOptions, PolicyClient, WaitMode};

/// Whether this process has run the workspace build.
static BUILT: Mutex<bool> = Mutex::new(false);

/// Path of a workspace binary, built in the caller's profile if cargo has not built it
/// already: the first call of a process runs `cargo build --workspace --bins`, the command
/// scripts/test.sh builds with, so it is a no-op there. (`-p PACKAGE --bin BIN` would resolve
/// the dependencies' features for that package alone and rebuild them, every time, for
/// minutes.) Works from a test (`target/<profile>/deps/<test>`) and from a workspace binary
/// (`target/<profile>/<bin>`).
pub fn cargo_bin(package: &str, bin: &str) -> PathBuf {
    let exe = std::env::current_exe().unwrap_or_else(|e| panic!("current_exe: {e}"));
    let mut profile_dir = exe
        .parent()
        .unwrap_or_else(|| panic!("unexpected binary location {}", exe.display()))
        .to_path_buf();
    if profile_dir.file_name().is_some_and(|n| n == "deps") {
        profile_dir.pop();
    }
    let path = profile_dir.join(bin);
    let mut built = BUILT.lock().unwrap_or_else(|e| e.into_inner());
    if !*built {
        let release = profile_dir.file_name().is_some_and(|n| n == "release");
        let mut cmd = Command::new(env!("CARGO"));
        cmd.current_dir(env!("CARGO_MANIFEST_DIR")).args([
            "build",
            "--quiet",
            "--workspace",
            "--bins",
        ]);
        if release {
            cmd.arg("--release");
        }
        let status = cmd
            .status()
            .unwrap_or_else(|e| panic!("running cargo build: {e}"));
        assert!(
            status.success(),
            "cargo build --workspace --bins failed (for {package}'s {bin})"
        );
        *built = true;
    }
    assert!(
        path.is_file(),
        "{package} has no binary {bin} at {}",
        path.display()
    );
    path
}

/// A C or C++ example built by `scripts/build-c-examples.sh` (into `target/c-examples/`, or
/// `$SRPO_C_EXAMPLES`); panics, saying how to build it, when it is missing.
pub fn c_example(name: &str) -> PathBuf {
    let dir = std::env::var_os("SRPO_C_EXAMPLES").map_or_else(
        || Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/c-examples"),
        PathBuf::from,
    );
    let path = dir.join(name);
    assert!(
        path.is_file(),
        "{} is missing: run `bash scripts/build-c-examples.sh` first (scripts/test.sh does)",
        path.display()
    );
    path
}

/// Imports the hopper fixture policy into `models` with the real `srpo-model import` (as a
/// user would), as version 1.
pub fn import_hopper(models: &Path) {
    let out = Command::new(cargo_bin("srpo-model-cli", "srpo-model"))
        .arg("import")
        .arg(crate::hopper_dir().join("policy_hopper_seed0.pth"))
        .arg("--out")
        .arg(models)
        .output()
        .unwrap_or_else(|e| panic!("srpo-model import: {e}"));
    assert!(
        out.status.success(),
        "srpo-model import: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A private iceoryx2 domain and root directory: tests never see each other's services.
#[derive(Debug)]
pub struct IoxEnv {
    /// The domain name.
    pub domain: String,
    root: tempfile::TempDir,
}

impl IoxEnv {
    /// A fresh domain.
    pub fn new(tag: &str) -> Self {
        static N: AtomicU32 = AtomicU32::new(0);
        let domain = format!(
            "{tag}{}x{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        );
        let root = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        IoxEnv { domain, root }
    }
    /// The iceoryx2 root directory.
    pub fn root(&self) -> &Path {
        self.root.path()
    }
    /// `--domain D --iox-root R` for the workspace's binaries.
    pub fn args(&self) -> Vec<String> {
        vec![
            "--domain".into(),
            self.domain.clone(),
            "--iox-root".into(),
            self.root().display().to_string(),
        ]
    }
    /// Removes the iceoryx2 files this domain left in `/dev/shm` (a killed process leaves its
    /// segments; every domain leaves its management segment). Only once no process of the
    /// domain runs.
    pub fn remove_leftovers(&self) {
        remove_shm_leftovers(&self.domain);
    }

    /// Client options in this domain.
    pub fn client_options(&self, wait: WaitMode) -> ClientOptions {
        ClientOptions {
            wait,
            domain: Some(self.domain.clone()),
            iox_root: Some(self.root().to_path_buf()),
            ..ClientOptions::default()
        }
    }
}

impl Drop for IoxEnv {
    fn drop(&mut self) {
        // declared before the processes of a test, so dropped after them
        self.remove_leftovers();
    }
}

/// Number of `/dev/shm/srpo_<domain>_*` files: the domain's shared memory.
pub fn shm_files(domain: &str) -> usize {
    let prefix = format!("srpo_{domain}_");
    std::fs::read_dir("/dev/shm")
        .map(|entries| {
            entries
                .flatten()
                .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
                .count()
        })
        .unwrap_or(0)
}

/// Resident memory of a process, KiB (`VmRSS` of `/proc/PID/status`).
pub fn rss_kib(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// Whether a process still runs: `/proc/PID/stat` exists and its state is not a zombie's.
pub fn is_running(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|stat| {
        // the state follows the command name, which is in parentheses and may hold spaces
        stat.rsplit_once(')')
            .and_then(|(_, rest)| rest.split_whitespace().next())
            .is_some_and(|state| state != "Z" && state != "X")
    })
}

/// Sends signal `sig` (`-TERM`, `-STOP`, …) to process `pid` with kill(1), which needs no
/// `unsafe` libc call; whether kill(1) succeeded (a process already gone is a failure).
pub fn send_signal(pid: u32, sig: &str) -> std::io::Result<bool> {
    let status = Command::new("kill")
        .args([sig, &pid.to_string()])
        .stderr(Stdio::null())
        .status()?;
    Ok(status.success())
}

/// Open file descriptors of a process (`/proc/PID/fd`).
pub fn open_fds(pid: u32) -> Option<usize> {
    Some(std::fs::read_dir(format!("/proc/{pid}/fd")).ok()?.count())
}

/// Removes `/dev/shm/srpo_<domain>_*`, the shared memory of an iceoryx2 domain (see
/// `srpo_wire::leftovers::remove_domain_shm`). Call it only when no process of the domain runs.
pub fn remove_shm_leftovers(domain: &str) {
    if let Ok(config) = srpo_wire::iceoryx_config(Some(domain), None) {
        let _ = srpo_wire::leftovers::remove_domain_shm(&config);
    }
}

/// A child process that is stopped and reaped when dropped (servers get SIGTERM first so they
/// remove their resources; anything else SIGKILL), so no zombie keeps iceoryx2 from seeing it
/// dead.
#[derive(Debug)]
pub struct Proc {
    /// The child.
    pub child: Child,
    /// What it is, for messages.
    pub name: String,
}

impl Proc {
    /// Spawns `cmd` with stderr captured to `log`.
    pub fn spawn(name: &str, mut cmd: Command, log: &Path) -> Self {
        let err = std::fs::File::create(log).unwrap_or_else(|e| panic!("{e}"));
        cmd.stdout(Stdio::piped()).stderr(err);
        let child = cmd
            .spawn()
            .unwrap_or_else(|e| panic!("spawning {name}: {e}"));
        Proc {
            child,
            name: name.to_string(),
        }
    }

    /// Sends a signal (`-STOP`, `-CONT`, `-INT`, …) with kill(1); panics if it cannot.
    pub fn signal(&self, sig: &str) {
        let sent = send_signal(self.child.id(), sig)
            .unwrap_or_else(|e| panic!("kill {sig} {}: {e}", self.name));
        assert!(sent, "kill {sig} {}", self.name);
    }

    /// SIGKILL and reap.
    pub fn kill9(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// SIGTERM, then wait up to `timeout` for a clean exit; returns whether it exited 0.
    pub fn terminate(&mut self, timeout: Duration) -> bool {
        // (a child that has just exited cannot be signalled; the wait below sees it)
        let _ = send_signal(self.child.id(), "-TERM");
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if let Ok(Some(status)) = self.child.try_wait() {
                return status.success();
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        self.kill9();
        false
    }

    /// Waits for exit up to `timeout` (killing it after), returning stdout and success.
    pub fn finish(mut self, timeout: Duration) -> (bool, String) {
        let deadline = Instant::now() + timeout;
        loop {
            match self.child.try_wait() {
                Ok(Some(status)) => {
                    let mut out = String::new();
                    if let Some(mut s) = self.child.stdout.take() {
                        use std::io::Read;
                        let _ = s.read_to_string(&mut out);
                    }
                    return (status.success(), out);
                }
                Ok(None) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(20))
                }
                _ => {
                    self.kill9();
                    panic!("{} did not finish within {timeout:?}", self.name);
                }
            }
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            if self.name == "srpo-server" {
                self.terminate(Duration::from_secs(3));
            } else {
                self.kill9();
            }
        }
    }
}

/// Starts `srpo-server` on `models` in `env`, and waits until it answers status requests.
pub fn start_server(env: &IoxEnv, models: &Path, service: &str, wait: &str, log: &Path) -> Proc {
    start_server_with(env, models, service, wait, &[], log)
}

/// [`start_server`] with extra command-line arguments (e.g. `--policy idql`).
pub fn start_server_with(
    env: &IoxEnv,
    models: &Path,
    service: &str,
    wait: &str,
    extra: &[&str],
    log: &Path,
) -> Proc {
    let mut p = spawn_server(env, models, service, wait, extra, log);
    wait_for_server(env, service, &mut p, log);
    p
}

/// Starts `srpo-server` without waiting for it to come up.
pub fn spawn_server(
    env: &IoxEnv,
    models: &Path,
    service: &str,
    wait: &str,
    extra: &[&str],
    log: &Path,
) -> Proc {
    let mut cmd = Command::new(cargo_bin("srpo-server", "srpo-server"));
    cmd.arg("--models")
        .arg(models)
        .args(["--service", service, "--wait", wait, "--cleanup-ms", "100"])
        .args(extra)
        .args(env.args());
    Proc::spawn("srpo-server", cmd, log)
}

/// Waits (up to [`crate::HANG`]) until the server of `service` answers a status request;
/// panics with its log if it exits or never comes up.
pub fn wait_for_server(env: &IoxEnv, service: &str, p: &mut Proc, log: &Path) {
    let deadline = Instant::now() + crate::HANG;
    while Instant::now() < deadline {
        if let Ok(Some(status)) = p.child.try_wait() {
            panic!(
                "srpo-server exited early ({status}); log:\n{}",
                std::fs::read_to_string(log).unwrap_or_default()
            );
        }
        let opts = ClientOptions {
            connect_timeout: Duration::from_millis(200),
            ..env.client_options(WaitMode::Spin)
        };
        if let Ok(mut c) = PolicyClient::connect(service, &opts)
            && c.status().is_ok()
        {
            return;
        }
    }
    panic!(
        "srpo-server did not come up; log:\n{}",
        std::fs::read_to_string(log).unwrap_or_default()
    );
}
