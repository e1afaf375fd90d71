"""How varied a dataset's actions are at a state, and how steep its critic is against its
advantages: the statistics docs/QUALITY.md compares when asking what should set SRPO's β.

    python scripts/data_spread.py DATASET.npz [CRITIC.safetensors] [--rows N] [--neighbours K]

- spread: for N random rows, the RMS over action dimensions of the action differences to the
  K nearest states (observations standardised per dimension), ÷ √2: about the per-dimension
  std of the data's actions at a state (it also counts how far apart the neighbours are);
- with CRITIC (a trainer critic stage file or a model file): on 20 N other random rows, the RMS of
  ∇ₐQ (the mean of the target heads, as SRPO's guidance uses it), std(Q − V), and
  std(Q − V) ÷ (RMS ∇ₐQ × spread), in the critic's reward units; actions (and the spread in
  that ratio) are divided by the trainer's action scale, as the critic saw them.

Needs numpy and srpo_client (`pip install ./client/python`)."""
import argparse

import numpy as np
from critic_action_ranking import trainer_scale
from srpo_client.reference import ReferenceCritic


def spread(obs, act, rows, k):
    """The per-dimension action std among each sampled row's k nearest states."""
    z = (obs - obs.mean(0)) / (obs.std(0) + 1e-6)
    sq = []
    for i in rows:
        d = ((z - z[i]) ** 2).sum(1)
        d[i] = np.inf
        nn = np.argpartition(d, k)[:k]
        sq.append(((act[nn] - act[i]) ** 2).mean() / 2)
    return float(np.sqrt(np.mean(sq)))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", help="D4RL-layout .npz (observations, actions)")
    ap.add_argument("critic", nargs="?", help="critic stage file or model file")
    ap.add_argument("--rows", type=int, default=1000, help="rows for the spread (seed 0); the critic uses 20x as many")
    ap.add_argument("--neighbours", type=int, default=10)
    args = ap.parse_args()
    d = np.load(args.dataset)
    obs, act = d["observations"].astype(np.float64), d["actions"].astype(np.float64)
    rng = np.random.default_rng(0)
    n = len(obs)
    s = spread(obs, act, rng.choice(n, min(args.rows, n), replace=False), args.neighbours)
    print(f"{args.dataset}: {n} rows, action spread at a state {s:.3f}, over the whole set {act.std(0).mean():.3f}")
    if args.critic:
        c = ReferenceCritic(args.critic)
        scale = trainer_scale(act)
        idx = rng.choice(n, min(20 * args.rows, n), replace=False)
        q, g = c.q(obs[idx], act[idx] / scale)
        adv = q.mean(0) - c.v(obs[idx])
        g_rms = float(np.sqrt((g.mean(0) ** 2).mean()))
        print(f"{args.critic}: RMS dQ/da {g_rms:.3f}, std(Q - V) {adv.std():.3f}, "
              f"std(Q - V) / (RMS dQ/da x spread) {adv.std() / (g_rms * s / scale):.2f}")


if __name__ == "__main__":
    main()
