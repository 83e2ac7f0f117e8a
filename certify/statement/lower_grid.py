"""The grid statement: the lower end is the grid Monte-Carlo's own (``montecarlo.domain: "grid"``).

A maximum over grid points cannot exceed the maximum over the continuous box, so this lower end
is optimistic for the box; the upper end stays valid. No section of its own in the certificate.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from certify.statement.lowerbase import LowerResult, Prepared, Shown, grid_bound

if TYPE_CHECKING:
    from certify.bounds.rkhs import SigmaBar
    from certify.bounds.stats import BetaForProbability, ProbabilisticBound
    from certify.model.gp import GPModel
    from certify.statement.lowerbase import Check
    from certify.statement.section import Section
    from certify.statement.sequential import SequentialBound
    from certify.statement.spec import Problem

__all__ = ["GRID_CAVEAT", "GridBound"]

GRID_CAVEAT = (
    " A sup over a grid is below the sup over the box, so the lower end is optimistic for the "
    "continuous box; the upper end stays valid."
)


class GridBound:
    """The lower-bound member ``"grid"``: the grid's Clopper–Pearson end (or its CS's)."""

    name = "grid"
    stage: str | None = None
    section: type[Section] | None = None
    gate_lower_end: str | None = None
    gate_words: str | None = None
    gate_note: str | None = None
    caveat = GRID_CAVEAT
    where = "on the grid"

    def supports(self, n: int) -> str | None:
        return None

    def compute(
        self,
        problem: Problem,
        model: GPModel,
        sigma_bar: tuple[SigmaBar, ...],
        T: Any,
        check: Check,
        n_jobs: int | None,
    ) -> LowerResult:
        prob, search = grid_bound(problem, sigma_bar, T)
        return LowerResult(self.name, prob, search)

    def prepare(
        self,
        problem: Problem,
        model: GPModel,
        beta: tuple[float, ...],
        check: Check,
        n_jobs: int | None,
    ) -> Prepared:
        return Prepared(None)

    def stopped(self, grid: ProbabilisticBound, prepared: Prepared) -> LowerResult:
        return LowerResult(self.name, grid)

    def certificate_section(self, result: LowerResult) -> Section | None:
        return None

    def search_update(self, result: LowerResult, found: BetaForProbability) -> dict[str, Any]:
        return {}

    def guarantee(self, problem: Problem, result: LowerResult, shown: Shown) -> str:
        mc, prob = problem.montecarlo, result.probabilistic
        grid = "x".join(map(str, mc.grid))
        return (
            f"With confidence {mc.confidence:.12g}, the posterior probability of the event "
            "E(beta) = {|f_i(x) - mu_i(x)| <= beta_i sigma_i(x) for all grid points x and all i} "
            f"lies in {shown(prob.interval)} (Clopper-Pearson, {prob.successes} of "
            f"{mc.realizations} posterior realizations on the {grid} grid over X)."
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
        return (
            f"With confidence {seq.rule.confidence:.12g}, the posterior probability of the event "
            "E(beta) = {|f_i(x) - mu_i(x)| <= beta_i sigma_i(x) for all grid points x and all "
            f"i}} lies in {shown(result.probabilistic.interval)}: {sample}; {verdict}."
        )

    def computed_lower_end(self, pb: Mapping[str, Any]) -> bool:
        return False

    def summary_lines(self, pb: Mapping[str, Any]) -> list[str]:
        return []
