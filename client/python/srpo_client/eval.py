"""`srpo-eval`: gymnasium episodes with every action from srpo-server.

    srpo-eval --service NAME --env ENV --episodes N [--json]

Seeds follow the evaluation protocol: episode i is reset with seed 1001 + i. The served
action (the policy's tanh output in [-1, 1]) is scaled by the environment's action bound
(`--action-scale env`, as srpo-train scales datasets whose actions exceed 1) unless a number
is given. Reports mean ± std return, the D4RL-normalized score where reference scores are
known, the model version(s) that answered, client-side latency percentiles per step and the
server's own time per request (the answers' compute time).
"""

import argparse
import json
import sys
import time

import numpy as np

from . import errors
from .client import PolicyClient

#: D4RL reference returns (random, expert) per environment family.
D4RL_REFERENCE = {
    "halfcheetah": (-280.178953, 12135.0),
    "hopper": (-20.272305, 3234.3),
    "walker2d": (1.629008, 4592.3),
}


def normalized_score(env_id: str, ret: float):
    """100 · (ret − random) / (expert − random) for known D4RL families, else None."""
    family = env_id.split("-")[0].lower()
    ref = D4RL_REFERENCE.get(family)
    if ref is None:
        return None
    random, expert = ref
    return 100.0 * (ret - random) / (expert - random)


def percentile_us(samples, q):
    if not samples:
        return None
    return float(np.percentile(np.asarray(samples) * 1e6, q))


def run(args) -> dict:
    import gymnasium as gym  # imported here so that `--help` works without gymnasium

    env = gym.make(args.env)
    high = np.asarray(env.action_space.high, dtype=np.float64)
    scale = high if args.action_scale == "env" else float(args.action_scale)
    returns, versions, latency, compute = [], set(), [], []
    with PolicyClient(
        args.service,
        wait=args.wait,
        timeout=args.timeout,
        domain=args.domain,
        iox_root=args.iox_root,
    ) as client:
        obs_dim = int(np.prod(env.observation_space.shape))
        if obs_dim != client.obs_dim:
            raise errors.DimMismatch(f"{args.env}'s observation", client.obs_dim, obs_dim)
        for i in range(args.episodes):
            obs, _ = env.reset(seed=args.seed + i)
            total, done, steps = 0.0, False, 0
            while not done:
                t = time.perf_counter()
                action, version = client.act(obs)
                latency.append(time.perf_counter() - t)
                compute.append(client.last_compute_ns * 1e-9)
                versions.add(version)
                obs, reward, terminated, truncated, _ = env.step(
                    np.clip(action * scale, env.action_space.low, env.action_space.high)
                )
                total += float(reward)
                steps += 1
                done = terminated or truncated or (args.max_steps and steps >= args.max_steps)
            returns.append(total)
            if not args.json:
                print(f"episode {i + 1}/{args.episodes}: return {total:.1f} ({steps} steps)", file=sys.stderr)
    env.close()
    mean, std = float(np.mean(returns)), float(np.std(returns))
    return {
        "env": args.env,
        "episodes": args.episodes,
        "return_mean": mean,
        "return_std": std,
        "normalized_score": normalized_score(args.env, mean),
        "model_versions": sorted(versions),
        "latency_us": {"p50": percentile_us(latency, 50), "p99": percentile_us(latency, 99)},
        "server_compute_us": {"p50": percentile_us(compute, 50), "p99": percentile_us(compute, 99)},
        "wait": args.wait,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="srpo-eval",
        description="Run gymnasium episodes with every action from srpo-server over iceoryx2.",
    )
    p.add_argument("--service", required=True, help="iceoryx2 service the server answers on")
    p.add_argument("--env", required=True, help="gymnasium id, e.g. HalfCheetah-v5, Hopper-v5, Pendulum-v1")
    p.add_argument("--episodes", type=int, default=10, help="episodes (default 10)")
    p.add_argument("--seed", type=int, default=1001, help="seed of the first episode (default 1001)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.add_argument("--wait", choices=["spin", "block"], default="block", help="how the client waits for answers")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for one answer")
    p.add_argument("--action-scale", default="env", help="'env' (the action bound) or a number")
    p.add_argument("--max-steps", type=int, default=0, help="cut episodes after this many steps (0: the env's limit)")
    p.add_argument("--domain", default=None, help="iceoryx2 domain of the server (srpo-server --domain)")
    p.add_argument("--iox-root", default=None, help="iceoryx2 root directory (srpo-server --iox-root)")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("--episodes must be at least 1")
    if args.action_scale != "env":
        try:
            float(args.action_scale)
        except ValueError:
            p.error(f"--action-scale: {args.action_scale!r} is neither 'env' nor a number")
    try:
        report = run(args)
    except errors.ClientError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except ImportError as e:
        print(f"error: {e} (install gymnasium: pip install 'srpo-client[eval]')", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(report))
    else:
        norm = report["normalized_score"]
        lat, srv = report["latency_us"], report["server_compute_us"]
        print(
            f"{args.env}: return {report['return_mean']:.1f} ± {report['return_std']:.1f} over {args.episodes} episodes"
            + (f", D4RL-normalized {norm:.1f}" if norm is not None else "")
            + f"; model versions {report['model_versions']}; latency per step p50 {lat['p50']:.1f} µs, p99 {lat['p99']:.1f} µs ({args.wait}); server p50 {srv['p50']:.1f} µs"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
