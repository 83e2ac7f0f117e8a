"""The one strict parser: what it refuses, named, and that it reads everything else exactly as
the standard library does (hypothesis over JSON documents, checked against independent
implementations of the depth and the duplicate-key rule)."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from certify.base import jsonio
from certify.base.errors import DuplicateKeyError, JSONDepthError, JSONSizeError, MalformedJSONError

SETTINGS = settings(
    max_examples=150,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=False, allow_infinity=False),
    st.text(alphabet=st.characters(codec="utf-8"), max_size=8),
    st.sampled_from(['"[{', "]}", "\\", '\\"[', "{[}]"]),  # brackets inside strings
)
documents = st.recursive(
    scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4),
        st.dictionaries(st.text(max_size=4), inner, max_size=4),
    ),
    max_leaves=30,
)


def depth(v: object) -> int:
    """Nesting depth by recursion on the decoded value (the independent implementation)."""
    if isinstance(v, list):
        return 1 + max((depth(x) for x in v), default=0)
    if isinstance(v, dict):
        return 1 + max((depth(x) for x in v.values()), default=0)
    return 0


@SETTINGS
@given(documents)
def test_reads_every_json_document_as_the_standard_library_does(doc) -> None:
    text = json.dumps(doc, ensure_ascii=False)
    assert jsonio.nesting_depth(text) == depth(doc)
    assert jsonio.loads(text) == json.loads(text) == doc
    assert jsonio.loads(text.encode("utf-8")) == doc


def first_duplicate(pairs_text: str) -> str | None:
    """The JSON path of the first repeated key, found with the stdlib's pairs hook."""
    found: list[tuple[int, str]] = []

    def hook(pairs):
        keys = [k for k, _ in pairs]
        dup = next((k for i, k in enumerate(keys) if k in keys[:i]), None)
        return {"__dup__": dup, **{k: v for k, v in pairs if k != "__dup__"}}

    tree = json.loads(pairs_text, object_pairs_hook=hook)

    def walk(v, path):
        if isinstance(v, dict):
            if v.get("__dup__") is not None:
                found.append((len(found), f"{path}.{v['__dup__']}" if path else v["__dup__"]))
            for k, x in v.items():
                if k != "__dup__":
                    walk(x, f"{path}.{k}" if path else k)
        elif isinstance(v, list):
            for i, x in enumerate(v):
                walk(x, f"{path}[{i}]")

    walk(tree, "")
    return found[0][1] if found else None


@SETTINGS
@given(
    st.lists(st.sampled_from(["a", "b", "c"]), min_size=1, max_size=5),
    st.integers(0, 3),
)
def test_a_repeated_key_is_refused_with_its_path_at_any_depth(keys, nest) -> None:
    body = "{" + ",".join(f'"{k}": {i}' for i, k in enumerate(keys)) + "}"
    text = body
    for level in range(nest):
        text = f'{{"s{level}": [0, {text}]}}'
    expected = first_duplicate(text)
    if expected is None:
        assert len(set(keys)) == len(keys)
        assert jsonio.loads(text) == json.loads(text)
        return
    with pytest.raises(DuplicateKeyError) as e:
        jsonio.loads(text)
    assert e.value.path == expected.replace(".[", "[")
    assert [p.field for p in e.value.problems] == [e.value.path]


@pytest.mark.parametrize(
    ("text", "error"),
    [
        ("[" * 100_000, JSONDepthError),
        ('{"a": ' * 65 + "1" + "}" * 65, JSONDepthError),
        ("[NaN]", MalformedJSONError),
        ('{"x": -Infinity}', MalformedJSONError),
        ('{"x": 1e400}', MalformedJSONError),
        ("1" * 5000, MalformedJSONError),
        ('{"a": 1,}', MalformedJSONError),
        ("\ufeff{}", MalformedJSONError),
    ],
)
def test_refusals_are_named(text: str, error: type) -> None:
    with pytest.raises(error):
        jsonio.loads(text)


def test_depth_limit_is_exact_and_strings_do_not_count() -> None:
    assert jsonio.loads("[" * 64 + "]" * 64) is not None
    with pytest.raises(JSONDepthError) as e:
        jsonio.loads("[" * 65 + "]" * 65)
    assert (e.value.depth, e.value.limit) == (65, 64)
    assert jsonio.loads(json.dumps({"s": "[" * 1000})) == {"s": "[" * 1000}


def test_size_is_checked_in_bytes_before_parsing() -> None:
    text = json.dumps({"s": "é" * 100})  # 200 bytes of é, 100 characters
    with pytest.raises(JSONSizeError) as e:
        jsonio.loads(text, max_bytes=150)
    assert e.value.limit == 150 and e.value.size == len(text.encode())
    with pytest.raises(JSONSizeError):
        jsonio.loads(b"[" * 10_000, max_bytes=100)  # the size, not the depth, is reported
    with pytest.raises(MalformedJSONError):
        jsonio.loads(b'{"a": "\xff"}')


def test_yaml_reads_numbers_as_json_does_and_refuses_the_same_things() -> None:
    doc = jsonio.loads_yaml("a: 1e-3\nb: 2E5\nc: 3\nd: '1e3'\ne: .5\nf: -1.5e+2\n")
    assert doc == {"a": 1e-3, "b": 2e5, "c": 3, "d": "1e3", "e": 0.5, "f": -150.0}
    assert type(doc["c"]) is int
    with pytest.raises(DuplicateKeyError) as e:
        jsonio.loads_yaml("montecarlo:\n  seed: 1\n  grid: [3, 3]\n  seed: 2\n")
    assert e.value.path == "montecarlo.seed"
    with pytest.raises(JSONDepthError):
        jsonio.loads_yaml("[" * 10_000)
    anchors = jsonio.loads_yaml("box: &b [[0, 1], [0, 1]]\nstate: *b\n")
    assert anchors["box"] == anchors["state"]
    laughs = "a: &a [x, x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{chr(98 + i)}: &{chr(98 + i)} [" + ", ".join([f"*{chr(97 + i)}"] * 10) + "]\n"
        for i in range(7)
    )
    with pytest.raises(JSONSizeError):
        jsonio.loads_yaml(laughs)  # 10⁸ nodes once expanded
    assert math.isinf(jsonio.loads_yaml("x: .inf")["x"])  # refused later, by field (spec)
