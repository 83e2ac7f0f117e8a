"""Revocation lists: key ids a verifier refuses whatever the key source.

A key marked ``status: revoked`` in a JWKS never verifies when the JWKS is the key source; a
revocation list carries that judgement to any other source, e.g. the same key given as a PEM.
It is a set of key ids (hex SHA-256 of the DER SubjectPublicKeyInfo, the envelope's
``keyid``), read from a file in one of three forms:

- a JWKS (``GET /keys`` saved): the key ids of its entries with ``status: revoked``, computed
  from their key material (a ``kid`` claim is never trusted, as elsewhere);
- a PEM public (or private) key: that key's id;
- text: one key id per line; blank lines and ``#`` comments are ignored.

:func:`certify.statement.attest.verify_envelope` takes the ids as ``revoked=``; the CLI's
``certify verify --revoked FILE``, ``POST /verify?revoked=ID,...`` and the SDK's
``revoked=`` all pass them there, so the three verifiers refuse the same keys.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from certify.base import jsonio
from certify.base.errors import JSONInputError, KeyLoadError
from certify.base.userfiles import MAX_JWKS_BYTES, UserFileError, read_bounded_file
from certify.statement import keys as _keys

__all__ = ["MAX_REVOKED_KEYIDS", "keyids_of_jwks", "load_revocation_file", "parse_keyids"]

#: At most this many key ids in one revocation list (bounded cost, also for ``POST /verify``).
MAX_REVOKED_KEYIDS = 1024

_KEYID = re.compile(r"[0-9a-f]{64}")


def parse_keyids(values: Iterable[object], field: str) -> frozenset[str]:
    """The key ids ``values`` (64 hex digits each, case-insensitive, stored lowercase); a
    ValueError-like KeyLoadError naming ``field`` and the entry otherwise."""
    if isinstance(values, str):  # a lone string is one id, not 64 one-character ids
        values = (values,)
    out: set[str] = set()
    for i, v in enumerate(values):
        kid = v.strip().lower() if isinstance(v, str) else None
        if kid is None or not _KEYID.fullmatch(kid):
            raise KeyLoadError(
                f"{field}[{i}]: {str(v)[:80]!r} is not a key id; give the hex SHA-256 of the DER "
                "public key (64 hex digits, as in an envelope's signatures[].keyid)"
            )
        out.add(kid)
        if len(out) > MAX_REVOKED_KEYIDS:
            raise KeyLoadError(f"{field}: more than {MAX_REVOKED_KEYIDS} key ids")
    return frozenset(out)


def keyids_of_jwks(jwks: Mapping[str, Any], field: str) -> frozenset[str]:
    """The key ids of a JWKS's ``status: revoked`` entries, from their key material."""
    entries = jwks.get("keys")
    if not isinstance(entries, list):
        raise KeyLoadError(f'{field}: a JSON revocation list is a JWKS {{"keys": [...]}}')
    return frozenset(
        _keys.keyid(_keys.jwk_to_public_key(j)) for j in entries if _keys.jwk_status(j) == "revoked"
    )


def _keyids_of_text(text: str, field: str) -> frozenset[str]:
    lines = (line.split("#", 1)[0].strip() for line in text.splitlines())
    return parse_keyids([line for line in lines if line], field)


def load_revocation_file(path: str | Path) -> frozenset[str]:
    """The key ids a revocation file revokes (a JWKS, a PEM key or a text list; see the module
    docstring). A regular file of at most ``MAX_JWKS_BYTES``; KeyLoadError naming
    ``--revoked PATH`` and the fix otherwise."""
    p = Path(path)
    field = f"--revoked {p}"
    try:
        raw = read_bounded_file(p, field, MAX_JWKS_BYTES)
    except UserFileError as e:
        raise KeyLoadError(f"{e}; give a JWKS, a PEM key or a list of key ids") from None
    if b"-----BEGIN " in raw:
        return frozenset({_keys.keyid(_keys.load_public_key(p))})
    if raw.lstrip()[:1] == b"{":
        try:
            doc = jsonio.loads(raw, max_bytes=MAX_JWKS_BYTES)
        except JSONInputError as e:
            raise KeyLoadError(f"{field}: not a strict JSON JWKS ({e})") from None
        return keyids_of_jwks(doc, field)
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise KeyLoadError(f"{field}: not UTF-8 text; give one key id per line") from None
    return _keyids_of_text(text, field)
