"""How much a trained critic's target twin-Q depends on the action, on dataset states (1000):
Q at the data action against uniformly random and perturbed (±0.2) actions.

    python scripts/critic_action_ranking.py DATASET.npz CRITIC.safetensors [...] [--states N]

CRITIC is a trainer critic stage file (DIR/stages/critic.safetensors) or a model file. Actions
are divided by the trainer's action scale (the largest |action| when it exceeds 1), as the
critic saw them.

Needs numpy and srpo_client (`pip install ./client/python`). See docs/TRAINING.md."""
import argparse

import numpy as np
from srpo_client.reference import ReferenceCritic


def trainer_scale(actions):
    """The action scale srpo-train divides a dataset's actions by (its default: the largest
    |action| when it exceeds 1), so a critic is evaluated in the units it was trained in."""
    return max(1.0, float(np.abs(actions).max()))


def dataset_rows(path, states, rng):
    """`states` rows of a D4RL-layout .npz drawn without replacement: (observations, actions in
    the trainer's units, see `trainer_scale`)."""
    d = np.load(path)
    actions = d["actions"]
    n = len(actions)
    idx = rng.choice(n, min(states, n), replace=False)
    return d["observations"][idx], actions[idx] / trainer_scale(actions)


def q(critic, s, a):
    """The lower target head, as the IQL targets use it."""
    return critic.q(s, a)[0].min(axis=0)


def critic_args(doc, states, states_help):
    """The command line both critic diagnostics take: a dataset, critic files, `--states`."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", help="D4RL-layout .npz (observations, actions)")
    ap.add_argument("critic", nargs="+")
    ap.add_argument("--states", type=int, default=states, help=states_help)
    return ap.parse_args()


def main():
    args = critic_args(__doc__, 1000, "dataset states drawn (seed 0)")
    rng = np.random.default_rng(0)
    s, a = dataset_rows(args.dataset, args.states, rng)
    for path in args.critic:
        c = ReferenceCritic(path)
        qd = q(c, s, a)
        q0 = q(c, s, np.zeros_like(a))
        qr = np.stack([q(c, s, rng.uniform(-1, 1, a.shape)) for _ in range(32)])
        qn = np.stack([q(c, s, np.clip(a + 0.2 * rng.standard_normal(a.shape), -1, 1)) for _ in range(32)])
        print(f"{path}: Q(data) {qd.mean():.1f}  Q(a=0) {q0.mean():.1f}  Q(uniform) {qr.mean():.1f}"
              f"  | spread over states {qd.std():.1f}  over uniform actions {qr.std(0).mean():.2f}"
              f"  over data±0.2 {qn.std(0).mean():.2f}  | P(data beats uniform) {(qd[None] > qr).mean():.3f}"
              f"  P(data beats data±0.2) {(qd[None] > qn).mean():.3f}")


if __name__ == "__main__":
    main()
