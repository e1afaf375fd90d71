#!/usr/bin/env bash
# The whole test suite: the Rust workspace, then the Python client (client/python) against
# real srpo-server processes. Python packages go into a venv (.venv, or $SRPO_VENV): the
# client itself, the official iceoryx2 wheel (==0.10.0, the Rust crates' version),
# gymnasium[mujoco] and pytest. Then the Debian package (scripts/test-package.sh). Debian
# packages the tests use are installed with apt-get when missing: promtool (prometheus), which
# checks the metrics exposition, and systemd-analyze (systemd), which checks the unit.
set -euo pipefail
cd "$(dirname "$0")/.."

# shellcheck source=scripts/need.sh
source scripts/need.sh
need promtool prometheus
need systemd-analyze systemd

# every binary the tests start, and the C and C++ examples (tests/tests/c_client.rs), built
# up front with the workspace's selection (procs::cargo_bin's build is then a no-op); installs
# cmake, g++, pkg-config and valgrind when missing
bash scripts/build-c-examples.sh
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
