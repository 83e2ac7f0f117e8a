"""The registry of lower-bound methods (certify.statement.lower).

A new method is one class and one ``register`` call: the trivial "zero" bound below (its lower
end is 0, valid on any domain) touches nothing else, and a certification with it runs through
the pipeline, the certificate builder and the certificate schema (the ``lower_bound`` union).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Literal, get_args

import pytest
from specs import small_paper_spec

from certify.base.errors import ArgumentError, SpecError
from certify.bounds.stats import ConfidenceInterval, ProbabilisticBound
from certify.cli_output import summary_lines
from certify.pipeline import certify
from certify.statement import certificate, lower
from certify.statement.lowerbase import LowerResult, Prepared, Shown, grid_bound
from certify.statement.section import Section
from certify.statement.spec import Problem, parse_spec
from certify.statement.spec_schema import MonteCarloSpec

# --- the new member: its own code ------------------------------------------------------------


class ZeroSection(Section):
    method: Literal["zero"]
    value: float


@dataclass(frozen=True)
class ZeroStatement:
    interval: ConfidenceInterval
    per_dimension: tuple[ConfidenceInterval, ...]
    method: str = "Lower end: 0 (valid on any domain)."


class ZeroBound:
    name = "zero"
    stage: str | None = None
    section: type[Section] | None = ZeroSection
    gate_lower_end: str | None = None
    gate_words: str | None = None
    gate_note: str | None = None
    caveat = ""
    where = "anywhere"

    def __init__(self, max_n: int = 10) -> None:
        self.max_n = max_n

    def supports(self, n: int) -> str | None:
        return None if n <= self.max_n else f"the zero bound takes n ≤ {self.max_n}"

    def _own(self, prob: ProbabilisticBound) -> LowerResult:
        statement = ZeroStatement(
            ConfidenceInterval(0.0, prob.interval.hi),
            tuple(ConfidenceInterval(0.0, d.interval.hi) for d in prob.per_dimension),
        )
        return LowerResult(self.name, prob, None, statement)

    def compute(
        self, problem: Problem, model: Any, sigma_bar: Any, T: Any, check: Any, n_jobs: Any
    ) -> LowerResult:
        prob, search = grid_bound(problem, sigma_bar, T)
        return dataclasses.replace(self._own(prob), search=search)

    def prepare(self, problem: Problem, model: Any, beta: Any, check: Any, n_jobs: Any) -> Prepared:
        return Prepared(0.0)

    def stopped(self, grid: ProbabilisticBound, prepared: Prepared) -> LowerResult:
        return self._own(grid)

    def certificate_section(self, result: LowerResult) -> Section | None:
        return ZeroSection(method="zero", value=0.0)

    def search_update(self, result: LowerResult, found: Any) -> dict[str, Any]:
        return {}

    def guarantee(self, problem: Problem, result: LowerResult, shown: Shown) -> str:
        assert result.statement is not None
        return f"P(E(beta)) lies in {shown(result.statement.interval)} (lower end: zero)."

    def sequential_guarantee(
        self,
        problem: Problem,
        result: LowerResult,
        seq: Any,
        sample: str,
        verdict: str,
        shown: Shown,
    ) -> str:
        return f"{self.guarantee(problem, result, shown)} Upper end: {sample}; {verdict}."

    def computed_lower_end(self, pb: Any) -> bool:
        return True

    def summary_lines(self, pb: Any) -> list[str]:
        return [f"lower end   {pb['lower_bound']['value']} (the zero bound)"]


# --- the tests -------------------------------------------------------------------------------


@pytest.fixture
def zero() -> Iterator[ZeroBound]:
    member = ZeroBound()
    lower.register(member)
    try:
        yield member
    finally:
        lower.unregister("zero")


def _problem(domain: str, **montecarlo: Any) -> Problem:
    spec = small_paper_spec()
    spec["montecarlo"].update(domain="grid", **montecarlo)
    problem = parse_spec(spec)
    mc = dataclasses.replace(problem.montecarlo, domain=domain)
    return dataclasses.replace(problem, montecarlo=mc)


def test_the_built_in_members_are_the_spec_domains() -> None:
    assert tuple(lower.REGISTRY) == ("box", "grid")
    assert get_args(MonteCarloSpec.model_fields["domain"].annotation) == tuple(lower.REGISTRY)
    assert lower.member("box").supports(4) is not None and lower.member("grid").supports(9) is None
    with pytest.raises(ArgumentError, match="not a lower-bound method"):
        lower.member("nope")
    with pytest.raises(ArgumentError, match="built-in"):
        lower.unregister("grid")


def test_a_new_member_runs_end_to_end(zero: ZeroBound) -> None:
    r = certify(_problem("zero"))
    pb = r.predicate["probabilistic_bound"]
    assert pb["domain"] == "zero"
    assert pb["lower_bound"] == {"method": "zero", "value": 0.0}
    assert pb["interval"][0] == 0.0 and pb["interval"][1] == pb["grid_interval"][1]
    assert all(d["interval"][0] == 0.0 for d in pb["per_dimension"])
    assert "(lower end: zero)" in r.predicate["guarantee"]
    assert r.lower_bound is not None and r.lower_bound.method == "zero" and r.box is None
    assert "box_bound" not in {s.stage for s in r.stages}
    lines = summary_lines(r.statement)
    assert "lower end   0 (the zero bound)" in lines  # the JSON number 0.0 reads back as 0
    assert any("for all x anywhere" in line for line in lines)
    # The schema follows the registry: the statement validates, and lower_bound is a union
    # discriminated by method.
    parsed = certificate.parse_statement(r.statement)
    assert parsed.predicate.probabilistic_bound.lower_bound == ZeroSection(method="zero", value=0)
    schema = json.dumps(certificate.json_schema())
    assert '"ZeroSection"' in schema and '"discriminator"' in schema


def test_a_new_member_gates_a_sequential_run(zero: ZeroBound) -> None:
    r = certify(_problem("zero", stop={"min_probability": 0.5}))
    pb = r.predicate["probabilistic_bound"]
    assert pb["domain"] == "zero" and pb["sequential"] is True
    assert pb["interval"][0] == 0.0 and pb["decision"] in ("fail", "undecided")
    assert pb["stopping_rule"]["lower_end"] == "confidence_sequence"


def test_the_published_schema_is_back_once_the_member_is_gone() -> None:
    member = ZeroBound()
    lower.register(member)
    lower.unregister("zero")
    assert certificate.json_schema_text() == certificate.SCHEMA_PATH.read_text(encoding="utf-8")
    bad = {"method": "zero", "value": 0.0}
    stmt = certify(_problem("grid")).statement
    stmt["predicate"]["probabilistic_bound"]["lower_bound"] = bad
    with pytest.raises(Exception, match="lower_bound"):
        certificate.parse_statement(stmt)


def test_a_member_refusing_the_problem_is_a_spec_error() -> None:
    lower.register(ZeroBound(max_n=1))
    try:
        with pytest.raises(SpecError, match=r"montecarlo\.domain: the zero bound takes n ≤ 1"):
            certify(_problem("zero"))
    finally:
        lower.unregister("zero")
