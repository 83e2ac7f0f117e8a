"""The building blocks of the report's sections: tables, fact lists, figures, status marks."""

from __future__ import annotations

import base64
from collections.abc import Sequence
from typing import Any

from certify.report.html import Markup, join, tag


def table_block(
    head: Sequence[object],
    rows: Sequence[Sequence[object]],
    *,
    caption: str | None = None,
    numeric_from: int = 1,
) -> Markup:
    """A table with a header row; the first column are row headers (th scope=row)."""
    thead = tag("thead", tag("tr", [tag("th", h, scope="col") for h in head]))
    body = []
    for row in rows:
        cells = [tag("th", row[0], scope="row")]
        cells += [
            tag("td", c, class_="num" if k + 1 >= numeric_from else None)
            for k, c in enumerate(row[1:])
        ]
        body.append(tag("tr", cells))
    return tag(
        "div",
        tag("table", tag("caption", caption) if caption else None, thead, tag("tbody", body)),
        class_="scroll",
    )


def facts_block(items: Sequence[tuple[object, object]]) -> Markup:
    """A definition list of (term, value) pairs, values None left out."""
    parts = [join(tag("dt", k), tag("dd", v)) for k, v in items if v is not None and v != ""]
    return tag("dl", parts, class_="facts")


def section_block(ident: str, title: str, *body: object) -> Markup:
    return tag("section", tag("h2", title), *body, id=ident)


def code(text: object) -> Markup:
    return tag("code", text)


def figure_block(fig: Any) -> Markup:
    """An inline SVG image; its alt text carries the figure's key numbers."""
    src = "data:image/svg+xml;base64," + base64.b64encode(fig.svg).decode("ascii")
    return tag(
        "figure",
        tag("img", src=src, alt=fig.alt),
        tag("figcaption", fig.title),
        class_=f"fig fig-{fig.key}",
    )


def figures_block(figs: Sequence[Any]) -> Markup | None:
    return tag("div", [figure_block(f) for f in figs], class_="figs") if figs else None


def status_mark(ok: bool) -> Markup:
    """A symbol and a word: the status is never told by colour alone."""
    return tag("span", "✔ " if ok else "✘ ", class_="sym", aria_hidden="true")


#: X_a and X_b as the paper writes them.
XA = join("X", tag("sub", "a"))
XB = join("X", tag("sub", "b"))
