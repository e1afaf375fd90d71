//! The analytic optimal noise predictor of a Gaussian-mixture behaviour (spec §12):
//! for μ = Σ_k w_k N(m_k, s² I), p_t = Σ_k w_k N(α_t m_k, (α_t² s² + σ_t²) I) and
//! ε*(x, t) = −σ_t ∇ log p_t(x) = σ_t Σ_k r_k(x) (x − α_t m_k)/(α_t² s² + σ_t²), with r_k the
//! posterior responsibilities. Used to test SRPO's gradient and the diffusion samplers
//! without a trained network. The state is ignored.

use crate::vp::VpSchedule;

/// An isotropic Gaussian mixture over actions.
#[derive(Debug, Clone, PartialEq)]
pub struct GaussianMixture {
    /// Component means, each of the action width.
    pub means: Vec<Vec<f64>>,
    /// Component weights (need not be normalised).
    pub weights: Vec<f64>,
    /// Shared per-dimension standard deviation.
    pub std: f64,
}

impl GaussianMixture {
    /// ε*(x, t) for one point, in f64.
    pub fn eps(&self, x: &[f64], t: f64) -> Vec<f64> {
        let vp = VpSchedule::default();
        let (al, si) = (vp.alpha(t), vp.sigma(t));
        let var = al * al * self.std * self.std + si * si;
        let logits: Vec<f64> = self
            .means
            .iter()
            .zip(&self.weights)
            .map(|(m, w)| {
                let d2: f64 = x.iter().zip(m).map(|(x, m)| (x - al * m).powi(2)).sum();
                w.ln() - d2 / (2.0 * var)
            })
            .collect();
        let top = logits.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let r: Vec<f64> = logits.iter().map(|l| (l - top).exp()).collect();
        let total: f64 = r.iter().sum();
        (0..x.len())
            .map(|i| {
                self.means
                    .iter()
                    .zip(&r)
                    .map(|(m, r)| r / total * (x[i] - al * m[i]))
                    .sum::<f64>()
                    * si
                    / var
            })
            .collect()
    }
}
