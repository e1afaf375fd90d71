#!/usr/bin/env bash
# Installs the C client into target/c-client (debug build) and builds the examples against
# it the two documented ways: examples/cpp-controller with CMake (find_package), and
# examples/c-client/act.c with pkg-config. The tests (tests/tests/c_client.rs) run what this
# builds: target/c-examples/{cpp-controller,srpo-act}. Installs cmake, g++, pkg-config and valgrind
# with apt-get when missing. Part of scripts/test.sh, before cargo test.
set -euo pipefail
cd "$(dirname "$0")/.."

# shellcheck source=scripts/need.sh
source scripts/need.sh
need cmake cmake
need g++ g++
need pkg-config pkg-config
need valgrind valgrind

prefix=$PWD/target/c-client
out=$PWD/target/c-examples
# the workspace's selection, as scripts/test.sh builds: `-p srpo-client-ffi` alone would resolve
# the shared dependencies' features differently and build them twice
cargo build --quiet --workspace --bins --lib
bash scripts/install-c-client.sh --profile dev --no-build --prefix "$prefix" > /dev/null
mkdir -p "$out"
cmake -S examples/cpp-controller -B "$out/cpp-build" -DCMAKE_PREFIX_PATH="$prefix" -DCMAKE_BUILD_TYPE=Release > "$out/cmake.log" \
    || { cat "$out/cmake.log" >&2; exit 1; }
cmake --build "$out/cpp-build" --parallel 2 > "$out/build.log" || { cat "$out/build.log" >&2; exit 1; }
cp "$out/cpp-build/cpp-controller" "$out/"
# shellcheck disable=SC2046 # pkg-config's flags are meant to split
cc -std=c11 -Wall -Wextra -Werror -O2 -o "$out/srpo-act" examples/c-client/act.c \
    $(PKG_CONFIG_PATH="$prefix/lib/pkgconfig" pkg-config --cflags --libs srpo_client) -Wl,-rpath,"$prefix/lib"
echo "built $out/cpp-controller and $out/srpo-act against $prefix"
