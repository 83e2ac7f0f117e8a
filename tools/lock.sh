#!/usr/bin/env bash
# Refresh requirements.lock: every runtime and dev dependency (all extras: dev, dask, postgres)
# and the build backend, pinned to one version each with the sha256 of every file PyPI serves
# for it. .ci/run, docker/Dockerfile and the README install from this file with
# `pip install --require-hashes`; pyproject.toml keeps the honest `>=` ranges.
#
#   tools/lock.sh              # re-resolve everything to the newest versions pyproject allows
#   tools/lock.sh -P numpy     # upgrade only numpy, keep every other pin (options pass through
#                              # to `uv pip compile`)
#   tools/lock.sh --check      # offline: fail if a requirement of pyproject.toml is not met by
#                              # the lock's pins (a dependency added without a refresh)
#
# A refresh is a deliberate step: run tools/drift.sh first to see what the newest versions
# break, fix it, then refresh and commit the lock together with the code that passes on it.
#
# Tool: `uv pip compile`. It reads pyproject.toml and its extras directly, writes the
# requirements.txt format that plain `pip install --require-hashes -r` consumes (so CI, the
# Dockerfile and a newcomer need nothing but pip to install from it), resolves for a named
# target (Python 3.11 on x86-64 manylinux, what CI and the image run) whatever machine runs the
# refresh, and takes ~1 s. pip-compile (pip-tools) writes the same format but resolves only for
# the interpreter it runs under and is much slower; a PEP 751 pylock.toml cannot be installed by
# the pip that python:3.11 images ship. uv is needed only here, by whoever refreshes the lock,
# and is installed into the project's .venv from PyPI when missing.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-.venv/bin/python}"

if [ "${1:-}" = "--check" ]; then
    # Offline, in the gate (.ci/run): every requirement of pyproject.toml (dependencies, every
    # extra, the build backend) is met by the version the lock pins, so a dependency added or a
    # floor raised without a refresh fails here instead of installing an unlocked version.
    exec "$PYTHON" - <<'PY'
import re
import sys
import tomllib

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

with open("requirements.lock") as f:
    lock = f.read()
pins = {
    canonicalize_name(m[1]): m[2]
    for m in re.finditer(r"^([A-Za-z0-9][A-Za-z0-9._-]*)(?:\[[^\]]*\])?==([^\s\\;]+)", lock, re.M)
}
with open("pyproject.toml", "rb") as f:
    project = tomllib.load(f)
wanted = list(project["project"]["dependencies"]) + list(project["build-system"]["requires"])
for extra in project["project"].get("optional-dependencies", {}).values():
    wanted += extra
stale = []
for line in wanted:
    req = Requirement(line)
    if req.marker is not None and not req.marker.evaluate({"python_version": "3.11"}):
        continue
    pin = pins.get(canonicalize_name(req.name))
    if pin is None or not req.specifier.contains(pin, prereleases=True):
        stale.append(f"{line}: the lock pins {pin or 'nothing'}")
if stale:
    sys.exit("requirements.lock does not meet pyproject.toml (run tools/lock.sh):\n  "
             + "\n  ".join(stale))
print(f"requirements.lock meets pyproject.toml ({len(pins)} pins)")
PY
fi

if ! "$PYTHON" -m uv --version >/dev/null 2>&1; then
    "$PYTHON" -m pip install -q 'uv>=0.5'
fi

# The build backend (pyproject's [build-system].requires) is locked too, so that
# `pip install --no-build-isolation --no-deps -e .` builds with a pinned, hashed setuptools.
build_in=$(mktemp)
trap 'rm -f "$build_in"' EXIT
"$PYTHON" - >"$build_in" <<'PY'
import tomllib
with open("pyproject.toml", "rb") as f:
    print("\n".join(tomllib.load(f)["build-system"]["requires"]))
PY

# uv keeps the pins already in requirements.lock unless told to upgrade (-P NAME, -U): with no
# options the refresh re-resolves everything to the newest allowed versions.
if [ "$#" -eq 0 ]; then
    set -- --upgrade
fi
# UV_CUSTOM_COMPILE_COMMAND: the file's header says how to regenerate it.
UV_CUSTOM_COMPILE_COMMAND="tools/lock.sh" "$PYTHON" -m uv pip compile \
    pyproject.toml "$build_in" \
    --extra dev --extra dask --extra postgres \
    --generate-hashes \
    --python-version 3.11 \
    --python-platform x86_64-manylinux_2_28 \
    --no-strip-extras \
    --index-url https://pypi.org/simple \
    --quiet \
    -o requirements.lock "$@"
# uv names the temporary input file in the "# via" comments: name what it stands for.
sed -i "s|$build_in|pyproject.toml (build-system)|g" requirements.lock
echo "wrote requirements.lock ($(grep -c '^[A-Za-z0-9]' requirements.lock) packages)"
