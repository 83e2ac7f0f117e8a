"""What strict input costs: the one JSON parser against the standard library, and parse_spec's
range and relation checks, on the largest spec the default limits accept.

Prints, for a spec of N points in n dimensions (default: the limits, 5000 × 6, y given): the
time of ``json.loads`` and of ``certify.base.jsonio.loads`` on its text (the depth scan and the
duplicate-key hook are the difference), the time of ``parse_spec`` and of its per-field range
check alone, and how fast the hostile bodies of issue 12 are refused (100 000 ``[``, a repeated
key, an out-of-range number). Each figure is the median of ``--repeat`` runs.

    .venv/bin/python benchmarks/strict_input.py [--points 5000] [--repeat 5] [--quick]
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from certify.base import jsonio
from certify.base.errors import CertifyError
from certify.statement import spec_ranges
from certify.statement.spec import parse_spec
from certify.statement.spec_schema import Spec


def median_s(fn: Callable[[], Any], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        with contextlib.suppress(CertifyError):  # the refusals are what is timed
            fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def big_spec(N: int, n: int) -> dict[str, Any]:
    rng = np.random.default_rng(0)
    x = rng.uniform(-5, 5, (N, n))
    return {
        "version": 1,
        "data": {"x": x.tolist(), "y": (np.sin(x) + 0.01 * rng.standard_normal((N, n))).tolist()},
        "noise_std": 0.01,
        "sets": {
            "state": [[-5, 5]] * n,
            "initial": [[-3, -2]] * n,
            "target": [[1, 3]] * n,
        },
        "bound": {"beta": [3.0] * n},
        "montecarlo": {"domain": "grid", "grid": [5] * n},
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=5000)
    ap.add_argument("--dimension", type=int, default=6)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="500 points, 3 repeats")
    args = ap.parse_args(argv)
    N, repeat = (500, 3) if args.quick else (args.points, args.repeat)
    spec = big_spec(N, args.dimension)
    text = json.dumps(spec)
    print(f"spec of N = {N} points, n = {args.dimension}: {len(text) / 2**20:.2f} MiB of JSON")
    t_std = median_s(lambda: json.loads(text), repeat)
    t_ours = median_s(lambda: jsonio.loads(text), repeat)
    print(f"  json.loads           {t_std * 1e3:8.1f} ms")
    ratio = t_ours / t_std
    print(f"  jsonio.loads         {t_ours * 1e3:8.1f} ms  (ratio strict / stdlib {ratio:.2f})")
    t_parse = median_s(lambda: parse_spec(spec), repeat)
    model = Spec.model_validate(spec)
    values = {**model.model_dump(exclude={"data"}), "data": spec["data"]}
    t_ranges = median_s(lambda: spec_ranges.range_problems(values), repeat)
    print(f"  parse_spec           {t_parse * 1e3:8.1f} ms")
    print(f"  of which the ranges  {t_ranges * 1e3:8.1f} ms  ({100 * t_ranges / t_parse:.0f} %)")
    print("refusals (time to the named error)")
    hostile = {
        "100 000 '['": "[" * 100_000,
        "repeated key": text[:-1] + ', "noise_std": 1.0}',
        "1e999": text.replace('"noise_std": 0.01', '"noise_std": 1e999', 1),
    }
    for name, body in hostile.items():
        t = median_s(functools.partial(jsonio.loads, body), repeat)
        print(f"  {name:<20} {t * 1e3:8.1f} ms")
    bad = {**spec, "noise_std": 1e300}
    print(f"  {'noise_std 1e300':<20} {median_s(lambda: parse_spec(bad), repeat) * 1e3:8.1f} ms")


if __name__ == "__main__":
    main()
