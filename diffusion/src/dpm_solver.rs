//! DPM-Solver (Lu et al. 2022) for a noise-prediction model on the VP-SDE, singlestep, as SfBC
//! calls it (spec §10.2): order 3, `time_uniform` steps from t = 1 to 1e-3, the steps grouped
//! into intervals of orders [3, …, 3, 2, 1] (15 NFE → [3, 3, 3, 3, 2, 1]). All coefficients are
//! computed once per plan, in f64.

use srpo_infer::Mat;
use srpo_infer::vp::VpSchedule;

/// Where SfBC starts (t = T = 1).
pub const T_START: f64 = 1.0;
/// Where SfBC stops.
pub const T_END: f64 = 1e-3;

/// One model evaluation inside an interval: at time `t`, from the point
/// `a·x + Σ c_i ε_i` built out of the interval's start `x` and the earlier evaluations.
#[derive(Debug, Clone, PartialEq)]
struct Eval {
    t: f32,
    /// Coefficient of the interval's start point.
    a: f32,
    /// Coefficients of ε̂ at the earlier evaluations of this interval.
    c: Vec<f32>,
}

/// One interval s → t of a given order: its evaluations and the update
/// `x_t = a·x_s + Σ c_i ε_i`.
#[derive(Debug, Clone, PartialEq)]
struct Interval {
    evals: Vec<Eval>,
    a: f32,
    c: Vec<f32>,
}

/// A precomputed singlestep DPM-Solver run.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    intervals: Vec<Interval>,
}

/// The per-interval orders DPM-Solver's singlestep mode uses for `steps` NFE at `order` ≤ 3.
pub fn orders(steps: usize, order: usize) -> Vec<usize> {
    match order {
        3 => {
            let k = steps / 3 + 1;
            let mut o = vec![3; k.saturating_sub(1)];
            match steps % 3 {
                0 => {
                    o.truncate(k.saturating_sub(2));
                    o.extend([2, 1]);
                }
                1 => o.push(1),
                _ => o.push(2),
            }
            o
        }
        2 => {
            let mut o = vec![2; steps / 2];
            if steps % 2 == 1 {
                o.push(1);
            }
            o
        }
        _ => vec![1; steps],
    }
}

impl Plan {
    /// A singlestep plan of `steps` model evaluations at `order` (1–3; more is treated as 3),
    /// `time_uniform` from [`T_START`] to [`T_END`]: the interval ends are the uniform grid's
    /// points at the cumulative sums of the orders, as DPM-Solver picks them.
    pub fn singlestep(steps: usize, order: usize) -> Self {
        let vp = VpSchedule::default();
        let orders = orders(steps.max(1), order.clamp(1, 3));
        let total: usize = orders.iter().sum();
        let grid = |i: usize| T_START + (T_END - T_START) * i as f64 / total as f64;
        let mut at = 0;
        let intervals = orders
            .iter()
            .map(|&o| {
                let (s, t) = (grid(at), grid(at + o));
                at += o;
                interval(&vp, s, t, o)
            })
            .collect();
        Plan { intervals }
    }

    /// Model evaluations per run.
    pub fn nfe(&self) -> usize {
        self.intervals.iter().map(|i| i.evals.len()).sum()
    }

    /// The highest order of any interval.
    pub fn max_order(&self) -> usize {
        self.intervals
            .iter()
            .map(|i| i.evals.len())
            .max()
            .unwrap_or(0)
    }

    /// Integrates `x` (at t = 1) down to [`T_END`] in place. `eps(x, t, out)` writes ε̂ at
    /// `(x, t)`; `evals` holds at least [`Plan::max_order`] buffers shaped like `x`, `tmp` one.
    pub fn run(
        &self,
        x: &mut Mat,
        evals: &mut [Mat],
        tmp: &mut Mat,
        mut eps: impl FnMut(&Mat, f32, &mut Mat),
    ) {
        for iv in &self.intervals {
            for (i, e) in iv.evals.iter().enumerate() {
                let (done, rest) = evals.split_at_mut(i);
                if i == 0 {
                    eps(x, e.t, &mut rest[0]);
                } else {
                    combine(tmp, e.a, x, &e.c, done);
                    eps(tmp, e.t, &mut rest[0]);
                }
            }
            combine(tmp, iv.a, x, &iv.c, &evals[..iv.evals.len()]);
            x.copy_from(tmp);
        }
    }
}

/// `out = a·x + Σ c_i e_i`.
fn combine(out: &mut Mat, a: f32, x: &Mat, c: &[f32], e: &[Mat]) {
    for (j, o) in out.iter_mut().enumerate() {
        let mut v = a * x[j];
        for (c, e) in c.iter().zip(e) {
            v += c * e[j];
        }
        *o = v;
    }
}

/// The coefficients of one singlestep interval s → t (DPM-Solver's `dpm_solver` variants with
/// r1 = 1/2 for order 2 and r1 = 1/3, r2 = 2/3 for order 3), rewritten as linear
/// combinations of the start point and the interval's ε̂ evaluations.
fn interval(vp: &VpSchedule, s: f64, t: f64, order: usize) -> Interval {
    let (ls, lt) = (vp.lambda(s), vp.lambda(t));
    let h = lt - ls;
    let at = |u: f64| (vp.log_alpha(u) - vp.log_alpha(s)).exp();
    let sigma = |u: f64| vp.sigma(u);
    let mid = |r: f64| vp.time_for_lambda(ls + r * h);
    let f32s = |c: &[f64]| c.iter().map(|v| *v as f32).collect::<Vec<f32>>();
    // an evaluation at time u of (α_u/α_s)·x + Σ c_i ε_i (at u = s: x itself)
    let eval = |u: f64, c: &[f64]| Eval {
        t: u as f32,
        a: at(u) as f32,
        c: f32s(c),
    };
    // the interval's result (α_t/α_s)·x + Σ c_i ε_i
    let to_t = |evals: Vec<Eval>, c: &[f64]| Interval {
        evals,
        a: at(t) as f32,
        c: f32s(c),
    };
    let phi_1 = h.exp_m1();
    match order {
        1 => to_t(vec![eval(s, &[])], &[-sigma(t) * phi_1]),
        2 => {
            let r1 = 0.5;
            let s1 = mid(r1);
            // x_t = a x − σ_t φ1 ε_s − σ_t/(2 r1) φ1 (ε_s1 − ε_s)
            let k = sigma(t) * phi_1 / (2.0 * r1);
            to_t(
                vec![eval(s, &[]), eval(s1, &[-sigma(s1) * (r1 * h).exp_m1()])],
                &[-sigma(t) * phi_1 + k, -k],
            )
        }
        _ => {
            let (r1, r2) = (1.0 / 3.0, 2.0 / 3.0);
            let (s1, s2) = (mid(r1), mid(r2));
            let phi_11 = (r1 * h).exp_m1();
            let phi_12 = (r2 * h).exp_m1();
            let phi_22 = (r2 * h).exp_m1() / (r2 * h) - 1.0;
            let phi_2 = phi_1 / h - 1.0;
            // x_s2 = a x − σ_s2 φ12 ε_s − (r2/r1) σ_s2 φ22 (ε_s1 − ε_s)
            let k2 = r2 / r1 * sigma(s2) * phi_22;
            // x_t = a x − σ_t φ1 ε_s − (1/r2) σ_t φ2 (ε_s2 − ε_s)
            let kt = sigma(t) * phi_2 / r2;
            to_t(
                vec![
                    eval(s, &[]),
                    eval(s1, &[-sigma(s1) * phi_11]),
                    eval(s2, &[-sigma(s2) * phi_12 + k2, -k2]),
                ],
                &[-sigma(t) * phi_1 + kt, 0.0, -kt],
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn orders_follow_dpm_solver() {
        assert_eq!(orders(15, 3), vec![3, 3, 3, 3, 2, 1]);
        assert_eq!(orders(16, 3), vec![3, 3, 3, 3, 3, 1]);
        assert_eq!(orders(17, 3), vec![3, 3, 3, 3, 3, 2]);
        assert_eq!(orders(5, 2), vec![2, 2, 1]);
        assert_eq!(orders(4, 1), vec![1; 4]);
        for n in 1..40 {
            for o in 1..=3 {
                assert_eq!(
                    orders(n, o).iter().sum::<usize>(),
                    n,
                    "{n} steps, order {o}"
                );
            }
        }
        assert_eq!(Plan::singlestep(15, 3).nfe(), 15);
    }
}
