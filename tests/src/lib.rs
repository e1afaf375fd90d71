//! Support for the integration tests: the committed fixtures under `testdata/`, a seeded RNG,
//! and small generated models. Nothing here reads outside the repository.
#![forbid(unsafe_code)]

pub mod procs;

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::time::Duration;

use serde::Deserialize;
use srpo_model_format::{BehaviorSpec, ComponentWeights, CriticSpec, ModelFile, ModelInfo, Tensor};

/// How long a test waits for something that must happen (a server up, a version served, a
/// count reached, a child finished) before calling it a hang. Every wait polls and returns as
/// soon as its condition holds, so this is never a latency assumption: a slow or loaded machine
/// passes, only later. Figures belong in benchmarks.
pub const HANG: Duration = Duration::from_secs(300);

/// The repository's `testdata/` directory.
pub fn testdata() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../testdata")
}

/// The upstream-generated hopper fixture directory.
pub fn hopper_dir() -> PathBuf {
    testdata().join("srpo-hopper")
}

/// The inputs and outputs of `golden_hopper_seed0.json` that the policy tests use.
#[derive(Debug, Deserialize)]
pub struct Golden {
    /// Fixed inputs.
    pub inputs: GoldenInputs,
    /// `Dirac_Policy(s)` computed by PyTorch, `[4, 3]`.
    pub policy_action: Vec<Vec<f32>>,
}

/// The golden inputs.
#[derive(Debug, Deserialize)]
pub struct GoldenInputs {
    /// States, `[4, 11]`.
    pub s: Vec<Vec<f32>>,
}

/// Loads the golden fixture.
pub fn golden() -> Golden {
    let path = hopper_dir().join("golden_hopper_seed0.json");
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("parsing {}: {e}", path.display()))
}

pub use srpo_test_kit::{Rng, random_policy, random_policy_with};

fn component<S>(
    name: &'static str,
    spec: S,
    table: &[(String, Vec<usize>)],
    rng: &mut Rng,
) -> ComponentWeights<S> {
    let tensors = table
        .iter()
        .map(|(n, s)| {
            let data = rng.vec(s.iter().product(), 0.3);
            (
                n.clone(),
                Tensor {
                    shape: s.clone(),
                    data,
                },
            )
        })
        .collect();
    ComponentWeights::new(name, spec, table, tensors).unwrap_or_else(|e| panic!("{e}"))
}

/// A tiny model with every optional part: obs normalisation, behaviour model and critic.
pub fn tiny_full_model(version: u64, seed: u64) -> ModelFile {
    let mut rng = Rng(seed);
    let (s, a) = (5, 2);
    let mut m = ModelFile::new(
        ModelInfo {
            model_version: version,
            created_at: Some("2026-12-14T00:00:00Z".into()),
            dataset: Some("generated".into()),
            provenance: Some("srpo-tests".into()),
            extra: BTreeMap::from([("note".to_string(), "tiny".to_string())]),
        },
        random_policy(&[s, 8, 8, a], &mut rng, true),
    );
    let bspec = BehaviorSpec {
        fourier: 4,
        cond: 8,
        hidden: 8,
        blocks: 2,
        ff: 16,
    };
    let cspec = CriticSpec {
        hidden: 8,
        layers: 2,
    };
    m.behavior = Some(component("behavior", bspec, &bspec.tensors(s, a), &mut rng));
    m.critic = Some(component("critic", cspec, &cspec.tensors(s, a), &mut rng));
    m
}

/// One raw tensor for [`raw_safetensors`]: name, dtype, shape, bytes.
pub type RawTensor = (String, safetensors::Dtype, Vec<usize>, Vec<u8>);

/// The tensors and metadata of a serialised file, to be mutated and re-serialised.
pub fn explode(bytes: &[u8]) -> (Vec<RawTensor>, HashMap<String, String>) {
    let (_, meta) =
        safetensors::SafeTensors::read_metadata(bytes).unwrap_or_else(|e| panic!("{e}"));
    let st = safetensors::SafeTensors::deserialize(bytes).unwrap_or_else(|e| panic!("{e}"));
    let mut t: Vec<RawTensor> = st
        .iter()
        .map(|(n, v)| {
            (
                n.to_string(),
                v.dtype(),
                v.shape().to_vec(),
                v.data().to_vec(),
            )
        })
        .collect();
    t.sort_by(|a, b| a.0.cmp(&b.0));
    (t, meta.metadata().clone().unwrap_or_default())
}

/// Serialises raw tensors and metadata with the safetensors crate (no srpo checks), so tests
/// can build files our writer never would.
pub fn raw_safetensors(tensors: &[RawTensor], meta: &HashMap<String, String>) -> Vec<u8> {
    raw_safetensors_opt(tensors, Some(meta))
}

/// [`raw_safetensors`], with no `__metadata__` at all when `meta` is `None`.
pub fn raw_safetensors_opt(
    tensors: &[RawTensor],
    meta: Option<&HashMap<String, String>>,
) -> Vec<u8> {
    let views: Vec<_> = tensors
        .iter()
        .map(|(n, d, s, b)| {
            let v = safetensors::tensor::TensorView::new(*d, s.clone(), b)
                .unwrap_or_else(|e| panic!("tensor {n}: {e}"));
            (n.as_str(), v)
        })
        .collect();
    safetensors::serialize(views, meta.cloned()).unwrap_or_else(|e| panic!("{e}"))
}
