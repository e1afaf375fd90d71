//! The `srpo-model` binary run as a user would: real processes, real files.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_srpo-model"))
}

fn hopper(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../testdata/srpo-hopper")
        .join(name)
}

fn run(cmd: &mut Command) -> Output {
    cmd.output()
        .unwrap_or_else(|e| panic!("running srpo-model: {e}"))
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn golden() -> (Vec<Vec<f64>>, Vec<Vec<f64>>) {
    let text = std::fs::read_to_string(hopper("golden_hopper_seed0.json"))
        .unwrap_or_else(|e| panic!("{e}"));
    let v: serde_json::Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{e}"));
    let rows = |x: &serde_json::Value| -> Vec<Vec<f64>> {
        serde_json::from_value(x.clone()).unwrap_or_else(|e| panic!("{e}"))
    };
    (rows(&v["inputs"]["s"]), rows(&v["policy_action"]))
}

#[test]
fn import_then_act_reproduces_the_pytorch_golden_actions() {
    let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let (inputs, actions) = golden();
    for (i, src) in ["policy_hopper_seed0.safetensors", "policy_hopper_seed0.pth"]
        .iter()
        .enumerate()
    {
        let o = run(bin()
            .arg("import")
            .arg(hopper(src))
            .arg("--out")
            .arg(dir.path()));
        assert!(o.status.success(), "import {src}: {}", stderr(&o));
        let version = i as u64 + 1; // default: one past the highest version present
        let file = dir.path().join(format!("model-v{version:08}.safetensors"));
        assert!(
            stdout(&o).contains(&file.display().to_string()),
            "{}",
            stdout(&o)
        );
        for (s, want) in inputs.iter().zip(&actions) {
            let obs: Vec<String> = s.iter().map(|v| format!("{v}")).collect();
            let o = run(bin()
                .arg("act")
                .arg(&file)
                .arg(format!("--obs={}", obs.join(",")))
                .arg("--json"));
            assert!(o.status.success(), "act: {}", stderr(&o));
            let v: serde_json::Value =
                serde_json::from_str(&stdout(&o)).unwrap_or_else(|e| panic!("{e}: {}", stdout(&o)));
            assert_eq!(v["model_version"], version);
            let got: Vec<f64> =
                serde_json::from_value(v["action"].clone()).unwrap_or_else(|e| panic!("{e}"));
            for (g, w) in got.iter().zip(want) {
                assert!(
                    (g - w).abs() <= 1e-5 * (1.0 + w.abs()),
                    "{src}: {got:?} vs {want:?}"
                );
            }
        }
    }
}

#[test]
fn inspect_reports_metadata_and_a_truncated_copy_fails_naming_the_problem() {
    let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let o = run(bin()
        .arg("import")
        .arg(hopper("policy_hopper_seed0.pth"))
        .args(["--version", "7", "--dataset", "hopper-fixture", "--out"])
        .arg(dir.path()));
    assert!(o.status.success(), "{}", stderr(&o));
    let file = dir.path().join("model-v00000007.safetensors");
    let o = run(bin().arg("inspect").arg(&file).arg("--json"));
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(v["model_version"], 7);
    assert_eq!(v["obs_dim"], 11);
    assert_eq!(v["act_dim"], 3);
    assert_eq!(v["hidden"], serde_json::json!([256, 256]));
    assert_eq!(v["dataset"], "hopper-fixture");
    assert_eq!(v["valid"], true);

    let bytes = std::fs::read(&file).unwrap_or_else(|e| panic!("{e}"));
    let cut = dir.path().join("truncated.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap_or_else(|e| panic!("{e}"));
    let o = run(bin().arg("inspect").arg(&cut));
    assert_eq!(o.status.code(), Some(1));
    let err = stderr(&o);
    assert!(
        err.contains("truncated.safetensors") && err.contains("truncated"),
        "{err}"
    );
}

#[test]
fn bad_usage_gives_clear_errors_and_non_zero_exits() {
    let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let o = run(bin()
        .arg("import")
        .arg(hopper("policy_hopper_seed0.pth"))
        .arg("--out")
        .arg(dir.path()));
    assert!(o.status.success(), "{}", stderr(&o));
    let file = dir.path().join("model-v00000001.safetensors");

    let o = run(bin().arg("act").arg(&file).arg("--obs=1,2"));
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("--obs has 2 values, the model takes 11"),
        "{}",
        stderr(&o)
    );

    let o = run(bin()
        .arg("act")
        .arg(&file)
        .arg(format!("--obs={}", ["nan"; 11].join(","))));
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("finite"), "{}", stderr(&o));

    let o = run(bin()
        .arg("import")
        .arg(hopper("policy_hopper_seed0.pth"))
        .args(["--version", "1", "--out"])
        .arg(dir.path()));
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("--force"), "{}", stderr(&o));

    let o = run(bin()
        .arg("import")
        .arg(hopper("golden_hopper_seed0.json"))
        .arg("--out")
        .arg(dir.path()));
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("golden_hopper_seed0.json"),
        "{}",
        stderr(&o)
    );

    let o = run(bin()
        .arg("inspect")
        .arg(hopper("policy_hopper_seed0.safetensors")));
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("srpo-model import"), "{}", stderr(&o));

    let o = run(bin().arg("frobnicate"));
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn demo_runs_end_to_end() {
    let o = run(bin().args(["demo", "--iterations", "10"]));
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(
        out.contains("validation      ok") && out.contains("forward passes"),
        "{out}"
    );
}
