//! Spec §12's closed-form checks of the SRPO gradient: the analytic Gaussian-mixture noise
//! predictor stands in for the behaviour model, Q(a) = −‖a − a_tar‖², and a free action point
//! descends the expected action-space gradient E_{t,ε}[ω ε*(α a + σ ε, t)] − β ∇Q. The
//! expectation is deterministic quadrature: midpoint rule in t, Gauss–Hermite in ε.

use nalgebra::{DMatrix, SymmetricEigen};
use srpo_nn::mixture::GaussianMixture;
use srpo_nn::tensor::Mat;
use srpo_nn::vp::VpSchedule;
use srpo_train::stages::policy::{
    ActionCritic, GuidanceNorm, SrpoConfig, Twin, Weighting, action_grad, weights,
};

/// Quadrature points (t, z, weight).
type Grid = [(f32, f32, f64)];
/// ω(t).
type Omega<'a> = &'a dyn Fn(f32) -> f32;

struct Quadratic {
    target: f32,
}

impl ActionCritic for Quadratic {
    fn dq_da(&self, a: &Mat, _s: &Mat, _twin: Twin) -> (Mat, f32) {
        let g = a.map(|a| -2.0 * (a - self.target));
        let q = a.iter().map(|a| -(a - self.target).powi(2)).sum::<f32>() / a.ncols() as f32;
        (g, q)
    }
}

/// Probabilists' Gauss–Hermite nodes and weights (Golub–Welsch), weights summing to 1.
fn gauss_hermite(n: usize) -> Vec<(f64, f64)> {
    let j = DMatrix::from_fn(n, n, |r, c| {
        if r.abs_diff(c) == 1 {
            (r.max(c) as f64).sqrt()
        } else {
            0.0
        }
    });
    let e = SymmetricEigen::new(j);
    (0..n)
        .map(|k| (e.eigenvalues[k], e.eigenvectors[(0, k)].powi(2)))
        .collect()
}

/// The quadrature grid: (t, z, quadrature weight) over t ∈ [lo, hi] (one point if lo == hi).
fn grid(lo: f32, hi: f32, nt: usize, nz: usize) -> Vec<(f32, f32, f64)> {
    let gh = gauss_hermite(nz);
    let ts: Vec<f32> = if lo == hi {
        vec![lo]
    } else {
        (0..nt)
            .map(|i| lo + (hi - lo) * (i as f32 + 0.5) / nt as f32)
            .collect()
    };
    let mut out = Vec::new();
    for &t in &ts {
        for &(z, w) in &gh {
            out.push((t, z as f32, w / ts.len() as f64));
        }
    }
    out
}

/// Descends the expected SRPO gradient from `a0` until it stops moving; returns the point.
fn fixed_point(
    mix: &GaussianMixture,
    beta: f32,
    a_tar: f32,
    a0: f32,
    pts: &[(f32, f32, f64)],
    omega: &dyn Fn(f32) -> f32,
) -> f32 {
    let n = pts.len();
    let t: Vec<f32> = pts.iter().map(|p| p.0).collect();
    let z = Mat::from_fn(1, n, |_, j| pts[j].1);
    let w: Vec<f32> = t.iter().map(|&t| omega(t)).collect();
    let s = Mat::zeros(1, n);
    let cfg = SrpoConfig {
        beta,
        weighting: Weighting::Vds,
        baseline: false,
        guidance_norm: GuidanceNorm::Off,
        twin: Twin::Mean,
    };
    let critic = Quadratic { target: a_tar };
    let mut a = a0;
    for _ in 0..4000 {
        let out = action_grad(
            &Mat::from_element(1, n, a),
            &s,
            &t,
            &z,
            &w,
            mix,
            &critic,
            &cfg,
        );
        let g: f64 = (0..n)
            .map(|j| pts[j].2 * f64::from(out.action_grad[(0, j)]))
            .sum();
        let step = 0.5 * g as f32;
        a -= step;
        if step.abs() < 1e-7 {
            break;
        }
    }
    a
}

fn vds(t: f32) -> f32 {
    weights(Weighting::Vds, &[t])[0]
}

#[test]
fn single_gaussian_fixed_point_matches_the_closed_form() {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../testdata/toy_constants.json"
    ))
    .expect("constants");
    let consts: serde_json::Value = serde_json::from_str(&text).expect("json");
    let pts = grid(0.02, 0.98, 192, 24);
    for (s, key) in [(0.1, "0.1"), (0.5, "0.5"), (1.0, "1.0")] {
        let c = consts["c_sigma2_weight"][key].as_f64().expect("c");
        let mix = GaussianMixture {
            means: vec![vec![1.0]],
            weights: vec![1.0],
            std: s,
        };
        let (m, beta, a_tar) = (1.0, 0.05, 3.0);
        let want = (c * m + 2.0 * beta * a_tar) / (c + 2.0 * beta);
        let got = fixed_point(&mix, beta as f32, a_tar as f32, 0.0, &pts, &vds);
        assert!(
            (f64::from(got) - want).abs() < 1e-3,
            "s = {s}: fixed point {got}, closed form {want}"
        );
    }
}

#[test]
fn bimodal_values_show_mode_seeking_and_the_ensemble_bias() {
    let mix = GaussianMixture {
        means: vec![vec![2.0], vec![-2.0]],
        weights: vec![0.5, 0.5],
        std: 0.25,
    };
    let vp = VpSchedule::default();
    // pure KL at t = 0.02: ω = σ/α there
    let kl = |t: f32| {
        let (a, s) = vp.alpha_sigma_f32(t);
        s / a
    };
    let at_002 = grid(0.02, 0.02, 1, 32);
    let ensemble = grid(0.02, 0.98, 192, 32);
    let cases: [(&Grid, Omega, f32, f32, f32); 6] = [
        (&at_002, &kl, 0.0, 1.0, 2.0),
        (&at_002, &kl, 0.0, -1.0, -2.0),
        (&at_002, &kl, 0.05, 1.0, 0.9337),
        (&at_002, &kl, 0.2, 1.0, 0.3592),
        (&ensemble, &vds, 0.0, 1.0, 0.7861),
        (&ensemble, &vds, 0.0, -1.0, -0.7861),
    ];
    for (pts, omega, beta, a0, want) in cases {
        let got = fixed_point(&mix, beta, 0.0, a0, pts, omega);
        assert!(
            (got - want).abs() < 1e-3,
            "beta {beta} from {a0}: {got}, spec {want}"
        );
    }
    let got = fixed_point(&mix, 0.05, 0.0, 1.0, &ensemble, &vds);
    assert!(
        got.abs() < 0.02,
        "β ≥ 0.05 with the σ² ensemble lands near 0: {got}"
    );
}
