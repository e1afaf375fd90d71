"""`srpo-ping`: client-side round-trip latency from Python, back to back.

    srpo-ping --service NAME [-n 20000] [--wait spin|block] [--json]

Sends zero observations (after 1000 warm-up requests) and prints p50 / p99 / p99.9 of the
time `PolicyClient.act` takes, the number the Rust `srpo-client ping` prints for Rust.
"""

import argparse
import json
import sys
import time

import numpy as np

from . import errors
from .client import PolicyClient


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="srpo-ping", description="Round-trip latency of PolicyClient.act from Python.")
    p.add_argument("--service", required=True, help="iceoryx2 service the server answers on")
    p.add_argument("-n", type=int, default=20_000, help="timed requests (default 20000)")
    p.add_argument("--wait", choices=["spin", "block"], default="block", help="how the client waits")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--domain", default=None, help="iceoryx2 domain of the server")
    p.add_argument("--iox-root", default=None, help="iceoryx2 root directory of the server")
    args = p.parse_args(argv)
    if args.n < 1:
        p.error("-n must be at least 1")
    try:
        with PolicyClient(args.service, wait=args.wait, domain=args.domain, iox_root=args.iox_root) as c:
            obs = np.zeros(c.obs_dim, dtype=np.float32)
            for _ in range(1000):
                c.act(obs)
            t = np.empty(args.n)
            for i in range(args.n):
                t0 = time.perf_counter()
                c.act(obs)
                t[i] = time.perf_counter() - t0
    except errors.ClientError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    us = t * 1e6
    report = {"n": args.n, "wait": args.wait,
              "p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99)),
              "p999_us": float(np.percentile(us, 99.9))}
    if args.json:
        print(json.dumps(report))
    else:
        print(f"{args.n} requests ({args.wait}): p50 {report['p50_us']:.2f} µs  p99 {report['p99_us']:.2f} µs  p99.9 {report['p999_us']:.2f} µs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
