#!/usr/bin/env bash
# The main job end to end on the bundled hopper policy: import it into a versioned model file,
# serve it over iceoryx2 shared memory, drive it with the 1 kHz example controller (blocking,
# then spinning), and print the action latency percentiles.
set -euo pipefail
cd "$(dirname "$0")/.."

cargo build --release --quiet -p srpo-model-cli -p srpo-server -p srpo-client-cli -p srpo-example-controller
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

echo "== 1. import the bundled PyTorch policy (torch.save format) into a versioned model file"
"$bin/srpo-model" import testdata/srpo-hopper/policy_hopper_seed0.pth --out "$work/models" --dataset "hopper fixture"

for wait in block spin; do
    echo
    echo "== 2. serve it (--wait $wait) and drive it with a 1 kHz controller for 2 s"
    "$bin/srpo-server" --models "$work/models" --service demo --wait "$wait" --domain "$domain" \
        --iox-root "$work/iox" --stats-secs 0 2>"$work/server-$wait.log" &
    server_pid=$!
    "$bin/srpo-controller" --service demo --wait "$wait" --rate-hz 1000 --ticks 2000 \
        --domain "$domain" --iox-root "$work/iox"
    echo "-- back-to-back round trips, client side:"
    "$bin/srpo-client" --service demo --wait "$wait" --domain "$domain" --iox-root "$work/iox" ping -n 20000
    kill -TERM "$server_pid"; wait "$server_pid" || true; server_pid=""
done
