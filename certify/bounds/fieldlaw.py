"""Joint law of the normalized posterior error and its derivatives (docs/box_bound.md §2).

Under the posterior of one output, ``h = f − μ`` is a centred Gaussian field with covariance
``C(x, y) = k(x, y) − k(x, X) K_y⁻¹ k(X, y)`` (R&W eq. 2.24, ``K_y = K + σ_f² I``), and
``g = h/σ`` with ``σ(x)² = C(x, x)``. At each point x this module returns the covariance of

    J(x) = (h, ∂_j h, ∂_j∂_k h)   and   G(x) = (g, ∂_j g, ∂_j∂_k g),   j ≤ k,

ordered as :func:`orders` lists the multi-indices. ``Cov(∂^a h(x), ∂^b h(x)) = ∂^a_x ∂^b_y C``
at y = x, which for the SE-ARD kernel k = s² ∏_j exp(−r_j²/(2 l_j²)), r = x − y, is

    prior:  ∂^a_x ∂^b_y k |_{y=x} = s² ∏_j (−1)^{b_j} e^{(a_j+b_j)}(0),
            e^{(m)}(0) = (−1)^{m/2} (m−1)!! / l_j^m for even m, 0 for odd m;
    data:   ∂^a_x k(x, X_p) = k(x, X_p) ∏_j (−1)^{a_j} He_{a_j}(z_pj) / l_j^{a_j},
            z_pj = (x_j − X_pj)/l_j, He the probabilists' Hermite polynomials,

so kernel derivatives up to fourth order enter (second order in each argument; they are those of
``certify.model.kernel``). The data term
``D_aᵀ K_y⁻¹ D_b`` cancels the prior term s² down to a posterior variance up to 10¹⁰ times
smaller, so it is formed in 80-bit extended precision (like the Monte-Carlo factor, see
``certify.bounds.montecarlo``) with one step of iterative refinement of the solve, whose residual
``D − K_y x`` is computed to long-double accuracy by exact float64 GEMMs
(``certify.bounds.splitdot``) instead of numpy's long-double loop.

G = A(x) J with the chain rule of g = h/σ (σ_j, σ_jk from v = σ² = C(x, x)):
    g_j  = h_j/σ − h σ_j/σ²,
    g_jk = h_jk/σ − (h_j σ_k + h_k σ_j)/σ² + h (2 σ_j σ_k/σ³ − σ_jk/σ²),
    v_j = 2 Cov(h, h_j), v_jk = 2 (Cov(h, h_jk) + Cov(h_j, h_k)),
    σ_j = v_j/(2σ), σ_jk = v_jk/(2σ) − v_j v_k/(4σ³).
Hence Var g = 1, Cov(g, ∇g) = 0 and Cov(g, ∂_jk g) = −Cov(∂_j g, ∂_k g) exactly (tests).
"""

from __future__ import annotations

import itertools
import weakref
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from certify.bounds.splitdot import SplitMatrix, ld_matmul
from certify.model.gp import GPPosterior
from certify.model.kernel import kernel_derivatives, prior_covariance, se_scaled

Array = NDArray[np.float64]
LD = np.longdouble
HAS_EXTENDED = bool(np.finfo(LD).eps < np.finfo(np.float64).eps)
#: Points per block (at most BLOCK·m·N long doubles live at once) ...
BLOCK = 1024
#: ... and at most this many long doubles per (block, m, N) array, so memory stays bounded at
#: large N (2²² values = 64 MiB; the blocks only change scheduling, never a value).
BLOCK_VALUES = 2**22
#: Extended precision while P·m·N² (multiply-adds of the long-double-accurate residual) stays
#: below this. The residual is formed by exact float64 GEMMs (certify.bounds.splitdot): the product
#: is
#: 4× faster than numpy's long-double loop (1000 × 1000 × 4096: 10.6 → 2.6 s CPU), a node of
#: the box bound 2.5× at N = 1000 (14.2 → 5.7 ms CPU) and 6× at N = 5000 (600 → 96 ms), so the
#: limit is 4× the earlier 4e10. Decision: a block of NODE_BLOCK = 1024 nodes at N = 5000
#: (n = 2) stays extended, because float64 is not enough there: at N = 1000 with σ_f/s = 3e-3
#: the float64 rounding bound of σ² exceeded FLOAT64_ROUNDING_MAX at all of 1024 random nodes
#: (median 2e-6), and the paper plant's fitted σ_f/s ≈ 5e-5 is smaller still (the data points'
#: bounds reach 4e-2), so a float64 pass would only add its cost before the rescue.
EXTENDED_WORK_LIMIT = 1.6e11


def orders(n: int) -> list[tuple[int, ...]]:
    """Multi-indices of J: the value, the n first derivatives, then (j, k) for j ≤ k."""
    out = [(0,) * n]
    out += [tuple(int(i == j) for i in range(n)) for j in range(n)]
    for j, k in itertools.combinations_with_replacement(range(n), 2):
        out.append(tuple(int(i == j) + int(i == k) for i in range(n)))
    return out


def hessian_index(n: int, j: int, k: int) -> int:
    """Position of ∂_j∂_k in :func:`orders`."""
    j, k = min(j, k), max(j, k)
    pairs = list(itertools.combinations_with_replacement(range(n), 2))
    return 1 + n + pairs.index((j, k))


def _gram_rows(post: GPPosterior) -> Callable[[slice], NDArray[np.longdouble]]:
    """Rows of K_y = K + (σ_f² + jitter) I in long double, a block at a time."""
    l = np.asarray(post.hyper.lengthscales, dtype=LD)
    Xl = np.asarray(post.X, dtype=LD) / l
    s2 = LD(post.hyper.signal_std) ** 2
    nugget = LD(post.noise_std**2 + post.jitter)

    def rows(sl: slice) -> NDArray[np.longdouble]:
        out = se_scaled(Xl[sl], Xl, s2)
        idx = np.arange(len(Xl))[sl]
        out[np.arange(len(idx)), idx] += nugget
        return out

    return rows


#: The split K_y of the last posterior (one entry, N² · 16 bytes, freed with its posterior),
#: so the blocks of every face of one output split it once, not once per block of nodes.
_GRAM: list[tuple[weakref.ref[GPPosterior], SplitMatrix]] = []


def split_gram(post: GPPosterior) -> SplitMatrix:
    """K_y of ``post`` in long double, split for exact products (certify.bounds.splitdot);
    cached."""
    if _GRAM and _GRAM[0][0]() is post:
        return _GRAM[0][1]
    _GRAM.clear()
    N = len(post.X)
    split = SplitMatrix.from_rows(_gram_rows(post), N, N)
    _GRAM.append((weakref.ref(post, lambda _: _GRAM.clear()), split))  # freed with post
    return split


class _Solver:
    """``K_y⁻¹ B`` in long double: the float64 Cholesky factor plus iterative refinement."""

    def __init__(self, post: GPPosterior, extended: bool):
        self.post, self.extended = post, extended
        self.X = np.asarray(post.X, dtype=LD)
        if extended:
            self.Ky = split_gram(post)

    def solve(
        self, B: NDArray[np.longdouble], check: Callable[[], None] | None = None
    ) -> NDArray[np.longdouble]:
        x64 = scipy.linalg.cho_solve((self.post.L, True), B.astype(np.float64))
        x = x64.astype(LD)
        if self.extended:
            # the residual to long-double accuracy from exact float64 GEMMs
            # (certify.bounds.splitdot)
            r = B - ld_matmul(self.Ky, x64, check)
            x = x + scipy.linalg.cho_solve((self.post.L, True), r.astype(np.float64))
        return x


def _unit_roundoff_gamma(m: int) -> float:
    """γ_m = m u / (1 − m u) for float64 (Higham, Accuracy and Stability, §3.1)."""
    u = float(np.finfo(np.float64).eps) / 2
    return m * u / (1 - m * u)


def float64_variance_rounding(
    post: GPPosterior, k: NDArray[np.longdouble], v: NDArray[np.longdouble]
) -> Array:
    """First-order bound of |σ̂² − σ²| for σ̂² = s² − kᵀv̂, v̂ = K_y⁻¹k by the float64 Cholesky
    factor, at each column of ``k`` (N, P) with its solve ``v`` (N, P).

    The factor and the two triangular solves give (K_y + ΔK) v̂ = k with
    |ΔK| ≤ γ_{3N+1} |L||Lᵀ| (Higham Thm 10.4), so kᵀv̂ − kᵀv = −vᵀ ΔK v̂ and
    |kᵀ(v̂ − v)| ≤ γ_{3N+1} ‖ |Lᵀ| |v̂| ‖² (to first order); the dot product adds
    γ_N |k|ᵀ|v̂| (Higham eq. 3.5) and the subtraction u s².
    """
    N = len(post.X)
    kf, vf = np.asarray(k, dtype=np.float64), np.asarray(v, dtype=np.float64)
    LtV = np.abs(post.L).T @ np.abs(vf)  # (N, P)
    s2 = float(post.hyper.signal_std) ** 2
    return (
        _unit_roundoff_gamma(3 * N + 1) * np.sum(LtV * LtV, axis=0)
        + _unit_roundoff_gamma(N) * np.sum(np.abs(kf) * np.abs(vf), axis=0)
        + float(np.finfo(np.float64).eps) / 2 * s2
    )


@dataclass(frozen=True, eq=False)
class PointLaw:
    """Cov(J(x)) at every point (P, m, m), the precision used, and for float64 the first-order
    bound of the rounding error of σ² relative to σ² (0 where extended precision was used:
    there the solve is refined in long double)."""

    SJ: NDArray[np.longdouble]
    precision: str
    rounding: Array


def posterior_law(
    post: GPPosterior,
    points: Array,
    precision: str = "auto",
    check: Callable[[], None] | None = None,
) -> PointLaw:
    """Cov(J(x)) at every point with its precision (``auto``: extended while the block's
    P·m·N² stays within EXTENDED_WORK_LIMIT, else float64 with its rounding bound).
    ``check`` (a stop poll) runs inside the long-double products."""
    points = np.atleast_2d(np.asarray(points, dtype=float))
    n = points.shape[1]
    m = len(orders(n))
    N = len(post.X)
    if precision not in ("auto", "extended", "float64"):
        raise ValueError("precision must be 'auto', 'extended' or 'float64'")
    extended = precision == "extended" or (
        precision == "auto" and HAS_EXTENDED and len(points) * m * N * N <= EXTENDED_WORK_LIMIT
    )
    solver = _Solver(post, extended)
    prior = prior_covariance(post.hyper.signal_std, post.hyper.lengthscales, orders(n))
    out = np.empty((len(points), m, m), dtype=LD)
    rounding = np.zeros(len(points))
    block = max(1, min(BLOCK, BLOCK_VALUES // (m * N)))
    for a in range(0, len(points), block):
        P = np.asarray(points[a : a + block], dtype=LD)
        D = kernel_derivatives(P, solver.X, post.hyper, orders(n))  # (b, m, N)
        b = len(P)
        V = solver.solve(D.reshape(b * m, N).T, check).T.reshape(b, m, N)  # K_y⁻¹ D_b
        out[a : a + b] = prior[None] - np.einsum("bin,bjn->bij", D, V)
        if not extended:
            var = np.maximum(np.asarray(out[a : a + b, 0, 0], dtype=np.float64), 1e-300)
            rounding[a : a + b] = float64_variance_rounding(post, D[:, 0, :].T, V[:, 0, :].T) / var
    return PointLaw(out, "extended" if extended else "float64", rounding)


def posterior_covariance(
    post: GPPosterior,
    points: Array,
    precision: str = "auto",
    check: Callable[[], None] | None = None,
) -> tuple[NDArray[np.longdouble], str]:
    """Cov(J(x)) at every point, (P, m, m), and the precision used ('extended'|'float64')."""
    law = posterior_law(post, points, precision, check)
    return law.SJ, law.precision


def normalization(SJ: NDArray[np.longdouble], n: int) -> NDArray[np.longdouble]:
    """The chain-rule map A(x) with G = A J (module docstring), (P, m, m)."""
    P, m, _ = SJ.shape
    v = SJ[:, 0, 0]
    s = np.sqrt(v)
    vj = 2 * SJ[:, 0, 1 : 1 + n]  # (P, n)
    sj = vj / (2 * s[:, None])
    A = np.zeros((P, m, m), dtype=LD)
    A[:, 0, 0] = 1 / s
    for j in range(n):
        A[:, 1 + j, 1 + j] = 1 / s
        A[:, 1 + j, 0] = -sj[:, j] / v
    for j, k in itertools.combinations_with_replacement(range(n), 2):
        q = hessian_index(n, j, k)
        vjk = 2 * (SJ[:, 0, q] + SJ[:, 1 + j, 1 + k])
        sjk = vjk / (2 * s) - vj[:, j] * vj[:, k] / (4 * s**3)
        A[:, q, q] = 1 / s
        A[:, q, 1 + j] += -sj[:, k] / v
        A[:, q, 1 + k] += -sj[:, j] / v
        A[:, q, 0] = 2 * sj[:, j] * sj[:, k] / s**3 - sjk / v
    return A


@dataclass(frozen=True, eq=False)
class NormalizedLaw:
    """Cov(G(x)) at every point (P, m, m) in float64, with the precision of Cov(J) and its
    rounding bound (:class:`PointLaw`)."""

    SG: Array
    precision: str
    rounding: Array
    #: ε of each node of a low-rank law (``certify.bounds.weightspace``), None for an exact one
    inflation: Array | None = None


def normalized_law(
    post: GPPosterior,
    points: Array,
    precision: str = "auto",
    check: Callable[[], None] | None = None,
) -> NormalizedLaw:
    """Cov(G(x)) = A Cov(J) Aᵀ at every point (module docstring), with its precision."""
    points = np.atleast_2d(np.asarray(points, dtype=float))
    law = posterior_law(post, points, precision, check)
    A = normalization(law.SJ, points.shape[1])
    SG = np.einsum("pik,pkl,pjl->pij", A, law.SJ, A)
    SG = 0.5 * (SG + np.swapaxes(SG, 1, 2))
    return NormalizedLaw(np.asarray(SG, dtype=np.float64), law.precision, law.rounding)


def normalized_covariance(
    post: GPPosterior,
    points: Array,
    precision: str = "auto",
    check: Callable[[], None] | None = None,
) -> tuple[Array, str]:
    """Cov(G(x)) = A Cov(J) Aᵀ at every point, (P, m, m) in float64, and the precision used."""
    law = normalized_law(post, points, precision, check)
    return law.SG, law.precision
