#!/usr/bin/env bash
# Refresh requirements.lock: every runtime and dev dependency (all extras: dev, dask, postgres)
# and the build backend, pinned to one version each with the sha256 of every file PyPI serves
# for it. .ci/run, docker/Dockerfile and the README install from this file with
# `pip install --require-hashes`; pyproject.toml keeps the honest `>=` ranges.
#
#   tools/lock.sh              # re-resolve to the newest versions pyproject.toml allows
#   tools/lock.sh --check      # fail if requirements.lock is not what this script writes
#                              # for the pins already in it (inputs changed, lock not refreshed)
#   tools/lock.sh -P numpy     # upgrade only numpy (any `uv pip compile` option passes through)
#
# A refresh is a deliberate step: run tools/drift.sh first to see what the newest versions
# break, fix it, then refresh and commit the lock with the code that passes on it.
#
# Tool: `uv pip compile`. It reads pyproject.toml and its extras directly, writes the
# requirements.txt format that plain `pip install --require-hashes -r` consumes (so CI, the
# Dockerfile and a newcomer need nothing but pip to install from it), resolves for a named
# target (Python 3.11 on x86-64 manylinux, what CI and the image run) whatever machine runs the
# refresh, and takes ~1 s. pip-compile (pip-tools) writes the same format but resolves only for
# the interpreter it runs under and is much slower; a PEP 751 pylock.toml cannot yet be installed
# by the pip that python:3.11 images ship. uv is needed only here, by whoever refreshes the lock,
# and is installed into the project's .venv from PyPI when missing.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-.venv/bin/python}"
if ! "$PYTHON" -m uv --version >/dev/null 2>&1; then
    "$PYTHON" -m pip install -q 'uv>=0.5'
fi

check=0
if [ "${1:-}" = "--check" ]; then
    check=1
    shift
fi

# The build backend (pyproject's [build-system].requires) is locked too, so that
# `pip install --no-build-isolation --no-deps -e .` builds with a pinned, hashed setuptools.
build_in=$(mktemp)
trap 'rm -f "$build_in"' EXIT
"$PYTHON" - >"$build_in" <<'EOF'
import tomllib
with open("pyproject.toml", "rb") as f:
    print("\n".join(tomllib.load(f)["build-system"]["requires"]))
EOF

out=requirements.lock
if [ "$check" -eq 1 ]; then
    out=$(mktemp)
    cp requirements.lock "$out"  # uv keeps the pins of an existing output file
fi
# --no-header / --custom-compile-command: the file says how to regenerate it, not the temp path.
UV_CUSTOM_COMPILE_COMMAND="tools/lock.sh" "$PYTHON" -m uv pip compile \
    pyproject.toml "$build_in" \
    --extra dev --extra dask --extra postgres \
    --generate-hashes \
    --python-version 3.11 \
    --python-platform x86_64-manylinux_2_28 \
    --no-strip-extras \
    --index-url https://pypi.org/simple \
    --quiet \
    -o "$out" "$@"
# uv names the temporary input file in the "# via" comments: name what it stands for.
sed -i "s|$build_in|pyproject.toml (build-system)|g" "$out"
if [ "$check" -eq 1 ]; then
    if ! diff -u requirements.lock "$out"; then
        echo "requirements.lock is stale: run tools/lock.sh and commit it" >&2
        rm -f "$out"
        exit 1
    fi
    rm -f "$out"
    echo "requirements.lock is current"
else
    echo "wrote requirements.lock ($(grep -c '^[A-Za-z0-9]' requirements.lock) packages)"
fi
