"""Cost of the box statement against the grid-only run, side by side in one run (issue 10).

The paper case (50 points, published hyperparameters, common β = 4.2735, the 0.99 level of
BOX_VALIDITY.md) certified end to end twice with the same spec but ``montecarlo.domain`` =
"grid" and "box": prints each run's stage timings, the ratio of the whole runs (goal ≤ 1.5 at
10⁶ realizations on 101²) and of the box stage to the Monte-Carlo stage of the same run (the
whole-run ratio also carries the machine's load changes between runs), and the two statements.
Then the 0.99 and 0.999 levels (probability mode) in both domains.

    .venv/bin/python benchmarks/box_cost.py                 # 10⁶ × 101², the issue's size
    .venv/bin/python benchmarks/box_cost.py --quick         # 10⁴ × 21², p = 0.99 only
"""

from __future__ import annotations

import argparse
import time
from typing import Any

from certify.control.systems import get_system
from certify.pipeline import certify

PAPER_HYPER = [
    {"signal_std": 316.0, "lengthscales": [2.9, 177.0]},
    {"signal_std": 25.3, "lengthscales": [1.67, 50.5]},
]


def paper_spec(S: int, G: int, domain: str, bound: dict[str, Any]) -> dict[str, Any]:
    return get_system("paper").spec(
        50,
        seed=0,
        gp={"hyperparameters": PAPER_HYPER},
        bound=bound,
        montecarlo={
            "realizations": S,
            "confidence": 0.9999999999,
            "grid": [G, G],
            "seed": 0,
            "domain": domain,
        },
    )


def run(S: int, G: int, domain: str, bound: dict[str, Any], *, with_timings: bool = False) -> Any:
    t0 = time.perf_counter()
    res = certify(paper_spec(S, G, domain, bound))
    total = time.perf_counter() - t0
    stages = ", ".join(f"{k} {v:.1f}" for k, v in res.timings.items())
    pb = res.predicate["probabilistic_bound"]
    print(f"  {domain:4s}: {total:6.1f} s  ({stages})")
    return (total, pb, dict(res.timings)) if with_timings else (total, pb)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    S, G = (10_000, 21) if a.quick else (1_000_000, 101)
    print(f"paper case, beta 4.2735, {S} realizations on {G}x{G}, confidence 1 - 1e-10")
    t_grid, pg = run(S, G, "grid", {"beta": [4.2735, 4.2735]})
    t_box, pb, timings = run(S, G, "box", {"beta": [4.2735, 4.2735]}, with_timings=True)
    print(f"  ratio box / grid (whole certification): {t_box / t_grid:.2f}  (goal <= 1.5)")
    share = timings["box_bound"] / timings["montecarlo"]
    print(f"  box stage / Monte-Carlo stage, same run: {share:.3f} (adds {100 * share:.1f} %)")
    print(f"  beta = {[round(b, 4) for b in pb['beta']]}")
    print(f"  grid-only interval {pg['interval']}")
    print(f"  box interval       {pb['interval']} (lower end: {pb['lower_bound']['winner']})")
    for p in (0.99,) if a.quick else (0.99, 0.999):
        print(f"probability mode p = {p}:")
        _, pg = run(S, G, "grid", {"probability": p})
        _, pb = run(S, G, "box", {"probability": p})
        print(
            f"  grid: beta {pg['beta'][0]:.4f} interval {pg['interval']}\n"
            f"  box:  beta {pb['beta'][0]:.4f} interval {pb['interval']} "
            f"(grid-only at that beta {pb['grid_interval']})"
        )


if __name__ == "__main__":
    main()
