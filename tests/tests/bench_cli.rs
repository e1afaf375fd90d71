use std::process::Command;

use srpo_tests::procs::{c_example, cargo_bin};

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
        assert_eq!(batched.len(), 3, "batch {k}: {text}");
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
