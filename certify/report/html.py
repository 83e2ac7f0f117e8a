"""Safe HTML building: every value is escaped unless it is :class:`Markup` made here.

The report (:mod:`certify.report.render`) renders certificates that anyone can write, so no string
from a certificate may become markup. Instead of a template engine with an escape filter to
remember, pages are built from :func:`tag` calls: text children and attribute values are
always escaped, and only the :class:`Markup` that :func:`tag` returns passes through as is.
"""

from __future__ import annotations

import html
import re
from collections.abc import Iterable

_NAME = re.compile(r"[a-z][a-z0-9-]*\Z")
#: Elements that have no content and no end tag (HTML Living Standard, §13.1.2).
VOID = frozenset({"br", "col", "hr", "img", "meta", "link", "input", "source", "wbr"})


class Markup(str):
    """A string that already is HTML, built by this module: never escaped again."""

    __slots__ = ()


def escape(value: object) -> Markup:
    """``value`` as HTML text (``&``, ``<``, ``>``, ``"`` and ``'`` escaped); Markup unchanged."""
    if isinstance(value, Markup):
        return value
    return Markup(html.escape(str(value), quote=True))


def _children(children: Iterable[object]) -> Iterable[Markup]:
    for child in children:
        if child is None or child is False:
            continue
        if isinstance(child, str | int | float):
            yield escape(child)
        else:
            yield from _children(child)  # type: ignore[arg-type]


def join(*children: object) -> Markup:
    """The children, each escaped unless Markup, concatenated (nested iterables flattened)."""
    return Markup("".join(_children(children)))


def _attr_name(key: str) -> str:
    # class_ → class, aria_label → aria-label, data_x → data-x
    name = key.rstrip("_").replace("_", "-")
    if not _NAME.match(name):
        raise ValueError(f"not an attribute name: {key!r}")
    return name


def attributes(attrs: dict[str, object]) -> Markup:
    """`` name="value"`` pairs; True gives a bare attribute, None or False leaves it out."""
    parts = []
    for key, value in attrs.items():
        if value is None or value is False:
            continue
        name = _attr_name(key)
        parts.append(f" {name}" if value is True else f' {name}="{escape(value)}"')
    return Markup("".join(parts))


def tag(element: str, /, *children: object, **attrs: object) -> Markup:
    """``<element attrs>children</element>``; children and attribute values are escaped."""
    if not _NAME.match(element):
        raise ValueError(f"not an element name: {element!r}")
    if element in VOID:
        if any(c is not None for c in children):
            raise ValueError(f"<{element}> cannot have content")
        return Markup(f"<{element}{attributes(attrs)}>")
    return Markup(f"<{element}{attributes(attrs)}>{join(*children)}</{element}>")
