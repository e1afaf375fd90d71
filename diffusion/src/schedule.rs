//! The discrete DDPM schedule IDQL and Diffusion-QL sample with (spec §10.1, "vp" betas), and
//! where each of its steps sits on the continuous VP-SDE of SRPO's behaviour model.

use srpo_infer::vp::VpSchedule;

/// IDQL's β_min.
const B_MIN: f64 = 0.1;
/// IDQL's β_max.
const B_MAX: f64 = 10.0;

/// A T-step DDPM schedule, index k = 0 … T−1 (k = T−1 is the noisiest).
#[derive(Debug, Clone, PartialEq)]
pub struct Ddpm {
    /// β_k = 1 − α_k.
    pub betas: Vec<f64>,
    /// α_k.
    pub alphas: Vec<f64>,
    /// ᾱ_k = Π_{i ≤ k} α_i.
    pub alpha_bars: Vec<f64>,
    /// Posterior variance β̃_k = β_k (1 − ᾱ_{k−1}) / (1 − ᾱ_k), ᾱ_{−1} = 1.
    pub posterior_variance: Vec<f64>,
    /// The continuous time with α_t² = ᾱ_k: where the behaviour model is evaluated at step k.
    pub times: Vec<f64>,
}

impl Ddpm {
    /// IDQL's "vp" schedule with `steps` steps: α_k = exp(−b_min/T − ½(b_max − b_min)(2k + 1)/T²)
    /// for k = 0 … T−1 (the spec's t = k + 1).
    pub fn vp(steps: usize) -> Self {
        let tt = steps as f64;
        let alphas: Vec<f64> = (1..=steps)
            .map(|t| {
                let t = t as f64;
                (-B_MIN / tt - 0.5 * (B_MAX - B_MIN) * (2.0 * t - 1.0) / (tt * tt)).exp()
            })
            .collect();
        let betas: Vec<f64> = alphas.iter().map(|a| 1.0 - a).collect();
        let alpha_bars: Vec<f64> = alphas
            .iter()
            .scan(1.0, |acc, a| {
                *acc *= a;
                Some(*acc)
            })
            .collect();
        let posterior_variance = (0..steps)
            .map(|k| {
                let prev = if k == 0 { 1.0 } else { alpha_bars[k - 1] };
                betas[k] * (1.0 - prev) / (1.0 - alpha_bars[k])
            })
            .collect();
        let vp = VpSchedule::default();
        let times = alpha_bars
            .iter()
            .map(|&ab| vp.time_for_alpha_bar(ab))
            .collect();
        Ddpm {
            betas,
            alphas,
            alpha_bars,
            posterior_variance,
            times,
        }
    }

    /// Number of steps T.
    pub fn steps(&self) -> usize {
        self.betas.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f64], b: &[f64], tol: f64, what: &str) {
        assert_eq!(a.len(), b.len(), "{what}");
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() <= tol, "{what}: {a:?} vs {b:?}");
        }
    }

    #[test]
    fn t5_matches_the_spec_reference_values() {
        let d = Ddpm::vp(5);
        // §10.1 and §10.3 [derived]
        close(
            &d.betas,
            &[0.19587456, 0.45881819, 0.63578102, 0.75487819, 0.83503138],
            1e-8,
            "β",
        );
        close(
            &d.alpha_bars,
            &[0.80412544, 0.43517806, 0.15850011, 0.03885183, 0.00640933],
            1e-8,
            "ᾱ",
        );
        close(
            &d.posterior_variance,
            &[0.0, 0.15911, 0.42674, 0.66091, 0.80777],
            1e-5,
            "β̃",
        );
    }

    #[test]
    fn step_times_carry_the_step_noise_levels() {
        let d = Ddpm::vp(5);
        let vp = VpSchedule::default();
        for (t, ab) in d.times.iter().zip(&d.alpha_bars) {
            assert!((vp.alpha(*t).powi(2) - ab).abs() < 1e-12);
        }
        assert!(d.times.windows(2).all(|w| w[0] < w[1]), "{:?}", d.times);
    }
}
