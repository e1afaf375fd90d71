//! What the benchmark binaries share: finding the workspace's other binaries, child servers
//! started and stopped, latency histograms, and Pendulum episodes through a server.
#![forbid(unsafe_code)]

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Result, anyhow, bail};
use hdrhistogram::Histogram;
use srpo_client::PolicyClient;
use srpo_tests::procs::{is_running, send_signal};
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

/// `given` (`--server-bin`), or the `srpo-server` next to this binary.
pub fn server_bin(given: Option<&Path>) -> Result<PathBuf> {
    sibling_bin(given, "srpo-server", "srpo-server", "--server-bin")
}

/// The children alive now, so that a signal to this process reaches them too.
static CHILDREN: Mutex<Vec<u32>> = Mutex::new(Vec::new());

/// Set once a signal has started [`stop_children_on_signal`]'s handler.
static STOPPING: AtomicBool = AtomicBool::new(false);

/// What [`stop_children_on_signal`]'s handler removes before it exits: temporary directories
/// and iceoryx2 domains (their `/dev/shm` files), which the exit skips the destructors of.
static ON_SIGNAL_EXIT: Mutex<Vec<(PathBuf, String)>> = Mutex::new(Vec::new());

/// How long a stopping binary waits for its children's own clean exits (a trainer's snapshot).
const CHILDREN_GRACE: Duration = Duration::from_secs(30);

fn children() -> std::sync::MutexGuard<'static, Vec<u32>> {
    // a panic while holding the lock leaves a plain list of pids, still valid
    CHILDREN
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Starts `cmd` in its own process group, registered for [`stop_children_on_signal`]. The
/// group keeps a terminal's Ctrl-C from reaching the child besides the one signal we forward.
fn launch(cmd: &mut Command) -> std::io::Result<Child> {
    let child = cmd.process_group(0).spawn()?;
    children().push(child.id());
    Ok(child)
}

fn forget(pid: u32) {
    children().retain(|&p| p != pid);
}

/// Spawns a child server: no stdin or stdout, its log on our stderr.
pub fn spawn(mut cmd: Command) -> Result<Child> {
    Ok(launch(
        cmd.stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::inherit()),
    )?)
}

/// Runs `cmd` to its end like [`Command::output`] (stdout captured, stderr ours, no stdin),
/// registered for [`stop_children_on_signal`] meanwhile.
pub fn output(mut cmd: Command) -> std::io::Result<Output> {
    let child = launch(
        cmd.stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit()),
    )?;
    let pid = child.id();
    let out = child.wait_with_output();
    forget(pid);
    out
}

/// SIGTERM, up to 3 s for a clean exit, then SIGKILL; always reaped.
pub fn stop(mut child: Child) {
    signal_term(child.id());
    let deadline = Instant::now() + Duration::from_secs(3);
    while !matches!(child.try_wait(), Ok(Some(_))) {
        if Instant::now() >= deadline {
            let _ = child.kill();
            let _ = child.wait();
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    forget(child.id());
}

/// SIGTERM; a process already gone is not an error.
fn signal_term(pid: u32) {
    let _ = send_signal(pid, "-TERM");
}

/// On SIGINT, SIGTERM or SIGHUP: SIGTERM to every child started through this module, up to
/// 30 s (`CHILDREN_GRACE`) for them to finish (a trainer writes its snapshot), then exit 130.
/// Without it a signalled benchmark would leave its servers and trainers running. `hint` ends
/// the message it prints (what the user can do next, or "").
pub fn stop_children_on_signal(me: &'static str, hint: &'static str) -> Result<()> {
    ctrlc::set_handler(move || {
        STOPPING.store(true, Ordering::SeqCst);
        let pids = children().clone();
        eprintln!(
            "\n{me}: stopping; {} child process(es) first{hint}",
            pids.len()
        );
        pids.iter().copied().for_each(signal_term);
        let deadline = Instant::now() + CHILDREN_GRACE;
        while pids.iter().any(|&p| is_running(p)) && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(20));
        }
        let leftovers = ON_SIGNAL_EXIT
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        for (dir, domain) in leftovers.iter() {
            let _ = std::fs::remove_dir_all(dir);
            srpo_tests::procs::remove_shm_leftovers(domain);
        }
        std::process::exit(130);
    })
    .map_err(|e| anyhow!("installing the signal handler: {e}"))
}

/// Has [`stop_children_on_signal`]'s handler remove `dir` (a temporary directory, which the
/// exit would leave) and the `/dev/shm` files of the iceoryx2 domain `domain` before it exits,
/// once the children are gone.
pub fn remove_on_signal_exit(dir: &Path, domain: &str) {
    ON_SIGNAL_EXIT
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .push((dir.to_path_buf(), domain.to_string()));
}

/// Blocks for good once a signal is stopping this process: the handler of
/// [`stop_children_on_signal`] ends it (exit 130) when the children are gone, so an error that
/// their exit caused is not reported as a failure of its own.
pub fn wait_if_stopping() {
    while STOPPING.load(Ordering::SeqCst) {
        std::thread::park();
    }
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
