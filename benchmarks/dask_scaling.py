"""Speed-up of the Monte-Carlo engine on a local Dask cluster against the loky backend.

The paper's case study (docs/method.md §5, published hyperparameters, 50 points) on a 101×101
grid, both outputs, S realizations (default 10⁶): first with joblib's default loky backend on
all cores, then through ``certify.daskrun.dask_backend`` on a ``distributed.LocalCluster`` of 1
and of 2 single-threaded workers (loopback). Prints wall times, speed-ups against loky and
whether T is bit-identical across the three runs.

    .venv/bin/python benchmarks/dask_scaling.py                    # 10⁶ realizations
    .venv/bin/python benchmarks/dask_scaling.py --realizations 100000
    .venv/bin/python benchmarks/dask_scaling.py --quick    # a smoke run of a few seconds
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))

from montecarlo import BOX, case_study_model

from certify.bounds.montecarlo import sample_sup_statistics
from certify.daskrun import dask_backend


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--realizations", type=int, default=1_000_000)
    ap.add_argument("--grid", type=int, default=101)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="2000 realizations on 21×21")
    args = ap.parse_args(argv)
    if args.quick:
        args.realizations, args.grid = 2000, 21
    from distributed import LocalCluster

    model = case_study_model()
    box, grid = np.array(BOX), (args.grid, args.grid)
    rows: list[dict[str, Any]] = []

    t0 = time.perf_counter()
    ref = sample_sup_statistics(model, box, grid, args.realizations, args.seed)
    loky = time.perf_counter() - t0
    rows.append({"backend": "loky", "workers": ref.workers, "wall_s": loky, "identical_T": True})

    for n in (1, 2):
        with (
            LocalCluster(
                n_workers=n, threads_per_worker=1, host="127.0.0.1", dashboard_address=None
            ) as cluster,
            dask_backend(cluster.scheduler_address),
        ):
            t0 = time.perf_counter()
            r = sample_sup_statistics(model, box, grid, args.realizations, args.seed)
            wall = time.perf_counter() - t0
        rows.append(
            {
                "backend": f"dask LocalCluster({n} worker{'s' if n > 1 else ''})",
                "workers": r.workers,
                "wall_s": wall,
                "identical_T": bool(np.array_equal(r.T, ref.T)),
            }
        )

    print(f"paper case study, {args.grid}x{args.grid} grid, {args.realizations} realizations")
    print(f"{'backend':<32}{'workers':>8}{'wall s':>10}{'speed-up vs loky':>18}{'same T':>8}")
    for row in rows:
        print(
            f"{row['backend']:<32}{row['workers']:>8}{row['wall_s']:>10.2f}"
            f"{loky / row['wall_s']:>18.2f}{row['identical_T']!s:>8}"
        )
    print(json.dumps(rows))
    return 0 if all(r["identical_T"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
