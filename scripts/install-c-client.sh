#!/usr/bin/env bash
# Builds the C ABI of srpo-client (crate client-ffi) and installs what C and C++ controllers
# link against:
#   PREFIX/include/srpo_client.h, srpo_client.hpp
#   PREFIX/lib/libsrpo_client.so, libsrpo_client.a
#   PREFIX/lib/pkgconfig/srpo_client.pc            (pkg-config --cflags --libs srpo_client)
#   PREFIX/lib/cmake/srpo_client/                  (find_package(srpo_client))
# Usage: bash scripts/install-c-client.sh [--prefix DIR (default /usr/local)]
#            [--profile release|dev] [--destdir DIR (staging root, as DESTDIR)]
#            [--no-build (the library of that profile is built already)]
set -euo pipefail
cd "$(dirname "$0")/.."

prefix=/usr/local
profile=release
destdir=""
build=1
while [ $# -gt 0 ]; do
    case "$1" in
        --prefix) prefix=$2; shift 2 ;;
        --profile) profile=$2; shift 2 ;;
        --destdir) destdir=$2; shift 2 ;;
        --no-build) build=0; shift ;;
        *) echo "usage: $0 [--prefix DIR] [--profile release|dev] [--destdir DIR] [--no-build]" >&2; exit 2 ;;
    esac
done

[ "$build" = 0 ] || cargo build --quiet --profile "$profile" -p srpo-client-ffi
out=target/$([ "$profile" = dev ] && echo debug || echo "$profile")
version=$(sed -n 's/^version = "\(.*\)"/\1/p' Cargo.toml | head -1)
root="$destdir$prefix"
install -d "$root/include" "$root/lib/pkgconfig" "$root/lib/cmake/srpo_client"
install -m 644 include/srpo_client.h include/srpo_client.hpp "$root/include/"
install -m 755 "$out/libsrpo_client.so" "$root/lib/"
install -m 644 "$out/libsrpo_client.a" "$root/lib/"
sed -e "s#@PREFIX@#$prefix#" -e "s#@VERSION@#$version#" client-ffi/srpo_client.pc.in > "$root/lib/pkgconfig/srpo_client.pc"
install -m 644 client-ffi/cmake/srpo_clientConfig.cmake "$root/lib/cmake/srpo_client/"
sed -e "s#@VERSION@#$version#" client-ffi/cmake/srpo_clientConfigVersion.cmake.in \
    > "$root/lib/cmake/srpo_client/srpo_clientConfigVersion.cmake"
echo "installed srpo_client $version into $root"
