//! The short versions of `srpo-torture`'s scenarios (the long ones are the commands in
//! docs/RELIABILITY.md), and the server's access rules with a real server.

use std::os::unix::fs::PermissionsExt;
use std::process::Command;
use std::time::{Duration, Instant};

use srpo_client::{PolicyClient, WaitMode};
use srpo_model_format::{ModelFile, ModelInfo, default_file_name};
use srpo_tests::procs::{IoxEnv, cargo_bin, start_server};
use srpo_tests::{HANG, Rng, random_policy};

/// Runs one scenario; returns its JSON report (and fails with its logs if it did not pass).
fn torture(args: &[&str]) -> serde_json::Value {
    let out = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let result = Command::new(cargo_bin("srpo-tests", "srpo-torture"))
        .args(args)
        .arg("--out")
        .arg(out.path())
        .output()
        .unwrap_or_else(|e| panic!("srpo-torture: {e}"));
    let name = args[0];
    let report =
        std::fs::read_to_string(out.path().join(format!("{name}.json"))).unwrap_or_else(|e| {
            panic!(
                "{name} wrote no report ({e}): {}",
                String::from_utf8_lossy(&result.stderr)
            )
        });
    assert!(
        result.status.success(),
        "{name} failed: {report}\n{}",
        String::from_utf8_lossy(&result.stderr)
    );
    serde_json::from_str(&report).unwrap_or_else(|e| panic!("{e}: {report}"))
}

fn u(v: &serde_json::Value, key: &str) -> u64 {
    v[key]
        .as_u64()
        .unwrap_or_else(|| panic!("{key} missing in {v}"))
}

#[test]
fn hostile_wire_clients_get_typed_errors_and_good_clients_are_unaffected() {
    let r = torture(&["wire", "--seconds", "3", "--hostile", "2"]);
    assert_eq!(u(&r, "server_crashes"), 0);
    assert_eq!(u(&r, "hostile_failures"), 0);
    assert!(u(&r, "typed_errors") > 100, "{r}");
    for h in r["hostile"].as_array().unwrap_or(&Vec::new()) {
        assert_eq!(h["future_protocol_refused"], true, "{h}");
        // every attack kind ran, and the flood hit the quota
        for kind in [
            "random_bytes",
            "wrong_protocol",
            "wrong_length",
            "non_finite",
            "expired_deadline",
            "odd_but_valid",
            "extreme",
            "flood",
            "abandon",
        ] {
            assert!(u(&h["attacks"][kind], "sent") > 0, "{kind}: {h}");
        }
        assert!(u(&h["attacks"]["flood"], "refused_by_iceoryx2") > 0, "{h}");
        assert_eq!(
            u(&h["attacks"]["wrong_protocol"]["answered"], "bad_protocol"),
            u(&h["attacks"]["wrong_protocol"], "sent")
        );
    }
    for g in r["good"].as_array().unwrap_or(&Vec::new()) {
        assert!(
            u(g, "ok") > 0 && u(g, "wrong") == 0 && u(g, "errors") == 0,
            "{g}"
        );
    }
}

#[test]
fn killed_clients_servers_and_trainers_lose_nothing() {
    let r = torture(&[
        "faults",
        "--client-kills",
        "30",
        "--server-restarts",
        "3",
        "--trainer-kills",
        "3",
        "--dir-removals",
        "1",
    ]);
    assert_eq!(u(&r, "lost"), 0);
    // every killed client's slot back, whatever the instant of the kill (every other one in
    // a window that follows the time to connect: start-up and connect)
    assert_eq!(u(&r, "clients_registered_after"), u(&r, "clients_alive"));
    // and nothing left that iceoryx2's own cleanup never finishes (half-removed nodes, unsized
    // shared memory: srpo_wire::leftovers)
    for key in ["leftover_nodes", "leftover_node_files", "leftover_unsized"] {
        assert_eq!(r[key].as_array().map(Vec::len), Some(0), "{key}: {r}");
    }
    assert_eq!(
        u(&r, "killed_before_connected") + u(&r, "killed_after_connected"),
        30
    );
    // some inside start-up and connect (about a quarter; none in 15 tries would take a
    // window that no longer follows the time to connect)
    assert!(u(&r, "killed_before_connected") > 0, "{r}");
    assert_eq!(u(&r, "broken_visible_files"), 0);
    assert_eq!(u(&r, "server_rejected_files"), 0);
    assert_eq!(r["recovery_ms"].as_array().map(Vec::len), Some(3));
    assert_eq!(r["newest_served_after_trainer_kills"], true);
    assert_eq!(r["served_while_dir_gone"], true);
    // the killed servers' shared memory does not pile up: a leak per restart would add two
    // files between the first and the third; one file may be a client port caught half
    // cleaned (a client killed inside another's cleanup, docs/RELIABILITY.md; seen once in CI)
    let after: Vec<u64> = r["shm_files_after_restart"]
        .as_array()
        .map(|a| a.iter().filter_map(|v| v.as_u64()).collect())
        .unwrap_or_default();
    assert_eq!(after.len(), 3, "{after:?}");
    assert!(after[2] <= after[0] + 1, "{after:?}");
    for g in r["good"].as_array().unwrap_or(&Vec::new()) {
        assert!(u(g, "wrong") == 0 && u(g, "outages") >= 1, "{g}");
    }
}

#[test]
fn a_short_soak_with_swaps_loses_nothing_and_does_not_grow() {
    let r = torture(&[
        "soak",
        "--seconds",
        "6",
        "--clients",
        "2",
        "--swap-every",
        "1",
    ]);
    assert_eq!(u(&r, "lost"), 0);
    assert!(u(&r, "swaps") >= 3, "{r}");
    // (one sample can catch the reload thread reading a version: the settled count is the
    // lowest of the last three)
    assert!(u(&r, "fds_settled") <= u(&r, "fds_warm"), "{r}");
}

fn write(dir: &std::path::Path, version: u64) -> std::path::PathBuf {
    let info = ModelInfo {
        model_version: version,
        ..ModelInfo::default()
    };
    let path = dir.join(default_file_name(version));
    ModelFile::new(info, random_policy(&[4, 8, 2], &mut Rng(version), false))
        .write_atomic(&path)
        .unwrap_or_else(|e| panic!("{e}"));
    path
}

fn serving(c: &mut PolicyClient) -> (u64, u64) {
    c.status()
        .map(|s| (s.model_version, s.rejected_files))
        .unwrap_or((0, 0))
}

#[test]
fn the_server_reads_only_files_it_can_trust() {
    let env = IoxEnv::new("acl");
    let models = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let elsewhere = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let logs = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    write(models.path(), 1);
    // newer versions it must not serve: world-writable, and a link out of the directory
    let v2 = write(models.path(), 2);
    std::fs::set_permissions(&v2, std::fs::Permissions::from_mode(0o666))
        .unwrap_or_else(|e| panic!("{e}"));
    let outside = write(elsewhere.path(), 3);
    std::os::unix::fs::symlink(&outside, models.path().join("linked.safetensors"))
        .unwrap_or_else(|e| panic!("{e}"));
    let _server = start_server(
        &env,
        models.path(),
        "acl",
        "block",
        &logs.path().join("server.log"),
    );
    let mut c = PolicyClient::connect("acl", &env.client_options(WaitMode::Block))
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(serving(&mut c), (1, 2));
    // made private, version 2 is served at the next scan
    std::fs::set_permissions(&v2, std::fs::Permissions::from_mode(0o644))
        .unwrap_or_else(|e| panic!("{e}"));
    let deadline = Instant::now() + HANG;
    while serving(&mut c).0 != 2 && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(serving(&mut c).0, 2);
    let log = std::fs::read_to_string(logs.path().join("server.log")).unwrap_or_default();
    assert!(log.contains("world-writable (mode 666"), "{log}");
    assert!(log.contains("outside the model directory"), "{log}");
}
