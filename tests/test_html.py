"""The HTML builder escapes every value it did not build itself."""

from __future__ import annotations

from html.parser import HTMLParser

import pytest

from certify.report.html import Markup, attributes, escape, join, tag


class Collect(HTMLParser):
    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.starts: list[tuple[str, list[tuple[str, str | None]]]] = []
        self.data: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.starts.append((tag, attrs))

    def handle_data(self, data: str) -> None:
        self.data.append(data)


HOSTILE = [
    "<script>alert(1)</script>",
    '"><img src=x onerror=alert(1)>',
    "' onmouseover='alert(1)",
    "&lt;already escaped&gt; & raw",
    "</p><p>",
]


@pytest.mark.parametrize("text", HOSTILE)
def test_text_and_attributes_parse_back_to_the_same_string(text: str) -> None:
    html = tag("p", text, title=text, class_="x")
    parsed = Collect()
    parsed.feed(html)
    assert parsed.starts == [("p", [("title", text), ("class", "x")])]
    assert "".join(parsed.data) == text


def test_markup_is_kept_and_everything_else_escaped() -> None:
    inner = tag("strong", "<b>")
    out = join("a<", inner, ["x", None, 3, 1.5], False)
    assert out == "a&lt;<strong>&lt;b&gt;</strong>x31.5"
    assert isinstance(out, Markup) and escape(out) is out
    assert tag("img", src="data:x", alt="") == '<img src="data:x" alt="">'
    assert attributes({"hidden": True, "title": None, "open": False, "aria_label": "a"}) == (
        ' hidden aria-label="a"'
    )


@pytest.mark.parametrize("name", ["scr ipt", "a><script", "", "1p", "P"])
def test_names_that_are_not_names_are_refused(name: str) -> None:
    with pytest.raises(ValueError):
        tag(name)
    with pytest.raises(ValueError):
        attributes({name + "_": "x"} if name else {"": "x"})


def test_void_elements_take_no_content() -> None:
    with pytest.raises(ValueError, match="cannot have content"):
        tag("br", "x")
