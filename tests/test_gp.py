"""GP learning: LML gradient, optimum, restarts, and agreement with scikit-learn."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel

from certify.base.errors import ModelError
from certify.model import gp
from certify.model.gp import GPPosterior, Hyperparameters, fit_model_with_reports
from certify.statement.certificate import gp_model, model_section


@pytest.mark.parametrize(
    "theta", [[0.0, 0.0, 0.0], [1.5, 0.3, 2.0], [-0.5, 1.0, -0.2], [3.0, 1.1, 4.0]]
)
def test_lml_gradient_matches_finite_differences(paper_data, theta):
    X, Y = paper_data
    theta = np.array(theta)
    _, grad = gp.log_marginal_likelihood(theta, X, Y[:, 0], 0.05)
    h = 1e-6
    fd = np.array(
        [
            (
                gp.log_marginal_likelihood(theta + h * e, X, Y[:, 0], 0.05)[0]
                - gp.log_marginal_likelihood(theta - h * e, X, Y[:, 0], 0.05)[0]
            )
            / (2 * h)
            for e in np.eye(3)
        ]
    )
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(fd).max()))


def test_lml_equals_sklearn(paper_data):
    X, Y = paper_data
    h = Hyperparameters(2.0, (1.5, 3.0))
    lml, _ = gp.log_marginal_likelihood(h.theta, X, Y[:, 1], 0.1)
    ref = GaussianProcessRegressor(
        ConstantKernel(4.0, "fixed") * RBF([1.5, 3.0], "fixed"), alpha=0.01, optimizer=None
    ).fit(X, Y[:, 1])
    assert lml == pytest.approx(ref.log_marginal_likelihood_value_, rel=1e-10)


def test_fitted_theta_is_local_optimum(paper_data):
    X, Y = paper_data
    _, reports = fit_model_with_reports(X, Y, 0.01, restarts=2, seed=0)
    for i, r in enumerate(reports):
        lml, grad = gp.log_marginal_likelihood(r.hyper.theta, X, Y[:, i], 0.01)
        assert lml == pytest.approx(r.log_marginal_likelihood, rel=1e-9)
        free = ~np.array(r.at_bound)
        assert np.all(np.abs(grad[free]) < 1e-2 * max(1.0, abs(lml))), (grad, r.at_bound)


def test_more_restarts_never_worse(paper_data):
    X, Y = paper_data
    lmls = [
        [r.log_marginal_likelihood for r in fit_model_with_reports(X, Y, 0.01, restarts=k)[1]]
        for k in (0, 2, 5)
    ]
    for a, b in itertools.pairwise(lmls):
        assert all(bi >= ai - 1e-9 for ai, bi in zip(a, b, strict=True))


def test_posterior_equals_sklearn(paper_data):
    X, Y = paper_data
    rng = np.random.default_rng(1)
    Xs = rng.uniform(-5, 5, (500, 2))
    for h, noise in [
        (Hyperparameters(3.0, (2.0, 4.0)), 0.01),
        (Hyperparameters(1.2, (1.0, 7.0)), 0.1),
    ]:
        post = GPPosterior.condition(X, Y[:, 0], h, noise)
        ref = GaussianProcessRegressor(
            ConstantKernel(h.signal_std**2, "fixed") * RBF(list(h.lengthscales), "fixed"),
            alpha=noise**2,
            optimizer=None,
        ).fit(X, Y[:, 0])
        mu_ref, sd_ref = ref.predict(Xs, return_std=True)
        mu, sd = post.mean_std(Xs)
        np.testing.assert_allclose(mu, mu_ref, rtol=1e-8, atol=1e-8 * np.abs(mu_ref).max())
        np.testing.assert_allclose(sd, sd_ref, rtol=1e-7, atol=1e-8 * sd_ref.max())
        np.testing.assert_allclose(post.mean(Xs), mu, rtol=1e-9, atol=1e-10 * np.abs(mu).max())
        np.testing.assert_allclose(post.std(Xs), sd, rtol=1e-9)
        # posterior covariance agrees with sklearn's return_cov on a few points
        _, C_ref = ref.predict(Xs[:20], return_cov=True)
        np.testing.assert_allclose(post.cov(Xs[:20], Xs[:20]), C_ref, atol=1e-8 * h.signal_std**2)


def test_batched_evaluation_independent_of_block(monkeypatch, paper_data):
    X, Y = paper_data
    post = GPPosterior.condition(X, Y[:, 0], Hyperparameters(3.0, (2.0, 4.0)), 0.01)
    Xs = np.random.default_rng(2).uniform(-5, 5, (1000, 2))
    full = post.mean_std(Xs)
    monkeypatch.setattr(gp, "BLOCK", 64)
    shapes = []
    real = gp.se_ard
    monkeypatch.setattr(
        gp, "se_ard", lambda A, B, h: shapes.append((len(A), len(B))) or real(A, B, h)
    )
    blocked = post.mean_std(Xs)
    np.testing.assert_allclose(blocked[0], full[0], rtol=1e-12)
    np.testing.assert_allclose(blocked[1], full[1], rtol=1e-12)
    assert max(a * b for a, b in shapes) <= 64 * len(X)


def test_model_round_trip_is_exact(paper_data):
    X, Y = paper_data
    m, _ = fit_model_with_reports(
        X, Y, 0.01, [Hyperparameters(316.0, (2.9, 177.0)), Hyperparameters(25.3, (1.67, 50.5))]
    )
    m2 = gp_model(model_section(m).to_json())
    Xs = np.random.default_rng(3).uniform(-5, 5, (200, 2))
    for a, b in zip(m.mean_std(Xs), m2.mean_std(Xs), strict=True):
        np.testing.assert_array_equal(a, b)


def test_cholesky_jitter_is_recorded_and_failure_is_actionable():
    A = np.array([[1.0, 1.0], [1.0, 1.0]])  # singular PSD: needs jitter
    L, jitter = gp.cholesky_with_jitter(A, 1.0)
    assert jitter > 0
    np.testing.assert_allclose(L @ L.T, A + jitter * np.eye(2), atol=1e-12)
    with pytest.raises(ModelError, match="noise_std"):
        gp.cholesky_with_jitter(-np.eye(2), 1.0)


def test_fixed_hyperparameters_are_used_as_given(paper_data):
    X, Y = paper_data
    hs = [Hyperparameters(316.0, (2.9, 177.0)), Hyperparameters(25.3, (1.67, 50.5))]
    m, reports = fit_model_with_reports(X, Y, 0.01, hs)
    assert [o.hyper for o in m.outputs] == hs
    assert not any(r.fitted for r in reports)


def test_first_step_does_not_jump_to_a_corner_of_the_bounds():
    """On a 7×7 grid of the case study the LML gradient at the data-driven start is in the
    hundreds; unscaled, L-BFGS-B's first step lands on the bounds (l = 0.01, LML −152). The
    fit from that single start must beat the paper's published θ on the same data."""
    from certify.control.systems import paper_f

    g = np.linspace(-5, 5, 7)
    X = np.array([[a, b] for a in g for b in g])
    Y = paper_f(X) + 0.01 * np.random.default_rng(0).standard_normal(X.shape)
    published = [Hyperparameters(316.0, (2.9, 177.0)), Hyperparameters(25.3, (1.67, 50.5))]
    _, reports = fit_model_with_reports(X, Y, 0.01, restarts=0, box_width=np.array([10.0, 10.0]))
    for i, (r, h) in enumerate(zip(reports, published, strict=True)):
        assert not any(r.at_bound)
        assert r.log_marginal_likelihood > gp.log_marginal_likelihood(h.theta, X, Y[:, i], 0.01)[0]


def test_reused_pair_differences_give_the_same_lml(paper_data):
    X, Y = paper_data
    theta = np.array([1.0, 0.5, 1.5])
    a = gp.log_marginal_likelihood(theta, X, Y[:, 0], 0.01)
    b = gp.log_marginal_likelihood(theta, X, Y[:, 0], 0.01, gp.squared_differences(X))
    assert a[0] == pytest.approx(b[0], rel=1e-13)
    np.testing.assert_allclose(a[1], b[1], rtol=1e-11)


@pytest.mark.slow
def test_a_large_fit_starts_coarse_and_reaches_the_direct_optimum(monkeypatch):
    """Above COARSE_FIT_ROWS rows every start is optimised on a random subset first and only
    the best optimum is polished on all rows: the fit converges at the direct fit's optimum
    (its LML on all rows, checked with scikit-learn, within 0.05 of the direct one, gradient
    ≈ 0) with far fewer evaluations on all rows."""
    from certify.control.systems import get_system

    paper = get_system("paper")
    X, Y = paper.generate_dataset(560, seed=4)
    y = Y[:, 1]
    width = np.ptp(np.asarray(paper.state, dtype=float), axis=1)
    full_rows: list[int] = []
    lml_of = gp.log_marginal_likelihood

    def counting(theta, X_, *args, **kwargs):
        if len(X_) == len(X):
            full_rows.append(1)
        return lml_of(theta, X_, *args, **kwargs)

    monkeypatch.setattr(gp, "log_marginal_likelihood", counting)
    coarse = gp.fit_hyperparameters(X, y, None, restarts=2, seed=1, box_width=width)
    coarse_evals = len(full_rows)
    monkeypatch.setattr(gp, "COARSE_FIT_ROWS", 10**9)
    full_rows.clear()
    direct = gp.fit_hyperparameters(X, y, None, restarts=2, seed=1, box_width=width)
    gap = direct.log_marginal_likelihood - coarse.log_marginal_likelihood
    print(
        f"evaluations on all rows: coarse-to-fine {coarse_evals}, direct {len(full_rows)}; "
        f"LML direct - coarse-to-fine {gap:.3f}"
    )
    assert coarse.coarse_points == 250 and direct.coarse_points is None
    assert coarse.log_marginal_likelihood >= direct.log_marginal_likelihood - 0.05
    assert coarse.converged, coarse.message
    assert coarse_evals < 0.6 * len(full_rows), (coarse_evals, len(full_rows))
    theta = np.append(coarse.hyper.theta, np.log(coarse.noise_std / coarse.hyper.signal_std))
    lml, grad = lml_of(theta, X, y, None)
    free = ~np.array(coarse.at_bound)
    assert np.all(np.abs(grad[free]) < 1e-2 * max(1.0, abs(lml))), grad
    s, ls = coarse.hyper.signal_std, list(coarse.hyper.lengthscales)
    ref = GaussianProcessRegressor(
        ConstantKernel(s**2, "fixed") * RBF(ls, "fixed"),
        alpha=coarse.noise_std**2,
        optimizer=None,
    ).fit(X, y)
    assert coarse.log_marginal_likelihood == pytest.approx(
        ref.log_marginal_likelihood_value_, rel=1e-8
    )
