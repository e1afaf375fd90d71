#!/usr/bin/env bash
# srpo-train's training steps against PyTorch's (the official SRPO update steps), interleaved in
# one run on this machine: builds srpo-kernels, puts torch into a venv (target/torch-venv, or
# $SRPO_TORCH_VENV; about 4 GB with the CUDA wheels PyPI's torch pulls in) and runs
# scripts/torch_side_by_side.py. Arguments go to that script (--threads, --batches, --rounds,
# --reps, --json FILE).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --quiet -p srpo-benches --bin srpo-kernels
venv=${SRPO_TORCH_VENV:-target/torch-venv}
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/python" -c "import torch" 2>/dev/null || "$venv/bin/pip" install --quiet torch
exec "$venv/bin/python" scripts/torch_side_by_side.py --kernels target/release/srpo-kernels "$@"
