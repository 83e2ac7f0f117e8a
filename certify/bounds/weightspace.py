"""The box bound's field law at large N from a low-rank prior, and its inflation (§8).

The exact law at a node costs m·N² long-double-accurate operations
(``certify.bounds.fieldlaw``), 5 ms at N = 1000 and 96 ms at N = 5000. For the SE kernel the
prior is numerically low-rank on a box, so the law is formed from r ≪ N features instead, at a
cost that does not grow with N, and the Kac–Rice bound is inflated by a factor that covers
the difference.

Split of the prior (Nyström). A long-double pivoted Cholesky of k on data ∪ a sample of the
box picks pivots P (residual variance ≤ PRIOR_TOLERANCE·s² on those points). With
Φ(x) = L_PP⁻¹ k(P, x), k(x, y) = Φ(x)ᵀΦ(y) + R(x, y), and R is the covariance of f given f(P)
(a Schur complement, positive semi-definite). So in law f = f̂ + e with f̂ = Φᵀw, w ~ N(0, I_r),
and e ~ GP(0, R) independent of w.

Low-rank law. J = (h, ∂h, ∂²h) as in ``certify.bounds.fieldlaw``. For f̂ given ŷ = f̂(X) + ε
(weight space, R&W eq. 2.11 with Woodbury): C_low(x) = ν Φ_J(x)ᵀ A⁻¹ Φ_J(x),
A = ν I + FᵀF, F = Φ(X) (N, r), ν = σ_f² + jitter; a sum of squares, no cancellation.

Sandwich (exact arithmetic), with C(x) the exact Cov(J(x) | y):
- C_low ≼ C: the posterior covariance is the Schur complement of the joint covariance of
  (J(x), y), and the Schur complement is superadditive in the PSD order; the joint covariance
  of the full model is the low-rank one plus the (PSD) one of (J_e(x), e(X)).
- C ≼ C_low + U, U = Cov(J_e(x) − G(x) e(X)): C is the error covariance of the best linear
  estimator of J(x) from y, at most that of the low-rank gain G (e is independent of w and ε).
  For every t > 0, U ≼ (1 + t) Cov(J_e(x)) + (1 + 1/t) G R(X, X) Gᵀ, where
  Cov(J_e(x)) ≼ m·diag(R_aa(x)) (Cauchy–Schwarz; R_aa = k_aa − |Φ_a(x)|²) and
  G R(X, X) Gᵀ ≼ λ_R G Gᵀ ≼ (λ_R/ν) C_low, λ_R ≤ tr R(X, X)
  (G Gᵀ = Φᵀ A⁻¹ Φ − ν Φᵀ A⁻² Φ with ν = σ_f² + jitter, push-through identity).
Normalize by the low-rank σ: g̃ = h/σ_low ≥ |h|/σ in absolute value (σ_low ≤ σ), so
P(sup |h|/σ > u) ≤ P(sup |g̃| > u). With S = Cov(G_low) = A C_low Aᵀ (A the chain-rule map of
σ_low, unit variance: the Kac–Rice integrand of ``certify.bounds.kacrice`` applies to it exactly),
S ≼ Cov(G̃) ≼ (1 + ε) S with ε = (√α + √(λ_R/ν))² (the best t), α ≥ λ_max(S⁻¹ A m·diag(R_aa)
Aᵀ) (:func:`inflation`). For Gaussian vectors with
Σ₁ ≼ Σ₂ ≼ c Σ₁ the densities obey p₂ ≤ c^{d/2} p_{cΣ₁}, and every Kac–Rice term
E[1{g > u} |det H_F| … at ∇_F g = 0] is invariant under (Σ, u) → (cΣ, √c u), so

    P(sup_X |h|/σ > u) ≤ 2 κ^{m/2} B_low(u/√κ),   κ = (1 + η + ε*)/(1 − η),

with ε* the largest ε over the bound's nodes (standing for its sup over the faces, like the
x-quadrature: an estimate) and η the rounding level of the float64 steps (below).
``certify.bounds.kacrice`` applies this to the whole bound of one output (ExceedanceBound).

Precision. The features need long-double accuracy (an error δ in k(P, x) is amplified by
1/(smallest pivot) ≈ 10⁹/s): k(P, x) is formed in long double and Φ = L_PP⁻¹ k(P, x) by the
exact float64 GEMMs of ``certify.bounds.splitdot`` with L_PP⁻¹ (long double). The step
Y = L_A⁻¹ Φ (amplification 1/√ν only) and C_low = ν YᵀY are float64; their rounding is taken
as the relative level η = LOW_RANK_ROUNDING, an estimate checked against the exact law by
tests/test_weightspace.py (named so in the certificate's ``rigour``). A node whose ε exceeds
NODE_INFLATION_MAX is computed by the exact law instead.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from certify.base.deadline import Poll
from certify.bounds.covariance import PRIOR_TOLERANCE, prior_factor_ld
from certify.bounds.fieldlaw import LD, NormalizedLaw, normalization, orders
from certify.bounds.splitdot import SplitMatrix, ld_matmul
from certify.model.gp import GPPosterior
from certify.model.kernel import kernel_derivatives, prior_covariance

Array = NDArray[np.float64]

#: Use the low-rank law only while its rank r ≤ RANK_RATIO·N (its per-node work m·r² against
#: the exact law's m·N², with the exact law's long-double products several times dearer).
RANK_RATIO = 0.25
#: ... and never above this rank.
MAX_RANK = 1500
#: Spacing (in lengthscales) of the box sample that joins the data as pivot candidates.
SAMPLE_SPACING = 0.5
#: At most this many box sample points (the per-node residual is computed anyway).
MAX_SAMPLE = 4096
#: Relative rounding level η of the float64 steps (an estimate: tests/test_weightspace.py).
LOW_RANK_ROUNDING = 1e-5
#: A node whose inflation ε exceeds this is computed by the exact law.
NODE_INFLATION_MAX = 1e-3


@dataclass(frozen=True, eq=False)
class LowRankPrior:
    """The weight-space posterior of one output on the Nyström features of its pivots."""

    pivots: NDArray[np.longdouble]  # (r, n) pivot points, original units
    Linv: SplitMatrix  # L_PP⁻¹ (r, r), long double split for exact products
    La: Array  # lower Cholesky factor of A = ν I + FᵀF, float64 (r, r)
    nu: float
    lambda_r: float  # ≥ λ_max(R(X, X)): the trace of the factor's residual on the data
    prior_diag: Array  # Var ∂^a f of the prior (m,)
    prior_residual: float  # largest residual variance of the factor on its points / s²
    FX: NDArray[np.longdouble]  # F = Φ(X), the data's features (N, r)

    @property
    def rank(self) -> int:
        return int(self.La.shape[0])


def _inverse_lower(L: NDArray[np.longdouble]) -> NDArray[np.longdouble]:
    """L⁻¹ of a lower-triangular long-double matrix (forward substitution, a row at a time)."""
    r = len(L)
    out = np.zeros_like(L)
    for i in range(r):
        row = -np.dot(L[i, :i], out[:i])
        row[i] += 1
        out[i] = row / L[i, i]
    return out


def _box_sample(box: Array, lengthscales: Array) -> Array:
    """A grid over the box with at most SAMPLE_SPACING lengthscales between points."""
    counts = [
        max(2, math.ceil((hi - lo) / (SAMPLE_SPACING * l)) + 1)
        for (lo, hi), l in zip(box, lengthscales, strict=True)
    ]
    while math.prod(counts) > MAX_SAMPLE:
        j = int(np.argmax(counts))
        counts[j] = max(2, counts[j] // 2 + 1)
    axes = [np.linspace(lo, hi, c) for (lo, hi), c in zip(box, counts, strict=True)]
    return np.stack([a.ravel() for a in np.meshgrid(*axes, indexing="ij")], axis=1)


def build(post: GPPosterior, box: Array, check: Poll | None = None) -> LowRankPrior | None:
    """The low-rank prior of ``post`` for nodes in ``box``, or None where it does not pay
    (rank above RANK_RATIO·N or MAX_RANK)."""
    N = len(post.X)
    cap = min(MAX_RANK, int(RANK_RATIO * N))
    if cap < 1:
        return None
    l = np.asarray(post.hyper.lengthscales, dtype=float)
    cand = np.concatenate([np.asarray(post.X, dtype=float), _box_sample(box, l)])
    s2 = LD(post.hyper.signal_std) ** 2
    factor = prior_factor_ld(
        np.asarray(cand, dtype=LD) / np.asarray(l, dtype=LD), s2, PRIOR_TOLERANCE, cap, check
    )
    if factor is None:
        return None
    F, d, piv = factor
    r = F.shape[1]
    Lpp = np.tril(F[piv])
    Linv = _inverse_lower(Lpp)
    FX = F[:N]
    nu = LD(post.noise_std**2 + post.jitter)
    A = nu * np.eye(r, dtype=LD) + np.dot(FX.T, FX)
    La = scipy.linalg.cholesky(np.asarray(A, dtype=np.float64), lower=True)
    # the residual on the data, each value to first order of its long-double rounding
    u_ld = float(np.finfo(LD).eps) / 2
    lam = float(np.sum(d[:N])) + N * (r + 2) * u_ld * 2 * float(s2)
    m = len(orders(len(box)))
    n = len(post.hyper.lengthscales)
    prior = prior_covariance(post.hyper.signal_std, post.hyper.lengthscales, orders(n))
    return LowRankPrior(
        pivots=np.asarray(cand[piv], dtype=LD),
        Linv=SplitMatrix.of(Linv),
        La=La,
        nu=float(nu),
        lambda_r=lam,
        prior_diag=np.asarray(np.diag(prior), dtype=np.float64)[:m],
        prior_residual=float(np.max(d) / s2),
        FX=FX,
    )


#: The low-rank prior of the last posterior and box (freed with its posterior).
_CACHE: list[tuple[weakref.ref[GPPosterior], bytes, LowRankPrior | None]] = []


def cached(post: GPPosterior, box: Array, check: Poll | None = None) -> LowRankPrior | None:
    """:func:`build`, once per posterior and box."""
    key = np.asarray(box, dtype=float).tobytes()
    if _CACHE and _CACHE[0][0]() is post and _CACHE[0][1] == key:
        return _CACHE[0][2]
    _CACHE.clear()
    out = build(post, box, check)
    _CACHE.append((weakref.ref(post, lambda _: _CACHE.clear()), key, out))
    return out


@dataclass(frozen=True, eq=False)
class LowRankLaw:
    """Cov(G_low(x)) (P, m, m) and the inflation ε of each node (module docstring)."""

    SG: Array
    inflation: Array  # (P,)


def features(prior: LowRankPrior, post: GPPosterior, points: Array) -> NDArray[np.longdouble]:
    """Φ_J(x) = L_PP⁻¹ ∂^a k(P, x) at every point, (P, m, r), to long-double accuracy."""
    n = prior.pivots.shape[1]
    D = kernel_derivatives(points, prior.pivots, post.hyper, orders(n))  # (P, m, r)
    P, m, r = D.shape
    D2 = np.ascontiguousarray(D.reshape(P * m, r).T)  # (r, P m)
    Phi = ld_matmul(prior.Linv, D2)  # (r, P m)
    return Phi.T.reshape(P, m, r)


def law(prior: LowRankPrior, post: GPPosterior, points: Array) -> LowRankLaw:
    """Cov(G_low) and ε at every point (module docstring)."""
    points = np.atleast_2d(np.asarray(points, dtype=float))
    n = points.shape[1]
    Phi = features(prior, post, points)
    P, m, r = Phi.shape
    Phi64 = np.asarray(Phi, dtype=np.float64)
    Y = scipy.linalg.solve_triangular(prior.La, Phi64.reshape(P * m, r).T, lower=True)
    Y3 = Y.T.reshape(P, m, r)
    C = prior.nu * np.einsum("pir,pjr->pij", Y3, Y3)
    C = 0.5 * (C + np.swapaxes(C, 1, 2))
    # residual variance of ∂^a e at x: k_aa − |Φ_a|² (long double) with its rounding
    phi2 = np.einsum("pmr,pmr->pm", Phi, Phi)
    k_aa = prior.prior_diag[None, :]
    u_ld = float(np.finfo(LD).eps) / 2
    res = np.maximum(np.asarray(k_aa - phi2, dtype=np.float64), 0.0)
    res += (r + 2) * u_ld * 2 * k_aa
    Amap = normalization(np.asarray(C, dtype=LD), n)
    SG = np.asarray(
        np.einsum("pik,pkl,pjl->pij", Amap, np.asarray(C, dtype=LD), Amap), dtype=np.float64
    )
    SG = 0.5 * (SG + np.swapaxes(SG, 1, 2))
    alpha = inflation(np.asarray(Amap, dtype=np.float64), SG, res)
    return LowRankLaw(SG, (np.sqrt(alpha) + math.sqrt(prior.lambda_r / prior.nu)) ** 2)


def inflation(A: Array, S: Array, U: Array) -> Array:
    """ε ≥ λ_max(S⁻¹ A U Aᵀ) for every PSD U with diagonal ≤ ``U`` (P, m), per node: the
    smaller of two bounds, both from |U_ab| ≤ √(U_aa U_bb):
    - U ≼ m·diag(U) (Cauchy–Schwarz), so ε ≤ m λ_max(S⁻¹ A diag(U) Aᵀ);
    - zᵀ S^{-1/2} A U Aᵀ S^{-1/2} z ≤ (Σ_a |(Aᵀ S^{-1/2} z)_a| √U_aa)² ≤ (Σ_a √(q_a U_aa))²
      for |z| = 1, with q_a = (Aᵀ S⁻¹ A)_aa."""
    m = U.shape[1]
    diag = m * _largest_generalized(np.einsum("pik,pk,pjk->pij", A, U, A), S)
    q = np.einsum("pia,pia->pa", A, np.linalg.solve(S, A))
    pairs = np.sum(np.sqrt(np.maximum(q, 0.0) * U), axis=1) ** 2
    return np.minimum(diag, np.where(np.isfinite(diag), pairs, np.inf))


def _largest_generalized(B: Array, S: Array) -> Array:
    """λ_max(S⁻¹ B) per node for B ≽ 0, S ≻ 0 (inf where S is not positive definite)."""
    out = np.full(len(S), np.inf)
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        ok = np.all(np.linalg.eigvalsh(S) > 0, axis=1)
        if np.any(ok):
            out[ok] = _largest_generalized(B[ok], S[ok])
        return out
    Li = np.linalg.inv(L)
    M = Li @ B @ np.swapaxes(Li, 1, 2)
    return np.asarray(np.linalg.eigvalsh(0.5 * (M + np.swapaxes(M, 1, 2)))[:, -1], dtype=float)


@dataclass(frozen=True)
class LowRankSummary:
    """What the certificate records of a low-rank law (``kac_rice[i].low_rank``)."""

    rank: int
    prior_residual: float  # largest residual variance of the factor on its points / s²
    data_residual_over_noise: float  # λ_R / ν
    rounding: float  # η (an estimate)
    epsilon: float = 0.0  # ε*: the largest ε over the bound's low-rank nodes
    kappa: float = 1.0  # κ = (1 + η + ε*)/(1 − η); B is inflated to κ^{m/2} B(u/√κ)


def summary(prior: LowRankPrior) -> LowRankSummary:
    return LowRankSummary(
        rank=prior.rank,
        prior_residual=prior.prior_residual,
        data_residual_over_noise=prior.lambda_r / prior.nu,
        rounding=LOW_RANK_ROUNDING,
    )


def inflation_factor(eps: float) -> float:
    """κ = (1 + η + ε*)/(1 − η) of the module docstring."""
    return (1.0 + LOW_RANK_ROUNDING + eps) / (1.0 - LOW_RANK_ROUNDING)


def as_normalized(lr: LowRankLaw) -> NormalizedLaw:
    """The low-rank law in the shape ``certify.bounds.faceintegral`` consumes."""
    return NormalizedLaw(lr.SG, "low_rank", np.zeros(len(lr.SG)), lr.inflation)
