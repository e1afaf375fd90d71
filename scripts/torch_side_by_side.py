#!/usr/bin/env python3
"""srpo-train's training steps against PyTorch's, in one run on one machine, interleaved.

PyTorch runs the official SRPO code's networks and update steps (thu-ml/SRPO `model.py` and
`SRPO.py`, as docs/TRAINING.md and the SRPO spec describe them): the behaviour model's
ScoreNet_IDQL step (AdamW, dropout on), the IQL critic step (V then twin Q then Polyak; without
the AWR policy upstream trains beside it for monitoring), and the SRPO policy step (the frozen
ScoreNet in eval mode, ∇ₐ of the target heads' mean, Adam with the cosine schedule). srpo-train's
steps are timed by `srpo-kernels --sections steps --json`, which runs the trainer's own stage
code on the same widths (HalfCheetah: 17 states, 6 actions) and batches.

Each round times every PyTorch figure and then every srpo-train figure at one thread count,
so both see the same machine state; the table gives each side's median over the rounds and
their ratio. A step is timed alone (median of `--reps` steps after a warm-up step), as
srpo-kernels does.

    bash scripts/torch-side-by-side.sh [--threads 1,2] [--batches 256,2048] [--rounds 3]

(the wrapper builds srpo-kernels and puts torch in a venv; this script needs `--kernels PATH`).
"""
import argparse
import json
import math
import statistics
import subprocess
import time

import torch
from torch import nn

OBS, ACT = 17, 6


class Fourier(nn.Module):
    """Gaussian Fourier features of t: [sin(2πtW), cos(2πtW)], W frozen."""

    def __init__(self, embed_dim, scale=30.0):
        super().__init__()
        self.W = nn.Parameter(torch.randn(embed_dim // 2) * scale, requires_grad=False)

    def forward(self, t):
        u = t[:, None] * self.W[None, :] * 2 * math.pi
        return torch.cat([torch.sin(u), torch.cos(u)], dim=-1)


class Block(nn.Module):
    """IDQL's LN-ResNet block: h + fc2(mish(fc1(LN(dropout(h)))))."""

    def __init__(self, hidden, ff=1024, dropout=0.1):
        super().__init__()
        self.dropout = nn.Dropout(dropout)
        self.layer_norm = nn.LayerNorm(hidden)
        self.fc1 = nn.Linear(hidden, ff)
        self.fc2 = nn.Linear(ff, hidden)
        self.residual = nn.Linear(hidden, hidden)  # in upstream's checkpoints, never used
        self.act = nn.Mish()

    def forward(self, h):
        return h + self.fc2(self.act(self.fc1(self.layer_norm(self.dropout(h)))))


class ScoreNet(nn.Module):
    """SRPO's ScoreNet_IDQL: ε̂(x_t, t, s)."""

    def __init__(self, obs, act, hidden=256, blocks=3, ff=1024):
        super().__init__()
        self.embed = nn.Sequential(Fourier(64))
        self.cond_model = nn.Sequential(nn.Linear(64, 128), nn.Mish(), nn.Linear(128, 128))
        self.fc = nn.Linear(act + obs + 128, hidden)
        self.blocks = nn.ModuleList(Block(hidden, ff) for _ in range(blocks))
        self.act = nn.Mish()
        self.out_fc = nn.Linear(hidden, act)

    def forward(self, x, t, s):
        h = self.fc(torch.cat([x, s, self.cond_model(self.embed(t))], dim=-1))
        for b in self.blocks:
            h = b(h)
        return self.out_fc(self.act(h))


def mlp(dims, out_act=None):
    layers = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            layers.append(nn.ReLU())
    if out_act is not None:
        layers.append(out_act)
    return nn.Sequential(*layers)


class TwinQ(nn.Module):
    def __init__(self, obs, act):
        super().__init__()
        self.q1 = mlp([act + obs, 256, 256, 1])
        self.q2 = mlp([act + obs, 256, 256, 1])

    def both(self, a, s):
        x = torch.cat([a, s], dim=-1)
        return self.q1(x), self.q2(x)


def marginal(t):
    """α_t, σ_t of the VP-SDE with β0 0.1, β1 20."""
    log_alpha = -(20.0 - 0.1) * t**2 / 4 - 0.1 * t / 2
    alpha = torch.exp(log_alpha)
    return alpha, torch.sqrt(1 - alpha**2)


def batch(n):
    return dict(
        s=torch.randn(n, OBS),
        a=torch.rand(n, ACT) * 2 - 1,
        r=torch.randn(n, 1),
        s_next=torch.randn(n, OBS),
        d=torch.zeros(n, 1),
    )


def behaviour_step(n):
    """SRPO_Behavior.update_behavior: ε-prediction loss, AdamW 3e-4 (weight decay 0.01)."""
    net = ScoreNet(OBS, ACT)
    net.train()
    opt = torch.optim.AdamW(net.parameters(), lr=3e-4)
    data = batch(n)

    def step():
        a, s = data["a"], data["s"]
        t = torch.rand(a.shape[0]) * (1 - 1e-3) + 1e-3
        z = torch.randn_like(a)
        alpha, sigma = marginal(t)
        x = a * alpha[:, None] + z * sigma[:, None]
        loss = torch.mean(torch.sum((net(x, t, s) - z) ** 2, dim=1))
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step


def critic_step(n):
    """SRPO_IQL.update_iql (without the monitoring AWR policy): V by expectile 0.7, then twin Q
    to r + γ(1 − d)V(s'), then the Polyak target."""
    q, v = TwinQ(OBS, ACT), mlp([OBS, 256, 256, 1])
    q_target = TwinQ(OBS, ACT)
    q_target.load_state_dict(q.state_dict())
    q_opt = torch.optim.Adam(q.parameters(), lr=3e-4)
    v_opt = torch.optim.Adam(v.parameters(), lr=3e-4)
    data = batch(n)

    def step():
        s, a, r, s_next, d = (data[k] for k in ("s", "a", "r", "s_next", "d"))
        with torch.no_grad():
            target_q = torch.min(*q_target.both(a, s))
            next_v = v(s_next)
        adv = target_q - v(s)
        v_loss = torch.mean(torch.abs(0.7 - (adv < 0).float()) * adv**2)
        v_opt.zero_grad(set_to_none=True)
        v_loss.backward()
        v_opt.step()
        targets = r + (1.0 - d) * 0.99 * next_v
        q1, q2 = q.both(a, s)
        q_loss = (nn.functional.mse_loss(q1, targets) + nn.functional.mse_loss(q2, targets)) / 2
        q_opt.zero_grad(set_to_none=True)
        q_loss.backward()
        q_opt.step()
        with torch.no_grad():
            for p, pt in zip(q.parameters(), q_target.parameters()):
                pt.data.copy_(0.005 * p.data + 0.995 * pt.data)

    return step


def policy_step(n):
    """SRPO.update_SRPO_policy: the Dirac policy against the frozen ScoreNet (σ² weighting)
    and ∇ₐ of the target twin Q's mean, Adam 3e-4 with the cosine schedule."""
    policy = mlp([OBS, 256, 256, ACT], nn.Tanh())
    behaviour, q_target = ScoreNet(OBS, ACT), TwinQ(OBS, ACT)
    opt = torch.optim.Adam(policy.parameters(), lr=3e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=1_000_000, eta_min=0.0)
    data = batch(n)
    beta = 0.05

    def step():
        s = data["s"]
        a = policy(s)
        t = torch.rand(a.shape[0]) * 0.96 + 0.02
        alpha, sigma = marginal(t)
        z = torch.randn_like(a)
        perturbed = a * alpha[:, None] + z * sigma[:, None]
        behaviour.eval()
        with torch.no_grad():
            eps = behaviour(perturbed, t, s)
        behaviour.train()
        wt = sigma[:, None] ** 2
        detach_a = a.detach().requires_grad_(True)
        q1, q2 = q_target.both(detach_a, s)
        guidance = torch.autograd.grad(torch.sum((q1 + q2) / 2), detach_a)[0].detach()
        loss = torch.sum(eps * a * wt, -1) - torch.sum(guidance * a, -1) * beta
        opt.zero_grad(set_to_none=True)
        loss.mean().backward()
        opt.step()
        sched.step()

    return step


STAGES = {"behaviour": behaviour_step, "critic": critic_step, "policy": policy_step}


def seconds_per_step(step, reps):
    """Median seconds of `reps` single steps after a warm-up step."""
    step()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def torch_round(threads, batches, reps):
    torch.set_num_threads(threads)
    out = {}
    for b in batches:
        for stage, make in STAGES.items():
            out[(threads, b, stage)] = 1.0 / seconds_per_step(make(b), reps)
    return out


def ours_round(kernels, threads, batches, reps):
    cmd = [kernels, "--sections", "steps", "--json", "--threads", str(threads),
           "--batches", ",".join(map(str, batches)), "--reps", str(reps)]
    res = subprocess.run(cmd, check=True, capture_output=True, text=True)
    out = {}
    for line in res.stdout.splitlines():
        row = json.loads(line)
        out[(row["threads"], row["batch"], row["stage"])] = row["steps_per_s"]
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kernels", required=True, help="path of the srpo-kernels binary")
    ap.add_argument("--threads", default="1,2", help="thread counts (both sides)")
    ap.add_argument("--batches", default="256,2048", help="batch sizes")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds per thread count")
    ap.add_argument("--reps", type=int, default=7, help="timed steps per figure (median)")
    ap.add_argument("--json", help="also write the rows to this file")
    args = ap.parse_args()
    threads = [int(x) for x in args.threads.split(",")]
    batches = [int(x) for x in args.batches.split(",")]
    torch.manual_seed(0)

    samples = {}
    for r in range(args.rounds):
        for t in threads:
            for side, figures in (
                ("pytorch", torch_round(t, batches, args.reps)),
                ("srpo-train", ours_round(args.kernels, t, batches, args.reps)),
            ):
                for key, v in figures.items():
                    samples.setdefault((side,) + key, []).append(v)
            print(f"round {r + 1}/{args.rounds}, {t} thread(s): done", flush=True)

    print(f"\ntorch {torch.__version__}, {torch.backends.cpu.get_cpu_capability()}; "
          f"steps/s, median of {args.rounds} interleaved rounds\n")
    print("| threads | batch | stage | PyTorch | srpo-train | ratio |")
    print("|---|---|---|---|---|---|")
    rows = []
    for t in threads:
        for b in batches:
            for stage in STAGES:
                theirs = statistics.median(samples[("pytorch", t, b, stage)])
                ours = statistics.median(samples[("srpo-train", t, b, stage)])
                rows.append(dict(threads=t, batch=b, stage=stage, pytorch=theirs,
                                 srpo_train=ours, ratio=ours / theirs))
                print(f"| {t} | {b} | {stage} | {theirs:.2f} | {ours:.2f} | {ours / theirs:.2f}× |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
