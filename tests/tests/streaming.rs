//! Streaming mode end to end: publishers, a real `srpo-server --mode stream`, subscribers;
//! batched requests in both modes.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use srpo_client::{
    ActionSubscriber, ClientOptions, ObservationPublisher, PolicyClient, Status, StreamAction,
    WaitMode,
};
use srpo_model_format::{ModelFile, ModelInfo, default_file_name};
use srpo_policy::Policy;
use srpo_tests::procs::{IoxEnv, start_server_with};
use srpo_tests::{HANG, Rng, random_policy};

const DIMS: [usize; 4] = [11, 64, 64, 3];

fn write(dir: &Path, version: u64) {
    let info = ModelInfo {
        model_version: version,
        ..ModelInfo::default()
    };
    ModelFile::new(info, random_policy(&DIMS, &mut Rng(version), true))
        .write_atomic(dir.join(default_file_name(version)))
        .unwrap_or_else(|e| panic!("{e}"));
}

fn policies(dir: &Path) -> BTreeMap<u64, Policy> {
    std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{e}"))
        .filter_map(|e| ModelFile::read(e.ok()?.path()).ok())
        .map(|m| (m.info.model_version, Policy::new(&m.policy)))
        .collect()
}

/// Client options whose waits (backpressure, answers) only give up on a hang.
fn opts(env: &IoxEnv, wait: WaitMode) -> ClientOptions {
    ClientOptions {
        timeout: HANG,
        ..env.client_options(wait)
    }
}

fn close(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-6)
}

/// A streaming server on a fresh directory holding `version`; dropped last to first.
struct Rig {
    _server: srpo_tests::procs::Proc,
    _logs: tempfile::TempDir,
    models: tempfile::TempDir,
    env: IoxEnv,
}

fn rig(tag: &str, service: &str, wait: &str, version: u64) -> Rig {
    let env = IoxEnv::new(tag);
    let models = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let logs = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    write(models.path(), version);
    let server = start_server_with(
        &env,
        models.path(),
        service,
        wait,
        &["--mode", "stream"],
        &logs.path().join("server.log"),
    );
    Rig {
        _server: server,
        _logs: logs,
        models,
        env,
    }
}

#[test]
fn three_sources_times_ten_thousand_observations_arrive_once_in_order_and_right() {
    const SOURCES: u64 = 3;
    const N: usize = 10_000;
    // observations a source may have in flight: the three windows together stay inside the
    // subscriber's buffer (1024 actions), which a slow subscriber overflows by design (losing
    // the oldest, counted as gaps); this test is about delivery, not about a slow reader
    const WINDOW: u64 = 256;
    let r = rig("stream", "st", "block", 1);
    let (env, models) = (&r.env, &r.models);
    let obs: Arc<Vec<Vec<Vec<f32>>>> = Arc::new(
        (1..=SOURCES)
            .map(|s| {
                let mut rng = Rng(s);
                (0..N).map(|_| rng.vec(DIMS[0], 2.0)).collect()
            })
            .collect(),
    );
    // blocking, not spinning: on two cores a spinning collector takes the CPU the server needs
    let mut sub = ActionSubscriber::connect("st/actions", &opts(env, WaitMode::Block))
        .unwrap_or_else(|e| panic!("{e}"));
    let received: Arc<Vec<AtomicU64>> = Arc::new((0..SOURCES).map(|_| AtomicU64::new(0)).collect());
    // a dropped publisher's unread samples are gone (iceoryx2 semantics, STREAMING.md): each
    // thread holds its publisher until every action has been collected
    let collected = Arc::new(std::sync::Barrier::new(SOURCES as usize + 1));
    let publishers: Vec<_> = (1..=SOURCES)
        .map(|s| {
            let (obs, o) = (obs.clone(), opts(env, WaitMode::Block));
            let (collected, received) = (collected.clone(), received.clone());
            std::thread::spawn(move || {
                let published = ObservationPublisher::connect("st/obs", s, &o).and_then(|mut p| {
                    let answered = &received[(s - 1) as usize];
                    for (sent, x) in (0u64..).zip(&obs[(s - 1) as usize]) {
                        let deadline = Instant::now() + HANG;
                        while sent >= answered.load(Ordering::Acquire) + WINDOW
                            && Instant::now() < deadline
                        {
                            std::thread::sleep(Duration::from_micros(200));
                        }
                        p.publish(x)?;
                    }
                    Ok(p)
                });
                // at the barrier even on an error, so the collector never waits forever
                collected.wait();
                if let Err(e) = published {
                    panic!("source {s}: {e}");
                }
            })
        })
        .collect();
    // collect first (fast), check after; a new version lands half way
    let mut got: Vec<StreamAction> = Vec::with_capacity(SOURCES as usize * N);
    let deadline = Instant::now() + HANG;
    while got.len() < SOURCES as usize * N && Instant::now() < deadline {
        match sub.receive() {
            Ok(a) if !a.replay => {
                received[(a.source_id - 1) as usize].store(a.seq, Ordering::Release);
                got.push(a);
                if got.len() == SOURCES as usize * N / 2 {
                    write(models.path(), 2);
                }
            }
            Ok(_) => {}
            Err(e) => panic!("after {} actions: {e}", got.len()),
        }
    }
    collected.wait();
    for p in publishers {
        p.join().unwrap_or_else(|_| panic!("a publisher panicked"));
    }
    assert_eq!(got.len(), SOURCES as usize * N, "actions missing");
    assert_eq!(sub.gaps(), 0);
    let policies = policies(models.path());
    let mut next = [1u64; SOURCES as usize];
    let mut versions = BTreeMap::new();
    let mut want = [0.0f32; 3];
    for a in &got {
        assert_eq!(a.status, Status::Ok, "{a:?}");
        let s = (a.source_id - 1) as usize;
        assert_eq!(a.seq, next[s], "source {} out of order", a.source_id);
        next[s] += 1;
        let policy = &policies[&a.model_version];
        policy
            .act(&obs[s][(a.seq - 1) as usize], &mut want)
            .unwrap_or_else(|e| panic!("{e}"));
        assert!(close(&a.actions, &want), "{a:?} vs {want:?}");
        *versions.entry(a.model_version).or_insert(0u64) += 1;
    }
    assert_eq!(next, [N as u64 + 1; SOURCES as usize]);
    eprintln!("actions by version: {versions:?}");
}

#[test]
fn batches_of_one_eight_and_sixty_four_in_both_modes_equal_the_forward() {
    let r = rig("batch", "bt", "spin", 4);
    let (env, models) = (&r.env, &r.models);
    let policy = &policies(models.path())[&4];
    let mut client =
        PolicyClient::connect("bt", &opts(env, WaitMode::Spin)).unwrap_or_else(|e| panic!("{e}"));
    let mut sub = ActionSubscriber::connect("bt/actions", &opts(env, WaitMode::Block))
        .unwrap_or_else(|e| panic!("{e}"));
    let mut publisher = ObservationPublisher::connect("bt/obs", 9, &opts(env, WaitMode::Block))
        .unwrap_or_else(|e| panic!("{e}"));
    let mut rng = Rng(77);
    for k in [1usize, 8, 64] {
        let obs = rng.vec(k * DIMS[0], 2.0);
        let mut want = vec![0.0f32; k * 3];
        for (o, a) in obs.chunks(DIMS[0]).zip(want.chunks_mut(3)) {
            policy.act(o, a).unwrap_or_else(|e| panic!("{e}"));
        }
        let mut got = vec![0.0f32; k * 3];
        let answer = client
            .act_batch(&obs, &mut got)
            .unwrap_or_else(|e| panic!("k={k}: {e}"));
        assert_eq!(answer.model_version, 4);
        assert!(close(&got, &want), "request-response k={k}");
        let seq = publisher.publish(&obs).unwrap_or_else(|e| panic!("{e}"));
        let a = sub.receive().unwrap_or_else(|e| panic!("k={k}: {e}"));
        assert_eq!((a.source_id, a.seq, a.status), (9, seq, Status::Ok));
        assert!(close(&a.actions, &want), "stream k={k}");
    }
    // 65 rows, a ragged batch, NaN: refused with the status that names it
    let too_many = vec![0.1f32; 65 * DIMS[0]];
    let mut out = vec![0.0f32; 65 * 3];
    assert!(client.act_batch(&too_many, &mut out).is_err());
    let mut nan = vec![0.1f32; 2 * DIMS[0]];
    nan[13] = f32::NAN;
    assert_eq!(
        client.act_batch(&nan, &mut out),
        Err(srpo_client::ClientError::Rejected(Status::NonFinite))
    );
    publisher.publish(&nan).unwrap_or_else(|e| panic!("{e}"));
    let a = sub.receive().unwrap_or_else(|e| panic!("{e}"));
    assert_eq!((a.status, a.actions.len()), (Status::NonFinite, 0));
}

#[test]
fn a_late_subscriber_gets_the_last_action_of_every_source() {
    let r = rig("late", "lt", "block", 1);
    let env = &r.env;
    let mut early = ActionSubscriber::connect("lt/actions", &opts(env, WaitMode::Block))
        .unwrap_or_else(|e| panic!("{e}"));
    let mut rng = Rng(5);
    // publishers stay alive until their observations are answered: a publisher's unread
    // samples go with it
    let mut publishers = Vec::new();
    for source in [11u64, 12, 13] {
        let mut p = ObservationPublisher::connect("lt/obs", source, &opts(env, WaitMode::Block))
            .unwrap_or_else(|e| panic!("{e}"));
        for _ in 0..5 {
            p.publish(&rng.vec(DIMS[0], 1.0))
                .unwrap_or_else(|e| panic!("{e}"));
        }
        publishers.push(p);
    }
    for _ in 0..15 {
        early.receive().unwrap_or_else(|e| panic!("{e}"));
    }
    let mut late = ActionSubscriber::connect("lt/actions", &opts(env, WaitMode::Block))
        .unwrap_or_else(|e| panic!("{e}"));
    let mut replays: Vec<(u64, u64)> = (0..3)
        .map(|_| {
            let a = late.receive().unwrap_or_else(|e| panic!("{e}"));
            assert!(
                a.replay && a.status == Status::Ok && a.actions.len() == 3,
                "{a:?}"
            );
            (a.source_id, a.seq)
        })
        .collect();
    replays.sort();
    assert_eq!(replays, [(11, 5), (12, 5), (13, 5)]);
    // the early subscriber saw those already: its helper drops the replays
    std::thread::sleep(Duration::from_millis(100));
    assert!(
        early
            .try_receive()
            .unwrap_or_else(|e| panic!("{e}"))
            .is_none()
    );
}
