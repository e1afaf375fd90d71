//! What an operator touches: the server started from a config file, its Prometheus endpoint
//! scraped over HTTP while clients run (counters against the clients' own counts, the
//! exposition through `promtool check metrics`), and bad config files refused before anything
//! starts.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use srpo_client::{ClientError, ObservationPublisher, PolicyClient, Status, WaitMode};
use srpo_tests::procs::{IoxEnv, Proc, cargo_bin, shm_files, wait_for_server};
use srpo_tests::{HANG, tiny_full_model};
use srpo_wire::PROTOCOL_VERSION;

fn tmp() -> tempfile::TempDir {
    tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"))
}

fn write_model(dir: &Path, version: u64) {
    tiny_full_model(version, version)
        .write_atomic(dir.join(srpo_model_format::default_file_name(version)))
        .unwrap_or_else(|e| panic!("{e}"));
}

fn write(path: &Path, text: &str) {
    std::fs::write(path, text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
}

/// The config file of a server on `models` in `env`: every setting in the file, none on the
/// command line.
fn config_text(env: &IoxEnv, models: &Path, service: &str) -> String {
    format!(
        "# srpo-server settings for a test\n\
         models = {models:?}\n\
         service = {service:?}\n\
         wait = \"block\"\n\
         mode = \"stream\"\n\
         max-clients = 8\n\
         cleanup-ms = 100\n\
         poll-ms = 100\n\
         metrics-addr = \"127.0.0.1:0\"\n\
         domain = {domain:?}\n\
         iox-root = {root:?}\n",
        models = models.display().to_string(),
        domain = env.domain,
        root = env.root().display().to_string(),
    )
}

/// The metrics URL the server logged (it asked for port 0).
fn metrics_url(p: &mut Proc, log: &Path) -> String {
    let deadline = Instant::now() + HANG;
    while Instant::now() < deadline {
        let text = std::fs::read_to_string(log).unwrap_or_default();
        if let Some(at) = text.find("http://127.0.0.1:") {
            let rest = &text[at..];
            let end = rest.find("/metrics").unwrap_or_else(|| panic!("{text}")) + "/metrics".len();
            return rest[..end].to_string();
        }
        if let Ok(Some(status)) = p.child.try_wait() {
            panic!("srpo-server exited ({status}):\n{text}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    panic!("no metrics URL in the log");
}

fn scrape(url: &str) -> String {
    let mut response = ureq::get(url)
        .call()
        .unwrap_or_else(|e| panic!("GET {url}: {e}"));
    let content_type = response
        .headers()
        .get("content-type")
        .and_then(|v| v.to_str().ok())
        .unwrap_or_default()
        .to_string();
    assert!(
        content_type.starts_with("text/plain; version=0.0.4"),
        "{content_type}"
    );
    response
        .body_mut()
        .read_to_string()
        .unwrap_or_else(|e| panic!("reading {url}: {e}"))
}

/// The value of the series `series` (name and labels exactly as exposed), if present.
fn value(text: &str, series: &str) -> Option<f64> {
    text.lines()
        .find_map(|l| l.strip_prefix(series)?.strip_prefix(' ')?.parse().ok())
}

/// Rejected files, all reasons.
fn rejected(text: &str) -> f64 {
    text.lines()
        .filter(|l| l.starts_with("srpo_rejected_files_total{"))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum()
}

/// Scrapes until `done` holds (the serving thread counts an answer just after sending it);
/// returns the last scrape.
fn scrape_until(url: &str, what: &str, done: impl Fn(&str) -> bool) -> String {
    let deadline = Instant::now() + HANG;
    loop {
        let text = scrape(url);
        if done(&text) {
            return text;
        }
        assert!(Instant::now() < deadline, "{what}; last scrape:\n{text}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn promtool_check(text: &str) {
    use std::io::Write;
    let mut child = Command::new("promtool")
        .args(["check", "metrics"])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| {
            panic!(
                "promtool: {e} (Debian's `prometheus` package has it; scripts/test.sh installs it)"
            )
        });
    child
        .stdin
        .take()
        .unwrap_or_else(|| panic!("promtool stdin"))
        .write_all(text.as_bytes())
        .unwrap_or_else(|e| panic!("{e}"));
    let out = child.wait_with_output().unwrap_or_else(|e| panic!("{e}"));
    assert!(
        out.status.success() && out.stdout.is_empty() && out.stderr.is_empty(),
        "promtool check metrics: {}{}\n{text}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn a_server_started_from_a_config_file_counts_on_its_metrics_endpoint_what_its_clients_did() {
    let env = IoxEnv::new("ops");
    let (models, logs) = (tmp(), tmp());
    write_model(models.path(), 1);
    let config = logs.path().join("robot.toml");
    write(&config, &config_text(&env, models.path(), "ops/policy"));
    let log = logs.path().join("server.log");
    let mut cmd = Command::new(cargo_bin("srpo-server", "srpo-server"));
    cmd.arg("--config").arg(&config);
    let mut server = Proc::spawn("srpo-server", cmd, &log);
    wait_for_server(&env, "ops/policy", &mut server, &log);
    let url = metrics_url(&mut server, &log);

    // what the clients did, counted on their side
    let opts = env.client_options(WaitMode::Block);
    let mut client = PolicyClient::connect("ops/policy", &opts).unwrap_or_else(|e| panic!("{e}"));
    let (obs_dim, act_dim) = (client.obs_dim(), client.act_dim());
    let obs = vec![0.25; obs_dim];
    let mut action = vec![0.0; act_dim];
    let (mut ok, mut wrong_len, mut non_finite) = (0u64, 0u64, 0u64);
    for i in 0..300 {
        let r = match i % 50 {
            7 => client.act_unchecked(&obs[..obs_dim - 1], PROTOCOL_VERSION, &mut action),
            9 => client.act_unchecked(&vec![f32::NAN; obs_dim], PROTOCOL_VERSION, &mut action),
            _ => client.act_into(&obs, &mut action),
        };
        match r {
            Ok(_) => ok += 1,
            Err(ClientError::Rejected(Status::WrongObsLen)) => wrong_len += 1,
            Err(ClientError::Rejected(Status::NonFinite)) => non_finite += 1,
            Err(e) => panic!("request {i}: {e}"),
        }
    }
    let batch = vec![0.5; 7 * obs_dim];
    let mut batch_out = vec![0.0; 7 * act_dim];
    for _ in 0..5 {
        client
            .act_batch(&batch, &mut batch_out)
            .unwrap_or_else(|e| panic!("batch: {e}"));
    }
    let mut publisher =
        ObservationPublisher::connect("ops/policy/obs", 3, &opts).unwrap_or_else(|e| panic!("{e}"));
    for _ in 0..10 {
        publisher.publish(&obs).unwrap_or_else(|e| panic!("{e}"));
    }
    assert_eq!((ok, wrong_len, non_finite), (288, 6, 6));

    let text = scrape_until(&url, "the stream's 10 samples were never counted", |t| {
        value(t, "srpo_requests_total{kind=\"stream\",status=\"ok\"}") == Some(10.0)
            && value(t, "srpo_requests_total{kind=\"batch\",status=\"ok\"}") == Some(5.0)
    });
    for (series, want) in [
        ("srpo_requests_total{kind=\"single\",status=\"ok\"}", ok),
        (
            "srpo_requests_total{kind=\"single\",status=\"wrong_obs_len\"}",
            wrong_len,
        ),
        (
            "srpo_requests_total{kind=\"single\",status=\"non_finite\"}",
            non_finite,
        ),
        (
            "srpo_requests_total{kind=\"single\",status=\"bad_protocol\"}",
            0,
        ),
        ("srpo_requests_total{kind=\"batch\",status=\"ok\"}", 5),
        ("srpo_observations_total{kind=\"batch\"}", 35),
        ("srpo_observations_total{kind=\"single\"}", 300),
        ("srpo_observations_total{kind=\"stream\"}", 10),
        ("srpo_service_time_seconds_count", 300 + 5 + 10),
        (
            "srpo_service_time_seconds_bucket{le=\"+Inf\"}",
            300 + 5 + 10,
        ),
        ("srpo_model_version", 1),
        ("srpo_model_swaps_total", 0),
        ("srpo_stream_publish_failures_total", 0),
    ] {
        assert_eq!(
            value(&text, series),
            Some(want as f64),
            "{series} in\n{text}"
        );
    }
    assert!(
        text.contains("srpo_server_info{service=\"ops/policy\",policy=\"srpo\",wait=\"block\""),
        "{text}"
    );
    // the gauge is refreshed on the housekeeping tick
    scrape_until(&url, "the connected client was never counted", |t| {
        value(t, "srpo_connected_clients").is_some_and(|n| n >= 1.0)
    });
    promtool_check(&text);

    // a new version and a rejected file show up without a restart
    write_model(models.path(), 2);
    write(
        &models.path().join(srpo_model_format::default_file_name(3)),
        "not a model",
    );
    let text = scrape_until(&url, "version 2 or the rejected file never showed", |t| {
        value(t, "srpo_model_version") == Some(2.0) && rejected(t) == 1.0
    });
    assert_eq!(value(&text, "srpo_model_swaps_total"), Some(1.0), "{text}");
    assert_eq!(client.act(&obs).map(|a| a.model_version).ok(), Some(2));
    promtool_check(&text);
    drop((client, publisher));
    assert!(server.terminate(HANG), "the server did not stop cleanly");
}

/// `srpo-server --config F` with extra flags; returns (exit code, stderr).
fn run_server(args: &[&str]) -> (Option<i32>, String) {
    let out = Command::new(cargo_bin("srpo-server", "srpo-server"))
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn a_bad_config_file_is_an_error_naming_the_file_and_key_and_nothing_starts() {
    let env = IoxEnv::new("opsbad");
    let (models, dir) = (tmp(), tmp());
    write_model(models.path(), 1);
    let good = config_text(&env, models.path(), "opsbad/policy");
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap_or_else(|e| panic!("{e}"));
    let taken = taken
        .local_addr()
        .unwrap_or_else(|e| panic!("{e}"))
        .to_string();
    let cases: [(&str, String, &str); 9] = [
        (
            "unknown key",
            format!("{good}colour = \"red\"\n"),
            "unknown key `colour`",
        ),
        (
            "snake case",
            format!("{good}block_spin_us = 5\n"),
            "did you mean `block-spin-us`?",
        ),
        (
            "bad choice",
            good.replace("\"block\"", "\"sleep\""),
            "key `wait`: invalid value 'sleep'",
        ),
        (
            "out of range",
            format!("{good}obs-buffer = 0\n"),
            "key `obs-buffer`: invalid value '0'",
        ),
        (
            "wrong type",
            format!("{good}history = \"lots\"\n"),
            "key `history`: invalid value 'lots'",
        ),
        (
            "array",
            format!("{good}seed = [1]\n"),
            "key `seed`: expected a string",
        ),
        (
            "bad address",
            good.replace("127.0.0.1:0", "localhost"),
            "key `metrics-addr`",
        ),
        ("syntax", format!("{good}poll-ms = \n"), "not valid TOML"),
        ("taken port", good.replace("127.0.0.1:0", &taken), &taken),
    ];
    for (what, text, want) in &cases {
        let path = dir.path().join(format!("{}.toml", what.replace(' ', "-")));
        write(&path, text);
        let path_s = path.display().to_string();
        let (code, err) = run_server(&["--config", &path_s]);
        assert_ne!(code, Some(0), "{what}: started:\n{err}");
        assert!(err.contains(want), "{what}: wanted {want:?} in:\n{err}");
        if *what != "taken port" {
            assert!(
                err.contains(&format!("{path_s}: ")),
                "{what}: no file name in:\n{err}"
            );
        }
        assert_eq!(
            shm_files(&env.domain),
            0,
            "{what}: iceoryx2 resources were created"
        );
    }
    let (code, err) = run_server(&["--config", "/nonexistent/robot.toml"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("/nonexistent/robot.toml: "), "{err}");
}

#[test]
fn check_prints_the_effective_settings_as_a_config_file_flags_over_the_file() {
    let env = IoxEnv::new("opscheck");
    let (models, dir) = (tmp(), tmp());
    let config: PathBuf = dir.path().join("robot.toml");
    write(
        &config,
        &config_text(&env, models.path(), "opscheck/policy"),
    );
    let config_s = config.display().to_string();
    let out = Command::new(cargo_bin("srpo-server", "srpo-server"))
        .args(["--config", &config_s, "--check", "--max-clients", "4"])
        .env_remove("SRPO_SERVICE")
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    let printed = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{printed}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for line in [
        "max-clients = 4",
        "service = \"opscheck/policy\"",
        "mode = \"stream\"",
        "block-spin-us = 50",
        "metrics-addr = \"127.0.0.1:0\"",
    ] {
        assert!(
            printed.lines().any(|l| l == line),
            "no {line:?} in\n{printed}"
        );
    }
    // what --check prints is a config file that gives the same settings
    let again = dir.path().join("printed.toml");
    write(&again, &printed);
    let out = Command::new(cargo_bin("srpo-server", "srpo-server"))
        .args(["--config", &again.display().to_string(), "--check"])
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    let body = |s: &str| s.lines().skip(1).collect::<Vec<_>>().join("\n");
    assert_eq!(body(&String::from_utf8_lossy(&out.stdout)), body(&printed));
    // a model directory that is not there fails the check
    write(
        &config,
        &config_text(&env, &dir.path().join("missing"), "opscheck/policy"),
    );
    let (code, err) = run_server(&["--config", &config_s, "--check"]);
    assert_ne!(code, Some(0), "{err}");
    assert!(err.contains("missing"), "{err}");
}

/// The shipped example config (packaging/srpo-server.toml) names every setting there is, set
/// or commented out, and nothing else; `--check` accepts it as it ships.
#[test]
fn the_example_config_documents_every_flag_and_passes_check() {
    let example = Path::new(env!("CARGO_MANIFEST_DIR")).join("../packaging/srpo-server.toml");
    let text = std::fs::read_to_string(&example).unwrap_or_else(|e| panic!("{e}"));
    let mut keys: Vec<String> = text
        .lines()
        .filter_map(|l| {
            let l = l.trim_start_matches('#').trim_start();
            let (key, _) = l.split_once(" = ")?;
            key.chars()
                .all(|c| c.is_ascii_lowercase() || c == '-')
                .then(|| key.to_string())
        })
        .collect();
    keys.sort();
    keys.dedup();
    let help = Command::new(cargo_bin("srpo-server", "srpo-server"))
        .arg("--help")
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    let help = String::from_utf8_lossy(&help.stdout);
    let mut flags: Vec<String> = help
        .lines()
        .filter_map(|l| l.split_whitespace().find(|w| w.starts_with("--")))
        .map(|w| w.trim_start_matches("--").trim_end_matches(',').to_string())
        .filter(|f| !["help", "version", "config", "check"].contains(&f.as_str()))
        .collect();
    flags.sort();
    flags.dedup();
    assert_eq!(keys, flags, "keys of {} against --help", example.display());
    let models = tmp();
    let (code, err) = run_server(&[
        "--config",
        &example.display().to_string(),
        "--models",
        &models.path().display().to_string(),
        "--check",
    ]);
    assert_eq!(code, Some(0), "{err}");
}
