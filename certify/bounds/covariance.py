"""Posterior covariance columns on a point set, the sources of the Monte-Carlo factor
(docs/method.md §3; the factor itself: ``certify.bounds.correlation``).

The pivoted Cholesky of the correlation reads one column at a time of the posterior covariance
``k(x, x') − k̄ᵀ (K + σ_f² I)⁻¹ k̄'`` (R&W eq. 2.24). It is evaluated in 80-bit extended
precision (the subtraction cancels s² against a posterior variance up to 10¹⁰ times smaller:
in float64 the correlation is only good to ~10⁻⁵ for the paper's hyperparameters), or in
float64 from the model's Cholesky factor when that is unavailable or too costly; the
precision used is recorded (``FactorInfo.precision``, the certificate's sampler factors).

Large N. The direct extended path costs M·N² long-double operations (the refinement residual
of ``K_y⁻¹ k(X, P)``); beyond ``EXTENDED_WORK_LIMIT`` the ``extended_low_rank`` path is used:
the prior kernel on data ∪ grid is numerically low-rank for the SE kernel, so a long-double
pivoted Cholesky ``k ≈ Φ Φᵀ`` (rank r, every residual variance ≤ ``PRIOR_TOLERANCE``·s²)
gives, by the weight-space form of the same posterior (R&W eq. 2.11 with Woodbury),
``C = σ² W Wᵀ`` with ``W = Φ_P L_A⁻ᵀ``, ``L_A L_Aᵀ = σ² I_r + Φ_Xᵀ Φ_X`` (σ² = σ_f² + jitter):
sums of squares, no cancellation, in (N + M)·r² long-double operations. The prior factor's
residual variance at each grid point is added to that point's variance. Where r would exceed
``PRIOR_MAX_RANK`` (very short lengthscales) the float64 path is used. The error of each path
against a 128-bit ball-arithmetic (python-flint) and a refined long-double reference is
printed by ``benchmarks/large_data.py``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from certify.base.arrays import polled_dot
from certify.base.deadline import Poll
from certify.base.errors import ModelError
from certify.model.gp import GPPosterior
from certify.model.kernel import AxisKernel, se_ard, se_column, se_scaled

Array = NDArray[np.float64]

#: Iterative-refinement steps of the extended-precision solves (one step already reaches the
#: long-double rounding level of the posterior covariance for the paper's case study).
REFINEMENT_STEPS = 1
#: Extended precision is used while M·N² (long-double multiply-adds) stays below this.
EXTENDED_WORK_LIMIT = 2e9
#: Residual variance (relative to s²) of the long-double prior factor of the low-rank path.
PRIOR_TOLERANCE = 1e-18
#: Largest rank of that prior factor (beyond it: the float64 path).
PRIOR_MAX_RANK = 1500

LD = np.longdouble
HAS_EXTENDED = bool(np.finfo(LD).eps < np.finfo(np.float64).eps)


class ExtendedCovariance:
    """Posterior variance and covariance columns on a point set, in long double.

    ``K_y = K + (σ_f² + jitter) I`` is formed in long double; ``V = K_y⁻¹ k(X, P)`` uses the
    model's float64 Cholesky factor with ``REFINEMENT_STEPS`` steps of iterative refinement
    whose residuals are computed in long double. Then ``C[:, p] = k(P, x_p) − k(P, X) V[:, p]``
    (R&W eq. 2.24) and ``σ²(x_j) = s² − k(x_j, X) V[:, j]`` (R&W eq. 2.26).
    """

    precision = "extended"

    def __init__(self, post: GPPosterior, points: Array, check: Poll | None = None):
        self.check = check
        l = np.asarray(post.hyper.lengthscales, dtype=LD)
        self.s2 = LD(post.hyper.signal_std) ** 2
        Xl = np.asarray(post.X, dtype=LD) / l
        self.Pl = np.asarray(points, dtype=LD) / l
        N = len(Xl)
        self.Ky = se_scaled(Xl, Xl, self.s2) + LD(post.noise_std**2 + post.jitter) * np.eye(
            N, dtype=LD
        )
        self.L = post.L
        self.k = AxisKernel(self.Pl, self.s2)
        self.W = self.k(Xl)  # k(P, X), (M, N)
        self.VT = np.ascontiguousarray(self._solve(self.W.T).T)  # (K_y⁻¹ k(X, P))ᵀ, (M, N)
        self.var = self.s2 - np.einsum("mn,mn->m", self.W, self.VT)

    def _solve(self, B: NDArray[np.longdouble]) -> NDArray[np.longdouble]:
        x = scipy.linalg.cho_solve((self.L, True), B.astype(np.float64)).astype(LD)
        for _ in range(REFINEMENT_STEPS):
            r = B - polled_dot(self.Ky, x, self.check)  # long double: seconds at N ~ 10²
            x = x + scipy.linalg.cho_solve((self.L, True), r.astype(np.float64))
        return x

    def column(self, p: int) -> NDArray[np.longdouble]:
        """Posterior covariance C[:, p] between every point and point p (R&W eq. 2.24)."""
        return self.k(self.Pl[p : p + 1])[:, 0] - np.dot(self.W, self.VT[p])


class Float64Covariance:
    """The same quantities in float64 from the model's Cholesky factor (``GPPosterior.cov``)."""

    precision = "float64"

    def __init__(self, post: GPPosterior, points: Array):
        self.post, self.P = post, np.asarray(points, dtype=float)
        self.V = np.empty((len(post.X), len(self.P)))
        for a in range(0, len(self.P), 2048):  # one (N × 2048) kernel block at a time
            Ks = se_ard(post.X, self.P[a : a + 2048], post.hyper)
            # R&W Alg. 2.1, line 5
            self.V[:, a : a + 2048] = scipy.linalg.solve_triangular(post.L, Ks, lower=True)
        self.s2 = post.hyper.signal_std**2
        self.var = self.s2 - np.sum(self.V * self.V, axis=0)

    def column(self, p: int) -> Array:
        """Equals ``post.cov(P, P[p])[:, 0]`` without recomputing the solve each time."""
        return se_ard(self.P, self.P[p : p + 1], self.post.hyper)[:, 0] - self.V.T @ self.V[:, p]


def _cholesky_ld(A: NDArray[np.longdouble]) -> NDArray[np.longdouble]:
    """Lower Cholesky factor of a positive definite matrix, in long double (column by column)."""
    r = len(A)
    L = np.zeros_like(A)
    for j in range(r):
        d = A[j, j] - np.dot(L[j, :j], L[j, :j])
        if not d > 0:
            raise ModelError("the low-rank posterior system is not positive definite")
        L[j, j] = np.sqrt(d)
        L[j + 1 :, j] = (A[j + 1 :, j] - np.dot(L[j + 1 :, :j], L[j, :j])) / L[j, j]
    return L


def _solve_lower_transposed(H: NDArray[np.longdouble], L: NDArray[np.longdouble]):
    """W with W Lᵀ = H (forward substitution over the columns), in long double."""
    W = np.empty_like(H)
    for j in range(L.shape[0]):
        W[:, j] = (H[:, j] - np.dot(W[:, :j], L[j, :j])) / L[j, j]
    return W


def prior_factor_ld(
    Ul: NDArray[np.longdouble],
    s2: np.longdouble,
    tolerance: float,
    max_rank: int,
    check: Poll | None = None,
) -> tuple[NDArray[np.longdouble], NDArray[np.longdouble], list[int]] | None:
    """Pivoted Cholesky ``k(U, U) ≈ Φ Φᵀ`` of the SE kernel on points ``Ul`` (already divided by
    the lengthscales) in long double, until every residual variance is ≤ tolerance·s².

    Returns (Φ, residual variances, pivots), or None when that needs more than ``max_rank``
    columns. ``check`` (a stop poll) runs once per column.
    """
    T = len(Ul)
    d = np.full(T, s2, dtype=LD)
    F = np.empty((T, min(max_rank, 128)), dtype=LD)
    k, stop = 0, LD(tolerance) * s2
    pivots: list[int] = []
    while True:
        if check is not None:
            check()
        p = int(np.argmax(d))
        if d[p] <= stop:
            return F[:, :k], np.maximum(d, LD(0)), pivots
        if k == max_rank:
            return None
        if k == F.shape[1]:
            F = np.concatenate([F, np.empty((T, min(max_rank, 2 * k) - k), dtype=LD)], axis=1)
        col = se_column(Ul, p, s2)
        f = (col - np.dot(F[:, :k], F[p, :k])) / np.sqrt(d[p])
        F[:, k] = f
        d -= f * f
        d[p] = 0
        pivots.append(p)
        k += 1


class LowRankExtendedCovariance:
    """Posterior variance and covariance columns from a long-double low-rank prior factor.

    ``C = σ² W Wᵀ + diag(e_P)``, ``W = Φ_P L_A⁻ᵀ``, ``L_A L_Aᵀ = σ² I + Φ_Xᵀ Φ_X``; e_P the
    prior factor's residual variances at the points (module docstring, "Large N")."""

    precision = "extended_low_rank"

    def __init__(self, post: GPPosterior, points: Array, Phi, residual):
        N = len(post.X)
        self.s2 = LD(post.hyper.signal_std) ** 2
        self.rank = Phi.shape[1]
        sig2 = LD(post.noise_std**2 + post.jitter)
        G, H = Phi[:N], Phi[N:]
        A = sig2 * np.eye(self.rank, dtype=LD) + np.dot(G.T, G)
        self.W = _solve_lower_transposed(H, _cholesky_ld(A))  # (M, r)
        self.sig2 = sig2
        self.e = residual[N:]
        self.max_prior_residual = float(residual.max(initial=LD(0)) / self.s2)
        self.var = sig2 * np.einsum("mr,mr->m", self.W, self.W) + self.e

    @classmethod
    def build(
        cls, post: GPPosterior, points: Array, check: Poll | None = None
    ) -> LowRankExtendedCovariance | None:
        l = np.asarray(post.hyper.lengthscales, dtype=LD)
        U = np.concatenate([np.asarray(post.X, dtype=LD), np.asarray(points, dtype=LD)]) / l
        s2 = LD(post.hyper.signal_std) ** 2
        factor = prior_factor_ld(U, s2, PRIOR_TOLERANCE, PRIOR_MAX_RANK, check)
        return None if factor is None else cls(post, points, factor[0], factor[1])

    def column(self, p: int) -> NDArray[np.longdouble]:
        c = self.sig2 * np.dot(self.W, self.W[p])
        c[p] += self.e[p]
        return c


PRECISIONS = ("auto", "extended", "extended_low_rank", "float64")


def covariance_source(post: GPPosterior, points: Array, precision: str, check: Poll | None = None):
    """The covariance source: ``extended`` while M·N² ≤ EXTENDED_WORK_LIMIT, then
    ``extended_low_rank`` while its prior factor's rank ≤ PRIOR_MAX_RANK, then float64."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}")
    work = len(points) * len(post.X) ** 2
    if precision == "extended" or (
        precision == "auto" and HAS_EXTENDED and work <= EXTENDED_WORK_LIMIT
    ):
        return ExtendedCovariance(post, points, check)
    if precision == "extended_low_rank" or (precision == "auto" and HAS_EXTENDED):
        low = LowRankExtendedCovariance.build(post, points, check)
        if low is not None:
            return low
        if precision == "extended_low_rank":
            raise ModelError(
                f"the prior kernel needs more than {PRIOR_MAX_RANK} long-double factor columns"
            )
    return Float64Covariance(post, points)


def rounding_level(cov: Any) -> float:
    """Relative rounding level of the covariance entries of a source (units of s²)."""
    if cov.precision == "extended":
        return float(np.finfo(LD).eps)
    if cov.precision == "extended_low_rank":
        return float(np.finfo(LD).eps) + PRIOR_TOLERANCE
    return float(np.finfo(float).eps)
