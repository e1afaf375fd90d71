//! Ancestral DDPM reverse steps, applied in place to all candidates at once.

use srpo_infer::Mat;

use crate::schedule::Ddpm;

/// Which reverse step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variant {
    /// IDQL (spec §10.1): `x ← (x − (1 − α_k)/√(1 − ᾱ_k) ε̂)/√α_k`, plus `√β_k z` for k > 0,
    /// clipped to [−1, 1] after every step when `clip` (IDQL's `clip_sampler`, on upstream;
    /// it biases the samples' moments, since at high noise much of x_t lies outside ±1).
    Idql {
        /// Clip after every step.
        clip: bool,
    },
    /// Diffusion-QL (spec §10.3): x̂₀ from ε̂ clipped to [−1, 1], the posterior mean, plus
    /// the posterior standard deviation times z for k > 0 (log-variance clipped at 1e-20);
    /// the action is clipped once at the end ([`finish`]).
    DiffusionQl,
}

/// One reverse step k for every column of `x` given ε̂ `eps`; `noise` holds `x.len()`
/// standard normals (ignored at k = 0, but of that length all the same).
pub fn step(d: &Ddpm, variant: Variant, k: usize, x: &mut Mat, eps: &Mat, noise: &[f32]) {
    assert!(
        noise.len() == x.len() && eps.len() == x.len(),
        "ddpm step: x {}, ε̂ {}, noise {}",
        x.len(),
        eps.len(),
        noise.len()
    );
    let noisy = k > 0;
    match variant {
        Variant::Idql { clip } => {
            let inv_sqrt_alpha = (1.0 / d.alphas[k].sqrt()) as f32;
            let eps_coef = (d.betas[k] / (1.0 - d.alpha_bars[k]).sqrt()) as f32;
            let noise_std = d.betas[k].sqrt() as f32;
            for ((x, e), z) in x.iter_mut().zip(eps.iter()).zip(noise) {
                let mut v = inv_sqrt_alpha * (*x - eps_coef * e);
                if noisy {
                    v += noise_std * z;
                }
                *x = if clip { v.clamp(-1.0, 1.0) } else { v };
            }
        }
        Variant::DiffusionQl => {
            let ab = d.alpha_bars[k];
            let prev = if k == 0 { 1.0 } else { d.alpha_bars[k - 1] };
            let recip = (1.0 / ab).sqrt() as f32;
            let recip_m1 = (1.0 / ab - 1.0).sqrt() as f32;
            let c0 = (d.betas[k] * prev.sqrt() / (1.0 - ab)) as f32;
            let ct = ((1.0 - prev) * d.alphas[k].sqrt() / (1.0 - ab)) as f32;
            let std = (0.5 * d.posterior_variance[k].max(1e-20).ln()).exp() as f32;
            for ((x, e), z) in x.iter_mut().zip(eps.iter()).zip(noise) {
                let x0 = (recip * *x - recip_m1 * e).clamp(-1.0, 1.0);
                let mut v = c0 * x0 + ct * *x;
                if noisy {
                    v += std * z;
                }
                *x = v;
            }
        }
    }
}

/// The final clip to the action range (both variants; a no-op after IDQL's last step).
pub fn finish(x: &mut Mat) {
    x.iter_mut().for_each(|v| *v = v.clamp(-1.0, 1.0));
}
