"""Where a run's time went: per stage, its wall and CPU seconds, processes and threads.

A view of how one run was computed, not of what it certifies: it lives in the run summary
(``CertificationResult.stages``, printed by ``certify run``, a key of ``--json``), never in
the signed statement, whose bytes must not depend on the machine's load.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from threadpoolctl import threadpool_info

__all__ = ["StageRun", "blas_threads", "stage_lines", "stages_json"]


@dataclass(frozen=True)
class StageRun:
    """One stage of a run: wall and CPU seconds (CPU of this process only, its workers not
    counted), the processes it computed in and the BLAS threads in each."""

    stage: str
    seconds: float
    cpu_seconds: float
    processes: int
    threads: int


def blas_threads() -> int:
    """The BLAS threads this process would use now (1 when no BLAS is loaded)."""
    counts = [int(i["num_threads"]) for i in threadpool_info() if i["user_api"] == "blas"]
    return max(counts, default=1)


def stage_lines(stages: Sequence[StageRun]) -> list[str]:
    """The run summary's lines: one per stage, then the total."""
    if not stages:
        return []
    width = max(len(s.stage) for s in stages)
    lines = ["stage times (wall, CPU of this process, processes x BLAS threads per process):"]
    for s in stages:
        lines.append(
            f"  {s.stage:<{width}}  {s.seconds:9.2f} s  {s.cpu_seconds:9.2f} s CPU  "
            f"{s.processes} x {s.threads}"
        )
    total = sum(s.seconds for s in stages)
    lines.append(f"  {'total':<{width}}  {total:9.2f} s")
    return lines


def stages_json(stages: Sequence[StageRun]) -> list[dict[str, float | int | str]]:
    """The stages as JSON objects (``certify run --json``)."""
    return [
        {
            "stage": s.stage,
            "seconds": s.seconds,
            "cpu_seconds": s.cpu_seconds,
            "processes": s.processes,
            "threads": s.threads,
        }
        for s in stages
    ]
