#!/usr/bin/env python3
"""PyTorch's run of the behaviour stage that `srpo-train`'s must repeat step by step.

Writes testdata/behavior-run/: `init.safetensors` (a PyTorch-initialised ScoreNet_IDQL, upstream
names, `torch.manual_seed(0)`), `final.safetensors` (the same network after STEPS updates of
upstream's `SRPO_Behavior.update_behavior`: ε-loss summed over the action, AdamW 3e-4, weight
decay 0.01, dropout 0.1 in train mode) and `run.json` (the data, the seed, the loss of each step).

Every random draw of a step — the times t, the noise z and the dropout masks — is made here by a
copy of `srpo_nn::rng::Rng` (xoshiro256++ seeded through SplitMix64, Box–Muller normals) in the
order `BehaviorStage::step` draws them, so the test can drive the trainer's own step with
`Rng::new(seed)` and compare. If that order changes on purpose, run this again:

    /path/to/venv/bin/python testdata/make_behavior_run.py     # torch, numpy, safetensors

The widths are small (hidden 16, ff 64, 2 blocks; the time embedding is upstream's 64 → 128)
so the fixture stays small; the batch of 70 spans two of the dropout's 64-sample streams.
"""
import json
import math
import os
import sys

import numpy as np
import torch
from safetensors.torch import save_file

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "scripts"))
from torch_side_by_side import ScoreNet, marginal  # noqa: E402 - upstream's modules in torch

OBS, ACT, HIDDEN, FF, BLOCKS = 5, 3, 16, 64, 2
ROWS, BATCH, STEPS, SEED, P = 140, 70, 40, 11, np.float32(0.1)
BLOCK_COLS = 64  # srpo_nn::tensor::BLOCK_COLS: samples per dropout stream
M64 = (1 << 64) - 1


def rotl(x, k):
    return ((x << k) | (x >> (64 - k))) & M64


class Rng:
    """srpo_nn::rng::Rng, draw for draw."""

    def __init__(self, seed):
        x, self.s = seed & M64, []
        for _ in range(4):
            x = (x + 0x9E3779B97F4A7C15) & M64
            z = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & M64
            z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M64
            self.s.append(z ^ (z >> 31))

    def next_u64(self):
        s = self.s
        out = (rotl((s[0] + s[3]) & M64, 23) + s[0]) & M64
        t = (s[1] << 17) & M64
        s[2] ^= s[0]
        s[3] ^= s[1]
        s[1] ^= s[2]
        s[0] ^= s[3]
        s[2] ^= t
        s[3] = rotl(s[3], 45)
        return out

    def uniform(self):
        return np.float32((self.next_u64() >> 40) * (1.0 / (1 << 24)))

    def uniform_f64(self):
        return (self.next_u64() >> 11) * (1.0 / (1 << 53))

    def normal(self):
        u1 = 1.0 - self.uniform_f64()
        u2 = self.uniform_f64()
        return np.float32(math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2))


def dropout_mask(rng, n):
    """Dropout::forward_train's mask, [n, HIDDEN]: one seed per call, a stream per 64 samples."""
    seed, keep = rng.next_u64(), np.float32(1.0) / (np.float32(1.0) - P)
    mask = np.zeros((n, HIDDEN), np.float32)
    for j0 in range(0, n, BLOCK_COLS):
        r = Rng((seed + j0 // BLOCK_COLS) & M64)
        for j in range(j0, min(j0 + BLOCK_COLS, n)):
            for i in range(HIDDEN):
                mask[j, i] = 0.0 if r.uniform() < P else keep
    return torch.from_numpy(mask)


def upstream_names(net):
    """The state_dict as SRPO_Behavior saves it (`diffusion_behavior.main.*` for the ResNet)."""
    out = {}
    for k, v in net.state_dict().items():
        main = k.startswith(("fc.", "blocks.", "out_fc."))
        out["diffusion_behavior." + ("main." if main else "") + k] = v.detach().clone().contiguous()
    return out


def main():
    torch.manual_seed(0)
    net = ScoreNet(OBS, ACT, hidden=HIDDEN, blocks=BLOCKS, ff=FF)
    init = upstream_names(net)
    data_s = torch.randn(ROWS, OBS) * 2.0
    data_a = torch.rand(ROWS, ACT) * 2 - 1
    opt = torch.optim.AdamW(net.parameters(), lr=3e-4)
    rng, losses = Rng(SEED), []
    for k in range(STEPS):
        rows = slice((k % (ROWS // BATCH)) * BATCH, (k % (ROWS // BATCH) + 1) * BATCH)
        s, a = data_s[rows], data_a[rows]
        t = torch.tensor([rng.uniform() * (np.float32(1.0) - np.float32(1e-3)) + np.float32(1e-3) for _ in range(BATCH)], dtype=torch.float32)
        z = torch.tensor([[rng.normal() for _ in range(ACT)] for _ in range(BATCH)], dtype=torch.float32)
        masks = [dropout_mask(rng, BATCH) for _ in range(BLOCKS)]
        alpha, sigma = marginal(t)
        x = a * alpha[:, None] + z * sigma[:, None]
        # upstream's forward in train mode, its nn.Dropout replaced by the masks drawn above
        h = net.fc(torch.cat([x, s, net.cond_model(net.embed(t))], dim=-1))
        for b, m in zip(net.blocks, masks):
            h = h + b.fc2(b.act(b.fc1(b.layer_norm(h * m))))
        eps = net.out_fc(net.act(h))
        loss = torch.mean(torch.sum((eps - z) ** 2, dim=1))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    out = os.path.join(os.path.dirname(__file__), "behavior-run")
    os.makedirs(out, exist_ok=True)
    save_file(init, os.path.join(out, "init.safetensors"))
    save_file(upstream_names(net), os.path.join(out, "final.safetensors"))
    run = {
        "torch": torch.__version__, "seed": SEED, "steps": STEPS, "batch": BATCH, "lr": 3e-4,
        "s": data_s.tolist(), "a": data_a.tolist(), "losses": losses,
    }
    with open(os.path.join(out, "run.json"), "w") as f:
        json.dump(run, f)
    print(f"{STEPS} steps, loss {losses[0]:.4f} -> {losses[-1]:.4f}; wrote {out}")


if __name__ == "__main__":
    main()
