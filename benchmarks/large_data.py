"""Large datasets (issue 14 §2–3), side by side in one run; every case in its own process, so
each peak RSS (resource.getrusage) is that case's own.

1. N = 1000 and N = 5000 rows of the paper's case study (n = 2): hyperparameters fitted on all
   1000 rows, and on the 1000-row maximin subset of the 5000 (gp.fit_points); the posterior on
   all rows; σ̄ over X. Prints each stage's time, the ratio 5000 / 1000 (goal ≤ 3) and the
   peak RSS (goal ≤ 2 GB).
2. The subset fit at N = 5000 against the full fit at N = 1000: θ and σ_f, the LML on all 5000
   rows at both θ, and the posteriors (error of μ against the true f on a 101² grid, σ̄).
3. 1000 and 20 000 rows (x, ẋ, u) of the paper plant certified end to end on the box domain
   (noise_std "fit", the default gp.fit_points 1000 and data.max_points 5000, 20 000
   realizations on 41², RunOptions(n_jobs=1)): per-stage wall and CPU times, processes and
   threads side by side, and issue 26's goals: at 1000 rows the stages other than the
   Monte-Carlo within 3× its time; 20 000 rows within 5× the 1000-row run; peak RSS ≤ 2 GB;
   the box bound's cost at 5000 kept points; what the certificate records, and that it
   verifies (signature, rows digest, μ/σ from the certificate). ``--end-to-end-only`` runs
   this section alone, ``--rows`` sets the large case's rows.
4. The Monte-Carlo factor's covariance on a grid slice at N = 1000, 5000 and 20 000-reduced:
   the largest correlation and relative variance error of the float64 path and of the
   long-double low-rank path (``extended_low_rank``, used at large N) against a long-double
   reference refined to convergence, and at N = 1000 of all three against 128-bit ball
   arithmetic (python-flint, when installed).

    .venv/bin/python benchmarks/large_data.py              # the issue's sizes (minutes)
    .venv/bin/python benchmarks/large_data.py --quick      # 100 / 400 / 600 rows, seconds
"""

from __future__ import annotations

import argparse
import concurrent.futures
import multiprocessing
import resource
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from certify.bounds import covariance
from certify.control.systems import get_system
from certify.model.gp import FitReport, GPModel, GPPosterior, Hyperparameters, condition_outputs
from certify.model.grid import grid_points

PAPER = get_system("paper")
BOX = np.asarray(PAPER.state, dtype=float)
WIDTH = BOX[:, 1] - BOX[:, 0]
LD = np.longdouble


def lap(t0: float, c0: float) -> tuple[float, float]:
    """(wall, CPU) seconds since (t0, c0): CPU time (all threads of this process) is what a
    loaded machine does not distort."""
    return time.perf_counter() - t0, time.process_time() - c0


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def dataset(N: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    return PAPER.generate_dataset(N, seed=seed)


# -------------------------------------------------------------------------- covariance checks


def refined_reference(post: GPPosterior, P: np.ndarray, steps: int = 6) -> np.ndarray:
    """Posterior covariance on P in long double: K_y (built in row blocks) and the float64
    Cholesky factor with ``steps`` refinement steps whose residuals are long double."""
    import scipy.linalg

    l = np.asarray(post.hyper.lengthscales, dtype=LD)
    s2 = LD(post.hyper.signal_std) ** 2
    Xl, Pl = np.asarray(post.X, dtype=LD) / l, np.asarray(P, dtype=LD) / l

    def k(A: np.ndarray, B: np.ndarray) -> np.ndarray:
        out = np.empty((len(A), len(B)), dtype=LD)
        for a in range(0, len(A), 256):
            D = A[a : a + 256, None, :] - B[None, :, :]
            out[a : a + 256] = s2 * np.exp(-0.5 * np.sum(D * D, axis=-1))
        return out

    Ky = k(Xl, Xl)
    Ky[np.diag_indices_from(Ky)] += LD(post.noise_std**2 + post.jitter)
    B = k(Xl, Pl)
    x = scipy.linalg.cho_solve((post.L, True), B.astype(float)).astype(LD)
    for _ in range(steps):
        r = B - np.dot(Ky, x)
        x = x + scipy.linalg.cho_solve((post.L, True), r.astype(float))
    return k(Pl, Pl) - np.dot(B.T, x)


def flint_reference(post: GPPosterior, P: np.ndarray, prec: int = 128) -> np.ndarray | None:
    """The same covariance in 128-bit ball arithmetic (python-flint's arb), from the exact
    binary inputs; None when python-flint is not installed."""
    try:
        import flint  # type: ignore[import-not-found]
    except ImportError:
        return None
    flint.ctx.prec = prec
    arb = flint.arb
    l = [arb(float(v)) for v in post.hyper.lengthscales]
    s2 = arb(post.hyper.signal_std) ** 2

    def kern(a: np.ndarray, b: np.ndarray) -> Any:
        r2: Any = sum(
            ((arb(float(u)) - arb(float(v))) / lj) ** 2 for u, v, lj in zip(a, b, l, strict=True)
        )
        return s2 * (-r2 / 2).exp()

    X = post.X
    N, S = len(X), len(P)
    Ky = flint.arb_mat(N, N)
    for i in range(N):
        for j in range(i + 1):
            Ky[i, j] = Ky[j, i] = kern(X[i], X[j])
        Ky[i, i] += arb(post.noise_std) ** 2 + arb(post.jitter)
    B = flint.arb_mat(N, S)
    for i in range(N):
        for j in range(S):
            B[i, j] = kern(X[i], P[j])
    V = Ky.solve(B, nonstop=True)
    C = np.empty((S, S), dtype=LD)
    for a in range(S):
        for b in range(S):
            c = kern(P[a], P[b])
            for i in range(N):
                c -= B[i, a] * V[i, b]
            C[a, b] = LD(c.mid().str(30, radius=False))
    return C


def errors(C: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    """(max |ΔR| over the correlation, max |Δσ²| / σ²) of C against ref."""
    dr, dc = np.sqrt(np.diag(ref)), np.sqrt(np.diag(C).astype(LD))
    R, Rr = C / np.outer(dc, dc), ref / np.outer(dr, dr)
    var = np.diag(ref)
    return float(np.max(np.abs(R - Rr))), float(np.max(np.abs(np.diag(C) - var) / var))


def dense(cov: Any, S: int) -> np.ndarray:
    return np.array([np.asarray(cov.column(p), dtype=LD) for p in range(S)]).T


def precision_check(model: GPModel, slice_points: int, flint_points: int) -> list[str]:
    """Lines: per output, the errors of the float64 and the low-rank path on a grid slice."""
    rng = np.random.default_rng(0)
    P = grid_points(BOX, (101, 101))
    Ps = P[np.sort(rng.choice(len(P), slice_points, replace=False))]
    lines = []
    for i, post in enumerate(model.outputs):
        t0 = time.perf_counter()
        ref = refined_reference(post, Ps)
        f64 = dense(covariance.Float64Covariance(post, Ps), len(Ps))
        low_cov = covariance.LowRankExtendedCovariance.build(post, Ps)
        low = None if low_cov is None else dense(low_cov, len(Ps))
        cells = [f"float64 {errors(f64, ref)[0]:.1e} / {errors(f64, ref)[1]:.1e}"]
        if low is not None and low_cov is not None:
            e = errors(low, ref)
            cells.append(f"extended_low_rank (rank {low_cov.rank}) {e[0]:.1e} / {e[1]:.1e}")
        min_var = float(np.min(np.diag(ref)) / LD(post.hyper.signal_std) ** 2)
        lines.append(
            f"  output {i} (min sigma^2/s^2 {min_var:.1e}), vs refined long double: "
            + "; ".join(cells)
            + f"  [{time.perf_counter() - t0:.1f} s]"
        )
        if flint_points and i == 0:
            t0 = time.perf_counter()
            Pf = Ps[:flint_points]
            exact = flint_reference(post, Pf)
            if exact is None:
                lines.append("  (python-flint not installed: no 128-bit reference)")
                continue
            k = flint_points
            cells = [
                f"refined long double {errors(ref[:k, :k], exact)[0]:.1e}",
                f"float64 {errors(f64[:k, :k], exact)[0]:.1e}",
            ]
            if low is not None:
                cells.append(f"extended_low_rank {errors(low[:k, :k], exact)[0]:.1e}")
            lines.append(
                f"  output 0, {k} points vs 128-bit arb (correlation error): "
                + "; ".join(cells)
                + f"  [{time.perf_counter() - t0:.1f} s]"
            )
    return lines


# -------------------------------------------------------------------------- cases (subprocesses)


def fit_case(
    N: int, rows: int, fit_points: int, restarts: int, other_theta: list[Any] | None, check: dict
) -> dict[str, Any]:
    """Fit (subset of ``fit_points``), posterior on all ``rows`` of the N-row data, σ̄."""
    from certify.bounds.rkhs import sigma_bars
    from certify.model.subsets import build_model

    x, y = dataset(N)
    if rows < N:
        keep = np.sort(np.random.default_rng(2).choice(N, rows, replace=False))
        x, y = x[keep], y[keep]
    t: dict[str, float] = {}
    cpu: dict[str, float] = {}
    t0, c0 = time.perf_counter(), time.process_time()
    built = build_model(
        x,
        y,
        0.01,
        None,
        restarts=restarts,
        seed=0,
        box_width=WIDTH,
        fit_points=fit_points,
        max_points=None,
    )
    t["fit + condition"], cpu["fit + condition"] = lap(t0, c0)
    t0, c0 = time.perf_counter(), time.process_time()
    sb = sigma_bars(built.model, BOX)
    t["sigma_bar"], cpu["sigma_bar"] = lap(t0, c0)
    G = grid_points(BOX, (101, 101))
    t0, c0 = time.perf_counter(), time.process_time()
    mu, sd = built.model.mean_std(G)
    t["posterior on 101^2"], cpu["posterior on 101^2"] = lap(t0, c0)
    rss = peak_rss_mb()
    out: dict[str, Any] = {
        "rows": len(x),
        "times": t,
        "cpu": cpu,
        "rss": rss,
        "theta": [(r.hyper.signal_std, r.hyper.lengthscales) for r in built.reports],
        "lml": [r.log_marginal_likelihood for r in built.reports],
        "sigma_bar": [s.value for s in sb],
        "mu_err": np.max(np.abs(mu - PAPER.f(G)), axis=0).tolist(),
        "subset": None if built.fit_subset is None else built.fit_subset.points,
    }
    if other_theta is not None:  # the posterior on these rows at another fit's θ
        reports = [
            FitReport(Hyperparameters(s, tuple(l)), 0.0, 0, (), False, noise_std=0.01)
            for r, (s, l) in zip(built.reports, other_theta, strict=True)
        ]
        other, reps = condition_outputs(x, y, reports)
        mu2, _ = other.mean_std(G)
        out["other_lml"] = [r.log_marginal_likelihood for r in reps]
        out["other_sigma_bar"] = [float(s.value) for s in sigma_bars(other, BOX)]
        out["other_mu_err"] = np.max(np.abs(mu2 - PAPER.f(G)), axis=0).tolist()
        out["mu_diff_over_sigma"] = np.max(np.abs(mu - mu2) / sd, axis=0).tolist()
    out["precision"] = precision_check(built.model, check["slice"], check["flint"])
    return out


def certify_case(
    N: int,
    realizations: int,
    restarts: int,
    check: dict,
    quick: dict[str, int] | None = None,
    grid: int = 41,
) -> dict[str, Any]:
    """N rows (x, ẋ, u) of the paper plant, noise learned, certified end to end on the box
    domain, ``realizations`` on ``grid``² with RunOptions(n_jobs=1) (``quick``: small
    fit_points / max_points and a 21² grid-domain run)."""
    from certify.pipeline import RunOptions, certify
    from certify.statement import attest, certificate
    from certify.statement.keys import generate_private_key

    x, y = dataset(N)
    rng = np.random.default_rng(5)
    g = np.asarray(PAPER.g)
    u = rng.uniform(-1, 1, (N, g.shape[1]))
    xdot = y + u @ g.T
    spec = PAPER.spec(
        10,
        seed=0,
        gp={"restarts": restarts},
        montecarlo={"realizations": realizations, "seed": 0, "grid": [grid, grid]},
        validation={"starts": 4},
    )
    spec["data"] = {"x": x.tolist(), "xdot": xdot.tolist(), "u": u.tolist()}
    spec["noise_std"] = "fit"
    if quick is not None:
        spec["data"]["max_points"] = quick["max_points"]
        spec["gp"]["fit_points"] = quick["fit_points"]
        spec["montecarlo"] |= {"grid": [21, 21], "domain": "grid"}
    key = generate_private_key()
    t0 = time.perf_counter()
    r = certify(spec, signer=key, options=RunOptions(n_jobs=1), truth=PAPER.f)
    total = time.perf_counter() - t0
    rss = peak_rss_mb()
    pred = r.predicate
    assert r.envelope is not None
    assert attest.verify_envelope(r.envelope, [key.public_key()]).statement == r.statement
    certificate.check_model_rows(pred)
    rebuilt = certificate.controller_from_predicate(pred).model
    Z = np.random.default_rng(3).uniform(-5, 5, (200, 2))
    same = all(
        np.array_equal(a, b) for a, b in zip(rebuilt.mean_std(Z), r.model.mean_std(Z), strict=True)
    )
    gp = pred["gp"]
    box = [] if r.box is None else r.box.outputs
    return {
        "rows": N,
        "total": total,
        "times": dict(r.timings),
        "stages": [(s.stage, s.seconds, s.cpu_seconds, s.processes, s.threads) for s in r.stages],
        "box": [(b.nodes, b.seconds, b.precision, dict(b.faces[0].precision)) for b in box],
        "rss": rss,
        "data_points": gp["data_points"],
        "model_points": gp["model_points"],
        "fit_subset": (gp.get("fit_subset") or {}).get("points"),
        "reduction": {
            k: (gp.get("reduction") or {}).get(k)
            for k in ("rule", "points", "max_residual_variance")
        },
        "noise": [(d["noise_std"], d["noise_std_interval"]) for d in gp["dimensions"]],
        "factors": [
            (f["precision"], f.get("prior_rank"), f["rank"], f["tolerance"])
            for f in pred["probabilistic_bound"]["sampler"]["factors"]
        ],
        "interval": pred["probabilistic_bound"]["interval"],
        "validation_ok": pred["validation"]["ok"],
        "verifies": same,
        "precision": precision_check(r.model, check["slice"], 0) if check["slice"] else [],
    }


def in_process(fn: Callable[..., dict[str, Any]], *args: Any) -> dict[str, Any]:
    """Run one case in a fresh process (its own peak RSS)."""
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
        return pool.submit(fn, *args).result()


# -------------------------------------------------------------------------- report


def show_fit(label: str, c: dict[str, Any]) -> tuple[float, float]:
    t, cpu = c["times"], c["cpu"]
    cells = ", ".join(f"{k} {v:.2f} s ({cpu[k]:.2f} s CPU)" for k, v in t.items())
    subset = f" (fit on a {c['subset']}-row maximin subset)" if c["subset"] else " (fit on all)"
    total, total_cpu = sum(t.values()), sum(cpu.values())
    print(
        f"{label}: {c['rows']} rows{subset}: {cells}; total {total:.2f} s wall, "
        f"{total_cpu:.2f} s CPU; peak RSS {c['rss']:.0f} MB"
    )
    return total, total_cpu


def show_stages(cases: list[dict[str, Any]]) -> None:
    """Per-stage wall (CPU) seconds and processes x threads of the cases, side by side."""
    names = list(dict.fromkeys(st[0] for c in cases for st in c["stages"]))
    print("   " + f"{'stage':<11}" + "".join(f"{str(c['rows']) + ' rows':>34}" for c in cases))
    for name in names:
        cells = []
        for c in cases:
            row = next((st for st in c["stages"] if st[0] == name), None)
            cells.append(
                "-" if row is None else f"{row[1]:.1f} s ({row[2]:.1f} s CPU) {row[3]}x{row[4]}"
            )
        print("   " + f"{name:<11}" + "".join(f"{cell:>34}" for cell in cells))


def end_to_end(
    args: argparse.Namespace, small: int, e2e: int, check: dict[str, int]
) -> dict[str, Any]:
    """Section 3: the small and the large end-to-end case and the issue-26 goals, side by side."""
    R = 300 if args.quick else args.realizations
    grid = 21 if args.quick else 41
    print(
        f"3. end to end, rows (x, xdot, u), noise_std 'fit', box domain, {R} realizations on "
        f"{grid}^2, RunOptions(n_jobs=1)"
    )
    s = in_process(certify_case, small, R, 0 if args.quick else 1, check, None, grid)
    quick = {"fit_points": 100, "max_points": 300} if args.quick else None
    c = in_process(certify_case, e2e, R, 0 if args.quick else 1, check, quick, grid)
    show_stages([s, c])
    mc_s = s["times"].get("montecarlo", 0.0)
    rest = s["total"] - mc_s
    print(
        f"   goal: at {small} rows the stages other than the Monte-Carlo {rest:.1f} s against "
        f"3 x Monte-Carlo {3 * mc_s:.1f} s: {'met' if rest <= 3 * mc_s else 'missed'}"
    )
    print(
        f"   goal: {e2e} rows end to end {c['total']:.1f} s against 5 x the {small}-row "
        f"{5 * s['total']:.1f} s: {'met' if c['total'] <= 5 * s['total'] else 'missed'}"
        + ("" if not args.quick else " (quick: a grid-domain run, not the goal's case)")
    )
    rss = max(s["rss"], c["rss"])
    print(f"   goal: peak RSS {rss:.0f} MB (<= 2048): {'met' if rss <= 2048 else 'missed'}")
    box = c["times"].get("box_bound")
    for label, case in (("small", s), ("large", c)):
        for i, (nodes, secs, prec, counts) in enumerate(case["box"]):
            print(
                f"   box bound, {label} case ({case['model_points']} kept points), output {i}: "
                f"{nodes} nodes, {secs:.1f} s, precision {prec} (interior {counts})"
            )
    if box is not None:
        print(
            f"   box bound at {c['model_points']} kept points: {box:.1f} s against 5 x the "
            f"{small}-row end to end {5 * s['total']:.1f} s: "
            f"{'met' if box <= 5 * s['total'] else 'missed'}"
        )
    print(
        f"   data_points {c['data_points']}, fit subset {c['fit_subset']}, model_points "
        f"{c['model_points']}, reduction {c['reduction']}"
    )
    for i, (sd, ci) in enumerate(c["noise"]):
        print(
            f"   output {i}: learned noise_std {sd:.5f} (95% Laplace [{ci[0]:.5f}, "
            f"{ci[1]:.5f}]; true 0.01)"
        )
    print(f"   factors (precision, prior rank, rank, tolerance): {c['factors']}")
    for case in (s, c):
        print(
            f"   {case['rows']} rows: interval {case['interval']}, validation ok "
            f"{case['validation_ok']}, verifies from the certificate alone {case['verifies']}"
        )
    return c


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="100 / 400 / 600 rows, seconds")
    ap.add_argument("--restarts", type=int, default=4, help="L-BFGS-B restarts of case 1")
    ap.add_argument("--no-flint", action="store_true", help="skip the 128-bit reference")
    ap.add_argument("--skip-end-to-end", action="store_true")
    ap.add_argument("--end-to-end-only", action="store_true", help="only section 3")
    ap.add_argument("--rows", type=int, help="rows of the large end-to-end case (20 000)")
    ap.add_argument("--realizations", type=int, default=20_000, help="of both end-to-end cases")
    args = ap.parse_args(argv)
    small, large, e2e, fit_points = (
        (100, 400, 600, 100) if args.quick else (1000, 5000, 20_000, 1000)
    )
    e2e = args.rows or e2e
    restarts = 0 if args.quick else args.restarts
    check = {
        "slice": 12 if args.quick else 24,
        "flint": 0 if args.no_flint else (4 if args.quick else 6),
    }

    if args.end_to_end_only:
        end_to_end(args, small, e2e, check | {"slice": 0})
        return 0
    print(f"1. fit, sigma_bar and posterior, n = 2, {restarts} restarts per output")
    a = in_process(fit_case, large, small, small, restarts, None, check)
    b = in_process(fit_case, large, large, fit_points, restarts, a["theta"], check | {"flint": 0})
    ta, ca = show_fit(f"   N = {small}", a)
    tb, cb = show_fit(f"   N = {large}", b)
    print(
        f"   ratio N = {large} / N = {small}: {cb / ca:.2f} in CPU time, {tb / ta:.2f} in wall "
        "time (goal <= 3); "
        f"peak RSS {max(a['rss'], b['rss']):.0f} MB (goal <= 2048)"
    )

    print(f"2. subset fit at N = {large} against the full fit at N = {small}")
    for i in range(2):
        (s1, l1), (s2, l2) = a["theta"][i], b["theta"][i]
        print(
            f"   output {i}: theta full-{small} s={s1:.4g} l=({l1[0]:.4g}, {l1[1]:.4g}); "
            f"subset s={s2:.4g} l=({l2[0]:.4g}, {l2[1]:.4g})"
        )
        print(
            f"     LML on all {large} rows: at the subset theta {b['lml'][i]:.2f}, at the "
            f"full-{small} theta {b['other_lml'][i]:.2f}"
        )
        err = (a["mu_err"][i], b["mu_err"][i], b["other_mu_err"][i])
        print(
            f"     max |mu - f| on 101^2: N={small} {err[0]:.2e}; N={large} subset theta "
            f"{err[1]:.2e}, full-{small} theta {err[2]:.2e}; max |dmu|/sigma between the "
            f"two thetas {b['mu_diff_over_sigma'][i]:.2f}"
        )
        sbar = (a["sigma_bar"][i], b["sigma_bar"][i], b["other_sigma_bar"][i])
        print(
            f"     sigma_bar: N={small} {sbar[0]:.4g}; N={large} {sbar[1]:.4g} "
            f"(full-{small} theta: {sbar[2]:.4g})"
        )

    if not args.skip_end_to_end:
        c = end_to_end(args, small, e2e, check)
    print(
        "4. Monte-Carlo covariance on a grid slice: max correlation error / max relative "
        "variance error"
    )
    print(f"   N = {small}:")
    print("\n".join(a["precision"]))
    print(f"   N = {large}:")
    print("\n".join(b["precision"]))
    if not args.skip_end_to_end:
        print(f"   N = {e2e} reduced to {c['model_points']}:")
        print("\n".join(c["precision"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
