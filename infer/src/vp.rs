//! The VP-SDE forward process SRPO's behaviour model is trained on (§2 of the spec):
//! β(t) = β0 + t(β1 − β0), β0 = 0.1, β1 = 20, `x_t = α_t x_0 + σ_t z`.

/// Linear-β VP schedule.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VpSchedule {
    /// β at t = 0.
    pub beta_0: f64,
    /// β at t = 1.
    pub beta_1: f64,
}

impl Default for VpSchedule {
    fn default() -> Self {
        VpSchedule {
            beta_0: 0.1,
            beta_1: 20.0,
        }
    }
}

impl VpSchedule {
    /// log α_t = −(β1 − β0) t²/4 − β0 t/2.
    pub fn log_alpha(&self, t: f64) -> f64 {
        -(self.beta_1 - self.beta_0) * t * t / 4.0 - self.beta_0 * t / 2.0
    }

    /// α_t.
    pub fn alpha(&self, t: f64) -> f64 {
        self.log_alpha(t).exp()
    }

    /// σ_t = √(1 − α_t²).
    pub fn sigma(&self, t: f64) -> f64 {
        (1.0 - self.alpha(t).powi(2)).sqrt()
    }

    /// Half the log-SNR, λ_t = log α_t − log σ_t (DPM-Solver's time variable).
    pub fn lambda(&self, t: f64) -> f64 {
        let la = self.log_alpha(t);
        la - 0.5 * (-(2.0 * la).exp_m1()).ln()
    }

    /// The time whose −2 log α_t is `l` (so α_t² = e^−l): the root of
    /// (β1 − β0) t²/2 + β0 t − l = 0, in the cancellation-free form.
    fn time_for_neg_log_alpha2(&self, l: f64) -> f64 {
        let d = self.beta_1 - self.beta_0;
        2.0 * l / (self.beta_0 + (self.beta_0 * self.beta_0 + 2.0 * d * l).sqrt())
    }

    /// The time whose α_t² is `alpha_bar` (a discrete DDPM step's noise level on this
    /// continuous schedule).
    pub fn time_for_alpha_bar(&self, alpha_bar: f64) -> f64 {
        self.time_for_neg_log_alpha2(-alpha_bar.ln())
    }

    /// The time whose λ_t is `lambda` (inverse of [`VpSchedule::lambda`]).
    pub fn time_for_lambda(&self, lambda: f64) -> f64 {
        // −2 log α = log(1 + e^{−2λ}), computed without overflow for very negative λ
        let x = -2.0 * lambda;
        let l = if x > 30.0 {
            x + (-x).exp().ln_1p()
        } else {
            x.exp().ln_1p()
        };
        self.time_for_neg_log_alpha2(l)
    }

    /// `(α_t, σ_t)` in f32 for a batch of times, computed as upstream does: in f32, σ from
    /// α through `sqrt(1 − α²)`.
    pub fn alpha_sigma_f32(&self, t: f32) -> (f32, f32) {
        let (b0, b1) = (self.beta_0 as f32, self.beta_1 as f32);
        let log_alpha = -(b1 - b0) * t * t / 4.0 - b0 * t / 2.0;
        let alpha = log_alpha.exp();
        (alpha, (1.0 - alpha * alpha).sqrt())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_spec_reference_table() {
        let vp = VpSchedule::default();
        // t, α, σ, σ², α/σ from §2
        let table = [
            (0.001, 0.99994503, 0.01048542, 0.00010994, 95.3653),
            (0.02, 0.99701447, 0.07721499, 0.00596216, 12.9122),
            (0.1, 0.94672180, 0.32205254, 0.10371784, 2.93965),
            (0.25, 0.72365719, 0.69015960, 0.47632028, 1.04854),
            (0.5, 0.28118288, 0.95965420, 0.92093619, 0.293004),
            (0.75, 0.05866350, 0.99827781, 0.99655859, 0.058765),
            (0.98, 0.00801060, 0.99996791, 0.99993583, 0.008011),
            (1.0, 0.00657159, 0.99997841, 0.99995681, 0.006572),
        ];
        for (t, a, s, s2, r) in table {
            let (va, vs) = (vp.alpha(t), vp.sigma(t));
            assert!((va - a).abs() < 1e-8, "alpha({t}) = {va}");
            assert!((vs - s).abs() < 1e-8, "sigma({t}) = {vs}");
            assert!((vs * vs - s2).abs() < 1e-8);
            // the table prints the ratio to 4–6 significant digits
            assert!(((va / vs) - r).abs() / r < 1e-4, "ratio({t})");
            // the inverses give the time back
            assert!(
                (vp.time_for_alpha_bar(va * va) - t).abs() < 1e-9,
                "t(ᾱ) at {t}"
            );
            assert!(
                (vp.time_for_lambda(vp.lambda(t)) - t).abs() < 1e-9,
                "t(λ) at {t}"
            );
            assert!((vp.lambda(t) - (va / vs).ln()).abs() < 1e-9, "λ({t})");
        }
    }
}
