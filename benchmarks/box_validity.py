"""Soundness and tightness of the box lower end (issue 10), on every built-in system.

For each system (its default dataset, fitted hyperparameters — or the published ones for the
paper case) one correlation factor is built on a fine reference grid and sampled once (paired,
nested sampling: the maximum over every sub-grid comes from the same realization). For several
common β — the 0.9 … 0.999 quantiles of the coarse grid's max_i T_i — it prints

    coarse-grid estimate, fine-grid estimate ± its 99.9 % Clopper–Pearson half-width,
    the Kac–Rice box lower end, and the verdict: box lower ≤ fine-grid upper CP end (sound),

and the gap "fine − box" (tightness). The fine grid's probability is ≥ the box probability,
so a box lower end above the fine grid's upper confidence end would disprove soundness.

    .venv/bin/python benchmarks/box_validity.py                   # all systems (minutes)
    .venv/bin/python benchmarks/box_validity.py --quick           # smoke run, n = 2 only
    .venv/bin/python benchmarks/box_validity.py --systems paper --realizations 200000
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from threadpoolctl import threadpool_limits

from certify.bounds import correlation, kacrice, montecarlo, stats
from certify.control import systems
from certify.model.gp import GPModel, GPPosterior, Hyperparameters, fit_model

PAPER_HYPER = [Hyperparameters(316.0, (2.9, 177.0)), Hyperparameters(25.3, (1.67, 50.5))]
LEVELS = (0.9, 0.95, 0.99, 0.999)


def system_model(name: str) -> tuple[GPModel, np.ndarray, systems.System]:
    sysm = systems.get_system(name)
    X, Y = sysm.generate_dataset(seed=0)
    if name == "paper":
        model = GPModel(
            tuple(
                GPPosterior.condition(X, Y[:, i], PAPER_HYPER[i], sysm.noise_std) for i in range(2)
            )
        )
    else:
        model = fit_model(X, Y, sysm.noise_std, None, restarts=2, seed=0)
    return model, np.asarray(sysm.state, dtype=float), sysm


def nested_maxima(
    model: GPModel, box: np.ndarray, fine: int, subs: list[int], S: int, seed: int
) -> dict[int, np.ndarray]:
    """max_i max_grid |g_i| per realization for the fine grid and its sub-grids (step s)."""
    n = len(box)
    P = montecarlo.grid_points(box, [fine] * n)
    idx = np.arange(fine**n).reshape((fine,) * n)
    sel = {s: idx[tuple(slice(None, None, s) for _ in range(n))].ravel() for s in subs}
    out = {s: np.zeros(S) for s in subs}
    rng = np.random.default_rng(seed)
    with threadpool_limits(limits=2, user_api="blas"):
        for post in model.outputs:
            f = correlation.factor_correlation(post, P)
            Ft = f.F.T.astype(np.float32)
            sd = np.sqrt(f.residual).astype(np.float32)
            for a in range(0, S, 500):
                b = min(a + 500, S)
                Z = rng.standard_normal((b - a, f.rank), dtype=np.float32)
                A = Z @ Ft
                A += rng.standard_normal(A.shape, dtype=np.float32) * sd
                np.abs(A, out=A)
                for s, ix in sel.items():
                    np.maximum(out[s][a:b], A[:, ix].max(axis=1), out=out[s][a:b])
    return out


def run(name: str, fine: int, subs: list[int], S: int) -> None:
    model, box, _ = system_model(name)
    n = len(box)
    t0 = time.perf_counter()
    U = nested_maxima(model, box, fine, subs, S, seed=1)
    t_mc = time.perf_counter() - t0
    coarse = max(subs)
    Gc = (fine - 1) // coarse + 1
    betas = [float(np.quantile(U[coarse], q)) for q in LEVELS]
    t1 = time.perf_counter()
    bb = kacrice.box_bound(model, box, min(betas))
    t_kr = time.perf_counter() - t1
    grids = {s: (fine - 1) // s + 1 for s in subs}
    print(
        f"\n## {name}: n = {n}, {S} paired realizations on {fine}^{n} "
        f"({t_mc:.0f} s), Kac–Rice {t_kr:.1f} s"
    )
    head = " | ".join(f"{g}^{n}" for g in grids.values())
    print(f"| level | β | {head} | fine 99.9% CP upper | box lower | fine − box | sound |")
    print("|---" * (len(subs) + 6) + "|")
    ok_all = True
    for q, beta in zip(LEVELS, betas, strict=True):
        est = {s: float(np.mean(U[s] <= beta)) for s in subs}
        k = int(np.sum(U[1] <= beta))
        up = stats.clopper_pearson(k, S, 0.999).hi
        low = bb.lower([beta] * n)
        ok = low <= up
        ok_all &= ok
        cells = " | ".join(f"{est[s]:.5f}" for s in subs)
        print(
            f"| {q} ({Gc}^{n}) | {beta:.4f} | {cells} | {up:.5f} | {low:.5f} | "
            f"{est[1] - low:+.5f} | {'yes' if ok else 'NO'} |"
        )
    print(f"sound at every level: {ok_all}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--systems", nargs="*", default=sorted(systems.SYSTEMS))
    ap.add_argument("--realizations", type=int, default=100_000)
    ap.add_argument("--quick", action="store_true", help="small smoke run")
    a = ap.parse_args()
    plans = {1: (401, [1, 4, 20]), 2: (201, [1, 2, 5, 10]), 3: (49, [1, 2, 4])}
    for name in a.systems:
        n = systems.get_system(name).n
        if a.quick and n != 2:
            continue
        fine, subs = plans[n]
        S = a.realizations
        if a.quick:
            (fine, subs), S = {1: (81, [1, 4]), 2: (41, [1, 2]), 3: (13, [1, 2])}[n], 2000
        run(name, fine, subs, S)


if __name__ == "__main__":
    main()
