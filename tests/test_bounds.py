"""σ̄ over the box against brute force, and Lemmas 4–5 against a hand computation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from certify.bounds.rkhs import (
    deterministic_bound,
    estimate_lipschitz,
    kernel_derivative_sup,
    sigma_bar,
)
from certify.model.gp import GPPosterior, Hyperparameters, fit_model
from certify.model.grid import grid_points
from certify.statement.certificate import deterministic_section

PAPER_BOX = np.array([[-5.0, 5.0], [-5.0, 5.0]])


@pytest.mark.parametrize(
    "hyper", [Hyperparameters(316.0, (2.9, 177.0)), Hyperparameters(2.0, (0.8, 1.3))]
)
def test_sigma_bar_matches_dense_search(paper_data, hyper):
    X, Y = paper_data
    post = GPPosterior.condition(X, Y[:, 0], hyper, 0.01)
    sb = sigma_bar(post, PAPER_BOX)
    fine = grid_points(PAPER_BOX, (601, 601))
    v = post.var(fine)
    assert sb.value >= math.sqrt(v.max()) - 1e-12
    # brute force: refine a dense window around the best fine-grid point
    c = fine[np.argmax(v)]
    h = 10.0 / 600
    lo = np.maximum(c - h, PAPER_BOX[:, 0])
    hi = np.minimum(c + h, PAPER_BOX[:, 1])
    dense = grid_points(np.stack([lo, hi], axis=1), (401, 401))
    brute = math.sqrt(post.var(dense).max())
    assert sb.value == pytest.approx(max(brute, math.sqrt(v.max())), rel=1e-6)
    # same point, evaluated alone: agrees to the conditioning of K (s = 316 loses ~8 digits)
    assert post.std(np.array([sb.argmax]))[0] == pytest.approx(sb.value, rel=1e-6)
    assert np.all(np.array(sb.argmax) >= PAPER_BOX[:, 0]) and np.all(
        np.array(sb.argmax) <= PAPER_BOX[:, 1]
    )


def test_sigma_bar_interior_maximum():
    # data on a ring: the variance peaks at the centre, away from any corner or grid point
    t = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    X = np.stack([np.cos(t), np.sin(t)], axis=1) * 2.0 + 0.123
    post = GPPosterior.condition(X, np.sin(t), Hyperparameters(1.0, (0.9, 0.9)), 0.01)
    box = np.array([[-1.0, 1.3], [-0.9, 1.2]])
    sb = sigma_bar(post, box, scan_points=100)  # coarse scan: the polish must do the work
    dense = grid_points(box, (801, 801))
    assert sb.value >= math.sqrt(post.var(dense).max()) - 1e-9


def test_beta_tilde_hand_computation():
    rng = np.random.default_rng(5)
    X = rng.uniform(-1, 1, (6, 2))
    y = np.sin(3 * X[:, 0]) + X[:, 1]
    hyper = Hyperparameters(1.7, (0.6, 1.1))
    noise, L = 0.05, 40.0
    model = fit_model(X, y[:, None], noise, [hyper])
    sbar = (0.3,)
    det = deterministic_bound(model, sbar, (L,))
    # by hand (docs/method.md §3): ‖∂k/∂x‖∞ = s² e^{-1/2} / min l; B = L / sqrt(2‖∂k‖); Lemma 5
    K = np.array(
        [
            [
                hyper.signal_std**2 * np.exp(-0.5 * np.sum(((a - b) / hyper.lengthscales) ** 2))
                for b in X
            ]
            for a in X
        ]
    )
    dk = 1.7**2 * np.exp(-0.5) / 0.6
    B = L / np.sqrt(2 * dk)
    quad = y @ np.linalg.inv(K + noise**2 * np.eye(6)) @ y
    beta_tilde = np.sqrt(B**2 - quad + 6)
    assert kernel_derivative_sup(model.outputs[0]) == pytest.approx(dk, rel=1e-14)
    assert det.rkhs_norm_bound[0] == pytest.approx(B, rel=1e-12)
    assert det.beta_tilde[0] == pytest.approx(beta_tilde, rel=1e-10)
    assert det.beta_tilde_sigma_bar[0] == pytest.approx(beta_tilde * 0.3, rel=1e-10)
    assert det.lipschitz_source == "given" and det.error is None


def test_kernel_derivative_sup_is_the_sup():
    h = Hyperparameters(1.3, (0.7, 2.0))
    post = GPPosterior.condition(np.zeros((1, 2)), np.zeros(1), h, 0.1)
    r = np.linspace(-5, 5, 200001)
    dk = np.abs(h.signal_std**2 * np.exp(-0.5 * (r / 0.7) ** 2) * r / 0.7**2)
    assert kernel_derivative_sup(post) == pytest.approx(dk.max(), rel=1e-8)


def test_radicand_not_positive_is_an_error_string(paper_data):
    X, Y = paper_data
    model = fit_model(X, Y, 0.01, [Hyperparameters(1.0, (1.0, 1.0))] * 2)
    det = deterministic_bound(model, (0.1, 0.1), (1e-6, 1e-6))
    assert det.beta_tilde is None
    assert "radicand" in det.error and "rkhs.lipschitz" in det.error
    d = deterministic_section(det).to_json()
    assert "error" in d and "beta_tilde" not in d
    assert all(r <= 0 for r in det.radicand)


def test_lipschitz_estimate_matches_loops(paper_data):
    X, Y = paper_data
    best = 0.0
    for a in range(len(X)):
        for b in range(a + 1, len(X)):
            d = np.max(np.abs(X[a] - X[b]))
            best = max(best, max(abs(Y[a, 0] - Y[b, 0]) - 0.04, 0) / np.sqrt(d))
    assert estimate_lipschitz(X, Y[:, 0], 0.01) == pytest.approx(best, rel=1e-12)
    both = estimate_lipschitz(X, Y, 0.01, block=7)  # all outputs at once, any block size
    assert both[0] == pytest.approx(best, rel=1e-12)
    assert both[1] == pytest.approx(estimate_lipschitz(X, Y[:, 1], 0.01), rel=1e-12)
    model = fit_model(X, Y, 0.01, [Hyperparameters(316.0, (2.9, 177.0))] * 2)
    det = deterministic_bound(model, (0.1, 0.1), None)
    assert (
        det.lipschitz_source == "estimated"
        and "estimate" in deterministic_section(det).to_json()["lipschitz_method"]
    )
