"""The report's parts of the lower-bound methods (certify.report.lower_parts).

The report looks a certificate's part up by its method's name; a method registered in the
statement layer without a report part (the "zero" bound of tests/test_lower_registry.py)
still renders, by the generic part, with no edit of the report.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import Any

import pytest
from test_lower_registry import ZeroBound, _problem

from certify.pipeline import certify
from certify.report import lower_parts
from certify.report.fields import ReportError, certified_interval, interval_text, lower_text
from certify.report.render import Signature, render_report
from certify.statement import lower


@pytest.fixture
def zero_statement() -> Iterator[dict[str, Any]]:
    lower.register(ZeroBound())
    try:
        yield certify(_problem("zero")).statement
    finally:
        lower.unregister("zero")


def _text(html: str) -> str:
    return re.sub(r"\s+", " ", re.sub(r"<[^>]+>", " ", html))


def test_the_report_parts_are_the_built_in_methods() -> None:
    assert tuple(lower_parts.REPORT_PARTS) == tuple(lower.REGISTRY)
    assert all(p.name == k for k, p in lower_parts.REPORT_PARTS.items())


def test_a_method_without_a_report_part_renders(zero_statement: dict[str, Any]) -> None:
    pred = zero_statement["predicate"]
    pb = pred["probabilistic_bound"]
    assert "zero" not in lower_parts.REPORT_PARTS
    assert isinstance(lower_parts.part_of(pred), lower_parts.GenericPart)
    lower.register(ZeroBound())  # registered: its own words of where the bound holds
    try:
        text = _text(render_report(zero_statement, Signature(False), figures=False))
    finally:
        lower.unregister("zero")
    ci = interval_text(pb["interval"])
    assert "Lower end (zero)" in text and "lower end: zero" in text
    assert f"The lower end {lower_text(certified_interval(pred))} is the zero bound" in text
    assert ci in text and interval_text(pb["grid_interval"]) in text
    assert "for every x anywhere" in text
    assert "method zero" in text and "value 0" in text  # the section as a definition list
    # not registered here (a certificate from elsewhere): still a report, in generic words
    text = _text(render_report(zero_statement, Signature(False), figures=False))
    assert "where the zero lower bound holds" in text and "Lower end (zero)" in text


def test_a_method_without_a_part_or_a_section_names_the_field(
    zero_statement: dict[str, Any],
) -> None:
    del zero_statement["predicate"]["probabilistic_bound"]["lower_bound"]
    with pytest.raises(ReportError, match=r"probabilistic_bound\.domain: 'zero' has no report"):
        render_report(zero_statement, Signature(False), figures=False)


def test_the_demo_summary_says_where_by_the_part() -> None:
    assert lower_parts.part_named("box").place == "on the continuous box X"
    assert lower_parts.part_named("grid").place == "on the grid points"
    assert lower_parts.part_named("zero").place == "where the zero lower bound holds"
