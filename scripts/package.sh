#!/usr/bin/env bash
# Builds the Debian package srpo-serve_<version>_<arch>.deb with cargo-deb: srpo-server,
# srpo-client, srpo-model, the systemd unit srpo-server@.service, /etc/srpo-serve/example.toml,
# the docs and the C client (the [package.metadata.deb] section of server/Cargo.toml).
#   bash scripts/package.sh                          # release build -> target/debian/
#   bash scripts/package.sh --profile dev --out DIR  # the debug build (what the tests package)
# Install it with: apt install ./target/debian/srpo-serve_*.deb
set -euo pipefail
cd "$(dirname "$0")/.."

profile=release
out=target/debian
fast=""
while [ $# -gt 0 ]; do
    case "$1" in
        --profile) profile=$2; shift 2 ;;
        --out) out=$2; shift 2 ;;
        --fast) fast=--fast; shift ;;   # lighter compression (the tests' debug package)
        *) echo "usage: $0 [--profile release|dev] [--out DIR] [--fast]" >&2; exit 2 ;;
    esac
done

# cargo-deb is pinned: its handling of --profile dev (a warning today) may change
cargo_deb_version=3.8.0
if ! cargo deb --version 2>/dev/null | grep -q "$cargo_deb_version"; then
    cargo install cargo-deb --locked --version "$cargo_deb_version" --quiet
fi
# dev (the tests): the workspace's selection, which scripts/test.sh has built already (a
# narrower -p list resolves the dependencies' features anew and rebuilds them); release:
# only what the package holds
if [ "$profile" = dev ]; then
    selection=(--workspace)
else
    selection=(-p srpo-server -p srpo-client-cli -p srpo-model-cli -p srpo-client-ffi)
fi
cargo build --profile "$profile" --quiet "${selection[@]}" --bins --lib
# the C client as it lands under /usr (assets of [package.metadata.deb])
rm -rf target/deb-stage
bash scripts/install-c-client.sh --profile "$profile" --no-build --prefix /usr --destdir target/deb-stage > /dev/null
mkdir -p "$out"
# --no-build: the binaries were built above (cargo-deb builds only one package's)
cargo deb -p srpo-server --no-build --profile "$profile" --quiet $fast --output "$out/"
