"""The squared-exponential ARD kernel and its derivatives (R&W eq. 5.1; docs/box_bound.md §2).

``k(x, y) = s² exp(−½ Σ_j (x_j − y_j)² / l_j²) = s² ∏_j e(r_j / l_j)``, ``e(r) = exp(−r²/2)``,
``r = x − y``. Every evaluation of the kernel in the library is one of the forms below; they
differ only in where the lengthscales are divided out and how the squared distance is summed,
and each form keeps the floating-point operations of the place it came from (the numbers
recorded in certificates must not move), so the forms are not interchangeable bit for bit:

- :func:`se_ard`: float64 matrix ``k(A, B)`` from ‖a‖² + ‖b‖² − 2 aᵀb (one GEMM);
- :func:`se_of_differences` / :func:`se_scaled`: from differences already divided by the
  lengthscales, in the dtype of the inputs (long double for the extended-precision paths);
- :func:`se_column`: one column ``k(U, U_p)`` of a pivoted Cholesky (long double);
- :class:`AxisKernel`: ``k(P, B)`` on a grid P, as a product over axes;
- :func:`se_from_squared_distance`: ``s² exp(−½ r²)`` of a summed scaled squared distance.

Derivatives, up to second order in each argument (fourth in total), at the multi-indices
``orders`` (tuples a with a_j ∈ {0, 1, 2}, Σ a_j ≤ 2 per argument):

    ∂^a_x ∂^b_y k |_{y=x} = s² ∏_j (−1)^{b_j} e^{(a_j+b_j)}(0) / l_j^{a_j+b_j},
        e^{(m)}(0) = (−1)^{m/2} (m−1)!! for even m, 0 for odd m      (:func:`prior_covariance`);
    ∂^a_x k(x, y) = k(x, y) ∏_j (−1)^{a_j} He_{a_j}(z_j) / l_j^{a_j},
        z_j = (x_j − y_j)/l_j, He the probabilists' Hermite polynomials
        (:func:`kernel_derivatives`).

Both take a ``dtype``: numpy's long double (80-bit extended on x86) by default, float64 for a
plain evaluation; the operations are the same.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, DTypeLike, NDArray

Array = NDArray[np.float64]
LD = np.longdouble
#: A multi-index of derivatives, one order per input (each 0, 1 or 2).
Order = tuple[int, ...]


class SEHyper(Protocol):
    """What the kernel needs of a set of hyperparameters (``certify.model.gp.Hyperparameters``)."""

    @property
    def signal_std(self) -> float: ...

    @property
    def lengthscales(self) -> tuple[float, ...]: ...


def se_from_squared_distance(r2: Any, s2: Any) -> Any:
    """``s² exp(−½ r²)`` of scaled squared distances ``r²`` (R&W eq. 5.1), in their dtype."""
    return s2 * np.exp(-0.5 * r2)


def se_of_differences(Z: NDArray[Any], s2: Any) -> NDArray[Any]:
    """The kernel of scaled differences ``Z = (x − y)/l`` (..., n): ``s² exp(−½ Σ_j Z_j²)``."""
    return se_from_squared_distance(np.sum(Z * Z, axis=-1), s2)


def se_scaled(A: NDArray[Any], B: NDArray[Any], s2: Any) -> NDArray[Any]:
    """``k(A, B)`` (len A, len B) of points already divided by the lengthscales, in their dtype."""
    return se_of_differences(A[:, None, :] - B[None, :, :], s2)


def se_column(U: NDArray[Any], p: int, s2: Any) -> NDArray[Any]:
    """``k(U, U_p)`` (len U,) of points already divided by the lengthscales: one column of a
    pivoted Cholesky of the kernel (the squared distance summed by ``einsum``)."""
    D = U - U[p]
    return se_from_squared_distance(np.einsum("ij,ij->i", D, D), s2)


def se_ard(A: ArrayLike, B: ArrayLike, hyper: SEHyper) -> Array:
    """Kernel matrix ``k(A, B)`` of the SE-ARD kernel (R&W eq. 5.1), shape (len A, len B),
    in float64 from ‖a‖² + ‖b‖² − 2 aᵀb (clipped at 0)."""
    l = np.asarray(hyper.lengthscales)
    As, Bs = np.asarray(A) / l, np.asarray(B) / l
    d2 = np.sum(As**2, axis=1)[:, None] + np.sum(Bs**2, axis=1)[None, :] - 2.0 * As @ Bs.T
    np.maximum(d2, 0.0, out=d2)
    return se_from_squared_distance(d2, hyper.signal_std**2)


class AxisKernel:
    """``k(P, B)`` for a point set P with few distinct coordinates per axis (a grid): the SE-ARD
    kernel is a product over axes (R&W eq. 5.1), so each axis needs the exponential only at its
    distinct coordinates. Points are divided by the lengthscales; the dtype is theirs."""

    def __init__(self, Pl: NDArray[Any], s2: Any):
        self.s2 = s2
        axes = [np.unique(Pl[:, d], return_inverse=True) for d in range(Pl.shape[1])]
        self.u = [u for u, _ in axes]
        self.idx = [inv.ravel() for _, inv in axes]

    def __call__(self, Bl: NDArray[Any]) -> NDArray[Any]:
        """(M, len B) kernel matrix against points ``Bl`` (scaled by the lengthscales)."""
        out = None
        for u, idx, b in zip(self.u, self.idx, Bl.T, strict=True):
            E = np.exp(-0.5 * (u[:, None] - b[None, :]) ** 2)[idx]
            out = E if out is None else out * E
        assert out is not None
        return self.s2 * out


# --------------------------------------------------------------------------------------------
# derivatives


def even_derivative(m: int) -> int:
    """e^{(m)}(0) for e(r) = exp(−r²/2): (−1)^{m/2}(m−1)!! for even m, 0 for odd m."""
    if m % 2:
        return 0
    return (-1) ** (m // 2) * math.prod(range(m - 1, 0, -2))


def hermite(order: int, z: NDArray[Any]) -> NDArray[Any]:
    """He_order(z), the probabilists' Hermite polynomial, for order ≤ 2."""
    if order == 0:
        return np.ones_like(z)
    if order == 1:
        return z
    if order == 2:
        return z * z - 1
    raise ValueError("derivatives up to order 2 per argument")


def prior_covariance(
    signal_std: float,
    lengthscales: Sequence[float],
    orders: Sequence[Order],
    dtype: DTypeLike = LD,
) -> NDArray[Any]:
    """``∂^a_x ∂^b_y k |_{y=x}`` for every pair (a, b) of ``orders``: (m, m), the same at every
    point (stationary kernel)."""
    n = len(lengthscales)
    scalar: Any = np.dtype(dtype).type
    l = np.asarray(lengthscales, dtype=dtype)
    out = np.empty((len(orders), len(orders)), dtype=dtype)
    for p, a in enumerate(orders):
        for q, b in enumerate(orders):
            v = scalar(signal_std) ** 2
            for j in range(n):
                m = a[j] + b[j]
                v *= scalar((-1) ** b[j] * even_derivative(m)) / l[j] ** m
            out[p, q] = v
    return out


def kernel_derivatives(
    points: ArrayLike,
    X: ArrayLike,
    hyper: SEHyper,
    orders: Sequence[Order],
    dtype: DTypeLike = LD,
) -> NDArray[Any]:
    """``∂^a_x k(x, X_p)`` for every point x, order a of ``orders`` and row X_p: (P, m, N)."""
    points, X = np.asarray(points, dtype=dtype), np.asarray(X, dtype=dtype)
    n = X.shape[1]
    l = np.asarray(hyper.lengthscales, dtype=dtype)
    Z = (points[:, None, :] - X[None, :, :]) / l  # (P, N, n)
    scalar: Any = np.dtype(dtype).type
    k = se_of_differences(Z, scalar(hyper.signal_std) ** 2)  # (P, N)
    out = np.empty((len(points), len(orders), len(X)), dtype=dtype)
    for p, a in enumerate(orders):
        f = k.copy()
        for j in range(n):
            if a[j]:
                f *= (-1) ** a[j] * hermite(a[j], Z[..., j]) / l[j] ** a[j]
        out[:, p, :] = f
    return out
