//! The samplers against an analytic behaviour model: with the exact ε* of a Gaussian mixture
//! they must reproduce its moments, DPM-Solver at 15 NFE must follow the probability-flow ODE
//! solved with fine steps, and each selection rule must pick what it promises.

use srpo_diffusion::dpm_solver::{Plan, T_END, T_START};
use srpo_diffusion::model::{EpsModel, QuadraticQ};
use srpo_diffusion::{DiffusionPolicy, SampleError, SamplerConfig, SamplerKind};
use srpo_infer::Mat;
use srpo_infer::mixture::GaussianMixture;
use srpo_infer::rng::Rng;
use srpo_infer::vp::VpSchedule;

/// A bimodal 1D behaviour: 30 % at −0.5, 70 % at +0.4, each with std 0.1.
fn bimodal() -> GaussianMixture {
    GaussianMixture {
        means: vec![vec![-0.5], vec![0.4]],
        weights: vec![0.3, 0.7],
        std: 0.1,
    }
}

struct Moments {
    mean: f64,
    var: f64,
    /// Fraction above 0 (the heavier, right mode).
    right: f64,
    /// Mean of each mode's samples.
    left_mean: f64,
    right_mean: f64,
}

fn moments(x: &Mat) -> Moments {
    let v: Vec<f64> = x.iter().map(|v| f64::from(*v)).collect();
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
    let side = |pos: bool| {
        let xs: Vec<f64> = v.iter().copied().filter(|x| (*x > 0.0) == pos).collect();
        (
            xs.len() as f64,
            xs.iter().sum::<f64>() / xs.len().max(1) as f64,
        )
    };
    let ((nr, right_mean), (_, left_mean)) = (side(true), side(false));
    Moments {
        mean,
        var,
        right: nr / n,
        left_mean,
        right_mean,
    }
}

fn sampler(
    kind: SamplerKind,
    steps: usize,
    n: usize,
    threads: usize,
    seed: u64,
) -> DiffusionPolicy<GaussianMixture, QuadraticQ> {
    sampler_with(SamplerConfig {
        candidates: n,
        steps,
        threads,
        seed,
        ..SamplerConfig::new(kind)
    })
}

fn sampler_with(config: SamplerConfig) -> DiffusionPolicy<GaussianMixture, QuadraticQ> {
    // steep enough that softmax(Q) prefers the best mode clearly
    let q = QuadraticQ {
        target: vec![0.4],
        scale: 50.0,
    };
    DiffusionPolicy::new(bimodal(), q, 1, 1, config).expect("sampler")
}

// exact: mean 0.3·(−0.5) + 0.7·0.4 = 0.13; var 0.01 + 0.3·0.7·0.9² = 0.1801; P(x > 0) ≈ 0.7
const MEAN: f64 = 0.13;
const VAR: f64 = 0.1801;
const RIGHT: f64 = 0.7;

/// Samples 20,000 candidates and compares their moments with the mixture's.
fn check(config: SamplerConfig, tol_mean: f64, tol_var: f64, tol_right: f64) {
    let s = sampler_with(SamplerConfig {
        candidates: 20_000,
        threads: 2,
        seed: 7,
        ..config
    });
    let (x, _) = s.candidates(&[0.0]).expect("sample");
    let m = moments(&x);
    let what = format!(
        "{} T={} clip {}: mean {:.4} var {:.4} right {:.4} mode means {:.3} {:.3}",
        config.kind.name(),
        config.steps,
        config.clip_sampler,
        m.mean,
        m.var,
        m.right,
        m.left_mean,
        m.right_mean
    );
    eprintln!("{what}");
    assert!((m.mean - MEAN).abs() < tol_mean, "{what}");
    assert!((m.var - VAR).abs() < tol_var, "{what}");
    assert!((m.right - RIGHT).abs() < tol_right, "{what}");
    // each mode where it belongs (its samples' mean; ±0.05 of −0.5 and +0.4)
    assert!(
        (m.left_mean + 0.5).abs() < 0.05 && (m.right_mean - 0.4).abs() < 0.05,
        "{what}"
    );
}

fn steps(kind: SamplerKind, steps: usize) -> SamplerConfig {
    SamplerConfig {
        steps,
        ..SamplerConfig::new(kind)
    }
}

#[test]
fn ddpm_samplers_reproduce_the_mixture_with_many_steps() {
    // 20,000 samples: sampling error of the mean ≈ 0.003, of P(x > 0) ≈ 0.003. IDQL's
    // per-step clip is off here: it cuts the N(0, 1) of the noisiest steps at ±1 and biases
    // every moment, by design
    let idql = SamplerConfig {
        clip_sampler: false,
        ..steps(SamplerKind::Idql, 200)
    };
    check(idql, 0.015, 0.01, 0.015);
    check(steps(SamplerKind::Dql, 200), 0.015, 0.01, 0.015);
}

#[test]
fn the_spec_step_counts_keep_the_mixture_modes_and_weights() {
    // T = 5 is coarse: the last DDPM step jumps from σ ≈ 0.44 straight to x̂₀ = E[x₀ | x_t],
    // which pulls both modes inwards (IDQL's own behaviour with an exact model; the per-sample
    // check below pins the algorithm). The weights and the sides survive
    for config in [steps(SamplerKind::Idql, 5), steps(SamplerKind::Dql, 5)] {
        let s = sampler_with(SamplerConfig {
            candidates: 20_000,
            seed: 7,
            ..config
        });
        let m = moments(&s.candidates(&[0.0]).expect("sample").0);
        let what = format!(
            "{}: right {:.3}, mode means {:.3} {:.3}",
            config.kind.name(),
            m.right,
            m.left_mean,
            m.right_mean
        );
        eprintln!("{what}");
        assert!((m.right - RIGHT).abs() < 0.05, "{what}");
        assert!(m.left_mean < -0.2 && m.right_mean > 0.2, "{what}");
    }
    check(steps(SamplerKind::Sfbc, 15), 0.015, 0.025, 0.015);
}

/// The time on SRPO's VP-SDE with α_t² = ᾱ, by bisection (independent of the crate's
/// closed form).
fn time_of(alpha_bar: f64) -> f64 {
    let vp = VpSchedule::default();
    let (mut lo, mut hi) = (0.0, 1.0);
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if vp.alpha(mid).powi(2) > alpha_bar {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

#[test]
fn ddpm_samples_follow_the_spec_formulas_sample_by_sample() {
    // §10.1 / §10.3 for T = 5, in f64 from the spec's β table, with the random numbers drawn
    // in the sampler's documented order (x_T, then each step's noise from k = T−1 down)
    let betas = [
        0.19587456,
        0.45881819,
        0.63578102,
        0.75487819,
        0.83503138f64,
    ];
    let mut ab = [0.0; 5];
    let mut acc = 1.0;
    for (a, b) in ab.iter_mut().zip(betas) {
        acc *= 1.0 - b;
        *a = acc;
    }
    let g = bimodal();
    let n = 64;
    for kind in [SamplerKind::Idql, SamplerKind::Dql] {
        let (got, _) = sampler(kind, 5, n, 1, 21)
            .candidates(&[0.0])
            .expect("sample");
        let mut rng = Rng::new(21);
        let mut x: Vec<f64> = (0..n).map(|_| f64::from(rng.normal())).collect();
        let mut z = vec![vec![0.0; n]; 5];
        for k in (0..5).rev() {
            z[k] = (0..n).map(|_| f64::from(rng.normal())).collect();
        }
        for k in (0..5).rev() {
            let t = time_of(ab[k]);
            let prev = if k == 0 { 1.0 } else { ab[k - 1] };
            for (j, xj) in x.iter_mut().enumerate() {
                // ε̂ through f32 as the sampler evaluates it
                let e = g.eps(&[f64::from(*xj as f32)], f64::from(t as f32))[0];
                let alpha = 1.0 - betas[k];
                *xj = match kind {
                    SamplerKind::Idql => {
                        let mut v = (*xj - betas[k] / (1.0 - ab[k]).sqrt() * e) / alpha.sqrt();
                        if k > 0 {
                            v += betas[k].sqrt() * z[k][j];
                        }
                        v.clamp(-1.0, 1.0)
                    }
                    _ => {
                        let x0 = ((*xj - (1.0 - ab[k]).sqrt() * e) / ab[k].sqrt()).clamp(-1.0, 1.0);
                        let mean = betas[k] * prev.sqrt() / (1.0 - ab[k]) * x0
                            + (1.0 - prev) * alpha.sqrt() / (1.0 - ab[k]) * *xj;
                        let var = betas[k] * (1.0 - prev) / (1.0 - ab[k]);
                        if k > 0 {
                            mean + var.sqrt() * z[k][j]
                        } else {
                            mean
                        }
                    }
                };
            }
        }
        for (j, (g, r)) in got.iter().zip(&x).enumerate() {
            let r = r.clamp(-1.0, 1.0);
            assert!(
                (f64::from(*g) - r).abs() < 1e-4,
                "{} sample {j}: {g} vs {r}",
                kind.name()
            );
        }
    }
}

/// Runs a DPM-Solver plan from `x_t` (at t = 1) with the exact ε* of `g`.
fn solve(g: &GaussianMixture, plan: &Plan, x_t: &Mat) -> Mat {
    let n = x_t.ncols();
    let mut x = x_t.clone();
    let mut evals: Vec<Mat> = (0..3).map(|_| Mat::zeros(1, n)).collect();
    let mut tmp = Mat::zeros(1, n);
    plan.run(&mut x, &mut evals, &mut tmp, |x, t, out| {
        g.eps_into(x, t, &[], &mut (), out)
    });
    x
}

fn mean_abs(a: &Mat, b: &Mat) -> f64 {
    let s: f64 = a
        .iter()
        .zip(b.iter())
        .map(|(x, y)| f64::from((x - y).abs()))
        .sum();
    s / a.len() as f64
}

fn noise(n: usize, seed: u64) -> Mat {
    let mut rng = Rng::new(seed);
    Mat::from_fn(1, n, |_, _| rng.normal())
}

#[test]
fn dpm_solver_follows_the_closed_form_flow_of_a_gaussian() {
    // data N(m, s²): the probability-flow ODE keeps z = (x_t − α_t m)/√(α_t² s² + σ_t²) fixed
    let (m, sd) = (0.3, 0.2);
    let g = GaussianMixture {
        means: vec![vec![m]],
        weights: vec![1.0],
        std: sd,
    };
    let vp = VpSchedule::default();
    let x_t = noise(500, 12);
    let scale = |t: f64| ((vp.alpha(t) * sd).powi(2) + vp.sigma(t).powi(2)).sqrt();
    let exact = x_t.map(|x| {
        let z = (f64::from(x) - vp.alpha(T_START) * m) / scale(T_START);
        (vp.alpha(T_END) * m + scale(T_END) * z) as f32
    });
    let errors: Vec<f64> = (1..=3)
        .map(|order| mean_abs(&solve(&g, &Plan::singlestep(15, order), &x_t), &exact))
        .collect();
    eprintln!("gaussian, 15 NFE, orders 1-3: {errors:?}");
    // SfBC's time-uniform grid leaves one first-order step over t ∈ [0.068, 0.001] (λ from
    // 1.5 to 4.6), where this Gaussian's flow bends: at 15 NFE a sample lands a few
    // hundredths off; the higher orders still help, and the solver converges with steps
    assert!(errors[2] < 0.06, "order 3: {errors:?}");
    assert!(errors[2] < errors[0] && errors[1] < errors[0], "{errors:?}");
    let e60 = mean_abs(&solve(&g, &Plan::singlestep(60, 3), &x_t), &exact);
    assert!(e60 < 5e-3, "60 steps: {e60}");
    let fine = mean_abs(&solve(&g, &Plan::singlestep(300, 3), &x_t), &exact);
    assert!(fine < 1e-3, "300 steps: {fine}");
}

#[test]
fn dpm_solver_15_nfe_matches_a_fine_step_reference_on_the_mixture() {
    let g = bimodal();
    let x_t = noise(4000, 11);
    let fine = solve(&g, &Plan::singlestep(600, 3), &x_t);
    // the reference itself: first order with five times the steps agrees
    let euler = solve(&g, &Plan::singlestep(3000, 1), &x_t);
    assert!(
        mean_abs(&fine, &euler) < 1e-3,
        "{}",
        mean_abs(&fine, &euler)
    );
    let fast = solve(&g, &Plan::singlestep(15, 3), &x_t);
    let e = mean_abs(&fast, &fine);
    let (mf, mr) = (moments(&fast), moments(&fine));
    eprintln!(
        "mixture, 15 NFE vs 600: mean |Δ| {e:.4}; mean {:.4}/{:.4} var {:.4}/{:.4} right {:.4}/{:.4}",
        mf.mean, mr.mean, mf.var, mr.var, mf.right, mr.right
    );
    // as on the Gaussian: samples a few hundredths off, the distribution kept
    assert!(e < 0.05, "15 NFE vs fine: mean |Δ| {e}");
    assert!((mf.mean - mr.mean).abs() < 0.01, "mean");
    assert!((mf.var - mr.var).abs() < 0.025, "var");
    assert!((mf.right - mr.right).abs() < 0.01, "right");
}

#[test]
fn each_selection_rule_lands_on_the_best_mode() {
    // the critic prefers +0.4: argmax, softmax(100 Q) top-4 average and softmax(Q) draws
    for kind in SamplerKind::ALL {
        let s = sampler(kind, kind.default_steps(), kind.default_candidates(), 1, 3);
        let mut near = 0;
        let trials = 200;
        for _ in 0..trials {
            let mut a = [0.0f32];
            s.act(&[0.0], &mut a).expect("act");
            assert!(a[0].is_finite() && a[0].abs() <= 1.0);
            near += usize::from((a[0] - 0.4).abs() < 0.25);
        }
        assert!(
            near as f64 / trials as f64 >= 0.95,
            "{}: {near}/{trials} near the best mode",
            kind.name()
        );
    }
}

#[test]
fn samples_depend_on_the_seed_only_not_on_the_threads() {
    for kind in SamplerKind::ALL {
        let (one, _) = sampler(kind, kind.default_steps(), 37, 1, 5)
            .candidates(&[0.0])
            .expect("1");
        let (three, _) = sampler(kind, kind.default_steps(), 37, 3, 5)
            .candidates(&[0.0])
            .expect("3");
        let (other, _) = sampler(kind, kind.default_steps(), 37, 1, 6)
            .candidates(&[0.0])
            .expect("seed");
        assert_eq!(one, three, "{}", kind.name());
        assert_ne!(one, other, "{}", kind.name());
    }
}

#[test]
fn bad_shapes_and_configs_are_typed_errors() {
    let s = sampler(SamplerKind::Idql, 5, 8, 2, 0);
    let mut a = [0.0f32];
    assert!(matches!(
        s.act(&[0.0, 1.0], &mut a),
        Err(SampleError::ObsLen {
            expected: 1,
            got: 2
        })
    ));
    assert!(matches!(
        s.act(&[0.0], &mut [0.0; 2]),
        Err(SampleError::ActLen {
            expected: 1,
            got: 2
        })
    ));
    s.act(&[0.0], &mut a).expect("still fine");
    for (n, steps, threads) in [(0, 5, 1), (8, 0, 1), (8, 5, 0)] {
        let config = SamplerConfig {
            candidates: n,
            steps,
            threads,
            ..SamplerConfig::new(SamplerKind::Idql)
        };
        let q = QuadraticQ {
            target: vec![0.0],
            scale: 1.0,
        };
        let r = DiffusionPolicy::new(bimodal(), q, 1, 1, config);
        assert!(matches!(r, Err(SampleError::Config(_))));
    }
}
