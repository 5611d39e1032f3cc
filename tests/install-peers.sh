#!/usr/bin/env bash
# The peers the tests check PIN against (tests/peers.py) that come from Debian's registry, installed
# once per machine: the reference OpenIGTLink C++ library (headers and its example programs) and
# Chromium (the session report's browser test, driven by Playwright).
# Node.js and npm (Foxglove's schemas) are on the machine already. Runs as root, or through sudo.
set -euo pipefail
needed=()
[ -d /usr/include/openigtlink ] || needed+=(libopenigtlink-dev)
[ -d /usr/share/doc/openigtlink-examples/examples ] || needed+=(openigtlink-examples)
command -v chromium >/dev/null || needed+=(chromium)
[ ${#needed[@]} -eq 0 ] && exit 0
as_root=""; [ "$(id -u)" -eq 0 ] || as_root="sudo"
echo "installing the tests' peers from Debian: ${needed[*]}" >&2
$as_root apt-get install -y -q "${needed[@]}" >/dev/null 2>&1 \
    || { $as_root apt-get update -q >/dev/null && $as_root apt-get install -y -q "${needed[@]}" >/dev/null; }
