use std::os::unix::fs::PermissionsExt;

use srpo_model_format::{
    Activation, Limits, ModelFile, ModelInfo, PolicyWeights, WriteError, default_file_name,
    write_atomic,
};
use srpo_tests::{Rng, random_policy, tiny_full_model};

#[test]
fn full_model_round_trips_bit_identically() {
    let m = tiny_full_model(7, 1);
    let bytes = m.to_bytes().unwrap_or_else(|e| panic!("{e}"));
    let back = ModelFile::parse(&bytes).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(back.policy, m.policy);
    assert_eq!(back.behavior, m.behavior);
    assert_eq!(back.critic, m.critic);
    assert_eq!(back.info, m.info);
    // serialising again gives the same bytes: the format is deterministic
    assert_eq!(back.to_bytes().unwrap_or_else(|e| panic!("{e}")), bytes);
}

#[test]
fn atomic_write_replaces_with_mode_0644_and_leaves_no_temp_files() {
    let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let path = dir.path().join(default_file_name(3));
    std::fs::write(&path, b"old contents").unwrap_or_else(|e| panic!("{e}"));
    let m = tiny_full_model(3, 2);
    m.write_atomic(&path).unwrap_or_else(|e| panic!("{e}"));
    let meta = std::fs::metadata(&path).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(meta.permissions().mode() & 0o777, 0o644);
    assert_eq!(
        ModelFile::read(&path)
            .unwrap_or_else(|e| panic!("{e}"))
            .info
            .model_version,
        3
    );
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap_or_else(|e| panic!("{e}"))
        .map(|e| e.map(|e| e.file_name()))
        .collect::<Result<_, _>>()
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(names, vec![std::ffi::OsString::from(default_file_name(3))]);
}

#[test]
fn atomic_write_into_a_missing_directory_is_an_error_naming_it() {
    let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let path = dir.path().join("nope").join("m.safetensors");
    let err = write_atomic(&path, b"x").expect_err("missing directory");
    assert!(err.to_string().contains("nope"), "{err}");
}

#[test]
fn a_model_the_reader_would_refuse_is_never_written() {
    let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let path = dir.path().join(default_file_name(2));
    let good = random_policy(&[3, 4, 2], &mut Rng(1), false);
    let mut layers = good.layers().to_vec();
    layers[1].bias[0] = f32::INFINITY;
    let bad = PolicyWeights::new(
        layers,
        Activation::Relu,
        Activation::Tanh,
        None,
        &Limits::default(),
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let info = ModelInfo {
        model_version: 2,
        ..ModelInfo::default()
    };
    let err = ModelFile::new(info, bad)
        .write_atomic(&path)
        .expect_err("an infinite bias");
    assert!(matches!(err, WriteError::Refused(_)), "{err:?}");
    assert!(err.to_string().contains("net.2.bias"), "{err}");
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap_or_else(|e| panic!("{e}"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}
