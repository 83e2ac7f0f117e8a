"""Cancel latency per stage: the time from a cancel request to the run's end, worst case.

For each stage (fit at a large N, σ̄, Monte-Carlo, the Kac–Rice box bound, the closed-loop
simulation of a slow funnel) a run is started and, once the stage has run for a few offsets
(``--offsets``), canceled. Two paths:

* ``library``: :func:`certify.pipeline.certify` with a :class:`certify.base.deadline.Checkpoint`
  whose ``cancel()`` turns True at the offset; the latency ends when CanceledError reaches the
  caller. The same checkpoint gives the time limit (``TimedOutError``), also measured here:
  the time from the limit to the error.
* ``service``: the real ``certify serve`` (process pool, SQLite store) on 127.0.0.1;
  ``POST /jobs/{id}/cancel`` once ``GET /jobs/{id}`` shows the stage, then ``GET`` every
  20 ms until the job is ``canceled``. This includes the worker's store poll (every
  ``CERTIFY_PROGRESS_INTERVAL_S`` = 0.2 s by default).

Prints, per stage, every latency and the worst one (goal: ≤ 2 s everywhere).

    .venv/bin/python benchmarks/cancel_latency.py                  # both paths, N = 5000 fit
    .venv/bin/python benchmarks/cancel_latency.py --quick          # library, fit and simulate
    .venv/bin/python benchmarks/cancel_latency.py --mode service --stages fit simulate
    .venv/bin/python benchmarks/cancel_latency.py --timeouts-only --cli --repeats 3 \\
        --fit-n 1500 --stages fit sigma_bar montecarlo        # how late a time limit is
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from collections.abc import Callable
from typing import Any

import httpx

from certify.base.deadline import Checkpoint
from certify.base.errors import CanceledError, TimedOutError
from certify.control.systems import get_system
from certify.pipeline import certify

PAPER_HYPER = [
    {"signal_std": 316.0, "lengthscales": [2.9, 177.0]},
    {"signal_std": 25.3, "lengthscales": [1.67, 50.5]},
]
STAGES = ("fit", "sigma_bar", "montecarlo", "box_bound", "simulate")


def stage_spec(stage: str, fit_n: int) -> dict[str, Any]:
    """A spec whose run spends long enough in ``stage`` to be canceled there."""
    paper = get_system("paper")
    mc_small = {"realizations": 2000, "confidence": 1 - 1e-6, "grid": [21, 21], "seed": 0}
    grid = {**mc_small, "domain": "grid"}
    if stage == "fit":  # L-BFGS-B on N points: one objective evaluation takes seconds
        return paper.spec(fit_n, gp={"hyperparameters": None, "restarts": 2}, montecarlo=grid)
    if stage == "sigma_bar":  # the 20 000-point scan of σ at N = 3000 (given hyperparameters)
        return paper.spec(3000, gp={"hyperparameters": PAPER_HYPER}, montecarlo=grid)
    if stage == "montecarlo":
        mc = {"realizations": 1_000_000, "confidence": 1 - 1e-10, "grid": [101, 101], "seed": 0}
        return paper.spec(50, gp={"hyperparameters": PAPER_HYPER}, montecarlo=mc)
    if stage == "box_bound":  # the Kac–Rice quadrature at N = 400 (about a minute per output)
        return paper.spec(400, gp={"hyperparameters": PAPER_HYPER}, montecarlo=mc_small)
    if stage == "simulate":  # a slow funnel: a long reach time, many integrator steps
        spec = paper.spec(400, gp={"hyperparameters": PAPER_HYPER}, montecarlo=grid)
        spec["funnel"] = {"decay": [0.02, 0.02], "rho_inf_fraction": 0.5, "eta": None}
        spec["validation"] = {"starts": 64, "seed": 0}
        return spec
    raise ValueError(stage)


def library_latency(spec: dict[str, Any], stage: str, offset: float) -> float | None:
    """Seconds from cancel() turning True (``offset`` s into ``stage``) to CanceledError."""
    asked: list[float] = []
    entered = threading.Event()

    def progress(name: str, done: int, total: int) -> None:
        if name == stage:
            entered.set()

    def cancel() -> bool:
        return bool(asked)

    def trigger() -> None:
        entered.wait()
        time.sleep(offset)
        asked.append(time.perf_counter())

    threading.Thread(target=trigger, daemon=True).start()
    try:
        certify(spec, progress=progress, checkpoint=Checkpoint(cancel=cancel))
    except CanceledError as exc:
        end = time.perf_counter()
        if exc.stage not in (None, stage):
            print(f"    (stopped in {exc.stage}, not {stage})")
        return end - asked[0]
    return None  # the run ended before the cancel


def library_timeout(spec: dict[str, Any], limit: float) -> tuple[str, float]:
    """(stage, seconds past the limit) of a run with a time limit of ``limit`` seconds."""
    t0 = time.perf_counter()
    try:
        certify(spec, checkpoint=Checkpoint.within(limit))
    except TimedOutError as exc:
        return exc.stage, time.perf_counter() - t0 - limit
    return "finished", float("nan")


def service_latency(url: str, headers: dict[str, str], spec: dict[str, Any], stage: str,
                    offset: float) -> float | None:  # fmt: skip
    with httpx.Client(base_url=url, headers=headers, timeout=30) as http:
        job = http.post("/certify", json=spec).json()
        path = f"/jobs/{job['id']}"
        since = None
        while True:
            body = http.get(path).json()
            if body["status"] in ("succeeded", "failed", "canceled"):
                return None
            stage_now = (body.get("progress") or {}).get("stage")
            if stage_now == stage and since is None:
                since = time.perf_counter()
            if since is not None and time.perf_counter() - since >= offset:
                break
            time.sleep(0.02)
        t0 = time.perf_counter()
        answer = http.post(f"{path}/cancel")
        assert answer.status_code in (200, 202), answer.text
        while http.get(path).json()["status"] != "canceled":
            time.sleep(0.02)
        return time.perf_counter() - t0


def report(stage: str, values: list[float | None]) -> float:
    seen = [v for v in values if v is not None]
    worst = max(seen) if seen else float("nan")
    text = ", ".join("finished first" if v is None else f"{v:.2f}" for v in values)
    print(f"  {stage:10s} worst {worst:5.2f} s   ({text})", flush=True)
    return worst


def run_library(stages: list[str], offsets: list[float], fit_n: int) -> dict[str, float]:
    print("library: certify() with Checkpoint(cancel=...), latency in seconds")
    worst = {}
    for stage in stages:
        spec = stage_spec(stage, fit_n)
        worst[stage] = report(stage, [library_latency(spec, stage, o) for o in offsets])
    return worst


def cli_timeout(spec: dict[str, Any], limit: float) -> tuple[int, float]:
    """(exit code, wall seconds) of ``certify run SPEC --timeout limit`` as a process: the
    limit's clock starts after the pipeline's import (as a service worker's), so the wall also
    holds the interpreter's start, that import and the exit."""
    import json
    import os
    import subprocess
    import sys

    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "spec.json")
        with open(path, "w", encoding="utf-8") as fh:
            json.dump(spec, fh)
        env = {**os.environ, "CERTIFY_DATA_DIR": tmp}
        argv = [sys.executable, "-m", "certify.cli", "run", path, "--out", tmp, "--timeout"]
        t0 = time.perf_counter()
        r = subprocess.run([*argv, str(limit)], capture_output=True, env=env, check=False)
        return r.returncode, time.perf_counter() - t0


LIMITS = {"fit": 4.0, "sigma_bar": 2.0, "montecarlo": 3.0, "box_bound": 8.0, "simulate": 6.0}


def run_timeouts(stages: list[str], fit_n: int, repeats: int = 1, cli: bool = False) -> None:
    print("library: Checkpoint.within(limit): seconds past the limit when TimedOutError came")
    for stage in stages:
        limit = LIMITS[stage]
        for _ in range(repeats):
            where, late = library_timeout(stage_spec(stage, fit_n), limit)
            print(
                f"  {stage:10s} limit {limit:4.1f} s: timed out in {where}, {late:.2f} s late "
                f"({100 * late / limit:.0f} %)",
                flush=True,
            )
    if cli:
        print("cli: certify run --timeout (a process): wall seconds = limit + the rest (the")
        print("     interpreter's start, the library's import before the clock, the exit)")
        for stage in stages:
            limit = LIMITS[stage]
            for _ in range(repeats):
                start = import_seconds()
                code, wall = cli_timeout(stage_spec(stage, fit_n), limit)
                print(
                    f"  {stage:10s} --timeout {limit:4.1f}: exit {code}, wall {wall:.2f} s = "
                    f"limit + {wall - limit:.2f} s (start and import alone just before: "
                    f"{start:.2f} s)",
                    flush=True,
                )


def import_seconds() -> float:
    """Wall seconds of a process that only starts and imports the CLI and the pipeline."""
    import subprocess
    import sys

    t0 = time.perf_counter()
    code = "import certify.cli, certify.pipeline"
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)
    return time.perf_counter() - t0


def run_service(stages: list[str], offsets: list[float], fit_n: int) -> dict[str, float]:
    from service.process import ServiceProcess

    print("service: POST /jobs/{id}/cancel to status canceled, seconds (process pool, SQLite)")
    worst = {}
    with tempfile.TemporaryDirectory() as tmp, ServiceProcess(tmp, no_auth=True) as svc:
        for stage in stages:
            spec = stage_spec(stage, fit_n)
            values = [service_latency(svc.url, {}, spec, stage, o) for o in offsets]
            worst[stage] = report(stage, values)
    return worst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", choices=("library", "service", "both"), default="both")
    ap.add_argument("--stages", nargs="+", choices=STAGES, default=list(STAGES))
    ap.add_argument("--offsets", nargs="+", type=float, default=[0.3, 1.1, 2.7])
    ap.add_argument("--fit-n", type=int, default=5000)
    ap.add_argument("--no-timeouts", action="store_true", help="skip the time-limit runs")
    ap.add_argument(
        "--timeouts-only",
        action="store_true",
        help="only the time-limit runs (library, and with --cli the certify run process)",
    )
    ap.add_argument("--cli", action="store_true", help="time limits of `certify run` too")
    ap.add_argument("--repeats", type=int, default=1, help="runs per time limit")
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    offsets, fit_n = ([0.5], 1000) if a.quick else (a.offsets, a.fit_n)
    if a.quick:
        a.mode, a.stages, a.no_timeouts = "library", ["fit", "simulate"], True
    if a.timeouts_only:
        run_timeouts(a.stages, fit_n, a.repeats, a.cli)
        return
    runs: list[tuple[str, Callable[[], dict[str, float]]]] = []
    if a.mode in ("library", "both"):
        runs.append(("library", lambda: run_library(a.stages, offsets, fit_n)))
    if a.mode in ("service", "both"):
        runs.append(("service", lambda: run_service(a.stages, offsets, fit_n)))
    worst: dict[str, float] = {}
    for _, fn in runs:
        for stage, v in fn().items():
            worst[stage] = max(worst.get(stage, 0.0), v)
    if a.mode in ("library", "both") and not a.no_timeouts:
        run_timeouts(a.stages, fit_n, a.repeats, a.cli)
    figures = ", ".join(f"{k} {v:.2f} s" for k, v in worst.items())
    print(f"worst case per stage (goal <= 2 s): {figures}")


if __name__ == "__main__":
    main()
