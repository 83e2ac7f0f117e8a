"""Canonical JSON (RFC 8785, JCS): the bytes every digest and signature is computed over.

A small module of its own so the spec (which checks a spec can be digested) and the
certificates (:mod:`certify.statement.attest`) share it without the spec importing the signing code.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import rfc8785

from certify.base.errors import UnsignableValueError

__all__ = ["canonical_json"]


def _plain(obj: Any) -> Any:
    """Mappings as dicts and sequences as lists, so rfc8785 accepts read-only containers."""
    if isinstance(obj, Mapping):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    return obj


def _first_unsignable(obj: Any, path: str) -> tuple[str, str] | None:
    """(JSON path, reason) of the first value rfc8785 rejects, or None."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            if not isinstance(k, str):
                return f"{path}[{k!r}]", "object keys must be strings"
            found = _first_unsignable(v, f"{path}.{k}")
            if found:
                return found
        return None
    if isinstance(obj, list):
        for i, v in enumerate(obj):
            found = _first_unsignable(v, f"{path}[{i}]")
            if found:
                return found
        return None
    try:
        rfc8785.dumps(obj)
    except rfc8785.CanonicalizationError as exc:
        return path, str(exc)
    return None


def canonical_json(obj: Any) -> bytes:
    """RFC 8785 (JCS) canonical JSON bytes of `obj`, via the `rfc8785` library.

    Raises UnsignableValueError naming the offending path for NaN/±inf, integers beyond ±(2^53−1),
    non-string keys and non-JSON types (e.g. numpy scalars: convert with float()/.tolist()).
    """
    plain = _plain(obj)
    try:
        return rfc8785.dumps(plain)
    except rfc8785.CanonicalizationError as exc:
        where, reason = _first_unsignable(plain, "$") or ("$", str(exc))
        raise UnsignableValueError(
            f"{where}: {reason}. Canonical JSON (RFC 8785) has no NaN/Infinity and only plain "
            "JSON types; replace the value (e.g. with null or a string) or convert it "
            "(float(), int(), .tolist())."
        ) from None
