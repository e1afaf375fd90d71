//! `srpo-server` as a child process, real clients, real shared memory, one iceoryx2 domain per
//! test.

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use srpo_client::{ClientError, PolicyClient, Status, WaitMode};
use srpo_model_format::import::{ImportOptions, model_from_state_dict, read_state_dict};
use srpo_model_format::{ModelFile, ModelInfo, default_file_name};
use srpo_policy::Policy;
use srpo_tests::procs::{IoxEnv, Proc, start_server};
use srpo_tests::{HANG, hopper_dir};
use srpo_wire::leftovers::creator_pid;

/// A model directory holding the hopper fixture as version `version`; returns (dir, file).
fn model_dir(version: u64) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let src = hopper_dir().join("policy_hopper_seed0.pth");
    let sd = read_state_dict(&src).unwrap_or_else(|e| panic!("{e}"));
    let opts = ImportOptions {
        info: ModelInfo {
            model_version: version,
            ..ModelInfo::default()
        },
        ..ImportOptions::default()
    };
    let m = model_from_state_dict(&src, sd, &opts).unwrap_or_else(|e| panic!("{e}"));
    let file = dir.path().join(default_file_name(version));
    m.write_atomic(&file).unwrap_or_else(|e| panic!("{e}"));
    (dir, file)
}

fn check_client(
    env: &IoxEnv,
    service: &str,
    model: &Path,
    n: u64,
    seed: u64,
    wait: &str,
) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_check_client"));
    cmd.args(["--service", service, "--wait", wait])
        .arg("--model")
        .arg(model)
        .args(["--n", &n.to_string(), "--seed", &seed.to_string()])
        .args(env.args());
    cmd
}

fn logs() -> tempfile::TempDir {
    tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"))
}

fn run_clients(env: &IoxEnv, service: &str, model: &Path, specs: &[(u64, &str)], log: &Path) {
    let procs: Vec<Proc> = specs
        .iter()
        .enumerate()
        .map(|(i, (n, wait))| {
            let cmd = check_client(env, service, model, *n, i as u64 + 1, wait);
            Proc::spawn(
                &format!("client {i}"),
                cmd,
                &log.join(format!("client{i}.log")),
            )
        })
        .collect();
    for (i, p) in procs.into_iter().enumerate() {
        let (ok, out) = p.finish(HANG);
        let err = std::fs::read_to_string(log.join(format!("client{i}.log"))).unwrap_or_default();
        assert!(ok, "client {i}: {out} {err}");
        assert!(
            out.contains(&format!("\"ok\": {}", specs[i].0)),
            "client {i}: {out}"
        );
        assert!(out.contains("\"wrong\": 0"), "client {i}: {out}");
    }
}

#[test]
fn four_client_processes_get_every_answer_right_in_block_mode() {
    let env = IoxEnv::new("rr");
    let (dir, file) = model_dir(3);
    let log = logs();
    let _server = start_server(
        &env,
        dir.path(),
        "t/four",
        "block",
        &log.path().join("server.log"),
    );
    run_clients(&env, "t/four", &file, &[(10_000, "block"); 4], log.path());
}

#[test]
fn spinning_server_answers_spinning_and_blocking_clients() {
    let env = IoxEnv::new("spin");
    let (dir, file) = model_dir(4);
    let log = logs();
    let _server = start_server(
        &env,
        dir.path(),
        "t/spin",
        "spin",
        &log.path().join("server.log"),
    );
    run_clients(
        &env,
        "t/spin",
        &file,
        &[(5_000, "spin"), (5_000, "block")],
        log.path(),
    );
}

#[test]
fn bad_requests_get_typed_errors_and_the_server_keeps_serving() {
    let env = IoxEnv::new("bad");
    let (dir, file) = model_dir(5);
    let log = logs();
    let _server = start_server(
        &env,
        dir.path(),
        "t/bad",
        "block",
        &log.path().join("server.log"),
    );
    let mut c = PolicyClient::connect("t/bad", &env.client_options(WaitMode::Block))
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!((c.obs_dim(), c.act_dim()), (11, 3));
    let mut out = [0.0f32; 3];
    let good = [0.1f32; 11];
    let mut nan = good;
    nan[4] = f32::NAN;
    let cases: [(&[f32], u32, Status); 4] = [
        (&[0.1; 5], 1, Status::WrongObsLen),
        (&[0.1; 12], 1, Status::WrongObsLen),
        (&nan, 1, Status::NonFinite),
        (&good, 99, Status::BadProtocol),
    ];
    for (obs, protocol, want) in cases {
        assert_eq!(
            c.act_unchecked(obs, protocol, &mut out),
            Err(ClientError::Rejected(want))
        );
        // and a good request right after each bad one
        let a = c.act(&good).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(a.model_version, 5);
    }
    assert_eq!(
        c.act_with_deadline(&good, 1, &mut out),
        Err(ClientError::Rejected(Status::DeadlineExpired))
    );
    // the client refuses wrong dims itself before sending
    assert!(matches!(
        c.act(&[0.0; 3]),
        Err(ClientError::DimMismatch { .. })
    ));
    let want = {
        let m = ModelFile::read(&file).unwrap_or_else(|e| panic!("{e}"));
        let mut a = [0.0f32; 3];
        Policy::new(&m.policy)
            .act(&good, &mut a)
            .unwrap_or_else(|e| panic!("{e}"));
        a
    };
    let a = c.act(&good).unwrap_or_else(|e| panic!("{e}"));
    assert!(
        a.values
            .iter()
            .zip(&want)
            .all(|(x, y)| (x - y).abs() <= 1e-6)
    );
    let s = c.status().unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(s.errors_wrong_obs_len, 2);
    assert_eq!(s.errors_non_finite, 1);
    assert_eq!(s.errors_bad_protocol, 1);
    assert_eq!(s.errors_deadline, 1);
    assert_eq!(s.errors, 5);
    assert_eq!(s.model_version, 5);
    // a controller written for other dims fails at connect time, saying which
    let opts = srpo_client::ClientOptions {
        expect_dims: Some((17, 6)),
        ..env.client_options(WaitMode::Block)
    };
    let err = PolicyClient::connect("t/bad", &opts).expect_err("dims differ");
    assert_eq!(
        err,
        ClientError::DimMismatch {
            what: "the service's obs_dim",
            expected: 17,
            found: 11
        }
    );
    assert!(
        err.to_string().contains("obs_dim is 11, expected 17"),
        "{err}"
    );
}

#[test]
fn a_killed_client_does_not_disturb_the_others_and_is_cleaned_up() {
    let env = IoxEnv::new("kc");
    let (dir, file) = model_dir(6);
    let log = logs();
    let _server = start_server(
        &env,
        dir.path(),
        "t/kc",
        "block",
        &log.path().join("server.log"),
    );
    let mut observer = PolicyClient::connect("t/kc", &env.client_options(WaitMode::Block))
        .unwrap_or_else(|e| panic!("{e}"));
    let mut doomed = Proc::spawn(
        "doomed client",
        check_client(&env, "t/kc", &file, 10_000_000, 9, "block"),
        &log.path().join("doomed.log"),
    );
    let survivor = Proc::spawn(
        "surviving client",
        check_client(&env, "t/kc", &file, 5_000, 10, "block"),
        &log.path().join("survivor.log"),
    );
    // let both get going, then kill one mid-stream
    let deadline = Instant::now() + HANG;
    while observer.status().map(|s| s.requests).unwrap_or(0) < 500 && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(10));
    }
    doomed.kill9();
    let (ok, out) = survivor.finish(HANG);
    assert!(ok && out.contains("\"wrong\": 0"), "{out}");
    // only the observer is left once the server's periodic cleanup has run
    assert_eq!(
        wait_for_clients(&mut observer, 1),
        1,
        "dead client still registered"
    );
}

/// Polls the server's status until it counts `n` clients (up to [`HANG`]); returns the last
/// count (`u64::MAX` if no status came back).
fn wait_for_clients(observer: &mut PolicyClient, n: u64) -> u64 {
    let deadline = Instant::now() + HANG;
    let mut clients = u64::MAX;
    while Instant::now() < deadline {
        clients = observer.status().map(|s| s.clients).unwrap_or(u64::MAX);
        if clients == n {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    clients
}

/// A server in a domain of its own, an observer client, and a doomed client process connected
/// to it: a kill scenario's start.
struct DoomedRig {
    env: IoxEnv,
    service: String,
    /// The current server's log file, in `log`.
    server_log: String,
    models: tempfile::TempDir,
    log: tempfile::TempDir,
    server: Proc,
    observer: PolicyClient,
    doomed: Proc,
}

impl DoomedRig {
    /// Starts it on `service` (model `version`, the doomed client's seed `seed`); returns once
    /// the server counts both clients.
    fn start(tag: &str, service: &str, version: u64, seed: u64) -> Self {
        let env = IoxEnv::new(tag);
        let (models, file) = model_dir(version);
        let log = logs();
        let server = start_server(
            &env,
            models.path(),
            service,
            "block",
            &log.path().join("server.log"),
        );
        let mut observer = PolicyClient::connect(service, &env.client_options(WaitMode::Block))
            .unwrap_or_else(|e| panic!("{e}"));
        let doomed = Proc::spawn(
            "doomed client",
            check_client(&env, service, &file, 10_000_000, seed, "block"),
            &log.path().join("doomed.log"),
        );
        assert_eq!(
            wait_for_clients(&mut observer, 2),
            2,
            "the client never connected"
        );
        DoomedRig {
            env,
            service: service.into(),
            server_log: "server.log".into(),
            models,
            log,
            server,
            observer,
            doomed,
        }
    }

    /// The current server's log (a restarted server's, after a restart).
    fn server_log(&self) -> String {
        std::fs::read_to_string(self.log.path().join(&self.server_log)).unwrap_or_default()
    }

    /// Removes the doomed client's port tags, as a cleaner of that client does just before
    /// it removes the ports.
    fn remove_doomed_port_tags(&self) {
        let config = srpo_wire::iceoryx_config(Some(&self.env.domain), Some(self.env.root()))
            .unwrap_or_else(|e| panic!("{e}"));
        let doomed_pid = self.doomed.child.id() as i32;
        let node = srpo_wire::leftovers::nodes(&config)
            .unwrap_or_else(|e| panic!("{e}"))
            .into_iter()
            .find(|n| creator_pid(n.id) == doomed_pid)
            .unwrap_or_else(|| panic!("no node of the doomed client"));
        let node_dir = node
            .paths
            .iter()
            .find(|p| p.is_dir())
            .unwrap_or_else(|| panic!("no directory in {node:?}"));
        let tags: Vec<PathBuf> = std::fs::read_dir(node_dir)
            .into_iter()
            .flatten()
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.to_string_lossy().ends_with(".port_tag"))
            .collect();
        assert!(!tags.is_empty(), "no port tags in {node_dir:?}");
        for t in &tags {
            std::fs::remove_file(t).unwrap_or_else(|e| panic!("{t:?}: {e}"));
        }
    }

    /// Starts a server again (after the last one was killed), logging after the last one's.
    fn restart_server(&mut self) {
        self.server = start_server(
            &self.env,
            self.models.path(),
            &self.service,
            "block",
            &self.log.path().join("server-2.log"),
        );
        self.server_log = "server-2.log".into();
    }

    /// Kills the doomed client and waits for the server to count the observer alone.
    fn kill_and_expect_reclaimed(&mut self) {
        self.doomed.kill9();
        self.expect_reclaimed();
    }

    /// Waits for the server to count the observer alone.
    fn expect_reclaimed(&mut self) {
        let clients = wait_for_clients(&mut self.observer, 1);
        assert_eq!(
            clients,
            1,
            "dead client still registered; server log:\n{}",
            self.server_log()
        );
    }

    /// The server stops cleanly on SIGTERM.
    fn stop(mut self) {
        drop(self.observer);
        let stopped = self.server.terminate(HANG);
        let log = std::fs::read_to_string(self.log.path().join(&self.server_log));
        assert!(
            stopped,
            "no clean exit on SIGTERM:\n{}",
            log.unwrap_or_default()
        );
    }
}

/// A cleaner killed inside iceoryx2 0.10's cleanup of a dead client, after it removed a port's
/// tag and before it removed the port, leaves that port registered with no tag; the next
/// cleaner skips such a port and removes the node anyway, so the client's slot was lost for
/// good (docs/RELIABILITY.md). The test removes the doomed client's port tags by hand (its
/// ports keep their connections: the cleanup meets them as it would after the kill), then
/// kills the client.
#[test]
fn a_dead_client_whose_port_tags_are_gone_is_still_cleaned_up() {
    let mut rig = DoomedRig::start("notag", "t/nt", 14, 15);
    rig.remove_doomed_port_tags();
    rig.kill_and_expect_reclaimed();
    rig.stop();
}

/// The same state after the cleaner that took the tags was the server, killed there: the next
/// server's first cleanup has to put the tags back too. It ran before the services were open,
/// when it could not know their ports, and the slot was lost for good.
#[test]
fn a_dead_client_whose_port_tags_a_killed_server_took_is_cleaned_up_by_the_next() {
    let mut rig = DoomedRig::start("notag2", "t/nt2", 18, 19);
    rig.server.kill9();
    rig.remove_doomed_port_tags();
    rig.doomed.kill9();
    rig.restart_server();
    rig.expect_reclaimed();
    rig.stop();
}

/// A client killed between creating a shared-memory connection and sizing it leaves an empty
/// one, and iceoryx2 0.10's cleanup of that client waits for it to be sized forever
/// (docs/RELIABILITY.md): the server's cleanup thread hung, no later dead client got its slot
/// back, and SIGTERM never finished. The kill's instant is a few microseconds wide, so the test
/// leaves the empty connection itself, next to the client's real ones, then kills the client.
#[test]
fn a_client_killed_while_sizing_its_shared_memory_is_still_cleaned_up() {
    let mut rig = DoomedRig::start("unsized", "t/us", 12, 13);
    // one of the doomed client's connections, its port's id (which holds its pid) kept and the
    // peer's changed: a connection nobody sized
    let prefix = format!("srpo_{}_", rig.env.domain);
    let doomed_pid = rig.doomed.child.id() as i32;
    let template = std::fs::read_dir("/dev/shm")
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .find(|n| {
            n.starts_with(&prefix)
                && n.ends_with(".connection")
                && n.split(['_', '.'])
                    .filter_map(|t| t.parse::<u128>().ok())
                    .any(|id| creator_pid(id) == doomed_pid)
        })
        .unwrap_or_else(|| panic!("no connection of the doomed client in /dev/shm"));
    // `…_SENDER_RECEIVER.connection`: change the peer's id (+1 moves its clock, not its pid)
    let mut parts: Vec<String> = template
        .trim_end_matches(".connection")
        .split('_')
        .map(String::from)
        .collect();
    let n = parts.len();
    let client_is_sender = parts[n - 2]
        .parse::<u128>()
        .is_ok_and(|id| creator_pid(id) == doomed_pid);
    let peer = if client_is_sender { n - 1 } else { n - 2 };
    let id: u128 = parts[peer]
        .parse()
        .unwrap_or_else(|e| panic!("{template}: {e}"));
    parts[peer] = (id + 1).to_string();
    let fake_peer = format!("{}.connection", parts.join("_"));
    let empty = std::path::Path::new("/dev/shm").join(fake_peer);
    std::fs::File::create(&empty).unwrap_or_else(|e| panic!("{empty:?}: {e}"));
    std::fs::set_permissions(&empty, std::fs::Permissions::from_mode(0o200))
        .unwrap_or_else(|e| panic!("{e}"));
    rig.kill_and_expect_reclaimed();
    assert!(!empty.exists(), "{empty:?} left");
    rig.stop();
}

#[test]
fn a_waiting_client_recovers_when_a_killed_server_is_replaced() {
    let env = IoxEnv::new("ks");
    let (dir, file) = model_dir(7);
    let log = logs();
    let mut server = start_server(
        &env,
        dir.path(),
        "t/ks",
        "block",
        &log.path().join("server1.log"),
    );
    // the client runs until told to stop, so the kill finds it running however fast it is
    let stop = log.path().join("stop");
    let mut cmd = check_client(&env, "t/ks", &file, 0, 11, "block");
    cmd.arg("--retry").arg("--until-file").arg(&stop);
    let client = Proc::spawn("retrying client", cmd, &log.path().join("client.log"));
    std::thread::sleep(Duration::from_millis(300));
    server.kill9();
    std::thread::sleep(Duration::from_millis(300));
    let _server2 = start_server(
        &env,
        dir.path(),
        "t/ks",
        "block",
        &log.path().join("server2.log"),
    );
    // the request in flight over the outage is answered by the new server before the client
    // looks for the file again
    std::thread::sleep(Duration::from_millis(300));
    std::fs::write(&stop, b"").unwrap_or_else(|e| panic!("{e}"));
    let (ok, out) = client.finish(2 * HANG);
    let err = std::fs::read_to_string(log.path().join("client.log")).unwrap_or_default();
    assert!(ok, "{out} {err}");
    eprintln!("the retrying client across the replacement: {}", out.trim());
    let v: serde_json::Value =
        serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("{e}: {out}"));
    assert!(v["ok"].as_u64().unwrap_or(0) >= 1, "{out}");
    assert_eq!(v["wrong"], 0, "{out}");
    // the outage was seen (timeouts or server-gone errors, each retried), not slept through,
    // and no error ended the run
    assert!(v["retried"].as_u64().unwrap_or(0) >= 1, "{out}");
    assert_eq!(v["errors"], 0, "{out}");
}

#[test]
fn sigterm_stops_the_server_cleanly() {
    let env = IoxEnv::new("term");
    let (dir, _) = model_dir(8);
    let log = logs();
    let mut server = start_server(
        &env,
        dir.path(),
        "t/term",
        "spin",
        &log.path().join("server.log"),
    );
    assert!(server.terminate(HANG), "server did not exit 0 on SIGTERM");
    let text = std::fs::read_to_string(log.path().join("server.log")).unwrap_or_default();
    assert!(text.contains("stopped"), "{text}");
}

/// The server wakes a batch's client by the doorbell named after the requesting port (the
/// batch port, not the policy port) and broadcasts on `NAME/wake-clients` only when there is no
/// such doorbell. A blocking client must bind its batch port's doorbell: one that slept on its
/// policy port's instead woke only at its 50 ms re-check, answers ~1000× late, and every batch
/// cost the server a broadcast, which this listener counts.
#[test]
fn a_blocking_clients_batches_are_rung_on_its_own_doorbell_not_broadcast() {
    use iceoryx2::prelude::*;
    let env = IoxEnv::new("bell");
    let (dir, _) = model_dir(6);
    let log = logs();
    let _server = start_server(
        &env,
        dir.path(),
        "t/bell",
        "block",
        &log.path().join("server.log"),
    );
    let mut client = PolicyClient::connect("t/bell", &env.client_options(WaitMode::Block))
        .unwrap_or_else(|e| panic!("{e}"));
    let config = srpo_wire::iceoryx_config(Some(&env.domain), Some(env.root()))
        .unwrap_or_else(|e| panic!("{e}"));
    let node = NodeBuilder::new()
        .config(&config)
        .create::<ipc::Service>()
        .unwrap_or_else(|e| panic!("{e:?}"));
    let names = srpo_wire::ServiceNames::new("t/bell");
    let name: ServiceName = names
        .wake_clients
        .as_str()
        .try_into()
        .unwrap_or_else(|e| panic!("{e:?}"));
    let listener = node
        .service_builder(&name)
        .event()
        .open()
        .unwrap_or_else(|e| panic!("{e:?}"))
        .listener_builder()
        .create()
        .unwrap_or_else(|e| panic!("{e:?}"));
    let (o, a) = (client.obs_dim(), client.act_dim());
    let obs: Vec<f32> = (0..20 * o).map(|i| (i as f32 * 0.1).sin()).collect();
    let mut actions = vec![0.0; 20 * a];
    for _ in 0..20 {
        client
            .act_batch(&obs, &mut actions)
            .unwrap_or_else(|e| panic!("batch: {e}"));
    }
    let mut broadcasts = 0;
    listener
        .try_wait(|_| broadcasts += 1)
        .unwrap_or_else(|e| panic!("{e:?}"));
    assert_eq!(broadcasts, 0, "batched answers were broadcast, not rung");
}
