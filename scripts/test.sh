#!/usr/bin/env bash
# The whole test suite: the Rust workspace, then the Python client (client/python) against
# real srpo-server processes. Python packages go into a venv (.venv, or $SRPO_VENV): the
# client itself, the official iceoryx2 wheel (==0.10.0, the Rust crates' version),
# gymnasium[mujoco] and pytest. Then the Debian package (scripts/test-package.sh). Debian
# packages the tests use are installed with apt-get when missing: promtool (prometheus), which
# checks the metrics exposition, and systemd-analyze (systemd), which checks the unit.
set -euo pipefail
cd "$(dirname "$0")/.."

# need COMMAND PACKAGE: install PACKAGE with apt-get unless COMMAND is on the PATH
need() {
    command -v "$1" >/dev/null && return
    apt-get install -y --no-install-recommends "$2" >/dev/null \
        || { apt-get update >/dev/null && apt-get install -y --no-install-recommends "$2" >/dev/null; }
}
need promtool prometheus
need systemd-analyze systemd

# the C and C++ examples the tests run (tests/tests/c_client.rs); installs cmake, g++,
# pkg-config and valgrind when missing
bash scripts/build-c-examples.sh
# every binary the tests start, built once up front: a test that finds one missing builds it
# itself (procs::cargo_bin), serialised, while the other tests wait on it
cargo build --workspace --bins --quiet
cargo test --workspace

echo "== Python client"
venv=${SRPO_VENV:-.venv}
if ! python3 -m venv --help >/dev/null 2>&1; then
    apt-get install -y --no-install-recommends python3-venv
fi
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/pip" install --quiet ./client/python "gymnasium[mujoco]" pytest
SRPO_REQUIRE_GYM=1 SRPO_BIN_DIR="$PWD/target/debug" "$venv/bin/python" -m pytest -q client/python/tests

echo "== Debian package"
bash scripts/test-package.sh
