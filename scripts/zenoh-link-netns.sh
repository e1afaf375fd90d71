#!/usr/bin/env bash
# Cross-host streaming over iceoryx2's Zenoh link, on one machine: two network namespaces
# joined by a veth pair stand for two hosts, two iceoryx2 domains for their separate shared
# memory. Host A runs srpo-server --mode stream, an estimator and a link tunnel; host B runs a
# tunnel and a driver that receives, over Zenoh on the veth, the actions the server publishes.
# Needs root (ip netns) and the tunnel CLI pinned to the crates' iceoryx2:
#   cargo install iceoryx2-integrations-zenoh-link-tunnel-cli@=0.10.0 --locked
#   cargo build --release -p srpo-server -p srpo-model-cli -p srpo-example-stream
# Bounded: every process runs under `timeout`, everything is removed on exit.
# Prints the driver's JSON line and exits 0 iff every action arrived in order.
set -euo pipefail
cd "$(dirname "$0")/.."

BIN=${SRPO_BIN_DIR:-target/release}
TUNNEL=${TUNNEL:-$(command -v iox2-link-tunnel-zenoh || echo "$HOME/.cargo/bin/iox2-link-tunnel-zenoh")}
N=${N:-500}
for b in "$BIN/srpo-server" "$BIN/srpo-model" "$BIN/srpo-estimator" "$BIN/srpo-driver" "$TUNNEL"; do
    [ -x "$b" ] || { echo "missing $b (see the header of $0)" >&2; exit 2; }
done
[ "$(id -u)" = 0 ] || { echo "needs root for ip netns" >&2; exit 2; }

tag=srpo$$
work=$(mktemp -d /tmp/zl.XXXX)
A=${tag}a B=${tag}b
pids=()
cleanup() {
    for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
    wait 2>/dev/null || true
    ip netns del "$A" 2>/dev/null || true
    ip netns del "$B" 2>/dev/null || true
    rm -f /dev/shm/srpo_${tag}A_* /dev/shm/srpo_${tag}B_*
    rm -rf "$work"
}
trap cleanup EXIT

ip netns add "$A"
ip netns add "$B"
ip link add "${tag}va" type veth peer name "${tag}vb"
ip link set "${tag}va" netns "$A"
ip link set "${tag}vb" netns "$B"
ip -n "$A" addr add 10.203.0.1/30 dev "${tag}va"
ip -n "$B" addr add 10.203.0.2/30 dev "${tag}vb"
for ns in "$A" "$B"; do ip -n "$ns" link set lo up; done
ip -n "$A" link set "${tag}va" up
ip -n "$B" link set "${tag}vb" up

# one iceoryx2 config per "host": its own prefix (domain) and root; the tunnel reads
# ./config/iceoryx2.toml from its working directory
for h in A B; do
    mkdir -p "$work/$h/config" "$work/$h/root"
    printf '[global]\nprefix = "srpo_%s%s_"\nroot-path = "%s/"\n' "$tag" "$h" "$work/$h/root" \
        > "$work/$h/config/iceoryx2.toml"
done
cat > "$work/A/zenoh.json5" <<JSON
{ mode: "peer", listen: { endpoints: ["tcp/10.203.0.1:7447"] }, scouting: { multicast: { enabled: false } } }
JSON
cat > "$work/B/zenoh.json5" <<JSON
{ mode: "peer", connect: { endpoints: ["tcp/10.203.0.1:7447"] }, scouting: { multicast: { enabled: false } } }
JSON

"$BIN/srpo-model" import testdata/srpo-hopper/policy_hopper_seed0.pth --out "$work/models" >/dev/null
on() { local h=$1; shift; ip netns exec "$(eval echo \$$h)" "$@"; }
iox() { echo --domain "${tag}$1" --iox-root "$work/$1/root"; }

on A timeout 60 "$BIN/srpo-server" --models "$work/models" --service link/policy --mode stream \
    $(iox A) > "$work/server.log" 2>&1 &
pids+=($!)
for h in A B; do
    (cd "$work/$h" && on "$h" timeout 60 "$TUNNEL" --zenoh-config zenoh.json5 \
        --allow 'link/policy/actions*' --poll 1 > "$work/tunnel$h.log" 2>&1) &
    pids+=($!)
done
sleep 3   # the server's topics exist, the tunnels have met and bridged them
on B timeout 50 "$BIN/srpo-driver" --topic link/policy/actions --sources 1 --n "$N" --idle-s 10 \
    $(iox B) > "$work/driver.out" 2> "$work/driver.log" &
driver=$!
pids+=($driver)
sleep 2
on A timeout 40 "$BIN/srpo-estimator" --topic link/policy/obs --source 1 --n "$N" --rate-hz 200 \
    $(iox A) > "$work/estimator.out" 2> "$work/estimator.log"
status=0
wait "$driver" || status=$?
cat "$work/driver.out"
if [ "$status" != 0 ]; then
    for f in driver.log estimator.log tunnelA.log tunnelB.log server.log; do
        echo "== $f" >&2; tail -20 "$work/$f" >&2
    done
fi
exit "$status"
