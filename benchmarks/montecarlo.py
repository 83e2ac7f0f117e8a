"""Benchmark of the Monte-Carlo engine on the paper's case study (docs/method.md §5).

One run prints: wall time of S realizations on a G×G grid for both outputs, the achieved
GFLOP/s of the sampling products, the machine's GEMM GFLOP/s measured in the same run with the
same dtype, shapes and worker layout, their ratio; the time of scikit-learn's
``GaussianProcessRegressor.sample_y`` path against ours on the same model at a smaller size;
peak memory. Targets (paper size, 2 cores): ≤ 60 s, ≥ 50 % of the GEMM rate, ≥ 100× faster
than sample_y at 50×50/10⁴, ≤ 2 GB.

    .venv/bin/python benchmarks/montecarlo.py                 # the full run (10⁶ × 101×101)
    .venv/bin/python benchmarks/montecarlo.py --quick         # a smaller run for a smoke test
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
import tracemalloc

import joblib
import numpy as np
from threadpoolctl import threadpool_info, threadpool_limits

from certify.bounds import correlation
from certify.bounds import montecarlo as mc
from certify.model.gp import GPModel, Hyperparameters, fit_model

BOX = [[-5.0, 5.0], [-5.0, 5.0]]
PAPER_HYPER = [Hyperparameters(316.0, (2.9, 177.0)), Hyperparameters(25.3, (1.67, 50.5))]
NOISE = 0.01


def case_study_model(N: int = 50, seed: int = 0) -> GPModel:
    """N uniform points in X = [−5,5]², y = f(x) + N(0, σ_f²), the published hyperparameters."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-5, 5, (N, 2))
    x1, x2 = X[:, 0], X[:, 1]
    s = 1.0 / (1.0 + np.exp(-2.0 * x1)) - 0.5
    F = np.stack([x1 + (np.cos(x1) - 1.0) * x2, -s + x2], axis=1)
    return fit_model(X, F + NOISE * rng.standard_normal((N, 2)), NOISE, PAPER_HYPER)


def _gemm_worker(
    Ft: list[np.ndarray], b: int, seconds: float, dtype: str
) -> tuple[float, float, float]:
    """The sampling GEMMs alone (same shapes, one BLAS thread): (flops, wall s, CPU s)."""
    rng = np.random.default_rng(0)
    Zs = [rng.standard_normal((b, f.shape[0])).astype(dtype) for f in Ft]
    out = [np.empty((b, f.shape[1]), dtype) for f in Ft]
    flops, t0, c0 = 0.0, time.perf_counter(), time.process_time()
    with threadpool_limits(limits=1, user_api="blas"):
        while time.perf_counter() - t0 < seconds:
            for Z, f, o in zip(Zs, Ft, out, strict=True):
                np.matmul(Z, f, out=o)
                flops += 2.0 * Z.shape[0] * Z.shape[1] * f.shape[1]
    return flops, time.perf_counter() - t0, time.process_time() - c0


def machine_gemm_rate(factors, dtype: str, workers: int, seconds: float) -> tuple[float, float]:
    """GFLOP/s of the same GEMMs run concurrently by ``workers`` processes: per wall second
    (all workers together) and per CPU second (one core; insensitive to other load)."""
    Ft = [np.ascontiguousarray(p) for p in mc._payload(factors, dtype).Ft]
    res = joblib.Parallel(n_jobs=workers)(
        joblib.delayed(_gemm_worker)(Ft, mc.CHUNK, seconds, dtype) for _ in range(workers)
    )
    flops = sum(f for f, _, _ in res)
    return flops / max(t for _, t, _ in res) / 1e9, flops / sum(c for _, _, c in res) / 1e9


def _pid() -> int:
    time.sleep(0.3)  # keep this worker busy so that every worker answers once
    return os.getpid()


def worker_pids(jobs: int) -> set[int]:
    """The (reused) loky worker processes; starts them if needed."""
    if jobs <= 1:
        return set()
    return set(joblib.Parallel(n_jobs=jobs)(joblib.delayed(_pid)() for _ in range(2 * jobs)))


def cpu_seconds(pids: set[int]) -> float:
    """utime + stime of the given processes (Linux /proc), 0 where unavailable."""
    total = 0.0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, ValueError, IndexError):
            pass
    return total


def square_gemm_rate(dtype: str, n: int = 2000) -> float:
    """GFLOP/s of one large square GEMM with all BLAS threads (a peak reference)."""
    rng = np.random.default_rng(1)
    A = rng.standard_normal((n, n)).astype(dtype)
    B = rng.standard_normal((n, n)).astype(dtype)
    A @ B
    t0, reps = time.perf_counter(), 0
    while time.perf_counter() - t0 < 2.0:
        A @ B
        reps += 1
    return 2.0 * n**3 * reps / (time.perf_counter() - t0) / 1e9


def sklearn_sup(model: GPModel, G: int, S: int, seed: int) -> np.ndarray:
    """T = max|(f − μ)/σ| per realization and output through ``sample_y`` (dense, SVD draw)."""
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel

    P = mc.grid_points(BOX, [G, G])
    T = np.empty((S, model.n))
    for i, post in enumerate(model.outputs):
        h = post.hyper
        kernel = ConstantKernel(h.signal_std**2, "fixed") * RBF(np.array(h.lengthscales), "fixed")
        gpr = GaussianProcessRegressor(kernel, alpha=NOISE**2, optimizer=None)
        gpr.fit(post.X, post.y)
        F = gpr.sample_y(P, n_samples=S, random_state=seed)  # (M, S)
        mu, sd = gpr.predict(P, return_std=True)
        T[:, i] = np.max(np.abs((F - mu[:, None]) / sd[:, None]), axis=0)
    return T


def _own_peak() -> tuple[int, float]:
    time.sleep(0.3)  # keep the worker busy so that every worker answers once
    return os.getpid(), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def peak_rss_mb(jobs: int) -> tuple[float, float]:
    """High-water resident memory (MB) of this process and of the largest (reused) worker."""
    me = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if jobs <= 1:
        return me, 0.0
    answers = joblib.Parallel(n_jobs=jobs)(joblib.delayed(_own_peak)() for _ in range(2 * jobs))
    return me, max(mb for _, mb in answers)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--grid", type=int, default=101, help="points per axis (default 101)")
    ap.add_argument("--realizations", type=int, default=10**6)
    ap.add_argument("--jobs", type=int, default=None, help="joblib workers (default: all cores)")
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--tolerance", type=float, default=correlation.DEFAULT_TOLERANCE)
    ap.add_argument("--gemm-seconds", type=float, default=5.0)
    ap.add_argument("--sklearn-grid", type=int, default=50)
    ap.add_argument("--sklearn-realizations", type=int, default=10**4)
    ap.add_argument("--skip-sklearn", action="store_true")
    ap.add_argument(
        "--quick",
        action="store_true",
        help="a smoke run: 21×21, 2000 realizations, sklearn 10×10/50",
    )
    ap.add_argument("--json", action="store_true", help="also print the figures as JSON")
    a = ap.parse_args(argv)
    if a.quick:
        a.grid, a.realizations, a.gemm_seconds = 21, 2000, 0.1
        a.sklearn_grid, a.sklearn_realizations = 10, 50

    jobs = a.jobs if a.jobs is not None else joblib.cpu_count()
    blas = [(i["internal_api"], i.get("architecture"), i["num_threads"]) for i in threadpool_info()]
    print(
        f"machine: {os.cpu_count()} CPUs, BLAS {blas}, python {sys.version.split()[0]}, "
        f"numpy {np.__version__}; load average {os.getloadavg()[0]:.2f}"
    )
    model = case_study_model()
    P = mc.grid_points(BOX, [a.grid, a.grid])
    print(
        f"case study: N = 50 uniform points, σ_f = {NOISE}, hyperparameters of the paper; "
        f"grid {a.grid}×{a.grid} = {len(P)} points, S = {a.realizations}, dtype {a.dtype}, "
        f"{jobs} workers × 1 BLAS thread"
    )

    # --- the machine's GEMM rate: same dtype, shapes and worker layout, before and after ---
    factors = [
        correlation.factor_correlation(o, P, a.tolerance, output=i)
        for i, o in enumerate(model.outputs)
    ]
    pids = worker_pids(jobs)  # start the pool first: its start-up is not the engine's cost
    load_before = os.getloadavg()[0]
    gemm_before, gemm_cpu_before = machine_gemm_rate(factors, a.dtype, jobs, a.gemm_seconds)

    # --- the run itself ------------------------------------------------------------------
    cpu0, own0 = cpu_seconds(pids), time.process_time()
    tracemalloc.start()
    r = mc.sample_sup_statistics(
        model,
        BOX,
        [a.grid, a.grid],
        a.realizations,
        seed=0,
        n_jobs=jobs,
        dtype=a.dtype,
        tolerance=a.tolerance,
    )
    _, traced_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    cpu_run = cpu_seconds(pids) - cpu0 + (time.process_time() - own0)
    load_during = os.getloadavg()[0]
    rss_main, rss_child = peak_rss_mb(jobs)
    gemm_after, gemm_cpu_after = machine_gemm_rate(factors, a.dtype, jobs, a.gemm_seconds)
    gemm = 0.5 * (gemm_before + gemm_after)
    gemm_cpu = 0.5 * (gemm_cpu_before + gemm_cpu_after)
    with threadpool_limits(limits=jobs, user_api="blas"):
        peak = square_gemm_rate(a.dtype)

    ranks = [f.rank for f in r.factors]
    print(
        f"\nfactor: ranks {ranks}, precision {[f.precision for f in r.factors]}, "
        f"max residual variance {[f'{f.max_residual_variance:.1e}' for f in r.factors]}, "
        f"{r.factor_seconds:.2f} s"
    )
    print(
        f"sampling: {r.sampling_seconds:.2f} s, {r.flops / 1e12:.3f} TFLOP in the products, "
        f"{r.sampling_gflops:.1f} GFLOP/s"
    )
    print(f"WALL TIME (factor + sampling): {r.elapsed:.2f} s")
    q = np.percentile(r.T, [50, 99, 100], axis=0).T.round(3).tolist()
    print(f"T quantiles per output (50 %, 99 %, max): {q}")
    ratio = r.sampling_gflops / gemm
    print(
        f"\nmachine GEMM, same shapes ({mc.CHUNK}×r @ r×{len(P)}, {a.dtype}), {jobs} workers × "
        f"1 thread: {gemm_before:.1f} GFLOP/s before, {gemm_after:.1f} after the run; "
        f"square 2000³ GEMM with {jobs} threads: {peak:.1f} GFLOP/s"
    )
    print(
        f"EFFICIENCY sampling / same-shape GEMM (mean of before/after): {100 * ratio:.1f} %  "
        f"(whole run incl. factor: {100 * r.flops / r.elapsed / 1e9 / gemm:.1f} %)"
    )
    sampling_cpu = max(cpu_run - r.factor_seconds, 1e-9)
    cpu_ratio = r.flops / sampling_cpu / 1e9 / gemm_cpu
    print(
        f"per CPU second (less sensitive to other load): sampling "
        f"{r.flops / sampling_cpu / 1e9:.1f} GFLOP/s, same-shape GEMM {gemm_cpu:.1f} GFLOP/s "
        f"-> {100 * cpu_ratio:.1f} %; CPU time of the run {cpu_run:.1f} s, i.e. "
        f"{r.factor_seconds + sampling_cpu / jobs:.1f} s wall on {jobs} otherwise idle cores"
    )
    print(
        f"load average: {load_before:.2f} before, {load_during:.2f} at the end of the run "
        f"(this machine's {os.cpu_count()} cores are shared)"
    )

    # --- scikit-learn sample_y baseline ----------------------------------------------------
    sk = None
    if not a.skip_sklearn:
        G2, S2 = a.sklearn_grid, a.sklearn_realizations
        t0 = time.perf_counter()
        ours = mc.sample_sup_statistics(model, BOX, [G2, G2], S2, seed=0, dtype=a.dtype)
        t_ours = time.perf_counter() - t0
        t0 = time.perf_counter()
        T_sk = sklearn_sup(model, G2, S2, seed=0)
        t_sk = time.perf_counter() - t0
        sk = {
            "grid": G2,
            "realizations": S2,
            "sklearn_s": t_sk,
            "ours_s": t_ours,
            "speedup": t_sk / t_ours,
            "median_T_ours": np.median(ours.T, axis=0).tolist(),
            "median_T_sklearn": np.median(T_sk, axis=0).tolist(),
        }
        print(
            f"\nsample_y at {G2}×{G2}, S = {S2}, both outputs: scikit-learn {t_sk:.2f} s, "
            f"ours {t_ours:.3f} s (factor included, {ours.workers} worker) "
            f"-> SPEEDUP {t_sk / t_ours:.0f}×"
        )
        print(
            f"  median T: ours {np.round(sk['median_T_ours'], 3).tolist()}, "
            f"sklearn {np.round(sk['median_T_sklearn'], 3).tolist()}"
        )

    rss_main2, _ = peak_rss_mb(1)
    print(
        f"\nPEAK MEMORY during the main run: main process {rss_main:.0f} MB RSS "
        f"(Python-traced {traced_peak / 2**20:.0f} MB), largest worker {rss_child:.0f} MB; "
        f"after the sklearn baseline: main {rss_main2:.0f} MB"
    )

    paper_size = a.grid == 101 and a.realizations >= 10**6
    checks = {
        "wall_le_60s": r.elapsed <= 60.0,
        "efficiency_ge_50pct": ratio >= 0.5,
        "speedup_ge_100x": None if sk is None else sk["speedup"] >= 100,
        "memory_le_2GB": max(rss_main, rss_child) <= 2048,
    }
    print(f"targets{'' if paper_size else ' (not the paper size)'}: {checks}")
    if a.json:
        print(
            json.dumps(
                {
                    "grid": a.grid,
                    "realizations": a.realizations,
                    "dtype": a.dtype,
                    "workers": jobs,
                    "ranks": ranks,
                    "wall_s": r.elapsed,
                    "factor_s": r.factor_seconds,
                    "sampling_s": r.sampling_seconds,
                    "sampling_gflops": r.sampling_gflops,
                    "gemm_gflops": gemm,
                    "square_gemm_gflops": peak,
                    "efficiency": ratio,
                    "cpu_s": cpu_run,
                    "gemm_gflops_per_cpu_s": gemm_cpu,
                    "efficiency_per_cpu_s": cpu_ratio,
                    "sklearn": sk,
                    "peak_rss_mb": {"main": rss_main, "worker": rss_child},
                    "checks": checks,
                }
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
