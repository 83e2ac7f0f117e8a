"""A lower bound on P(sup_X |g_i| ≤ β_i ∀i) valid on the continuous box (docs/box_bound.md).

The supremum of a C² field g over the box X is attained at a point x* of some face F of X
(its interior, an open face, an edge or a corner). There x* is a local maximum of g
restricted to F (∇_F g = 0, ∇²_F g ≼ 0) and the derivatives pointing out of X are ≥ 0. So
(Markov's inequality on the number of such points, the Kac–Rice formula for its mean, and
Hadamard's inequality det(−H) ≤ ∏_j (−H_jj) for H ≼ 0):

    P(sup_X g > u) ≤ Σ_F ∫_F p_{∇_F g(x)}(0) ∫_u^∞ φ(t) h_{F,x}(t) dt dx =: B(u),
    h_{F,x}(t) = E[ ∏_{j∈F} (∂_jj g)^- ∏_{o∉F} 1{σ_o ∂_o g ≥ 0} | g = t, ∇_F g = 0 ],

(σ_o = −1 on a lower face, +1 on an upper face), where g ⟂ ∇g at each point because
Var g = 1, and E[∂_jj g | g = t, ∇_F g = 0] = −t Var(∂_j g). By symmetry of the centred
field, P(sup_X |g| > u) ≤ 2 B(u); the outputs are independent GPs, so

    P(E_box(β)) ≥ ∏_i max(0, 1 − 2 B_i(β_i)).

Numerics, each only ever raising B (docs/box_bound.md §5):
- t-integral: h(t) is convex and non-decreasing in t (an expectation of products of convex
  non-decreasing non-negative functions of t), so on every interval of the t-grid it lies
  below its chord; ∫ φ·chord is exact. Beyond the grid, h(t) ≤ ∏_j (t λ_j + c_k s_j)
  (Hölder and Minkowski) and ∫_T^∞ t^m φ(t) dt is exact.
- x-integral (``certify.bounds.xrule``): Gauss–Legendre on cells of a mesh that starts uniform, is
  graded around every data point down to the width of its σ-dip, and is refined where a
  cell's rule and the rule on its children disagree most; the value is the children's rule
  and Σ_cells |children − cell| is added at every t-node (an a-posteriori estimate, named so
  in ``rigour``). A mesh over the limits is refused (BoxBoundUnresolvedError), never coarsened.
- closed forms (``certify.bounds.gaussian``) at every node; conditional variances are floored only
  for the (·)^- variables, where raising a variance raises the bound; a degenerate indicator
  is dropped (1{Y ≥ 0} ≤ 1). Three-variable strata (n = 3) condition on one variable with
  Gauss–Legendre (an estimate, named so in ``rigour``).
- precision: each node's posterior law is formed in long double, or in float64 with a
  first-order bound of σ²'s rounding error; a node whose bound exceeds FLOAT64_ROUNDING_MAX is
  recomputed in long double, or the bound is refused.
- large N (``certify.bounds.weightspace``): where the prior's rank r on the box is ≤ a quarter of N,
  the law comes from r Nyström features (work m·r² per node instead of m·N²) and B is
  inflated to κ^{m/2} B(u/√κ), which covers the exact law (proved there, up to the float64
  rounding level η named in ``rigour``).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import joblib
import numpy as np
from numpy.typing import ArrayLike, NDArray
from threadpoolctl import threadpool_limits

from certify.base.deadline import Poll, relay
from certify.base.errors import ArgumentError, BoxBoundError, BoxBoundUnresolvedError
from certify.bounds import gaussian as gs
from certify.bounds import weightspace, xrule
from certify.bounds.fieldlaw import (
    HAS_EXTENDED,
    NormalizedLaw,
    hessian_index,
    normalized_law,
    orders,
)
from certify.model.gp import GPModel, GPPosterior

Array = NDArray[np.float64]

#: Dimensions of the state supported by the box bound.
MAX_DIMENSION = 3
#: Spacing of the t-grid (the chord bound is second order in it).
T_STEP = 0.1
#: The t-grid ends this far above its start; the polynomial tail bound covers the rest.
T_SPAN = 7.0
#: Default spatial resolution for a box of dimension n: cells per axis for strata of
#: dimension 1, 2, 3, and Gauss–Legendre nodes per cell and axis.
CELLS = {1: {1: 128}, 2: {1: 128, 2: 32}, 3: {1: 48, 2: 12, 3: 8}}
NODES_PER_CELL = {1: 3, 2: 3, 3: 2}
#: Gauss–Legendre nodes of the conditional integral of three-variable strata.
INNER_NODES = 24
#: Relative allowance added to three-variable strata for that inner quadrature (measured
#: error against 96 nodes ≤ 1e-5, tests/test_kacrice.py).
INNER_ALLOWANCE = 1e-4
#: Nodes per block (memory: NODE_BLOCK × len(t) × INNER_NODES values for n = 3).
NODE_BLOCK = 1024
#: Relative floor of the conditional variances of the (·)^- variables (raising one only raises
#: the bound, docs/box_bound.md §4); an indicator variable below it is dropped instead.
VAR_FLOOR = 1e-12
#: A data point grades the mesh a priori when its σ-dip is narrower than this fraction of the
#: uniform rule's fine half-width (wider dips are left to the a-posteriori refinement).
ANCHOR_RATIO = 0.5
#: Integrand evaluations per output (all faces, every refinement) before the bound is refused.
MAX_NODES = 1_500_000
#: A posteriori refinement: at most this many rounds, until the allowance is at most
#: ADAPT_TOL of the value (both weighted by the t-integral from the grid's start).
ADAPT_ROUNDS = 6
ADAPT_TOL = 0.01
#: Refused when the allowance is still above this fraction of the value (the rule does not
#: resolve the integrand, so its own error estimate cannot be trusted).
UNRESOLVED_FRACTION = 0.25
#: Largest first-order rounding bound of σ² (relative) accepted from a float64 node; above it
#: the node is recomputed in long double (or the bound refused where there is none).
FLOAT64_ROUNDING_MAX = 1e-7
#: Long-double work (nodes · m · N²) allowed for such recomputations (per block of nodes; 4×
#: the earlier 2e11 since the long-double residual became 4× cheaper, certify.bounds.splitdot).
EXTENDED_RESCUE_LIMIT = 8e11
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


# --------------------------------------------------------------------------------------------
# one output


@dataclass(frozen=True)
class FaceRule:
    """How the x-integral over one open face was computed (``certify.bounds.xrule``)."""

    kind: str  # interior, face, edge, corner
    cells: int  # leaf cells (each carries its rule and its children's)
    nodes: int  # integrand evaluations, children and leaves
    smallest_half: float  # the smallest half-width of a leaf, along any axis
    anchors: int  # data points whose σ-dip graded the mesh
    rounds: int  # a-posteriori refinement rounds
    precision: dict[str, int]  # evaluations per precision of the posterior law
    max_float64_rounding: float  # largest first-order rounding bound of σ² (relative) kept
    max_inflation: float = 0.0  # largest ε of a low-rank node (certify.bounds.weightspace)


#: What each part of the box lower end is (the certificate's ``lower_bound.rigour``):
#: "bound" = proved to go the right way (docs/box_bound.md), "estimate" = an a-posteriori
#: error estimate, shown conservative by benchmarks/box_reference.py.
RIGOUR_PARTS = {
    "kac_rice_inequality": "bound",
    "t_integral": "bound",
    "closed_forms": "bound",
    "x_integral": "estimate",
}


def rigour(n: int) -> dict[str, str]:
    """The parts of the box lower end for dimension n, each 'bound' or 'estimate'."""
    out = dict(RIGOUR_PARTS)
    if n == 3:
        out["inner_quadrature"] = "estimate"
    out["overall"] = "estimate" if "estimate" in out.values() else "bound"
    return out


def rigour_low_rank(n: int) -> dict[str, str]:
    """:func:`rigour` of a bound whose law came from the low-rank prior: the sandwich and
    its inflation are proved, the float64 rounding level η is an estimate."""
    out = rigour(n)
    out.pop("overall")
    out["low_rank_inflation"] = "bound"
    out["low_rank_rounding"] = "estimate"
    out["overall"] = "estimate"
    return out


@dataclass(frozen=True, eq=False)
class ExceedanceBound:
    """B(u) ≥ P(sup_X g > u) for one output, from values of Σ_F ∫ p h on a t-grid."""

    output: int
    t: Array  # t-grid
    h: Array  # Σ over strata of the fine spatial rule, at the t-grid
    allowance: Array  # Σ over strata and cells of |fine − coarse|, at the t-grid
    tail: Array  # polynomial bound of the integrand beyond t[-1]
    by_stratum: tuple[tuple[str, Array], ...]  # (kind, fine values at the t-grid)
    nodes: int
    cells: dict[int, int]
    nodes_per_cell: int
    precision: str
    seconds: float
    faces: tuple[FaceRule, ...] = ()
    narrowest_width: float = math.inf  # the narrowest σ-dip width w_pj of a data point
    rigour: dict[str, str] = dataclasses.field(default_factory=dict)
    #: the low-rank law's largest node ε (0: every node exact) and its prior (or None)
    inflation: float = 0.0
    low_rank: weightspace.LowRankSummary | None = None

    def kappa(self) -> float:
        """κ of certify.bounds.weightspace (1 when every node's law is exact)."""
        return weightspace.inflation_factor(self.inflation) if self.inflation > 0 else 1.0

    def _inflated(self, h: Array, u: float) -> float:
        """κ^{m/2} ∫_{u/√κ} φ·h (certify.bounds.weightspace): exact h when κ = 1."""
        kappa = self.kappa()
        m = len(orders(len(self.cells)))
        value = float(chord_integral(self.t, h, float(u) / math.sqrt(kappa), self.tail))
        return value if kappa == 1.0 else kappa ** (m / 2) * value

    def exceedance(self, u: float) -> float:
        """Upper bound of E[# local maxima of g above u on the strata] ≥ P(sup_X g > u)
        (with a low-rank law: of the field h/σ_low, whose sup bounds that of |h|/σ)."""
        return self._inflated(self.h + self.allowance, u)

    def allowance_at(self, u: float) -> float:
        """The part of :meth:`exceedance` that is the quadrature allowance."""
        return self.exceedance(u) - self._inflated(self.h, u)

    def sup_abs_exceedance(self, u: float) -> float:
        """Upper bound of P(sup_X |g| > u): 2 B(u) by symmetry, capped at 1."""
        return min(1.0, 2.0 * self.exceedance(u))

    def precision_nodes(self) -> dict[str, int]:
        """Integrand evaluations per precision over all faces."""
        out: dict[str, int] = {}
        for f in self.faces:
            for k, v in f.precision.items():
                out[k] = out.get(k, 0) + v
        return out

    def summary(self, u: float) -> ExceedanceSummary:
        """What the certificate records of this bound at level u."""
        kinds: dict[str, float] = {}
        zero_tail = np.zeros(1)  # the tail is counted in the total only
        for kind, h in self.by_stratum:
            kinds[kind] = kinds.get(kind, 0.0) + chord_integral(self.t, h, float(u), zero_tail)
        mesh: dict[str, dict[str, float]] = {}
        for f in self.faces:
            m = mesh.setdefault(f.kind, {"cells": 0, "nodes": 0, "smallest_half": math.inf})
            m["cells"] += f.cells
            m["nodes"] += f.nodes
            m["smallest_half"] = min(m["smallest_half"], f.smallest_half)
        return ExceedanceSummary(
            output=self.output,
            beta=float(u),
            expected_maxima_above_beta=self.exceedance(u),
            quadrature_allowance=self.allowance_at(u),
            sup_abs_exceedance_bound=self.sup_abs_exceedance(u),
            by_stratum={k: float(v) for k, v in kinds.items()},
            spatial_nodes=self.nodes,
            cells_per_axis={str(k): v for k, v in self.cells.items()},
            nodes_per_cell=self.nodes_per_cell,
            t_grid=(float(self.t[0]), float(self.t[-1]), len(self.t)),
            precision=self.precision,
            precision_nodes=self.precision_nodes(),
            max_float64_rounding=max((f.max_float64_rounding for f in self.faces), default=0.0),
            mesh={
                k: {a: (v if math.isfinite(v) else 0.0) for a, v in m.items()}
                for k, m in mesh.items()
            },
            anchors=max((f.anchors for f in self.faces), default=0),
            narrowest_width=self.narrowest_width if math.isfinite(self.narrowest_width) else None,
            rigour=dict(self.rigour),
            low_rank=None
            if self.low_rank is None
            else dataclasses.replace(self.low_rank, epsilon=self.inflation, kappa=self.kappa()),
        )


@dataclass(frozen=True)
class ExceedanceSummary:
    """B(β) of one output with how it was computed (the certificate's `kac_rice` entries)."""

    output: int
    beta: float
    expected_maxima_above_beta: float
    quadrature_allowance: float
    sup_abs_exceedance_bound: float
    by_stratum: dict[str, float]
    spatial_nodes: int
    cells_per_axis: dict[str, int]
    nodes_per_cell: int
    t_grid: tuple[float, float, int]  # first node, last node, number of nodes
    precision: str
    precision_nodes: dict[str, int] = dataclasses.field(default_factory=dict)
    max_float64_rounding: float = 0.0
    mesh: dict[str, dict[str, float]] = dataclasses.field(default_factory=dict)
    anchors: int = 0
    narrowest_width: float | None = None
    rigour: dict[str, str] = dataclasses.field(default_factory=dict)
    low_rank: weightspace.LowRankSummary | None = None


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


# --------------------------------------------------------------------------------------------
# the x-integral of one face


def anchors_near(
    post: GPPosterior,
    box: Array,
    reach: Array,
    precision: str,
    check: Poll | None,
    low: weightspace.LowRankPrior | None = None,
) -> xrule.Anchors:
    """The data points within ``reach`` (per axis) of the box, with their σ-dip widths
    w_pj = 1/sd(∂_j g(x_p)) from the normalized law at x_p (certify.bounds.xrule)."""
    X = np.asarray(post.X, dtype=float)
    n = box.shape[0]
    out = np.maximum(box[:, 0] - X, 0.0) + np.maximum(X - box[:, 1], 0.0)  # (N, n)
    near = X[np.all(out <= reach[None], axis=1)]
    if len(near) == 0:
        return xrule.Anchors(np.zeros((0, n)), np.zeros((0, n)))
    # in blocks of NODE_BLOCK like the nodes: each block then gets the same precision decision
    # (certify.bounds.fieldlaw) as a block of nodes, instead of one float64 pass over every data
    # point
    lam = np.concatenate(
        [
            np.einsum("pjj->pj", _law(post, near[a : a + NODE_BLOCK], precision, check, low).SG)[
                :, 1 : 1 + n
            ]
            for a in range(0, len(near), NODE_BLOCK)
        ]
    )
    return xrule.Anchors(near, 1.0 / np.sqrt(np.maximum(lam, 1e-300)))


def _law(
    post: GPPosterior,
    x: Array,
    precision: str,
    check: Poll | None,
    low: weightspace.LowRankPrior | None = None,
) -> NormalizedLaw:
    """The normalized law at x: from the low-rank prior ``low`` where given, but at nodes
    whose ε exceeds NODE_INFLATION_MAX; there (and without ``low``) the exact law, whose
    float64 nodes with a rounding bound over FLOAT64_ROUNDING_MAX are recomputed in long
    double (or refused without one)."""
    if low is None:
        return _exact_law(post, x, precision, check)
    lr = weightspace.law(low, post, x)
    bad = ~(lr.inflation <= weightspace.NODE_INFLATION_MAX)
    if not np.any(bad):
        return weightspace.as_normalized(lr)
    exact = _exact_law(post, x[bad], precision, check)
    SG, rounding, eps = lr.SG.copy(), np.zeros(len(x)), lr.inflation.copy()
    SG[bad], rounding[bad], eps[bad] = exact.SG, exact.rounding, 0.0
    return NormalizedLaw(SG, "mixed", rounding, eps)


def _exact_law(post: GPPosterior, x: Array, precision: str, check: Poll | None) -> NormalizedLaw:
    """The exact normalized law at x (certify.bounds.fieldlaw) with the float64 rescue."""
    law = normalized_law(post, x, precision, check)
    bad = law.rounding > FLOAT64_ROUNDING_MAX
    if law.precision != "float64" or not np.any(bad):
        return law
    N = len(post.X)
    m = law.SG.shape[1]
    work = float(np.sum(bad)) * m * N * N
    if not HAS_EXTENDED or precision == "float64" or work > EXTENDED_RESCUE_LIMIT:
        i = int(np.argmax(law.rounding))
        where = ", ".join(f"{v:.6g}" for v in x[i])
        raise BoxBoundUnresolvedError(
            f"the posterior law at ({where}) is too ill-conditioned for float64 (first-order "
            f"rounding bound of σ² = {law.rounding[i]:.2g} of σ²) and long double is "
            + ("not available here" if not HAS_EXTENDED else f"too costly ({work:.2g} products)")
            + ". Fixes: montecarlo.domain = 'grid', a larger noise_std if the real noise is "
            "larger, or fewer data points (data.max_points)."
        )
    ext = normalized_law(post, x[bad], "extended", check)
    SG = law.SG.copy()
    SG[bad] = ext.SG
    rounding = np.where(bad, 0.0, law.rounding)
    return NormalizedLaw(SG, "mixed", rounding)


@dataclass(frozen=True, eq=False)
class _Evaluated:
    """Per-cell values of one rule: the integrand's t-values and tail coefficients."""

    values: Array  # (C, T)
    tail: Array  # (C, k + 1)
    precision: dict[str, int]
    rounding: float
    inflation: float = 0.0


def _evaluate(
    post: GPPosterior,
    box: Array,
    st: Stratum,
    cells: xrule.Cells,
    q: int,
    t: Array,
    precision: str,
    check: Poll | None,
    low: weightspace.LowRankPrior | None = None,
) -> _Evaluated:
    """Σ over each cell's Gauss–Legendre nodes of w · p_{∇_F g}(0) · h(t), and of the tail."""
    n, k = len(box), st.dimension
    x, w = xrule.nodes(cells, box, st.free, st.fixed, q)
    per = len(x) // max(len(cells), 1)
    values = np.zeros((len(cells), len(t)))
    tail = np.zeros((len(cells), k + 1))
    counts: dict[str, int] = {}
    worst = eps = 0.0
    step = max(1, NODE_BLOCK // per)
    for a in range(0, len(cells), step):
        if check is not None:
            check()
        sl = slice(a * per, (a + step) * per)
        law = _law(post, x[sl], precision, check, low)
        for kind, count in _kinds(law).items():
            counts[kind] = counts.get(kind, 0) + count
        worst = max(worst, float(np.max(law.rounding, initial=0.0)))
        if law.inflation is not None:
            eps = max(eps, float(np.max(law.inflation, initial=0.0)))
        sl_law = stratum_law(law.SG, st, n)
        wp = w[sl] * sl_law.density
        b = len(wp) // per
        values[a : a + b] = (wp[:, None] * h_values(sl_law, t)).reshape(b, per, -1).sum(1)
        tail[a : a + b] = (wp[:, None] * tail_polynomial(sl_law)).reshape(b, per, -1).sum(1)
    return _Evaluated(values, tail, counts, worst, eps)


def _kinds(law: NormalizedLaw) -> dict[str, int]:
    """Nodes per precision: a low-rank node carries its ε (> 0), a float64 node its rounding
    bound (> 0), an extended one (rescued or not) neither."""
    lr = np.zeros(len(law.SG), dtype=bool) if law.inflation is None else law.inflation > 0
    f64 = (law.rounding > 0) & ~lr
    out = {"low_rank": int(np.sum(lr)), "float64": int(np.sum(f64))}
    out["extended"] = len(law.SG) - out["low_rank"] - out["float64"]
    return {k: v for k, v in out.items() if v}


def _merge(a: dict[str, int], b: dict[str, int]) -> dict[str, int]:
    return {k: a.get(k, 0) + b.get(k, 0) for k in set(a) | set(b)}


@dataclass(frozen=True, eq=False)
class _FaceIntegral:
    value: Array  # (T,) children's rule summed over leaves
    allowance: Array  # (T,) Σ_leaves |children − leaf|
    tail: Array  # (k + 1,)
    rule: FaceRule


def face_integral(
    post: GPPosterior,
    box: Array,
    st: Stratum,
    per_axis: int,
    q: int,
    t: Array,
    anchors: xrule.Anchors,
    omega: Array,
    *,
    budget: int,
    precision: str = "auto",
    check: Poll | None = None,
    low: weightspace.LowRankPrior | None = None,
) -> _FaceIntegral:
    """∫_F p_{∇_F g}(0) h(t) dx at the t-grid, with its allowance (docs/box_bound.md §5).

    Leaves: the uniform mesh with ``per_axis // 2`` cells per axis, graded around the
    anchors; each leaf gets its rule (coarse) and the rule on its 2^k children (fine). The
    value is the fine sum, the allowance Σ_leaves |fine − coarse| (no cancellation between
    cells). While the allowance exceeds ADAPT_TOL of the value (weights ``omega``), the leaves
    with the largest share are replaced by their children (whose fine rule is then computed).
    """
    k = st.dimension
    if k == 0:
        ev = _evaluate(post, box, st, xrule.uniform(box, (), 1), q, t, precision, check, low)
        rule = FaceRule(
            st.describe(), 1, 1, math.inf, 0, 0, ev.precision, ev.rounding, ev.inflation
        )
        return _FaceIntegral(ev.values[0], np.zeros(len(t)), ev.tail[0], rule)
    per_cell = q**k * (1 + 2**k)
    base = xrule.uniform(box, st.free, max(1, per_axis // 2))
    leaves = xrule.graded(base, box, st.free, st.fixed, anchors, max_cells=budget // per_cell)
    coarse = _evaluate(post, box, st, leaves, q, t, precision, check, low)
    kids = _evaluate(post, box, st, xrule.children(leaves), q, t, precision, check, low)
    counts, worst = _merge(coarse.precision, kids.precision), max(coarse.rounding, kids.rounding)
    eps = max(coarse.inflation, kids.inflation)
    used = len(leaves) * per_cell
    c_val, k_val = coarse.values, kids.values.reshape(len(leaves), 2**k, -1)
    k_tail = kids.tail.reshape(len(leaves), 2**k, -1)
    rounds = 0
    while rounds < ADAPT_ROUNDS:
        err = np.abs(k_val.sum(1) - c_val) @ omega  # (C,)
        total = float(k_val.sum(axis=(0, 1)) @ omega)
        if err.sum() <= ADAPT_TOL * total:
            break
        order = np.argsort(-err)
        take = order[: int(np.searchsorted(np.cumsum(err[order]), 0.5 * err.sum())) + 1]
        if used + len(take) * 2**k * q**k * 2**k > budget:
            break
        mask = np.zeros(len(leaves), dtype=bool)
        mask[take] = True
        new_leaves = xrule.children(xrule.Cells(leaves.center[mask], leaves.half[mask]))
        new_kids = _evaluate(post, box, st, xrule.children(new_leaves), q, t, precision, check, low)
        counts, worst = _merge(counts, new_kids.precision), max(worst, new_kids.rounding)
        eps = max(eps, new_kids.inflation)
        used += len(new_leaves) * 2**k * q**k
        keep = ~mask
        leaves = xrule.Cells(
            np.concatenate([leaves.center[keep], new_leaves.center]),
            np.concatenate([leaves.half[keep], new_leaves.half]),
        )
        c_val = np.concatenate([c_val[keep], k_val[mask].reshape(-1, len(t))])
        k_val = np.concatenate([k_val[keep], new_kids.values.reshape(len(new_leaves), 2**k, -1)])
        k_tail = np.concatenate([k_tail[keep], new_kids.tail.reshape(len(new_leaves), 2**k, -1)])
        rounds += 1
    fine = k_val.sum(axis=(0, 1))
    allowance = np.abs(k_val.sum(1) - c_val).sum(0)
    total, err_total = float(fine @ omega), float(allowance @ omega)
    if err_total > UNRESOLVED_FRACTION * total and err_total > 1e-9:
        raise BoxBoundUnresolvedError(
            f"the x-quadrature of the box lower end does not resolve the integrand on a "
            f"{st.describe()} of X: after {rounds} refinement rounds and {used} evaluations its "
            f"error estimate is {err_total:.2g} against a value of {total:.2g}. Fixes: "
            "montecarlo.domain = 'grid', a larger noise_std if the real noise is larger, or "
            "fewer data points near the box (data.max_points)."
        )
    rule = FaceRule(
        st.describe(),
        len(leaves),
        used,
        xrule.smallest_half(leaves),
        len(anchors.x),
        rounds,
        counts,
        worst,
        eps,
    )
    return _FaceIntegral(fine, allowance, k_tail.sum(axis=(0, 1)), rule)


def exceedance_bound(
    post: GPPosterior,
    box: ArrayLike,
    t_min: float,
    *,
    output: int = 0,
    cells: dict[int, int] | None = None,
    nodes_per_cell: int | None = None,
    precision: str = "auto",
    check: Poll | None = None,
) -> ExceedanceBound:
    """B(u) for u ≥ t_min (and a valid, coarser bound below) for one output on the box.
    ``cells`` sets the uniform part of the mesh (fine cells per axis, by face dimension).
    ``check`` (a stop poll) runs before every block of ``NODE_BLOCK`` nodes."""
    t0 = time.perf_counter()
    box = np.asarray(box, dtype=float)
    n = len(box)
    if not 1 <= n <= MAX_DIMENSION:
        raise ArgumentError(f"the box bound supports 1 to {MAX_DIMENSION} dimensions, not {n}")
    cells = {**CELLS[n], **(cells or {})}
    q = NODES_PER_CELL[n] if nodes_per_cell is None else int(nodes_per_cell)
    t = t_grid(t_min)
    omega = chord_weights(t, float(t[0]))
    low = weightspace.cached(post, box, check) if precision in ("auto", "low_rank") else None
    if precision == "low_rank":
        if low is None:
            raise ArgumentError(
                "precision 'low_rank': the prior's rank on the box exceeds "
                f"{weightspace.RANK_RATIO} of the data points (or {weightspace.MAX_RANK})"
            )
        precision = "auto"
    # a data point farther than this (per axis) cannot ask for a split of a base cell
    base_half = np.array(
        [0.5 * (box[j, 1] - box[j, 0]) / max(1, min(cells.values()) // 2) for j in range(n)]
    )
    anchors = anchors_near(post, box, base_half / xrule.KAPPA, precision, check, low)
    # a peak wider than ANCHOR_RATIO × the uniform fine half-width is sampled by the uniform
    # rule's nodes, so its cell's |children − cell| sees it and the a-posteriori refinement
    # resolves it; only narrower peaks need the a-priori grading (the blind spot)
    fine_half = np.array([0.5 * (box[j, 1] - box[j, 0]) / max(1, cells[n]) for j in range(n)])
    narrow = np.any(anchors.width < ANCHOR_RATIO * fine_half[None], axis=1)
    graded_by = xrule.Anchors(anchors.x[narrow], anchors.width[narrow])
    total = np.zeros(len(t))
    allowance = np.zeros(len(t))
    tail = np.zeros(MAX_DIMENSION + 1)
    by: list[tuple[str, Array]] = []
    faces: list[FaceRule] = []
    budget = MAX_NODES
    for st in strata(n):
        fi = face_integral(
            post,
            box,
            st,
            cells.get(st.dimension, 1),
            q,
            t,
            graded_by,
            omega,
            budget=budget,
            precision=precision,
            check=check,
            low=low,
        )
        budget -= fi.rule.nodes
        total += fi.value
        allowance += fi.allowance
        tail[: len(fi.tail)] += fi.tail
        by.append((st.describe(), fi.value))
        faces.append(fi.rule)
    kinds = {k for f in faces for k in f.precision}
    eps = max(f.max_inflation for f in faces)
    return ExceedanceBound(
        output=output,
        t=t,
        h=total,
        allowance=allowance,
        tail=tail,
        by_stratum=tuple(by),
        nodes=sum(f.nodes for f in faces),
        cells={k: cells[k] for k in range(1, n + 1)},
        nodes_per_cell=q,
        precision="mixed" if len(kinds) > 1 else (kinds.pop() if kinds else "extended"),
        seconds=time.perf_counter() - t0,
        faces=tuple(faces),
        narrowest_width=float(np.min(anchors.width)) if len(anchors.x) else math.inf,
        rigour=rigour_low_rank(n) if eps > 0 else rigour(n),
        inflation=eps,
        low_rank=None if eps == 0 or low is None else weightspace.summary(low),
    )


# --------------------------------------------------------------------------------------------
# all outputs


@dataclass(frozen=True, eq=False)
class BoxBound:
    """P(E_box(β)) ≥ ∏_i max(0, 1 − 2 B_i(β_i)) (outputs are independent GPs)."""

    outputs: tuple[ExceedanceBound, ...]
    #: Processes the outputs were computed in (1: in the calling process).
    workers: int = 1

    def lower(self, beta: Sequence[float]) -> float:
        p = 1.0
        for b, u in zip(self.outputs, beta, strict=True):
            p *= max(0.0, 1.0 - b.sup_abs_exceedance(float(u)))
        return p

    def smallest_common_beta(self, p: float, hi: float | None = None) -> float | None:
        """Smallest common β (to 1e-9) with ``lower([β]*n) ≥ p``, or None if above ``hi``."""
        top = float(min(b.t[-1] for b in self.outputs)) if hi is None else float(hi)
        n = len(self.outputs)
        if self.lower([top] * n) < p:
            return None
        lo = float(max(b.t[0] for b in self.outputs))
        if self.lower([lo] * n) >= p:
            return lo
        while top - lo > 1e-9 * top:
            mid = 0.5 * (lo + top)
            if self.lower([mid] * n) >= p:
                top = mid
            else:
                lo = mid
        return top


def box_bound(
    model: GPModel,
    box: ArrayLike,
    t_min: float,
    *,
    cells: dict[int, int] | None = None,
    precision: str = "auto",
    n_jobs: int | None = None,
    check: Poll | None = None,
) -> BoxBound:
    """The Kac–Rice bound for every output of the model on the box.

    Outputs are independent tasks (``joblib``: the active ``parallel_config``, else loky with
    one worker per output up to the cores; one output runs in-process). Each task uses one BLAS
    thread, so the numbers do not depend on where or how many tasks ran. ``check`` (a stop
    poll) runs before every block of nodes, in the tasks too (:func:`certify.base.deadline.relay`).
    """
    posts = model.outputs
    jobs = box_jobs(len(posts), n_jobs)
    with relay(check, "box_bound") as remote:
        tasks = (
            joblib.delayed(_one_output)(post, box, t_min, i, cells, precision, remote)
            for i, post in enumerate(posts)
        )
        outputs = tuple(joblib.Parallel(n_jobs=jobs)(tasks))
    return BoxBound(outputs, workers=min(len(posts), int(joblib.effective_n_jobs(jobs))))


def box_jobs(outputs: int, n_jobs: int | None) -> int:
    """joblib's n_jobs for the box bound: ``n_jobs`` as given (the caller's RunOptions), at
    most one per output; None: one per output up to the cores (1 for one output)."""
    if n_jobs is None:
        return 1 if outputs == 1 else min(outputs, joblib.effective_n_jobs(-1))
    if n_jobs > 0:
        return min(outputs, n_jobs)
    return n_jobs


def _one_output(
    post: GPPosterior,
    box: ArrayLike,
    t_min: float,
    output: int,
    cells: dict[int, int] | None,
    precision: str,
    check: Poll | None = None,
) -> ExceedanceBound:
    with threadpool_limits(limits=1, user_api="blas"):
        return exceedance_bound(
            post, box, t_min, output=output, cells=cells, precision=precision, check=check
        )
