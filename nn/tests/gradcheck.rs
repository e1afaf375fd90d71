//! Finite-difference checks of every explicit backward pass: each layer alone, then the whole
//! networks. Loss = Σ c ⊙ output with fixed random c, central differences in f64-accumulated
//! f32 arithmetic.

use srpo_model_format::{Activation, BehaviorSpec};
use srpo_nn::layers::{
    Dropout, GaussianFourier, LayerNorm, Linear, Param, activation_backward, activation_forward,
};
use srpo_nn::nets::{Mlp, ScoreNet};
use srpo_nn::rng::Rng;
use srpo_nn::tensor::Mat;

const H: f32 = 1e-2;

fn randn(rows: usize, cols: usize, rng: &mut Rng) -> Mat {
    Mat::from_fn(rows, cols, |_, _| rng.normal())
}

fn dot(a: &Mat, b: &Mat) -> f64 {
    a.iter()
        .zip(b.iter())
        .map(|(x, y)| f64::from(*x) * f64::from(*y))
        .sum()
}

fn close(fd: f64, an: f64, what: &str) {
    let tol = 2e-2 * fd.abs().max(an.abs()) + 2e-3;
    assert!(
        (fd - an).abs() <= tol,
        "{what}: finite difference {fd}, backward {an}"
    );
}

/// Checks d loss / d x[i] for a handful of entries of a matrix input.
fn check_input(x: &Mat, analytic: &Mat, loss: impl Fn(&Mat) -> f64, what: &str) {
    let n = x.len();
    for i in (0..n).step_by((n / 13).max(1)) {
        let (mut p, mut m) = (x.clone(), x.clone());
        p[i] += H;
        m[i] -= H;
        let fd = (loss(&p) - loss(&m)) / (2.0 * f64::from(H));
        close(fd, f64::from(analytic[i]), &format!("{what}[{i}]"));
    }
}

/// Checks every parameter gradient of a network on a handful of entries each.
fn check_params<N: Clone>(
    net: &N,
    params: fn(&mut N) -> Vec<&mut Param>,
    loss: impl Fn(&N) -> f64,
    what: &str,
) {
    let grads: Vec<Mat> = params(&mut net.clone())
        .iter()
        .map(|p| p.grad.clone())
        .collect();
    for (k, g) in grads.iter().enumerate() {
        let n = g.len();
        for i in (0..n).step_by((n / 5).max(1)) {
            let (mut p, mut m) = (net.clone(), net.clone());
            params(&mut p)[k].value[i] += H;
            params(&mut m)[k].value[i] -= H;
            let fd = (loss(&p) - loss(&m)) / (2.0 * f64::from(H));
            close(fd, f64::from(g[i]), &format!("{what} param {k}[{i}]"));
        }
    }
}

#[test]
fn linear_backward_matches_finite_differences() {
    let mut rng = Rng::new(1);
    let mut l = Linear::init(5, 7, &mut rng);
    let x = randn(7, 4, &mut rng);
    let c = randn(5, 4, &mut rng);
    l.backward_params(&x, &c);
    let dx = l.backward_input(&c);
    check_input(&x, &dx, |x| dot(&l.forward(x), &c), "linear dx");
    let loss = |l: &Linear| dot(&l.forward(&x), &c);
    check_params(&l, |l| l.params_mut().into(), loss, "linear");
}

#[test]
fn activation_backwards_match_finite_differences() {
    let mut rng = Rng::new(2);
    // keep ReLU inputs away from its kink so the difference quotient is defined
    let x = randn(6, 5, &mut rng).map(|v| if v.abs() < 0.1 { v + 0.3 } else { v * 3.0 });
    let c = randn(6, 5, &mut rng);
    for act in [
        Activation::Relu,
        Activation::Tanh,
        Activation::Mish,
        Activation::Identity,
    ] {
        let dx = activation_backward(act, &x, c.clone());
        check_input(
            &x,
            &dx,
            |x| dot(&activation_forward(act, x), &c),
            act.as_str(),
        );
    }
    // Mish far in the softplus threshold region and deep negative
    let big = Mat::from_column_slice(3, 1, &[25.0, -15.0, 19.5]);
    let cb = Mat::from_element(3, 1, 1.0);
    let dx = activation_backward(Activation::Mish, &big, cb.clone());
    check_input(
        &big,
        &dx,
        |x| dot(&activation_forward(Activation::Mish, x), &cb),
        "mish tails",
    );
}

#[test]
fn layer_norm_backward_matches_finite_differences() {
    let mut rng = Rng::new(3);
    let mut ln = LayerNorm::new(8);
    ln.weight.value = randn(8, 1, &mut rng);
    ln.bias.value = randn(8, 1, &mut rng);
    let x = randn(8, 3, &mut rng) * 2.0;
    let c = randn(8, 3, &mut rng);
    let (_, cache) = ln.forward(&x);
    let dx = ln.backward(&cache, &c);
    check_input(&x, &dx, |x| dot(&ln.forward(x).0, &c), "layer_norm dx");
    let loss = |ln: &LayerNorm| dot(&ln.forward(&x).0, &c);
    check_params(&ln, |l| l.params_mut().into(), loss, "layer_norm");
}

#[test]
fn dropout_backward_uses_the_forward_mask() {
    let mut rng = Rng::new(4);
    let d = Dropout { p: 0.25 };
    let x = randn(20, 30, &mut rng);
    let (y, mask) = d.forward_train(&x, &mut rng.clone());
    let dropped = mask.iter().filter(|m| **m == 0.0).count();
    assert!(
        (100..200).contains(&dropped),
        "about a quarter dropped: {dropped}"
    );
    let c = randn(20, 30, &mut rng);
    let dx = Dropout::backward(&mask, c.clone());
    check_input(&x, &dx, |x| dot(&x.component_mul(&mask), &c), "dropout dx");
    assert!((y - x.component_mul(&mask)).abs().max() == 0.0);
}

#[test]
fn fourier_backward_matches_finite_differences() {
    let mut rng = Rng::new(5);
    let f = GaussianFourier::init(6, 3.0, &mut rng);
    let t = [0.1f32, 0.5, 0.9];
    let c = randn(12, 3, &mut rng);
    let dt = f.backward(&t, &c);
    let tm = Mat::from_column_slice(1, 3, &t);
    let dtm = Mat::from_column_slice(1, 3, &dt);
    check_input(
        &tm,
        &dtm,
        |t| dot(&f.forward(t.as_slice()), &c),
        "fourier dt",
    );
}

#[test]
fn policy_mlp_backward_matches_finite_differences() {
    let mut rng = Rng::new(6);
    let mut net = Mlp::init(
        &[5, 16, 16, 3],
        Activation::Mish,
        Activation::Tanh,
        &mut rng,
    );
    let x = randn(5, 4, &mut rng);
    let c = randn(3, 4, &mut rng);
    let tape = net.forward_tape(x.clone());
    let dx = net.backward(&tape, &c, true).expect("asked for dx");
    check_input(&x, &dx, |x| dot(&net.forward(x), &c), "mlp dx");
    let frozen = net.input_grad(&tape, &c);
    assert!(
        (&frozen - &dx).abs().max() < 1e-6,
        "input_grad agrees with backward"
    );
    let loss = |n: &Mlp| dot(&n.forward(&x), &c);
    check_params(&net, Mlp::params_mut, loss, "mlp");
}

#[test]
fn score_net_backward_matches_finite_differences_with_dropout() {
    let mut rng = Rng::new(7);
    let spec = BehaviorSpec {
        fourier: 4,
        cond: 8,
        hidden: 12,
        blocks: 2,
        ff: 16,
    };
    let (obs, act, b) = (3, 2, 5);
    let mut net = ScoreNet::init(spec, obs, act, &mut rng);
    let x = randn(act, b, &mut rng);
    let s = randn(obs, b, &mut rng);
    let t: Vec<f32> = (0..b).map(|i| 0.1 + 0.15 * i as f32).collect();
    let c = randn(act, b, &mut rng);
    let mask_rng = rng.fork();
    let tape = net.forward_tape(&x, &t, &s, Some(&mut mask_rng.clone()));
    net.backward(&tape, &c);
    let loss = |n: &ScoreNet| {
        dot(
            &n.forward_tape(&x, &t, &s, Some(&mut mask_rng.clone()))
                .output,
            &c,
        )
    };
    check_params(&net, ScoreNet::params_mut, loss, "score_net");
}
