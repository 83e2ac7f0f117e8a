"""The independent box reference (benchmarks/box_reference.py) and the issue 21 regressions.

(a) The reference against closed forms: its posterior covariance against a dense float64
computation (and scikit-learn's GaussianProcessRegressor) at moderate noise, the unit diagonal
of the correlation, the marginal law 2Φ(β) − 1 at one point, and Rice's bound for a stationary
1-D prior.
(b) The issue's small-noise cases: the certified lower end of certify.bounds.kacrice.box_bound must
be
≤ the reference's one-sided Clopper–Pearson upper end (confidence 0.999), or a refusal.
"""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import scipy.stats
from threadpoolctl import threadpool_limits

ROOT = Path(__file__).resolve().parent.parent


def _load() -> ModuleType:
    name = "box_reference"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / "box_reference.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


br = _load()


def _model(X: np.ndarray, s: float, l: tuple[float, ...], noise: float) -> object:
    return br.SEModel(np.asarray(X, float), s, np.asarray(l, float), noise**2)


# ------------------------------------------------------------------------------ closed forms


def _dense_posterior_cov(X: np.ndarray, P: np.ndarray, s: float, l: np.ndarray, noise: float):
    """C = k(P, P) − k(P, X)(K + σ_n² I)⁻¹ k(X, P) in float64 (R&W eq. 2.24)."""

    def k(A: np.ndarray, B: np.ndarray) -> np.ndarray:
        d = (A[:, None, :] - B[None, :, :]) / l
        return s**2 * np.exp(-0.5 * np.sum(d * d, axis=-1))

    Ky = k(X, X) + noise**2 * np.eye(len(X))
    return k(P, P) - k(P, X) @ np.linalg.solve(Ky, k(X, P))


def test_posterior_covariance_matches_dense_float64_and_sklearn() -> None:
    rng = np.random.default_rng(0)
    X = rng.uniform(0, 4, size=(12, 2))
    P = np.vstack([rng.uniform(0, 4, size=(30, 2)), rng.uniform(7, 9, size=(5, 2))])
    s, l, noise = 1.7, np.array([0.9, 1.4]), 0.05
    post = br.posterior_ld(_model(X, s, tuple(l), noise), P)
    assert (post.anchor >= 0).sum() >= 30 and (post.anchor < 0).sum() >= 5  # both branches
    C = np.asarray(post.covariance(), dtype=float)
    dense = _dense_posterior_cov(X, P, s, l, noise)
    assert np.max(np.abs(C - dense)) < 1e-9 * s**2
    assert np.allclose(np.asarray(post.var, float), np.diag(dense), rtol=0, atol=1e-9 * s**2)

    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel

    kernel = ConstantKernel(s**2, "fixed") * RBF(l, "fixed")
    gpr = GaussianProcessRegressor(kernel, alpha=noise**2, optimizer=None, normalize_y=False)
    gpr.fit(X, np.sin(X).sum(axis=1))
    _, sk = gpr.predict(P, return_cov=True)
    assert np.max(np.abs(C - sk)) < 1e-9 * s**2


def _decimal_posterior_cov(
    X: np.ndarray, P: np.ndarray, s: float, l: np.ndarray, noise_var: float
) -> np.ndarray:
    """R&W eq. 2.24 in 50-digit decimal arithmetic (stdlib), Gauss–Jordan solve: the truth."""
    from decimal import Decimal, localcontext

    with localcontext() as ctx:
        ctx.prec = 50

        def k(a: np.ndarray, b: np.ndarray) -> Decimal:
            r2 = sum(
                ((Decimal(float(a[j])) - Decimal(float(b[j]))) / Decimal(float(l[j]))) ** 2
                for j in range(len(a))
            )
            return Decimal(s) ** 2 * (-r2 / 2).exp()

        N, M = len(X), len(P)
        A = [
            [k(X[i], X[j]) + (Decimal(noise_var) if i == j else 0) for j in range(N)]
            + [k(X[i], P[c]) for c in range(M)]
            for i in range(N)
        ]
        for i in range(N):  # Gauss–Jordan on [K_y | k(X, P)] (SPD: no pivoting needed)
            piv = A[i][i]
            A[i] = [v / piv for v in A[i]]
            for r in range(N):
                if r != i and A[r][i] != 0:
                    f = A[r][i]
                    A[r] = [vr - f * vi for vr, vi in zip(A[r], A[i], strict=True)]
        out = np.empty((M, M))
        for a in range(M):
            for b in range(M):
                c = k(P[a], P[b]) - sum(k(X[q], P[a]) * A[q][N + b] for q in range(N))
                out[a, b] = float(c)
        return out


@pytest.mark.parametrize("ratio", [1e-5, 1e-7])
def test_correlation_at_tiny_noise_matches_50_digit_arithmetic(ratio: float) -> None:
    """Near the data at σ_n/s = 1e-5 … 1e-7 (σ² down to 1e-14 s²) the anchored long-double
    correlation agrees with 50-digit arithmetic to 1e-12; the direct long-double formula
    k − kᵀK_y⁻¹k is off by ~1e-9 (1e-5) … 1e-5 (1e-7) there, above the factor's tolerance."""
    X = np.linspace(0.0, 10.0, 9)[:, None]
    model = _model(X, 1.0, (1.0,), ratio)
    w = br.local_widths(model, X[3:4])[0]
    t = br.cluster_offsets(1, 8)
    P = np.vstack([X[3] + w * t, X[4] + w * t[:3], X[3:4] + 0.3])
    exact = _decimal_posterior_cov(X, P, 1.0, model.lengthscales, model.noise_var)
    sd = np.sqrt(np.diag(exact))
    R_exact = exact / np.outer(sd, sd)
    post = br.posterior_ld(model, P)
    R = np.array([post.correlation_column(i) for i in range(len(P))])
    assert np.max(np.abs(R - R_exact)) < 1e-12
    assert np.max(np.abs(np.asarray(post.var, float) / np.diag(exact) - 1.0)) < 1e-12


def test_correlation_has_unit_diagonal_at_small_noise() -> None:
    X = np.linspace(0.0, 10.0, 9)[:, None]
    model = _model(X, 1.0, (1.0,), 1e-6)
    P = np.vstack([X, X + 1e-6, np.linspace(0, 10, 41)[:, None]])
    post = br.posterior_ld(model, P)
    diag = np.array([post.correlation_column(i)[i] for i in range(len(P))])
    assert np.max(np.abs(diag - 1.0)) < 1e-12
    # σ at a data point is ≈ σ_n (the dip the reference has to resolve)
    sig = np.sqrt(np.asarray(post.var[: len(X)], float))
    assert np.all(sig < 1.01e-6) and np.all(sig > 0.9e-6)


def test_one_more_refinement_step_changes_nothing_at_tiny_noise() -> None:
    """The long-double solve is converged: a second refinement step moves the correlation
    by < 1e-9 at σ_n/s = 1e-6 (where float64 alone has no correct digit in σ²)."""
    X = np.linspace(0.0, 10.0, 9)[:, None]
    model = _model(X, 1.0, (1.0,), 1e-6)
    P = np.vstack([X[3:5] + np.array([[0.0], [2e-6]]), [[4.1], [7.3]]])
    R1 = [br.posterior_ld(model, P, refine=1).correlation_column(i) for i in range(len(P))]
    R3 = [br.posterior_ld(model, P, refine=3).correlation_column(i) for i in range(len(P))]
    assert np.max(np.abs(np.array(R1) - np.array(R3))) < 1e-9


def test_single_point_marginal_is_two_phi_minus_one() -> None:
    """One point of the set (next to a data point at small noise): P(|g| ≤ β) = 2Φ(β) − 1."""
    X = np.linspace(0.0, 10.0, 9)[:, None]
    model = _model(X, 1.0, (1.0,), 1e-5)
    post = br.posterior_ld(model, np.array([[5.0 + 3e-5]]))
    fac = br.pivoted_cholesky(post.correlation_column, 1)
    m = np.sort(br.sample_maxima(fac, 50_000, seed=4))
    ref = br.Reference(m, 1, 1, 0, math.inf, fac.rank, 0.0, 0.0, 0.0, 0.0)
    for beta in (0.5, 1.0, 2.0, 3.0):
        e = ref.estimate(beta)
        exact = 2.0 * scipy.stats.norm.cdf(beta) - 1.0
        assert e.lo <= exact <= e.hi, (beta, e, exact)


def test_stationary_prior_sup_between_rice_bounds() -> None:
    """No data: g is the stationary prior, r(τ) = exp(−τ²/2l²), λ₂ = 1/l². For the one-sided
    sup on [0, L]: P(sup > u) ≤ Q(u) + L√λ₂/(2π)·exp(−u²/2) (Rice: P(g(0) > u) + E[#upcrossings]),
    and at large u this is sharp (the second factorial moment of the upcrossings is of higher
    order), so the reference must not fall below 0.85 of it."""
    L, l = 10.0, 1.0
    model = br.SEModel(np.array([[1e6]]), 1.0, np.array([l]), 1.0)  # one far, useless point
    with threadpool_limits(limits=1, user_api="blas"):
        ref = br.reference(
            model,
            np.array([[0.0, L]]),
            grid=1001,
            cluster_points=0,
            realizations=200_000,
            seed=5,
            absolute=False,
        )
    for u in (3.0, 3.5):
        rice = scipy.stats.norm.sf(u) + L / l / (2 * math.pi) * math.exp(-u * u / 2)
        e = ref.estimate(u)
        lo_exc, hi_exc = 1.0 - e.hi, 1.0 - e.lo  # CP ends of P(max > u)
        assert lo_exc <= rice, (u, lo_exc, rice)
        assert hi_exc >= 0.85 * rice, (u, hi_exc, rice)
        assert lo_exc >= scipy.stats.norm.sf(u)  # at least the one-point probability


@pytest.mark.parametrize("n", [1, 2])
def test_correlation_at_an_isolated_data_point_is_the_local_closed_form(n: int) -> None:
    """One data point x_p, σ_n/s = 1e-7: at x_p + w∘t (w_j = σ₀ l_j/s, σ₀ = σ(x_p)) the field is
    g ≈ (z₀ + z·t)/√(1 + |t|²) with z₀, z iid N(0, 1) (h(x_p) ⟂ ∇h(x_p) exactly for one
    point), so Corr(g(t_a), g(t_b)) = (1 + t_a·t_b)/√((1 + |t_a|²)(1 + |t_b|²)), up to
    O(|v|/l) ≈ 1e-6 — a check of the long-double posterior where s² cancels to 1e-14 s²."""
    l = np.array([1.0, 2.5])[:n]
    xp = np.full((1, n), 0.3)
    model = _model(xp, 1.0, tuple(l), 1e-7)
    sigma0 = float(np.sqrt(br.posterior_ld(model, xp).var[0]))
    t = br.cluster_offsets(n, 16 if n == 1 else 36)
    P = xp + sigma0 * l * t
    post = br.posterior_ld(model, P)
    R = np.array([post.correlation_column(i) for i in range(len(P))])
    q = 1.0 + t @ t.T
    closed = q / np.sqrt(np.outer(np.diag(q), np.diag(q)))
    assert np.max(np.abs(R - closed)) < 1e-5


@pytest.mark.parametrize("n", [1, 2])
def test_maximum_near_an_isolated_data_point_is_chi_n_plus_1(n: int) -> None:
    """sup_t |z₀ + z·t|/√(1 + |t|²) = |(z₀, z)| (Cauchy–Schwarz), so on a box of ±1000 widths
    around an isolated data point P(max |g| > β) ≈ P(χ²_{n+1} > β²) (the issue's ½·P(χ² > β²)
    per sign). The cluster (±8.2 widths) and a coarse grid see it; the grid alone does not."""
    l = np.array([1.0, 2.5])[:n]
    xp = np.zeros((1, n))
    model = _model(xp, 1.0, tuple(l), 1e-7)
    w = 1e-7 * l
    box = np.stack([-1000.0 * w, 1000.0 * w], axis=1)
    beta = 2.0
    chi = float(scipy.stats.chi2.sf(beta**2, n + 1))
    with threadpool_limits(limits=1, user_api="blas"):
        ref = br.reference(model, box, grid=11, realizations=50_000, seed=6)
        grid_only = br.reference(model, box, grid=11, cluster_points=0, realizations=50_000)
    e = ref.estimate(beta)
    lo_exc, hi_exc = 1.0 - e.hi, 1.0 - e.lo
    assert lo_exc <= chi <= hi_exc + 0.003, (lo_exc, chi, hi_exc)
    assert 1.0 - grid_only.estimate(beta).lo < chi - 0.02


def test_clusters_sit_at_the_data_and_inside_the_box() -> None:
    X = np.array([[1.0], [5.0], [10.0 + 2e-5]])  # the last one just outside
    model = _model(X, 1.0, (1.0,), 1e-5)
    box = np.array([[0.0, 10.0]])
    ps = br.point_set(model, box, grid=101, cluster_points=64)
    assert ps.cluster_centres == 3
    assert np.all(ps.points >= 0.0) and np.all(ps.points <= 10.0)
    near5 = np.abs(ps.points[:, 0] - 5.0) < 1e-3
    assert near5.sum() >= 60  # the cluster, not the grid
    assert np.allclose(ps.widths[:, 0], 1e-5 / 0.72, rtol=0.3)  # ≈ (σ_n/s)·l / sd(∂h)


# ------------------------------------------------------------------------------ issue 21


def _issue_case(name: str, ratio: float) -> object:
    return next(c for c in br.issue_cases() if c.name == name and c.noise_ratio == ratio)


def _check_sound(case: object, level: float, realizations: int) -> None:
    """Certified lower end at the reference's β for ``level`` ≤ the reference's CP upper end."""
    from certify.base.errors import BoxBoundError
    from certify.bounds import kacrice

    X, Y, hypers, noise, box = case.build()  # type: ignore[attr-defined]
    model = br.gp_model(X, Y, hypers, noise)
    with threadpool_limits(limits=1, user_api="blas"):
        ref = br.reference(
            br.SEModel.from_posterior(model.outputs[0]),
            box,
            grid=case.grid,  # type: ignore[attr-defined]
            realizations=realizations,
            seed=11,
        )
        beta = ref.quantile(level)
        est = ref.estimate(beta)
        try:
            bb = kacrice.box_bound(model, box, beta - 0.2, n_jobs=1)
        except BoxBoundError:
            return  # a refusal is acceptable
    certified = max(0.0, 1.0 - bb.outputs[0].sup_abs_exceedance(beta))
    assert certified <= est.hi, (
        f"certified {certified:.5f} > reference upper end {est.hi:.5f} "
        f"(p̂ {est.p:.5f}, β {beta:.4f}, {est.S} realizations, rank {ref.rank}, "
        f"{ref.points} points)"
    )


@pytest.mark.parametrize("level", [0.9, 0.99])
def test_issue21_1d_nine_points_noise_1e5(level: float) -> None:
    _check_sound(_issue_case("issue-1d-9pts", 1e-5), level, 40_000)


def test_issue21_1d_nine_points_noise_1e4() -> None:
    _check_sound(_issue_case("issue-1d-9pts", 1e-4), 0.99, 40_000)


@pytest.mark.slow
def test_issue21_2d_lattice_6x6_noise_1e4() -> None:
    _check_sound(_issue_case("issue-2d-lattice6", 1e-4), 0.99, 20_000)
