"""The box bound's low-rank law at large N (issue 26, certify/bounds/weightspace.py, §8 of
docs/box_bound.md).

Against the exact long-double law of ``certify.bounds.fieldlaw`` (an independent dense computation):
the sandwich S ≼ Cov(G̃) ≼ (1 + ε) S that the inflation rests on holds at every node,
near data points included, with the rounding level η; the inflated bound covers the exact
one and stays close to it; the choice of the path and the long-double products.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from certify.base.errors import ArgumentError
from certify.bounds import faces, fieldlaw, kacrice, weightspace
from certify.bounds.splitdot import ld_matmul
from certify.model import gp

LD = np.longdouble


def _post(X: np.ndarray, y: np.ndarray, s: float, l: tuple[float, ...], noise: float):
    return gp.GPPosterior.condition(X, y, gp.Hyperparameters(s, l), noise)


def _plant_2d(N: int, noise: float, seed: int = 0):
    """Noisy rows of a smooth 2-D function on [-5, 5]², the paper's anisotropy (l₂ ≫ l₁)."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-5, 5, (N, 2))
    y = 40 * np.sin(X[:, 0]) + 5 * X[:, 1] + noise * rng.standard_normal(N)
    return _post(X, y, 50.0, (2.5, 40.0), noise), np.array([[-5.0, 5.0], [-5.0, 5.0]])


def _plant_1d(N: int, noise: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    X = np.sort(rng.uniform(0, 10, N))[:, None]
    y = np.sin(X[:, 0]) + noise * rng.standard_normal(N)
    return _post(X, y, 1.0, (1.5,), noise), np.array([[0.0, 10.0]])


def _nodes(post, box, rng, far: int = 150, near: int = 80) -> np.ndarray:
    """Random nodes of the box and nodes within 1e-6..1e-2 lengthscales of data points."""
    n = box.shape[0]
    X = np.asarray(post.X)
    idx = rng.choice(len(X), near, replace=False)
    step = np.asarray(post.hyper.lengthscales) * 10 ** rng.uniform(-6, -2, (near, 1))
    close = X[idx] + step * rng.choice([-1, 1], (near, n))
    pts = np.concatenate([rng.uniform(box[:, 0], box[:, 1], (far, n)), close, X[idx[:20]]])
    return np.clip(pts, box[:, 0], box[:, 1])


def _measured(prior, post, pts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eigenvalues of S⁻¹ A_low C_exact A_lowᵀ at each node (the exact law normalized by σ_low)
    and the law's ε: the sandwich says they lie in [1 − η, 1 + η + ε]."""
    import scipy.linalg

    lr = weightspace.law(prior, post, pts)
    Phi = np.asarray(weightspace.features(prior, post, pts), dtype=float)
    P, m, r = Phi.shape
    Y = scipy.linalg.solve_triangular(prior.La, Phi.reshape(P * m, r).T, lower=True)
    Y3 = Y.T.reshape(P, m, r)
    C_low = prior.nu * np.einsum("pir,pjr->pij", Y3, Y3)
    A = fieldlaw.normalization(np.asarray(C_low, dtype=LD), pts.shape[1])
    C_exact = fieldlaw.posterior_law(post, pts, "extended").SJ
    G = np.asarray(np.einsum("pik,pkl,pjl->pij", A, C_exact, A), dtype=float)
    Li = np.linalg.inv(np.linalg.cholesky(lr.SG))
    M = Li @ G @ np.swapaxes(Li, 1, 2)
    ev = np.linalg.eigvalsh(0.5 * (M + np.swapaxes(M, 1, 2)))
    return ev[:, 0], ev[:, -1], lr.inflation


@pytest.mark.parametrize(
    "case",
    [("2d", 600, 0.01), ("2d", 600, 0.3), ("1d", 400, 1e-3), ("1d", 400, 1e-2)],
    ids=lambda c: f"{c[0]}-N{c[1]}-noise{c[2]}",
)
def test_the_sandwich_holds_against_the_exact_law(case) -> None:
    kind, N, noise = case
    post, box = (_plant_2d if kind == "2d" else _plant_1d)(N, noise)
    prior = weightspace.build(post, box)
    assert prior is not None and prior.rank <= weightspace.RANK_RATIO * N
    pts = _nodes(post, box, np.random.default_rng(1))
    lo, hi, eps = _measured(prior, post, pts)
    eta = weightspace.LOW_RANK_ROUNDING
    assert np.all(np.isfinite(eps)) and np.all(eps > 0)
    assert np.all(lo >= 1 - eta), float(lo.min())
    assert np.all(hi <= 1 + eta + eps), float(np.max(hi - 1 - eps))
    # and η is not vacuous: the measured rounding stays well inside it
    assert float(np.max(np.abs(lo - 1))) < 0.5 * eta


def test_the_inflated_low_rank_bound_covers_the_exact_bound_and_stays_close() -> None:
    """The same mesh, the exact law against the low-rank one with its κ: above at every level,
    by little (κ − 1 ~ 1e-5 here)."""
    post, box = _plant_2d(500, 0.05)
    exact = kacrice.exceedance_bound(post, box, 2.5, precision="extended")
    low = kacrice.exceedance_bound(post, box, 2.5, precision="low_rank")
    assert low.precision_nodes().get("low_rank", 0) > 0.9 * low.nodes
    assert 0 < low.inflation <= weightspace.NODE_INFLATION_MAX
    assert low.rigour["low_rank_rounding"] == "estimate" and low.rigour["overall"] == "estimate"
    for u in (3.0, 3.5, 4.0, 4.5):
        e, lr = exact.exceedance(u), low.exceedance(u)
        assert lr >= e * (1 - 1e-6), (u, lr, e)
        assert lr <= e * 1.01, (u, lr, e)
    s = low.summary(4.0)
    assert s.low_rank is not None and s.low_rank.rank > 0 and s.low_rank.kappa > 1


def test_the_path_is_chosen_by_rank_against_the_data() -> None:
    """Low rank where the rank is ≤ RANK_RATIO·N; the exact law for few points (the demo's
    size), and an explicit request that cannot be met is refused."""
    post, box = _plant_2d(40, 0.05)
    assert weightspace.build(post, box) is None
    eb = kacrice.exceedance_bound(post, box, 3.0, cells={1: 16, 2: 8})
    assert "low_rank" not in eb.precision_nodes() and eb.inflation == 0.0
    assert eb.low_rank is None and "low_rank_rounding" not in eb.rigour
    with pytest.raises(ArgumentError, match="low_rank"):
        kacrice.exceedance_bound(post, box, 3.0, precision="low_rank")


def test_kappa_of_an_exact_bound_is_one_and_its_value_unchanged() -> None:
    post, box = _plant_1d(30, 0.05)
    eb = kacrice.exceedance_bound(post, box, 3.0, precision="extended")
    assert eb.kappa() == 1.0
    h = eb.h + eb.allowance
    assert eb.exceedance(3.7) == faces.chord_integral(eb.t, h, 3.7, eb.tail)


def test_long_double_right_operand_is_multiplied_to_long_double_accuracy() -> None:
    """ld_matmul with a long-double x (the features' products) against exact rationals."""
    rng = np.random.default_rng(3)
    A = (rng.standard_normal((12, 40)) * 10.0 ** rng.uniform(-9, 0, (12, 40))).astype(LD)
    A += LD(1e-19) * rng.standard_normal((12, 40)).astype(LD)
    x = rng.standard_normal((40, 5)).astype(LD) / LD(3)
    got = ld_matmul(A, x)
    for i in range(12):
        for j in range(5):
            exact = sum(
                Fraction(*a.as_integer_ratio()) * Fraction(*b.as_integer_ratio())
                for a, b in zip(A[i], x[:, j], strict=True)
            )
            scale = float(np.sum(np.abs(A[i]) * np.abs(x[:, j])))
            err = abs(Fraction(*got[i, j].as_integer_ratio()) - exact)
            assert float(err) <= 40 * 2.0**-64 * scale


@pytest.mark.parametrize("tolerance", [1e-12, 1e-9])
def test_the_inflation_covers_a_coarse_factor(monkeypatch, tolerance: float) -> None:
    """A factor stopped early (residual up to 1e-12..1e-9 s², far above the default 1e-18):
    the low-rank law is then visibly off the exact one, and ε still covers it, without being
    vacuous (the deviation reaches a fair share of ε somewhere)."""
    monkeypatch.setattr(weightspace, "PRIOR_TOLERANCE", tolerance)
    post, box = _plant_2d(600, 0.3)
    prior = weightspace.build(post, box)
    assert prior is not None and prior.prior_residual > 1e-3 * tolerance
    lo, hi, eps = _measured(prior, post, _nodes(post, box, np.random.default_rng(2)))
    eta = weightspace.LOW_RANK_ROUNDING
    assert np.all(lo >= 1 - eta)
    assert np.all(hi <= 1 + eta + eps), float(np.max(hi - 1 - eps))
    assert float(np.max(hi - 1)) > 10 * eta  # the truncation shows ...
    assert float(np.max((hi - 1) / eps)) > 1e-3  # ... and ε is of its order, not vacuous


def test_the_sandwich_holds_in_three_dimensions() -> None:
    """n = 3 (m = 10 orders): 2400 points in [0, 4]³ with long lengthscales (rank ≈ 270)."""
    rng = np.random.default_rng(0)
    X = rng.uniform(0, 4, (2400, 3))
    y = np.sin(X).sum(axis=1) + 0.05 * rng.standard_normal(2400)
    post = _post(X, y, 1.0, (5.0, 6.0, 8.0), 0.05)
    box = np.array([[0.0, 4.0]] * 3)
    prior = weightspace.build(post, box)
    assert prior is not None and prior.rank <= weightspace.RANK_RATIO * 2400
    lo, hi, eps = _measured(prior, post, _nodes(post, box, np.random.default_rng(1), 100, 50))
    eta = weightspace.LOW_RANK_ROUNDING
    assert np.all(lo >= 1 - eta) and np.all(hi <= 1 + eta + eps)
