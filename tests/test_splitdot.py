"""The long-double-accurate product from exact float64 GEMMs (certify.bounds.splitdot)."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from certify.bounds import fieldlaw, splitdot
from certify.model.gp import FitReport, Hyperparameters, condition_outputs

LD = np.longdouble
HAS_EXTENDED = bool(np.finfo(LD).eps < np.finfo(np.float64).eps)
needs_ld = pytest.mark.skipif(not HAS_EXTENDED, reason="long double is float64 here")


def _operands(N: int, R: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A kernel matrix in long double and an x with a wide dynamic range per column."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-5, 5, (N, 2)).astype(LD)
    D = X[:, None, :] - X[None, :, :]
    A = LD(9) * np.exp(-0.5 * np.sum(D * D, axis=-1) / LD(2.3)) + LD(1e-4) * np.eye(N, dtype=LD)
    x = rng.standard_normal((N, R)) * np.exp(rng.uniform(-30, 5, (N, 1)))
    return A, x


def _exact(A: np.ndarray, x: np.ndarray) -> list[list[Fraction]]:
    Af = [[Fraction(*a.as_integer_ratio()) for a in row] for row in A]
    xf = [[Fraction(float(v)) for v in row] for row in x]
    return [
        [sum((Af[i][k] * xf[k][j] for k in range(len(xf))), Fraction(0)) for j in range(len(xf[0]))]
        for i in range(len(Af))
    ]


@needs_ld
def test_within_the_long_double_dot_bound_of_the_exact_product() -> None:
    A, x = _operands(40, 3, 0)
    got = splitdot.ld_matmul(A, x)
    exact = _exact(A, x)
    scale = np.abs(A) @ np.abs(x).astype(LD)
    u = float(np.finfo(LD).eps) / 2
    bound = (splitdot.SLICES**2 + 4) * u
    for i in range(A.shape[0]):
        for j in range(x.shape[1]):
            err = abs(Fraction(*got[i, j].as_integer_ratio()) - exact[i][j])
            assert err <= Fraction(bound) * Fraction(*scale[i, j].as_integer_ratio())


@needs_ld
def test_slices_multiply_exactly_so_blocking_and_threads_change_no_bit() -> None:
    from threadpoolctl import threadpool_limits

    A, x = _operands(300, 37, 1)
    with threadpool_limits(limits=1, user_api="blas"):
        one = splitdot.ld_matmul(A, x)
    with threadpool_limits(limits=2, user_api="blas"):
        two = splitdot.ld_matmul(A, x)
    old = splitdot.ROW_BLOCK
    try:
        splitdot.ROW_BLOCK = 7
        small = splitdot.ld_matmul(A, x)
    finally:
        splitdot.ROW_BLOCK = old
    assert np.array_equal(one, two) and np.array_equal(one, small)
    assert np.array_equal(one, splitdot.ld_matmul(splitdot.SplitMatrix.of(A), x))


def test_slice_bits_keep_n_term_sums_below_2_to_53() -> None:
    for N in (2, 1000, 5000, 8192, 20_000):
        beta = splitdot.slice_bits(N)
        assert 2 * beta + np.ceil(np.log2(N)) <= 53
    assert splitdot.slice_bits(8192) >= 20


@needs_ld
def test_field_law_matches_the_long_double_loop(monkeypatch: pytest.MonkeyPatch) -> None:
    """The refinement's residual by split GEMMs gives the law of the long-double loop."""
    rng = np.random.default_rng(3)
    X = rng.uniform(-5, 5, (200, 2))
    y = np.stack([np.sin(X[:, 0]), np.cos(X[:, 1])], axis=1)
    reps = [FitReport(Hyperparameters(3.0, (1.5, 2.0)), 0.0, 0, (), False, noise_std=0.01)] * 2
    model, _ = condition_outputs(X, y, reps)
    P = np.concatenate([X[:20] + 1e-3, rng.uniform(-5, 5, (20, 2))])
    new = fieldlaw.normalized_law(model.outputs[0], P, "extended").SG
    monkeypatch.setattr(fieldlaw, "split_gram", lambda p: fieldlaw._gram_rows(p)(slice(None)))
    monkeypatch.setattr(fieldlaw, "ld_matmul", lambda A, x, check=None: np.dot(A, x.astype(LD)))
    old = fieldlaw.normalized_law(model.outputs[0], P, "extended").SG
    assert np.max(np.abs(new - old)) <= 1e-9 * np.max(np.abs(old))


def test_gram_rows_equal_the_dense_long_double_gram() -> None:
    rng = np.random.default_rng(4)
    X = rng.uniform(-5, 5, (50, 2))
    reps = [FitReport(Hyperparameters(2.0, (1.0, 3.0)), 0.0, 0, (), False, noise_std=0.1)]
    post = condition_outputs(X, X[:, :1], reps)[0].outputs[0]
    Xl = np.asarray(X, dtype=LD) / np.asarray([1.0, 3.0], dtype=LD)
    D = Xl[:, None, :] - Xl[None, :, :]
    dense = LD(4) * np.exp(-0.5 * np.sum(D * D, axis=-1))
    dense += LD(post.noise_std**2 + post.jitter) * np.eye(50, dtype=LD)
    rows = fieldlaw._gram_rows(post)
    assert np.array_equal(np.concatenate([rows(slice(a, a + 7)) for a in range(0, 50, 7)]), dense)
    assert fieldlaw.split_gram(post) is fieldlaw.split_gram(post)
