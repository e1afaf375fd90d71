//! Hot reload with real processes: versions written while clients query, faults injected,
//! pin / unpin / rollback from the CLI.

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use srpo_client::{PolicyClient, WaitMode};
use srpo_model_format::schema::keys;
use srpo_model_format::{ModelFile, ModelInfo, default_file_name};
use srpo_tests::procs::{IoxEnv, Proc, cargo_bin, start_server};
use srpo_tests::{HANG, Rng, explode, random_policy, raw_safetensors};

const DIMS: [usize; 4] = [11, 32, 32, 3];

fn model(version: u64, seed: u64, dims: &[usize]) -> ModelFile {
    let info = ModelInfo {
        model_version: version,
        ..ModelInfo::default()
    };
    ModelFile::new(info, random_policy(dims, &mut Rng(seed), false))
}

fn write(dir: &Path, version: u64, seed: u64) {
    model(version, seed, &DIMS)
        .write_atomic(dir.join(default_file_name(version)))
        .unwrap_or_else(|e| panic!("{e}"));
}

fn bytes(m: &ModelFile) -> Vec<u8> {
    m.to_bytes().unwrap_or_else(|e| panic!("{e}"))
}

/// Polls the server until it serves `version` (false if it never does).
fn wait_serving(c: &mut PolicyClient, version: u64) -> bool {
    let deadline = Instant::now() + HANG;
    while Instant::now() < deadline {
        if c.status().is_ok_and(|s| s.model_version == version) {
            return true;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    false
}

fn rejected(c: &mut PolicyClient) -> u64 {
    c.status().map(|s| s.rejected_files).unwrap_or(0)
}

#[test]
fn a_hundred_versions_swap_in_under_load_and_bad_files_never_serve() {
    let env = IoxEnv::new("hot");
    let models = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let logs = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    write(models.path(), 1, 1);
    let _server = start_server(
        &env,
        models.path(),
        "hot",
        "block",
        &logs.path().join("server.log"),
    );
    let done = logs.path().join("done");
    let clients: Vec<Proc> = (0..2)
        .map(|i| {
            let mut cmd = Command::new(env!("CARGO_BIN_EXE_check_client"));
            cmd.args([
                "--service",
                "hot",
                "--wait",
                if i == 0 { "block" } else { "spin" },
            ])
            .arg("--models")
            .arg(models.path())
            .arg("--until-file")
            .arg(&done)
            .args([
                "--monotonic",
                "--seed",
                &(i + 1).to_string(),
                "--budget-s",
                "120",
            ])
            .args(env.args());
            Proc::spawn(
                &format!("client {i}"),
                cmd,
                &logs.path().join(format!("client{i}.log")),
            )
        })
        .collect();
    let mut ctl = PolicyClient::connect("hot", &env.client_options(WaitMode::Block))
        .unwrap_or_else(|e| panic!("{e}"));
    let mut faults: HashMap<&str, u64> = HashMap::new();
    for v in 2..=101u64 {
        let before = rejected(&mut ctl);
        match v {
            20 => {
                // a newer version, truncated: never valid, never retried while unchanged
                let b = bytes(&model(1000, 20, &DIMS));
                std::fs::write(
                    models.path().join("truncated.safetensors"),
                    &b[..b.len() / 2],
                )
                .unwrap_or_else(|e| panic!("{e}"));
                faults.insert("truncated", v);
            }
            30 => {
                let b = bytes(&model(1001, 30, &DIMS));
                let (mut t, mut meta) = explode(&b);
                meta.remove(keys::SHA256);
                let n = t[0].3.len();
                t[0].3[n - 4..].copy_from_slice(&f32::NAN.to_le_bytes());
                std::fs::write(
                    models.path().join("nan.safetensors"),
                    raw_safetensors(&t, &meta),
                )
                .unwrap_or_else(|e| panic!("{e}"));
                faults.insert("nan", v);
            }
            40 => {
                model(1002, 40, &[12, 32, 32, 3])
                    .write_atomic(models.path().join("wrong-dims.safetensors"))
                    .unwrap_or_else(|e| panic!("{e}"));
                faults.insert("wrong dims", v);
            }
            70 => {
                // an old, valid version truncated in place: rejected, nothing else changes
                let old = models.path().join(default_file_name(10));
                let b = std::fs::read(&old).unwrap_or_else(|e| panic!("{e}"));
                std::fs::write(&old, &b[..b.len() - 100]).unwrap_or_else(|e| panic!("{e}"));
                faults.insert("truncated in place", v);
            }
            60 => {
                let mut b = bytes(&model(1003, 60, &DIMS));
                let last = b.len() - 1;
                b[last] ^= 0x40;
                std::fs::write(models.path().join("corrupt.safetensors"), b)
                    .unwrap_or_else(|e| panic!("{e}"));
                faults.insert("checksum", v);
            }
            _ => {}
        }
        if v == 50 {
            // a good version written in place, slowly, not atomically: its partial states are
            // rejected, the finished file is taken
            let b = bytes(&model(v, v, &DIMS));
            let mut f = std::fs::File::create(models.path().join(default_file_name(v)))
                .unwrap_or_else(|e| panic!("{e}"));
            for chunk in b.chunks(b.len() / 6 + 1) {
                f.write_all(chunk).unwrap_or_else(|e| panic!("{e}"));
                f.flush().unwrap_or_else(|e| panic!("{e}"));
                std::thread::sleep(Duration::from_millis(30));
            }
            drop(f);
            faults.insert("slow write", v);
        } else {
            write(models.path(), v, v);
            assert!(wait_serving(&mut ctl, v), "version {v} never served");
            if faults.values().any(|&at| at == v) {
                assert!(
                    rejected(&mut ctl) > before || v == 50,
                    "fault before {v} not rejected"
                );
            }
            continue;
        }
        assert!(wait_serving(&mut ctl, v), "version {v} never served");
    }
    std::fs::write(&done, b"").unwrap_or_else(|e| panic!("{e}"));
    for (i, p) in clients.into_iter().enumerate() {
        let (ok, out) = p.finish(HANG);
        let err =
            std::fs::read_to_string(logs.path().join(format!("client{i}.log"))).unwrap_or_default();
        assert!(ok, "client {i}: {out}\n{err}");
        let v: serde_json::Value =
            serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("{e}: {out}"));
        assert_eq!(v["wrong"], 0, "{out}");
        assert_eq!(v["errors"], 0, "{out}");
        assert!(
            v["versions"].as_array().is_some_and(|a| a.len() > 10),
            "client {i} saw few versions: {out}"
        );
    }
    let s = ctl.status().unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(s.model_version, 101);
    assert!(s.swaps >= 100, "{} swaps", s.swaps);
    // truncated, NaN, wrong dims and bad checksum at least once each, plus the partial states
    assert!(s.rejected_files >= 4, "{} rejected", s.rejected_files);
    let listed = ctl
        .control(srpo_client::ControlOp::List, 0)
        .unwrap_or_else(|e| panic!("{e}"));
    let rejected_rows = listed.versions[..listed.count as usize]
        .iter()
        .filter(|e| {
            srpo_client::VersionState::from_u32(e.state) == srpo_client::VersionState::Rejected
        })
        .count();
    assert!(rejected_rows >= 2, "rejected files not listed: {listed:?}");
    let log = std::fs::read_to_string(logs.path().join("server.log")).unwrap_or_default();
    for (file, reason) in [
        ("truncated.safetensors", "truncated"),
        ("nan.safetensors", "non-finite"),
        ("wrong-dims.safetensors", "do not match the service"),
        ("corrupt.safetensors", "sha256"),
        ("model-v00000010.safetensors", "truncated"),
    ] {
        assert!(
            log.lines().any(|l| l.contains(file) && l.contains(reason)),
            "no rejection of {file} ({reason}) in the log"
        );
    }
}

fn cli(env: &IoxEnv, args: &[&str]) -> String {
    let out = Command::new(cargo_bin("srpo-client-cli", "srpo-client"))
        .args(["--service", "pin"])
        .args(env.args())
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    assert!(
        out.status.success(),
        "srpo-client {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn serving(env: &IoxEnv) -> (u64, Option<u64>) {
    let v: serde_json::Value = serde_json::from_str(cli(env, &["versions", "--json"]).trim())
        .unwrap_or_else(|e| panic!("{e}"));
    (v["serving"].as_u64().unwrap_or(0), v["pinned"].as_u64())
}

#[test]
fn pin_unpin_and_rollback_from_the_cli() {
    let env = IoxEnv::new("pin");
    let models = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let logs = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    write(models.path(), 1, 1);
    write(models.path(), 2, 2);
    let _server = start_server(
        &env,
        models.path(),
        "pin",
        "block",
        &logs.path().join("server.log"),
    );
    let mut c = PolicyClient::connect("pin", &env.client_options(WaitMode::Block))
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(serving(&env), (2, None));
    cli(&env, &["pin", "1"]);
    assert_eq!(serving(&env), (1, Some(1)));
    assert_eq!(c.act(&[0.1; 11]).map(|a| a.model_version), Ok(1));
    // a pin survives new files
    write(models.path(), 3, 3);
    std::thread::sleep(Duration::from_millis(700));
    assert_eq!(serving(&env), (1, Some(1)));
    let listed = cli(&env, &["versions"]);
    assert!(
        listed.contains("3  valid") && listed.contains("1  serving"),
        "{listed}"
    );
    cli(&env, &["unpin"]);
    assert_eq!(serving(&env), (3, None));
    assert_eq!(c.act(&[0.1; 11]).map(|a| a.model_version), Ok(3));
    // rollback pins the version served before this one
    cli(&env, &["rollback"]);
    assert_eq!(serving(&env), (1, Some(1)));
    // an unknown version is refused, with a non-zero exit
    let out = Command::new(cargo_bin("srpo-client-cli", "srpo-client"))
        .args(["--service", "pin"])
        .args(env.args())
        .args(["pin", "77"])
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("77"));
}
