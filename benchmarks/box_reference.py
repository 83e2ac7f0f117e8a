"""An independent reference of P{max_X |g| ≤ β} for one GP output, and a regime benchmark
of the Kac–Rice box lower end against it (issue 21).

g = (f − μ)/σ is the normalized posterior error of one output of an SE-ARD GP. Where the
noise is small next to the signal (σ_n/s ≪ 1), σ dips to ≈ σ_n at every data point and g has a
narrow peak there, of width w_pj = σ(x_p)/sd(∂_j h(x_p)) ≈ (σ_n/s)·l_j along axis j (h = f − μ).
A uniform rule with spacing ≫ w_p does not see those peaks. This reference samples the
posterior of g **jointly** on

- a fine uniform grid of the box (its faces, edges and corners included), and
- a cluster around every data point in or near the box: offsets w_pj·tan(u_j), u_j on a
  midpoint grid of (−u_max, u_max) per axis (u_max = 1.45: ±8.2 widths), clipped to the box,
  plus the data point itself (clipped).

Everything here is its own code (no certify.bounds.fieldlaw / kacrice / montecarlo): the SE-ARD
kernel, the posterior covariance C(x, y) = k(x, y) − k(x, X) K_y⁻¹ k(X, y) (R&W eq. 2.24) formed
in long double (np.longdouble) with a long-double Cholesky of K_y = K + (σ_n² + jitter) I and
iterative refinement of the solve (the subtraction cancels s² against variances down to
σ_n² ≈ 10⁻¹² s²), normalized to the correlation of g, R = D⁻¹ C D⁻¹ (D = diag σ). R is factored
by a greedy pivoted Cholesky whose columns are computed on demand (never the whole M × M
matrix) until the largest residual variance is ≤ ``tol``; the residual diagonal is carried as
an independent per-point Gaussian term (unit variance kept exactly at every point; it adds
roughness, so the reference leans pessimistic — the safe side for this check).

Per realization the maximum of |g| over the point set is kept. The set is a subset of the box,
so P(max_set |g| ≤ β) ≥ P(sup_X |g| ≤ β): a certified lower end ``lo`` is disproved only if it
exceeds the one-sided Clopper–Pearson upper end of p̂ (confidence 0.999). SOUND: lo ≤ upper.

    .venv/bin/python benchmarks/box_reference.py --quick             # ≲ 60 s, the issue's cases
    .venv/bin/python benchmarks/box_reference.py --json out.json     # the regime grid (minutes)
    .venv/bin/python benchmarks/box_reference.py --cases issue       # only the issue's table
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.stats
from numpy.typing import ArrayLike, NDArray
from threadpoolctl import threadpool_limits

Array = NDArray[np.float64]
LD = NDArray[np.longdouble]

#: One-sided confidence of the Clopper–Pearson ends.
CONFIDENCE = 0.999
#: Cluster offsets w·tan(u), u ∈ (−U_MAX, U_MAX): tan(1.45) ≈ 8.2 widths.
U_MAX = 1.45
#: Cluster points per data point by dimension (a tensor of round(c^(1/n)) per axis, + centre).
CLUSTER_POINTS = {1: 64, 2: 256, 3: 512}
#: Largest residual variance of the correlation's pivoted Cholesky (unit-variance scale).
TOL = 1e-10
#: Residual variances below this are not sampled (their effect on |g| is ≤ ~5·1e-6);
#: the largest one dropped is recorded.
RESIDUAL_FLOOR = 1e-12
#: Data points whose distance outside the box is ≤ NEAR × their width (or one grid step) get a
#: cluster too (it lands on the faces after clipping).
NEAR = 10.0
#: Realizations per block of the sampler (memory: BLOCK × M float32).
BLOCK = 256


# --------------------------------------------------------------------------------------------
# the prior and the posterior, in long double


@dataclass(frozen=True)
class SEModel:
    """One output: data X (N, n), signal std s, lengthscales l (n,), diagonal σ_n² + jitter."""

    X: Array
    signal_std: float
    lengthscales: Array
    noise_var: float

    @property
    def n(self) -> int:
        return int(self.X.shape[1])

    @classmethod
    def from_posterior(cls, post: Any) -> SEModel:
        """Read X, s, l, σ_n² + jitter from a certify.model.gp.GPPosterior (nothing else of it)."""
        return cls(
            X=np.asarray(post.X, dtype=float),
            signal_std=float(post.hyper.signal_std),
            lengthscales=np.asarray(post.hyper.lengthscales, dtype=float),
            noise_var=float(post.noise_std) ** 2 + float(post.jitter),
        )


def se_kernel_ld(A: ArrayLike, B: ArrayLike, s: float, l: Array) -> LD:
    """k(a, b) = s² exp(−½ Σ_j (a_j − b_j)²/l_j²) (R&W eq. 5.1), in long double, by differences
    (no |a|² + |b|² − 2a·b cancellation)."""
    a = np.asarray(A, dtype=np.longdouble) / np.asarray(l, dtype=np.longdouble)
    b = np.asarray(B, dtype=np.longdouble) / np.asarray(l, dtype=np.longdouble)
    d2 = np.zeros((len(a), len(b)), dtype=np.longdouble)
    for j in range(a.shape[1]):
        d2 += (a[:, j, None] - b[None, :, j]) ** 2
    return np.longdouble(s) ** 2 * np.exp(-0.5 * d2)


def se_kernel_dx_ld(A: ArrayLike, B: ArrayLike, s: float, l: Array, j: int) -> LD:
    """∂k(a, b)/∂a_j = −(a_j − b_j)/l_j² · k(a, b)."""
    a = np.asarray(A, dtype=np.longdouble)
    b = np.asarray(B, dtype=np.longdouble)
    lj2 = np.longdouble(l[j]) ** 2
    return -(a[:, j, None] - b[None, :, j]) / lj2 * se_kernel_ld(A, B, s, l)


def cholesky_ld(A: LD) -> LD:
    """Lower Cholesky factor of a symmetric positive-definite matrix, column by column in long
    double: L_jj = √(A_jj − Σ_k L_jk²), L_ij = (A_ij − Σ_k L_ik L_jk)/L_jj."""
    N = len(A)
    L = np.zeros_like(A, dtype=np.longdouble)
    for j in range(N):
        d = A[j, j] - L[j, :j] @ L[j, :j]
        if not d > 0:
            raise np.linalg.LinAlgError(f"K_y is not positive definite in long double (pivot {j})")
        L[j, j] = np.sqrt(d)
        L[j + 1 :, j] = (A[j + 1 :, j] - L[j + 1 :, :j] @ L[j, :j]) / L[j, j]
    return L


def cho_solve_ld(L: LD, B: LD) -> LD:
    """(L Lᵀ)⁻¹ B by forward and back substitution in long double."""
    N = len(L)
    Y = np.empty_like(B, dtype=np.longdouble)
    for i in range(N):
        Y[i] = (B[i] - L[i, :i] @ Y[:i]) / L[i, i]
    Z = np.empty_like(Y)
    for i in range(N - 1, -1, -1):
        Z[i] = (Y[i] - L[i + 1 :, i] @ Z[i + 1 :]) / L[i, i]
    return Z


def refined_solve_ld(A: LD, L: LD, B: LD, steps: int = 1) -> LD:
    """A⁻¹ B with ``steps`` of iterative refinement: X ← X + A⁻¹(B − A X), residual in long
    double (Wilkinson; the factor's rounding error is contracted by cond(A)·ε_ld per step)."""
    Xs = cho_solve_ld(L, B)
    for _ in range(steps):
        Xs = Xs + cho_solve_ld(L, B - A @ Xs)
    return Xs


def gram_ld(model: SEModel) -> LD:
    """K_y = k(X, X) + (σ_n² + jitter) I in long double."""
    K = se_kernel_ld(model.X, model.X, model.signal_std, model.lengthscales)
    return K + np.longdouble(model.noise_var) * np.eye(len(model.X), dtype=np.longdouble)


@dataclass(frozen=True, eq=False)
class PosteriorLD:
    """The posterior covariance of h = f − μ on a point set P (M, n), in long double, written
    around anchors so that nothing of size s² cancels near a data point.

    Every point x has an anchor a_x (its nearest data point within ANCHOR_RADIUS
    lengthscales; φ_x = 1) or none (φ_x = 0, a_x := x). With Δh_x = h(x) − φ_x h(a_x),
    σ² = σ_n² + jitter, K_y = K + σ² I, and Δk_x = k(x, X) − φ_x k(a_x, X):

        C(x, y) = φ_xφ_y Cov(h_a, h_b) + φ_y Cov(Δh_x, h_b) + φ_x Cov(h_a, Δh_y)
                  + Cov(Δh_x, Δh_y),                                     (a = a_x, b = a_y)
        Cov(h_a, h_b)  = σ² δ_ab − σ⁴ (K_y⁻¹)_ab       (C(X, X) = K − K K_y⁻¹ K = σ²(I − σ² K_y⁻¹))
        Cov(Δh_x, h_b) = σ² (K_y⁻¹ Δk_x)_b              (K_y⁻¹ k(X, b) = e_b − σ² K_y⁻¹ e_b)
        Cov(Δh_x, Δh_y) = Δ²k(x, y) − Δk_xᵀ K_y⁻¹ Δk_y,

    with Δ²k the prior covariance of the increments by expm1 (module function
    :func:`increment_kernel_ld`). Each term is of the size of its own result: at a point w
    from a data point the covariance ~ σ_n² is formed from terms ~ σ_n², not from s² − s²."""

    model: SEModel
    P: Array
    anchor: NDArray[np.int64]  # (M,) index into X, −1: none
    Dk: LD  # (M, N) Δk_x
    W: LD  # (N, M) K_y⁻¹ Δk_x
    Kinv: LD  # (N, N) K_y⁻¹
    var: LD  # (M,) C(x, x)

    def column(self, i: int) -> LD:
        """C(P, P_i) (M,) in long double."""
        m = self.model
        s2 = np.longdouble(m.noise_var)
        a, b = self.anchor, int(self.anchor[i])
        col = increment_kernel_ld(m, self.P, a, self.P[i], b) - self.Dk @ self.W[:, i]
        has = a >= 0
        if b >= 0:  # φ_y Cov(Δh_x, h_b) and φ_xφ_y Cov(h_a, h_b)
            col += s2 * self.W[b, :]
            col[has] += s2 * (a[has] == b) - s2 * s2 * self.Kinv[a[has], b]
        col[has] += s2 * self.W[a[has], i]  # φ_x Cov(h_a, Δh_y)
        return col

    def correlation_column(self, i: int) -> Array:
        """R(P, P_i) = C(P, P_i)/(σ(P) σ(P_i)) (M,), the correlation of g."""
        sd = np.sqrt(self.var)
        return np.asarray(self.column(i) / (sd * sd[i]), dtype=float)

    def covariance(self) -> LD:
        """The whole C(P, P) (M, M) — only for small sets (tests)."""
        return np.stack([self.column(i) for i in range(len(self.P))], axis=1)


#: Points within this many lengthscales (scaled distance) of a data point are anchored to it.
ANCHOR_RADIUS = 2.0


def anchors(model: SEModel, P: Array) -> NDArray[np.int64]:
    """The nearest data point of every point if within ANCHOR_RADIUS (scaled), else −1."""
    l = model.lengthscales
    out = np.full(len(P), -1, dtype=np.int64)
    for a in range(0, len(P), 4096):
        d2 = (((P[a : a + 4096, None, :] - model.X[None, :, :]) / l) ** 2).sum(axis=-1)
        j = np.argmin(d2, axis=1)
        ok = d2[np.arange(len(j)), j] <= ANCHOR_RADIUS**2
        out[a : a + 4096] = np.where(ok, j, -1)
    return out


def increment_kernel_ld(
    model: SEModel, P: Array, anchor: NDArray[np.int64], y: Array, b: int
) -> LD:
    """Δ²k(x, y) = Cov_prior(f(x) − φ_x f(a_x), f(y) − φ_y f(b)) for every x in P, one y.

    In lengthscale units, D = a_x − a_y, u = x − a_x, v = y − a_y (a := the point itself when
    there is no anchor, so u = 0): k(x, y) = s² e(D) e^γ, k(x, b) = s² e(D) e^α,
    k(a, y) = s² e(D) e^β, k(a, b) = s² e(D), e(D) = exp(−|D|²/2), α = −D·u − |u|²/2,
    β = D·v − |v|²/2, γ = α + β + u·v, so
      both anchored: s² e(D) [expm1(α) expm1(β) + e^{α+β} expm1(u·v)],
      x only: s² e(D) expm1(α), y only: s² e(D) expm1(β), neither: k(x, y)."""
    l = np.asarray(model.lengthscales, dtype=np.longdouble)
    X = np.asarray(model.X, dtype=np.longdouble)
    Pl = np.asarray(P, dtype=np.longdouble)
    has = anchor >= 0
    base = np.where(has[:, None], X[np.maximum(anchor, 0)], Pl)
    u = (Pl - base) / l
    yb = X[b] if b >= 0 else np.asarray(y, dtype=np.longdouble)
    v = (np.asarray(y, dtype=np.longdouble) - yb) / l
    D = (base - yb) / l
    eD = np.exp(-0.5 * np.sum(D * D, axis=1))
    alpha = -np.sum(D * u, axis=1) - 0.5 * np.sum(u * u, axis=1)
    beta = D @ v - 0.5 * (v @ v)
    s2 = np.longdouble(model.signal_std) ** 2
    if b >= 0:
        uv = u @ v
        both = np.expm1(alpha) * np.expm1(beta) + np.exp(alpha + beta) * np.expm1(uv)
        bracket = np.where(has, both, np.expm1(beta))
    else:
        bracket = np.where(has, np.expm1(alpha), np.longdouble(1.0))
    return s2 * eD * bracket


def kernel_increments_ld(model: SEModel, P: Array, anchor: NDArray[np.int64]) -> LD:
    """Δk_x = k(x, X) − φ_x k(a_x, X) (M, N): s² e(a_x − X_j) expm1(−(a_x − X_j)·u − |u|²/2)
    in lengthscale units (u = x − a_x), or k(x, X) without an anchor."""
    l = np.asarray(model.lengthscales, dtype=np.longdouble)
    X = np.asarray(model.X, dtype=np.longdouble)
    Pl = np.asarray(P, dtype=np.longdouble)
    has = anchor >= 0
    base = np.where(has[:, None], X[np.maximum(anchor, 0)], Pl)
    u = (Pl - base) / l  # (M, n)
    D = (base[:, None, :] - X[None, :, :]) / l  # (M, N, n)
    eD = np.exp(-0.5 * np.sum(D * D, axis=-1))
    alpha = -np.einsum("mjn,mn->mj", D, u) - 0.5 * np.sum(u * u, axis=1)[:, None]
    bracket = np.where(has[:, None], np.expm1(alpha), np.longdouble(1.0))
    return np.longdouble(model.signal_std) ** 2 * eD * bracket


def posterior_ld(model: SEModel, P: ArrayLike, refine: int = 1) -> PosteriorLD:
    """The anchored long-double posterior on the points P (see :class:`PosteriorLD`); K_y⁻¹ by a
    long-double Cholesky with ``refine`` steps of iterative refinement."""
    P = np.ascontiguousarray(P, dtype=float)
    A = gram_ld(model)
    L = cholesky_ld(A)
    N = len(A)
    Kinv = refined_solve_ld(A, L, np.eye(N, dtype=np.longdouble), refine)
    Kinv = 0.5 * (Kinv + Kinv.T)
    a = anchors(model, P)
    Dk = kernel_increments_ld(model, P, a)
    W = refined_solve_ld(A, L, np.ascontiguousarray(Dk.T), refine)
    s2 = np.longdouble(model.noise_var)
    has = a >= 0
    idx = np.arange(len(P))
    # C(x, x) = φ(σ² − σ⁴ K_y⁻¹_aa) + 2φ σ² (K_y⁻¹ Δk_x)_a + Δ²k(x, x) − Δk_xᵀ K_y⁻¹ Δk_x
    u2 = np.sum(
        ((P - np.where(has[:, None], model.X[np.maximum(a, 0)], P)) / model.lengthscales) ** 2,
        axis=1,
    ).astype(np.longdouble)
    sig2 = np.longdouble(model.signal_std) ** 2
    d2k = np.where(has, -2.0 * sig2 * np.expm1(-0.5 * u2), sig2)
    var = d2k - np.einsum("ij,ji->i", Dk, W)
    var[has] += s2 - s2 * s2 * Kinv[a[has], a[has]] + 2.0 * s2 * W[a[has], idx[has]]
    if not np.all(var > 0):
        raise ValueError("the posterior variance is not positive at every point of the set")
    return PosteriorLD(model, P, a, Dk, W, Kinv, var)


def plain_covariance_ld(model: SEModel, A: ArrayLike, B: ArrayLike, refine: int = 1) -> LD:
    """C(A, B) = k(A, B) − k(A, X) K_y⁻¹ k(X, B) directly (R&W eq. 2.24), for the tests."""
    Ky = gram_ld(model)
    L = cholesky_ld(Ky)
    kA = se_kernel_ld(A, model.X, model.signal_std, model.lengthscales)
    kB = se_kernel_ld(B, model.X, model.signal_std, model.lengthscales)
    V = refined_solve_ld(Ky, L, np.ascontiguousarray(kB.T), refine)
    return se_kernel_ld(A, B, model.signal_std, model.lengthscales) - kA @ V


def derivative_sd(model: SEModel, x: ArrayLike, refine: int = 1) -> Array:
    """sd(∂_j h(x)) (len x, n): Var ∂_j h = s²/l_j² − ∂_j k(x, X) K_y⁻¹ ∂_j k(X, x)
    (∂_a ∂_b k(a, b) at a = b is s²/l_j²)."""
    x = np.atleast_2d(np.asarray(x, dtype=float))
    A = gram_ld(model)
    L = cholesky_ld(A)
    out = np.empty((len(x), model.n))
    for j in range(model.n):
        D = se_kernel_dx_ld(x, model.X, model.signal_std, model.lengthscales, j)  # (M, N)
        W = refined_solve_ld(A, L, np.ascontiguousarray(D.T), refine)
        prior = np.longdouble(model.signal_std) ** 2 / np.longdouble(model.lengthscales[j]) ** 2
        out[:, j] = np.sqrt(np.maximum(np.asarray(prior - np.einsum("ij,ji->i", D, W)), 0.0))
    return out


# --------------------------------------------------------------------------------------------
# the point set


def box_grid(box: Array, per_axis: int) -> Array:
    """Uniform tensor grid with ``per_axis`` points per axis, both ends included."""
    axes = [np.linspace(lo, hi, per_axis) for lo, hi in box]
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([m.ravel() for m in mesh], axis=1)


def local_widths(model: SEModel, centres: Array, refine: int = 1) -> Array:
    """w_pj = σ(x_p)/sd(∂_j h(x_p)) (len centres, n), the width of the peak of g at x_p
    (posterior σ and posterior derivative sd, both from this module's long-double posterior)."""
    sigma = np.sqrt(np.asarray(posterior_ld(model, centres, refine).var, dtype=float))
    return sigma[:, None] / derivative_sd(model, centres, refine)


def near_box(X: Array, box: Array, reach: Array) -> NDArray[np.bool_]:
    """Points whose distance outside the box along every axis j is ≤ reach[:, j]."""
    below = np.maximum(box[:, 0][None, :] - X, 0.0)
    above = np.maximum(X - box[:, 1][None, :], 0.0)
    return np.all(np.maximum(below, above) <= reach, axis=1)


def cluster_offsets(n: int, points: int, u_max: float = U_MAX) -> Array:
    """Unit offsets tan(u) on a tensor midpoint grid of u ∈ (−u_max, u_max), with
    m = round(points^(1/n)) values per axis, plus the centre (0, …, 0): shape (m^n + 1, n)."""
    m = max(2, round(points ** (1.0 / n)))
    u = -u_max + (np.arange(m) + 0.5) * (2.0 * u_max / m)
    t = np.tan(u)
    mesh = np.meshgrid(*([t] * n), indexing="ij")
    grid = np.stack([g.ravel() for g in mesh], axis=1)
    return np.vstack([np.zeros((1, n)), grid])


def clusters(centres: Array, widths: Array, box: Array, points: int, u_max: float = U_MAX) -> Array:
    """x_p + w_p ∘ tan(u) for every centre, clipped to the box."""
    off = cluster_offsets(box.shape[0], points, u_max)
    width = np.minimum(widths, np.ptp(box, axis=1)[None, :])  # wider than the box is no use
    pts = centres[:, None, :] + width[:, None, :] * off[None, :, :]
    pts = pts.reshape(-1, box.shape[0])
    return np.clip(pts, box[:, 0], box[:, 1])


@dataclass(frozen=True)
class PointSet:
    points: Array  # (M, n), unique
    grid_points: int
    cluster_centres: int
    widths: Array  # (cluster_centres, n)


def point_set(
    model: SEModel,
    box: Array,
    grid: int,
    cluster_points: int,
    u_max: float = U_MAX,
    refine: int = 1,
) -> PointSet:
    """The uniform grid plus a cluster around every data point in or near the box."""
    G = box_grid(box, grid)
    step = np.ptp(box, axis=1) / max(grid - 1, 1)
    W = local_widths(model, model.X, refine)
    near = near_box(model.X, box, np.maximum(NEAR * W, step[None, :]))
    C = (
        clusters(model.X[near], W[near], box, cluster_points, u_max)
        if cluster_points > 0 and near.any()
        else np.empty((0, len(box)))
    )
    pts = np.unique(np.vstack([G, C]), axis=0)
    return PointSet(pts, len(G), int(near.sum()), W[near])


# --------------------------------------------------------------------------------------------
# the factor and the sampler


@dataclass(frozen=True)
class Factor:
    """R ≈ F Fᵀ + diag(residual) on the set (F: (M, rank)); unit diagonal exactly.
    ``most_negative``: the most negative residual diagonal met before clamping it to 0 (a sign
    of an indefinite R, i.e. of rounding in R above the tolerance; ≈ 0 when all is well)."""

    F: Array
    residual: Array
    tol: float
    most_negative: float = 0.0

    @property
    def rank(self) -> int:
        return int(self.F.shape[1])


def pivoted_cholesky(
    column: Callable[[int], Array], M: int, tol: float = TOL, max_rank: int | None = None
) -> Factor:
    """Greedy pivoted Cholesky of a unit-diagonal PSD matrix given by its columns: pivot the
    largest residual diagonal d_p, F_k = (R_p − F Fᵀ_p)/√d_p, d ← d − F_k², until max d ≤ tol."""
    max_rank = M if max_rank is None else min(M, max_rank)
    d = np.ones(M)
    Ft = np.empty((0, M))  # rows are the factor's columns (contiguous for the updates)
    r = 0
    neg = 0.0
    for k in range(max_rank):
        p = int(np.argmax(d))
        if d[p] <= tol:
            break
        if k == len(Ft):  # grow in chunks
            G = np.empty((min(max_rank, max(64, 2 * k)), M))
            G[:k] = Ft[:k]
            Ft = G
        c = column(p) - Ft[:k, p] @ Ft[:k]
        Ft[k] = c / math.sqrt(d[p])
        d -= Ft[k] ** 2
        d[p] = 0.0
        neg = min(neg, float(d.min()))
        np.maximum(d, 0.0, out=d)
        r = k + 1
    return Factor(np.ascontiguousarray(Ft[:r].T), d, tol, neg)


def factor_error(column: Callable[[int], Array], factor: Factor, columns: Sequence[int]) -> float:
    """max |R_ij − (F Fᵀ + diag residual)_ij| over the given columns j (an a-posteriori check)."""
    err = 0.0
    for j in columns:
        approx = factor.F @ factor.F[j]
        approx[j] += factor.residual[j]
        err = max(err, float(np.max(np.abs(column(int(j)) - approx))))
    return err


def sample_maxima(
    factor: Factor,
    realizations: int,
    seed: int,
    *,
    absolute: bool = True,
    residual_floor: float = RESIDUAL_FLOOR,
    block: int = BLOCK,
) -> Array:
    """max over the set of |g| (or g) per realization: g = F z + √residual ∘ e, z, e iid N(0, 1)
    (float32 products; the correlation is reproduced to ~1e-7)."""
    rng = np.random.default_rng(seed)
    Ft = np.ascontiguousarray(factor.F.T, dtype=np.float32)
    keep = np.flatnonzero(factor.residual > residual_floor)
    sd = np.sqrt(factor.residual[keep]).astype(np.float32)
    out = np.empty(realizations)
    for a in range(0, realizations, block):
        b = min(a + block, realizations)
        Z = rng.standard_normal((b - a, factor.rank), dtype=np.float32)
        A = Z @ Ft
        if len(keep):
            A[:, keep] += rng.standard_normal((b - a, len(keep)), dtype=np.float32) * sd
        if absolute:
            np.abs(A, out=A)
        out[a:b] = A.max(axis=1)
    return out


# --------------------------------------------------------------------------------------------
# the reference


def clopper_pearson_one_sided(
    k: int, S: int, confidence: float = CONFIDENCE
) -> tuple[float, float]:
    """One-sided Clopper–Pearson ends, each at ``confidence``: lower = B⁻¹(δ; k, S − k + 1),
    upper = B⁻¹(1 − δ; k + 1, S − k) (δ = 1 − confidence; scipy.stats.beta)."""
    delta = 1.0 - confidence
    lo = 0.0 if k == 0 else float(scipy.stats.beta.ppf(delta, k, S - k + 1))
    hi = 1.0 if k == S else float(scipy.stats.beta.isf(delta, k + 1, S - k))
    return lo, hi


@dataclass(frozen=True)
class Estimate:
    beta: float
    p: float
    lo: float
    hi: float
    k: int
    S: int


@dataclass(frozen=True, eq=False)
class Reference:
    """Sorted maxima of |g| over the set, and how they were made."""

    maxima: Array
    points: int
    grid_points: int
    cluster_centres: int
    min_width: float
    rank: int
    max_residual: float
    dropped_residual: float
    min_sigma_over_s: float
    seconds: float
    factor_error: float = 0.0  # max |R − F Fᵀ − diag residual| on 16 checked columns
    most_negative: float = 0.0  # see Factor.most_negative
    info: dict[str, Any] = field(default_factory=dict)

    def estimate(self, beta: float, confidence: float = CONFIDENCE) -> Estimate:
        """p̂ = #{max ≤ β}/S with its one-sided CP ends."""
        S = len(self.maxima)
        k = int(np.searchsorted(self.maxima, beta, side="right"))
        lo, hi = clopper_pearson_one_sided(k, S, confidence)
        return Estimate(float(beta), k / S, lo, hi, k, S)

    def quantile(self, level: float) -> float:
        """The smallest sample maximum β with p̂(β) ≥ level."""
        S = len(self.maxima)
        return float(self.maxima[min(S - 1, max(0, math.ceil(level * S) - 1))])


def reference(
    model: SEModel,
    box: ArrayLike,
    *,
    grid: int,
    cluster_points: int | None = None,
    realizations: int = 20_000,
    seed: int = 0,
    tol: float = TOL,
    u_max: float = U_MAX,
    refine: int = 1,
    max_rank: int | None = None,
    absolute: bool = True,
) -> Reference:
    """P{max_set |g| ≤ β} for one output on the grid + near-data clusters (module docstring)."""
    t0 = time.perf_counter()
    box = np.asarray(box, dtype=float)
    n = len(box)
    cp = CLUSTER_POINTS.get(n, 512) if cluster_points is None else int(cluster_points)
    ps = point_set(model, box, grid, cp, u_max, refine)
    post = posterior_ld(model, ps.points, refine)
    fac = pivoted_cholesky(post.correlation_column, len(ps.points), tol, max_rank)
    check = np.random.default_rng(seed + 99).choice(len(ps.points), min(8, len(ps.points)), False)
    worst = np.argsort(fac.residual)[-8:]  # and the columns left with the largest residual
    ferr = factor_error(post.correlation_column, fac, [*check.tolist(), *worst.tolist()])
    maxima = np.sort(sample_maxima(fac, realizations, seed, absolute=absolute))
    dropped = fac.residual[fac.residual <= RESIDUAL_FLOOR]
    sig = np.sqrt(np.asarray(post.var, dtype=float)) / model.signal_std
    return Reference(
        maxima=maxima,
        points=len(ps.points),
        grid_points=ps.grid_points,
        cluster_centres=ps.cluster_centres,
        min_width=float(ps.widths.min()) if ps.widths.size else math.inf,
        rank=fac.rank,
        max_residual=float(fac.residual.max()),
        dropped_residual=float(dropped.max()) if dropped.size else 0.0,
        min_sigma_over_s=float(sig.min()),
        seconds=time.perf_counter() - t0,
        factor_error=ferr,
        most_negative=fac.most_negative,
    )


# --------------------------------------------------------------------------------------------
# the regime benchmark


@dataclass(frozen=True)
class Case:
    """One model and box; ``build`` returns (X, Y (N, outputs), hyperparameters, noise, box)."""

    name: str
    n: int
    noise_ratio: float  # σ_n/s (of the first output)
    design: str
    levels: tuple[float, ...]
    build: Callable[[], tuple[Array, Array, list[tuple[float, tuple[float, ...]]], float, Array]]
    grid: int
    cluster_points: int | None = None
    tags: tuple[str, ...] = ()


def gp_model(
    X: Array, Y: Array, hypers: Sequence[tuple[float, tuple[float, ...]]], noise: float
) -> Any:
    """certify.model.gp's model with fixed hyperparameters (no fit): GPPosterior.condition per
    output."""
    from certify.model.gp import GPModel, GPPosterior, Hyperparameters

    return GPModel(
        tuple(
            GPPosterior.condition(X, Y[:, i], Hyperparameters(s, tuple(l)), noise)
            for i, (s, l) in enumerate(hypers)
        )
    )


def truth(X: Array) -> Array:
    """A smooth test function (the law of g does not depend on y)."""
    return np.sin(X).sum(axis=1, keepdims=True)


def quadrature_axis_nodes(box: Array) -> list[Array]:
    """Per axis, the 1-D positions of the Kac–Rice rule's interior nodes at its defaults
    (certify.bounds.faces.face_rule on the interior stratum); if that API is not there any more, a
    composite 3-node Gauss–Legendre rule on 32 cells per axis (the defaults of today)."""
    n = len(box)
    try:
        from certify.bounds import faces, kacrice

        st = next(s for s in faces.strata(n) if s.dimension == n)
        x, _ = faces.face_rule(box, st, kacrice.CELLS[n][n], kacrice.NODES_PER_CELL[n])
        return [np.unique(x[:, j]) for j in range(n)]
    except (AttributeError, ImportError, KeyError, TypeError, ValueError, StopIteration):
        z, _ = np.polynomial.legendre.leggauss(3)
        out = []
        for lo, hi in box:
            e = np.linspace(lo, hi, 33)
            mid, half = 0.5 * (e[:-1] + e[1:]), 0.5 * np.diff(e)
            out.append(np.sort((mid[:, None] + half[:, None] * z[None, :]).ravel()))
        return out


def snap(X: Array, box: Array, where: str) -> Array:
    """Move every point to the nearest quadrature node ('on') or to the midpoint of the two
    nodes around it ('between') along every axis; 'free' leaves them."""
    if where == "free":
        return X
    nodes = quadrature_axis_nodes(box)
    out = X.copy()
    for j, t in enumerate(nodes):
        i = np.clip(np.searchsorted(t, X[:, j]), 1, len(t) - 1)
        a, b = t[i - 1], t[i]
        if where == "on":
            out[:, j] = np.where(X[:, j] - a < b - X[:, j], a, b)
        else:
            out[:, j] = 0.5 * (a + b)
    return np.unique(out, axis=0)


def design_points(design: str, n: int, N: int, box: Array, rng: np.random.Generator) -> Array:
    """random: uniform; lattice: m^n centred lattice (m = round(N^(1/n))); clustered: 3 clumps of
    ≈ N/3 points with spread 4 % of the width."""
    lo, w = box[:, 0], np.ptp(box, axis=1)
    if design == "random":
        return lo + w * rng.uniform(size=(N, n))
    if design == "lattice":
        m = max(2, round(N ** (1.0 / n)))
        t = (np.arange(m) + 0.5) / m
        mesh = np.meshgrid(*([t] * n), indexing="ij")
        return lo + w * np.stack([g.ravel() for g in mesh], axis=1)
    if design == "clustered":
        centres = lo + w * rng.uniform(0.15, 0.85, size=(3, n))
        per = -(-N // 3)
        pts = centres[:, None, :] + 0.04 * w * rng.standard_normal((3, per, n))
        return np.clip(pts.reshape(-1, n)[:N], lo, lo + w)
    raise ValueError(f"unknown design {design!r}")


def move_outside(X: Array, box: Array, distance: Array) -> Array:
    """For every face of the box, the data point nearest to it is moved to ``distance[j]``
    outside it along its axis (data 'just outside' the box)."""
    out = X.copy()
    for j in range(len(box)):
        i = int(np.argmin(out[:, j]))
        out[i, j] = box[j, 0] - distance[j]
        i = int(np.argmax(out[:, j]))
        out[i, j] = box[j, 1] + distance[j]
    return out


def synthetic(
    n: int, design: str, N: int, ratio: float, lscale: float, where: str, placement: str, seed: int
) -> Callable[[], tuple[Array, Array, list[tuple[float, tuple[float, ...]]], float, Array]]:
    """A builder for a box [0, 10]^n, s = 1, l = lscale·10 per axis, σ_n = ratio."""

    def build() -> tuple[Array, Array, list[tuple[float, tuple[float, ...]]], float, Array]:
        box = np.array([[0.0, 10.0]] * n)
        rng = np.random.default_rng(seed)
        X = snap(design_points(design, n, N, box, rng), box, where)
        if placement == "outside":
            X = move_outside(X, box, np.full(n, 3.0 * ratio * lscale * 10.0))
        return X, truth(X), [(1.0, (lscale * 10.0,) * n)], ratio, box

    return build


PAPER_HYPER = [(316.0, (2.9, 177.0)), (25.3, (1.67, 50.5))]  # benchmarks/box_validity.py


def paper_build() -> tuple[Array, Array, list[tuple[float, tuple[float, ...]]], float, Array]:
    from certify.control import systems

    sysm = systems.get_system("paper")
    X, Y = sysm.generate_dataset(50, seed=0)
    return X, Y, list(PAPER_HYPER), float(sysm.noise_std), np.asarray(sysm.state, dtype=float)


def issue_cases(levels: tuple[float, ...] = (0.9, 0.99, 0.999)) -> list[Case]:
    """The cases of issue 21's table (and the paper's case study)."""

    def one_d(ratio: float) -> Callable[..., Any]:
        def build() -> tuple[Array, Array, list[tuple[float, tuple[float, ...]]], float, Array]:
            X = np.linspace(0.0, 10.0, 9)[:, None]
            return X, truth(X), [(1.0, (1.0,))], ratio, np.array([[0.0, 10.0]])

        return build

    def two_d(design: str) -> Callable[..., Any]:
        def build() -> tuple[Array, Array, list[tuple[float, tuple[float, ...]]], float, Array]:
            box = np.array([[0.0, 10.0], [0.0, 10.0]])
            rng = np.random.default_rng(0)
            X = design_points(design, 2, 30 if design == "random" else 36, box, rng)
            return X, truth(X), [(1.0, (10.0 / 6, 10.0 / 6))], 1e-4, box

        return build

    return [
        Case("issue-1d-9pts", 1, 1e-5, "9 equispaced", levels, one_d(1e-5), 2001),
        Case("issue-1d-9pts", 1, 1e-4, "9 equispaced", levels, one_d(1e-4), 2001),
        Case("issue-2d-random30", 2, 1e-4, "30 random", levels, two_d("random"), 81),
        Case("issue-2d-lattice6", 2, 1e-4, "6x6 lattice", levels, two_d("lattice"), 81),
        Case("paper", 2, 0.01 / 316.0, "paper N=50", levels, paper_build, 101),
    ]


def regime_cases(levels: tuple[float, ...] = (0.9, 0.99, 0.999)) -> list[Case]:
    """n × σ_n/s × design (between nodes, inside), plus on-node and outside variants."""
    plan = {1: (8, 0.1, 2001), 2: (25, 1.0 / 6, 61), 3: (20, 0.5, 15)}
    cases = []
    for n, (N, ls, grid) in plan.items():
        for ratio in (1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1):
            for design in ("random", "lattice", "clustered"):
                b = synthetic(n, design, N, ratio, ls, "between", "inside", seed=n)
                cases.append(Case(f"{n}d-{design}", n, ratio, design, levels, b, grid))
        for ratio in (1e-5, 1e-3):
            for where, placement in (("on", "inside"), ("between", "outside")):
                b = synthetic(n, "random", N, ratio, ls, where, placement, seed=n)
                tag = f"{where}-nodes" if placement == "inside" else "outside"
                cases.append(Case(f"{n}d-random-{tag}", n, ratio, "random", levels, b, grid))
    return cases


@dataclass(frozen=True)
class Row:
    case: str
    n: int
    output: int
    noise_ratio: float
    design: str
    level: float
    beta: float
    certified: float | None  # None: refused
    p: float
    lo: float
    hi: float
    sound: bool
    gap: float | None
    rank: int
    points: int


def certified_ends(model: Any, box: Array, betas: Sequence[float]) -> list[list[float]] | str:
    """max(0, 1 − 2B_i(β)) per output and β from certify.bounds.kacrice.box_bound, or the
    refusal."""
    from certify.base.errors import BoxBoundError
    from certify.bounds import kacrice

    try:
        bb = kacrice.box_bound(model, box, float(min(betas)), n_jobs=1)
    except BoxBoundError as e:
        return f"refused: {e}"
    return [[max(0.0, 1.0 - o.sup_abs_exceedance(float(b))) for b in betas] for o in bb.outputs]


def run_case(case: Case, realizations: int, seed: int = 1) -> tuple[list[Row], dict[str, Any]]:
    X, Y, hypers, noise, box = case.build()
    model = gp_model(X, Y, hypers, noise)
    refs = []
    t0 = time.perf_counter()
    for i, post in enumerate(model.outputs):
        refs.append(
            reference(
                SEModel.from_posterior(post),
                box,
                grid=case.grid,
                cluster_points=case.cluster_points,
                realizations=realizations,
                seed=seed + i,
            )
        )
    t_ref = time.perf_counter() - t0
    betas = [[r.quantile(q) for q in case.levels] for r in refs]
    t1 = time.perf_counter()
    cert = certified_ends(model, box, [b for bs in betas for b in bs])
    t_kr = time.perf_counter() - t1
    rows = []
    for i, r in enumerate(refs):
        for j, q in enumerate(case.levels):
            beta = betas[i][j]
            e = r.estimate(beta)
            if isinstance(cert, str):
                c = None
            else:
                # box_bound was asked at every β of every output; pick output i at its own β
                c = cert[i][i * len(case.levels) + j]
            rows.append(
                Row(
                    case.name,
                    case.n,
                    i,
                    noise / hypers[i][0],
                    case.design,
                    q,
                    beta,
                    c,
                    e.p,
                    e.lo,
                    e.hi,
                    c is None or c <= e.hi,
                    None if c is None else e.p - c,
                    r.rank,
                    r.points,
                )
            )
    info = {
        "case": case.name,
        "N": len(X),
        "reference_seconds": t_ref,
        "kacrice_seconds": t_kr,
        "refused": cert if isinstance(cert, str) else None,
        "jitter": [float(p.jitter) for p in model.outputs],
        "noise_std": float(noise),
        "references": [
            {k: v for k, v in dataclasses.asdict(r).items() if k not in ("maxima", "info")}
            for r in refs
        ],
    }
    return rows, info


HEADER = (
    "| case | n | out | σ_n/s | design | level | β | certified | reference p̂ [CP 0.999] "
    "| sound | gap | rank / points |"
)


def format_row(r: Row) -> str:
    cert = "refused" if r.certified is None else f"{r.certified:.5f}"
    gap = "" if r.gap is None else f"{r.gap:+.5f}"
    return (
        f"| {r.case} | {r.n} | {r.output} | {r.noise_ratio:.0e} | {r.design} | {r.level} | "
        f"{r.beta:.4f} | {cert} | {r.p:.5f} [{r.lo:.5f}, {r.hi:.5f}] | "
        f"{'yes' if r.sound else 'NO'} | {gap} | {r.rank} / {r.points} |"
    )


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="three issue cases, few samples")
    ap.add_argument("--cases", choices=("all", "issue", "regime"), default="all")
    ap.add_argument("--realizations", type=int, default=None)
    ap.add_argument("--match", default="", help="only cases whose name contains this")
    ap.add_argument("--json", default=None, help="write the rows and case details here")
    a = ap.parse_args(argv)
    cases: list[Case]
    if a.quick:  # the 1-D issue cases and the 2-D lattice on a coarser grid
        cases = [c for c in issue_cases() if c.n == 1 or c.name == "issue-2d-lattice6"]
        cases = [dataclasses.replace(c, grid=min(c.grid, 61 if c.n > 1 else 2001)) for c in cases]
        S = a.realizations or 2_000  # a smoke run: the Kac–Rice side dominates, not the sample
    else:
        cases = []
        if a.cases in ("all", "issue"):
            cases += issue_cases()
        if a.cases in ("all", "regime"):
            cases += regime_cases()
        S = a.realizations or 20_000
    cases = [c for c in cases if a.match in c.name]
    t0, c0 = time.perf_counter(), time.process_time()
    rows: list[Row] = []
    infos = []
    print(f"{S} realizations per output; one-sided Clopper–Pearson at {CONFIDENCE}")
    print(HEADER)
    print("|---" * 12 + "|")
    with threadpool_limits(limits=1, user_api="blas"):
        for c in cases:
            rs, info = run_case(c, S)
            rows += rs
            infos.append(info)
            for r in rs:
                print(format_row(r), flush=True)
    total, cpu = time.perf_counter() - t0, time.process_time() - c0
    unsound = sum(not r.sound for r in rows)
    refused = sum(r.certified is None for r in rows)
    print(f"unsound rows: {unsound} of {len(rows)}; refused rows: {refused}")
    print(
        f"total time {total:.1f} s wall, {cpu:.1f} s CPU (references "
        f"{sum(i['reference_seconds'] for i in infos):.1f} s, kacrice "
        f"{sum(i['kacrice_seconds'] for i in infos):.1f} s wall)"
    )
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(
                {
                    "rows": [dataclasses.asdict(r) for r in rows],
                    "cases": infos,
                    "seconds": total,
                    "cpu_seconds": cpu,
                },
                fh,
                indent=1,
                default=float,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
