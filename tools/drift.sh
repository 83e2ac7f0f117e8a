#!/usr/bin/env bash
# Drift check, outside the gate: install the newest versions pyproject.toml allows (not the lock)
# into a scratch venv and run what .ci/run runs on the lock: lint, format, types, the generated
# files' checks and the fast test lane (-m "not slow"). Prints which locked versions moved and
# which step broke; exits 1 when something did. Nothing here changes the lock: a refresh
# (tools/lock.sh) stays a deliberate step, taken once this prints "nothing broke".
#
#   tools/drift.sh                 # ~1 min install + the fast lane (see README, Tests)
#   DRIFT_PYTEST_ARGS="tests/test_gp.py" tools/drift.sh   # other tests instead of the lane
#   KEEP=1 tools/drift.sh          # keep the scratch venv (its path is printed) to dig in
set -uo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)
venv=$(mktemp -d -t certify-drift.XXXXXX)
if [ -z "${KEEP:-}" ]; then
    trap 'rm -rf "$venv"' EXIT
fi
echo "scratch venv: $venv"
python3 -m venv "$venv"
# the build tools too: the venv's bundled setuptools is old, and the lock pins the newest
"$venv/bin/python" -m pip install -q --upgrade pip setuptools wheel
# --upgrade-strategy eager: every dependency at the newest version the ranges allow, as a new
# user's `pip install funnel-certify[dev]` would get it today.
if ! "$venv/bin/python" -m pip install -q --upgrade --upgrade-strategy eager \
    -e ".[dev,dask,postgres]"; then
    echo "BROKE: the newest allowed versions do not install" >&2
    exit 1
fi

echo
echo "== versions that differ from requirements.lock (locked -> newest)"
"$venv/bin/python" - "$root/requirements.lock" <<'PY'
import importlib.metadata as md
import re
import sys

from packaging.utils import canonicalize_name

with open(sys.argv[1]) as f:
    text = f.read()
locked = {
    canonicalize_name(m[1]): m[2]
    for m in re.finditer(r"^([A-Za-z0-9][A-Za-z0-9._-]*)(?:\[[^\]]*\])?==([^\s\\;]+)", text, re.M)
}
moved = 0
for dist in sorted(md.distributions(), key=lambda d: canonicalize_name(d.metadata["Name"])):
    name = canonicalize_name(dist.metadata["Name"])
    old = locked.get(name)
    if name in ("funnel-certify", "pip") or old == dist.version:
        continue
    moved += 1
    print(f"  {name:28} {old or '(not locked)':>14} -> {dist.version}")
print(f"  ({moved} moved)" if moved else "  (none: the lock is the newest)")
PY

broke=()
step() {  # step NAME COMMAND...: run it, remember a failure, keep going
    local name=$1
    shift
    echo
    echo "== $name"
    if ! (cd "$root" && nice "$@"); then
        broke+=("$name")
    fi
}
step "ruff check" "$venv/bin/ruff" check .
step "ruff format --check" "$venv/bin/ruff" format --check .
step "mypy" "$venv/bin/mypy"
step "tools --check" bash -c "$venv/bin/python tools/unasync.py --check \
    && $venv/bin/python tools/certificate_schema.py --check \
    && $venv/bin/python tools/spec_ranges.py --check"
# shellcheck disable=SC2086  # DRIFT_PYTEST_ARGS is a list of words
step "pytest ${DRIFT_PYTEST_ARGS:--m 'not slow'}" "$venv/bin/python" -m pytest -q -p no:cacheprovider \
    ${DRIFT_PYTEST_ARGS:--m "not slow"}

echo
if [ "${#broke[@]}" -eq 0 ]; then
    echo "drift: nothing broke on the newest allowed versions (a lock refresh is safe)"
else
    echo "drift: BROKE on the newest allowed versions: ${broke[*]}"
    exit 1
fi
