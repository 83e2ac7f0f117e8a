"""The paper's case study (docs/method.md §5): σ̄, bounds and controller with the published and
with fitted hyperparameters, side by side with the paper's reported numbers.

    .venv/bin/python benchmarks/case_study.py [--realizations 100000] [--seed 0]
    .venv/bin/python benchmarks/case_study.py --quick    # a smoke run of a few seconds
"""

from __future__ import annotations

import argparse
import json
import sys

from certify.control.systems import get_system
from certify.pipeline import certify

PUBLISHED = [
    {"signal_std": 316.0, "lengthscales": [2.9, 177.0]},
    {"signal_std": 25.3, "lengthscales": [1.67, 50.5]},
]
PAPER = {"sigma_bar": [0.022, 0.0616], "beta_tilde": [7.0878, 7.0710], "band": [0.04, 0.04]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--realizations", type=int, default=100_000)
    ap.add_argument("--grid", type=int, default=101, help="points per axis")
    ap.add_argument("--restarts", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="500 realizations, 21×21, 1 restart")
    args = ap.parse_args(argv)
    if args.quick:
        args.realizations, args.grid, args.restarts = 500, 21, 1
    rows = {}
    for name, hyper in (("published", PUBLISHED), ("fitted", None)):
        spec = get_system("paper").spec(
            N=50,
            seed=args.seed,
            gp={"hyperparameters": hyper, "restarts": args.restarts},
            bound={"band": [0.04, 0.04]},
            montecarlo={
                "realizations": args.realizations,
                "confidence": 1 - 1e-10,
                "grid": [args.grid, args.grid],
                "seed": args.seed,
            },
        )
        p = certify(spec).predicate
        dims, pb, det = p["gp"]["dimensions"], p["probabilistic_bound"], p["deterministic_bound"]
        rows[name] = {
            "signal_std": [d["signal_std"] for d in dims],
            "lengthscales": [d["lengthscales"] for d in dims],
            "log_marginal_likelihood": [d["log_marginal_likelihood"] for d in dims],
            "sigma_bar": [d["sigma_bar"] for d in dims],
            "sigma_bar_argmax": [d["sigma_bar_argmax"] for d in dims],
            "beta_for_band_0.04": pb["beta"],
            "interval_band_0.04": pb["interval"],
            "scenario_beta": pb["scenario_beta"],
            "beta_tilde_sigma_bar": det.get("beta_tilde_sigma_bar", det.get("error")),
            "reach_time": p["controller"]["reach_time"],
        }
    print(f"paper: sigma_bar {PAPER['sigma_bar']}, beta_tilde {PAPER['beta_tilde']}")
    for name, row in rows.items():
        print(f"\n{name}:")
        for k, v in row.items():
            print(f"  {k:<24} {v}")
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
