//! estimator → server → driver with real processes, as the README shows.

use std::process::Command;
use std::time::{Duration, Instant};

use srpo_tests::HANG;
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
    // the driver subscribes before the estimators publish (it says so on stderr)
    let driver_log = logs.path().join("driver.log");
    let deadline = Instant::now() + HANG;
    while !std::fs::read_to_string(&driver_log).is_ok_and(|l| l.contains("subscribed to")) {
        assert!(Instant::now() < deadline, "the driver never subscribed");
        std::thread::sleep(Duration::from_millis(10));
    }
    let estimators: Vec<Proc> = (1..=2)
        .map(|source| {
            let mut cmd = Command::new(env!("CARGO_BIN_EXE_srpo-estimator"));
            // a sensor's rate, not a flood: a driver stalled for a whole buffer (1024
            // actions) loses the oldest by design, which is not what this test is about
            cmd.args(["--topic", "pipe/obs", "--n", "2000", "--rate-hz", "4000"])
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
        let (ok, out) = e.finish(HANG);
        assert!(ok, "estimator: {out}");
    }
    let (ok, out) = driver.finish(HANG);
    let err = std::fs::read_to_string(&driver_log).unwrap_or_default();
    assert!(ok, "{out}\n{err}");
    let v: serde_json::Value =
        serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("{e}: {out}"));
    assert_eq!(v["received"], 4000, "{out}");
    assert_eq!(v["per_source"]["1"], 2000, "{out}");
    assert_eq!(v["out_of_order"], 0, "{out}");
    assert_eq!(v["gaps"], 0, "{out}");
}
