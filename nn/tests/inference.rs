//! The packed, allocation-free inference paths (`srpo-infer`) give what the training forward
//! passes give, and the plain weights round-trip the networks.

use srpo_infer::nets::{MlpScratch, ScoreNetScratch};
use srpo_model_format::{Activation, BehaviorSpec};
use srpo_nn::nets::{Mlp, ScoreNet};
use srpo_nn::rng::Rng;
use srpo_nn::tensor::Mat;

fn randn(rows: usize, cols: usize, rng: &mut Rng) -> Mat {
    Mat::from_fn(rows, cols, |_, _| rng.normal())
}

fn assert_close(a: &Mat, b: &Mat, what: &str) {
    assert_eq!(a.shape(), b.shape(), "{what}");
    for (x, y) in a.iter().zip(b.iter()) {
        assert!(
            (x - y).abs() <= 1e-5 * (1.0 + y.abs()),
            "{what}: {x} vs {y}"
        );
    }
}

const S_DIM: usize = 7;
const A_DIM: usize = 3;

/// A ScoreNet small enough for exact comparisons, on `S_DIM` / `A_DIM`.
fn small_score_net(rng: &mut Rng) -> ScoreNet {
    let spec = BehaviorSpec {
        fourier: 16,
        cond: 32,
        hidden: 64,
        blocks: 3,
        ff: 128,
    };
    ScoreNet::init(spec, S_DIM, A_DIM, rng)
}

#[test]
fn packed_score_net_equals_forward_with_repeated_time_and_state() {
    let mut rng = Rng::new(3);
    let (s_dim, a_dim, batch) = (S_DIM, A_DIM, 20);
    let net = small_score_net(&mut rng);
    let x = randn(a_dim, batch, &mut rng);
    let s: Vec<f32> = (0..s_dim).map(|_| rng.normal()).collect();
    let packed = net.pack();
    let mut scratch = ScoreNetScratch::new(&packed, batch);
    for t in [0.02f32, 0.37, 0.98] {
        let states = Mat::from_fn(s_dim, batch, |r, _| s[r]);
        let expected = net.forward(&x, &vec![t; batch], &states);
        let got = packed.forward_into(&x, t, &s, &mut scratch);
        assert_close(got, &expected, &format!("t = {t}"));
    }
}

#[test]
fn the_tapeless_score_net_forward_equals_the_taped_one() {
    let mut rng = Rng::new(5);
    let (s_dim, a_dim, batch) = (S_DIM, A_DIM, 33);
    let net = small_score_net(&mut rng);
    let x = randn(a_dim, batch, &mut rng);
    let s = randn(s_dim, batch, &mut rng);
    let t: Vec<f32> = (0..batch)
        .map(|j| 0.02 + 0.96 * j as f32 / batch as f32)
        .collect();
    let taped = net.forward_tape(&x, &t, &s, None).output;
    assert_close(&net.forward(&x, &t, &s), &taped, "eval forward");
}

#[test]
fn packed_mlp_equals_forward() {
    let mut rng = Rng::new(4);
    let net = Mlp::init(
        &[9, 32, 32, 1],
        Activation::Relu,
        Activation::Identity,
        &mut rng,
    );
    let x = randn(9, 17, &mut rng);
    let packed = net.pack();
    let mut scratch = MlpScratch::new(&packed, 17);
    let expected = net.forward(&x);
    assert_close(packed.forward_into(&x, &mut scratch), &expected, "mlp");
}

#[test]
fn plain_weights_round_trip_every_network() {
    let mut rng = Rng::new(6);
    let net = small_score_net(&mut rng);
    assert_eq!(ScoreNet::from_weights(&net.to_weights()), net);
    let critic = srpo_nn::nets::IqlCritic::init(
        srpo_model_format::CriticSpec::default(),
        S_DIM,
        A_DIM,
        &mut rng,
    );
    let c = critic
        .to_component(S_DIM, A_DIM)
        .unwrap_or_else(|e| panic!("{e}"));
    let back = srpo_nn::nets::IqlCritic::from_component(&c, S_DIM, A_DIM)
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(back, critic);
}
