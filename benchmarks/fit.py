"""The hyperparameter fit at 1000 rows, direct against coarse-to-fine (issue 26), side by side in
one run: the paper plant's rows (noise learned, ``noise_std: "fit"``), both outputs, the same
starts (data-driven + ``--restarts`` log-uniform) and seed. Prints per output and in total the
wall and CPU seconds, the evaluations of the LML on all rows and on the coarse subset, the LML
reached on all rows, L-BFGS-B's verdict, and the largest difference in θ (log space) between
the two fits. Then, at each output's fitted θ, why the direct fit ended ABNORMAL: the spread of
the LML value over θ's perturbed by 10⁻⁹ (its rounding) against :func:`gp.lml_rounding`'s
estimate, and the analytic ∂LML/∂log s against the exact identity yᵀα − N (noise learned, so
scaling s scales the whole K + σ_f² I).

    .venv/bin/python benchmarks/fit.py                 # 1000 rows, 1 and 5 restarts (minutes)
    .venv/bin/python benchmarks/fit.py --quick         # 520 rows, 1 restart (seconds)
"""

from __future__ import annotations

import argparse
import math
import time
from typing import Any

import numpy as np

from certify.control.systems import get_system
from certify.model import gp

PAPER = get_system("paper")
WIDTH = np.ptp(np.asarray(PAPER.state, dtype=float), axis=1)


def theta_of(r: gp.FitReport) -> np.ndarray:
    return np.append(r.hyper.theta, math.log(r.noise_std / r.hyper.signal_std))


def fit(x: np.ndarray, y: np.ndarray, restarts: int, seed: int, coarse: bool) -> dict[str, Any]:
    """One output's fit, counting the LML evaluations by the rows they ran on."""
    counts = {"full": 0, "subset": 0}
    lml = gp.log_marginal_likelihood
    threshold = gp.COARSE_FIT_ROWS

    def counting(theta: np.ndarray, X: np.ndarray, *args: Any, **kwargs: Any) -> Any:
        counts["full" if len(X) == len(x) else "subset"] += 1
        return lml(theta, X, *args, **kwargs)

    gp.log_marginal_likelihood = counting
    gp.COARSE_FIT_ROWS = threshold if coarse else 10**9
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        r = gp.fit_hyperparameters(x, y, None, restarts=restarts, seed=seed, box_width=WIDTH)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        gp.log_marginal_likelihood = lml
        gp.COARSE_FIT_ROWS = threshold
    return {"report": r, "wall": wall, "cpu": cpu, **counts}


def rounding(x: np.ndarray, y: np.ndarray, r: gp.FitReport) -> None:
    """The LML's rounding at the fit and the gradient against yᵀα − N (module docstring)."""
    theta = theta_of(r)
    rng = np.random.default_rng(0)
    values = [
        gp.log_marginal_likelihood(theta + 1e-9 * rng.standard_normal(theta.shape), x, y, None)[0]
        for _ in range(6)
    ]
    _, grad = gp.log_marginal_likelihood(theta, x, y, None)
    post = gp.GPPosterior.condition(x, y, r.hyper, r.noise_std)
    identity = float(y @ post.alpha) - len(x)
    print(
        f"           at the fit: LML spread over 1e-9 perturbations {np.ptp(values):.1e} "
        f"(estimate {gp.lml_rounding(theta, x, y, None):.1e}); dLML/dlog s {grad[0]:+.6f} "
        f"against y'alpha - N {identity:+.6f}"
    )


def compare(rows: int, restarts: int) -> tuple[float, float]:
    x, Y = PAPER.generate_dataset(rows, seed=1)
    print(f"{rows} rows, noise learned, {restarts} restart(s) per output")
    print(
        "   output  fit              wall s   CPU s   evals all rows   evals subset   LML on all "
        "rows   L-BFGS-B"
    )
    total = {True: 0.0, False: 0.0}
    for i in range(Y.shape[1]):
        runs = {c: fit(x, Y[:, i], restarts, i, c) for c in (False, True)}
        for c, r in runs.items():
            rep = r["report"]
            total[c] += r["cpu"]
            print(
                f"   {i:<7d} {'coarse-to-fine' if c else 'direct':<15s} {r['wall']:7.2f} "
                f"{r['cpu']:7.2f}   {r['full']:14d}   {r['subset']:12d}   "
                f"{rep.log_marginal_likelihood:16.6f}   {rep.message[:40]}"
            )
        gap = float(
            np.max(np.abs(theta_of(runs[True]["report"]) - theta_of(runs[False]["report"])))
        )
        dlml = (
            runs[True]["report"].log_marginal_likelihood
            - runs[False]["report"].log_marginal_likelihood
        )
        print(f"           LML coarse - direct {dlml:+.2e}, largest |Δθ| (log) {gap:.2e}")
        rounding(x, Y[:, i], runs[False]["report"])
    print(
        f"   both outputs, CPU s: direct {total[False]:.1f}, coarse-to-fine {total[True]:.1f}, "
        f"ratio direct / coarse-to-fine {total[False] / total[True]:.2f}"
    )
    return total[False], total[True]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="520 rows, 1 restart")
    ap.add_argument("--rows", type=int, default=1000)
    args = ap.parse_args(argv)
    if args.quick:
        compare(520, 1)
        return 0
    for restarts in (1, 5):
        compare(args.rows, restarts)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
