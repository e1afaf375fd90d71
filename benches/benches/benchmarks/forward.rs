//! The policy forward at batch 1 for every dispatch path and the nalgebra reference, on
//! HalfCheetah's dims (17 → 256 → 256 → 6), interleaved in one run.

use std::hint::black_box;

use criterion::{Criterion, criterion_group};
use srpo_policy::reference::ReferencePolicy;
use srpo_policy::{Kernel, Policy, Scratch};
use srpo_tests::{Rng, random_policy};

fn forward(c: &mut Criterion) {
    for (name, dims) in [
        ("forward_dirac_17x256x256x6", &[17usize, 256, 256, 6][..]),
        (
            "forward_dirac_29x256x256x256x256x8",
            &[29, 256, 256, 256, 256, 8][..],
        ),
    ] {
        let mut rng = Rng(7);
        let w = random_policy(dims, &mut rng, false);
        let obs = rng.vec(dims[0], 1.0);
        let mut action = vec![0.0f32; w.act_dim()];
        let mut g = c.benchmark_group(name);
        for k in Kernel::available() {
            let p = match Policy::with_kernel(&w, k) {
                Ok(p) => p,
                Err(e) => panic!("{e}"),
            };
            let mut s = Scratch::for_policy(&p);
            g.bench_function(k.name(), |b| {
                b.iter(|| p.act_with(&mut s, black_box(&obs), black_box(&mut action)))
            });
        }
        let mut r = ReferencePolicy::new(&w);
        g.bench_function("nalgebra", |b| {
            b.iter(|| r.act(black_box(&obs), black_box(&mut action)))
        });
        g.finish();
    }
    // per-observation cost of the batched form
    let mut rng = Rng(7);
    let w = random_policy(&[17, 256, 256, 6], &mut rng, false);
    let mut g = c.benchmark_group("forward_dirac_17x256x256x6_batch");
    for k in Kernel::available() {
        let p = match Policy::with_kernel(&w, k) {
            Ok(p) => p,
            Err(e) => panic!("{e}"),
        };
        let mut s = Scratch::for_policy(&p);
        for n in [1usize, 2, 3, 4, 8, 16, 64] {
            let obs = rng.vec(17 * n, 1.0);
            let mut actions = vec![0.0f32; 6 * n];
            g.throughput(criterion::Throughput::Elements(n as u64));
            g.bench_function(format!("{k}_n{n}"), |b| {
                b.iter(|| p.act_batch_with(&mut s, black_box(&obs), black_box(&mut actions)))
            });
        }
    }
    g.finish();
}

criterion_group!(benches, forward);
