//! The diffusion baselines on HalfCheetah's dims with the paper's networks (behaviour
//! ScoreNet 1.64 M multiply-adds per candidate, twin Q 256×256): one network evaluation over
//! the N candidates, then a full action per sampler kind on one and two threads.

use std::hint::black_box;

use criterion::{Criterion, criterion_group};
use srpo_diffusion::model::{ActionValue, EpsModel, PackedTwinQ};
use srpo_diffusion::{LearnedSampler, SamplerConfig, SamplerKind};
use srpo_model_format::{BehaviorSpec, CriticSpec, ModelInfo};
use srpo_nn::nets::{IqlCritic, ScoreNet, initial_model};
use srpo_nn::rng::Rng;
use srpo_nn::tensor::Mat;

const DIMS: (usize, usize) = (17, 6);

fn networks(c: &mut Criterion) {
    let mut rng = Rng::new(1);
    let net = ScoreNet::init(BehaviorSpec::default(), DIMS.0, DIMS.1, &mut rng).pack();
    let critic = IqlCritic::init(CriticSpec::default(), DIMS.0, DIMS.1, &mut rng);
    let twin = PackedTwinQ::new(&critic.q_target.to_weights());
    let obs: Vec<f32> = (0..DIMS.0).map(|_| rng.normal()).collect();
    let mut g = c.benchmark_group("sampler_networks");
    for n in [32usize, 64] {
        let x = Mat::from_fn(DIMS.1, n, |_, _| rng.normal());
        let mut out = Mat::zeros(DIMS.1, n);
        let mut scratch = net.scratch(n);
        g.bench_function(format!("score_net_eval_n{n}"), |b| {
            b.iter(|| net.eps_into(black_box(&x), 0.5, &obs, &mut scratch, &mut out))
        });
        let mut q = vec![0.0f32; n];
        let mut qs = twin.scratch(n);
        g.bench_function(format!("twin_q_n{n}"), |b| {
            b.iter(|| twin.values_into(&obs, black_box(&x), &mut qs, &mut q))
        });
    }
    g.finish();
}

fn samplers(c: &mut Criterion) {
    let model = match initial_model(
        ModelInfo::default(),
        DIMS,
        256,
        BehaviorSpec::default(),
        CriticSpec::default(),
        &mut Rng::new(2),
    ) {
        Ok(m) => m,
        Err(e) => panic!("benchmark model: {e}"),
    };
    let obs = vec![0.1f32; DIMS.0];
    let mut action = vec![0.0f32; DIMS.1];
    let mut g = c.benchmark_group("sampler_action");
    g.sample_size(20);
    for kind in SamplerKind::ALL {
        for threads in [1, 2] {
            let config = SamplerConfig {
                threads,
                ..SamplerConfig::new(kind)
            };
            let s = match LearnedSampler::from_model(&model, config) {
                Ok(s) => s,
                Err(e) => panic!("{e}"),
            };
            let name = format!(
                "{}_n{}_t{}_threads{threads}",
                kind.name(),
                config.candidates,
                config.steps
            );
            g.bench_function(name, |b| b.iter(|| s.act(black_box(&obs), &mut action)));
        }
    }
    g.finish();
}

criterion_group!(benches, networks, samplers);
