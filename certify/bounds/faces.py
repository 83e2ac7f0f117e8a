"""The strata of the box and the closed forms of the Kac–Rice integrand on each
(docs/box_bound.md §3–§5; the bound itself: ``certify.bounds.kacrice``).

A stratum is an open face of the box (its interior, a face, an edge or a corner). On a stratum
F, at each node, :func:`stratum_law` conditions the normalized field's law on (g, ∇_F g) and
:func:`h_values` evaluates h_{F,x}(t) = E[∏_{j∈F} (∂_jj g)^- ∏_{o∉F} 1{σ_o ∂_o g ≥ 0} | g = t,
∇_F g = 0] in closed form (``certify.bounds.gaussian``; three-variable strata condition on one
variable with Gauss–Legendre), :func:`tail_polynomial` bounds it beyond the t-grid, and
:func:`chord_integral` integrates φ·h exactly against the chords of the convex h.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from certify.base.errors import BoxBoundError
from certify.bounds import gaussian as gs
from certify.bounds.fieldlaw import hessian_index

Array = NDArray[np.float64]

#: Spacing of the t-grid (the chord bound is second order in it).
T_STEP = 0.1
#: The t-grid ends this far above its start; the polynomial tail bound covers the rest.
T_SPAN = 7.0
#: Gauss–Legendre nodes of the conditional integral of three-variable strata.
INNER_NODES = 24
#: Relative allowance added to three-variable strata for that inner quadrature (measured
#: error against 96 nodes ≤ 1e-5, tests/test_kacrice.py).
INNER_ALLOWANCE = 1e-4
#: Relative floor of the conditional variances of the (·)^- variables (raising one only raises
#: the bound, docs/box_bound.md §4); an indicator variable below it is dropped instead.
VAR_FLOOR = 1e-12
#: c_k = E[|Z|^k]^{1/k} for the tail bound of a stratum of dimension k.
C_K = {0: 1.0, 1: math.sqrt(2.0 / math.pi), 2: 1.0, 3: (2.0 * math.sqrt(2.0 / math.pi)) ** (1 / 3)}


# --------------------------------------------------------------------------------------------
# strata of the box


@dataclass(frozen=True)
class Stratum:
    """An open face of the box: ``free`` axes vary, each ``fixed`` axis sits at a side.

    ``fixed`` holds (axis, side) with side −1 for the lower bound and +1 for the upper one;
    the outward derivative there is side·∂_axis g.
    """

    free: tuple[int, ...]
    fixed: tuple[tuple[int, int], ...]

    @property
    def dimension(self) -> int:
        return len(self.free)

    def describe(self) -> str:
        """'interior' (all axes free), else by dimension: 'corner', 'edge', 'face'."""
        if not self.fixed:
            return "interior"
        return ("corner", "edge", "face")[len(self.free)]


def strata(n: int) -> list[Stratum]:
    """All 3ⁿ open faces of an n-dimensional box, the interior first."""
    out = []
    for choice in itertools.product((0, -1, 1), repeat=n):
        free = tuple(j for j, c in enumerate(choice) if c == 0)
        fixed = tuple((j, c) for j, c in enumerate(choice) if c != 0)
        out.append(Stratum(free, fixed))
    out.sort(key=lambda s: -s.dimension)
    return out


def face_rule(box: Array, stratum: Stratum, cells: int, q: int) -> tuple[Array, Array]:
    """Composite Gauss–Legendre nodes (P, n) and weights (P,) on one face of the box."""
    n = len(box)
    base = np.array([box[j, 0] if s < 0 else box[j, 1] for j, s in stratum.fixed])
    if not stratum.free:
        x = np.empty((1, n))
        for (j, _), v in zip(stratum.fixed, base, strict=True):
            x[0, j] = v
        return x, np.ones(1)
    axes, weights = [], []
    z, w = np.polynomial.legendre.leggauss(q)
    for j in stratum.free:
        lo, hi = box[j]
        edges = np.linspace(lo, hi, cells + 1)
        half = 0.5 * np.diff(edges)
        mid = 0.5 * (edges[:-1] + edges[1:])
        axes.append((mid[:, None] + half[:, None] * z[None, :]).ravel())
        weights.append((half[:, None] * w[None, :]).ravel())
    mesh = np.meshgrid(*axes, indexing="ij")
    wmesh = np.meshgrid(*weights, indexing="ij")
    P = len(mesh[0].ravel())
    x = np.empty((P, n))
    for j, m in zip(stratum.free, mesh, strict=True):
        x[:, j] = m.ravel()
    for (j, _), v in zip(stratum.fixed, base, strict=True):
        x[:, j] = v
    return x, np.prod([wm.ravel() for wm in wmesh], axis=0)


# --------------------------------------------------------------------------------------------
# conditional law on a stratum


@dataclass(frozen=True, eq=False)
class StratumLaw:
    """At every node: the density of ∇_F g at 0, λ_j = Var ∂_j g (j free), and the
    covariance of (∂_jj g for j free, side·∂_o g for o fixed) given (g, ∇_F g)."""

    density: Array  # (P,)
    lam: Array  # (P, k)
    cov: Array  # (P, k + |O|, k + |O|)
    k: int
    drop: NDArray[np.bool_]  # (P, |O|): a degenerate indicator, bounded by 1 (dropped)


def stratum_law(SG: Array, stratum: Stratum, n: int) -> StratumLaw:
    """Conditional quantities of the Kac–Rice integrand from Cov(g, ∇g, ∇²g) (P, m, m).

    Hadamard's inequality is applied in the eigenbasis R of Λ_F = Cov(∇_F g) at each node
    (det is invariant under rotations of the face's coordinates, and the density of ∇_F g at 0
    too): there E[Rᵀ H R | g = t, ∇_F g = 0] = −t diag(eig Λ_F) is diagonal, so dropping the
    off-diagonal terms costs only their fluctuations.
    """
    free = list(stratum.free)
    k = len(free)
    P, m, _ = SG.shape
    cond = [0] + [1 + j for j in free]
    Lam = SG[:, 1:, 1:][:, free][:, :, free]  # (P, k, k)
    if k:
        lam, R = np.linalg.eigh(Lam)
        if not np.all(lam > 0):
            j = int(np.argmin(lam.min(axis=1)))
            raise BoxBoundError(
                "the gradient of the normalized error is degenerate on a face of X "
                f"(smallest eigenvalue of Cov(∇g) = {lam[j].min():.3g} at a node): the "
                "Kac–Rice bound needs a non-degenerate gradient. Use montecarlo.domain = "
                "'grid' for this model."
            )
        density = (2 * np.pi) ** (-k / 2) / np.sqrt(np.prod(lam, axis=1))
    else:
        lam, R = np.empty((P, 0)), np.empty((P, 0, 0))
        density = np.ones(P)
    # rows of the linear map G -> targets: (Rᵀ H R)_jj for j < k, then side·∂_o g
    Lmap = np.zeros((P, k + len(stratum.fixed), m))
    for j in range(k):
        for a, fa in enumerate(free):
            for b, fb in enumerate(free):
                Lmap[:, j, hessian_index(n, fa, fb)] += R[:, a, j] * R[:, b, j]
    for i, (o, side) in enumerate(stratum.fixed):
        Lmap[:, k + i, 1 + o] = float(side)
    Sww = Lmap @ SG @ np.swapaxes(Lmap, 1, 2)
    Swc = (Lmap @ SG)[:, :, cond]
    Scc = SG[:, cond][:, :, cond]
    cov = Sww - Swc @ np.linalg.solve(Scc, np.swapaxes(Swc, 1, 2))
    cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    d = np.arange(cov.shape[1])
    scale = np.maximum(np.abs(Sww[:, d, d]), 1e-300)
    # (·)^- variables: floored (a mean-preserving spread of a convex factor, §4); indicators:
    # never floored (that moves P(Y ≥ 0) either way), a degenerate one is dropped instead
    neg = d[:k]
    cov[:, neg, neg] = np.maximum(cov[:, neg, neg], VAR_FLOOR * scale[:, neg])
    drop = cov[:, d[k:], d[k:]] <= VAR_FLOOR * scale[:, k:]
    return StratumLaw(density=density, lam=lam, cov=cov, k=k, drop=drop)


def _without(law: StratumLaw, rows: NDArray[np.bool_], keep: list[int]) -> StratumLaw:
    """The law at the nodes ``rows`` with only the variables ``keep`` (first k always kept)."""
    cov = law.cov[rows][:, keep][:, :, keep]
    n_ind = len(keep) - law.k
    return StratumLaw(
        density=law.density[rows],
        lam=law.lam[rows],
        cov=cov,
        k=law.k,
        drop=np.zeros((int(np.sum(rows)), n_ind), dtype=bool),
    )


def _corr(c: Array, i: int, j: int) -> Array:
    return c[..., i, j] / np.sqrt(c[..., i, i] * c[..., j, j])


def _pair(m: Array, c: Array, i: int, j: int, kind_j: str) -> Array:
    """E[V_i^- · (V_j^- or 1{V_j ≥ 0})] for a pair of a bivariate normal (means m, cov c)."""
    s_i, s_j = np.sqrt(c[..., i, i]), np.sqrt(c[..., j, j])
    r = _corr(c, i, j)
    if kind_j == "neg":
        return gs.neg_neg_mean(m[..., i], s_i, m[..., j], s_j, r)
    return gs.neg_part_times_positive(m[..., i], s_i, m[..., j], s_j, r)


def h_values(law: StratumLaw, t: Array, inner_nodes: int = INNER_NODES) -> Array:
    """h_{F,x}(t) at every node and t (P, T): E[∏ (∂_jj g)^- ∏ 1{side ∂_o g ≥ 0} | g=t, ∇_F g=0];
    at a node with a degenerate indicator, the bound without it (1{·} ≤ 1)."""
    if law.drop.size and np.any(law.drop):
        out = np.empty((law.cov.shape[0], len(t)))
        patterns = np.unique(law.drop, axis=0)
        for pat in patterns:
            rows = np.all(law.drop == pat[None], axis=1)
            keep = list(range(law.k)) + [law.k + i for i, dr in enumerate(pat) if not dr]
            out[rows] = _h_values(_without(law, rows, keep), t, inner_nodes)
        return out
    return _h_values(law, t, inner_nodes)


def _h_values(law: StratumLaw, t: Array, inner_nodes: int) -> Array:
    P, d = law.cov.shape[0], law.cov.shape[1]
    k = law.k
    T = len(t)
    mean = np.zeros((P, T, d))
    mean[:, :, :k] = -t[None, :, None] * law.lam[:, None, :]
    cov = np.broadcast_to(law.cov[:, None], (P, T, d, d))
    if d == 0:
        return np.ones((P, T))
    if k == 0:  # corners: P(outward derivatives ≥ 0) = orthant probability, no t-dependence
        sd = np.sqrt(np.einsum("pii->pi", law.cov))
        R = law.cov / (sd[:, :, None] * sd[:, None, :])
        return np.broadcast_to(gs.orthant(R)[:, None], (P, T)).copy()
    if d == 1:
        return gs.neg_part_mean(mean[..., 0], np.sqrt(cov[..., 0, 0]))
    if d == 2:
        return _pair(mean, cov, 0, 1, "neg" if k == 2 else "pos")
    if d == 3:
        return _three(mean, cov, k, inner_nodes)
    raise ValueError("strata with more than three conditional variables are not supported")


def _three(mean: Array, cov: Array, k: int, nodes: int) -> Array:
    """Three variables: condition on the last one (an indicator if any, else ∂_33 g)."""
    m3, c33 = mean[..., 2], cov[..., 2, 2]
    s3 = np.sqrt(c33)
    z, w = np.polynomial.legendre.leggauss(nodes)
    # the standard normal weight φ(z) holds all but ~φ(9) of its mass within ±9: the rule spans
    # the part of the half-line inside that window (at a node on a data point z0 = t λ3 / s3
    # reaches 10⁵, and a rule on [−9, z0] would put no node where φ lives)
    if k == 3:  # weight (V3)^- on V3 ≤ 0: z ≤ z0 = −m3/s3
        z0 = -m3 / s3
        lo = np.minimum(z0, 0.0) - 9.0
        hi = np.minimum(z0, 9.0)
    else:  # weight 1{V3 ≥ 0}: z ≥ z0
        z0 = -m3 / s3
        lo = np.maximum(z0, -9.0)
        hi = np.maximum(z0, 0.0) + 9.0
    half = 0.5 * (hi - lo)
    zz = lo[..., None] + half[..., None] * (z + 1.0)  # (P, T, nodes)
    v = m3[..., None] + s3[..., None] * zz
    weight = half[..., None] * w * gs.phi(zz) * (np.maximum(-v, 0.0) if k == 3 else 1.0)
    c13, c23 = cov[..., 0, 2], cov[..., 1, 2]
    dv = (v - m3[..., None]) / c33[..., None]
    m_c = np.stack(
        [mean[..., 0, None] + c13[..., None] * dv, mean[..., 1, None] + c23[..., None] * dv], -1
    )
    c_c = np.empty((*m_c.shape[:-1], 2, 2))
    c_c[..., 0, 0] = (cov[..., 0, 0] - c13 * c13 / c33)[..., None]
    c_c[..., 1, 1] = (cov[..., 1, 1] - c23 * c23 / c33)[..., None]
    c_c[..., 0, 1] = c_c[..., 1, 0] = (cov[..., 0, 1] - c13 * c23 / c33)[..., None]
    kind = "neg" if k >= 2 else "pos"
    c_c[..., 0, 0] = np.maximum(c_c[..., 0, 0], VAR_FLOOR * cov[..., 0, 0][..., None])
    if kind == "neg":
        c_c[..., 1, 1] = np.maximum(c_c[..., 1, 1], VAR_FLOOR * cov[..., 1, 1][..., None])
        inner = _pair(m_c, c_c, 0, 1, kind)
    else:  # variable 1 is an indicator: dropped (≤ 1) where it is degenerate, never floored
        flat = c_c[..., 1, 1] <= VAR_FLOOR * cov[..., 1, 1][..., None]
        c_safe = c_c.copy()
        c_safe[..., 1, 1] = np.where(flat, 1.0, c_c[..., 1, 1])
        c_safe[..., 0, 1] = c_safe[..., 1, 0] = np.where(flat, 0.0, c_c[..., 0, 1])
        inner = np.where(
            flat,
            gs.neg_part_mean(m_c[..., 0], np.sqrt(c_c[..., 0, 0])),
            _pair(m_c, c_safe, 0, 1, kind),
        )
    return (1.0 + INNER_ALLOWANCE) * np.sum(weight * inner, axis=-1)


def tail_polynomial(law: StratumLaw) -> Array:
    """Coefficients (P, k+1), lowest first, of ∏_j (t λ_j + c_k s_j) ≥ h(t) for t ≥ 0."""
    P, k = law.lam.shape
    coef = np.ones((P, 1))
    for j in range(k):
        s = np.sqrt(law.cov[:, j, j])
        factor = np.stack([C_K[k] * s, law.lam[:, j]], axis=1)  # c_k s + λ t
        new = np.zeros((P, coef.shape[1] + 1))
        new[:, :-1] += coef * factor[:, :1]
        new[:, 1:] += coef * factor[:, 1:]
        coef = new
    return coef


# --------------------------------------------------------------------------------------------
# the t-integral


def chord_integral(t: Array, h: Array, u: float, tail: Array) -> float:
    """Upper bound of ∫_u^∞ φ(t) h(t) dt for convex non-decreasing h known at the nodes t.

    On [t_a, t_b] ∩ [u, ∞), h ≤ its chord c(t) = h_a + (h_b − h_a)(t − t_a)/(t_b − t_a) and
    ∫ φ(t)(α + γ t) dt = α (Q(lo) − Q(hi)) + γ (φ(lo) − φ(hi)) exactly. Above t[-1] the
    polynomial ``tail`` (coefficients, lowest first) bounds h.
    """
    total = 0.0
    if u < t[-1]:
        a = max(int(np.searchsorted(t, u, side="right")) - 1, 0)
        for i in range(a, len(t) - 1):
            ta, tb = t[i], t[i + 1]
            lo = max(ta, u)
            slope = (h[i + 1] - h[i]) / (tb - ta)
            alpha = h[i] - slope * ta
            total += alpha * float(gs.Q(lo) - gs.Q(tb)) + slope * float(gs.phi(lo) - gs.phi(tb))
        if u < t[0]:  # below the grid h(t) ≤ h(t[0]) (non-decreasing)
            total += h[0] * float(gs.Q(u) - gs.Q(t[0]))
    start = max(u, float(t[-1]))
    total += sum(float(c) * float(gs.normal_tail_moment(start, m)) for m, c in enumerate(tail))
    return total


def t_grid(t_min: float) -> Array:
    """From a multiple of T_STEP below ``t_min`` (≥ 0): steps T_STEP for 3 units, then
    2.5·T_STEP up to T_SPAN (the integrand's mass sits within ~1/t of the start)."""
    lo = max(0.0, math.floor(t_min / T_STEP) * T_STEP)
    near = lo + T_STEP * np.arange(round(3.0 / T_STEP) + 1)
    far = near[-1] + 2.5 * T_STEP * np.arange(1, round((T_SPAN - 3.0) / (2.5 * T_STEP)) + 1)
    return np.concatenate([near, far])


def chord_weights(t: Array, u: float) -> Array:
    """ω with ω·h = the chord integral of h from u (no tail): a t-integral of a cell's values."""
    zero = np.zeros(1)
    return np.array([chord_integral(t, e, u, zero) for e in np.eye(len(t))])
