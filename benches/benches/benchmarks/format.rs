//! Parsing and validating a model file (HalfCheetah dims, 288 KB), then preparing the policy.

use std::hint::black_box;

use criterion::{Criterion, criterion_group};
use srpo_model_format::{ModelFile, ModelInfo};
use srpo_policy::Policy;
use srpo_tests::{Rng, random_policy};

fn format(c: &mut Criterion) {
    let w = random_policy(&[17, 256, 256, 6], &mut Rng(7), false);
    let info = ModelInfo {
        model_version: 1,
        ..ModelInfo::default()
    };
    let bytes = match ModelFile::new(info, w).to_bytes() {
        Ok(b) => b,
        Err(e) => panic!("serialising the benchmark model: {e}"),
    };
    c.bench_function("parse_model_288k", |b| {
        b.iter(|| ModelFile::parse(black_box(&bytes)))
    });
    c.bench_function("parse_and_prepare_288k", |b| {
        b.iter(|| ModelFile::parse(black_box(&bytes)).map(|m| Policy::new(&m.policy)))
    });
}

criterion_group!(benches, format);
