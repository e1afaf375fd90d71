#!/usr/bin/env bash
# The main job end to end on built-in data, nothing to download: train an SRPO policy
# (tiny preset) on the built-in Pendulum-v1 dataset, serve the newest model version over
# iceoryx2 shared memory, evaluate it through the server — in gymnasium with srpo-eval when the
# Python client and gymnasium are installed (scripts/test.sh installs them into .venv), else on
# the Rust port of Pendulum-v1 — and print the return and the latency percentiles.
set -euo pipefail
cd "$(dirname "$0")/.."

cargo build --release --quiet -p srpo-train -p srpo-server -p srpo-client-cli -p srpo-benches
bin=target/release
work=$(mktemp -d)
domain="demo$$"
server_pid=""
cleanup() {
    if [ -n "$server_pid" ]; then kill -TERM "$server_pid" 2>/dev/null || true; wait "$server_pid" 2>/dev/null || true; fi
    rm -rf "$work"
    # the domain's iceoryx2 management segment (its servers removed their own resources)
    rm -f /dev/shm/srpo_"${domain}"_*
}
trap cleanup EXIT

echo "== 1. train SRPO (behaviour model, IQL critic, policy; --preset tiny) on the built-in Pendulum-v1 data"
"$bin/srpo-train" --builtin pendulum-medium --preset tiny --out "$work/models" --no-progress
model=$(ls "$work"/models/model-v*.safetensors | sort | tail -1)

echo
echo "== 2. serve the newest version ($(basename "$model"))"
"$bin/srpo-server" --models "$work/models" --service demo --wait block --domain "$domain" \
    --iox-root "$work/iox" --stats-secs 0 2>"$work/server.log" &
server_pid=$!

python=${SRPO_PYTHON:-.venv/bin/python}
echo
if [ -x "$python" ] && "$python" -c 'import srpo_client, gymnasium' 2>/dev/null; then
    echo "== 3. evaluate through the server: 10 gymnasium Pendulum-v1 episodes, every action from srpo-server"
    for wait in block spin; do
        "$python" -m srpo_client.eval --service demo --env Pendulum-v1 --episodes 10 --wait "$wait" \
            --domain "$domain" --iox-root "$work/iox"
    done
else
    echo "== 3. evaluate through a server: 10 episodes of the Rust Pendulum-v1 (no gymnasium here:"
    echo "      bash scripts/test.sh installs it into .venv)"
    "$bin/srpo-bench" --model "$model" --policies srpo --eval pendulum --episodes 10 --sizes '' \
        --rounds 1 --n 2000 --out "$work/bench" --no-progress 2>/dev/null | sed -n '/^| policy | environment/,/^$/p'
fi

echo
echo "== 4. back-to-back round trips from a Rust client (block mode):"
"$bin/srpo-client" --service demo --wait block --domain "$domain" --iox-root "$work/iox" ping -n 20000
