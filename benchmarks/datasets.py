"""What a dataset reference saves (issue 14 §4): upload once, submit by id.

In-process (Starlette TestClient, SQLite store in a temporary directory; jobs are accepted but
the pipeline is replaced by a no-op, so only the service's own work is timed): the time of
``POST /datasets`` for N rows (n = 2, the x/y form), of a re-upload (idempotent: validated
and hashed again, nothing stored), and of ``POST /certify`` with the data inline against the
same spec by reference (``data: {"dataset": id}``: the service reads the dataset and stores the
job with the data in it), with the request body sizes. Each time is the median of ``--repeat``.

    .venv/bin/python benchmarks/datasets.py               # N = 20 000 rows
    .venv/bin/python benchmarks/datasets.py --quick       # N = 2 000
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from fastapi.testclient import TestClient

from service.jobs import ThreadJobExecutor
from service.main import create_app
from service.settings import ServiceSettings

TOKEN = "benchmark-submit-token"


def no_pipeline(spec: Any, **_: Any) -> Any:
    raise RuntimeError("not run: this benchmark times the service, not the certification")


def spec_for(data: dict[str, Any]) -> dict[str, Any]:
    return {
        "version": 1,
        "data": data,
        "noise_std": 0.01,
        "sets": {"state": [[-5, 5], [-5, 5]], "initial": [[-3, -2], [-3, -2]],
                 "target": [[1, 3], [1, 3]]},
        "bound": {"band": [0.04, 0.04]},
        "montecarlo": {"realizations": 1000, "grid": [11, 11]},
    }  # fmt: skip


def median_time(fn: Callable[[], Any], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rows", type=int, default=20_000)
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--quick", action="store_true", help="2 000 rows, 3 repeats")
    args = p.parse_args()
    rows, repeat = (2_000, 3) if args.quick else (args.rows, args.repeat)

    rng = np.random.default_rng(0)
    x = rng.uniform(-5, 5, size=(rows, 2))
    data = {"x": x.tolist(), "y": (np.sin(x) + 0.01 * rng.standard_normal(x.shape)).tolist()}
    with tempfile.TemporaryDirectory() as tmp:
        settings = ServiceSettings(
            data_dir=Path(tmp),
            api_tokens=f"submit:{TOKEN}",
            executor="thread",
            queue_size=10_000,
            max_points=max(rows, 5000),
            max_body_bytes=64 * 1024 * 1024,
            max_dataset_bytes=64 * 1024 * 1024,
        )
        app = create_app(settings, executor=ThreadJobExecutor(1), certify_fn=no_pipeline)
        h = {"Authorization": f"Bearer {TOKEN}"}
        with TestClient(app) as c:
            app.state.certify.manager.stop()  # accept jobs, run none: only the service is timed
            t0 = time.perf_counter()
            first = c.post("/datasets", json=data, headers=h)
            t_upload = time.perf_counter() - t0
            assert first.status_code == 201, first.text
            ident = first.json()["id"]

            def reupload() -> None:
                assert c.post("/datasets", json=data, headers=h).status_code == 200

            def submit(body: dict[str, Any]) -> Callable[[], None]:
                def go() -> None:
                    r = c.post("/certify", json=body, headers=h)
                    assert r.status_code == 202, r.text

                return go

            inline, by_ref = spec_for(data), spec_for({"dataset": ident})
            t_reupload = median_time(reupload, repeat)
            t_inline = median_time(submit(inline), repeat)
            t_ref = median_time(submit(by_ref), repeat)
    size = len(json.dumps(data, separators=(",", ":")))
    print(f"dataset: N = {rows} rows, n = 2 (x/y), canonical JSON {first.json()['bytes']} bytes")
    print(f"POST /datasets (first upload)      {t_upload * 1e3:9.1f} ms")
    print(f"POST /datasets (re-upload, 200)    {t_reupload * 1e3:9.1f} ms  (median of {repeat})")
    inline_body = len(json.dumps(inline, separators=(",", ":")))
    ref_body = len(json.dumps(by_ref, separators=(",", ":")))
    print(f"POST /certify inline               {t_inline * 1e3:9.1f} ms  body {inline_body} bytes")
    print(f"POST /certify by reference         {t_ref * 1e3:9.1f} ms  body {ref_body} bytes")
    print(f"by reference / inline: time {t_ref / t_inline:.2f}, body {ref_body / inline_body:.2e}")
    print(f"(the data itself: {size} bytes of compact JSON)")


if __name__ == "__main__":
    main()
