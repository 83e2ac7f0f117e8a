"""The container stack for real (docker/smoke.sh): images built, compose stack up under
podman-compose, a replica and a Dask worker SIGKILLed mid-job, the certificate equal to a
local run's. Minutes long and needs podman as root: run with CERTIFY_CONTAINER_SMOKE=1."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        os.environ.get("CERTIFY_CONTAINER_SMOKE") != "1",
        reason="builds and runs the container stack (~6 min, podman as root): "
        "set CERTIFY_CONTAINER_SMOKE=1",
    ),
]


@pytest.mark.timeout(2400)
def test_the_compose_stack_survives_a_killed_replica_and_worker() -> None:
    r = subprocess.run(
        ["bash", str(ROOT / "docker" / "smoke.sh")],
        env={**os.environ, "PYTHON": sys.executable},
        capture_output=True,
        text=True,
        timeout=2300,
    )
    assert "{" in r.stdout, r.stderr[-3000:]
    report = json.loads(r.stdout[r.stdout.index("{") :])
    assert "error" not in report, json.dumps(report, indent=2)[-6000:]
    assert report["killed"]["replica"] and report["killed"]["worker"]
    assert report["job"]["status"] == "succeeded" and report["job"]["attempts"] >= 2
    assert report["equal_to_local_run"], report["differs"]
    assert report["containers_left"] == []  # torn down
    assert report["volumes_left"] == []  # the anonymous /data volumes too
    assert r.returncode == 0 and report["ok"]
