"""The x-integral of the Kac–Rice integrand over one face of the box (docs/box_bound.md §5).

Gauss–Legendre on the cells of a mesh (``certify.bounds.xrule``) that starts uniform, is graded
around every data point down to the width of its σ-dip, and is refined where a cell's rule
and the rule on its children disagree most; the value is the children's rule and
Σ_cells |children − cell| is its allowance. The posterior law at the nodes comes from
``certify.bounds.fieldlaw`` (long double, or float64 with a rounding bound and a long-double
rescue) or from the low-rank prior of ``certify.bounds.weightspace``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from certify.base.deadline import Poll
from certify.base.errors import BoxBoundUnresolvedError
from certify.bounds import weightspace, xrule
from certify.bounds.faces import Stratum, h_values, stratum_law, tail_polynomial
from certify.bounds.fieldlaw import HAS_EXTENDED, NormalizedLaw, normalized_law
from certify.model.gp import GPPosterior

Array = NDArray[np.float64]

#: Nodes per block (memory: NODE_BLOCK × len(t) × INNER_NODES values for n = 3).
NODE_BLOCK = 1024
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


def _corner_integral(
    post: GPPosterior,
    box: Array,
    st: Stratum,
    q: int,
    t: Array,
    precision: str,
    check: Poll | None,
    low: weightspace.LowRankPrior | None,
) -> _FaceIntegral:
    """The "integral" over a corner (a face of dimension 0): the integrand at that point."""
    ev = _evaluate(post, box, st, xrule.uniform(box, (), 1), q, t, precision, check, low)
    rule = FaceRule(st.describe(), 1, 1, math.inf, 0, 0, ev.precision, ev.rounding, ev.inflation)
    return _FaceIntegral(ev.values[0], np.zeros(len(t)), ev.tail[0], rule)


def _check_resolved(st: Stratum, rounds: int, used: int, total: float, err_total: float) -> None:
    """Refuse a face whose allowance is above UNRESOLVED_FRACTION of its value."""
    if err_total > UNRESOLVED_FRACTION * total and err_total > 1e-9:
        raise BoxBoundUnresolvedError(
            f"the x-quadrature of the box lower end does not resolve the integrand on a "
            f"{st.describe()} of X: after {rounds} refinement rounds and {used} evaluations its "
            f"error estimate is {err_total:.2g} against a value of {total:.2g}. Fixes: "
            "montecarlo.domain = 'grid', a larger noise_std if the real noise is larger, or "
            "fewer data points near the box (data.max_points)."
        )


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
        return _corner_integral(post, box, st, q, t, precision, check, low)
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
    _check_resolved(st, rounds, used, float(fine @ omega), float(allowance @ omega))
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
