#!/usr/bin/env python3
"""Evaluate an srpo model file in a gymnasium environment, in-process (numpy forward pass).

    python scripts/eval_policy.py MODEL.safetensors --env HalfCheetah-v5 --episodes 10 [--json]

Needs `pip install "gymnasium[mujoco]" mujoco==4.0.0 numpy safetensors`. Episode i is reset
with seed 1001 + i (SRPO's protocol). The action is tanh(MLP(obs)) times the model's
`srpo.action_scale`. Reports mean ± std return and, for the D4RL locomotion tasks, the
normalized score 100 (R - random) / (expert - random).
"""
import argparse
import json
import sys

import numpy as np
from safetensors import safe_open

# D4RL reference returns (random, expert)
D4RL_REF = {
    "HalfCheetah": (-280.178953, 12135.0),
    "Hopper": (-20.272305, 3234.3),
    "Walker2d": (1.629008, 4592.3),
}


def load(path):
    with safe_open(path, framework="numpy") as f:
        meta = f.metadata() or {}
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    layers = []
    i = 0
    while f"net.{i}.weight" in tensors:
        layers.append((tensors[f"net.{i}.weight"], tensors[f"net.{i}.bias"]))
        i += 2
    if not layers:
        sys.exit(f"{path}: no policy tensors (net.0.weight ...)")
    acts = (meta.get("activation", "relu"), meta.get("output_activation", "tanh"))
    norm = None
    if "obs_mean" in tensors:
        norm = (tensors["obs_mean"], tensors["obs_std"])
    scale = float(meta.get("srpo.action_scale", "1"))
    return layers, acts, norm, scale, int(meta.get("model_version", "0"))


def act_fn(name):
    return {"relu": lambda x: np.maximum(x, 0), "tanh": np.tanh, "identity": lambda x: x,
            "mish": lambda x: x * np.tanh(np.log1p(np.exp(x)))}[name]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model")
    ap.add_argument("--env", default="HalfCheetah-v5")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    import gymnasium as gym

    layers, (hid, out), norm, scale, version = load(args.model)
    fh, fo = act_fn(hid), act_fn(out)

    def policy(obs):
        x = obs.astype(np.float32)
        if norm is not None:
            x = (x - norm[0]) / norm[1]
        for k, (w, b) in enumerate(layers):
            x = w @ x + b
            x = fo(x) if k + 1 == len(layers) else fh(x)
        return x * scale

    env = gym.make(args.env)
    returns = []
    for i in range(args.episodes):
        obs, _ = env.reset(seed=1001 + i)
        done, ret = False, 0.0
        while not done:
            obs, r, term, trunc, _ = env.step(policy(obs))
            ret += r
            done = term or trunc
        returns.append(ret)
    returns = np.array(returns)
    ref = next((v for k, v in D4RL_REF.items() if args.env.startswith(k)), None)
    score = None if ref is None else float(100 * (returns.mean() - ref[0]) / (ref[1] - ref[0]))
    report = {"model_version": version, "env": args.env, "episodes": args.episodes,
              "return_mean": float(returns.mean()), "return_std": float(returns.std()),
              "normalized_score": score}
    if args.json:
        print(json.dumps(report))
    else:
        extra = "" if score is None else f", D4RL-normalized {score:.1f}"
        print(f"{args.model}: v{version} {args.env} return {returns.mean():.1f} ± {returns.std():.1f} over {args.episodes} episodes{extra}")


if __name__ == "__main__":
    main()
