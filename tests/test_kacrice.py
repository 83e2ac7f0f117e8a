"""The box-valid lower end (issue 10): closed forms, field law, counts, soundness, pipeline."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.integrate
import scipy.stats

from certify.base.errors import ArgumentError, BoxBoundError
from certify.bounds import faces, fieldlaw, kacrice, montecarlo, stats
from certify.bounds import gaussian as gs
from certify.model import kernel
from certify.model.gp import GPModel, GPPosterior, Hyperparameters

RNG = np.random.default_rng(20261215)
PAPER_HYPER = (Hyperparameters(316.0, (2.9, 177.0)), Hyperparameters(25.3, (1.67, 50.5)))


@pytest.fixture(scope="module")
def paper_model(paper_data: tuple[np.ndarray, np.ndarray]) -> GPModel:
    """The case study with the published hyperparameters (s up to 316: strong cancellation)."""
    X, Y = paper_data
    return GPModel(tuple(GPPosterior.condition(X, Y[:, i], PAPER_HYPER[i], 0.01) for i in range(2)))


# --------------------------------------------------------------------------------------------
# Gaussian closed forms against scipy


@pytest.mark.parametrize("trial", range(12))
def test_bvn_cdf_matches_scipy(trial: int) -> None:
    rng = np.random.default_rng(trial)
    a, b = rng.normal(0, 2, 2)
    if trial % 4 == 0:
        a = 0.0  # Owen's formula is singular at h = 0: covered by the offset
    r = rng.uniform(-0.97, 0.97)
    ref = scipy.stats.multivariate_normal(cov=[[1, r], [r, 1]]).cdf([a, b])
    assert gs.bvn_cdf(a, b, r) == pytest.approx(ref, abs=1e-9)


def _bivariate(rng: np.random.Generator) -> tuple[float, float, float, float, float]:
    m1, m2 = rng.normal(-1, 1.5, 2)
    s1, s2 = rng.uniform(0.3, 2, 2)
    return float(m1), float(s1), float(m2), float(s2), float(rng.uniform(-0.9, 0.9))


@pytest.mark.parametrize("trial", range(5))
def test_neg_neg_mean_matches_double_integral(trial: int) -> None:
    m1, s1, m2, s2, r = _bivariate(np.random.default_rng(100 + trial))
    cov = [[s1 * s1, r * s1 * s2], [r * s1 * s2, s2 * s2]]
    d = scipy.stats.multivariate_normal([m1, m2], cov)
    ref, _ = scipy.integrate.dblquad(
        lambda y, x: x * y * d.pdf([x, y]), m1 - 12 * s1, 0, m2 - 12 * s2, 0, epsabs=1e-12
    )
    assert gs.neg_neg_mean(m1, s1, m2, s2, r) == pytest.approx(ref, rel=1e-7, abs=1e-12)


@pytest.mark.parametrize("trial", range(5))
def test_neg_part_times_positive_matches_double_integral(trial: int) -> None:
    m1, s1, m2, s2, r = _bivariate(np.random.default_rng(200 + trial))
    cov = [[s1 * s1, r * s1 * s2], [r * s1 * s2, s2 * s2]]
    d = scipy.stats.multivariate_normal([m1, m2], cov)
    ref, _ = scipy.integrate.dblquad(
        lambda y, x: -x * d.pdf([x, y]), m1 - 12 * s1, 0, 0, m2 + 12 * s2, epsabs=1e-12
    )
    assert gs.neg_part_times_positive(m1, s1, m2, s2, r) == pytest.approx(ref, rel=1e-7, abs=1e-12)


def test_degenerate_correlation_gives_an_upper_bound() -> None:
    # r = 1 exactly: X₂ = X₁ scaled; the exact value is E[(X^-)²]·s2/s1 for equal means
    m, s = -0.7, 1.3
    exact = gs.neg_part_second_moment(m, s)
    assert gs.neg_neg_mean(m, s, m, s, 1.0) >= exact * (1 - 1e-12)
    assert gs.neg_part_times_positive(m, s, 0.0, 1.0, 1.0) >= gs.neg_part_mean(m, s) - 1e-15


def test_orthant_probabilities_match_scipy() -> None:
    R3 = np.array([[1, 0.3, -0.2], [0.3, 1, 0.5], [-0.2, 0.5, 1]])
    mvn = scipy.stats.multivariate_normal(cov=R3, maxpts=2_000_000, abseps=1e-8, releps=0)
    ref3 = mvn.cdf(np.zeros(3), rng=np.random.default_rng(0))  # quasi-Monte-Carlo, ~1e-6
    assert gs.orthant(R3) == pytest.approx(ref3, abs=1e-5)
    R2 = np.array([[1, -0.6], [-0.6, 1]])
    assert gs.orthant(R2) == pytest.approx(
        scipy.stats.multivariate_normal(cov=R2).cdf(np.zeros(2)), abs=1e-9
    )


@pytest.mark.parametrize("m", [0, 1, 2, 3])
def test_normal_tail_moments(m: int) -> None:
    ref, _ = scipy.integrate.quad(lambda t: t**m * gs.phi(t), 2.5, np.inf)
    assert gs.normal_tail_moment(2.5, m) == pytest.approx(ref, rel=1e-10)


# --------------------------------------------------------------------------------------------
# the law of (g, ∇g, ∇²g)


def _small_posterior(n: int, seed: int = 0) -> GPPosterior:
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (8, n))
    hyper = Hyperparameters(1.3, tuple(0.7 + 0.2 * j for j in range(n)))
    return GPPosterior.condition(X, np.sin(X[:, 0]), hyper, 0.1)


def _fd(f, x: np.ndarray, a: tuple[int, ...], h: float) -> float:
    """Central finite difference of order ≤ 2 (multi-index a)."""
    n = len(x)
    axes = [i for i in range(n) for _ in range(a[i])]
    if not axes:
        return f(x)
    e = np.eye(n) * h
    if len(axes) == 1:
        return (f(x + e[axes[0]]) - f(x - e[axes[0]])) / (2 * h)
    i, j = axes
    if i == j:
        return (f(x + e[i]) - 2 * f(x) + f(x - e[i])) / h**2
    return (f(x + e[i] + e[j]) - f(x + e[i] - e[j]) - f(x - e[i] + e[j]) + f(x - e[i] - e[j])) / (
        4 * h * h
    )


@pytest.mark.parametrize("n", [1, 2, 3])
def test_normalized_covariance_matches_finite_differences_of_the_correlation(n: int) -> None:
    """Cov(∂^a g, ∂^b g) = ∂^a_x ∂^b_y ρ(x, y) at y = x, with ρ from GPPosterior.cov."""
    post = _small_posterior(n)
    x0 = np.linspace(0.2, -0.3, n)

    def rho(x: np.ndarray, y: np.ndarray) -> float:
        c = post.cov(np.stack([x, y]), np.stack([x, y]))
        return float(c[0, 1] / np.sqrt(c[0, 0] * c[1, 1]))

    SG, _ = fieldlaw.normalized_covariance(post, x0[None, :])
    orders = fieldlaw.orders(n)
    h = 2e-3
    ref = np.array(
        [
            [_fd(lambda xx, b=b: _fd(lambda yy: rho(xx, yy), x0, b, h), x0, a, h) for b in orders]
            for a in orders
        ]
    )
    assert np.max(np.abs(SG[0] - ref)) <= 2e-3 * np.max(np.abs(ref))


def test_prior_covariance_of_derivatives_is_the_se_formula() -> None:
    s, l1, l2 = 1.7, 0.6, 2.5
    P = kernel.prior_covariance(s, (l1, l2), fieldlaw.orders(2))
    i11, i12, i22 = (fieldlaw.hessian_index(2, *p) for p in ((0, 0), (0, 1), (1, 1)))
    assert float(P[1, 1]) == pytest.approx(s**2 / l1**2)
    assert float(P[i11, i11]) == pytest.approx(3 * s**2 / l1**4)
    assert float(P[i11, i22]) == pytest.approx(s**2 / (l1**2 * l2**2))
    assert float(P[i12, i12]) == pytest.approx(s**2 / (l1**2 * l2**2))
    assert float(P[0, i11]) == pytest.approx(-(s**2) / l1**2)
    assert float(P[1, i11]) == 0.0  # odd total order


def test_unit_variance_identities_hold_on_the_paper_case(paper_model: GPModel) -> None:
    pts = RNG.uniform(-5, 5, (300, 2))
    for post in paper_model.outputs:
        SG, prec = fieldlaw.normalized_covariance(post, pts)
        assert prec == ("extended" if fieldlaw.HAS_EXTENDED else "float64")
        scale = np.sqrt(SG[:, 1, 1] + SG[:, 2, 2])
        assert np.max(np.abs(SG[:, 0, 0] - 1)) < 1e-9
        assert np.max(np.abs(SG[:, 0, 1:3]) / scale[:, None]) < 1e-6
        for j, k in ((0, 0), (0, 1), (1, 1)):  # Cov(g, g_jk) = −Cov(g_j, g_k)
            q = fieldlaw.hessian_index(2, j, k)
            np.testing.assert_allclose(
                SG[:, 0, q], -SG[:, 1 + j, 1 + k], rtol=1e-6, atol=1e-9 * scale.max() ** 2
            )


# --------------------------------------------------------------------------------------------
# counts against closed forms


def _stationary(n: int, lengthscales: tuple[float, ...]) -> GPPosterior:
    """Unit-variance stationary field: one data point so far away that k(x, X) = 0 exactly."""
    return GPPosterior.condition(
        np.full((1, n), 1e4), np.zeros(1), Hyperparameters(1.0, lengthscales), 0.1
    )


@pytest.mark.parametrize("u", [2.0, 3.0, 4.0, 5.0])
def test_one_dimensional_count_equals_the_cramer_leadbetter_formula(u: float) -> None:
    """E[# local maxima above u] of a stationary process (Cramér & Leadbetter 1967, §13.2):
    per unit length √λ₂ φ(u) Φ(uλ₂/s)/√(2π) + √(λ₄/λ₂) Q(u√λ₄/s)/(2π), s² = λ₄ − λ₂²;
    the end points add 2·½·Q(u)."""
    l, L = 0.7, 5.0
    bound = kacrice.exceedance_bound(_stationary(1, (l,)), np.array([[0.0, L]]), 2.0)
    a, b = 1 / l**2, 3 / l**4
    s = np.sqrt(b - a * a)
    exact = L * (
        np.sqrt(a) * gs.phi(u) * gs.Phi(u * a / s) / np.sqrt(2 * np.pi)
        + np.sqrt(b / a) * gs.Q(u * np.sqrt(b) / s) / (2 * np.pi)
    ) + gs.Q(u)
    got = bound.exceedance(u)
    assert exact <= got <= exact * (1 + 1e-4)


@pytest.mark.parametrize("u", [4.0, 5.0])
def test_two_dimensional_count_against_the_expected_euler_characteristic(u: float) -> None:
    """Stationary field on a rectangle: E χ(A_u) = Q(u) + (a/l₁ + b/l₂) e^{−u²/2}/(2π)
    + (ab/(l₁l₂)) u e^{−u²/2}/(2π)^{3/2} (Adler & Taylor 2007, Thm 12.4.2). At high u almost
    every excursion set is one component with one maximum, so E[# maxima] ≈ E χ from above;
    our count may exceed it only by Hadamard's and the boundary's slack."""
    l1, l2, a, b = 0.8, 1.5, 4.0, 3.0
    box = np.array([[0.0, a], [0.0, b]])
    bound = kacrice.exceedance_bound(_stationary(2, (l1, l2)), box, 3.5)
    e = np.exp(-(u**2) / 2)
    chi = (
        gs.Q(u)
        + (a / l1 + b / l2) * e / (2 * np.pi)
        + a * b / (l1 * l2) * u * e / (2 * np.pi) ** 1.5
    )
    ratio = bound.exceedance(u) / chi
    assert 1.0 <= ratio <= 1.12


def test_h_is_convex_and_non_decreasing_in_t(paper_model: GPModel) -> None:
    """The chord bound of the t-integral rests on this (docs/box_bound.md §5)."""
    box = np.array([[-5.0, 5.0], [-5.0, 5.0]])
    t = np.linspace(0.0, 8.0, 81)
    for st in faces.strata(2):
        x, _ = faces.face_rule(box, st, 4, 2)
        SG, _ = fieldlaw.normalized_covariance(paper_model.outputs[1], x)
        h = faces.h_values(faces.stratum_law(SG, st, 2), t)
        scale = np.abs(h).max(axis=1, keepdims=True) + 1e-300
        assert np.all(np.diff(h, axis=1) >= -1e-12 * scale)
        assert np.all(np.diff(h, 2, axis=1) >= -1e-9 * scale)


def test_chord_integral_is_an_upper_bound_and_tight() -> None:
    t = faces.t_grid(1.0)
    h = t**2 + 0.5 * t  # convex, non-decreasing for t ≥ 0
    tail = np.array([0.0, 0.5, 1.0])
    for u in (1.0, 1.37, 3.3, 7.9, 9.5):
        exact, _ = scipy.integrate.quad(
            lambda s: (s**2 + 0.5 * s) * gs.phi(s), u, np.inf, epsabs=0, epsrel=1e-13
        )
        got = faces.chord_integral(t, h, u, tail)
        assert exact * (1 - 1e-12) <= got <= exact * 1.01


def test_three_variable_strata_agree_with_more_inner_nodes() -> None:
    post = _small_posterior(3, seed=3)
    box = np.array([[-1.0, 1.0]] * 3)
    t = np.array([2.0, 3.0, 4.0])
    for st in faces.strata(3):
        if st.dimension + len(st.fixed) < 3 or st.dimension == 0:
            continue
        x, _ = faces.face_rule(box, st, 2, 1)
        SG, _ = fieldlaw.normalized_covariance(post, x)
        law = faces.stratum_law(SG, st, 3)
        # the 96-node value without the allowance stands in for the exact one
        exact = faces.h_values(law, t, inner_nodes=96) / (1 + faces.INNER_ALLOWANCE)
        got = faces.h_values(law, t)
        assert np.all(got >= exact)
        assert np.all(got <= exact * (1 + 2 * faces.INNER_ALLOWANCE))


# --------------------------------------------------------------------------------------------
# soundness against a fine grid


@pytest.mark.parametrize("n", [1, 2])
def test_box_lower_end_is_below_a_fine_grid_probability(n: int) -> None:
    """P(E_box) ≤ P(E_fine grid): the box lower end must not exceed the fine grid's upper
    confidence end (dense exact sampling, 99.99 %)."""
    post = _small_posterior(n, seed=5)
    model = GPModel((post,))
    box = np.array([[-1.2, 1.2]] * n)
    fine = {1: [801], 2: [61, 61]}[n]
    S = 20_000
    T = montecarlo.sample_sup_statistics_dense(model, box, fine, S, seed=7)
    bb = kacrice.box_bound(model, box, 1.5)
    for q in (0.9, 0.99):
        beta = float(np.quantile(T[:, 0], q))
        k = int(np.sum(T[:, 0] <= beta))
        upper = stats.clopper_pearson(k, S, 0.9999).hi
        low = bb.lower([beta])
        assert low <= upper
        assert low >= q - 0.15  # and not vacuous


def test_a_flat_direction_reduces_to_the_one_dimensional_count() -> None:
    """l₂ → ∞: g is constant along x₂, sup over the box = sup over x₁, and the count tends to
    the 1-D count (interior ∝ √Λ₂₂ → 0; the two x₁-edges each carry half)."""
    flat = kacrice.exceedance_bound(
        _stationary(2, (0.7, 1e9)), np.array([[0.0, 5.0], [0.0, 1.0]]), 2.0
    )
    line = kacrice.exceedance_bound(_stationary(1, (0.7,)), np.array([[0.0, 5.0]]), 2.0)
    for u in (2.5, 4.0):
        assert flat.exceedance(u) == pytest.approx(line.exceedance(u), rel=1e-4)


def test_degenerate_gradient_is_refused() -> None:
    SG = np.zeros((1, 6, 6))
    SG[0, 0, 0] = SG[0, 1, 1] = 1.0  # Var ∂₂g = 0
    with pytest.raises(BoxBoundError, match="domain = 'grid'"):
        faces.stratum_law(SG, faces.strata(2)[0], 2)


def test_the_spec_refuses_exactly_what_the_bound_cannot_do() -> None:
    from certify.statement.spec_problem import BOX_MAX_DIMENSION

    assert BOX_MAX_DIMENSION == kacrice.MAX_DIMENSION
    with pytest.raises(ArgumentError, match="1 to 3 dimensions"):
        kacrice.exceedance_bound(_stationary(4, (1.0,) * 4), np.array([[0.0, 1.0]] * 4), 3.0)


def test_strata_cover_every_face_once() -> None:
    assert [s.describe() for s in faces.strata(2)].count("edge") == 4
    assert [s.describe() for s in faces.strata(3)].count("face") == 6
    for n in (1, 2, 3):
        st = faces.strata(n)
        assert len(st) == 3**n
        assert sum(s.dimension == n for s in st) == 1
        assert sum(s.dimension == 0 for s in st) == 2**n
