#!/usr/bin/env python3
"""Behaviour models side by side: what each one hands the SRPO policy stage, and where the
policies trained on them sit. For telling two trainers' behaviour models apart (docs/QUALITY.md).

    python scripts/behavior_models.py loss     --data D.npz NAME=FILE ...
    python scripts/behavior_models.py field    --data D.npz [--policy P] NAME=FILE ...
    python scripts/behavior_models.py policies --data D.npz --policy-models NAME=FILE ... -- NAME=FILE ...

FILE is a behaviour model: upstream's `behavior_ckpt.pth` or `srpo-train`'s stage file
`stages/behavior.safetensors` (the same tensor names). A policy is a model file written by
`srpo-train` or `srpo-model import` (`net.{0,2,4}`, ReLU, tanh output, no observation norm) or a
`Dirac_Policy` state_dict (`policy_ckpt.pth`).

- `loss`: the eval-mode ε-loss Σ_a (ε̂ − z)² per band of t on the file's rows, fixed noise.
- `field`: the score regulariser g(s, a) = E_{t~U[.02,.98], z}[(α/σ)(ε̂(α a + σ z, t, s) − z)]
  (upstream's `score` weighting; −z has zero mean and only lowers the variance), at data
  actions, noised data actions, a policy's actions and uniform actions; prints each model's
  mean ‖g‖ and the mean cosine between models' g. Same t and z for every model.
- `policies`: the ε-loss over t in [0.02, 0.3] of every behaviour model at every policy's
  actions, after the same loss at the data's own actions (row `data`): a policy sits where a
  model's loss is low, and below the data's row it is more typical of the behaviour than the
  data's own actions are.
Needs torch, numpy and safetensors.
"""
import argparse
import itertools
import sys

import torch
from safetensors import safe_open
from safetensors.torch import load_file
from torch_side_by_side import ScoreNet, marginal  # upstream's modules in torch
from upstream_anchor import load

BANDS = [1e-3, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0]


def rows(path, n, seed):
    """n random (s, a) rows of a D4RL-layout npz, read as upstream_anchor.py reads it."""
    d = load(path, 1.0)
    ix = torch.randperm(d["s"].shape[0], generator=torch.Generator().manual_seed(seed))[:n]
    return d["s"][ix], d["a"][ix]


def behavior(path, obs, act):
    sd = torch.load(path) if path.endswith(".pth") else load_file(path)
    sd = {k.removeprefix("diffusion_behavior.").removeprefix("main."): v for k, v in sd.items() if k.startswith("diffusion_behavior.")}
    blocks = 1 + max(int(k.split(".")[1]) for k in sd if k.startswith("blocks."))
    net = ScoreNet(obs, act, hidden=sd["fc.weight"].shape[0], blocks=blocks, ff=sd["blocks.0.fc1.weight"].shape[0])
    net.load_state_dict(sd)
    return net.eval()


def policy(path):
    """A ReLU MLP policy with a tanh output, as a function of s."""
    if path.endswith(".pth"):
        w = {k.removeprefix("net."): v for k, v in torch.load(path).items()}
    else:
        with safe_open(path, "pt") as f:
            w = {k.removeprefix("net."): f.get_tensor(k) for k in f.keys() if k.startswith("net.")}
    layers = sorted({int(k.split(".")[0]) for k in w})

    def act(s):
        h = s
        for i, n in enumerate(layers):
            h = h @ w[f"{n}.weight"].T + w[f"{n}.bias"]
            h = torch.relu(h) if i + 1 < len(layers) else torch.tanh(h)
        return h

    return act


def eps_loss(net, s, a, lo, hi, draws, seed=7):
    g = torch.Generator().manual_seed(seed)
    tot = 0.0
    for _ in range(draws):
        t = lo + (hi - lo) * torch.rand(len(s), generator=g)
        z = torch.randn(len(s), a.shape[1], generator=g)
        alpha, sigma = marginal(t)
        tot += ((net(a * alpha[:, None] + z * sigma[:, None], t, s) - z) ** 2).sum(1).mean().item()
    return tot / draws


def named(specs, load):
    out = {}
    for spec in specs:
        name, _, path = spec.partition("=")
        out[name] = load(path)
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=["loss", "field", "policies"])
    p.add_argument("--data", required=True, help="D4RL-layout npz")
    p.add_argument("--rows", type=int, default=4000)
    p.add_argument("--draws", type=int, default=2, help="noise draws per row (field: 32 per row and model)")
    p.add_argument("--policy", help="field: also at this policy's actions")
    p.add_argument("--policy-models", nargs="*", default=[], help="policies: NAME=MODEL_FILE ...")
    p.add_argument("models", nargs="+", help="NAME=BEHAVIOR_FILE ...")
    cli = p.parse_args()
    torch.set_num_threads(1)
    s, a = rows(cli.data, cli.rows, 123)
    nets = named(cli.models, lambda f: behavior(f, s.shape[1], a.shape[1]))
    with torch.no_grad():
        if cli.what == "loss":
            print("model", " ".join(f"[{lo},{hi})" for lo, hi in zip(BANDS, BANDS[1:])))
            for name, net in nets.items():
                print(name, " ".join(f"{eps_loss(net, s, a, lo, hi, cli.draws):.4f}" for lo, hi in zip(BANDS, BANDS[1:])), flush=True)
        elif cli.what == "field":
            g = torch.Generator().manual_seed(5)
            sources = {"data": a, "data + N(0, 0.3²)": (a + 0.3 * torch.randn(a.shape, generator=g)).clamp(-1, 1),
                       "uniform": torch.rand(a.shape, generator=g) * 2 - 1}
            if cli.policy:
                sources["policy"] = policy(cli.policy)(s)
            draws = 16 * cli.draws
            for src, act in sources.items():
                gen = torch.Generator().manual_seed(7)
                ts = torch.rand(draws, len(s), generator=gen) * 0.96 + 0.02
                zs = torch.randn(draws, *a.shape, generator=gen)
                field = {}
                for name, net in nets.items():
                    acc = torch.zeros_like(a)
                    for t, z in zip(ts, zs):
                        alpha, sigma = marginal(t)
                        acc += (alpha / sigma)[:, None] * (net(act * alpha[:, None] + z * sigma[:, None], t, s) - z)
                    field[name] = acc / draws
                print(f"== {src}: mean |g|", " ".join(f"{k} {v.norm(dim=1).mean():.2f}" for k, v in field.items()))
                for i, j in itertools.combinations(field, 2):
                    print(f"   cos {i} {j} {torch.nn.functional.cosine_similarity(field[i], field[j], dim=1).mean():.3f}")
        else:
            pols = named(cli.policy_models, policy)
            print("policy", " ".join(nets))
            for pname, act in [("data", a)] + [(k, pol(s)) for k, pol in pols.items()]:
                print(pname, " ".join(f"{eps_loss(net, s, act, 0.02, 0.3, cli.draws, 9):.4f}" for net in nets.values()), flush=True)


if __name__ == "__main__":
    sys.exit(main())
