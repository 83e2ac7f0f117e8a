"""The report parts of the lower-bound methods, keyed by the method names of
:data:`certify.statement.lower.REGISTRY`.

The report looks a certificate's part up by its ``probabilistic_bound.domain`` (the method that
made its lower end, "grid" when absent) and places the part's pieces; it never branches on a
method's name. A method without a part here — a member registered after the built-in ones —
still renders: :class:`GenericPart` names the method, states its lower end and lists its
``lower_bound`` section as a definition list.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from certify.base.errors import ArgumentError
from certify.report.blocks import code, facts_block
from certify.report.box_part import BoxPart
from certify.report.fields import (
    ReportError,
    certified_interval,
    domain_of,
    g6,
    interval_text,
    lower_text,
    value_at,
)
from certify.report.html import Markup, join, tag
from certify.report.part_base import PartView, ReportPart
from certify.statement import lower

GRID_CAVEAT = (
    "A maximum over grid points cannot exceed the maximum over the continuous box, so the "
    "lower end is optimistic for the box X; the upper end stays valid."
)


class GridPart:
    """The "grid" method's part: the event on the grid points, the grid's caveat."""

    name = "grid"
    place = "on the grid points"

    def view(self, pred: Mapping[str, Any]) -> PartView:
        pb = pred["probabilistic_bound"]
        grid = "×".join(str(g) for g in pb.get("grid") or []) or "the"
        return PartView(
            where=f"for every x on the {grid} grid over X",
            caveat=GRID_CAVEAT,
            domain_cards=(("Domain", str(pb["domain"]), "grid points only"),)
            if "domain" in pb
            else (),
        )

    def figure_note(self, pred: Mapping[str, Any], curve: Any) -> Markup | None:
        return None


def _where_words(name: str) -> tuple[str, str]:
    """(where, caveat) of a method from its statement-layer member, when it is registered."""
    try:
        member = lower.member(name)
    except ArgumentError:  # a certificate of a method this installation does not know
        return f"for every x where the {name} lower bound holds", ""
    return f"for every x {member.where}", member.caveat


class GenericPart:
    """The part of a method without a report part of its own."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.place = f"where the {name} lower bound holds"

    def view(self, pred: Mapping[str, Any]) -> PartView:
        where = "probabilistic_bound.lower_bound"
        section = value_at(pred, where)
        if not isinstance(section, Mapping):
            raise ReportError(
                f"predicate.probabilistic_bound.domain: {self.name!r:.80} has no report part, "
                f"and the certificate no {where} section to show"
            )
        pb = pred["probabilistic_bound"]
        ci = certified_interval(pred)
        here, caveat = _where_words(self.name)
        block = join(
            tag("h3", f"Lower end ({self.name})", id="lower-bound"),
            tag(
                "p",
                "The lower end ",
                tag("strong", lower_text(ci)),
                " is the ",
                code(self.name),
                " bound (probabilistic_bound.lower_bound); the upper end is the grid "
                "Monte-Carlo's Clopper–Pearson end.",
            ),
            facts_block([(str(k), g6(v)) for k, v in section.items()]),
        )
        grid = pb.get("grid_interval")
        return PartView(
            where=here,
            caveat=caveat or f"The lower end is the {self.name} bound's: see Error bounds.",
            probability_note=f", lower end by {self.name}",
            lead_cards=(("Grid only", interval_text(grid), "grid points alone"),)
            if isinstance(grid, list)
            else (),
            domain_cards=(("Domain", self.name, f"lower end: {self.name}"),),
            grid_column=True,
            interval_header=f"interval (this output, {self.name})",
            bound_block=block,
        )

    def figure_note(self, pred: Mapping[str, Any], curve: Any) -> Markup | None:
        return None


REPORT_PARTS: dict[str, ReportPart] = {"box": BoxPart(), "grid": GridPart()}
"""The report part of every built-in lower-bound method, by the method's name."""


def part_of(pred: Mapping[str, Any]) -> ReportPart:
    """The report part of the method that made the certificate's lower end."""
    return part_named(domain_of(pred))


def part_named(name: str) -> ReportPart:
    """The report part of the lower-bound method ``name`` (the generic one when it has none)."""
    return REPORT_PARTS.get(name) or GenericPart(name)


def view_of(pred: Mapping[str, Any]) -> PartView:
    """The pieces of the report the certificate's lower-bound method contributes."""
    return part_of(pred).view(pred)
