#!/usr/bin/env bash
# The whole container stack, for real, on this machine (podman, no Docker engine needed):
# build the images, bring up docker/compose.yaml with podman-compose (PostgreSQL, two API
# replicas, the Dask scheduler and two workers), certify a spec through it, SIGKILL one
# replica and one worker in the middle of the job, check that the certificate equals a local
# run's, and tear everything down (containers, named and anonymous volumes, network).
#
#   docker/smoke.sh                      # from the repository root; as root; ~5-8 min
#   PYTHON=/path/to/python docker/smoke.sh
#
# Needs: podman (set up by ../shared/tools/container-base.sh when that exists, else installed
# with apt-get), podman-compose (installed into $PYTHON's environment with pip when missing),
# and $PYTHON with this package installed (the project's .venv by default). The test
# tests/test_container_smoke.py runs this when CERTIFY_CONTAINER_SMOKE=1.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-.venv/bin/python}"

base_tool="../shared/tools/container-base.sh"
if [ -x "$base_tool" ]; then
  "$base_tool" >/dev/null
elif ! command -v podman >/dev/null; then
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq podman >/dev/null
fi

# The local stand-ins of the base images are imported from a directory whose mode is 0700;
# a non-root process in the container (the images run as uid 10001 and postgres) then cannot
# reach anything. The official images' root is 0755: make the stand-ins' so too (vfs layers
# are directories, so this is a chmod of the image's top layer; a no-op once done).
for image in localhost/debian-py:bookworm docker.io/library/python:3.11-slim; do
  if podman image exists "$image"; then
    dir=$(podman image mount "$image")
    if [ "$(stat -c %a "$dir")" != "755" ]; then chmod 0755 "$dir"; fi
    podman image unmount "$image" >/dev/null
  fi
done

if ! "$PYTHON" -c "import podman_compose" 2>/dev/null; then
  "$PYTHON" -m pip install -q podman-compose
fi

base_args=()
if podman image exists localhost/debian-py:bookworm; then
  base_args=(--pg-base localhost/debian-py:bookworm)  # no registry here: the local stand-in
fi
exec "$PYTHON" docker/smoke.py "${base_args[@]}" "$@"
