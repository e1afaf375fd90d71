#!/usr/bin/env python3
"""Does a model's critic point uphill in the true return? A diagnostic for HalfCheetah-v5 (any
MuJoCo env whose observation holds qpos[1:] and qvel): from states the model's own policy
visits, perturb the policy's action along the normalized dQ/da (the mean of the target twin
heads, as SRPO's policy stage uses), or along random directions, step the real simulator, then
follow the policy for H steps. Prints the change of the discounted return
G = r_0 + sum_k gamma^k r_k + gamma^(H+1) V(s_H+1) against the critic's predicted change of Q.

    python scripts/critic_gradient_check.py MODEL.safetensors [--horizon 100] [--states 1000]
        [--extra-critic DIR/stages/critic.safetensors ...] [--reduce mean|min]

`--extra-critic` adds other critics' target heads (trainer stage files) to the model's own, and
`--reduce min` follows, per state, the head with the lowest Q instead of the heads' mean.

Needs `pip install ./client/python "gymnasium[mujoco]"`. The critic's values are divided by the
model's `srpo.reward_factor` to put them in return units (`--reward-factor` for older files).
See docs/TRAINING.md."""
import argparse

import numpy as np
from srpo_client.reference import ReferenceCritic, ReferencePolicy

GAMMA = 0.99
STEPS = [-0.3, -0.15, 0.0, 0.15, 0.3]


def q_and_grad(critics, s, a, reduce="mean"):
    """Q(a, s) of the critics' target heads combined by `reduce` (their mean, or the lowest
    head) and its gradient in a."""
    q, g = (np.concatenate(x) for x in zip(*(c.q(s, a) for c in critics)))
    if reduce == "min":
        i = int(np.argmin(q))
        return q[i], g[i]
    return float(q.mean()), g.mean(axis=0)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model")
    ap.add_argument("--env", default="HalfCheetah-v5")
    ap.add_argument("--horizon", type=int, default=100, help="policy steps after the perturbed one")
    ap.add_argument("--states", type=int, default=1000, help="states of one policy episode (seed 7)")
    ap.add_argument("--reward-factor", type=float, help="default: the model's srpo.reward_factor")
    ap.add_argument("--extra-critic", nargs="*", default=[], help="more critic stage files")
    ap.add_argument("--reduce", choices=["mean", "min"], default="mean")
    args = ap.parse_args()
    import gymnasium as gym

    critic = ReferenceCritic(args.model)
    factor = args.reward_factor or critic.reward_factor
    if not np.isfinite(factor):
        ap.error(f"{args.model} has no srpo.reward_factor; give --reward-factor")
    policy = ReferencePolicy(args.model)
    critics = [critic] + [ReferenceCritic(path) for path in args.extra_critic]
    env = gym.make(args.env)
    sim = env.unwrapped

    obs, _ = env.reset(seed=7)
    states, every = [], max(1, 1000 // args.states)
    for k in range(1000):
        if k % every == 0:
            states.append((sim.data.qpos.copy(), sim.data.qvel.copy(), obs.copy()))
        obs, *_ = env.step(policy.act(obs))

    def discounted(qpos, qvel, first):
        env.reset(seed=1)
        sim.set_state(qpos, qvel)
        obs, g, *_ = env.step(first)
        disc = GAMMA
        for _ in range(args.horizon):
            obs, r, *_ = env.step(policy.act(obs))
            g += disc * r
            disc *= GAMMA
        return g + disc * critic.v(obs) / factor

    rng = np.random.default_rng(0)
    true = np.zeros((len(states), len(STEPS)))
    pred = np.zeros_like(true)
    rand = np.zeros((len(states), 2))
    for i, (qpos, qvel, s) in enumerate(states):
        a0 = policy.act(s)
        _, g = q_and_grad(critics, s, a0, args.reduce)
        g /= np.sqrt((g**2).mean()) + 1e-12
        for j, step in enumerate(STEPS):
            a = np.clip(a0 + step * g, -1, 1)
            true[i, j] = discounted(qpos, qvel, a)
            pred[i, j] = q_and_grad(critics, s, a, args.reduce)[0] / factor
        z = rng.standard_normal(a0.shape)
        z /= np.sqrt((z**2).mean())
        rand[i] = [discounted(qpos, qvel, np.clip(a0 + sign * 0.15 * z, -1, 1)) for sign in (1, -1)]
    base = STEPS.index(0.0)
    d_true, d_pred = true - true[:, [base]], pred - pred[:, [base]]
    print(f"{args.model}: {len(states)} states, horizon {args.horizon}, reward factor {factor},"
          f" {2 * len(critics)} heads, {args.reduce}")
    for j, step in enumerate(STEPS):
        if j != base:
            print(f"  along dQ/da x {step:+.2f} (RMS): true dG {d_true[:, j].mean():+7.2f}"
                  f" (P > 0: {np.mean(d_true[:, j] > 0):.2f})   critic dQ {d_pred[:, j].mean():+7.2f}")
    print(f"  random directions x 0.15 (both signs): true dG {(rand - true[:, [base]]).mean():+7.2f}")
    off = [j for j in range(len(STEPS)) if j != base]
    corr = np.corrcoef(d_true[:, off].ravel(), d_pred[:, off].ravel())[0, 1]
    print(f"  correlation of true dG and critic dQ over the perturbations: {corr:.3f}")


if __name__ == "__main__":
    main()
