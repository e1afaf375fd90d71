use std::process::Command;
use std::time::{Duration, Instant};

use srpo_tests::HANG;
use srpo_tests::procs::{Proc, c_example, cargo_bin, is_running};

#[test]
fn srpo_bench_reports_every_policy_kind_in_markdown_json_and_png() {
    let bench = cargo_bin("srpo-benches", "srpo-bench");
    let server = cargo_bin("srpo-server", "srpo-server");
    let out = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let json = out.path().join("rows.json");
    // a smoke run of the real command: tiny counts, every kind, one transport size; the time
    // budget is far above the ~80 s this takes alone in a debug build, because a budget that
    // runs out drops the last rows (stream, batches), and CI runs other tests beside this one
    let run = Command::new(&bench)
        .args([
            "--n",
            "200",
            "--n-sampler",
            "2",
            "--rounds",
            "1",
            "--sizes",
            "17",
        ])
        .args(["--no-progress", "--max-seconds", "1200"])
        .arg("--server-bin")
        .arg(&server)
        // the C++ client's rows: scripts/test.sh builds it before the tests
        .arg("--cpp-client")
        .arg(c_example("cpp-controller"))
        .arg("--out")
        .arg(out.path())
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap_or_else(|e| panic!("running srpo-bench: {e}"));
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "srpo-bench failed:\n{stderr}");
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(stdout.contains("| policy | path | transport"), "{stdout}");
    assert!(stdout.contains("SRPO is faster than"), "{stdout}");
    let text = std::fs::read_to_string(&json).unwrap_or_else(|e| panic!("{e}"));
    let rows: Vec<serde_json::Value> =
        serde_json::from_str(&text).unwrap_or_else(|e| panic!("{e}"));
    for policy in ["srpo", "idql", "sfbc", "dql", "echo"] {
        for path in ["forward", "end_to_end"] {
            if policy == "echo" && path == "forward" {
                continue;
            }
            let row = rows
                .iter()
                .find(|r| r["policy"] == policy && r["path"] == path)
                .unwrap_or_else(|| panic!("no {policy} {path} row in {text}"));
            assert!(row["p50_us"].as_f64().is_some_and(|v| v > 0.0), "{row}");
            assert!(row["p99_us"].as_f64() >= row["p50_us"].as_f64(), "{row}");
            assert!(row["n"].as_u64().is_some_and(|n| n > 0), "{row}");
            assert!(row["transport"].is_string(), "{row}");
        }
    }
    // the stream path, the C++ client, and the batched rows with their cost per observation
    assert!(
        stdout.contains("| SRPO end to end | Rust client p50 µs | C++ client p50 µs"),
        "{stdout}"
    );
    for transport in [
        "iceoryx2 stream spin",
        "iceoryx2 stream block",
        "C++ client, iceoryx2 spin",
        "C++ client, iceoryx2 block",
    ] {
        assert!(
            rows.iter().any(|r| r["transport"]
                .as_str()
                .is_some_and(|t| t.starts_with(transport))),
            "no {transport} row in {text}"
        );
    }
    for k in [8u64, 64] {
        let batched: Vec<_> = rows.iter().filter(|r| r["batch"] == k).collect();
        // K = 64 adds the split rows: in-process on 2 threads, the server on 1 and on 2
        let split = batched.iter().filter(|r| r["threads"] == 2).count();
        let want = if k >= 16 { (6, 2) } else { (3, 0) };
        assert_eq!((batched.len(), split), want, "batch {k}: {text}");
        for r in batched {
            let per = r["p50_us_per_obs"].as_f64().unwrap_or(0.0);
            let whole = r["p50_us"].as_f64().unwrap_or(0.0);
            assert!(
                (per * k as f64 - whole).abs() < 1e-6 * whole.max(1.0),
                "{r}"
            );
        }
    }
    assert!(stdout.contains("SRPO batched"), "{stdout}");
    assert_eq!(
        std::fs::read_to_string(out.path().join("report.json"))
            .ok()
            .as_deref(),
        Some(text.as_str())
    );
    assert!(out.path().join("report.md").exists());
    for png in ["latency_cdf.png", "p50_by_policy.png"] {
        let bytes = std::fs::read(out.path().join(png)).unwrap_or_else(|e| panic!("{png}: {e}"));
        assert!(bytes.starts_with(b"\x89PNG"), "{png}");
    }
}

/// `--clients`: every client a fixed-rate loop, its ticks staggered or aligned; each row holds
/// every client's requests.
#[test]
fn srpo_bench_runs_several_fixed_rate_clients_staggered_and_aligned() {
    let bench = cargo_bin("srpo-benches", "srpo-bench");
    let server = cargo_bin("srpo-server", "srpo-server");
    let out = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let json = out.path().join("rows.json");
    let (clients, n) = (3u64, 40u64);
    let run = Command::new(&bench)
        .args(["--policies", "srpo", "--batches", "", "--sizes", ""])
        .args(["--n", &n.to_string(), "--rounds", "1", "--gap-us", "2000"])
        .args(["--clients", &clients.to_string()])
        .args(["--no-progress", "--max-seconds", "1200"])
        .arg("--server-bin")
        .arg(&server)
        .arg("--out")
        .arg(out.path())
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap_or_else(|e| panic!("running srpo-bench: {e}"));
    assert!(
        run.status.success(),
        "srpo-bench failed:\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let text = std::fs::read_to_string(&json).unwrap_or_else(|e| panic!("{e}"));
    let rows: Vec<serde_json::Value> =
        serde_json::from_str(&text).unwrap_or_else(|e| panic!("{e}"));
    for ticks in ["ticks staggered", "ticks aligned"] {
        let label = format!("doorbell wake-ups, no spin, {clients} clients, {ticks}");
        let row = rows
            .iter()
            .find(|r| r["transport"].as_str().is_some_and(|t| t.ends_with(&label)))
            .unwrap_or_else(|| panic!("no `{label}` row in {text}"));
        assert_eq!(row["clients"], clients, "{row}");
        assert_eq!(row["n"], clients * n, "{row}");
    }
    let single = rows
        .iter()
        .find(|r| {
            r["transport"]
                .as_str()
                .is_some_and(|t| t.ends_with("doorbell wake-ups, no spin"))
        })
        .unwrap_or_else(|| panic!("no single-client doorbell row in {text}"));
    assert_eq!(single["n"], n, "{single}");
}

/// srpo-quality on the built-in Pendulum data at a test's size: the shared stages trained once
/// and loaded by every policy run, every objective and seed evaluated through a real server
/// next to a sampler, the report in three forms; a second invocation redoes nothing.
#[test]
fn srpo_quality_trains_every_objective_on_shared_stages_and_resumes_without_redoing_work() {
    let out = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let quality = || {
        Command::new(cargo_bin("srpo-benches", "srpo-quality"))
            .args(["--builtin", "pendulum-medium", "--preset", "tiny"])
            .args(["--seeds", "2", "--samplers", "idql", "--episodes", "2"])
            .arg("--train-bin")
            .arg(cargo_bin("srpo-train", "srpo-train"))
            .arg("--server-bin")
            .arg(cargo_bin("srpo-server", "srpo-server"))
            .args(["--no-progress", "--sampler-threads", "1", "--out"])
            .arg(out.path())
            .args(["--", "--behavior-steps", "60", "--critic-steps", "60"])
            .args(["--policy-steps", "60"])
            .output()
            .unwrap_or_else(|e| panic!("running srpo-quality: {e}"))
    };
    let first = quality();
    let stderr = String::from_utf8_lossy(&first.stderr);
    assert!(first.status.success(), "srpo-quality failed:\n{stderr}");
    let stdout = String::from_utf8_lossy(&first.stdout);
    assert!(stdout.contains("| policy | seeds | return |"), "{stdout}");
    let text =
        std::fs::read_to_string(out.path().join("report.json")).unwrap_or_else(|e| panic!("{e}"));
    let rows: Vec<serde_json::Value> =
        serde_json::from_str(&text).unwrap_or_else(|e| panic!("{e}"));
    let mut seen: Vec<(String, u64)> = rows
        .iter()
        .map(|r| {
            assert_eq!(r["dataset"], "pendulum-medium", "{r}");
            // Pendulum returns lie in [−16.3, 0] per step over 200 steps
            let ret = r["return_mean"].as_f64().unwrap_or(f64::NAN);
            assert!((-3300.0..=0.0).contains(&ret), "{r}");
            assert!(r["return_std"].as_f64().is_some_and(|s| s >= 0.0), "{r}");
            assert!(r["normalized_score"].is_null(), "no D4RL reference: {r}");
            assert!(r["train_s"].as_f64().is_some_and(|t| t > 0.0), "{r}");
            let round_trip = r["latency_p50_us"].as_f64().unwrap_or(f64::NAN);
            assert!(round_trip > 0.0, "{r}");
            // the server's own time per request lies inside each round trip
            let server = r["server_p50_us"].as_f64().unwrap_or(f64::NAN);
            assert!(server > 0.0 && server <= round_trip, "{r}");
            let policy = r["policy"].as_str().unwrap_or_default().to_owned();
            // SRPO's β from the data's coverage, at most the rule's cap, as its model file
            // records it
            let beta = r["beta"].as_f64();
            if policy == "srpo" {
                let cap = f64::from(srpo_train::config::COVERAGE_BETA_MAX);
                assert!(beta.is_some_and(|b| b > 0.0 && b <= cap), "{r}");
            } else {
                assert!(r["beta"].is_null(), "{r}");
            }
            (policy, r["seed"].as_u64().unwrap_or(u64::MAX))
        })
        .collect();
    seen.sort();
    let want: Vec<(String, u64)> = [("awr", 0), ("awr", 1), ("bc", 0), ("bc", 1), ("idql", 0)]
        .into_iter()
        .chain([("srpo", 0), ("srpo", 1)])
        .map(|(p, s)| (p.to_owned(), s))
        .collect();
    assert_eq!(seen, want, "{text}");
    // every policy run loaded the shared stages instead of training its own
    for run in ["srpo-seed0", "bc-seed1", "awr-seed0"] {
        let record = out.path().join("runs").join(run).join("train.json");
        let report: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(&record).unwrap_or_else(|e| panic!("{e}")),
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let sources: Vec<&str> = report["stages"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|s| s["source"].as_str())
            .collect();
        assert!(
            sources.len() == 3
                && sources[0].starts_with("loaded")
                && sources[0].contains("shared")
                && sources[1].starts_with("loaded")
                && sources[2] == "trained",
            "{run}: {sources:?}"
        );
    }
    let md = std::fs::read_to_string(out.path().join("report.md")).unwrap_or_default();
    assert!(
        md.contains("| idql | 1 |")
            && md.contains("(shared)")
            && md.contains("Server time per request against SRPO's: ")
            && md.contains(" idql ")
            && md.contains("SRPO's β, as its model files record it"),
        "{md}"
    );
    let png = std::fs::read(out.path().join("quality.png")).unwrap_or_else(|e| panic!("{e}"));
    assert!(png.starts_with(b"\x89PNG"));

    let second = quality();
    let stderr = String::from_utf8_lossy(&second.stderr);
    assert!(second.status.success(), "the second run failed:\n{stderr}");
    assert!(
        !stderr.contains("srpo-train:"),
        "it trained again:\n{stderr}"
    );
    assert_eq!(stderr.matches("done before").count(), 2 + 6, "{stderr}");
    assert_eq!(
        stderr.matches("evaluated before").count(),
        6 + 1,
        "{stderr}"
    );
    let again = std::fs::read_to_string(out.path().join("report.json")).unwrap_or_default();
    assert_eq!(again, text, "the same figures");
}

/// The pids of `pid`'s children whose command name is `comm`.
fn children_named(pid: u32, comm: &str) -> Vec<u32> {
    let list =
        std::fs::read_to_string(format!("/proc/{pid}/task/{pid}/children")).unwrap_or_default();
    list.split_whitespace()
        .filter_map(|c| c.parse().ok())
        .filter(|c| {
            std::fs::read_to_string(format!("/proc/{c}/comm")).is_ok_and(|n| n.trim() == comm)
        })
        .collect()
}

/// Whether `pid` has a handler installed for SIGTERM (bit 15 − 1 of SigCgt in /proc's status).
fn catches_sigterm(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/status")).is_ok_and(|s| {
        s.lines()
            .find_map(|l| l.strip_prefix("SigCgt:"))
            .and_then(|mask| u64::from_str_radix(mask.trim(), 16).ok())
            .is_some_and(|mask| mask & (1 << 14) != 0)
    })
}

/// SIGTERM to srpo-quality stops the trainer it started too, which writes its snapshot, and
/// exits 130: nothing keeps running, and the same command continues from the snapshot.
#[test]
fn srpo_quality_stops_its_trainer_on_sigterm_and_keeps_the_snapshot() {
    let out = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let log = out.path().join("quality.log");
    // its temporary directories, which must go with it
    let tmp = out.path().join("tmp");
    std::fs::create_dir(&tmp).unwrap_or_else(|e| panic!("{e}"));
    let mut cmd = Command::new(cargo_bin("srpo-benches", "srpo-quality"));
    cmd.env("TMPDIR", &tmp)
        .args(["--builtin", "pendulum-medium", "--preset", "tiny"])
        .args(["--seeds", "1", "--objectives", "srpo", "--samplers", ""])
        .arg("--train-bin")
        .arg(cargo_bin("srpo-train", "srpo-train"))
        .args(["--no-progress", "--out"])
        .arg(out.path().join("q"))
        // a behaviour stage that would run for hours: only the signal ends it
        .args(["--", "--behavior-steps", "100000000"]);
    let mut quality = Proc::spawn("srpo-quality", cmd, &log);
    let pid = quality.child.id();
    let deadline = Instant::now() + HANG;
    // signalled before its handler is installed, a trainer would die without its snapshot
    let trainer = loop {
        if let Some(&t) = children_named(pid, "srpo-train")
            .iter()
            .find(|&&t| catches_sigterm(t))
        {
            break t;
        }
        assert!(
            quality.child.try_wait().ok().flatten().is_none(),
            "srpo-quality ended early:\n{}",
            std::fs::read_to_string(&log).unwrap_or_default()
        );
        assert!(Instant::now() < deadline, "srpo-train never started");
        std::thread::sleep(Duration::from_millis(20));
    };
    quality.signal("-TERM");
    let status = loop {
        if let Some(s) = quality.child.try_wait().unwrap_or_else(|e| panic!("{e}")) {
            break s;
        }
        assert!(Instant::now() < deadline, "srpo-quality did not stop");
        std::thread::sleep(Duration::from_millis(20));
    };
    let stderr = std::fs::read_to_string(&log).unwrap_or_default();
    assert_eq!(status.code(), Some(130), "{stderr}");
    assert!(
        stderr.contains("srpo-quality: stopping") && stderr.contains("interrupted"),
        "{stderr}"
    );
    // the orphaned zombie is reaped by init a moment later; a live trainer would stay
    while is_running(trainer) {
        assert!(Instant::now() < deadline, "srpo-train {trainer} still runs");
        std::thread::sleep(Duration::from_millis(20));
    }
    let snapshot = out
        .path()
        .join("q/shared/stages/behavior.resume.safetensors");
    assert!(
        snapshot.exists(),
        "no snapshot at {}:\n{stderr}",
        snapshot.display()
    );
    let left: Vec<_> = std::fs::read_dir(&tmp)
        .unwrap_or_else(|e| panic!("{e}"))
        .flatten()
        .map(|e| e.path())
        .collect();
    assert!(left.is_empty(), "left in TMPDIR: {left:?}");
}

#[test]
fn srpo_wakeups_times_every_kind_and_leaves_no_files_behind() {
    let bin = cargo_bin("srpo-benches", "srpo-wakeups");
    let child = Command::new(&bin)
        .args(["--n", "50", "--rounds", "2", "--gap-us", "200"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("running srpo-wakeups: {e}"));
    // its events and sockets are named after its pid
    let tag = format!("wk{}r", child.id());
    let run = child
        .wait_with_output()
        .unwrap_or_else(|e| panic!("srpo-wakeups: {e}"));
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "srpo-wakeups failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    for kind in ["doorbell", "iox-event", "iox-semaphore", "semaphore", "uds"] {
        let row = stdout
            .lines()
            .find(|l| l.starts_with(&format!("| {kind} |")))
            .unwrap_or_else(|| panic!("no {kind} row in\n{stdout}"));
        let cells: Vec<f64> = row
            .split('|')
            .skip(2)
            .take(4)
            .map(|c| c.trim().parse().unwrap_or(f64::NAN))
            .collect();
        let [p50, p90, p99, cpu] = cells[..] else {
            panic!("{row}")
        };
        assert!(p50 > 0.0 && p90 >= p50 && p99 >= p90 && cpu >= 0.0, "{row}");
    }
    let left: Vec<String> = ["/tmp", "/dev/shm"]
        .iter()
        .filter_map(|d| std::fs::read_dir(d).ok())
        .flatten()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(&tag))
        .collect();
    assert!(left.is_empty(), "srpo-wakeups left {left:?}");
}

/// srpo-kernels gives every GEMM shape on every path of this CPU a rate and both shares (of
/// the best peak, and of the peak measured beside each repetition), on two threads both as one
/// split product and as the behaviour step's two halves.
#[test]
fn srpo_kernels_reports_each_gemm_against_the_peak_and_the_peak_beside_it() {
    let run = Command::new(cargo_bin("srpo-benches", "srpo-kernels"))
        .args([
            "--sections",
            "peak,gemm",
            "--threads",
            "1,2",
            "--batches",
            "64",
        ])
        .args(["--reps", "2", "--json"])
        .output()
        .unwrap_or_else(|e| panic!("running srpo-kernels: {e}"));
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "srpo-kernels failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let rows: Vec<serde_json::Value> = stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect();
    let gemms: Vec<_> = rows.iter().filter(|r| r["section"] == "gemm").collect();
    // four shapes, each on every path (ours beside matrixmultiply on AVX-512 machines)
    let mut paths: Vec<&str> = gemms.iter().filter_map(|r| r["path"].as_str()).collect();
    paths.sort_unstable();
    paths.dedup();
    assert!(!paths.is_empty(), "{stdout}");
    let count = |threads: u64, split: &str| {
        gemms
            .iter()
            .filter(|r| r["threads"] == threads && r["split"] == split)
            .count()
    };
    assert_eq!(count(1, "product"), 4 * paths.len(), "{stdout}");
    assert_eq!(count(1, "halves"), 0, "{stdout}");
    assert_eq!(count(2, "product"), 4 * paths.len(), "{stdout}");
    assert_eq!(count(2, "halves"), 4 * paths.len(), "{stdout}");
    assert_eq!(gemms.len(), 12 * paths.len(), "{stdout}");
    for row in gemms {
        for field in ["gflops", "peak_percent", "beside_peak_percent"] {
            let v = row[field].as_f64().unwrap_or(f64::NAN);
            assert!(v.is_finite() && v > 0.0, "{field} in {row}");
        }
    }
}
