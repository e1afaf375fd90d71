//! estimator → server → driver with real processes, as the README shows.

use std::process::Command;
use std::time::Duration;

use srpo_tests::procs::{IoxEnv, Proc, start_server_with};

#[test]
fn two_estimators_and_a_driver_through_a_streaming_server() {
    let env = IoxEnv::new("pipe");
    let models = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let logs = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    srpo_tests::procs::import_hopper(models.path());
    let _server = start_server_with(
        &env,
        models.path(),
        "pipe",
        "block",
        &["--mode", "stream"],
        &logs.path().join("server.log"),
    );
    let mut driver = Command::new(env!("CARGO_BIN_EXE_srpo-driver"));
    driver
        .args(["--topic", "pipe/actions", "--sources", "2", "--n", "2000"])
        .args(env.args());
    let driver = Proc::spawn("driver", driver, &logs.path().join("driver.log"));
    // the driver subscribes before the estimators publish
    std::thread::sleep(Duration::from_millis(300));
    let estimators: Vec<Proc> = (1..=2)
        .map(|source| {
            let mut cmd = Command::new(env!("CARGO_BIN_EXE_srpo-estimator"));
            cmd.args(["--topic", "pipe/obs", "--n", "2000", "--rate-hz", "0"])
                .args(["--source", &source.to_string()])
                .args(env.args());
            Proc::spawn(
                "estimator",
                cmd,
                &logs.path().join(format!("estimator{source}.log")),
            )
        })
        .collect();
    for e in estimators {
        let (ok, out) = e.finish(Duration::from_secs(60));
        assert!(ok, "estimator: {out}");
    }
    let (ok, out) = driver.finish(Duration::from_secs(60));
    let err = std::fs::read_to_string(logs.path().join("driver.log")).unwrap_or_default();
    assert!(ok, "{out}\n{err}");
    let v: serde_json::Value =
        serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("{e}: {out}"));
    assert_eq!(v["received"], 4000, "{out}");
    assert_eq!(v["per_source"]["1"], 2000, "{out}");
    assert_eq!(v["out_of_order"], 0, "{out}");
    assert_eq!(v["gaps"], 0, "{out}");
}
