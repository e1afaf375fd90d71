//! gymnasium's `Pendulum-v1` (dynamics and reward as gymnasium computes them), its scripted
//! behaviour policies (`DATA.md`: energy pumping + PD near the top), a D4RL-layout dataset
//! generator and an evaluator.
//!
//! θ = 0 is upright; θ̈ = 3g/(2l) sin θ + 3u/(ml²) with g = 10, m = l = 1, dt = 0.05,
//! |u| ≤ 2, |θ̇| ≤ 8; reward −(norm(θ)² + 0.1 θ̇² + 0.001 u²); 200 steps per episode;
//! observation (cos θ, sin θ, θ̇).

use std::collections::BTreeMap;
use std::f32::consts::PI;

use srpo_nn::rng::Rng;

use crate::data::Array;

/// Steps per episode (gymnasium's time limit).
pub const EPISODE_STEPS: usize = 200;
/// Largest torque.
pub const MAX_TORQUE: f32 = 2.0;

/// The pendulum's state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pendulum {
    /// Angle, 0 upright.
    pub theta: f32,
    /// Angular velocity.
    pub theta_dot: f32,
}

impl Pendulum {
    /// gymnasium's reset: θ ~ U[−π, π], θ̇ ~ U[−1, 1].
    pub fn reset(rng: &mut Rng) -> Self {
        Pendulum {
            theta: (2.0 * rng.uniform() - 1.0) * PI,
            theta_dot: 2.0 * rng.uniform() - 1.0,
        }
    }

    /// (cos θ, sin θ, θ̇).
    pub fn observation(&self) -> [f32; 3] {
        [self.theta.cos(), self.theta.sin(), self.theta_dot]
    }

    /// Applies torque `u` (clipped to ±2) for one step; returns the reward.
    pub fn step(&mut self, u: f32) -> f32 {
        let u = u.clamp(-MAX_TORQUE, MAX_TORQUE);
        // rem_euclid, not %: the reward must not depend on the sign of θ (gmgn's bug)
        let norm = (self.theta + PI).rem_euclid(2.0 * PI) - PI;
        let cost = norm * norm + 0.1 * self.theta_dot * self.theta_dot + 0.001 * u * u;
        let dt = 0.05;
        let thd = (self.theta_dot + (15.0 * self.theta.sin() + 3.0 * u) * dt).clamp(-8.0, 8.0);
        self.theta += thd * dt;
        self.theta_dot = thd;
        -cost
    }
}

/// The scripted expert: PD near the top, energy pumping elsewhere, plus Gaussian noise.
pub fn expert_action(obs: [f32; 3], noise: f32, rng: &mut Rng) -> f32 {
    let [c, s, thd] = obs;
    let th = s.atan2(c);
    let u = if c > 0.85 {
        -(10.0 * th + 2.0 * thd)
    } else {
        let e_err = 0.5 * thd * thd + 15.0 * c - 15.0;
        if thd.abs() > 1e-3 {
            -0.5 * e_err * thd
        } else {
            2.0
        }
    };
    (u.clamp(-MAX_TORQUE, MAX_TORQUE) + noise * rng.normal()).clamp(-MAX_TORQUE, MAX_TORQUE)
}

/// The "medium" behaviour: with probability ½ the noisy expert (noise 0.5), else a uniform
/// random torque.
pub fn medium_action(obs: [f32; 3], rng: &mut Rng) -> f32 {
    if rng.uniform() < 0.5 {
        expert_action(obs, 0.5, rng)
    } else {
        (2.0 * rng.uniform() - 1.0) * MAX_TORQUE
    }
}

/// `episodes` episodes of `policy` as D4RL-layout arrays (timeouts at every episode's end)
/// and the episode returns.
pub fn dataset(
    episodes: usize,
    rng: &mut Rng,
    mut policy: impl FnMut([f32; 3], &mut Rng) -> f32,
) -> (BTreeMap<String, Array>, Vec<f32>) {
    let n = episodes * EPISODE_STEPS;
    let (mut obs, mut act, mut rew, mut next, mut tout) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut returns = Vec::with_capacity(episodes);
    for _ in 0..episodes {
        let mut p = Pendulum::reset(rng);
        let mut ret = 0.0;
        for t in 0..EPISODE_STEPS {
            let o = p.observation();
            let u = policy(o, rng);
            let r = p.step(u);
            obs.extend(o);
            act.push(u);
            rew.push(r);
            next.extend(p.observation());
            tout.push(f32::from(t + 1 == EPISODE_STEPS));
            ret += r;
        }
        returns.push(ret);
    }
    let arr = |shape: Vec<usize>, data: Vec<f32>| Array { shape, data };
    let arrays = BTreeMap::from([
        ("observations".to_string(), arr(vec![n, 3], obs)),
        ("actions".to_string(), arr(vec![n, 1], act)),
        ("rewards".to_string(), arr(vec![n], rew)),
        ("next_observations".to_string(), arr(vec![n, 3], next)),
        ("terminals".to_string(), arr(vec![n], vec![0.0; n])),
        ("timeouts".to_string(), arr(vec![n], tout)),
    ]);
    (arrays, returns)
}

/// Mean and standard deviation of the return of `policy` over `episodes` episodes, the i-th
/// reset from seed `seed + i`.
pub fn evaluate(episodes: usize, seed: u64, mut policy: impl FnMut([f32; 3]) -> f32) -> (f32, f32) {
    let returns: Vec<f32> = (0..episodes)
        .map(|i| {
            let mut rng = Rng::new(seed + i as u64);
            let mut p = Pendulum::reset(&mut rng);
            (0..EPISODE_STEPS)
                .map(|_| p.step(policy(p.observation())))
                .sum()
        })
        .collect();
    let mean = returns.iter().sum::<f32>() / returns.len().max(1) as f32;
    let var = returns.iter().map(|r| (r - mean).powi(2)).sum::<f32>() / returns.len().max(1) as f32;
    (mean, var.sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_scripted_expert_swings_up_and_random_torque_does_not() {
        let mut rng = Rng::new(0);
        let (expert, _) = evaluate(20, 100, |o| expert_action(o, 0.0, &mut rng));
        let mut rng = Rng::new(1);
        let (random, _) = evaluate(20, 100, |_| (2.0 * rng.uniform() - 1.0) * 2.0);
        // DATA.md: the noise-free expert scores about −148, random about −1239
        assert!(expert > -300.0, "expert {expert}");
        assert!(random < -900.0, "random {random}");
        // upright at rest is the only zero-cost state
        let mut p = Pendulum {
            theta: 0.0,
            theta_dot: 0.0,
        };
        assert_eq!(p.step(0.0), 0.0);
        // the reward is symmetric in θ (rem_euclid)
        let (mut a, mut b) = (
            Pendulum {
                theta: 3.0,
                theta_dot: 0.0,
            },
            Pendulum {
                theta: -3.0,
                theta_dot: 0.0,
            },
        );
        assert!((a.step(0.0) - b.step(0.0)).abs() < 1e-5);
    }
}
