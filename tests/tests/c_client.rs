//! The C and C++ clients as users build them (scripts/build-c-examples.sh: the installed
//! library through CMake's find_package and through pkg-config), against real servers: the
//! PyTorch golden actions, bad input, a replaced server, no leak under valgrind, and the
//! C++ controller's fixed-rate loop.

use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::time::Duration;

use srpo_tests::procs::{IoxEnv, Proc, c_example, import_hopper, start_server};
use srpo_tests::{HANG, golden};

fn tmp() -> tempfile::TempDir {
    tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"))
}

/// A server on the hopper fixture (version 1) in `env`.
fn hopper_server(env: &IoxEnv, models: &Path, service: &str, log: &Path) -> Proc {
    import_hopper(models);
    start_server(env, models, service, "block", log)
}

/// `srpo-act` (the C example) talking over pipes, optionally under `wrapper` (valgrind).
struct Act {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
}

impl Act {
    fn spawn(env: &IoxEnv, service: &str, wrapper: &[&str], stderr: &Path) -> Self {
        let act = c_example("srpo-act");
        let mut cmd = match wrapper.split_first() {
            Some((program, args)) => {
                let mut c = Command::new(program);
                c.args(args).arg(&act);
                c
            }
            None => Command::new(&act),
        };
        cmd.arg(service)
            .arg(&env.domain)
            .arg(env.root())
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(stderr).unwrap_or_else(|e| panic!("{e}")));
        let mut child = cmd
            .spawn()
            .unwrap_or_else(|e| panic!("{}: {e}", act.display()));
        let stdin = child.stdin.take().unwrap_or_else(|| panic!("stdin"));
        let stdout = BufReader::new(child.stdout.take().unwrap_or_else(|| panic!("stdout")));
        Act {
            child,
            stdin,
            stdout,
        }
    }

    /// One observation line in, one answer line out.
    fn ask(&mut self, line: &str) -> String {
        writeln!(self.stdin, "{line}").unwrap_or_else(|e| panic!("writing to srpo-act: {e}"));
        self.stdin.flush().unwrap_or_else(|e| panic!("{e}"));
        let mut answer = String::new();
        let n = self
            .stdout
            .read_line(&mut answer)
            .unwrap_or_else(|e| panic!("reading srpo-act: {e}"));
        assert!(n > 0, "srpo-act exited instead of answering {line:?}");
        answer.trim_end().to_string()
    }

    /// Closes stdin and waits for the exit status.
    fn finish(self) -> std::process::ExitStatus {
        let Act {
            mut child, stdin, ..
        } = self;
        drop(stdin);
        let deadline = std::time::Instant::now() + HANG;
        loop {
            if let Ok(Some(status)) = child.try_wait() {
                return status;
            }
            if std::time::Instant::now() > deadline {
                let _ = child.kill();
                panic!("srpo-act did not exit");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

fn csv(values: &[f32]) -> String {
    values
        .iter()
        .map(|v| format!("{v:.9e}"))
        .collect::<Vec<_>>()
        .join(",")
}

/// The model version and action values of an answer line.
fn parse_answer(line: &str) -> (u64, Vec<f32>) {
    let mut words = line.split(' ');
    let version = words
        .next()
        .and_then(|w| w.parse().ok())
        .unwrap_or_else(|| panic!("not an answer: {line:?}"));
    let values = words
        .map(|w| {
            w.parse()
                .unwrap_or_else(|e| panic!("{w:?} in {line:?}: {e}"))
        })
        .collect();
    (version, values)
}

#[test]
fn the_c_client_answers_the_golden_observations_as_pytorch_does_and_reports_bad_input() {
    let env = IoxEnv::new("cgold");
    let (models, logs) = (tmp(), tmp());
    let _server = hopper_server(
        &env,
        models.path(),
        "c/gold",
        &logs.path().join("server.log"),
    );
    let mut act = Act::spawn(&env, "c/gold", &[], &logs.path().join("act.log"));
    let g = golden();
    for (s, want) in g.inputs.s.iter().zip(&g.policy_action) {
        let line = act.ask(&csv(s));
        let (version, got) = parse_answer(&line);
        assert_eq!(version, 1, "{line}");
        assert_eq!(got.len(), want.len(), "{line}");
        for (x, y) in got.iter().zip(want) {
            assert!((x - y).abs() <= 1e-6, "{got:?} vs PyTorch's {want:?}");
        }
    }
    // bad input: the code and the client's message, and the client goes on
    let ok = csv(&g.inputs.s[0]);
    assert_eq!(
        act.ask("0.1,0.2"),
        "error SRPO_CODE_DIM_MISMATCH: dimension mismatch: observation length is 2, expected 11"
    );
    let nan = format!("nan,{}", ok.split_once(',').map_or("", |(_, rest)| rest));
    assert_eq!(
        act.ask(&nan),
        "error SRPO_CODE_REJECTED: request rejected by the server: non_finite"
    );
    assert_eq!(parse_answer(&act.ask(&ok)).0, 1);
    assert!(act.finish().success());
}

#[test]
fn the_c_client_sees_server_gone_then_answers_from_each_replacement() {
    let env = IoxEnv::new("cgone");
    let (models, logs) = (tmp(), tmp());
    let mut server = hopper_server(&env, models.path(), "c/gone", &logs.path().join("s1.log"));
    let mut act = Act::spawn(&env, "c/gone", &[], &logs.path().join("act.log"));
    let obs = csv(&golden().inputs.s[0]);
    assert_eq!(parse_answer(&act.ask(&obs)).0, 1);
    assert!(server.terminate(HANG), "the first server did not stop");
    let gone = act.ask(&obs);
    assert!(
        gone.starts_with("error SRPO_CODE_SERVER_GONE: no server on service"),
        "{gone}"
    );
    // the replacement serves a new version; the same client reconnects by itself
    import_hopper(models.path());
    let mut server2 = start_server(
        &env,
        models.path(),
        "c/gone",
        "block",
        &logs.path().join("s2.log"),
    );
    let answer = reconnect(&mut act, &obs);
    assert_eq!(parse_answer(&answer).0, 2, "{answer}");
    // killed with -9 this time: its port lingers until the replacement cleans it up, so the
    // client may time out before it sees the server gone; then the third server answers
    server2.kill9();
    let lost = act.ask(&obs);
    assert!(
        lost.starts_with("error SRPO_CODE_SERVER_GONE")
            || lost.starts_with("error SRPO_CODE_TIMEOUT"),
        "{lost}"
    );
    let _server3 = start_server(
        &env,
        models.path(),
        "c/gone",
        "block",
        &logs.path().join("s3.log"),
    );
    assert_eq!(parse_answer(&reconnect(&mut act, &obs)).0, 2);
    assert!(act.finish().success());
}

/// Asks until an answer comes (a replaced server is found again by the same client); only
/// "gone" and "timeout" may come before it.
fn reconnect(act: &mut Act, obs: &str) -> String {
    let deadline = std::time::Instant::now() + HANG;
    loop {
        let line = act.ask(obs);
        if !line.starts_with("error") {
            return line;
        }
        assert!(
            line.contains("SRPO_CODE_SERVER_GONE") || line.contains("SRPO_CODE_TIMEOUT"),
            "{line}"
        );
        assert!(
            std::time::Instant::now() < deadline,
            "never reconnected: {line}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// `srpo-act` under valgrind answering `n` requests: (exit status, the report).
fn act_under_valgrind(env: &IoxEnv, service: &str, n: usize, log: &Path) -> (bool, String) {
    let valgrind = [
        "valgrind",
        "--leak-check=full",
        "--errors-for-leak-kinds=definite,indirect",
        "--show-leak-kinds=definite,indirect",
        "--error-exitcode=99",
    ];
    let mut act = Act::spawn(env, service, &valgrind, log);
    let obs = csv(&golden().inputs.s[1]);
    for _ in 0..n {
        assert_eq!(parse_answer(&act.ask(&obs)).0, 1);
    }
    assert!(act.ask("1,2").starts_with("error SRPO_CODE_DIM_MISMATCH"));
    let status = act.finish();
    (
        status.success(),
        std::fs::read_to_string(log).unwrap_or_default(),
    )
}

/// valgrind's "total heap usage: N allocs" of a report.
fn allocs(report: &str) -> u64 {
    report
        .lines()
        .find_map(|l| {
            let rest = l.split("total heap usage: ").nth(1)?;
            rest.split(' ').next()?.replace(',', "").parse().ok()
        })
        .unwrap_or_else(|| panic!("no heap summary in\n{report}"))
}

#[test]
fn the_c_client_leaks_nothing_and_allocates_nothing_of_its_own_per_request() {
    let env = IoxEnv::new("cvg");
    let (models, logs) = (tmp(), tmp());
    let _server = hopper_server(&env, models.path(), "c/vg", &logs.path().join("server.log"));
    let (ok, short) = act_under_valgrind(&env, "c/vg", 20, &logs.path().join("vg20.log"));
    assert!(ok, "valgrind:\n{short}");
    let (ok, long) = act_under_valgrind(&env, "c/vg", 120, &logs.path().join("vg120.log"));
    assert!(ok, "valgrind:\n{long}");
    // iceoryx2 0.10 itself allocates one 48-byte Rc per request (Client::loan_slice_uninit,
    // found with valgrind --tool=dhat); the C ABI and the Rust client add nothing to it
    let per_request = (allocs(&long) - allocs(&short)) as f64 / 100.0;
    assert!(per_request <= 1.0, "{per_request} allocations per request");
}

#[test]
fn the_cpp_controller_runs_its_fixed_rate_loop_against_a_server() {
    let env = IoxEnv::new("cpp");
    let (models, logs) = (tmp(), tmp());
    let _server = hopper_server(
        &env,
        models.path(),
        "c/cpp",
        &logs.path().join("server.log"),
    );
    let out = Command::new(c_example("cpp-controller"))
        .args(["--service", "c/cpp", "--domain", &env.domain])
        .arg("--iox-root")
        .arg(env.root())
        // deadlines and timeouts far out: this checks the loop, not the machine's speed
        .args([
            "--ticks",
            "500",
            "--rate-hz",
            "1000",
            "--deadline-us",
            "300000000",
        ])
        .args(["--timeout-ms", &HANG.as_millis().to_string()])
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_str(stdout.trim()).unwrap_or_else(|e| panic!("{e}: {stdout}"));
    assert_eq!(v["ticks"], 500, "{stdout}");
    assert_eq!(v["answered"], 500, "{stdout}");
    assert_eq!(v["model_versions"], serde_json::json!([1]), "{stdout}");
    assert_eq!(v["failures"], serde_json::json!({}), "{stdout}");
}
