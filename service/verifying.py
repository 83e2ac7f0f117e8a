"""What ``POST /verify`` does with a parsed body, in a module of its own that imports only the
verifier: a large body is verified in a worker process (:mod:`service.bodies`), which imports
this module and not the web stack."""

from __future__ import annotations

from certify.base.errors import SignatureError
from certify.statement.attest import verify_envelope
from service.errors import InvalidBodyError

__all__ = ["verify", "verify_object"]

_JSON_KINDS = {list: "an array", str: "a string", bool: "a boolean", type(None): "null"}


def verify(envelope: object, keys: object, revoked: frozenset[str] = frozenset()) -> dict:
    """The verdict of POST /verify; ``revoked``: the caller's revoked key ids (``?revoked=``)."""
    try:
        v = verify_envelope(envelope, keys, revoked=revoked)  # type: ignore[arg-type]
    except SignatureError as e:
        return {
            "valid": False,
            "keyid": None,
            "statement": None,
            "error": type(e).__name__,
            "detail": str(e),
        }
    return {"valid": True, "keyid": v.keyid, "statement": v.statement}


def verify_object(body: object, keys: object, revoked: frozenset[str] = frozenset()) -> dict:
    """:func:`verify` of a parsed body (run in a worker process for a large one): 422 for a
    body that is not an object."""
    if not isinstance(body, dict):
        # an envelope is an object (EnvelopePublic): an array, a string or a number is a
        # malformed request, not a certificate that fails to verify
        got = _JSON_KINDS.get(type(body), "a number")
        raise InvalidBodyError([("body", f"must be a JSON object (a DSSE envelope), not {got}")])
    return verify(body, keys, revoked)
