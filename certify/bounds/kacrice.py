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
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import joblib
import numpy as np
from numpy.typing import ArrayLike, NDArray
from threadpoolctl import threadpool_limits

from certify.base.deadline import Poll, relay
from certify.base.errors import ArgumentError
from certify.bounds import weightspace, xrule
from certify.bounds.faceintegral import FaceRule, anchors_near, face_integral
from certify.bounds.faces import chord_integral, chord_weights, strata, t_grid
from certify.bounds.fieldlaw import orders
from certify.model.gp import GPModel, GPPosterior

Array = NDArray[np.float64]


#: Dimensions of the state supported by the box bound (the one constant: the spec refuses a
#: "box" statement above it, certify.statement.spec).
MAX_DIMENSION = 3
#: Default spatial resolution for a box of dimension n: cells per axis for strata of
#: dimension 1, 2, 3, and Gauss–Legendre nodes per cell and axis.
CELLS = {1: {1: 128}, 2: {1: 128, 2: 32}, 3: {1: 48, 2: 12, 3: 8}}
NODES_PER_CELL = {1: 3, 2: 3, 3: 2}
#: A data point grades the mesh a priori when its σ-dip is narrower than this fraction of the
#: uniform rule's fine half-width (wider dips are left to the a-posteriori refinement).
ANCHOR_RATIO = 0.5
#: Integrand evaluations per output (all faces, every refinement) before the bound is refused.
MAX_NODES = 1_500_000


# --------------------------------------------------------------------------------------------
# one output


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


def _low_rank_prior(
    post: GPPosterior, box: Array, precision: str, check: Poll | None
) -> tuple[weightspace.LowRankPrior | None, str]:
    """The low-rank prior for ``auto`` and ``low_rank`` (refused where it does not pay), and the
    precision of the exact law at the nodes it leaves (``low_rank`` → ``auto``)."""
    low = weightspace.cached(post, box, check) if precision in ("auto", "low_rank") else None
    if precision == "low_rank":
        if low is None:
            raise ArgumentError(
                "precision 'low_rank': the prior's rank on the box exceeds "
                f"{weightspace.RANK_RATIO} of the data points (or {weightspace.MAX_RANK})"
            )
        precision = "auto"
    return low, precision


def _base_half(box: Array, cells: dict[int, int]) -> Array:
    """Per axis, the half-width of the coarsest base cell: a data point farther than this
    (over xrule.KAPPA) from the box cannot ask for a split of a base cell."""
    return np.array(
        [0.5 * (box[j, 1] - box[j, 0]) / max(1, min(cells.values()) // 2) for j in range(len(box))]
    )


def _narrow(anchors: xrule.Anchors, box: Array, fine_cells: int) -> xrule.Anchors:
    """The anchors that grade the mesh a priori. A peak wider than ANCHOR_RATIO × the uniform
    fine half-width is sampled by the uniform rule's nodes, so its cell's |children − cell| sees
    it and the a-posteriori refinement resolves it; only narrower peaks need the a-priori
    grading (the blind spot)."""
    fine_half = 0.5 * (box[:, 1] - box[:, 0]) / max(1, fine_cells)
    narrow = np.any(anchors.width < ANCHOR_RATIO * fine_half[None], axis=1)
    return xrule.Anchors(anchors.x[narrow], anchors.width[narrow])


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
    low, precision = _low_rank_prior(post, box, precision, check)
    anchors = anchors_near(post, box, _base_half(box, cells) / xrule.KAPPA, precision, check, low)
    graded_by = _narrow(anchors, box, cells[n])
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
