"""The factor of the posterior correlation on the grid (docs/method.md §3).

Under the GP posterior, ``g_i = (f_i − μ_i)/σ_i`` has the correlation ``R_i = D^{-1/2} C_i
D^{-1/2}`` on the grid (``C_i`` the posterior covariance, ``D = diag C_i``; its columns come
from ``certify.bounds.covariance``). ``R_i`` is numerically low-rank for SE kernels, except near
data points. It is factored once per output by a pivoted (partial) Cholesky, one column of R at
a time, never forming the M×M matrix: ``R ≈ F Fᵀ`` with residual variances
``d_j = 1 − Σ_k F_jk² ≤ τ``. Rows whose norm exceeds 1 through rounding are scaled back so
every marginal stays exactly N(0, 1); what was done is recorded per output
(:class:`FactorInfo`, the certificate's sampler factors). The dense exact square root
(:func:`dense_factor`) is the reference for small grids.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from certify.base.deadline import Poll
from certify.base.errors import ModelError
from certify.bounds.covariance import covariance_source, rounding_level
from certify.model.gp import GPPosterior

Array = NDArray[np.float64]

#: Default bound on every residual variance of the truncated factor.
DEFAULT_TOLERANCE = 1e-8
#: Default cap on the rank of the factor (the residual is carried whatever the rank).
DEFAULT_MAX_RANK = 2048


def pivoted_cholesky(
    diag: Array,
    column: Callable[[int], Array],
    tolerance: float,
    max_rank: int,
    check: Poll | None = None,
) -> tuple[Array, Array, list[int]]:
    """Partial pivoted Cholesky ``A ≈ F Fᵀ`` from the diagonal and single columns of A.

    Greedy pivot = largest residual diagonal (Harbrecht, Peters & Schneider 2012, Alg. 1);
    stops when every residual diagonal is ≤ ``tolerance`` or at ``max_rank`` columns.
    Returns (F (M, r), residual diagonal d (M,), pivots). ``check`` (a stop poll) runs before
    every column.
    """
    M = len(diag)
    d = np.array(diag, dtype=float)
    F = np.empty((M, min(max_rank, 64)))
    pivots: list[int] = []
    k = 0
    while k < max_rank:
        p = int(np.argmax(d))
        dp = d[p]
        if dp <= tolerance:
            break
        if check is not None:
            check()
        if k == F.shape[1]:
            F = np.concatenate([F, np.empty((M, min(max_rank, 2 * k) - k))], axis=1)
        f = (column(p) - F[:, :k] @ F[p, :k]) / math.sqrt(dp)
        F[:, k] = f
        d -= f * f
        d[p] = 0.0
        pivots.append(p)
        k += 1
    return F[:, :k], d, pivots


@dataclass(frozen=True)
class FactorInfo:
    """What was done to factor one output's correlation (goes into the certificate)."""

    output: int
    method: str
    precision: str
    rank: int
    points: int
    tolerance_requested: float
    tolerance: float  # the one used: the requested one, raised to the rounding floor if needed
    tolerance_reached: bool
    max_residual_variance: float
    max_diagonal_excess: float
    noise_floor: float
    sigma_rel_diff_vs_model: float
    dtype: str
    seconds: float
    #: ``extended_low_rank``: rank of the long-double prior factor and its largest residual
    #: variance relative to s² (None for the other precisions).
    prior_rank: int | None = None
    prior_residual: float | None = None


@dataclass(frozen=True, eq=False)
class CorrelationFactor:
    """``R ≈ F Fᵀ + diag(residual)`` on the grid points, with exact unit diagonal."""

    F: Array
    residual: Array
    sigma: Array
    info: FactorInfo

    @property
    def rank(self) -> int:
        return self.F.shape[1]

    def correlation(self) -> Array:
        """The sampled correlation matrix F Fᵀ + diag(residual) (dense; small grids only)."""
        return self.F @ self.F.T + np.diag(self.residual)

    def sample(self, rng: np.random.Generator, size: int) -> Array:
        """``size`` realizations of g on the grid, (size, M), in float64 (for checks)."""
        Z = rng.standard_normal((size, self.rank))
        E = rng.standard_normal((size, len(self.residual)))
        return Z @ self.F.T + E * np.sqrt(self.residual)


def factor_correlation(
    post: GPPosterior,
    points: Array,
    tolerance: float = DEFAULT_TOLERANCE,
    max_rank: int | None = None,
    *,
    precision: str = "auto",
    output: int = 0,
    check: Poll | None = None,
) -> CorrelationFactor:
    """Pivoted Cholesky of the posterior correlation ``R = D^{-1/2} C D^{-1/2}`` on ``points``.

    Never forms the M×M matrix. Rows whose norm exceeds 1 through rounding are scaled back so
    that ``Σ_k F_jk² + residual_j = 1`` for every point (recorded as ``max_diagonal_excess``).
    """
    if not (tolerance > 0 and math.isfinite(tolerance)):
        raise ValueError("tolerance must be a positive number")
    t0 = time.perf_counter()
    points = np.asarray(points, dtype=float)
    M = len(points)
    cov = covariance_source(post, points, precision, check)
    var = cov.var
    if not np.all(var > 0):
        j = int(np.argmin(var))
        raise ModelError(
            f"the posterior variance vanishes at grid point {points[j].tolist()}: the normalized "
            "error (f − μ)/σ is undefined there. Raise noise_std to the real measurement noise."
        )
    sigma_ld = np.sqrt(var)
    sigma = sigma_ld.astype(float)
    eps = rounding_level(cov)
    # rounding level of a correlation entry: eps·s² over the smallest posterior variance
    floor = 8.0 * eps * float(cov.s2) / float(var.min())
    tol = max(float(tolerance), floor)

    def column(p: int) -> Array:
        c = np.asarray(cov.column(p) / (sigma_ld * sigma_ld[p]), dtype=float)
        c[p] = 1.0
        return c

    cap = min(M, DEFAULT_MAX_RANK if max_rank is None else int(max_rank))
    F, _, _ = pivoted_cholesky(np.ones(M), column, tol, cap, check)
    row2 = np.sum(F * F, axis=1)
    excess = float(max(0.0, row2.max(initial=0.0) - 1.0))
    over = row2 > 1.0
    F[over] /= np.sqrt(row2[over])[:, None]
    residual = np.maximum(1.0 - np.minimum(np.sum(F * F, axis=1), 1.0), 0.0)
    model_sigma = post.std(points)
    rel = float(np.max(np.abs(model_sigma - sigma) / sigma))
    info = FactorInfo(
        output=output,
        method=(
            "pivoted Cholesky of the posterior correlation R = D^-1/2 C D^-1/2 on the grid, "
            f"columns from the posterior covariance in {cov.precision} precision"
            + (
                " (C = sigma^2 W W^T from a long-double low-rank factor of the prior kernel on "
                "data and grid, see prior_rank)"
                if cov.precision == "extended_low_rank"
                else ""
            )
            + ", stopped when "
            "every residual variance is <= tolerance; the residual variances are carried as "
            "independent N(0, d_j) terms so every marginal is exactly N(0, 1)"
        ),
        precision=cov.precision,
        rank=F.shape[1],
        points=M,
        tolerance_requested=float(tolerance),
        tolerance=tol,
        tolerance_reached=bool(residual.max(initial=0.0) <= tol),
        max_residual_variance=float(residual.max(initial=0.0)),
        max_diagonal_excess=excess,
        noise_floor=floor,
        sigma_rel_diff_vs_model=rel,
        dtype="float64",
        seconds=time.perf_counter() - t0,
        prior_rank=getattr(cov, "rank", None),
        prior_residual=getattr(cov, "max_prior_residual", None),
    )
    return CorrelationFactor(F, residual, sigma, info)


def dense_correlation(post: GPPosterior, points: Array) -> Array:
    """The full posterior correlation on ``points`` from ``GPPosterior.cov`` (float64)."""
    C = post.cov(points, points)
    s = np.sqrt(np.diag(C))
    R = C / np.outer(s, s)
    np.fill_diagonal(R, 1.0)
    return 0.5 * (R + R.T)


def dense_factor(R: Array) -> Array:
    """Square root of a correlation matrix with exact unit row norms.

    ``R = Q Λ Qᵀ``; rounding-level negative eigenvalues are set to 0 and the rows of
    ``Q Λ^{1/2}`` are rescaled to norm 1 (a change of the order of that rounding).
    """
    lam, Q = np.linalg.eigh(R)
    L = Q * np.sqrt(np.maximum(lam, 0.0))
    return L / np.linalg.norm(L, axis=1, keepdims=True)
