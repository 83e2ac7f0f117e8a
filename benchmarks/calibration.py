"""Held-out calibration (issue 24 §4): how often ``validation.holdout`` flags a model, over seeds.

Data: two outputs drawn from the SE-kernel GP prior (signal 1, lengthscale 2 on [-5, 5]²) plus
noise 0.1, N rows, holdout 0.5, β = 3 (nominal 2Φ(3) − 1 = 0.9973). Per seed, the library's
calibration (certify.bounds.calibration.calibrate with the pipeline's model build,
certify.model.subsets.build_model) is computed for

- ``well-specified, given``: the true hyperparameters and noise given;
- ``well-specified, fitted``: hyperparameters fitted (gp.restarts 1), the true noise given;
- ``noise understated 10x``: noise_std 0.01 given for noise 0.1;
- ``rougher truth``: the data drawn with lengthscale 0.7, the model given lengthscale 2.

and the rate at which the run is flagged (some output's Clopper–Pearson upper end below its
nominal level) is printed: the false-alarm rate (first two rows; at most ≈ 2.5 % per output
under the model, 5 % for the two outputs) against the detection rate (last two).

    .venv/bin/python benchmarks/calibration.py [--seeds 20] [--rows 80] [--quick]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from certify.bounds.calibration import calibrate
from certify.model.gp import GPModel, Hyperparameters
from certify.model.subsets import build_model

SIGNAL, ELL, NOISE, BETA, HOLDOUT = 1.0, 2.0, 0.1, 3.0, 0.5


def prior_data(seed: int, n: int, ell: float) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-5, 5, (n, 2))
    d2 = ((x[:, None, :] - x[None, :, :]) ** 2).sum(-1)
    K = SIGNAL**2 * np.exp(-0.5 * d2 / ell**2) + 1e-9 * np.eye(n)
    f = np.linalg.cholesky(K) @ rng.standard_normal((n, 2))
    return x, f + NOISE * rng.standard_normal((n, 2))


def flagged(seed: int, n: int, *, ell: float, noise: float, fitted: bool) -> bool:
    x, y = prior_data(seed, n, ell)
    given = None if fitted else [Hyperparameters(SIGNAL, (ELL, ELL))] * 2

    def refit(xt: np.ndarray, yt: np.ndarray) -> GPModel:
        return build_model(
            xt,
            yt,
            noise,
            given,
            restarts=1,
            seed=0,
            box_width=np.array([10.0, 10.0]),
            fit_points=None,
            max_points=None,
        ).model

    return not calibrate(x, y, (BETA, BETA), HOLDOUT, seed, refit).ok


CASES = {
    "well-specified, given": {"ell": ELL, "noise": NOISE, "fitted": False},
    "well-specified, fitted": {"ell": ELL, "noise": NOISE, "fitted": True},
    "noise understated 10x": {"ell": ELL, "noise": NOISE / 10, "fitted": False},
    "rougher truth (l 0.7 vs 2)": {"ell": 0.7, "noise": NOISE, "fitted": False},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--rows", type=int, default=80)
    ap.add_argument("--quick", action="store_true", help="5 seeds, 40 rows")
    args = ap.parse_args()
    seeds, rows = (5, 40) if args.quick else (args.seeds, args.rows)
    print(f"held-out calibration: {seeds} seeds, N = {rows}, holdout {HOLDOUT}, beta {BETA}")
    print(f"{'case':<30} {'flag rate':>10} {'seconds':>8}")
    for name, case in CASES.items():
        t0 = time.perf_counter()
        flags = sum(flagged(s, rows, **case) for s in range(seeds))  # type: ignore[arg-type]
        print(f"{name:<30} {flags / seeds:>10.2f} {time.perf_counter() - t0:>8.2f}")


if __name__ == "__main__":
    main()
