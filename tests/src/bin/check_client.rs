//! A controller process for end-to-end tests: sends seeded observations to a server and checks
//! every answer against the in-process forward of the model file it is told the server serves.
//! Prints one JSON line `{"ok", "wrong", "errors", "versions"}`; exits 0 iff all `n` requests
//! were answered and none was wrong.
#![forbid(unsafe_code)]

use std::collections::BTreeSet;
use std::time::{Duration, Instant};

use srpo_client::{ClientError, ClientOptions, PolicyClient, WaitMode};
use srpo_model_format::ModelFile;
use srpo_policy::Policy;
use srpo_tests::Rng;

struct Args {
    service: String,
    model: String,
    n: u64,
    seed: u64,
    wait: WaitMode,
    retry: bool,
    domain: Option<String>,
    root: Option<String>,
    budget: Duration,
}

fn parse() -> Result<Args, String> {
    let mut a = Args {
        service: String::new(),
        model: String::new(),
        n: 1000,
        seed: 1,
        wait: WaitMode::Spin,
        retry: false,
        domain: None,
        root: None,
        budget: Duration::from_secs(60),
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().ok_or(format!("{flag} needs a value"));
        match flag.as_str() {
            "--service" => a.service = value()?,
            "--model" => a.model = value()?,
            "--n" => a.n = value()?.parse().map_err(|e| format!("--n: {e}"))?,
            "--seed" => a.seed = value()?.parse().map_err(|e| format!("--seed: {e}"))?,
            "--wait" => a.wait = WaitMode::from_name(&value()?).ok_or("--wait spin|block")?,
            "--retry" => a.retry = true,
            "--domain" => a.domain = Some(value()?),
            "--iox-root" => a.root = Some(value()?),
            "--budget-s" => {
                a.budget = Duration::from_secs(value()?.parse().map_err(|e| format!("{e}"))?)
            }
            other => return Err(format!("unknown flag {other}")),
        }
    }
    Ok(a)
}

fn main() -> std::process::ExitCode {
    let a = match parse() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("check_client: {e}");
            return std::process::ExitCode::from(2);
        }
    };
    let model = match ModelFile::read(&a.model) {
        Ok(m) => m,
        Err(e) => {
            eprintln!("check_client: {e}");
            return std::process::ExitCode::from(2);
        }
    };
    let local = Policy::new(&model.policy);
    let opts = ClientOptions {
        wait: a.wait,
        timeout: Duration::from_millis(500),
        connect_timeout: Duration::from_secs(10),
        domain: a.domain.clone(),
        iox_root: a.root.clone().map(Into::into),
        ..ClientOptions::default()
    };
    let mut client = match PolicyClient::connect(&a.service, &opts) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("check_client: connect: {e}");
            return std::process::ExitCode::FAILURE;
        }
    };
    let mut rng = Rng(a.seed);
    let (mut ok, mut wrong, mut errors) = (0u64, 0u64, 0u64);
    let mut versions = BTreeSet::new();
    let mut want = vec![0.0f32; local.act_dim()];
    let mut got = vec![0.0f32; local.act_dim()];
    let start = Instant::now();
    'requests: for _ in 0..a.n {
        let obs = rng.vec(local.obs_dim(), 2.0);
        if local.act(&obs, &mut want).is_err() {
            wrong += 1;
            continue;
        }
        loop {
            match client.act_into(&obs, &mut got) {
                Ok(answer) => {
                    versions.insert(answer.model_version);
                    let same = got.iter().zip(&want).all(|(g, w)| (g - w).abs() <= 1e-6);
                    if same && answer.model_version == model.info.model_version {
                        ok += 1;
                    } else {
                        wrong += 1;
                        eprintln!(
                            "wrong answer: {got:?} vs {want:?} (version {})",
                            answer.model_version
                        );
                    }
                    break;
                }
                Err(e @ (ClientError::Timeout(_) | ClientError::ServerGone(_))) if a.retry => {
                    errors += 1;
                    if start.elapsed() > a.budget {
                        eprintln!("check_client: giving up: {e}");
                        break 'requests;
                    }
                    std::thread::sleep(Duration::from_millis(5));
                }
                Err(e) => {
                    eprintln!("check_client: {e}");
                    errors += 1;
                    break 'requests;
                }
            }
        }
    }
    println!(
        "{{\"ok\": {ok}, \"wrong\": {wrong}, \"errors\": {errors}, \"versions\": {:?}}}",
        versions.into_iter().collect::<Vec<_>>()
    );
    if ok == a.n && wrong == 0 {
        std::process::ExitCode::SUCCESS
    } else {
        std::process::ExitCode::FAILURE
    }
}
