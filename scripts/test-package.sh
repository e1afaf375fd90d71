#!/usr/bin/env bash
# The .deb, checked without installing it: builds it (debug profile) with scripts/package.sh,
# checks its contents and control data, runs `systemd-analyze verify` on its unit, checks the
# shipped example config with the shipped server, simulates `apt install` on this system, and
# runs the packaged srpo-server from the unpacked package against the packaged srpo-client.
# Part of scripts/test.sh. (.ci/run also installs it for real, on CI's throwaway machine.)
set -euo pipefail
cd "$(dirname "$0")/.."

hang=300   # seconds: only catches hangs (srpo_tests::HANG)
work=$(mktemp -d)
domain="pkg$$"
server_pid=""
installed=""
cleanup() {
    if [ -n "$server_pid" ]; then kill -TERM "$server_pid" 2>/dev/null || true; wait "$server_pid" 2>/dev/null || true; fi
    if [ -n "$installed" ]; then apt-get remove --purge -y srpo-serve > /dev/null 2>&1 || true; fi
    rm -rf "$work"
    rm -f /dev/shm/srpo_"${domain}"_*
}
trap cleanup EXIT
fail() { echo "test-package: $*" >&2; exit 1; }

bash scripts/package.sh --profile dev --fast --out "$work/deb" 2>"$work/package.log" || { cat "$work/package.log" >&2; fail "packaging failed"; }
debs=("$work"/deb/srpo-serve_*.deb)
[ ${#debs[@]} -eq 1 ] && [ -f "${debs[0]}" ] || fail "expected one srpo-serve_*.deb, found: ${debs[*]}"
deb=${debs[0]}

echo "== contents of $(basename "$deb")"
dpkg-deb --contents "$deb" | awk '{print $6}' | sed 's#^\./#/#' > "$work/contents"
for path in /usr/bin/srpo-server /usr/bin/srpo-client /usr/bin/srpo-model \
    /lib/systemd/system/srpo-server@.service /etc/srpo-serve/example.toml \
    /usr/share/doc/srpo-serve/DEPLOYING.md /usr/share/doc/srpo-serve/copyright \
    /usr/include/srpo_client.h /usr/include/srpo_client.hpp /usr/lib/libsrpo_client.so \
    /usr/lib/libsrpo_client.a /usr/lib/pkgconfig/srpo_client.pc \
    /usr/lib/cmake/srpo_client/srpo_clientConfig.cmake; do
    grep -qx "$path" "$work/contents" || fail "$path is not in the package"
done
[ "$(dpkg-deb --field "$deb" Package)" = srpo-serve ] || fail "package name"
dpkg-deb --field "$deb" Depends | grep -q adduser || fail "Depends lacks adduser (postinst adds the user)"
dpkg-deb --ctrl-tarfile "$deb" | tar -xO ./conffiles | grep -qx /etc/srpo-serve/example.toml \
    || fail "/etc/srpo-serve/example.toml is not a conffile"

root="$work/root"
dpkg-deb -x "$deb" "$root"

echo "== systemd-analyze verify srpo-server@.service"
# verify needs ExecStart's binary at its path: point it at the unpacked one, change nothing else
sed "s#/usr/bin/srpo-server#$root/usr/bin/srpo-server#g" "$root/lib/systemd/system/srpo-server@.service" \
    > "$work/srpo-server@robot1.service"
if command -v systemd-analyze >/dev/null; then
    out=$(systemd-analyze verify "$work/srpo-server@robot1.service" 2>&1) || fail "systemd-analyze verify: $out"
    [ -z "$out" ] || fail "systemd-analyze verify warned: $out"
else
    fail "systemd-analyze not found (Debian's systemd package)"
fi

echo "== apt install (simulated)"
apt-get install --simulate --no-install-recommends "$deb" > "$work/apt.log" 2>&1 || { cat "$work/apt.log" >&2; fail "apt-get install --simulate"; }
grep -q "^Inst srpo-serve" "$work/apt.log" || { cat "$work/apt.log" >&2; fail "apt would not install srpo-serve"; }

echo "== the shipped example config, checked by the shipped server"
mkdir -p "$work/models"
"$root/usr/bin/srpo-server" --config "$root/etc/srpo-serve/example.toml" --models "$work/models" --check > "$work/check.toml" \
    || fail "the example config does not pass --check"

# serve_and_ask ROOT USER: ROOT/usr/bin/srpo-server (run as USER, "" for us) on the hopper
# fixture imported by ROOT's srpo-model, asked by ROOT's srpo-client; prints the answer
serve_and_ask() {
    local root=$1 as=() dir
    [ -n "$2" ] && as=(setpriv --reuid="$2" --regid="$2" --init-groups --)
    dir=$(mktemp -d -p "$work")
    # the fixture goes in with the user's files: the clone may sit where only we can read
    cp testdata/srpo-hopper/policy_hopper_seed0.pth "$dir/"
    [ -n "$2" ] && chown -R "$2" "$dir"
    "${as[@]}" "$root/usr/bin/srpo-model" import "$dir/policy_hopper_seed0.pth" --out "$dir/models" > /dev/null
    sed -e "s#^models = .*#models = \"$dir/models\"#" -e "s#^service = .*#service = \"pkg/policy\"#" \
        -e "s#^metrics-addr = .*#metrics-addr = \"127.0.0.1:0\"#" "$root/etc/srpo-serve/example.toml" > "$dir/robot.toml"
    printf 'domain = "%s"\niox-root = "%s"\n' "$domain" "$dir/iox" >> "$dir/robot.toml"
    "${as[@]}" "$root/usr/bin/srpo-server" --config "$dir/robot.toml" 2>"$dir/server.log" &
    server_pid=$!
    local client=("${as[@]}" "$root/usr/bin/srpo-client" --service pkg/policy --domain "$domain" --iox-root "$dir/iox")
    local deadline=$((SECONDS + hang))
    until "${client[@]}" status > /dev/null 2>&1; do
        kill -0 "$server_pid" 2>/dev/null || { cat "$dir/server.log" >&2; fail "the server exited"; }
        [ $SECONDS -lt $deadline ] || { cat "$dir/server.log" >&2; fail "the server did not come up"; }
        sleep 0.1
    done
    local answer
    answer=$("${client[@]}" act --obs=0.1,0.2,0.3,0.4,0.5,0.6,0.7,0.8,0.9,1.0,1.1 --json)
    echo "$answer" | grep -q '"model_version": *1' || fail "unexpected answer: $answer"
    kill -TERM "$server_pid"
    wait "$server_pid" || fail "the server did not stop cleanly on SIGTERM"
    server_pid=""
    echo "$answer"
}

echo "== the packaged server answers the packaged client (unpacked)"
answer=$(serve_and_ask "$root" "")

if [ "${SRPO_PACKAGE_INSTALL:-0}" = 1 ]; then
    # only where the machine is thrown away after (.ci/run): this changes the system
    echo "== apt install, for real; the installed server, as its user, answers a client"
    installed=1
    apt-get install -y --no-install-recommends "$deb" > "$work/apt.log" 2>&1 || { cat "$work/apt.log" >&2; fail "apt-get install"; }
    getent passwd srpo > /dev/null || fail "postinst did not create the srpo user"
    [ "$(stat -c %U /var/lib/srpo-serve/models)" = srpo ] || fail "/var/lib/srpo-serve/models is not srpo's"
    /usr/bin/srpo-server --config /etc/srpo-serve/example.toml --check > /dev/null || fail "installed example config"
    chmod o+rx "$work"
    answer=$(serve_and_ask "" srpo)
    pkg-config --libs srpo_client | grep -q -- -lsrpo_client || fail "pkg-config does not find the installed C client"
    apt-get remove --purge -y srpo-serve > "$work/apt.log" 2>&1 || { cat "$work/apt.log" >&2; fail "apt-get remove --purge"; }
    installed=""
    [ ! -e /usr/bin/srpo-server ] || fail "purge left /usr/bin/srpo-server"
    ! getent passwd srpo > /dev/null || fail "purge left the srpo user"
fi
echo "test-package: ok ($answer)"
