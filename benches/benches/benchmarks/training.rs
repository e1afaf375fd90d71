//! One step of each training stage on HalfCheetah's dims with the paper's networks at batch 256
//! (`--preset small`'s batch), and the frozen behaviour model's forward pass that dominates the
//! policy stage. The trainer's `--json` report gives the same steps/s end to end
//! (`docs/TRAINING.md`); these isolate the step from data sampling and file writes.

use std::hint::black_box;

use criterion::{Criterion, criterion_group};
use srpo_model_format::{BehaviorSpec, CriticSpec};
use srpo_nn::nets::{IqlCritic, ScoreNet};
use srpo_nn::rng::Rng;
use srpo_nn::tensor::Mat;
use srpo_train::stages::Batch;
use srpo_train::stages::behavior::BehaviorStage;
use srpo_train::stages::critic::{CriticStage, IqlConfig};
use srpo_train::stages::policy::PolicyStage;

const DIMS: (usize, usize) = (17, 6);
const BATCH: usize = 256;

fn steps(c: &mut Criterion) {
    let mut rng = Rng::new(1);
    let (s, a) = DIMS;
    let data = Batch::random(DIMS, BATCH, &mut rng);
    let behavior = ScoreNet::init(BehaviorSpec::default(), s, a, &mut rng);
    let critic = IqlCritic::init(CriticSpec::default(), s, a, &mut rng);
    let mut g = c.benchmark_group("training_step_b256");
    g.sample_size(20);

    let t: Vec<f32> = (0..BATCH).map(|_| rng.uniform() * 0.96 + 0.02).collect();
    let x = Mat::from_fn(a, BATCH, |_, _| rng.normal());
    g.bench_function("behavior_eval_forward", |b| {
        b.iter(|| behavior.forward(black_box(&x), &t, &data.s))
    });

    let mut stage = BehaviorStage::new(BehaviorSpec::default(), s, a, 3e-4, &mut rng);
    let mut step_rng = rng.fork();
    g.bench_function("behavior", |b| {
        b.iter(|| stage.step(black_box(&data), &mut step_rng))
    });

    let mut stage = CriticStage::resume(critic.clone(), IqlConfig::default());
    g.bench_function("critic", |b| b.iter(|| stage.step(black_box(&data))));

    let mut stage = PolicyStage::upstream(s, a, 0.05, &mut rng);
    g.bench_function("policy", |b| {
        b.iter(|| {
            stage.step(
                black_box(&data.s),
                &data.a,
                &behavior,
                &critic,
                &mut step_rng,
            )
        })
    });
    g.finish();
}

criterion_group!(benches, steps);
