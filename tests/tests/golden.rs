use std::path::Path;

use srpo_model_format::ModelFile;
use srpo_model_format::import::{ImportOptions, model_from_state_dict, read_state_dict};
use srpo_policy::{Kernel, Policy};
use srpo_tests::{golden, hopper_dir};

fn import(name: &str) -> ModelFile {
    let path = hopper_dir().join(name);
    let sd = read_state_dict(&path).unwrap_or_else(|e| panic!("{e}"));
    model_from_state_dict(&path, sd, &ImportOptions::default()).unwrap_or_else(|e| panic!("{e}"))
}

fn assert_golden(model: &ModelFile, what: &str) {
    let g = golden();
    assert_eq!(model.policy.obs_dim(), 11);
    assert_eq!(model.policy.act_dim(), 3);
    for kernel in Kernel::available() {
        let p = Policy::with_kernel(&model.policy, kernel).unwrap_or_else(|e| panic!("{e}"));
        for (s, want) in g.inputs.s.iter().zip(&g.policy_action) {
            let mut got = [0.0f32; 3];
            p.act(s, &mut got).unwrap_or_else(|e| panic!("{e}"));
            for (x, y) in got.iter().zip(want) {
                assert!(
                    (x - y).abs() <= 1e-5 * (1.0 + y.abs()),
                    "{what} with {kernel}: {got:?} vs golden {want:?}"
                );
            }
        }
    }
    for (s, want) in g.inputs.s.iter().zip(&g.policy_action) {
        let got = srpo_policy::reference::forward(&model.policy, s);
        for (x, y) in got.iter().zip(want) {
            assert!((x - y).abs() <= 1e-5 * (1.0 + y.abs()), "{what} nalgebra");
        }
    }
}

#[test]
fn safetensors_state_dict_matches_pytorch() {
    assert_golden(&import("policy_hopper_seed0.safetensors"), "safetensors");
}

#[test]
fn pth_state_dict_matches_pytorch() {
    assert_golden(&import("policy_hopper_seed0.pth"), ".pth");
}

#[test]
fn both_containers_hold_the_same_weights() {
    let a = import("policy_hopper_seed0.safetensors");
    let b = import("policy_hopper_seed0.pth");
    assert_eq!(a.policy, b.policy);
}

#[test]
fn imported_model_file_round_trips_and_still_matches() {
    let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let mut m = import("policy_hopper_seed0.pth");
    m.info.model_version = 42;
    let path = dir.path().join("m.safetensors");
    m.write_atomic(&path).unwrap_or_else(|e| panic!("{e}"));
    let back = ModelFile::read(&path).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(back.policy, m.policy);
    assert_eq!(back.info.model_version, 42);
    assert!(back.data_sha256.is_some());
    assert_golden(&back, "model file");
}

#[test]
fn plain_state_dict_is_not_a_model_file() {
    let path = hopper_dir().join("policy_hopper_seed0.safetensors");
    let err = ModelFile::read(Path::new(&path)).expect_err("no srpo metadata");
    let msg = err.to_string();
    assert!(msg.contains("policy_hopper_seed0.safetensors"), "{msg}");
    assert!(msg.contains("srpo-model import"), "{msg}");
}
