//! The fault scenario: while good clients (which retry) check every answer, kill -9 client
//! processes at random points, kill -9 and restart the server, kill the trainer while it
//! writes versions into the watched directory, remove the directory and restore it, and count
//! what a killed server leaves in `/dev/shm`.

use std::process::Command;
use std::time::{Duration, Instant};

use serde::Serialize;
use srpo_client::PolicyClient;
use srpo_model_format::{ModelFile, default_file_name};
use srpo_tests::Rng;
use srpo_tests::procs::{Proc, cargo_bin, shm_files};

use crate::rig::{Good, Rig, between, time_until};

/// How many of each fault.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct FaultPlan {
    /// Client processes killed with SIGKILL.
    pub client_kills: u32,
    /// Server kill -9 + restart cycles.
    pub server_restarts: u32,
    /// Trainer runs killed with SIGKILL while writing versions.
    pub trainer_kills: u32,
    /// Model directory removals (each restored with a new version).
    pub dir_removals: u32,
}

/// The fault scenario's figures.
#[derive(Debug, Default, Serialize)]
pub struct FaultReport {
    /// Client processes killed.
    pub client_kills: u32,
    /// Of which killed before they printed that they connected (in process start-up or
    /// inside `connect`, iceoryx2's node and port creation).
    pub killed_before_connected: u32,
    /// Of which killed while sending requests.
    pub killed_after_connected: u32,
    /// The domain's iceoryx2 nodes that were not alive once the wait for the cleanup ended
    /// (`dead`, `inaccessible` or `undefined`, with their id): must be none.
    pub leftover_nodes: Vec<String>,
    /// Nodes whose files were left half removed (`srpo_wire::leftovers`: details or monitor
    /// missing, which no iceoryx2 cleanup finishes) once the wait ended: must be none.
    pub leftover_node_files: Vec<String>,
    /// The domain's unsized shared memory then (a dead-node cleanup would wait for it
    /// forever): must be none.
    pub leftover_unsized: Vec<String>,
    /// Time from the last kill until nothing of the above was left, ms.
    pub leftover_cleanup_ms: f64,
    /// Clients still registered after the server's dead-node cleanup (only the living: the
    /// good clients and the observer); must equal `clients_alive`.
    pub clients_registered_after: u64,
    /// Living clients at that point.
    pub clients_alive: u64,
    /// Time until the dead clients were cleaned up, ms.
    pub client_cleanup_ms: f64,
    /// Server restarts.
    pub server_restarts: u32,
    /// Restart (new process spawned) to the first status answer a client polling with a 5 ms
    /// timeout gets, ms, each restart.
    pub recovery_ms: Vec<f64>,
    /// Their maximum, ms (target ≤ 1000).
    pub max_recovery_ms: f64,
    /// Their median, ms.
    pub median_recovery_ms: f64,
    /// `/dev/shm` files of the domain while serving, before any kill.
    pub shm_files_start: usize,
    /// … after each restart (must not grow with the number of kills).
    pub shm_files_after_restart: Vec<usize>,
    /// Trainer runs killed.
    pub trainer_kills: u32,
    /// Model versions the killed trainers got written (all valid).
    pub trainer_versions: u64,
    /// Visible model files that failed to parse after a trainer kill: must be 0.
    pub broken_visible_files: u64,
    /// Hidden temp files a killed trainer left (never candidates; listed for the operator).
    pub temp_leftovers: u64,
    /// Files the server rejected during the scenario (a torn file would show here): must be 0.
    pub server_rejected_files: u64,
    /// Whether the newest version in the directory was served after the trainer kills.
    pub newest_served_after_trainer_kills: bool,
    /// Directory removals.
    pub dir_removals: u32,
    /// Whether the server kept answering with the directory gone.
    pub served_while_dir_gone: bool,
    /// Restore (new version written) to the server serving it, ms, each removal.
    pub restore_to_serving_ms: Vec<f64>,
    /// The good clients' results (they retry through server restarts).
    pub good: Vec<Good>,
    /// Good requests that were never answered: must be 0.
    pub lost: u64,
    /// Whether the scenario passed.
    pub pass: bool,
}

/// What the dead-node cleanup should have left of the domain: none of any.
#[derive(Debug, Default)]
struct Leftovers {
    /// Nodes not alive, as `state id`.
    nodes: Vec<String>,
    /// Half-removed nodes' files.
    node_files: Vec<String>,
    /// Unsized shared memory.
    unsized_shm: Vec<String>,
}

impl Leftovers {
    fn of(rig: &Rig) -> Self {
        use iceoryx2::node::NodeView;
        use iceoryx2::prelude::*;
        use srpo_wire::leftovers::{NodeFiles, nodes, unsized_segments};
        let Ok(config) = srpo_wire::iceoryx_config(Some(&rig.env.domain), Some(rig.env.root()))
        else {
            return Leftovers {
                nodes: vec!["no iceoryx2 config for the domain".into()],
                ..Leftovers::default()
            };
        };
        let mut listed_nodes = Vec::new();
        let listed = Node::<ipc::Service>::list(&config, |state| {
            match state {
                NodeState::Alive(_) => {}
                NodeState::Dead(v) => listed_nodes.push(format!("dead {}", v.id())),
                NodeState::Inaccessible(id) => listed_nodes.push(format!("inaccessible {id}")),
                NodeState::Undefined(id) => listed_nodes.push(format!("undefined {id}")),
            }
            CallbackProgression::Continue
        });
        if let Err(e) = listed {
            listed_nodes.push(format!("listing failed: {e:?}"));
        }
        let node_files = match nodes(&config) {
            Ok(n) => n
                .into_iter()
                .filter(NodeFiles::incomplete)
                .map(|n| format!("{} details={} monitor={}", n.id, n.details, n.monitor))
                .collect(),
            Err(e) => vec![format!("node directory unreadable: {e}")],
        };
        let unsized_shm = match unsized_segments(&config) {
            Ok(s) => s
                .into_iter()
                .map(|s| s.path.display().to_string())
                .collect(),
            Err(e) => vec![format!("/dev/shm unreadable: {e}")],
        };
        Leftovers {
            nodes: listed_nodes,
            node_files,
            unsized_shm,
        }
    }

    fn is_empty(&self) -> bool {
        self.nodes.is_empty() && self.node_files.is_empty() && self.unsized_shm.is_empty()
    }
}

/// The least count of the domain's files in /dev/shm over [`SHM_LOOK`], and on while it is
/// above `first` (the count after the first restart), up to [`SHM_SETTLE`]. A client that has
/// not yet let go of its connection to the killed server holds that connection's two files for
/// a moment (two more files right after a restart, gone 100 ms later); a leak holds them for
/// good and shows as a least count above `first`.
fn settled_shm_files(domain: &str, first: Option<usize>) -> usize {
    let start = Instant::now();
    let mut least = shm_files(domain);
    while start.elapsed() < SHM_LOOK
        || (first.is_some_and(|f| least > f) && start.elapsed() < SHM_SETTLE)
    {
        std::thread::sleep(Duration::from_millis(20));
        least = least.min(shm_files(domain));
    }
    least
}

/// How long [`settled_shm_files`] always looks.
const SHM_LOOK: Duration = Duration::from_millis(300);
/// How long it waits for transient files to go (that long only when they do not).
const SHM_SETTLE: Duration = Duration::from_secs(3);

fn status_version(c: &mut PolicyClient) -> Option<u64> {
    c.status().ok().map(|s| s.model_version)
}

/// `srpo-train` on the built-in pendulum data into the model directory, one thread.
fn train(rig: &Rig, extra: &[&str]) -> Command {
    let mut cmd = Command::new(cargo_bin("srpo-train", "srpo-train"));
    cmd.args([
        "--builtin",
        "pendulum-medium",
        "--preset",
        "tiny",
        "--no-progress",
    ])
    .arg("--out")
    .arg(&rig.models)
    .args(["--threads", "1"])
    .args(extra);
    cmd
}

/// Visible files that do not parse, and hidden temp files, in the model directory.
fn scan(rig: &Rig) -> (u64, u64) {
    let (mut broken, mut temps) = (0, 0);
    for e in std::fs::read_dir(&rig.models)
        .into_iter()
        .flatten()
        .flatten()
    {
        let name = e.file_name().to_string_lossy().to_string();
        if name.ends_with(".tmp") {
            temps += 1;
        } else if name.ends_with(".safetensors") && ModelFile::read(e.path()).is_err() {
            eprintln!("broken visible file {name}");
            broken += 1;
        }
    }
    (broken, temps)
}

fn newest_version(rig: &Rig) -> Option<(u64, std::path::PathBuf)> {
    std::fs::read_dir(&rig.models)
        .ok()?
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().ends_with(".safetensors"))
        .filter_map(|e| {
            ModelFile::read(e.path())
                .ok()
                .map(|m| (m.info.model_version, e.path()))
        })
        .max_by_key(|(v, _)| *v)
}

/// Runs the plan; `seed` fixes the random kill points.
pub fn run(rig: &Rig, plan: FaultPlan, seed: u64) -> Result<FaultReport, String> {
    let mut rng = Rng(seed);
    let mut r = FaultReport::default();
    eprintln!("faults: training a tiny pendulum model to serve");
    let status = train(
        rig,
        &[
            "--behavior-steps",
            "300",
            "--critic-steps",
            "300",
            "--policy-steps",
            "50",
            "--save-every",
            "50",
        ],
    )
    .stderr(std::fs::File::create(rig.logs.join("train-initial.log")).map_err(|e| e.to_string())?)
    .stdout(std::process::Stdio::null())
    .status()
    .map_err(|e| format!("srpo-train: {e}"))?;
    if !status.success() {
        return Err(format!(
            "the initial srpo-train run failed; see {}",
            rig.logs.display()
        ));
    }
    let mut server = rig.server("server-0.log");
    let good = vec![
        rig.good_client("good-spin", 1, "spin", true),
        rig.good_client("good-block", 2, "block", true),
    ];
    let mut observer = rig.observer()?;
    std::thread::sleep(Duration::from_millis(300));
    r.shm_files_start = shm_files(&rig.env.domain);

    eprintln!("faults: {} client kills", plan.client_kills);
    // every other kill early: in process start-up and connect (node, port and doorbell
    // creation), where a kill leaves half-made resources if any instant does. How long that
    // takes depends on the machine (a few ms here since clients stopped cleaning the domain
    // first), so the early window follows it: it shrinks after an early kill that came too
    // late and grows after one that came before `connected`, and settles near twice the time
    // to connect, where about half the early kills land inside it
    let mut early = Duration::from_millis(40);
    for i in 0..plan.client_kills {
        let id = 1000 + u64::from(i);
        let mut doomed = rig.doomed_client(id);
        let latest = if i % 2 == 0 {
            early
        } else {
            Duration::from_millis(400)
        };
        std::thread::sleep(between(&mut rng, Duration::ZERO, latest));
        doomed.kill9();
        r.client_kills += 1;
        let log = std::fs::read_to_string(rig.doomed_log(id)).unwrap_or_default();
        let connected = log.contains("check_client: connected");
        if connected {
            r.killed_after_connected += 1;
        } else {
            r.killed_before_connected += 1;
        }
        if i % 2 == 0 {
            early = if connected {
                (early * 4 / 5).max(Duration::from_millis(1))
            } else {
                (early * 5 / 4).min(Duration::from_millis(400))
            };
        }
    }
    let mut prober = rig.observer_with_timeout(Duration::from_millis(5))?;
    let alive = 4; // two good clients, the observer and the prober
    let cleaned = time_until(srpo_tests::HANG, || {
        observer.status().is_ok_and(|s| s.clients == alive)
    });
    r.clients_alive = alive;
    r.clients_registered_after = observer.status().map(|s| s.clients).unwrap_or(u64::MAX);
    r.client_cleanup_ms = cleaned.map_or(f64::INFINITY, |d| d.as_secs_f64() * 1e3);
    // the half-removed nodes go one cleanup after they are first seen (docs/RELIABILITY.md)
    let settled = time_until(srpo_tests::HANG, || Leftovers::of(rig).is_empty());
    let left = Leftovers::of(rig);
    (r.leftover_nodes, r.leftover_node_files, r.leftover_unsized) =
        (left.nodes, left.node_files, left.unsized_shm);
    r.leftover_cleanup_ms = settled.map_or(f64::INFINITY, |d| {
        (d + cleaned.unwrap_or_default()).as_secs_f64() * 1e3
    });

    eprintln!("faults: {} server restarts", plan.server_restarts);
    for i in 0..plan.server_restarts {
        std::thread::sleep(between(
            &mut rng,
            Duration::from_millis(200),
            Duration::from_millis(700),
        ));
        server.kill9();
        let spawned = Instant::now();
        server = rig.spawn_server(&format!("server-{}.log", i + 1));
        let up = time_until(srpo_tests::HANG, || prober.status().is_ok());
        let ms = up.map_or(f64::INFINITY, |_| spawned.elapsed().as_secs_f64() * 1e3);
        r.recovery_ms.push(ms);
        r.shm_files_after_restart.push(settled_shm_files(
            &rig.env.domain,
            r.shm_files_after_restart.first().copied(),
        ));
        r.server_restarts += 1;
    }
    let mut sorted = r.recovery_ms.clone();
    sorted.sort_by(f64::total_cmp);
    r.max_recovery_ms = sorted.last().copied().unwrap_or(0.0);
    r.median_recovery_ms = sorted.get(sorted.len() / 2).copied().unwrap_or(0.0);

    eprintln!("faults: {} trainer kills", plan.trainer_kills);
    let before = newest_version(rig).map_or(0, |(v, _)| v);
    for i in 0..plan.trainer_kills {
        let cmd = train(
            rig,
            &[
                "--stage",
                "policy",
                "--policy-steps",
                "1000000",
                "--save-every",
                "20",
            ],
        );
        let mut p = Proc::spawn("srpo-train", cmd, &rig.logs.join(format!("train-{i}.log")));
        std::thread::sleep(between(
            &mut rng,
            Duration::from_millis(300),
            Duration::from_millis(1500),
        ));
        p.kill9();
        let (broken, temps) = scan(rig);
        r.broken_visible_files += broken;
        r.temp_leftovers = temps;
        r.trainer_kills += 1;
    }
    let newest = newest_version(rig);
    r.trainer_versions = newest.as_ref().map_or(0, |(v, _)| v.saturating_sub(before));
    r.newest_served_after_trainer_kills = newest.as_ref().is_some_and(|(v, _)| {
        time_until(srpo_tests::HANG, || {
            status_version(&mut observer) == Some(*v)
        })
        .is_some()
    });

    eprintln!("faults: {} model directory removals", plan.dir_removals);
    for _ in 0..plan.dir_removals {
        let Some((v, path)) = newest_version(rig) else {
            return Err("no model left to restore".into());
        };
        let mut keep = ModelFile::read(&path).map_err(|e| e.to_string())?;
        std::fs::remove_dir_all(&rig.models)
            .map_err(|e| format!("removing the model directory: {e}"))?;
        std::thread::sleep(Duration::from_millis(1200));
        r.served_while_dir_gone = status_version(&mut observer) == Some(v);
        std::fs::create_dir(&rig.models).map_err(|e| e.to_string())?;
        // the restored directory gets the last model back as a new version
        keep.info.model_version = v + 1;
        let written = Instant::now();
        keep.write_atomic(rig.models.join(default_file_name(v + 1)))
            .map_err(|e| e.to_string())?;
        let served = time_until(srpo_tests::HANG, || {
            status_version(&mut observer) == Some(v + 1)
        });
        r.restore_to_serving_ms
            .push(served.map_or(f64::INFINITY, |_| written.elapsed().as_secs_f64() * 1e3));
        r.dir_removals += 1;
    }
    r.server_rejected_files = observer
        .status()
        .map(|s| s.rejected_files)
        .unwrap_or(u64::MAX);
    drop((observer, prober));
    r.good = rig.finish_good(good);
    r.lost = r.good.iter().filter(|g| !g.exit_ok).count() as u64;
    let alive =
        matches!(server.child.try_wait(), Ok(None)) && server.terminate(Duration::from_secs(10));
    r.pass = alive
        && r.lost == 0
        && r.good.iter().all(|g| g.wrong == 0 && g.ok > 0)
        && r.clients_registered_after == r.clients_alive
        && r.leftover_nodes.is_empty()
        && r.leftover_node_files.is_empty()
        && r.leftover_unsized.is_empty()
        && r.recovery_ms.iter().all(|m| m.is_finite())
        && r.broken_visible_files == 0
        && r.server_rejected_files == 0
        && (plan.trainer_kills == 0 || r.newest_served_after_trainer_kills)
        && (plan.dir_removals == 0 || r.served_while_dir_gone)
        && r.restore_to_serving_ms.iter().all(|m| m.is_finite());
    Ok(r)
}
