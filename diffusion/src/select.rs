//! How each baseline picks its action among the N candidates (spec §10).

/// IDQL: the candidate of highest Q (the first one on ties; NaN never wins).
pub fn argmax(q: &[f32]) -> usize {
    let mut best = 0;
    for (i, v) in q.iter().enumerate() {
        if *v > q[best] || q[best].is_nan() {
            best = i;
        }
    }
    best
}

/// Softmax weights of `scale·q` into `w` (f64, max-subtracted so nothing overflows).
fn softmax(q: &[f32], scale: f64, w: &mut [f64]) {
    let top = q
        .iter()
        .map(|v| scale * f64::from(*v))
        .fold(f64::MIN, f64::max);
    for (w, v) in w.iter_mut().zip(q) {
        *w = (scale * f64::from(*v) - top).exp();
    }
}

/// Draws an index with probability proportional to `w`, given a uniform `u` in [0, 1).
fn draw(w: &[f64], u: f64) -> usize {
    let total: f64 = w.iter().sum();
    let mut acc = 0.0;
    let goal = u * total;
    let mut last = 0;
    for (i, wi) in w.iter().enumerate() {
        if *wi > 0.0 {
            last = i;
            acc += wi;
            if goal < acc {
                return i;
            }
        }
    }
    last
}

/// Diffusion-QL: one candidate drawn from softmax(Q) with the uniform `u`; `w` is scratch of
/// the same length as `q`.
pub fn softmax_sample(q: &[f32], u: f64, w: &mut [f64]) -> usize {
    softmax(q, 1.0, w);
    draw(w, u)
}

/// SfBC: `picks.len()` distinct candidates drawn without replacement from softmax(`scale`·Q),
/// one uniform of `u` per draw, into `picks`. As SfBC does, the logits are first capped at the
/// `picks.len()`-th largest plus 40, so that every draw has candidates of non-zero weight left
/// however peaked Q is. `w` and `sorted` are scratch of the length of `q`.
pub fn softmax_without_replacement(
    q: &[f32],
    scale: f64,
    u: &[f64],
    w: &mut [f64],
    sorted: &mut [f64],
    picks: &mut [usize],
) {
    let k = picks.len().min(q.len());
    for (s, v) in sorted.iter_mut().zip(q) {
        *s = scale * f64::from(*v);
    }
    sorted.sort_unstable_by(|a, b| b.total_cmp(a));
    let cap = sorted[k.saturating_sub(1)] + 40.0;
    let top = sorted[0].min(cap);
    for (w, v) in w.iter_mut().zip(q) {
        *w = ((scale * f64::from(*v)).min(cap) - top).exp();
    }
    for (pick, u) in picks.iter_mut().zip(u).take(k) {
        let i = draw(w, *u);
        *pick = i;
        w[i] = 0.0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn argmax_takes_the_best_and_ignores_nan() {
        assert_eq!(argmax(&[0.1, 3.0, -2.0, 3.0]), 1);
        assert_eq!(argmax(&[f32::NAN, 1.0, 0.5]), 1);
    }

    #[test]
    fn softmax_sample_frequencies_follow_the_weights() {
        let q = [0.0f32, (2.0f32).ln(), (5.0f32).ln()];
        let mut w = [0.0; 3];
        let mut counts = [0usize; 3];
        let n = 8000;
        for i in 0..n {
            let u = (i as f64 + 0.5) / n as f64;
            counts[softmax_sample(&q, u, &mut w)] += 1;
        }
        // weights 1 : 2 : 5 of 8
        for (c, p) in counts.iter().zip([1.0, 2.0, 5.0]) {
            assert!((*c as f64 / n as f64 - p / 8.0).abs() < 1e-3, "{counts:?}");
        }
    }

    #[test]
    fn without_replacement_draws_distinct_candidates_even_when_q_is_peaked() {
        // scale 100 on Q differences of 10: e^-1000 would underflow without the cap
        let q = [0.0f32, 10.0, -10.0, 20.0, 5.0];
        let (mut w, mut sorted, mut picks) = ([0.0; 5], [0.0; 5], [0usize; 4]);
        softmax_without_replacement(
            &q,
            100.0,
            &[0.3, 0.3, 0.3, 0.3],
            &mut w,
            &mut sorted,
            &mut picks,
        );
        let mut p = picks.to_vec();
        p.sort_unstable();
        // four distinct draws, and the four best: the cap puts the top three on equal
        // weight, the fourth e^-40 below them and the worst out of reach
        assert_eq!(p, [0, 1, 3, 4], "{picks:?}");
    }
}
