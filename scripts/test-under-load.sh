#!/usr/bin/env bash
# The test suite with a CPU hog on every core, as on a developer's busy laptop or a robot
# computer running its perception stack: must pass like the quiet run, only slower.
#
#   bash scripts/test-under-load.sh                 # the whole suite (scripts/test.sh)
#   bash scripts/test-under-load.sh cargo test -p srpo-tests --test integration
#
# SRPO_HOGS (default: one per core) busy loops at nice SRPO_HOG_NICE (default 0: the same
# priority as the tests). Prints the wall time at the end.
set -euo pipefail
cd "$(dirname "$0")/.."

hogs=${SRPO_HOGS:-$(nproc)}
nice_level=${SRPO_HOG_NICE:-0}
pids=()
stop_hogs() {
    if [ ${#pids[@]} -gt 0 ]; then
        kill "${pids[@]}" 2>/dev/null || true
        wait "${pids[@]}" 2>/dev/null || true
    fi
}
trap stop_hogs EXIT
for _ in $(seq "$hogs"); do
    nice -n "$nice_level" bash -c 'while :; do :; done' &
    pids+=("$!")
done
echo "== $hogs CPU hogs at nice $nice_level: ${pids[*]}"

start=$(date +%s)
if [ $# -gt 0 ]; then
    "$@"
else
    bash scripts/test.sh
fi
echo "== passed under load in $(($(date +%s) - start)) s"
