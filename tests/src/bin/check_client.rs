//! A controller process for end-to-end tests: sends seeded observations to a server and checks
//! every answer against the in-process forward of the model the answer says computed it:
//! either the one `--model` file, or any version in `--models DIR` (hot reload). With
//! `--monotonic`, versions must never go backwards. Runs `--n` requests, or until
//! `--until-file` exists. With `--retry`, timeouts and a gone server are retried (the request
//! is sent again until answered): an outage is the time from the first failed attempt to the
//! next answer. Prints one JSON line `{"ok", "wrong", "errors", "retried", "versions",
//! "p50_us", "p99_us", "p999_us", "max_us", "outages", "max_outage_ms"}` (latency of answered
//! attempts; `errors`: failures that ended the run, `retried`: failed attempts sent again);
//! exits 0 iff every request was answered, none was wrong and none failed for good.
#![forbid(unsafe_code)]

use std::collections::BTreeSet;
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use srpo_client::{ClientError, ClientOptions, PolicyClient, WaitMode};
use srpo_model_format::ModelFile;
use srpo_policy::Policy;
use srpo_tests::Rng;

struct Args {
    service: String,
    model: String,
    models_dir: Option<String>,
    until_file: Option<String>,
    monotonic: bool,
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
        models_dir: None,
        until_file: None,
        monotonic: false,
        n: 1000,
        seed: 1,
        wait: WaitMode::Spin,
        retry: false,
        domain: None,
        root: None,
        budget: srpo_tests::HANG,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().ok_or(format!("{flag} needs a value"));
        match flag.as_str() {
            "--service" => a.service = value()?,
            "--model" => a.model = value()?,
            "--models" => a.models_dir = Some(value()?),
            "--until-file" => a.until_file = Some(value()?),
            "--monotonic" => a.monotonic = true,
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

/// Every model version seen so far, loaded from the directory on first use.
#[derive(Default)]
struct Models {
    by_version: std::collections::BTreeMap<u64, Policy>,
}

impl Models {
    fn get(&mut self, version: u64, dir: Option<&str>) -> Option<&Policy> {
        if !self.by_version.contains_key(&version)
            && let Some(dir) = dir
        {
            let entries = std::fs::read_dir(dir).ok()?;
            for e in entries.flatten() {
                if let Ok(m) = ModelFile::read(e.path()) {
                    self.by_version
                        .entry(m.info.model_version)
                        .or_insert_with(|| Policy::new(&m.policy));
                }
            }
        }
        self.by_version.get(&version)
    }
}

/// What the client prints once connected.
const CONNECTED: &str = "check_client: connected";

fn main() -> std::process::ExitCode {
    let a = match parse() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("check_client: {e}");
            return std::process::ExitCode::from(2);
        }
    };
    let mut models = Models::default();
    let fixed_version = if a.models_dir.is_none() {
        match ModelFile::read(&a.model) {
            Ok(m) => {
                let v = m.info.model_version;
                models.by_version.insert(v, Policy::new(&m.policy));
                Some(v)
            }
            Err(e) => {
                eprintln!("check_client: {e}");
                return std::process::ExitCode::from(2);
            }
        }
    } else {
        None
    };
    let opts = ClientOptions {
        wait: a.wait,
        // a retrying client treats a timeout as an outage and asks again, so it should notice
        // a dead server soon; for any other, a timeout is a failure: only a hang may cause it
        timeout: if a.retry {
            Duration::from_millis(500)
        } else {
            Duration::from_secs(30)
        },
        connect_timeout: Duration::from_secs(10),
        domain: a.domain.clone(),
        iox_root: a.root.clone().map(Into::into),
        ..ClientOptions::default()
    };
    // IOX2_LOG_LEVEL=Debug shows what iceoryx2 did (the fault scenario keeps killed clients'
    // logs)
    iceoryx2::prelude::set_log_level_from_env_or_default();
    let mut client = match PolicyClient::connect(&a.service, &opts) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("check_client: connect: {e}");
            return std::process::ExitCode::FAILURE;
        }
    };
    // the fault scenario tells a client killed before this line from one killed after it
    eprintln!("{CONNECTED}");
    let mut rng = Rng(a.seed);
    let (mut ok, mut wrong, mut errors, mut retried) = (0u64, 0u64, 0u64, 0u64);
    let mut versions = BTreeSet::new();
    let (obs_dim, act_dim) = (client.obs_dim(), client.act_dim());
    let mut want = vec![0.0f32; act_dim];
    let mut got = vec![0.0f32; act_dim];
    let mut last_version = 0u64;
    let mut latency = Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3)
        .unwrap_or_else(|e| panic!("histogram bounds: {e}"));
    let (mut outages, mut max_outage) = (0u64, Duration::ZERO);
    let start = Instant::now();
    let mut i = 0u64;
    'requests: loop {
        let done = match &a.until_file {
            Some(f) => std::path::Path::new(f).exists(),
            None => i >= a.n,
        };
        if done {
            break;
        }
        if start.elapsed() > a.budget {
            eprintln!(
                "check_client: the {:?} budget ran out after {ok} answers",
                a.budget
            );
            break;
        }
        i += 1;
        let obs = rng.vec(obs_dim, 2.0);
        let mut failed_since: Option<Instant> = None;
        loop {
            let t0 = Instant::now();
            match client.act_into(&obs, &mut got) {
                Ok(answer) => {
                    latency.saturating_record(t0.elapsed().as_nanos() as u64);
                    if let Some(since) = failed_since {
                        outages += 1;
                        max_outage = max_outage.max(since.elapsed());
                    }
                    let v = answer.model_version;
                    versions.insert(v);
                    let policy = match fixed_version {
                        Some(f) if f != v => None,
                        _ => models.get(v, a.models_dir.as_deref()),
                    };
                    let same = policy.is_some_and(|p| {
                        p.act(&obs, &mut want).is_ok()
                            && got.iter().zip(&want).all(|(g, w)| (g - w).abs() <= 1e-6)
                    });
                    let backwards = a.monotonic && v < last_version;
                    if same && !backwards {
                        ok += 1;
                    } else {
                        wrong += 1;
                        eprintln!(
                            "wrong answer from version {v} (last {last_version}): {got:?} vs {want:?}"
                        );
                    }
                    last_version = last_version.max(v);
                    break;
                }
                Err(e @ (ClientError::Timeout(_) | ClientError::ServerGone(_))) if a.retry => {
                    failed_since.get_or_insert(t0);
                    if start.elapsed() > a.budget {
                        eprintln!("check_client: giving up: {e}");
                        errors += 1;
                        break 'requests;
                    }
                    retried += 1;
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
    let us = |q: f64| latency.value_at_quantile(q) as f64 / 1e3;
    println!(
        "{{\"ok\": {ok}, \"wrong\": {wrong}, \"errors\": {errors}, \"retried\": {retried}, \"versions\": {:?}, \"p50_us\": {:.2}, \"p99_us\": {:.2}, \"p999_us\": {:.2}, \"max_us\": {:.2}, \"outages\": {outages}, \"max_outage_ms\": {:.1}}}",
        versions.into_iter().collect::<Vec<_>>(),
        us(0.5),
        us(0.99),
        us(0.999),
        latency.max() as f64 / 1e3,
        max_outage.as_secs_f64() * 1e3,
    );
    let expected = if a.until_file.is_some() { i } else { a.n };
    if ok == expected && ok > 0 && wrong == 0 && errors == 0 {
        std::process::ExitCode::SUCCESS
    } else {
        std::process::ExitCode::FAILURE
    }
}
