//! The example controller against a real server, as its README shows.

use std::process::Command;

use srpo_tests::procs::{IoxEnv, Proc, start_server};

#[test]
fn controller_runs_its_loop_against_a_real_server() {
    let env = IoxEnv::new("ctl");
    let models = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let logs = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    srpo_tests::procs::import_hopper(models.path());
    let _server = start_server(
        &env,
        models.path(),
        "ctl",
        "block",
        &logs.path().join("server.log"),
    );
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_srpo-controller"));
    cmd.args(["--service", "ctl", "--rate-hz", "500", "--ticks", "500"])
        .args(env.args());
    let p = Proc::spawn("controller", cmd, &logs.path().join("controller.log"));
    let (ok, out) = p.finish(srpo_tests::HANG);
    let err = std::fs::read_to_string(logs.path().join("controller.log")).unwrap_or_default();
    assert!(ok, "{out}\n{err}");
    // every tick got an answer or a typed failure (a late tick's deadline may expire: this
    // asserts correctness, never timing)
    let num = |key: &str| -> u64 {
        out.split(key)
            .nth(1)
            .and_then(|r| {
                r.split(|c: char| !c.is_ascii_digit())
                    .find(|t| !t.is_empty())
            })
            .and_then(|t| t.parse().ok())
            .unwrap_or_else(|| panic!("no {key:?} in {out}"))
    };
    assert_eq!(
        num("over ") + num("deadline expired before serving: ") + num("failed requests: "),
        500,
        "{out}"
    );
    assert!(num("over ") > 0, "{out}");
    assert!(out.contains("model versions: {1}"), "{out}");
}
