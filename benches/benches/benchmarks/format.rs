//! Parsing and validating a model file (HalfCheetah dims, 288 KB), then preparing the policy.

use std::hint::black_box;

use criterion::{Criterion, criterion_group};
use srpo_benches::{model_bytes, random_policy};
use srpo_model_format::ModelFile;
use srpo_policy::Policy;

fn format(c: &mut Criterion) {
    let bytes = model_bytes(&random_policy(&[17, 256, 256, 6], 7));
    c.bench_function("parse_model_288k", |b| {
        b.iter(|| ModelFile::parse(black_box(&bytes)))
    });
    c.bench_function("parse_and_prepare_288k", |b| {
        b.iter(|| ModelFile::parse(black_box(&bytes)).map(|m| Policy::new(&m.policy)))
    });
}

criterion_group!(benches, format);
