# Sourced by the test scripts. need COMMAND PACKAGE: install the Debian PACKAGE with apt-get
# unless COMMAND is on the PATH (updating the package lists once if the first try fails).
need() {
    command -v "$1" >/dev/null && return
    apt-get install -y --no-install-recommends "$2" >/dev/null \
        || { apt-get update >/dev/null && apt-get install -y --no-install-recommends "$2" >/dev/null; }
}
