#!/usr/bin/env python3
"""The official SRPO code's three stages on an npz file, as the project's quality anchor ran
them: docs/QUALITY.md's figures for "the official implementation at the same budget".

    python scripts/upstream_anchor.py --upstream SRPO_CHECKOUT behavior --data D.npz --out DIR --steps 10000
    python scripts/upstream_anchor.py --upstream SRPO_CHECKOUT critic   --data D.npz --out DIR --steps 50000
    python scripts/upstream_anchor.py --upstream SRPO_CHECKOUT policy   --data D.npz --out DIR --steps 20000
    srpo-model import DIR/policy_ckpt.pth --out MODELS     # then serve MODELS and run srpo-eval

SRPO_CHECKOUT is a thu-ml/SRPO checkout whose `SRPO.py` and `model.py` have "cuda" replaced by
"cpu" (the only edit the anchor made). This script imports upstream's `SRPO_Behavior`,
`SRPO_IQL` and `SRPO` and calls their own update functions; what it supplies is what upstream
gets from D4RL and its launch scripts:
- the data as `d4rl.qlearning_dataset` gives it: rows marked `timeouts` dropped, next
  observations from the file, `terminals` as done; rewards × --reward-factor (0.178, upstream's
  locomotion rule on D4RL halfcheetah-medium-v2);
- upstream's batch sampler: a fresh permutation per pass, read in contiguous batches;
- the VP schedule (β₀ 0.1, β₁ 20, from torch_side_by_side.py), one torch thread, `torch.manual_seed(--seed)`;
- the policy stage's cosine schedule over --steps (upstream: n_policy_epochs × 10k).

Writes DIR/behavior_ckpt.pth (with --ema also DIR/behavior_ema_ckpt.pth), DIR/critic_ckpt.pth
(`IQL_Critic.state_dict()`, the layout `srpo-train --critic-ckpt` reads) and DIR/policy_ckpt.pth
(`Dirac_Policy.state_dict()`, the layout `srpo-model import` reads); the policy stage reads the
first two from DIR. A progress line every 1000 steps and a JSON line with the stage's seconds at
the end. Needs torch and numpy.
"""
import argparse
import functools
import json
import os
import sys
import time

import numpy as np
import torch
from torch_side_by_side import marginal  # the VP schedule, β₀ 0.1, β₁ 20


class Batches:
    """Contiguous batches of a random permutation, redrawn when the next batch would overrun."""

    def __init__(self, arrays):
        self.arrays = arrays
        self.n = next(iter(arrays.values())).shape[0]
        self.pos = 0

    def sample(self, batch):
        if self.pos + batch > self.n:
            self.pos = 0
        if self.pos == 0:
            perm = torch.randperm(self.n)
            self.arrays = {k: v[perm] for k, v in self.arrays.items()}
        out = {k: v[self.pos : self.pos + batch] for k, v in self.arrays.items()}
        self.pos += batch
        return out


def load(path, reward_factor):
    d = np.load(path)
    keep = ~d["timeouts"].astype(bool)

    def col(key):
        return torch.from_numpy(d[key][keep]).float()

    return {
        "s": col("observations"),
        "a": col("actions"),
        "r": col("rewards").reshape(-1, 1) * reward_factor,
        "s_": col("next_observations"),
        "d": col("terminals").reshape(-1, 1),
    }


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--upstream", required=True, help="thu-ml/SRPO checkout (cuda -> cpu)")
    p.add_argument("stage", choices=["behavior", "critic", "policy"])
    p.add_argument("--data", required=True, help="npz in D4RL's layout")
    p.add_argument("--out", required=True, help="directory for the checkpoints")
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--beta", type=float, default=0.05, help="upstream --beta (policy stage)")
    p.add_argument("--wt", default="score", help="upstream --WT (policy stage)")
    p.add_argument("--reward-factor", type=float, default=0.178)
    p.add_argument("--env", default="halfcheetah-medium-v2", help="upstream --env (selects τ and AWR's temperature)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ema", type=float, default=0.0,
                   help="behavior: also write behavior_ema_ckpt.pth, an average of the weights with this decay "
                   "from the initial ones (not upstream's; the training run is unchanged)")
    cli = p.parse_args()

    sys.path.insert(0, cli.upstream)
    from SRPO import SRPO, SRPO_IQL, SRPO_Behavior  # noqa: PLC0415 - from the checkout

    torch.set_num_threads(1)
    torch.manual_seed(cli.seed)
    np.random.seed(cli.seed)
    args = argparse.Namespace(
        device="cpu", env=cli.env, actor_blocks=3, q_layer=2, policy_layer=2, beta=cli.beta,
        WT=cli.wt, regq=0, n_policy_epochs=cli.steps / 10000,
    )
    data = Batches(load(cli.data, cli.reward_factor))
    sdim, adim = data.arrays["s"].shape[1], data.arrays["a"].shape[1]
    os.makedirs(cli.out, exist_ok=True)
    ckpt = functools.partial(os.path.join, cli.out)

    def save(state, name):
        # a crash mid-write leaves the previous file (or none), never a truncated one
        torch.save(state, ckpt(name + ".tmp"))
        os.replace(ckpt(name + ".tmp"), ckpt(name))
    start = time.time()

    def progress(i, what):
        if (i + 1) % 1000 == 0 or i + 1 == cli.steps:
            el = time.time() - start
            print(f"{cli.stage} {i + 1}/{cli.steps} {el:.0f} s {(i + 1) / el:.2f} steps/s {what()}", flush=True)

    if cli.stage == "behavior":
        m = SRPO_Behavior(sdim + adim, adim, marginal, args)
        ema = {k: v.detach().clone() for k, v in m.state_dict().items()} if cli.ema > 0 else None
        for i in range(cli.steps):
            m.update_behavior(data.sample(cli.batch))
            if ema is not None:
                with torch.no_grad():
                    for k, v in m.state_dict().items():
                        ema[k].mul_(cli.ema).add_(v, alpha=1 - cli.ema)
            progress(i, lambda: f"loss {m.loss.item():.4f}")
        save(m.state_dict(), "behavior_ckpt.pth")
        if ema is not None:
            save(ema, "behavior_ema_ckpt.pth")
    elif cli.stage == "critic":
        m = SRPO_IQL(sdim + adim, adim, args)
        for i in range(cli.steps):
            m.update_iql(data.sample(cli.batch))
            progress(i, lambda: f"q_loss {m.q[0].q_loss.item():.4f} v_loss {m.q[0].v_loss.item():.4f}")
        save(m.q[0].state_dict(), "critic_ckpt.pth")
    else:
        m = SRPO(sdim + adim, adim, marginal, args)
        behavior = torch.load(ckpt("behavior_ckpt.pth"))
        m.load_state_dict({k: v for k, v in behavior.items() if "diffusion_behavior" in k}, strict=False)
        m.q[0].load_state_dict(torch.load(ckpt("critic_ckpt.pth")))
        for i in range(cli.steps):
            m.update_SRPO_policy(data.sample(cli.batch))
            progress(i, lambda: f"q {m.SRPO_policy.q.item():.3f}")
        save(m.SRPO_policy.state_dict(), "policy_ckpt.pth")
    print(json.dumps({"stage": cli.stage, "steps": cli.steps, "seconds": round(time.time() - start, 1)}), flush=True)


if __name__ == "__main__":
    main()
