"""The certificate report: one self-contained HTML page from a verified statement alone.

:func:`render_report` reads the statement (the in-toto Statement v1 a DSSE envelope carries)
and what is known of its signature, and nothing else: the figures are regenerated from the
statement's `model`, `controller` and `sets` sections (:mod:`certify.report.figures`).

The page states first, in words, the guarantee and whether it holds: the signature status, the
certified probability interval with its confidence, β and the band, the reach time, and
pass/fail against an optional threshold. Then the sets, the model, the bounds, the controller,
the closed-loop validation, the Monte-Carlo details, the data and the provenance.

Safety: every value of the statement goes through :mod:`certify.report.html` (escaped as text); the
page loads nothing (figures are ``data:`` SVG images, the style is inline) and carries the
Content-Security-Policy :data:`CSP`, so it needs no JavaScript and can run none.
Numbers that are bounds are rounded outward: the probability interval as the CLI prints it
(:func:`interval_text`), upper bounds up and lower bounds down (:func:`bound_text`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from certify.base.errors import CertifyError
from certify.report.blocks import code
from certify.report.bound_sections import bounds_section, montecarlo_section
from certify.report.calibration_part import calibration_block
from certify.report.fields import (
    ReportError,
    Signature,
    Verdict,
    bound_text,
    certified_interval,
    dataset_digest,
    g6,
    interval_text,
    lower_text,
    number_at,
    verdict,
)
from certify.report.html import Markup, tag
from certify.report.sections import (
    controller_section,
    data_section,
    guarantee_quote,
    model_section,
    provenance_section,
    sets_section,
    validation_section,
    verdict_block,
)

__all__ = [
    "CSP",
    "REPORT_FILE",
    "Report",
    "ReportError",
    "Signature",
    "Verdict",
    "bound_text",
    "interval_text",
    "lower_text",
    "read_certificate",
    "render_report",
    "report_for",
    "schema_problem",
    "verdict",
    "write_report",
]

#: The page's policy: nothing but inline style and data: images (no script, font or fetch).
CSP = (
    "default-src 'none'; img-src data:; style-src 'unsafe-inline'; base-uri 'none'; "
    "form-action 'none'"
)

# --------------------------------------------------------------------------------------------
# The page


def _style() -> str:
    return resources.files("certify.report").joinpath("report.css").read_text(encoding="utf-8")


def _require(pred: Mapping[str, Any]) -> None:
    for key in ("probabilistic_bound", "controller", "sets"):
        if not isinstance(pred.get(key), Mapping):
            raise ReportError(f"predicate.{key}: the statement has no {key} section")
    for path in ("probabilistic_bound.realizations", "probabilistic_bound.successes"):
        number_at(pred, path)


FigureMaker = Callable[[Mapping[str, Any]], Any]


def schema_problem(statement: Mapping[str, Any]) -> str | None:
    """None when the statement conforms to the published schema
    (:mod:`certify.statement.certificate`,
    ``docs/certificate.schema.json``), else a sentence naming the first field that does not.

    The report still shows what it can read of a statement that does not conform (each field it
    uses is checked on its own), and says so.
    """
    from certify.base.errors import InvalidStatementError
    from certify.statement.certificate import parse_statement

    try:
        parse_statement(statement)
    except InvalidStatementError as e:
        return (
            f"This statement does not conform to the published certificate schema "
            f"(docs/certificate.schema.json): {e}. The page shows the fields it could read."
        )
    return None


def _figures_for(
    pred: Mapping[str, Any], figures: bool | FigureMaker, box_curve: bool
) -> tuple[Any, str | None]:
    """The figures drawn from the predicate (None if not), and a note on why there are none."""
    if not figures:
        return None, "Figures were not requested for this report."
    from certify.report.figures import report_figures

    maker: FigureMaker = (
        functools.partial(report_figures, box_curve=box_curve) if figures is True else figures
    )
    try:
        return maker(pred), None
    except (CertifyError, ValueError, KeyError, TypeError) as e:
        return None, f"The figures could not be regenerated from this certificate: {e}"


def _head(title: str) -> Markup:
    return tag(
        "head",
        tag("meta", charset="utf-8"),
        tag("meta", http_equiv="Content-Security-Policy", content=CSP),
        tag("meta", name="viewport", content="width=device-width, initial-scale=1"),
        tag("meta", name="referrer", content="no-referrer"),
        tag("meta", name="color-scheme", content="light"),
        tag("title", title),
        tag("style", Markup(_style())),
    )


def _header(statement: Mapping[str, Any], pred: Mapping[str, Any]) -> Markup:
    return tag(
        "header",
        tag("p", "funnel-certify · reachability certificate", class_="kicker"),
        tag("h1", "Reachability certificate"),
        tag(
            "p",
            f"Created {g6(pred.get('created'))} · dataset ",
            code(f"sha256:{dataset_digest(statement)[:16]}…"),
            " · spec ",
            code(f"{g6(pred.get('spec_digest'))[:16]}…"),
            class_="muted",
        ),
    )


_NAV = (
    ("sets", "Sets"),
    ("model", "Model"),
    ("bounds", "Bounds"),
    ("controller", "Controller"),
    ("validation", "Validation"),
    ("montecarlo", "Monte-Carlo"),
    ("data", "Data"),
    ("provenance", "Provenance"),
)


def _nav() -> Markup:
    items = [tag("li", tag("a", label, href=f"#{ident}")) for ident, label in _NAV]
    return tag("nav", tag("ul", items), aria_label="Sections")


_FOOTER = (
    " from the certificate alone: the figures are recomputed from its model section. "
    "This page loads nothing and runs no script."
)


def render_report(
    statement: Mapping[str, Any],
    signature: Signature,
    *,
    min_probability: float | None = None,
    figures: bool | FigureMaker = True,
    box_curve: bool = False,
) -> str:
    """The report of ``statement`` as one HTML document (a str; write it as UTF-8).

    ``figures``: True draws them (:func:`certify.report.figures.report_figures`), False leaves
    them out (a note says so), or a callable of the predicate returning a ``ReportFigures``.
    ``box_curve``: with ``figures=True``, recompute the Kac–Rice box lower end over β for
    Fig. 4 (slow: about the certification's own box-bound time).
    """
    pred = statement.get("predicate") if isinstance(statement, Mapping) else None
    if not isinstance(pred, Mapping):
        raise ReportError("statement.predicate: not a JSON object; give an in-toto statement")
    _require(pred)
    v = verdict(pred, min_probability)
    problem = schema_problem(statement)
    made, figure_note = _figures_for(pred, figures, box_curve)
    by_key: dict[str, list[Any]] = {}
    for f in made.figures if made else ():
        by_key.setdefault(f.key, []).append(f)

    unverified = "" if signature.verified else "NOT VERIFIED · "
    interval = interval_text(certified_interval(pred))
    title = f"{unverified}{v.label}: P ∈ {interval} — reachability certificate"
    main = tag(
        "main",
        verdict_block(pred, signature, v, min_probability, problem),
        _nav(),
        tag("p", figure_note, class_="unavailable") if figure_note else None,
        sets_section(pred),
        model_section(pred, by_key.get("model", [])),
        bounds_section(pred),
        controller_section(pred, by_key.get("trajectories", []) + by_key.get("funnel", [])),
        validation_section(pred, made.validation if made else None),
        calibration_block(pred, by_key.get("calibration", [])),
        montecarlo_section(
            pred,
            by_key.get("probability", []),
            made.resample if made else None,
            made.box_curve if made else None,
        ),
        data_section(statement, pred),
        provenance_section(statement, pred, signature, problem),
        guarantee_quote(pred),
    )
    footer = tag("footer", "Made by ", code("certify report"), _FOOTER)
    body = tag("body", _header(statement, pred), main, footer)
    return "<!DOCTYPE html>\n" + tag("html", _head(title), body, lang="en") + "\n"


# --------------------------------------------------------------------------------------------
# From a certificate file (CLI) or envelope (service)

#: File name of the report beside the certificate (``--report`` on run, submit and demo).
REPORT_FILE = "report.html"


@dataclass(frozen=True)
class Report:
    """A rendered report and what it concluded."""

    html: str
    signature: Signature
    verdict: Verdict


def read_certificate(
    certificate: str | bytes | Mapping[str, Any], keys: Any | None, against: str | None = None
) -> tuple[dict[str, Any], Signature]:
    """The statement of a DSSE envelope (or a bare statement) and its signature status.

    With ``keys`` the envelope must verify (a bad signature raises SignatureError: no report
    is made of a forged certificate); without, the statement is read unverified.
    """
    from certify.base import jsonio
    from certify.statement import attest

    obj = jsonio.loads(certificate) if isinstance(certificate, str | bytes) else certificate
    if isinstance(obj, Mapping) and "payload" in obj:
        if keys is not None:
            v = attest.verify_envelope(certificate, keys)
            return v.statement, Signature(True, keyid=v.keyid, against=against)
        sigs = obj.get("signatures")
        claimed = (
            sigs[0].get("keyid")
            if isinstance(sigs, list) and sigs and isinstance(sigs[0], Mapping)
            else None
        )
        return attest.statement_from_envelope(certificate), Signature(
            False, claimed_keyid=str(claimed) if claimed else None
        )
    if keys is not None:
        raise ReportError("CERT: a bare statement has no signature to verify; give the envelope")
    attest.check_statement(obj)
    return dict(obj), Signature(False)


def report_for(
    statement: Mapping[str, Any],
    signature: Signature,
    *,
    min_probability: float | None = None,
    figures: bool | FigureMaker = True,
    box_curve: bool = False,
) -> Report:
    pred = statement.get("predicate") if isinstance(statement, Mapping) else None
    html_text = render_report(
        statement,
        signature,
        min_probability=min_probability,
        figures=figures,
        box_curve=box_curve,
    )
    return Report(html_text, signature, verdict(pred or {}, min_probability))


def write_report(path: str | Path, html_text: str) -> Path:
    """Write the page atomically (a reader never sees half a file); returns the path."""
    import os

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp")
    tmp.write_text(html_text, encoding="utf-8")
    os.replace(tmp, p)
    return p
