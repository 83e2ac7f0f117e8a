"""Monte-Carlo engine for the probabilistic bound (docs/method.md §3, Proposition 1).

Under the GP posterior, ``g_i(x) = (f_i(x) − μ_i(x)) / σ_i(x)`` is a centred Gaussian field with
unit variance whose correlation ``R_i = D^{-1/2} C_i D^{-1/2}`` (``C_i`` the posterior
covariance on the grid, ``D = diag C_i``) does not depend on the data values y. The event
E(β) holds for a realization iff ``T_i = max_x |g_i(x)| ≤ β_i`` for every output i, so the
engine stores ``T`` per realization and output; ``certify.bounds.stats`` turns T into certified
statements for any β, for a target probability, and for the scenario β.

Factor. ``R_i`` is numerically low-rank for SE kernels, except near data points. It is factored
once per output by a pivoted (partial) Cholesky, one column of R at a time, never forming the
M×M matrix: ``R ≈ F Fᵀ`` with residual variances ``d_j = 1 − Σ_k F_jk² ≤ τ``. The columns come
from the posterior covariance ``k(x, x') − k̄ᵀ (K + σ_f² I)⁻¹ k̄'`` evaluated in 80-bit extended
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

Residual. Each realization is ``g = F z + sqrt(d) ∘ e`` with z, e standard normal: the residual
field (covariance ``E = R − F Fᵀ``) is replaced by an independent per-point term of the same
variance, so every marginal is exactly N(0, 1) (up to the rounding of the product), and each
correlation changes by ``|E_ij| ≤ sqrt(d_i d_j) ≤ τ``. This is NOT guaranteed conservative:
by Slepian's lemma, lowering correlations raises the maximum only where every residual
correlation ``E_ij`` is ≥ 0, and E has negative entries in general. The change of T is
bounded by the sup of two fields of standard deviation ≤ sqrt(τ) (the true and the replaced
residual), about 5·sqrt(τ) on 10⁴ points: 5·10⁻⁴ at the default τ = 10⁻⁸.

Sampling the residual exactly without M normals per realization: with a cut c, the points
with ``|e_j| > c`` form an i.i.d. Bernoulli(2Φ(−c)) set. Their number is drawn first; for the
(rare) realizations where it is positive, all M residual terms are drawn. Otherwise every
``e_j ∈ [−c, c]``, so only points with ``|a_j| ≥ max|a| − 2 c max_j sqrt(d_j)`` can attain
the maximum (``a = F z``); their ``e_j`` are drawn from N(0,1) truncated to [−c, c]. Because e
is symmetric, ``|a_j|`` may replace ``a_j``. The law of T is exactly the one of
``max_j |a_j + sqrt(d_j) e_j|``.

Reproducibility. Realizations are cut into fixed chunks of ``CHUNK`` with independent streams
``SeedSequence(seed).spawn(n_chunks)``; each chunk is one GEMM of a fixed shape computed with
one BLAS thread. T is therefore bit-identical for any number of workers and any batch size
(on the same BLAS build and CPU). Parallelism is across chunks with ``joblib.Parallel``,
honouring an outer ``joblib.parallel_config`` (loky locally, Dask on a cluster).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import joblib
import numpy as np
import scipy.linalg
import scipy.special
from numpy.typing import ArrayLike, NDArray
from threadpoolctl import threadpool_info, threadpool_limits

from certify.base.arrays import polled_dot
from certify.base.deadline import Poll, relay
from certify.base.errors import ArgumentError, CanceledError, ModelError
from certify.model.gp import GPModel, GPPosterior
from certify.model.grid import grid_points
from certify.model.kernel import AxisKernel, se_ard, se_column, se_scaled

Array = NDArray[np.float64]

#: Realizations per random stream and per GEMM. Part of the definition of the result: the same
#: seed gives the same T only with the same CHUNK.
CHUNK = 128
#: Default bound on every residual variance of the truncated factor.
DEFAULT_TOLERANCE = 1e-8
#: Default cap on the rank of the factor (the residual is carried whatever the rank).
DEFAULT_MAX_RANK = 2048
#: |e_j| > TAIL_CUT happens with probability 2Φ(−6) ≈ 2·10⁻⁹ per point (exact rare path).
TAIL_CUT = 6.0
#: Iterative-refinement steps of the extended-precision solves (one step already reaches the
#: long-double rounding level of the posterior covariance for the paper's case study).
REFINEMENT_STEPS = 1
#: Extended precision is used while M·N² (long-double multiply-adds) stays below this.
EXTENDED_WORK_LIMIT = 2e9
#: Residual variance (relative to s²) of the long-double prior factor of the low-rank path.
PRIOR_TOLERANCE = 1e-18
#: Largest rank of that prior factor (beyond it: the float64 path).
PRIOR_MAX_RANK = 1500
#: Points per (interleaved) tile whose maxima locate the candidates of the residual step.
TILE = 16
#: Below this many flops in the products, n_jobs=None runs in-process (starting workers would
#: cost more than the sampling itself); T does not depend on it.
SMALL_WORK_FLOPS = 3e10
#: Chunks per task cap (granularity of progress and cancellation).
MAX_CHUNKS_PER_TASK = 64

LD = np.longdouble
HAS_EXTENDED = bool(np.finfo(LD).eps < np.finfo(np.float64).eps)

ProgressFn = Callable[[int, int], None]
CancelFn = Callable[[], bool]
#: stop(T_chunk): called with the rows of each chunk in order; True stops after that chunk.
StopFn = Callable[[NDArray[np.float64]], bool]


# --------------------------------------------------------------------------------------------
# posterior covariance columns


class _ExtendedCovariance:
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


class _Float64Covariance:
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


class _LowRankExtendedCovariance:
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
    ) -> _LowRankExtendedCovariance | None:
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


def _covariance(post: GPPosterior, points: Array, precision: str, check: Poll | None = None):
    """The covariance source: ``extended`` while M·N² ≤ EXTENDED_WORK_LIMIT, then
    ``extended_low_rank`` while its prior factor's rank ≤ PRIOR_MAX_RANK, then float64."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}")
    work = len(points) * len(post.X) ** 2
    if precision == "extended" or (
        precision == "auto" and HAS_EXTENDED and work <= EXTENDED_WORK_LIMIT
    ):
        return _ExtendedCovariance(post, points, check)
    if precision == "extended_low_rank" or (precision == "auto" and HAS_EXTENDED):
        low = _LowRankExtendedCovariance.build(post, points, check)
        if low is not None:
            return low
        if precision == "extended_low_rank":
            raise ModelError(
                f"the prior kernel needs more than {PRIOR_MAX_RANK} long-double factor columns"
            )
    return _Float64Covariance(post, points)


def _rounding(cov: Any) -> float:
    """Relative rounding level of the covariance entries of a source (units of s²)."""
    if cov.precision == "extended":
        return float(np.finfo(LD).eps)
    if cov.precision == "extended_low_rank":
        return float(np.finfo(LD).eps) + PRIOR_TOLERANCE
    return float(np.finfo(float).eps)


# --------------------------------------------------------------------------------------------
# factor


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
    cov = _covariance(post, points, precision, check)
    var = cov.var
    if not np.all(var > 0):
        j = int(np.argmin(var))
        raise ModelError(
            f"the posterior variance vanishes at grid point {points[j].tolist()}: the normalized "
            "error (f − μ)/σ is undefined there. Raise noise_std to the real measurement noise."
        )
    sigma_ld = np.sqrt(var)
    sigma = sigma_ld.astype(float)
    eps = _rounding(cov)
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


# --------------------------------------------------------------------------------------------
# sampling kernel


@dataclass(frozen=True, eq=False)
class _Payload:
    """What every task needs: numpy arrays only, so joblib memory-maps them for loky workers."""

    Ft: tuple[np.ndarray, ...]  # (r_i, M) in the product dtype, C-contiguous
    s: tuple[Array, ...]  # residual standard deviations (M,)
    smax: tuple[float, ...]
    cut: float
    points: int  # real grid points; Ft and s are zero-padded to a multiple of TILE


def register_payload_size(register: Callable[[type], Callable[..., Any]]) -> None:
    """Public hook for schedulers that size task arguments (Dask's ``sizeof.register``).

    Every sampling task gets the same payload; a scheduler that sees its real size (the factor
    arrays) sends it to each worker once instead of pickling it into every task.
    """

    @register(_Payload)
    def _payload_nbytes(p: _Payload) -> int:
        return int(sum(a.nbytes for a in p.Ft) + sum(a.nbytes for a in p.s))


def _payload(factors: Sequence[CorrelationFactor], dtype: str) -> _Payload:
    M = len(factors[0].residual)
    Mp = -(-M // TILE) * TILE
    Ft, s = [], []
    for f in factors:
        Fp = np.zeros((f.rank, Mp), dtype=dtype)
        Fp[:, :M] = f.F.T
        sp = np.zeros(Mp)
        sp[:M] = np.sqrt(f.residual)
        Ft.append(Fp)
        s.append(sp)
    return _Payload(
        Ft=tuple(Ft),
        s=tuple(s),
        smax=tuple(float(v.max(initial=0.0)) for v in s),
        cut=TAIL_CUT,
        points=M,
    )


def _truncated_normal(rng: np.random.Generator, size: int, cut: float) -> Array:
    """N(0,1) conditioned on |e| ≤ cut (rejection; acceptance 1 − 2Φ(−cut))."""
    e = rng.standard_normal(size)
    bad = np.flatnonzero(np.abs(e) > cut)
    while bad.size:
        e[bad] = rng.standard_normal(bad.size)
        bad = bad[np.abs(e[bad]) > cut]
    return e


def _tail_normal(rng: np.random.Generator, size: int, cut: float) -> Array:
    """N(0,1) conditioned on |e| > cut (inverse CDF of the tail; random sign)."""
    q = (1.0 - rng.random(size)) * scipy.special.ndtr(-cut)  # ∈ (0, Φ(−cut)]
    sign = 2.0 * rng.integers(0, 2, size) - 1.0
    return -sign * scipy.special.ndtri(q)


def sup_abs_with_residual(
    A: np.ndarray,
    s: Array,
    smax: float,
    rng: np.random.Generator,
    cut: float = TAIL_CUT,
    points: int | None = None,
) -> Array:
    """``max_j |A_rj + s_j e_rj|`` per row r, e i.i.d. N(0,1), drawn exactly (module docstring).

    ``A`` (b, M') is overwritten with ``|A|``; M' must be a multiple of ``TILE`` (pad with
    zero columns and ``s_j = 0``). ``points`` is the number of real grid points (the first
    columns; default all). Returns float64 (b,).
    """
    b, Mp = A.shape
    M = Mp if points is None else int(points)
    np.abs(A, out=A)
    # interleaved tiles: tile t holds the columns t, t + n_t, t + 2 n_t, ... (TILE of them);
    # reducing over the middle axis is one fast pass over A
    n_t = Mp // TILE
    A3 = A.reshape(b, TILE, n_t)
    tile_max = A3.max(axis=1)  # (b, n_t)
    m = tile_max.max(axis=1).astype(np.float64)
    if smax == 0.0:
        return m
    K = rng.binomial(M, math.erfc(cut / math.sqrt(2.0)), size=int(b))  # points with |e_j| > cut
    # only points with |a_j| ≥ max|a| − 2 c smax can attain the max when every |e_j| ≤ c;
    # the margin covers the rounding of the threshold to A's dtype (extra candidates are harmless)
    thr = (m - 2.0 * cut * smax - 1e-6 * (1.0 + m)).astype(A.dtype)
    rows, tiles = np.nonzero(tile_max >= thr[:, None])
    k, q = np.nonzero(A3[rows, :, tiles] >= thr[rows][:, None])  # (candidate tiles, TILE)
    rows, cols = rows[k], q * n_t + tiles[k]
    e = _truncated_normal(rng, rows.size, cut)
    T = np.zeros(b)
    np.maximum.at(T, rows, np.abs(A[rows, cols].astype(np.float64) + s[cols] * e))
    for r in np.flatnonzero(K):  # rare: some |e_j| > cut in this realization; draw all M
        e = _truncated_normal(rng, M, cut)
        J = rng.choice(M, size=int(K[r]), replace=False)
        e[J] = _tail_normal(rng, J.size, cut)
        T[r] = np.max(np.abs(A[r, :M].astype(np.float64) + s[:M] * e))
    return T


def _chunk(
    payload: _Payload,
    size: int,
    seed: np.random.SeedSequence,
    dtype: str,
    buffers: list[np.ndarray] | None = None,
) -> Array:
    """T (size, n) of one chunk: one stream, outputs in order, one GEMM each."""
    rng = np.random.default_rng(seed)
    out = np.empty((size, len(payload.Ft)))
    for i, (Ft, s, smax) in enumerate(zip(payload.Ft, payload.s, payload.smax, strict=True)):
        Z = rng.standard_normal((size, Ft.shape[0])).astype(dtype, copy=False)
        A = np.empty((size, Ft.shape[1]), dtype) if buffers is None else buffers[i][:size]
        np.matmul(Z, Ft, out=A)  # (size, M'): row r is a = F z_r
        out[:, i] = sup_abs_with_residual(A, s, smax, rng, payload.cut, payload.points)
    return out


def _pin_one_blas_thread() -> None:
    """Limit BLAS to one thread in this process, without restoring it afterwards.

    The limit is process-wide. A context manager would restore the previous value when one
    task ends while another task of a thread-based worker (threading backend, a Dask worker
    with several threads) is still multiplying, whose GEMMs would then change their summation
    order. Worker processes keep one BLAS thread; in the calling process the caller's limit
    (see ``sample_sup_statistics``) is already 1 and restored by the caller.
    """
    if any(i["num_threads"] != 1 for i in threadpool_info() if i["user_api"] == "blas"):
        threadpool_limits(limits=1, user_api="blas")


def _task(
    payload: _Payload,
    sizes: list[int],
    seeds: list[np.random.SeedSequence],
    dtype: str,
    check: Poll | None = None,
) -> Array:
    _pin_one_blas_thread()  # fixed summation order: bitwise-reproducible T
    buffers = [np.empty((max(sizes), Ft.shape[1]), dtype) for Ft in payload.Ft]  # reused
    blocks = []
    for n, ss in zip(sizes, seeds, strict=True):
        if check is not None:  # a task holds up to MAX_CHUNKS_PER_TASK chunks: poll each
            check()
        blocks.append(_chunk(payload, n, ss, dtype, buffers))
    return np.concatenate(blocks)


# --------------------------------------------------------------------------------------------
# public API


@dataclass(frozen=True, eq=False)
class MonteCarloResult:
    """Per-realization sup statistics ``T[r, i] = max_grid |g_i|`` and how they were made."""

    T: Array
    grid: tuple[int, ...]
    realizations: int
    seed: int
    dtype: str
    factors: tuple[FactorInfo, ...]
    elapsed: float
    flops: float
    factor_seconds: float = 0.0
    sampling_seconds: float = 0.0
    workers: int = 1
    chunk: int = CHUNK
    #: with a ``stop`` hook: the realizations asked for (the cap); ``realizations`` were drawn
    requested: int | None = None

    @property
    def sampling_gflops(self) -> float:
        """Achieved rate of the sampling products (GFLOP/s over the sampling phase)."""
        return self.flops / self.sampling_seconds / 1e9 if self.sampling_seconds > 0 else 0.0


STREAMS_NOTE = (
    "numpy.random.SeedSequence(seed).spawn(ceil(S/chunk)), PCG64, one per chunk of realizations"
)

RESIDUAL_NOTE = (
    "The correlation of g_i on the grid is factored as F F^T to a residual variance <= "
    "tolerance at every point; the residual is drawn as an independent N(0, d_j) term per "
    "point, so every marginal of g_i is exactly N(0, 1). Each correlation differs from the exact "
    "one by at most the tolerance. This substitution is not guaranteed to be conservative "
    "(Slepian's comparison would need every residual correlation to be >= 0); its effect on "
    "max|g_i| is bounded by the maximum of two fields of standard deviation <= sqrt(tolerance)."
)


def _broadcast(payload: _Payload) -> contextlib.AbstractContextManager[object]:
    """On a Dask backend, send the payload to every worker once, before the tasks.

    joblib's Dask backend would otherwise scatter it lazily to *one* worker (see
    ``certify.daskrun``); a replica on every worker means a killed worker loses no input, so
    the scheduler can re-run its tasks elsewhere. Elsewhere a no-op.
    """
    backend, _ = joblib.parallel.get_active_backend()
    if type(backend).__name__ != "DaskDistributedBackend":
        return contextlib.nullcontext()
    return joblib.parallel_config(backend="dask", scatter=[payload])


def _outer_config() -> tuple[bool, int | None]:
    """(an enclosing ``joblib.parallel_config`` names a backend, the n_jobs it sets or None)."""
    _, n_jobs = joblib.parallel.get_active_backend()
    try:  # joblib keeps the active configuration in a thread-local
        default = joblib.parallel.default_parallel_config
        config = getattr(joblib.parallel._backend, "config", default)
        named = config["backend"] is not default["backend"]
    except (AttributeError, KeyError, TypeError):
        named = n_jobs is not None
    return named, n_jobs


def _resolve_workers(n_jobs: int | None, flops: float) -> tuple[int, int]:
    """(n_jobs to pass to joblib, effective number of workers).

    ``None`` means: what an enclosing ``joblib.parallel_config`` says; without one, all cores
    — or one in-process worker for work below ``SMALL_WORK_FLOPS``, where starting worker
    processes costs more than the sampling (threads do not help: the long-double and small
    numpy steps hold the GIL). T does not depend on this choice.
    """
    if n_jobs is None:
        named, configured = _outer_config()
        if configured is not None:
            n_jobs = configured
        else:
            n_jobs = -1 if named or flops >= SMALL_WORK_FLOPS else 1
    return n_jobs, max(1, int(joblib.effective_n_jobs(n_jobs)))


def _validate(model: GPModel, realizations: int, seed: int, dtype: str) -> None:
    if isinstance(realizations, bool) or not isinstance(realizations, (int, np.integer)):
        raise ArgumentError("realizations: must be an integer")
    if realizations < 1:
        raise ArgumentError("realizations: must be a positive integer")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ArgumentError("seed: must be a non-negative integer")
    if dtype not in ("float32", "float64"):
        raise ValueError("dtype must be 'float32' or 'float64'")
    if model.n < 1:
        raise ModelError("the model has no outputs")


def sample_sup_statistics(
    model: GPModel,
    state_box: ArrayLike,
    grid: Sequence[int],
    realizations: int,
    seed: int,
    *,
    n_jobs: int | None = None,
    batch_size: int | None = None,
    dtype: str = "float32",
    tolerance: float = DEFAULT_TOLERANCE,
    max_rank: int | None = None,
    progress: ProgressFn | None = None,
    cancel: CancelFn | None = None,
    stop: StopFn | None = None,
    check: Poll | None = None,
) -> MonteCarloResult:
    """Draw ``realizations`` realizations of every ``g_i`` on the grid and keep ``max |g_i|``.

    ``n_jobs``: joblib workers (None: the active ``parallel_config``, else all cores).
    ``batch_size``: realizations per task, rounded up to a multiple of ``CHUNK``; it changes
    only scheduling, never T. ``dtype``: precision of the GEMM (recorded). ``progress(done,
    total)`` is called after every task; ``cancel()`` is polled between tasks and a True
    answer raises :class:`CanceledError`. ``stop(T_chunk)`` (sequential sampling) sees the
    rows of every chunk in order; when it answers True the sampling ends after that chunk,
    outstanding tasks are aborted, and ``T`` is that prefix of the fixed-size run with the
    same seed (``realizations`` then counts the rows drawn, ``requested`` the cap).
    ``check`` (a stop poll, certify.base.deadline) runs in every factor column and before every
    chunk, in the tasks too (through :func:`certify.base.deadline.relay`); it raises to stop.
    """
    _validate(model, realizations, seed, dtype)
    S = int(realizations)
    t0 = time.perf_counter()
    check = _with_cancel(check, cancel)
    poll = check or (lambda: None)

    poll()
    P = grid_points(state_box, grid)
    factors = []
    with threadpool_limits(limits=1, user_api="blas"):  # the factor must not depend on threads
        for i, post in enumerate(model.outputs):
            factors.append(factor_correlation(post, P, tolerance, max_rank, output=i, check=check))
            poll()
    t1 = time.perf_counter()
    payload = _payload(factors, dtype)
    infos = tuple(dataclasses.replace(f.info, dtype=dtype) for f in factors)
    n_chunks = -(-S // CHUNK)
    sizes = [CHUNK] * (n_chunks - 1) + [S - CHUNK * (n_chunks - 1)]
    seeds = np.random.SeedSequence(int(seed)).spawn(n_chunks)
    M = len(P)
    flops = float(sum(2.0 * M * f.rank * S for f in factors))
    jobs, workers = _resolve_workers(n_jobs, flops)
    if batch_size is None:
        per_task = max(1, min(MAX_CHUNKS_PER_TASK, -(-n_chunks // (4 * workers))))
    else:
        if batch_size < 1:
            raise ValueError("batch_size must be positive")
        per_task = -(-int(batch_size) // CHUNK)
    bounds = _task_bounds(n_chunks, per_task, ramp=stop is not None and batch_size is None)

    # sequential runs usually stop long before S: their rows are kept per chunk, not preallocated
    T = np.empty((S if stop is None else 0, model.n))
    drawn: list[Array] = []
    done, stopped = 0, False
    if progress is not None:
        progress(0, S)
    with (
        threadpool_limits(limits=1, user_api="blas"),
        _broadcast(payload),
        relay(check, "montecarlo") as remote,
    ):
        # (BLAS limit: tasks may run in this process, too)
        results = joblib.Parallel(n_jobs=jobs, return_as="generator")(
            joblib.delayed(_task)(payload, sizes[a:b], seeds[a:b], dtype, remote) for a, b in bounds
        )
        try:
            for block in results:
                if stop is None:
                    T[done : done + len(block)] = block
                    done += len(block)
                else:
                    done, stopped = _feed_chunks(drawn, done, block, stop)
                if progress is not None:
                    progress(done, S)
                if stopped:
                    break
                if done < S:
                    poll()
        finally:
            with warnings.catch_warnings():  # joblib warns that the aborted tasks were unused
                warnings.simplefilter("ignore", UserWarning)
                results.close()  # aborts outstanding tasks (loky: kills them; Dask: releases)
    t2 = time.perf_counter()
    if stop is not None:
        T = np.concatenate(drawn) if drawn else np.empty((0, model.n))
        flops *= done / S
    T.setflags(write=False)
    return MonteCarloResult(
        T=T,
        grid=tuple(int(g) for g in grid),
        realizations=done,
        seed=int(seed),
        dtype=dtype,
        factors=infos,
        elapsed=t2 - t0,
        flops=flops,
        factor_seconds=t1 - t0,
        sampling_seconds=t2 - t1,
        workers=workers,
        requested=None if stop is None else S,
    )


def _with_cancel(check: Poll | None, cancel: CancelFn | None) -> Poll | None:
    """The older ``cancel()`` hook (True = stop) as a poll, combined with ``check``."""
    if cancel is None:
        return check

    def both() -> None:
        if cancel():
            raise CanceledError("Monte-Carlo sampling was canceled", "montecarlo")
        if check is not None:
            check()

    return both


def _task_bounds(n_chunks: int, per_task: int, ramp: bool) -> list[tuple[int, int]]:
    """Chunk ranges ``[a, b)`` of the tasks. ``ramp``: sizes 1, 1, 2, 2, 4, 4, … up to
    ``per_task`` chunks, so a sequential run that decides early has little work in flight."""
    bounds, a, size = [], 0, 1 if ramp else per_task
    while a < n_chunks:
        for _ in range(2 if ramp and size < per_task else 1):
            if a < n_chunks:
                bounds.append((a, min(a + size, n_chunks)))
                a = bounds[-1][1]
        size = min(per_task, 2 * size)
    return bounds


def _feed_chunks(drawn: list[Array], done: int, block: Array, stop: StopFn) -> tuple[int, bool]:
    """Append ``block`` to ``drawn`` one chunk at a time, asking ``stop`` after each; (done, stop).

    Blocks start and end on chunk boundaries, so the chunks seen here, and hence the stopping
    point, do not depend on the task sizes or the number of workers.
    """
    for a in range(0, len(block), CHUNK):
        rows = block[a : a + CHUNK]
        drawn.append(rows)
        done += len(rows)
        if stop(rows):
            return done, True
    return done, False


# --------------------------------------------------------------------------------------------
# dense exact reference (small grids, tests)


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


def sample_sup_statistics_dense(
    model: GPModel,
    state_box: ArrayLike,
    grid: Sequence[int],
    realizations: int,
    seed: int,
    *,
    batch: int = 1024,
) -> Array:
    """Reference sampler: the exact dense square root of each R_i, no truncation. (S, n)."""
    P = grid_points(state_box, grid)
    rng = np.random.default_rng(seed)
    T = np.empty((int(realizations), model.n))
    for i, post in enumerate(model.outputs):
        L = dense_factor(dense_correlation(post, P))
        for a in range(0, len(T), batch):
            b = min(a + batch, len(T))
            T[a:b, i] = np.abs(rng.standard_normal((b - a, L.shape[1])) @ L.T).max(axis=1)
    return T
