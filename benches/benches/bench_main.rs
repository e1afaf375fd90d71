//! criterion benchmarks: `cargo bench -p srpo-benches`.

mod benchmarks;

criterion::criterion_main!(
    benchmarks::forward::benches,
    benchmarks::format::benches,
    benchmarks::sampler::benches,
    benchmarks::training::benches
);
