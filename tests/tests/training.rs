//! The trainer as a user runs it: the binary on generated data, its model versions served,
//! interrupted and resumed, fed upstream checkpoints.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use serde_json::Value;
use srpo_client::WaitMode;
use srpo_model_format::ModelFile;
use srpo_model_format::import::read_state_dict;
use srpo_nn::rng::Rng;
use srpo_policy::Policy;
use srpo_tests::procs::{IoxEnv, Proc, cargo_bin, start_server};
use srpo_tests::{HANG, hopper_dir};
use srpo_train::data::bandit::Bandit;
use srpo_train::data::{Array, write_npz};
use srpo_train::envs::pendulum;
use srpo_train::run::ACTION_SCALE_KEY;

fn trainer() -> Command {
    let mut c = Command::new(cargo_bin("srpo-train", "srpo-train"));
    c.arg("--no-progress").arg("--json");
    c
}

/// Runs the trainer on `args` into `out` until it exits.
fn run_trainer(args: &[&str], out: &Path) -> std::process::Output {
    trainer()
        .args(args)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap_or_else(|e| panic!("running srpo-train: {e}"))
}

/// Runs the trainer to completion; returns its JSON report.
fn train(args: &[&str], out: &Path) -> Value {
    let o = run_trainer(args, out);
    assert!(
        o.status.success(),
        "srpo-train {args:?} failed:\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).unwrap_or_else(|e| panic!("report: {e}"))
}

/// Runs the trainer expecting it to refuse; returns its stderr.
fn train_refused(args: &[&str], out: &Path) -> String {
    let o = run_trainer(args, out);
    assert!(!o.status.success(), "srpo-train {args:?} was accepted");
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn last_version(report: &Value) -> PathBuf {
    let v = report["versions"].as_array().expect("versions");
    PathBuf::from(v.last().expect("a version")["path"].as_str().expect("path"))
}

/// The served action for `obs`, in dataset units.
fn action(model: &ModelFile, obs: &[f32]) -> Vec<f32> {
    let scale: f32 = model.info.extra[ACTION_SCALE_KEY].parse().expect("scale");
    let p = Policy::new(&model.policy);
    let mut a = vec![0.0; model.policy.act_dim()];
    p.act(obs, &mut a).expect("act");
    a.iter().map(|v| v * scale).collect()
}

#[test]
fn bandit_policies_land_on_the_best_mode_inside_the_data() {
    let out = tempfile::tempdir().expect("tempdir");
    for (bandit, name) in [
        (Bandit::EightGaussians, "8gaussians"),
        (Bandit::Rings, "rings"),
    ] {
        let dir = out.path().join(name);
        // upstream's unnormalised σ² configuration: under the data-driven defaults (batch
        // norm, α/σ, β 0.1) the rings policy stays on the nearest ring instead of the best
        let report = train(
            &[
                "--bandit",
                name,
                "--preset",
                "tiny",
                "--bandit-samples",
                "20000",
                "--guidance-norm",
                "off",
                "--weighting",
                "vds",
            ],
            &dir,
        );
        let model = ModelFile::read(last_version(&report)).expect("model reads");
        let a = action(&model, &[0.0]);
        let point = [a[0], a[1]];
        let reward = bandit.nearest_mode_reward(point);
        assert!(
            reward >= 0.9,
            "{name}: action {point:?} is nearest a mode paying {reward}"
        );
        if bandit == Bandit::EightGaussians {
            baselines_from_the_same_stages(name, &dir, point);
        }
        if bandit == Bandit::Rings {
            let r = point[0].hypot(point[1]);
            assert!(
                (r - 1.5).abs() < 0.375,
                "rings: radius {r}, the best ring is r = 1.5"
            );
        }
        // every stage trained and reported its speed
        for s in report["stages"].as_array().expect("stages") {
            assert_eq!(s["source"], "trained");
            assert!(s["steps_per_sec"].as_f64().expect("speed") > 0.0);
        }
        for f in [
            "behavior.csv",
            "critic.csv",
            "policy.csv",
            "behavior.png",
            "critic.png",
            "policy.png",
        ] {
            assert!(dir.join("train").join(f).exists(), "{name}: train/{f}");
        }
    }
}

/// BC and AWR trained into the SRPO run's directory reuse its behaviour model and critic, say
/// what they are in their files, and fall where their losses put them on 8gaussians: BC on the
/// data's mean (the centre, between all eight modes), AWR pulled from it toward the best mode,
/// SRPO (`srpo`, the action already checked) on the best mode itself.
fn baselines_from_the_same_stages(name: &str, dir: &Path, srpo: [f32; 2]) {
    let best = Bandit::EightGaussians.best_mode();
    let dist = |a: [f32; 2]| (a[0] - best[0]).hypot(a[1] - best[1]);
    let mut points = BTreeMap::new();
    for objective in ["bc", "awr"] {
        let report = train(
            &[
                "--bandit",
                name,
                "--preset",
                "tiny",
                "--bandit-samples",
                "20000",
                "--objective",
                objective,
            ],
            dir,
        );
        let sources: Vec<&str> = report["stages"]
            .as_array()
            .expect("stages")
            .iter()
            .map(|s| s["source"].as_str().unwrap_or_default())
            .collect();
        assert!(
            sources[0].starts_with("reused") && sources[1].starts_with("reused"),
            "{objective}: {sources:?}"
        );
        assert_eq!(sources[2], "trained");
        let model = ModelFile::read(last_version(&report)).expect("model reads");
        assert_eq!(model.info.extra["srpo.objective"], objective);
        let prov = model.info.provenance.clone().unwrap_or_default();
        assert!(prov.contains(&format!("objective {objective}")), "{prov}");
        assert!(!model.info.extra.contains_key("srpo.beta"), "β is SRPO's");
        let a = action(&model, &[0.0]);
        points.insert(objective, [a[0], a[1]]);
    }
    let (bc, awr) = (points["bc"], points["awr"]);
    assert!(
        bc[0].hypot(bc[1]) < 0.5,
        "BC {bc:?} is not at the data's mean"
    );
    assert!(
        dist(awr) < dist(bc) - 0.3 && dist(srpo) < dist(awr),
        "distances to the best mode: SRPO {srpo:?} {}, AWR {awr:?} {}, BC {bc:?} {}",
        dist(srpo),
        dist(awr),
        dist(bc)
    );
}

/// A medium-quality Pendulum dataset generated in Rust (half noisy expert, half random).
fn pendulum_npz(dir: &Path, episodes: usize) -> (PathBuf, f32) {
    let mut rng = Rng::new(11);
    let (arrays, returns) = pendulum::dataset(episodes, &mut rng, pendulum::medium_action);
    let path = dir.join("pendulum-medium.npz");
    write_npz(&path, &arrays).expect("npz");
    (path, returns.iter().sum::<f32>() / returns.len() as f32)
}

#[test]
fn a_pendulum_policy_beats_its_behaviour_data() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (data, behaviour_return) = pendulum_npz(dir.path(), 150);
    // upstream's locomotion settings: at `tiny`'s 3k behaviour steps the α/σ weighting of
    // the defaults leans on a behaviour model that does not know the data yet (−580 against
    // the data's −572 in one run); at the anchor's budget the defaults reach −179
    // (docs/QUALITY.md). tiny's 2k policy steps leave the policy short of the energy-pumping
    // mode: over six behaviour seeds only two beat the data (−384 to −1048); 10k policy steps
    // bring five of six to −260…−443 and seed 0 to −260 (docs/BENCHMARKS.md)
    let report = train(
        &[
            "--dataset",
            data.to_str().expect("utf-8"),
            "--preset",
            "tiny",
            "--policy-steps",
            "10000",
            "--reward-scale",
            "locomotion",
            "--guidance-norm",
            "off",
            "--weighting",
            "vds",
        ],
        &dir.path().join("out"),
    );
    let model = ModelFile::read(last_version(&report)).expect("model");
    let policy = Policy::new(&model.policy);
    let scale: f32 = model.info.extra[ACTION_SCALE_KEY].parse().expect("scale");
    let (ret, _) = pendulum::evaluate(20, 1001, |o| {
        let mut a = [0.0];
        policy.act(&o, &mut a).expect("act");
        a[0] * scale
    });
    assert!(
        ret > behaviour_return + 50.0,
        "policy return {ret} vs behaviour data {behaviour_return}"
    );
    assert_eq!(model.info.extra["srpo.task"], "pendulum-medium");
    assert!(
        model.behavior.is_some() && model.critic.is_some(),
        "the file carries both components"
    );
    let prov = model.info.provenance.as_deref().unwrap_or_default();
    assert!(
        prov.contains("seed 0") && prov.contains("srpo-train"),
        "{prov}"
    );
}

#[test]
fn the_long_help_explains_the_stages_the_defaults_and_the_output_directory() {
    let o = Command::new(cargo_bin("srpo-train", "srpo-train"))
        .arg("--help")
        .output()
        .expect("runs");
    let help = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success());
    for want in [
        "Stages (SRPO_SPEC",
        "The defaults are the official code's",
        "Output in --out DIR",
        "stages/*.lock",
        "--reward-factor",
    ] {
        assert!(help.contains(want), "--help lacks {want:?}:\n{help}");
    }
}

#[test]
fn a_finished_stage_is_reused_only_on_the_same_data_with_the_same_settings() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("out");
    let short = [
        "--bandit",
        "8gaussians",
        "--bandit-samples",
        "2000",
        "--preset",
        "tiny",
        "--behavior-steps",
        "100",
        "--critic-steps",
        "100",
        "--policy-steps",
        "100",
    ];
    let first = train(&short, &out);
    let refused = |extra: &[&str]| train_refused(&[&short[..], extra].concat(), &out);
    let err = refused(&["--stage", "policy", "--expectile", "0.95"]);
    assert!(
        err.contains("critic.safetensors was trained with --expectile 0.7, this run asks for 0.95")
            && err.contains("--stage critic --retrain"),
        "{err}"
    );
    let err = refused(&["--seed", "1"]); // the bandit data is drawn with the seed
    assert!(
        err.contains("behavior.safetensors was trained on another dataset")
            && err.contains("--stage behavior --retrain"),
        "{err}"
    );
    // retraining the critic alone makes the new setting usable; the behaviour model is kept
    let _ = train(
        &[
            &short[..],
            &["--stage", "critic", "--retrain", "--expectile", "0.95"],
        ]
        .concat(),
        &out,
    );
    let report = train(
        &[&short[..], &["--stage", "policy", "--expectile", "0.95"]].concat(),
        &out,
    );
    let sources: Vec<_> = report["stages"]
        .as_array()
        .expect("stages")
        .iter()
        .map(|s| {
            s["source"]
                .as_str()
                .expect("source")
                .split(' ')
                .next()
                .unwrap_or_default()
                .to_owned()
        })
        .collect();
    assert_eq!(sources, ["reused", "reused", "trained"], "{report}");
    // a reused stage reports the training time its file records, not 0
    let trained_s = first["stages"][0]["train_seconds"]
        .as_f64()
        .expect("seconds");
    let reused_s = report["stages"][0]["train_seconds"]
        .as_f64()
        .expect("seconds");
    assert!(
        trained_s > 0.0 && reused_s >= trained_s - 0.1,
        "behaviour trained {trained_s} s, reused as {reused_s} s"
    );
}

/// Policy weights of a model file, by tensor, bit for bit.
fn policy_bits(path: &Path) -> Vec<Vec<u32>> {
    let m = ModelFile::read(path).expect("model");
    m.policy
        .layers()
        .iter()
        .map(|l| {
            l.weight
                .iter()
                .chain(&l.bias)
                .map(|v| v.to_bits())
                .collect()
        })
        .collect()
}

/// Runs `srpo-train ARGS --out OUT` and interrupts it (Ctrl-C) once `file` appears; it must
/// exit 130. Returns what it printed.
fn interrupt_once(args: &[&str], out: &Path, file: &Path, log: &Path) -> String {
    let mut cmd = trainer();
    cmd.args(args).arg("--out").arg(out);
    let mut p = Proc::spawn("srpo-train", cmd, log);
    let deadline = Instant::now() + HANG;
    while !file.exists() {
        assert!(
            Instant::now() < deadline,
            "{} did not appear",
            file.display()
        );
        assert!(
            p.child.try_wait().expect("wait").is_none(),
            "finished before the interrupt"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    p.signal("-INT");
    let code = p.child.wait().expect("wait").code();
    let stderr = std::fs::read_to_string(log).unwrap_or_default();
    assert_eq!(code, Some(130), "Ctrl-C exits 130; log:\n{stderr}");
    stderr
}

#[test]
fn an_interrupted_run_resumes_to_the_same_model_as_an_uninterrupted_one() {
    let dir = tempfile::tempdir().expect("tempdir");
    let args = [
        "--bandit",
        "8gaussians",
        "--bandit-samples",
        "5000",
        "--preset",
        "tiny",
        // short behaviour and critic stages: the test is about the policy stage's snapshot
        "--behavior-steps",
        "500",
        "--critic-steps",
        "500",
        "--policy-steps",
        "4000",
        "--save-every",
        "1000",
        "--snapshot-secs",
        "1",
    ];
    let whole = train(&args, &dir.path().join("whole"));

    let split = dir.path().join("split");
    // interrupt once the policy stage has written its first version
    let first = split.join("model-v00000001.safetensors");
    let stderr = interrupt_once(&args, &split, &first, &dir.path().join("split.log"));
    assert!(
        stderr.contains("--resume"),
        "tells how to continue:\n{stderr}"
    );
    let snapshot = split.join("stages/policy.resume.safetensors");
    let before = std::fs::read(&snapshot).expect("snapshot written");

    // a forgotten --resume is refused, and the snapshot is left as it was
    let refused = train_refused(&args, &split);
    assert!(
        refused.contains("policy.resume.safetensors") && refused.contains("--resume"),
        "names the snapshot and the flag:\n{refused}"
    );
    assert_eq!(
        std::fs::read(&snapshot).expect("snapshot kept"),
        before,
        "snapshot untouched"
    );

    let resumed = train(&[&args[..], &["--resume"]].concat(), &split);
    let stages = resumed["stages"].as_array().expect("stages");
    assert!(
        stages[0]["source"]
            .as_str()
            .expect("source")
            .starts_with("reused"),
        "{resumed}"
    );
    assert!(
        stages[1]["source"]
            .as_str()
            .expect("source")
            .starts_with("reused")
    );
    assert!(
        stages[2]["steps"].as_u64().expect("steps") < 4000,
        "continued, not restarted"
    );
    assert!(
        stages[2]["train_seconds"].as_f64() > stages[2]["seconds"].as_f64(),
        "the training time counts the interrupted invocation too: {resumed}"
    );
    // provenance: the stages as they were made, not as this invocation's preset says
    let prov = |r: &Value| {
        let m = ModelFile::read(last_version(r)).expect("model");
        m.info.provenance.unwrap_or_default()
    };
    assert!(
        prov(&whole).contains("behavior 500x256; critic 500x256;"),
        "{}",
        prov(&whole)
    );
    assert!(
        prov(&resumed).contains("behavior reused 500x256 seed 0; critic reused 500x256 seed 0;"),
        "{}",
        prov(&resumed)
    );
    assert_eq!(
        policy_bits(&last_version(&whole)),
        policy_bits(&last_version(&resumed)),
        "resumed run equals the uninterrupted one bit for bit"
    );
    assert!(
        !split.join("stages/policy.resume.safetensors").exists(),
        "snapshot removed when done"
    );
}

#[test]
fn a_behaviour_stage_with_an_average_resumes_to_the_same_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    let base = [
        "--bandit",
        "8gaussians",
        "--bandit-samples",
        "1000",
        "--preset",
        "tiny",
        "--stage",
        "behavior",
        "--behavior-steps",
        "600",
    ];
    let ema = [&base[..], &["--behavior-ema", "0.99"]].concat();
    let stage =
        |out: &Path| read_state_dict(&out.join("stages/behavior.safetensors")).expect("stage file");
    train(&base, &dir.path().join("last"));
    train(&ema, &dir.path().join("whole"));
    assert_ne!(
        stage(&dir.path().join("last")),
        stage(&dir.path().join("whole")),
        "the stage publishes the average, not the last iterate"
    );

    // interrupted after its first snapshot, then resumed: the average is in the snapshot
    let split = dir.path().join("split");
    let snapshot = split.join("stages/behavior.resume.safetensors");
    let every_step = [&ema[..], &["--snapshot-secs", "0"]].concat();
    interrupt_once(
        &every_step,
        &split,
        &snapshot,
        &dir.path().join("split.log"),
    );
    let held = read_state_dict(&snapshot).expect("snapshot");
    assert!(
        held.keys()
            .any(|k| k.starts_with("ema.diffusion_behavior.")),
        "the snapshot holds the average: {:?}",
        held.keys().collect::<Vec<_>>()
    );
    train(&[&ema[..], &["--resume"]].concat(), &split);
    assert_eq!(
        stage(&dir.path().join("whole")),
        stage(&split),
        "resumed stage equals the uninterrupted one bit for bit"
    );
    // another decay does not reuse the stage
    let refused = train_refused(&[&base[..], &["--behavior-ema", "0.999"]].concat(), &split);
    assert!(refused.contains("--behavior-ema 0.99"), "{refused}");
}

#[test]
fn upstream_checkpoints_train_only_the_policy() {
    let dir = tempfile::tempdir().expect("tempdir");
    // hopper dims (11/3) to match the upstream fixtures; random transitions
    let mut rng = Rng::new(5);
    let n = 2000;
    let mut col =
        |len: usize, scale: f32| (0..len).map(|_| rng.normal() * scale).collect::<Vec<f32>>();
    let arrays = BTreeMap::from([
        (
            "observations".to_string(),
            Array {
                shape: vec![n, 11],
                data: col(n * 11, 1.0),
            },
        ),
        (
            "actions".to_string(),
            Array {
                shape: vec![n, 3],
                data: col(n * 3, 0.3),
            },
        ),
        (
            "rewards".to_string(),
            Array {
                shape: vec![n],
                data: col(n, 1.0),
            },
        ),
        (
            "terminals".to_string(),
            Array {
                shape: vec![n],
                data: (0..n).map(|i| f32::from(i % 100 == 99)).collect(),
            },
        ),
        (
            "timeouts".to_string(),
            Array {
                shape: vec![n],
                data: vec![0.0; n],
            },
        ),
    ]);
    let data = dir.path().join("hopper-medium-v2.npz");
    write_npz(&data, &arrays).expect("npz");
    let behavior = hopper_dir().join("behavior_hopper_seed0.pth");
    let critic = hopper_dir().join("critic_hopper_seed0.pth");
    let out = dir.path().join("out");
    let report = train(
        &[
            "--dataset",
            data.to_str().expect("utf-8"),
            "--behavior-ckpt",
            behavior.to_str().expect("utf-8"),
            "--critic-ckpt",
            critic.to_str().expect("utf-8"),
            "--preset",
            "tiny",
            "--policy-steps",
            "300",
            "--guidance-norm",
            "off",
        ],
        &out,
    );
    let stages = report["stages"].as_array().expect("stages");
    assert!(
        stages[0]["source"]
            .as_str()
            .expect("s")
            .starts_with("loaded")
    );
    assert!(
        stages[1]["source"]
            .as_str()
            .expect("s")
            .starts_with("loaded")
    );
    assert_eq!(stages[2]["steps"], 300);
    // the model file carries the upstream behaviour model and critic unchanged
    let model = ModelFile::read(last_version(&report)).expect("model");
    assert_eq!(
        model.info.extra["srpo.beta"], "0.05",
        "hopper-medium-v2's β from the table"
    );
    // every setting of the policy stage, as its stage file records it
    assert_eq!(model.info.extra["srpo.guidance_norm"], "Off");
    assert_eq!(model.info.extra["srpo.weighting"], "Score");
    assert_eq!(model.info.extra["srpo.baseline"], "false");
    let upstream = read_state_dict(&behavior).expect("pth");
    let prov = model.info.provenance.clone().unwrap_or_default();
    assert!(
        prov.contains(&format!("behavior loaded {}", behavior.display()))
            && prov.contains(&format!("critic loaded {}", critic.display())),
        "{prov}"
    );
    let got = model.behavior.expect("behaviour component");
    for (name, t) in &upstream {
        let short = name.strip_prefix("diffusion_behavior.").unwrap_or(name);
        assert_eq!(got.get(short).map(|g| &g.data), Some(&t.data), "{name}");
    }
    // a checkpoint with other dims is refused, naming the file
    let ckpt = behavior.to_str().expect("utf-8");
    let err = train_refused(
        &[
            "--bandit",
            "rings",
            "--preset",
            "tiny",
            "--behavior-ckpt",
            ckpt,
        ],
        &dir.path().join("bad"),
    );
    assert!(
        err.contains("behavior_hopper_seed0.pth") && err.contains("11/3"),
        "{err}"
    );
}

#[test]
fn a_trainer_killed_inside_a_write_leaves_only_complete_versions_and_holds_its_stage() {
    let env = IoxEnv::new("kill");
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("models");
    let args = [
        "--bandit",
        "rings",
        "--bandit-samples",
        "2000",
        "--preset",
        "tiny",
        "--behavior-steps",
        "50",
        "--critic-steps",
        "50",
        "--policy-steps",
        "1000000",
        "--save-every",
        "1",
    ];
    let mut cmd = trainer();
    cmd.args(args).arg("--out").arg(&out);
    let mut p = Proc::spawn("srpo-train", cmd, &dir.path().join("train.log"));
    let first = out.join("model-v00000001.safetensors");
    let deadline = Instant::now() + HANG;
    while !first.exists() {
        assert!(Instant::now() < deadline, "no first version");
        std::thread::sleep(Duration::from_millis(20));
    }
    // stop the trainer at random moments until one lands inside write_atomic (its temporary
    // file is there), then kill it there
    let temporary = |dir: &Path| {
        std::fs::read_dir(dir).expect("dir").any(|e| {
            let name = e.expect("entry").file_name().to_string_lossy().into_owned();
            name.starts_with(".model-v") && name.ends_with(".tmp")
        })
    };
    let mut rng = Rng::new(7);
    let deadline = Instant::now() + HANG;
    let mut tries = 0;
    loop {
        p.signal("-STOP");
        tries += 1;
        if temporary(&out) {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "no stop inside a write in {tries} tries"
        );
        p.signal("-CONT");
        std::thread::sleep(Duration::from_micros(100 + rng.below(3000) as u64));
    }
    eprintln!("stopped inside a write after {tries} tries");
    // while it holds the policy stage, a second run into the same directory is refused
    let err = train_refused(&[&args[..6], &["--stage", "policy"]].concat(), &out);
    assert!(
        err.contains("policy.lock: another srpo-train is training the policy stage"),
        "{err}"
    );
    p.kill9();
    assert!(
        temporary(&out),
        "the torn write is left as a temporary file"
    );
    let mut complete = Vec::new();
    for e in std::fs::read_dir(&out).expect("dir") {
        let path = e.expect("entry").path();
        let name = path
            .file_name()
            .expect("name")
            .to_string_lossy()
            .into_owned();
        if name.starts_with("model-v") {
            let m = ModelFile::read(&path).unwrap_or_else(|e| panic!("{name} is complete: {e}"));
            complete.push(m.info.model_version);
        }
    }
    let newest = complete.iter().copied().max().expect("versions");
    assert_eq!(
        complete.len() as u64,
        newest,
        "versions 1..={newest}, none missing"
    );
    // a server started on the directory serves the newest complete version
    let _server = start_server(&env, &out, "kill", "block", &dir.path().join("server.log"));
    let mut client =
        srpo_client::PolicyClient::connect("kill", &env.client_options(WaitMode::Block))
            .expect("connect");
    assert_eq!(client.act(&[0.0]).expect("act").model_version, newest);
    // the next run (the kill released the lock) removes the temporary file once it is stale
    // and goes on after the newest version (the finished stages are reused)
    for e in std::fs::read_dir(&out).expect("dir") {
        let path = e.expect("entry").path();
        if path.to_string_lossy().ends_with(".tmp") {
            let status = Command::new("touch")
                .args(["-d", "2 minutes ago"])
                .arg(&path)
                .status()
                .expect("touch");
            assert!(status.success());
        }
    }
    let next = train(
        &[&args[..6], &["--stage", "policy", "--policy-steps", "10"]].concat(),
        &out,
    );
    let v = next["versions"].as_array().expect("versions");
    assert_eq!(v[0]["version"], newest + 1, "{next}");
    assert!(!temporary(&out), "the stale temporary file is removed");
}

#[test]
fn a_running_server_swaps_in_each_version_the_trainer_writes() {
    let env = IoxEnv::new("train");
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("models");
    let mut cmd = trainer();
    cmd.args([
        "--bandit",
        "rings",
        "--bandit-samples",
        "5000",
        "--preset",
        "tiny",
        // quality does not matter here, only that versions keep coming
        "--behavior-steps",
        "500",
        "--critic-steps",
        "500",
        "--policy-steps",
        "5000",
        "--save-every",
        "500",
    ])
    .arg("--out")
    .arg(&out);
    let trainer = Proc::spawn("srpo-train", cmd, &dir.path().join("train.log"));
    let first = out.join("model-v00000001.safetensors");
    let deadline = Instant::now() + HANG;
    while !first.exists() {
        assert!(Instant::now() < deadline, "no first version");
        std::thread::sleep(Duration::from_millis(20));
    }
    // the trainer waits while the server starts, so a loaded machine cannot make it finish
    // before the server has seen more than a version or two
    trainer.signal("-STOP");
    let _server = start_server(&env, &out, "train", "block", &dir.path().join("server.log"));
    let mut client =
        srpo_client::PolicyClient::connect("train", &env.client_options(WaitMode::Block))
            .expect("connect");
    trainer.signal("-CONT");
    let mut seen = Vec::new();
    let (ok, stdout) = {
        // follow the versions while the trainer runs
        let mut trainer = trainer;
        let mut done = None;
        while done.is_none() {
            let answer = client.act(&[0.0]).expect("act");
            let (action, version) = (answer.values, answer.model_version);
            if seen.last() != Some(&version) {
                // the answer is that version's forward pass, bit for bit
                let m = ModelFile::read(out.join(srpo_model_format::default_file_name(version)))
                    .expect("served version on disk");
                let mut want = vec![0.0; 2];
                Policy::new(&m.policy).act(&[0.0], &mut want).expect("act");
                assert_eq!(action, want, "version {version}");
                seen.push(version);
            }
            done = trainer.child.try_wait().expect("wait");
            std::thread::sleep(Duration::from_millis(5));
        }
        (done.is_some_and(|s| s.success()), trainer)
    };
    assert!(
        ok,
        "trainer failed: {}",
        std::fs::read_to_string(dir.path().join("train.log")).unwrap_or_default()
    );
    drop(stdout);
    let versions = std::fs::read_dir(&out)
        .expect("dir")
        .filter(|e| {
            e.as_ref()
                .is_ok_and(|e| e.file_name().to_string_lossy().starts_with("model-v"))
        })
        .count() as u64;
    let deadline = Instant::now() + HANG;
    while client.status().map(|s| s.model_version).unwrap_or(0) != versions {
        assert!(
            Instant::now() < deadline,
            "the last version ({versions}) is served"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(
        seen.len() >= 3,
        "the server swapped in versions while training: {seen:?}"
    );
    assert!(
        seen.windows(2).all(|w| w[0] < w[1]),
        "versions only increase: {seen:?}"
    );
}

/// Every version in a model directory gets its own number, above every version already there
/// whatever its file name, while the trainer and `srpo-model import` write into it side by side.
#[test]
fn the_trainer_and_import_number_versions_above_every_version_in_the_directory() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("models");
    std::fs::create_dir_all(&out).expect("mkdir");
    // a file whose name says nothing, holding version 9: a server would serve it over 1..8
    srpo_tests::tiny_full_model(9, 1)
        .write_atomic(out.join("policy.safetensors"))
        .expect("write");
    let mut cmd = trainer();
    cmd.args([
        "--bandit",
        "rings",
        "--bandit-samples",
        "2000",
        "--preset",
        "tiny",
        "--behavior-steps",
        "200",
        "--critic-steps",
        "200",
        "--policy-steps",
        "1000",
        "--save-every",
        "100",
    ])
    .arg("--out")
    .arg(&out);
    let mut trainer = Proc::spawn("srpo-train", cmd, &dir.path().join("train.log"));
    let mut imports = 0;
    while trainer.child.try_wait().expect("wait").is_none() || imports < 3 {
        srpo_tests::procs::import_hopper(&out);
        imports += 1;
        std::thread::sleep(Duration::from_millis(50));
    }
    let log = || std::fs::read_to_string(dir.path().join("train.log")).unwrap_or_default();
    assert!(
        trainer.child.wait().expect("wait").success(),
        "trainer failed: {}",
        log()
    );
    let mut versions = Vec::new();
    for e in std::fs::read_dir(&out).expect("dir") {
        let path = e.expect("entry").path();
        if !srpo_model_format::is_candidate(&path) {
            continue;
        }
        let v = ModelFile::read(&path)
            .expect("every file is valid")
            .info
            .model_version;
        let name = path
            .file_name()
            .expect("name")
            .to_string_lossy()
            .into_owned();
        if name != "policy.safetensors" {
            assert_eq!(
                name,
                srpo_model_format::default_file_name(v),
                "name and header agree"
            );
        }
        versions.push(v);
    }
    versions.sort_unstable();
    let trained = versions.len() - 1 - imports;
    assert!(
        trained >= 10,
        "the trainer wrote its versions: {versions:?}"
    );
    assert_eq!(
        versions,
        (9..9 + versions.len() as u64).collect::<Vec<_>>(),
        "one number each, all above 9 ({imports} imports)"
    );
}
