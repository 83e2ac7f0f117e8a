"""The report part of the "box" lower bound (Kac–Rice, docs/box_bound.md): the box statement in
the verdict, its cards, the box lower end under "Error bounds" and the note on Fig. 4's
recomputed Kac–Rice curve."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from certify.report.blocks import code, facts_block, status_mark, table_block
from certify.report.fields import (
    BoxReading,
    bound_text,
    box_reading,
    interval_text,
    lower_text,
    probability_down,
    value_at,
)
from certify.report.html import Markup, join, tag
from certify.report.part_base import PartView


def _allowance_words(box: BoxReading) -> str:
    a = box.discretization_allowance
    if a >= 0:
        return (
            f"discretization allowance grid_interval[0] − interval[0] = {a:.3g}: what the "
            "statement on the whole box gives up against the grid points alone"
        )
    return (
        f"grid_interval[0] − interval[0] = {a:.3g}: here the box lower end is above the grid's "
        "own lower end, because the Kac–Rice bound is deterministic and spends none of the "
        "confidence budget, while the grid's Clopper–Pearson end carries the sampling error"
    )


def box_paragraph(box: BoxReading) -> Markup:
    """How the certified interval of a "box" certificate is made, in words."""
    return tag(
        "p",
        "The lower end ",
        tag("strong", lower_text(box.interval)),
        f" is the {box.winner.replace('_', '–').title()} bound on the box "
        f"(lower_bound.winner = {box.winner})",
        " — deterministic given the model, it uses none of the confidence budget"
        if box.winner == "kac_rice"
        else None,
        "; the upper end is the grid Monte-Carlo's Clopper–Pearson end, valid for the box "
        "because the box event is contained in the grid event. Grid-only interval ",
        tag("strong", interval_text(box.grid_interval), id="grid-interval"),
        f" ({_allowance_words(box)}).",
        " The box value exceeded the grid's upper end and was lowered to it (lowering a lower "
        "bound keeps it valid)."
        if box.lowered_to_grid_upper_end
        else None,
        class_="event box",
        id="box-statement",
    )


def _kac_rice_words() -> Markup:
    """The Kac–Rice box lower end in words (docs/box_bound.md)."""
    return tag(
        "p",
        "P(sup",
        tag("sub", "X"),
        " |g",
        tag("sub", "i"),
        "| > β",
        tag("sub", "i"),
        ") ≤ min(1, 2B",
        tag("sub", "i"),
        "(β",
        tag("sub", "i"),
        ")), with B",
        tag("sub", "i"),
        "(β",
        tag("sub", "i"),
        ") an upper bound of the expected number of local maxima of the normalized error g",
        tag("sub", "i"),
        " = (f",
        tag("sub", "i"),
        " − μ",
        tag("sub", "i"),
        ")/σ",
        tag("sub", "i"),
        " above β",
        tag("sub", "i"),
        " on the faces of X; the lower end is Π",
        tag("sub", "i"),
        " max(0, 1 − 2B",
        tag("sub", "i"),
        "). B",
        tag("sub", "i"),
        " includes the quadrature allowance: the x-integral is Gauss–Legendre on a mesh "
        "graded around every data point down to the width of its σ-dip, and the allowance "
        "is the sum over cells of the difference between a cell's rule and its children's "
        "(an a-posteriori estimate, not a proof: docs/box_bound.md §5; see rigour).",
    )


def box_bound_part(pred: Mapping[str, Any], box: BoxReading) -> Markup:
    """The box lower end (docs/box_bound.md): the bound that won, and Kac–Rice per output."""
    rows = [
        (
            f"output {k.output + 1}",
            f"{k.beta:.6g}",
            bound_text(k.expected_maxima, "up"),
            bound_text(k.quadrature_allowance, "up"),
            bound_text(k.sup_abs_exceedance, "up"),
            k.precision,
            "—" if k.smallest_cell is None else f"{k.smallest_cell:.3g}",
        )
        for k in box.kac_rice
    ]
    rigour = (
        "not recorded (a certificate from before the rigour field)"
        if box.rigour is None
        else ", ".join(f"{part}: {v}" for part, v in box.rigour.items())
    )
    candidates = ", ".join(
        f"{name} {probability_down(v)}" for name, v in sorted(box.candidates.items())
    )
    return join(
        tag("h3", "Box lower end (Kac–Rice, valid on the continuous box)", id="box-bound"),
        _kac_rice_words(),
        facts_block(
            [
                ("lower end won by", code(box.winner)),
                ("rigour", rigour),
                ("candidates", candidates),
                ("certified interval", interval_text(box.interval)),
                ("grid-only interval", interval_text(box.grid_interval)),
                ("grid lo − box lo", f"{box.discretization_allowance:.6g}"),
                (
                    "lowered to the grid's upper end",
                    "yes" if box.lowered_to_grid_upper_end else "no",
                ),
            ]
        ),
        table_block(
            [
                "output",
                "βᵢ",
                "Bᵢ(βᵢ), maxima above βᵢ",
                "of which quadrature allowance",
                "P(supₓ |gᵢ| > βᵢ) ≤",
                "precision",
                "smallest cell half-width",
            ],
            rows,
            caption="Kac–Rice per output (upper bounds, rounded up)",
        ),
    )


def _box_curve_note(pred: Mapping[str, Any], curve: Any) -> Markup | None:
    """Whether Fig. 4's box lower end was recomputed from the model section, and its check."""
    if curve is None:
        return tag(
            "p",
            "Fig. 4 marks the certificate's box lower end at the certified β; ",
            code("certify report --box-curve"),
            " recomputes the Kac–Rice bound from the model section and draws it over β "
            "(about as long as the certification's box bound took).",
            class_="muted",
        )
    same = bool(curve.repeats_certified_value)
    return tag(
        "p",
        status_mark(same),
        f"The Kac–Rice box lower end was recomputed for this report from the model section "
        f"(the certificate's t-grid start and cells, {curve.seconds:.1f} s): "
        f"{curve.recomputed:.9f} at the certified β; the certificate says "
        + (f"{curve.certified:.9f}." if curve.certified is not None else "nothing.")
        + ("" if same else " They differ: this page's curve is not the certified bound."),
        class_="muted",
        id="box-curve-check",
    )


class BoxPart:
    """The "box" method's part of the report."""

    name = "box"
    place = "on the continuous box X"

    def view(self, pred: Mapping[str, Any]) -> PartView:
        box = box_reading(pred)
        if box is None:  # box_reading reads the domain; a part is looked up by it
            raise AssertionError("the box part is for 'box' certificates")
        method = value_at(pred, "probabilistic_bound.lower_bound.method")
        return PartView(
            where="for every x in the continuous box X",
            caveat=join(
                "The lower end holds on the continuous box X, not only on the sampling grid: "
                "the grid-only interval and the Kac–Rice numbers are under ",
                tag("a", "Error bounds", href="#box-bound"),
                ".",
            ),
            statement=box_paragraph(box),
            probability_note=", on the continuous box X",
            lead_cards=(
                (
                    "Grid only",
                    interval_text(box.grid_interval),
                    f"grid points alone; grid lo − box lo = {box.discretization_allowance:.3g}",
                ),
            ),
            domain_cards=(("Domain", "box", f"continuous X; lower end: {box.winner}"),),
            grid_column=True,
            interval_header="interval (this output, box)",
            bound_block=box_bound_part(pred, box),
            method_notes=(
                (tag("p", tag("strong", "box lower end: "), method, class_="method"),)
                if isinstance(method, str)
                else ()
            ),
        )

    def figure_note(self, pred: Mapping[str, Any], curve: Any) -> Markup | None:
        return _box_curve_note(pred, curve)
