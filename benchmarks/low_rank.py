"""The low-rank law of issue 26 against the exact one, side by side (docs/box_bound.md §8).

Paper plant, N points (hyperparameters of the paper's fit, noise 0.01), one output:
1. the box bound's exceedance B(u) on the same mesh with the exact long-double law
   (precision "extended") and with the low-rank law (ε*, κ), and their times;
2. the measured sandwich at random nodes and nodes next to data points: the eigenvalues of
   S⁻¹ A_low C_exact A_lowᵀ against [1 − η, 1 + η + ε];
3. the validation's σ (certify/bounds/fastposterior.py) at N against the exact float64 path:
   milliseconds per call (4 states) and the relative error of σ² against long double.

    .venv/bin/python benchmarks/low_rank.py           # N = 1000 (box) and 5000 (σ): minutes
    .venv/bin/python benchmarks/low_rank.py --quick   # N = 400 / 800: seconds
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import scipy.linalg
from threadpoolctl import threadpool_limits

from certify.bounds import fastposterior, fieldlaw, kacrice, weightspace
from certify.control.systems import get_system
from certify.model.gp import GPModel, GPPosterior, Hyperparameters

PAPER = get_system("paper")
BOX = np.asarray(PAPER.state, dtype=float)
HYPER = (Hyperparameters(116.96, (2.72, 85.18)), Hyperparameters(44.04, (2.45, 116.9)))
LD = np.longdouble


def model(N: int) -> GPModel:
    X, Y = PAPER.generate_dataset(N, seed=1)
    return GPModel(tuple(GPPosterior.condition(X, Y[:, i], h, 0.01) for i, h in enumerate(HYPER)))


def box_bounds(post: GPPosterior) -> None:
    rows = []
    for precision in ("extended", "low_rank"):
        t0 = time.perf_counter()
        b = kacrice.exceedance_bound(post, BOX, 3.5, precision=precision)
        rows.append((precision, time.perf_counter() - t0, b))
    print(f"1. box bound, {len(post.X)} points, output 0 (same mesh):")
    for precision, secs, b in rows:
        print(
            f"   {precision:<9} {secs:7.1f} s  nodes {b.nodes}  {b.precision_nodes()}  "
            f"eps* {b.inflation:.2e}  kappa-1 {b.kappa() - 1:.2e}  "
            f"B(3.8) {b.exceedance(3.8):.7f}  B(4.2735) {b.exceedance(4.2735):.7f}"
        )
    e, lr = rows[0][2].exceedance(4.2735), rows[1][2].exceedance(4.2735)
    print(f"   low rank / exact at 4.2735: {lr / e:.6f} (>= 1: covers), time ratio "
          f"{rows[0][1] / rows[1][1]:.1f}x")  # fmt: skip


def sandwich(post: GPPosterior) -> None:
    prior = weightspace.build(post, BOX)
    assert prior is not None
    rng = np.random.default_rng(0)
    X = np.asarray(post.X)
    near = X[:100] + 1e-4 * rng.standard_normal((100, 2))
    pts = np.clip(np.concatenate([rng.uniform(BOX[:, 0], BOX[:, 1], (200, 2)), near]),
                  BOX[:, 0], BOX[:, 1])  # fmt: skip
    lr = weightspace.law(prior, post, pts)
    Phi = np.asarray(weightspace.features(prior, post, pts), dtype=float)
    P, m, r = Phi.shape
    Y = scipy.linalg.solve_triangular(prior.La, Phi.reshape(P * m, r).T, lower=True)
    Y3 = Y.T.reshape(P, m, r)
    C_low = prior.nu * np.einsum("pir,pjr->pij", Y3, Y3)
    A = fieldlaw.normalization(np.asarray(C_low, dtype=LD), 2)
    C = fieldlaw.posterior_law(post, pts, "extended").SJ
    G = np.asarray(np.einsum("pik,pkl,pjl->pij", A, C, A), dtype=float)
    Li = np.linalg.inv(np.linalg.cholesky(lr.SG))
    M = Li @ G @ np.swapaxes(Li, 1, 2)
    ev = np.linalg.eigvalsh(0.5 * (M + np.swapaxes(M, 1, 2)))
    eta = weightspace.LOW_RANK_ROUNDING
    holds = bool(np.all(ev[:, 0] >= 1 - eta) and np.all(ev[:, -1] <= 1 + eta + lr.inflation))
    print(f"2. sandwich at {P} nodes (rank {prior.rank}, lambda_R/nu "
          f"{prior.lambda_r / prior.nu:.2e}): min eig - 1 {ev[:, 0].min() - 1:.2e} "
          f"(>= -eta = {-eta:.0e}), max eig - 1 {ev[:, -1].max() - 1:.2e}, eps max "
          f"{lr.inflation.max():.2e}; holds at every node: {holds}")  # fmt: skip


def validation_sigma(N: int) -> None:
    mdl = model(N)
    fast = fastposterior.fast_model(mdl, BOX)
    rng = np.random.default_rng(0)
    P = rng.uniform(BOX[:, 0], BOX[:, 1], (4, 2))
    with threadpool_limits(1):
        times = []
        for m in (mdl, fast):
            m.mean_std(P)
            t0 = time.perf_counter()
            for _ in range(20):
                m.mean_std(P)
            times.append((time.perf_counter() - t0) / 20 * 1e3)
    post = mdl.outputs[0]
    X = np.asarray(post.X)
    Q = np.concatenate([X[:100] + 1e-5 * rng.standard_normal((100, 2)),
                        rng.uniform(BOX[:, 0], BOX[:, 1], (100, 2))])  # fmt: skip
    ref = np.asarray(fieldlaw.posterior_law(post, Q, "extended").SJ[:, 0, 0], dtype=float)
    exact = post.mean_std(Q)[1][:] ** 2
    low = fast.mean_std(Q)[1][:, 0] ** 2
    print(f"3. validation sigma at N = {N}: exact {times[0]:.2f} ms, low rank {times[1]:.3f} ms "
          f"per call (4 states, one BLAS thread); max relative error of sigma^2 against long "
          f"double: exact float64 path {np.max(np.abs(exact / ref - 1)):.1e}, low rank "
          f"{np.max(np.abs(low / ref - 1)):.1e}; {fast.describe()}")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="N = 400 / 800, seconds")
    args = ap.parse_args(argv)
    n_box, n_sigma = (400, 800) if args.quick else (1000, 5000)
    post = model(n_box).outputs[0]
    box_bounds(post)
    sandwich(post)
    validation_sigma(n_sigma)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    raise SystemExit(main())
