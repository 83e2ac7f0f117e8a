"""The Kac–Rice box bound (``montecarlo.domain: "box"``): the lower end holds on the continuous
box X (docs/box_bound.md). It wraps :mod:`certify.bounds.kacrice` (the bound) and
:mod:`certify.bounds.boxstatement` (the interval [box lower, grid upper]) and writes the
certificate's ``lower_bound`` section.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, Literal

from pydantic import Field

from certify.base.errors import InfeasibleError
from certify.bounds.boxstatement import LOWER_METHOD, BoxStatement, box_statement, box_t_min
from certify.statement.lowerbase import LowerResult, Prepared, Shown, grid_bound
from certify.statement.section import Section, absent_if_none
from certify.statement.sequential import BOX_NOTE
from certify.statement.spec_problem import BOX_MAX_DIMENSION, ProbabilityBound

if TYPE_CHECKING:
    from certify.bounds.kacrice import BoxBound, ExceedanceSummary
    from certify.bounds.rkhs import SigmaBar
    from certify.bounds.stats import BetaForProbability, ProbabilisticBound
    from certify.model.gp import GPModel
    from certify.statement.lowerbase import Check
    from certify.statement.sequential import SequentialBound
    from certify.statement.spec import Problem

__all__ = ["BoxLowerBoundSection", "KacRiceBox", "KacRiceSection", "kac_rice_section"]

_absent_if_none = absent_if_none


class KacRiceSection(Section):
    """B_i(β_i) ≥ E[# local maxima of g_i above β_i on the faces of X] for one output."""

    output: int
    beta: float
    expected_maxima_above_beta: float
    quadrature_allowance: float = Field(
        description="part of the value that is the x-quadrature allowance"
    )
    sup_abs_exceedance_bound: float = Field(description="min(1, 2 B_i(β_i)) ≥ P(sup_X |g_i| > β_i)")
    by_stratum: dict[str, float]
    spatial_nodes: int
    cells_per_axis: dict[str, int]
    nodes_per_cell: int
    t_grid: dict[str, float]
    precision: str = Field(
        description="precision of the posterior law: extended, float64 or mixed (see "
        "precision_nodes)"
    )
    precision_nodes: dict[str, int] | None = Field(
        None,
        exclude_if=_absent_if_none,
        description="integrand evaluations per precision of the posterior law (extended: long "
        "double with a refined solve; float64: first-order rounding bound of σ² within "
        "max_float64_rounding)",
    )
    max_float64_rounding: float | None = Field(
        None,
        exclude_if=_absent_if_none,
        description="largest first-order rounding bound of σ² (relative) at a float64 node",
    )
    mesh: dict[str, dict[str, float]] | None = Field(
        None,
        exclude_if=_absent_if_none,
        description="per kind of face: leaf cells, integrand evaluations and the smallest cell "
        "half-width of the x-quadrature (graded around the data points' σ-dips)",
    )
    anchors: int | None = Field(
        None,
        exclude_if=_absent_if_none,
        description="data points in or near X whose σ-dip graded the mesh",
    )
    narrowest_width: float | None = Field(
        None,
        exclude_if=_absent_if_none,
        description="the narrowest σ-dip width 1/sd(∂_j g(x_p)) over those data points",
    )
    low_rank: dict[str, float] | None = Field(
        None,
        exclude_if=_absent_if_none,
        description="the posterior law from a low-rank prior (docs/box_bound.md §8): its rank, "
        "the factor's largest residual variance (prior_residual, relative to s²), the data "
        "residual against the noise (data_residual_over_noise), the float64 rounding level η "
        "(rounding, an estimate), the largest node inflation ε (epsilon) and κ = (1 + η + ε)/"
        "(1 − η); the bound is κ^{m/2} B(β/√κ)",
    )


class BoxLowerBoundSection(Section):
    """How the lower end valid on the continuous box was found (docs/box_bound.md)."""

    method: Literal[LOWER_METHOD]  # type: ignore[valid-type]  # the discriminator
    winner: str
    candidates: dict[str, float]
    lowered_to_grid_upper_end: bool
    kac_rice: list[KacRiceSection]
    rigour: dict[str, str] | None = Field(
        None,
        exclude_if=_absent_if_none,
        description="each part of the lower end: 'bound' (proved to go the right way, "
        "docs/box_bound.md) or 'estimate' (an a-posteriori error estimate, shown conservative "
        "by benchmarks/box_reference.py); 'overall' is 'estimate' if any part is",
    )


def kac_rice_section(k: ExceedanceSummary) -> KacRiceSection:
    first, last, nodes = k.t_grid
    return KacRiceSection(
        output=k.output,
        beta=k.beta,
        expected_maxima_above_beta=k.expected_maxima_above_beta,
        quadrature_allowance=k.quadrature_allowance,
        sup_abs_exceedance_bound=k.sup_abs_exceedance_bound,
        by_stratum=dict(k.by_stratum),
        spatial_nodes=k.spatial_nodes,
        cells_per_axis=dict(k.cells_per_axis),
        nodes_per_cell=k.nodes_per_cell,
        t_grid={"from": first, "to": last, "nodes": nodes},
        precision=k.precision,
        precision_nodes=dict(k.precision_nodes) or None,
        max_float64_rounding=k.max_float64_rounding,
        mesh={kind: dict(v) for kind, v in k.mesh.items()} or None,
        anchors=k.anchors,
        narrowest_width=k.narrowest_width,
        low_rank=None if k.low_rank is None else dataclasses.asdict(k.low_rank),
    )


class KacRiceBox:
    """The lower-bound member ``"box"``: Π_i max(0, 1 − 2 B_i(β_i)) on the continuous box."""

    name = "box"
    stage: str | None = "box_bound"
    section: type[Section] | None = BoxLowerBoundSection
    gate_lower_end: str | None = "kac_rice"
    gate_words: str | None = "the box's Kac–Rice lower end at β"
    gate_note: str | None = BOX_NOTE
    caveat = ""
    where = "in the box X"

    def supports(self, n: int) -> str | None:
        if n <= BOX_MAX_DIMENSION:
            return None
        return (
            f"the box statement is supported for n ≤ {BOX_MAX_DIMENSION} states, this spec "
            f'has n = {n}; set "domain": "grid" for a statement on the grid points only'
        )

    def compute(
        self,
        problem: Problem,
        model: GPModel,
        sigma_bar: tuple[SigmaBar, ...],
        T: Any,
        check: Check,
        n_jobs: int | None,
    ) -> LowerResult:
        """β from the spec or, in probability mode, the smallest common β whose Kac–Rice box
        lower end reaches p; the upper end from the grid."""
        from certify.bounds import kacrice, stats

        bound, confidence = problem.bound, problem.montecarlo.confidence
        box_x = problem.sets.state
        search: BetaForProbability | None
        if isinstance(bound, ProbabilityBound):
            grid_found = stats.beta_for_probability(T, bound.probability, confidence)
            start = max(0.5, (grid_found.beta or 3.0) - 1.0)  # the box β is rarely much smaller
            kr = kacrice.box_bound(model, box_x, start, n_jobs=n_jobs, check=check)
            beta = kr.smallest_common_beta(bound.probability)
            if beta is None:
                top = float(min(b.t[-1] for b in kr.outputs))
                raise InfeasibleError(
                    f"bound.probability: {bound.probability} is out of reach on the box: even at "
                    f"β = {top:.3g} the Kac–Rice lower end is {kr.lower([top] * problem.n):.6g}"
                )
            prob, search = stats.bound_for_beta(T, beta, confidence), grid_found
        else:
            prob, search = grid_bound(problem, sigma_bar, T)
            kr = kacrice.box_bound(model, box_x, box_t_min(prob.beta), n_jobs=n_jobs, check=check)
        return LowerResult(self.name, prob, search, box_statement(prob, kr), kr, kr.workers)

    def prepare(
        self,
        problem: Problem,
        model: GPModel,
        beta: tuple[float, ...],
        check: Check,
        n_jobs: int | None,
    ) -> Prepared:
        """The Kac–Rice bound at β before sampling: its lower end decides the pass side."""
        from certify.bounds import kacrice

        kr = kacrice.box_bound(
            model, problem.sets.state, box_t_min(beta), n_jobs=n_jobs, check=check
        )
        return Prepared(kr.lower(beta), kr, kr.workers)

    def stopped(self, grid: ProbabilisticBound, prepared: Prepared) -> LowerResult:
        kr: BoxBound = prepared.detail
        return LowerResult(self.name, grid, None, box_statement(grid, kr), kr, kr.workers)

    def certificate_section(self, result: LowerResult) -> Section | None:
        box: BoxStatement = result.statement  # type: ignore[assignment]  # compute made it
        return BoxLowerBoundSection(
            method=LOWER_METHOD,
            winner=box.lower_winner,
            candidates=dict(box.lower_candidates),
            lowered_to_grid_upper_end=box.clamped,
            kac_rice=[kac_rice_section(k) for k in box.kac_rice],
            rigour=dict(box.kac_rice[0].rigour) if box.kac_rice else None,
        )

    def search_update(self, result: LowerResult, found: BetaForProbability) -> dict[str, Any]:
        """β is read off the box lower end (the grid's own search stays as ``grid_beta``)."""
        box: BoxStatement = result.statement  # type: ignore[assignment]
        beta = box.kac_rice[0].beta
        return {
            "reachable": True,
            "beta": beta,
            "message": (
                f"common β = {beta:.6g} is the smallest whose Kac–Rice box lower end is ≥ "
                f"{found.probability} (the box lower end needs no sample; on the grid alone: "
                f"{found.message})"
            ),
            "domain": "box",
            "grid_beta": found.beta,
        }

    def guarantee(self, problem: Problem, result: LowerResult, shown: Shown) -> str:
        mc, prob = problem.montecarlo, result.probabilistic
        assert result.statement is not None
        grid = "x".join(map(str, mc.grid))
        return (
            f"With confidence {mc.confidence:.12g}, the posterior probability of the event "
            "E(beta) = {|f_i(x) - mu_i(x)| <= beta_i sigma_i(x) for all x in the continuous box "
            f"X and all i}} lies in {shown(result.statement.interval)}. The lower end is a "
            "deterministic Kac-Rice bound on the expected number of local maxima of the "
            "normalized error above beta (valid for the whole box, see lower_bound); the upper "
            f"end is the Clopper-Pearson end of {prob.successes} of {mc.realizations} posterior "
            f"realizations on the {grid} grid (grid-only interval {shown(prob.interval)})."
        )

    def sequential_guarantee(
        self,
        problem: Problem,
        result: LowerResult,
        seq: SequentialBound,
        sample: str,
        verdict: str,
        shown: Shown,
    ) -> str:
        assert result.statement is not None
        return (
            f"With confidence {seq.rule.confidence:.12g}, the posterior probability of the event "
            "E(beta) = {|f_i(x) - mu_i(x)| <= beta_i sigma_i(x) for all x in the continuous box "
            f"X and all i}} lies in {shown(result.statement.interval)}. The lower end holds for "
            "the continuous box: a deterministic Kac-Rice bound on the expected number of local "
            "maxima of the normalized error above beta (see lower_bound), computed before "
            "sampling; it uses none of the confidence budget, so no split of delta is needed. "
            f"The upper end is that of {sample} (grid-only interval "
            f"{shown(result.probabilistic.interval)}); so the interval is valid at that "
            f"data-dependent stopping time. {verdict[0].upper()}{verdict[1:]}."
        )

    def computed_lower_end(self, pb: Mapping[str, Any]) -> bool:
        """The Kac–Rice end (a float64 integral) unless it was lowered to the grid's upper end."""
        lb = pb.get("lower_bound") or {}
        return lb.get("winner") == "kac_rice" and not lb.get("lowered_to_grid_upper_end", False)

    def summary_lines(self, pb: Mapping[str, Any]) -> list[str]:
        from certify.bounds.stats import ConfidenceInterval, round_outward

        g = round_outward(ConfidenceInterval(*pb["grid_interval"]), 6)
        return [
            f"grid only   [{g.lo:.6f}, {g.hi:.6f}]  (lower end on the box: "
            f"{pb['lower_bound']['winner']})"
        ]
