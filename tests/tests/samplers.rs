use std::path::Path;
use std::time::Instant;

use srpo_client::{ClientError, PolicyClient, Status, WaitMode};
use srpo_diffusion::{LearnedSampler, SamplerConfig, SamplerKind};
use srpo_model_format::{ModelFile, default_file_name};
use srpo_tests::procs::{IoxEnv, start_server_with};
use srpo_tests::{HANG, Rng, random_policy, tiny_full_model};

fn write(dir: &Path, m: &ModelFile) {
    m.write_atomic(dir.join(default_file_name(m.info.model_version)))
        .unwrap_or_else(|e| panic!("{e}"));
}

fn tmp() -> tempfile::TempDir {
    tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn every_sampler_kind_answers_through_the_server_exactly_as_in_process() {
    let (models, logs) = (tmp(), tmp());
    let model = tiny_full_model(1, 8);
    write(models.path(), &model);
    for kind in SamplerKind::ALL {
        let env = IoxEnv::new(&format!("smp{}", kind.name()));
        let service = format!("test/{}", kind.name());
        let log = logs.path().join(format!("{}.log", kind.name()));
        let _server = start_server_with(
            &env,
            models.path(),
            &service,
            "block",
            &[
                "--policy",
                kind.name(),
                "--seed",
                "3",
                "--sampler-threads",
                "2",
            ],
            &log,
        );
        let mut client = PolicyClient::connect(&service, &env.client_options(WaitMode::Block))
            .unwrap_or_else(|e| panic!("{e}"));
        // the same sampler in this process: same file, seed and thread split, same inputs
        let config = SamplerConfig {
            threads: 2,
            seed: 3,
            ..SamplerConfig::new(kind)
        };
        let local = LearnedSampler::from_model(&model, config).unwrap_or_else(|e| panic!("{e}"));
        let mut rng = Rng(11);
        for i in 0..40 {
            let obs = rng.vec(5, 1.0);
            if i % 10 == 5 {
                // bad input costs no randomness and does not disturb the stream
                let mut bad = obs.clone();
                bad[1] = f32::NAN;
                assert!(matches!(
                    client.act(&bad),
                    Err(ClientError::Rejected(Status::NonFinite))
                ));
            }
            let got = client
                .act(&obs)
                .unwrap_or_else(|e| panic!("{}: {e}", kind.name()));
            let mut want = [0.0f32; 2];
            local.act(&obs, &mut want).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(got.model_version, 1);
            for (g, w) in got.values.iter().zip(want) {
                assert!(
                    g.abs() <= 1.0,
                    "{}: {g} outside the action range",
                    kind.name()
                );
                assert!(
                    (g - w).abs() <= 1e-6,
                    "{} request {i}: {g} vs {w}",
                    kind.name()
                );
            }
        }
    }
}

#[test]
fn a_sampler_server_refuses_files_it_cannot_sample_and_swaps_in_full_ones() {
    let (models, logs) = (tmp(), tmp());
    write(models.path(), &tiny_full_model(1, 2));
    // version 2 holds only a policy: servable by SRPO, not by a sampler
    let policy_only = ModelFile::new(
        srpo_model_format::ModelInfo {
            model_version: 2,
            ..Default::default()
        },
        random_policy(&[5, 8, 8, 2], &mut Rng(5), false),
    );
    write(models.path(), &policy_only);
    let env = IoxEnv::new("smpswap");
    let service = "test/idql-swap";
    let _server = start_server_with(
        &env,
        models.path(),
        service,
        "block",
        &["--policy", "idql", "--poll-ms", "50"],
        &logs.path().join("server.log"),
    );
    let mut client = PolicyClient::connect(service, &env.client_options(WaitMode::Block))
        .unwrap_or_else(|e| panic!("{e}"));
    let obs = [0.0f32, 0.1, 0.2, 0.3, 0.4];
    assert_eq!(client.act(&obs).map(|a| a.model_version).ok(), Some(1));
    let status = client.status().unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(status.model_version, 1);
    assert!(
        status.rejected_files >= 1,
        "the policy-only file is rejected"
    );
    // a complete version 3 is swapped in while requests keep coming
    write(models.path(), &tiny_full_model(3, 9));
    let deadline = Instant::now() + HANG;
    let mut seen = 1;
    while seen != 3 && Instant::now() < deadline {
        let a = client.act(&obs).unwrap_or_else(|e| panic!("{e}"));
        assert!(a.values.iter().all(|v| v.is_finite() && v.abs() <= 1.0));
        seen = a.model_version;
    }
    assert_eq!(seen, 3, "version 3 was not swapped in");
}
