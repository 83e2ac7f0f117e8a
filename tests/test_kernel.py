"""The SE-ARD kernel and its derivatives (certify.model.kernel): the forms agree with each other,
the derivatives with central differences in long double and with closed forms, and the float64
and long-double forms with each other."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from certify.bounds.fieldlaw import orders
from certify.model.gp import Hyperparameters
from certify.model.grid import grid_points
from certify.model.kernel import (
    LD,
    AxisKernel,
    even_derivative,
    hermite,
    kernel_derivatives,
    prior_covariance,
    se_ard,
    se_column,
    se_from_squared_distance,
    se_of_differences,
    se_scaled,
)

HYPER = Hyperparameters(1.7, (0.6, 1.3))
#: Step of the central differences (long double: truncation ~h², rounding ~eps_ld/h²).
H = 1e-4


def _points(rng: np.random.Generator, n: int, size: int) -> np.ndarray:
    return rng.uniform(-1.0, 1.0, (size, n))


def test_forms_agree() -> None:
    rng = np.random.default_rng(0)
    A, B = _points(rng, 2, 7), _points(rng, 2, 5)
    l = np.asarray(HYPER.lengthscales)
    s2 = HYPER.signal_std**2
    K = se_ard(A, B, HYPER)
    direct = s2 * np.exp(-0.5 * np.sum(((A[:, None] - B[None]) / l) ** 2, axis=-1))
    np.testing.assert_allclose(K, direct, rtol=1e-13)
    np.testing.assert_allclose(se_scaled(A / l, B / l, s2), direct, rtol=1e-13)
    np.testing.assert_allclose(
        se_of_differences((A[:, None] - B[None]) / l, s2), direct, rtol=1e-13
    )
    U = np.concatenate([A, B]) / l
    np.testing.assert_allclose(
        se_column(U, 7, s2), se_ard(np.concatenate([A, B]), B[:1], HYPER)[:, 0], rtol=1e-13
    )
    np.testing.assert_allclose(se_from_squared_distance(np.zeros(3), s2), s2)
    P = grid_points(np.array([[-1.0, 1.0], [-0.5, 2.0]]), [4, 3])
    np.testing.assert_allclose(AxisKernel(P / l, s2)(B / l), se_ard(P, B, HYPER), rtol=1e-13)


def test_long_double_forms_keep_their_dtype() -> None:
    rng = np.random.default_rng(1)
    A = np.asarray(_points(rng, 3, 4), dtype=LD)
    assert se_scaled(A, A, LD(2.0)).dtype == LD
    assert se_column(A, 0, LD(2.0)).dtype == LD
    assert AxisKernel(A, LD(2.0))(A).dtype == LD


def test_closed_forms() -> None:
    assert [even_derivative(m) for m in range(7)] == [1, 0, -1, 0, 3, 0, -15]
    z = np.array([-1.5, 0.0, 2.0])
    np.testing.assert_array_equal(hermite(0, z), 1.0)
    np.testing.assert_array_equal(hermite(1, z), z)
    np.testing.assert_array_equal(hermite(2, z), z * z - 1)
    with pytest.raises(ValueError):
        hermite(3, z)
    # one input: k = s² e^{−r²/(2l²)}; ∂_x∂_y k = s²/l², ∂²_x k = −s²/l², ∂²_x∂²_y k = 3 s²/l⁴
    s, l = 1.3, 0.7
    C = prior_covariance(s, (l,), orders(1))
    expect = s**2 * np.array(
        [[1, 0, -1 / l**2], [0, 1 / l**2, 0], [-1 / l**2, 0, 3 / l**4]], dtype=float
    )
    np.testing.assert_allclose(np.asarray(C, dtype=float), expect, rtol=1e-15)
    # ∂^a_x k(x, y) = k ∏ (−1)^{a_j} He_{a_j}(z_j)/l_j^{a_j}: ∂²_x at z = (x − y)/l
    x, y = np.array([[0.5]]), np.array([[-0.3]])
    D = kernel_derivatives(x, y, Hyperparameters(s, (l,)), orders(1))
    zz = (0.5 + 0.3) / l
    k = s**2 * np.exp(-0.5 * zz**2)
    np.testing.assert_allclose(
        np.asarray(D[0, :, 0], dtype=float), [k, -k * zz / l, k * (zz**2 - 1) / l**2], rtol=1e-14
    )


def _shift(x: np.ndarray, j: int, h: float) -> np.ndarray:
    out = np.array(x, dtype=LD)
    out[..., j] += LD(h)
    return out


def _central(f, x: np.ndarray, order: tuple[int, ...]) -> np.ndarray:
    """∂^order f at x by central differences (order ≤ 2 in total), in long double."""
    idx = [j for j, a in enumerate(order) for _ in range(a)]
    if not idx:
        return f(x)
    if len(idx) == 1:
        (j,) = idx
        return (f(_shift(x, j, H)) - f(_shift(x, j, -H))) / LD(2 * H)
    j, k = idx
    if j == k:
        return (f(_shift(x, j, H)) - 2 * f(np.asarray(x, dtype=LD)) + f(_shift(x, j, -H))) / LD(
            H * H
        )
    pp, pm = f(_shift(_shift(x, j, H), k, H)), f(_shift(_shift(x, j, H), k, -H))
    mp, mm = f(_shift(_shift(x, j, -H), k, H)), f(_shift(_shift(x, j, -H), k, -H))
    return (pp - pm - mp + mm) / LD(4 * H * H)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_derivatives_in_x_match_central_differences(n: int) -> None:
    rng = np.random.default_rng(n)
    hyper = Hyperparameters(1.4, tuple(rng.uniform(0.5, 1.5, n)))
    x, X = _points(rng, n, 3), _points(rng, n, 4)
    ords = orders(n)
    D = kernel_derivatives(x, X, hyper, ords)

    def k(p: np.ndarray) -> np.ndarray:
        return kernel_derivatives(p, X, hyper, [(0,) * n])[:, 0, :]

    for q, a in enumerate(ords):
        fd = _central(k, x, a)
        np.testing.assert_allclose(
            np.asarray(D[:, q, :], dtype=float), np.asarray(fd, dtype=float), atol=2e-7, rtol=0
        )


@pytest.mark.parametrize("n", [1, 2, 3])
def test_prior_covariance_matches_central_differences_in_y(n: int) -> None:
    rng = np.random.default_rng(10 + n)
    hyper = Hyperparameters(0.9, tuple(rng.uniform(0.5, 1.5, n)))
    ords = orders(n)
    C = np.asarray(prior_covariance(hyper.signal_std, hyper.lengthscales, ords), dtype=float)
    x = _points(rng, n, 1)
    for (p, a), (q, b) in itertools.product(enumerate(ords), repeat=2):
        if sum(a) + sum(b) > 3 and sum(b) > 1:
            continue  # fourth order: second differences of second derivatives, checked below

        def da(y: np.ndarray, a: tuple[int, ...] = a) -> np.ndarray:
            return kernel_derivatives(x, y, hyper, [a])[0, 0, :]

        fd = _central(da, x, b)
        assert float(fd[0]) == pytest.approx(C[p, q], abs=2e-7)
    assert np.allclose(C, C.T, rtol=0, atol=1e-15)


def test_fourth_order_prior_matches_central_differences() -> None:
    """∂²_x ∂²_y k at y = x against second differences in y of ∂²_x k."""
    hyper = Hyperparameters(1.1, (0.8, 1.2))
    ords = orders(2)
    C = np.asarray(prior_covariance(hyper.signal_std, hyper.lengthscales, ords), dtype=float)
    x = np.array([[0.2, -0.4]])
    h = 1e-3
    for p, a in enumerate(ords):
        if sum(a) < 2:
            continue
        for q, b in enumerate(ords):
            if sum(b) < 2:
                continue

            def da(y: np.ndarray, a: tuple[int, ...] = a) -> np.ndarray:
                return kernel_derivatives(x, y, hyper, [a])[0, 0, :]

            global H
            old, H = H, h
            try:
                fd = _central(da, x, b)
            finally:
                H = old
            assert float(fd[0]) == pytest.approx(C[p, q], abs=1e-5 * max(1.0, abs(C[p, q])))


@pytest.mark.parametrize("n", [1, 2, 3])
def test_float64_and_long_double_agree(n: int) -> None:
    rng = np.random.default_rng(20 + n)
    hyper = Hyperparameters(2.3, tuple(rng.uniform(0.3, 2.0, n)))
    x, X = _points(rng, n, 5), _points(rng, n, 6)
    ords = orders(n)
    ld = kernel_derivatives(x, X, hyper, ords)
    f64 = kernel_derivatives(x, X, hyper, ords, dtype=np.float64)
    assert ld.dtype == LD and f64.dtype == np.float64
    scale = hyper.signal_std**2 / min(hyper.lengthscales) ** 2
    np.testing.assert_allclose(f64, np.asarray(ld, dtype=float), rtol=0, atol=1e-14 * scale)
    Pld = prior_covariance(hyper.signal_std, hyper.lengthscales, ords)
    P64 = prior_covariance(hyper.signal_std, hyper.lengthscales, ords, dtype=np.float64)
    assert P64.dtype == np.float64
    np.testing.assert_allclose(P64, np.asarray(Pld, dtype=float), rtol=1e-15)
