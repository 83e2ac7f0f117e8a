"""The one strict reader of JSON (and YAML spec) text: every shell parses through here.

The CLI (spec files, certificate envelopes, JWKS files), the SDK (the service's answers) and
the service (every request body, through ``service.deps.json_body``) call :func:`loads`, and
:mod:`certify.statement.attest` decodes envelopes and payloads with it, so ``certify verify`` and
``POST /verify`` cannot disagree about what some bytes mean (a parser differential in a
signature check is a security bug). What it refuses, each with its own error
(:mod:`certify.base.errors`):

* text over ``max_bytes`` (:class:`JSONSizeError`, checked before anything else is done);
* arrays/objects nested deeper than ``max_depth`` (:class:`JSONDepthError`), found by a
  linear scan *before* parsing, so 100 000 ``[`` never reach the recursive decoder;
* a key given twice in one object (:class:`DuplicateKeyError`, naming its JSON path): JSON
  (RFC 8259 §4) leaves duplicates undefined, and "last one wins" lets two readers see two
  different documents;
* ``NaN``/``Infinity`` literals, numbers that overflow float64 (``1e400``), text that is not
  UTF-8 or not JSON (:class:`MalformedJSONError`).

:func:`loads_yaml` applies the same rules to YAML spec files (a ``SafeLoader`` that bounds the
depth and the size after alias expansion, refuses duplicate keys and reads numbers as YAML 1.2
does, so ``1e-3`` is the float it looks like, not the string YAML 1.1 makes of it).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterator
from typing import Any

import numpy as np
import yaml

from certify.base.errors import DuplicateKeyError, JSONDepthError, JSONSizeError, MalformedJSONError

__all__ = [
    "DEFAULT_MAX_BYTES",
    "DEFAULT_MAX_DEPTH",
    "DEFAULT_MAX_NODES",
    "loads",
    "loads_yaml",
    "nesting_depth",
]

#: Largest text read by default (64 MiB): far above any spec within the default Limits (5000
#: points × 18 columns is ~2 MB of JSON) and far below what would strain a worker's memory.
DEFAULT_MAX_BYTES = 64 * 1024 * 1024
#: Deepest nesting accepted: a spec is 4 levels deep (data.x rows), an envelope's payload 6.
DEFAULT_MAX_DEPTH = 64
#: Most YAML nodes after alias expansion (a guard against "billion laughs" documents).
DEFAULT_MAX_NODES = 2_000_000

# A JSON string (RFC 8259 §7), written unrolled so long strings are matched without
# backtracking; on UTF-8 bytes (no byte of a multi-byte character is '"' or '\\').
_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"', re.DOTALL)
_NOT_BRACKETS = bytes(c for c in range(256) if c not in b"[]{}")
_DIGITS_TO_ZERO = bytes(0x30 if 0x30 <= c <= 0x39 else 0x20 for c in range(256))
#: An exponent of 3+ digits: a number float64 may not hold (so is 300+ digits in a row).
_BIG_EXPONENT = re.compile(rb"[eE]\+?0*[1-9][0-9]{2}")
_LONG_DIGITS = b"0" * 300
_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def nesting_depth(text: str) -> int:
    """Deepest array/object nesting of JSON ``text`` (0 for a scalar), without parsing it.

    Strings are removed first (brackets inside them do not count), then the running count of
    ``[{`` minus ``]}`` is taken over the brackets alone.
    """
    return _depth(_structure(text.encode("utf-8", "surrogatepass")))


def _structure(raw: bytes) -> bytes:
    """``raw`` without its strings: what is left are brackets, punctuation and numbers."""
    return _STRING.sub(b"", raw)


def _depth(structure: bytes) -> int:
    brackets = np.frombuffer(structure.translate(None, _NOT_BRACKETS), dtype=np.uint8)
    if not len(brackets):
        return 0
    opens = (brackets == ord("[")) | (brackets == ord("{"))
    return max(0, int(np.cumsum(np.where(opens, 1, -1), dtype=np.int64).max()))


def _maybe_huge(structure: bytes) -> bool:
    """Whether some number might overflow float64 (then each float is checked when parsed)."""
    return bool(_BIG_EXPONENT.search(structure)) or _LONG_DIGITS in structure.translate(
        _DIGITS_TO_ZERO
    )


class _Duplicated(dict[str, Any]):
    """An object in which ``key`` appeared more than once (found again after parsing)."""

    key: str = ""


def _pairs_hook(seen: list[bool]) -> Any:
    def hook(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        out = dict(pairs)
        if len(out) == len(pairs):
            return out
        keys: set[str] = set()
        dup = _Duplicated(out)
        for k, _ in pairs:
            if k in keys:
                dup.key = k
                break
            keys.add(k)
        seen.append(True)
        return dup

    return hook


def _reject_constant(name: str) -> Any:
    raise MalformedJSONError(f"{name} is not a JSON number; give a finite number")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise MalformedJSONError(f"the number {text[:40]} does not fit in a float64")
    return value


def _step(path: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    name = key if _IDENTIFIER.fullmatch(key) else f"[{json.dumps(key)}]"
    return name if not path else (f"{path}{name}" if name.startswith("[") else f"{path}.{name}")


def _walk(obj: Any, path: str = "") -> Iterator[tuple[str, Any]]:
    """(JSON path, value) of every array/object inside ``obj``, in document order."""
    stack = [(path, obj)]
    while stack:
        here, node = stack.pop()
        yield here, node
        if isinstance(node, dict):
            items = list(node.items())
            stack.extend((_step(here, k), v) for k, v in reversed(items))
        elif isinstance(node, list):
            stack.extend((_step(here, i), v) for i, v in reversed(list(enumerate(node))))


def _duplicate_path(obj: Any) -> str:
    for here, node in _walk(obj):
        if isinstance(node, _Duplicated):
            return _step(here, node.key)
    return "$"  # unreachable: the hook saw a duplicate


def _text(data: str | bytes | bytearray | memoryview, max_bytes: int | None) -> tuple[str, bytes]:
    """The text of ``data`` and its UTF-8 bytes, refused when over ``max_bytes`` bytes."""
    raw = data.encode("utf-8", "surrogatepass") if isinstance(data, str) else bytes(data)
    if max_bytes is not None and len(raw) > max_bytes:
        raise JSONSizeError(len(raw), max_bytes)
    if isinstance(data, str):
        return data, raw
    try:
        return raw.decode("utf-8"), raw
    except UnicodeDecodeError as e:
        raise MalformedJSONError(f"not UTF-8 text (byte {e.start})") from None


def loads(
    data: str | bytes | bytearray | memoryview,
    *,
    max_bytes: int | None = DEFAULT_MAX_BYTES,
    max_depth: int = DEFAULT_MAX_DEPTH,
) -> Any:
    """Parse JSON text strictly (see the module docstring); ``max_bytes=None``: no size limit."""
    text, raw = _text(data, max_bytes)
    structure = _structure(raw)
    depth = _depth(structure)
    if depth > max_depth:
        raise JSONDepthError(depth, max_depth)
    seen: list[bool] = []
    # the stdlib's C float parser unless a number might overflow (a Python hook per number
    # would make parsing a data array several times slower)
    floats = _finite_float if _maybe_huge(structure) else None
    try:
        obj = json.loads(
            text,
            object_pairs_hook=_pairs_hook(seen),
            parse_constant=_reject_constant,
            parse_float=floats,
        )
    except json.JSONDecodeError as e:
        raise MalformedJSONError(f"not JSON: {e.msg} at line {e.lineno} column {e.colno}") from None
    except RecursionError:  # unreachable after the depth scan; never a traceback
        raise JSONDepthError(max_depth + 1, max_depth) from None
    except MalformedJSONError:
        raise
    except ValueError as e:  # e.g. an integer of more than 4300 digits
        raise MalformedJSONError(f"not JSON: {e}") from None
    if seen:
        raise DuplicateKeyError(_duplicate_path(obj))
    return obj


# --------------------------------------------------------------------------------------------
# YAML

#: YAML 1.2 core-schema floats (what JSON writes): ``1e-3``, ``2E5``, ``.5`` (YAML 1.1 reads
#: ``1e-3`` as a string, which strict validation would then refuse as "not a number").
_YAML12_FLOAT = re.compile(r"^[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][-+]?[0-9]+)?$")


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that bounds the nesting depth while composing (before any recursion limit)."""

    max_depth = DEFAULT_MAX_DEPTH

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        nested = self.check_event(yaml.SequenceStartEvent, yaml.MappingStartEvent)
        self._depth += nested
        if self._depth > self.max_depth:
            raise JSONDepthError(self._depth, self.max_depth)
        try:
            return super().compose_node(parent, index)
        finally:
            self._depth -= nested


_StrictLoader.add_implicit_resolver("tag:yaml.org,2002:float", _YAML12_FLOAT, list("-+0123456789."))


def _check_nodes(root: yaml.Node, max_nodes: int) -> None:
    """Duplicate keys (by resolved tag and value) and the size after alias expansion."""
    sizes: dict[int, int] = {}

    def size(node: yaml.Node, path: str) -> int:
        if id(node) in sizes:  # an alias: counted again, as a reader would expand it
            return sizes[id(node)]
        total = 1
        if isinstance(node, yaml.MappingNode):
            keys: set[tuple[str, str]] = set()
            for k, v in node.value:
                if isinstance(k, yaml.ScalarNode) and k.tag != "tag:yaml.org,2002:merge":
                    if (k.tag, k.value) in keys:
                        raise DuplicateKeyError(_step(path, k.value), k.start_mark.line + 1)
                    keys.add((k.tag, k.value))
                label = k.value if isinstance(k, yaml.ScalarNode) else "?"
                total += size(k, path) + size(v, _step(path, str(label)))
        elif isinstance(node, yaml.SequenceNode):
            total += sum(size(v, _step(path, i)) for i, v in enumerate(node.value))
        sizes[id(node)] = total
        if total > max_nodes:
            raise JSONSizeError(total, max_nodes, "YAML nodes (after expanding aliases)")
        return total

    size(root, "")


def loads_yaml(
    text: str | bytes,
    *,
    max_bytes: int | None = DEFAULT_MAX_BYTES,
    max_depth: int = DEFAULT_MAX_DEPTH,
    max_nodes: int = DEFAULT_MAX_NODES,
) -> Any:
    """Parse YAML text strictly (safe tags only; same depth, size and duplicate-key rules)."""
    source, _ = _text(text, max_bytes)
    loader_cls = type("_BoundLoader", (_StrictLoader,), {"max_depth": max_depth})
    loader = loader_cls(source)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _check_nodes(node, max_nodes)
        return loader.construct_document(node)
    except yaml.YAMLError as e:
        # the position only: str(e) quotes the document's text around the error
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1} column {mark.column + 1}" if mark is not None else ""
        raise MalformedJSONError(
            f"not YAML{where}; check the indentation and quoting there"
        ) from None
    except RecursionError:
        raise JSONDepthError(max_depth + 1, max_depth) from None
    finally:
        loader.dispose()
