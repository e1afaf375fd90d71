#!/usr/bin/env python3
"""Evaluate an srpo model file in a gymnasium environment, in-process (numpy forward pass,
no server; `srpo-eval` does the same through a running server).

    python scripts/eval_policy.py MODEL.safetensors --env HalfCheetah-v5 --episodes 10 [--json]

Needs `pip install ./client/python "gymnasium[mujoco]"`. Episode i is reset with seed
1001 + i (SRPO's protocol). The action is tanh(MLP(obs)) times the model's
`srpo.action_scale`. Reports mean ± std return and, for the D4RL locomotion tasks, the
normalized score 100 (R - random) / (expert - random).
"""
import argparse
import json

import numpy as np
from srpo_client.eval import normalized_score
from srpo_client.reference import ReferencePolicy


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model")
    ap.add_argument("--env", default="HalfCheetah-v5")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    import gymnasium as gym

    policy = ReferencePolicy(args.model)
    env = gym.make(args.env)
    returns = []
    for i in range(args.episodes):
        obs, _ = env.reset(seed=1001 + i)
        done, ret = False, 0.0
        while not done:
            obs, r, term, trunc, _ = env.step(policy.act(obs) * policy.action_scale)
            ret += r
            done = term or trunc
        returns.append(ret)
    returns = np.array(returns)
    score = normalized_score(args.env, float(returns.mean()))
    report = {"model_version": policy.model_version, "env": args.env, "episodes": args.episodes,
              "return_mean": float(returns.mean()), "return_std": float(returns.std()),
              "normalized_score": score}
    if args.json:
        print(json.dumps(report))
    else:
        extra = "" if score is None else f", D4RL-normalized {score:.1f}"
        print(f"{args.model}: v{policy.model_version} {args.env} return {returns.mean():.1f} ± {returns.std():.1f} over {args.episodes} episodes{extra}")


if __name__ == "__main__":
    main()
