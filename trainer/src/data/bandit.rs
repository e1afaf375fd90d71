//! The 2D bandit tasks of SRPO's toy experiments (`DATA.md`): stateless, one step, a reward per
//! behaviour action. Generated here so tests need no files; the state is a constant 0 of width 1
//! (the networks need an input).

use std::f32::consts::PI;

use srpo_nn::rng::Rng;

use super::Dataset;

/// A 2D bandit task.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Bandit {
    /// Eight Gaussians on a circle; the reward grows with the centre index (best: up-right).
    #[value(name = "8gaussians")]
    EightGaussians,
    /// Four noisy rings; the r = 1.5 ring pays 1, the outer ones less, the inner one 0.
    Rings,
}

impl Bandit {
    /// The generator's name.
    pub fn name(self) -> &'static str {
        match self {
            Bandit::EightGaussians => "8gaussians",
            Bandit::Rings => "rings",
        }
    }

    /// One behaviour action and its reward.
    pub fn sample(self, rng: &mut Rng) -> ([f32; 2], f32) {
        match self {
            Bandit::EightGaussians => {
                let k = rng.below(8);
                let c = eight_centre(k);
                let p = [
                    (c[0] * 4.0 + 0.5 * rng.normal()) / 1.414,
                    (c[1] * 4.0 + 0.5 * rng.normal()) / 1.414,
                ];
                (p, k as f32 / 7.0)
            }
            Bandit::Rings => {
                let ring = rng.below(4);
                let r = 0.75 * (ring + 1) as f32;
                let th = 2.0 * PI * rng.uniform();
                let reward = rings_reward(r * r);
                (
                    [
                        r * th.cos() + 0.08 * rng.normal(),
                        r * th.sin() + 0.08 * rng.normal(),
                    ],
                    reward,
                )
            }
        }
    }

    /// The reward of the mode nearest to `a` (the score of a policy action).
    pub fn nearest_mode_reward(self, a: [f32; 2]) -> f32 {
        match self {
            Bandit::EightGaussians => {
                let k = (0..8)
                    .min_by(|&i, &j| {
                        let d = |k: usize| {
                            let c = eight_centre(k);
                            (a[0] - c[0] * 4.0 / 1.414).powi(2)
                                + (a[1] - c[1] * 4.0 / 1.414).powi(2)
                        };
                        d(i).total_cmp(&d(j))
                    })
                    .unwrap_or(0);
                k as f32 / 7.0
            }
            Bandit::Rings => {
                let r = a[0].hypot(a[1]);
                let ring = ((r / 0.75).round().clamp(1.0, 4.0)) * 0.75;
                rings_reward(ring * ring)
            }
        }
    }

    /// The centre of the best-paying mode of 8gaussians (a point on the best ring for rings).
    pub fn best_mode(self) -> [f32; 2] {
        match self {
            Bandit::EightGaussians => {
                let c = eight_centre(7);
                [c[0] * 4.0 / 1.414, c[1] * 4.0 / 1.414]
            }
            Bandit::Rings => [1.5, 0.0],
        }
    }

    /// Distance from `a` to the nearest mode's centre (Gaussian) or ring: "inside the support"
    /// means within a few noise standard deviations.
    pub fn distance_to_support(self, a: [f32; 2]) -> f32 {
        match self {
            Bandit::EightGaussians => (0..8)
                .map(|k| {
                    let c = eight_centre(k);
                    (a[0] - c[0] * 4.0 / 1.414).hypot(a[1] - c[1] * 4.0 / 1.414)
                })
                .fold(f32::INFINITY, f32::min),
            Bandit::Rings => {
                let r = a[0].hypot(a[1]);
                (1..=4)
                    .map(|k| (r - 0.75 * k as f32).abs())
                    .fold(f32::INFINITY, f32::min)
            }
        }
    }

    /// `n` samples as a one-step dataset (every transition terminal, rewards unscaled), actions
    /// divided by their largest magnitude to fit the policy's (−1, 1) range.
    pub fn dataset(self, n: usize, rng: &mut Rng) -> Dataset {
        let mut act = Vec::with_capacity(2 * n);
        let mut rew = Vec::with_capacity(n);
        for _ in 0..n {
            let (a, r) = self.sample(rng);
            act.extend(a);
            rew.push(r);
        }
        // a little headroom so no target sits on tanh's asymptote
        let scale = act.iter().fold(0.0f32, |m, v| m.max(v.abs())) * 1.05;
        act.iter_mut().for_each(|v| *v /= scale);
        Dataset {
            name: format!("bandit:{}", self.name()),
            obs_dim: 1,
            act_dim: 2,
            obs: vec![0.0; n],
            act,
            rew,
            next_obs: vec![0.0; n],
            done: vec![1.0; n],
            action_scale: scale,
            reward_factor: 1.0,
        }
    }
}

/// Unit direction of 8gaussians centre k: up, up-left, left, down-left, down, down-right,
/// right, up-right.
fn eight_centre(k: usize) -> [f32; 2] {
    let s = std::f32::consts::FRAC_1_SQRT_2;
    [
        [0.0, 1.0],
        [-s, s],
        [-1.0, 0.0],
        [-s, -s],
        [0.0, -1.0],
        [s, -s],
        [1.0, 0.0],
        [s, s],
    ][k % 8]
}

fn rings_reward(r2: f32) -> f32 {
    if r2 >= 8.5 {
        0.667
    } else if r2 >= 5.0 {
        0.333
    } else if r2 >= 2.0 {
        1.0
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generators_match_the_task_table() {
        let mut rng = Rng::new(0);
        let d = Bandit::EightGaussians.dataset(20_000, &mut rng);
        let mean = d.rew.iter().sum::<f32>() / d.len() as f32;
        assert!((mean - 0.5).abs() < 0.02, "8gaussians mean reward {mean}");
        assert_eq!(Bandit::EightGaussians.nearest_mode_reward([2.0, 2.0]), 1.0);
        assert_eq!(Bandit::EightGaussians.nearest_mode_reward([0.0, 2.8]), 0.0);
        let r = Bandit::Rings.dataset(20_000, &mut rng);
        let mean = r.rew.iter().sum::<f32>() / r.len() as f32;
        // (0 + 1 + 0.333 + 0.667) / 4
        assert!((mean - 0.5).abs() < 0.02, "rings mean reward {mean}");
        assert_eq!(Bandit::Rings.nearest_mode_reward([1.5, 0.0]), 1.0);
        assert_eq!(Bandit::Rings.nearest_mode_reward([0.0, 3.0]), 0.667);
        assert!(d.act.iter().chain(&r.act).all(|v| v.abs() < 1.0));
    }
}
