"""How much a trained critic's target twin-Q depends on the action, on 1000 dataset states:
Q at the data action against uniformly random and perturbed (±0.2) actions.

    python scripts/critic_action_ranking.py DATASET.npz DIR/stages/critic.safetensors [...]

Needs numpy and srpo_client (`pip install ./client/python`). See docs/TRAINING.md."""
import sys
import numpy as np
from srpo_client.reference import read_safetensors

def mlp(t, p, x):
    h = np.maximum(x @ t[p + '.0.weight'].T + t[p + '.0.bias'], 0)
    h = np.maximum(h @ t[p + '.2.weight'].T + t[p + '.2.bias'], 0)
    return (h @ t[p + '.4.weight'].T + t[p + '.4.bias'])[:, 0]

def q(t, s, a):
    x = np.concatenate([a, s], 1)  # upstream TwinQ takes the action first
    return np.minimum(mlp(t, 'q0_target.q1', x), mlp(t, 'q0_target.q2', x))

d = np.load(sys.argv[1])
rng = np.random.default_rng(0)
idx = rng.choice(len(d['observations']), 1000, replace=False)
s, a = d['observations'][idx].astype(np.float32), d['actions'][idx].astype(np.float32)
for path in sys.argv[2:]:
    t, _ = read_safetensors(path)
    qd = q(t, s, a)
    q0 = q(t, s, np.zeros_like(a))
    qr = np.stack([q(t, s, rng.uniform(-1, 1, a.shape).astype(np.float32)) for _ in range(32)])
    qn = np.stack([q(t, s, np.clip(a + 0.2 * rng.standard_normal(a.shape).astype(np.float32), -1, 1)) for _ in range(32)])
    print(f"{path}: Q(data) {qd.mean():.1f}  Q(a=0) {q0.mean():.1f}  Q(uniform) {qr.mean():.1f}"
          f"  | spread over states {qd.std():.1f}  over uniform actions {qr.std(0).mean():.2f}"
          f"  over data±0.2 {qn.std(0).mean():.2f}  | P(data beats uniform) {(qd[None] > qr).mean():.3f}"
          f"  P(data beats data±0.2) {(qd[None] > qn).mean():.3f}")
