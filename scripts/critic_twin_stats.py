"""What a trained critic's twin target heads say about the data, as statistics a β rule could
use (docs/QUALITY.md): on dataset states (20,000, seed 0), at the data's actions and at uniform
actions in the box,
- the mean cosine between the two heads' dQ/da (do they push the same way? With one action
  dimension it is 2 × the share of states where their signs agree − 1);
- the heads' mean |Q1 − Q2| at uniform actions over the same at the data's (how much more they
  disagree off the data);
- the sharpness: the RMS of the heads' mean dQ/da, times the data's action spread per
  dimension, over the spread of Q across the data (how much one action spread moves Q, against
  how much Q differs between states).

    python scripts/critic_twin_stats.py DATASET.npz CRITIC.safetensors [...]

CRITIC is a trainer critic stage file (DIR/stages/critic.safetensors) or a model file. Actions
are divided by the trainer's action scale (the largest |action| when it exceeds 1).

Needs numpy and srpo_client (`pip install ./client/python`)."""

import numpy as np
from critic_action_ranking import critic_args, dataset_rows
from srpo_client.reference import ReferenceCritic


def cosine(x, y):
    return (x * y).sum(-1) / (np.linalg.norm(x, axis=-1) * np.linalg.norm(y, axis=-1) + 1e-12)


def main():
    args = critic_args(__doc__, 20000, "dataset rows drawn (seed 0)")
    rng = np.random.default_rng(0)
    s, a = dataset_rows(args.dataset, args.states, rng)
    u = rng.uniform(-1, 1, a.shape)
    for path in args.critic:
        c = ReferenceCritic(path)
        q, g = c.q(s, a)
        qu, gu = c.q(s, u)
        mean_g = g.mean(0)
        sharp = np.sqrt((mean_g**2).sum(-1).mean()) * a.std(0).mean() / q.mean(0).std()
        off_on = np.abs(qu[0] - qu[1]).mean() / np.abs(q[0] - q[1]).mean()
        print(
            f"{path}: twin cos at data {cosine(g[0], g[1]).mean():.3f}"
            f"  at uniform {cosine(gu[0], gu[1]).mean():.3f}"
            f"  | |Q1-Q2| uniform / data {off_on:.2f}  | sharpness {sharp:.3f}"
        )


if __name__ == "__main__":
    main()
