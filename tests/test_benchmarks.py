"""Every benchmark runs: its ``--quick`` smoke run finishes and prints its figures.

Marked slow (they start processes, a Dask cluster and a server); each takes a few seconds.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: benchmark → a fragment its quick run must print
EXPECTED = {
    "case_study.py": "sigma_bar",
    "stages.py": "validation, case study, pure sign",
    "integrators.py": "pure sign, fixed-step RK45",
    "montecarlo.py": "GEMM",
    "dask_scaling.py": "speed-up vs loky",
    "load.py": "accepted",
    "box_validity.py": "sound at every level: True",
    "box_reference.py": "unsound rows:",
    "box_cost.py": "ratio box / grid",
    "report.py": "whole page (render_report)",
    "sequential.py": "(goal <= 1.3)",
    "strict_input.py": "ratio strict / stdlib",
    "datasets.py": "by reference / inline",
    "derivatives.py": "relative RMS error of the estimated xdot",
    "cancel_latency.py": "worst case per stage (goal <= 2 s)",
    "large_data.py": "verifies from the certificate alone True",
    "low_rank.py": "holds at every node: True",
    "export.py": "u at the data points (t = 0.1), C vs library",
    "fit.py": "ratio direct / coarse-to-fine",
    "verify_flood.py": "healthz latency ms",
    "calibration.py": "noise understated 10x",
}


def test_every_benchmark_has_a_smoke_run() -> None:
    assert {p.name for p in (ROOT / "benchmarks").glob("*.py")} == set(EXPECTED)


@pytest.mark.slow
@pytest.mark.parametrize("script", sorted(EXPECTED))
def test_quick_run(script: str, tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CERTIFY_")} | {
        "CERTIFY_DATA_DIR": str(tmp_path)
    }
    r = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), "--quick"],
        capture_output=True,
        text=True,
        timeout=480,  # a hang guard: large_data.py ran out of 240 s on 2 cores at load ≈ 10
        cwd=tmp_path,
        env=env,
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert EXPECTED[script] in r.stdout
