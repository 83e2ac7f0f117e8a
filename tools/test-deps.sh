#!/usr/bin/env bash
# The system programs the test suite needs beyond Python, installed when missing (Debian/Ubuntu,
# as root): headless Chromium and a font for the report and /docs tests (tests/browser.py drives
# Debian's `chromium`, no browser download), and the PostgreSQL server binaries for the job-store
# tests (tests/conftest.py starts its own server on 127.0.0.1), and a C compiler `cc` for the
# exported C controller (tests/test_export.py compiles it). .ci/run calls this; so can you:
#
#   sudo tools/test-deps.sh        # ~1-2 min the first time, instant once installed
#
# Without them those tests skip with one line naming this script, except under
# CERTIFY_REQUIRE_SERVERS=1 (set by .ci/run), where a skip would hide an untested path and fails.
set -euo pipefail

browser=()   # with Debian's recommends, as CI has always installed it
server=()    # the server binaries only (~35 s)
compiler=()  # gcc as `cc`, with the C library's headers
if ! command -v chromium >/dev/null 2>&1 && [ ! -x "${CERTIFY_CHROMIUM:-/usr/bin/chromium}" ]; then
    browser=(chromium fonts-dejavu-core)
fi
if ! ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1 && ! command -v initdb >/dev/null 2>&1; then
    server=(postgresql)
fi
if ! command -v cc >/dev/null 2>&1; then
    compiler=(gcc libc6-dev)
fi
packages=("${browser[@]}" "${server[@]}" "${compiler[@]}")
if [ "${#packages[@]}" -eq 0 ]; then
    exit 0
fi
if ! command -v apt-get >/dev/null 2>&1 || [ "$(id -u)" -ne 0 ]; then
    echo "missing system packages: ${packages[*]} (Debian: sudo tools/test-deps.sh;" \
        "elsewhere install them with your package manager)" >&2
    exit 1
fi
echo "installing ${packages[*]} (apt-get)" >&2
apt-get update -qq  # once, for both
export DEBIAN_FRONTEND=noninteractive
if [ "${#browser[@]}" -gt 0 ]; then
    apt-get install -y -qq "${browser[@]}" >/dev/null
fi
if [ "${#server[@]}" -gt 0 ]; then
    apt-get install -y -qq --no-install-recommends "${server[@]}" >/dev/null
fi
if [ "${#compiler[@]}" -gt 0 ]; then
    apt-get install -y -qq --no-install-recommends "${compiler[@]}" >/dev/null
fi
