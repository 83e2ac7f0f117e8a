"""What a lower-bound method contributes to the report (the report-side counterpart of
:class:`certify.statement.lowerbase.LowerBound`).

A method of the statement layer cannot write report markup (the report sits above the
statement), so each method has a report part here, keyed by the same name
(:data:`certify.report.lower_parts.REPORT_PARTS`). A part reads the certificate's predicate and
returns a :class:`PartView`: the pieces the report's sections place where the method's words
belong (the verdict, its cards, the error bounds, the Monte-Carlo details, Fig. 4's note).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol

from certify.report.html import Markup

Card = tuple[str, Any, Any]
"""A verdict card: (label, value, note)."""


@dataclass(frozen=True)
class PartView:
    """A method's pieces of the report, read from one predicate.

    ``where``: where the event is asserted ("for every x …"); ``caveat``: what to know about
    that; ``statement``: a paragraph after the event in the verdict; ``probability_note``: words
    after the Probability card's note; ``lead_cards`` go after the Probability card,
    ``domain_cards`` after the threshold; ``grid_column``: the per-output table shows the
    grid-only interval beside the certified one (``interval_header`` names the latter);
    ``bound_block``: the method's block under "Error bounds"; ``method_notes``: paragraphs
    after the Monte-Carlo method statement.
    """

    where: str
    caveat: Markup | str
    statement: Markup | None = None
    probability_note: str = ""
    lead_cards: tuple[Card, ...] = ()
    domain_cards: tuple[Card, ...] = ()
    grid_column: bool = False
    interval_header: str = "interval (this output)"
    bound_block: Markup | None = None
    method_notes: tuple[Markup, ...] = ()


class ReportPart(Protocol):
    """A lower-bound method's part of the report."""

    name: str
    place: str
    """Where the certified interval holds, in a few words ("on the grid points")."""

    def view(self, pred: Mapping[str, Any]) -> PartView:
        """The method's pieces of the report of ``pred`` (a ReportError names a bad field)."""
        ...

    def figure_note(self, pred: Mapping[str, Any], curve: Any) -> Markup | None:
        """A note under the figures on the method's overlay of Fig. 4 (``curve``: the
        recomputed overlay, or None when it was not recomputed)."""
        ...
