"""``POST /verify`` (open): check an envelope against the service's current and retired keys."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request
from fastapi.concurrency import run_in_threadpool

from certify.base.errors import KeyLoadError, SignatureError
from certify.statement.attest import verify_envelope
from certify.statement.revocation import MAX_REVOKED_KEYIDS, parse_keyids
from service.deps import State, json_body
from service.problems import PROBLEM_JSON, InvalidBodyError
from service.schemas import ProblemPublic, VerifyPublic

router = APIRouter(tags=["certificates"])
_PROBLEM = {"model": ProblemPublic, "content": {PROBLEM_JSON: {}}}
_JSON_KINDS = {list: "an array", str: "a string", bool: "a boolean", type(None): "null"}


def verify(envelope: object, keys: object, revoked: frozenset[str] = frozenset()) -> dict:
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


@router.post(
    "/verify",
    response_model=VerifyPublic,
    responses={
        400: {**_PROBLEM, "description": "the body is not JSON"},
        413: {**_PROBLEM, "description": "the body is too large"},
        415: {**_PROBLEM, "description": "the body is not application/json"},
        422: {**_PROBLEM, "description": "the body is JSON but not an object"},
    },
    summary="Verify a certificate",
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {
                    # any object is answered (a malformed envelope with valid: false and the
                    # reason); only a body that is not an object is refused (422)
                    "schema": {
                        "type": "object",
                        "description": "a DSSE envelope (schema EnvelopePublic); any other "
                        "object is answered with valid: false and the reason",
                    }
                }
            },
        }
    },
)
async def verify_certificate(
    request: Request,
    state: State,
    revoked: Annotated[
        list[str] | None,
        Query(
            description="key ids (64 hex digits; repeated or comma-separated) the caller holds "
            "revoked: a certificate signed by one of them answers valid: false, RevokedKeyError, "
            "as with `certify verify --revoked` and the SDK's `revoked=`",
            max_length=MAX_REVOKED_KEYIDS,
        ),
    ] = None,
) -> dict:
    """``valid: true`` with the signer's keyid and the statement, or ``valid: false`` with the
    named reason (e.g. SignatureMismatchError, RevokedKeyError: a certificate signed by a key
    of ``GET /keys`` with ``status: revoked`` or named in ``?revoked=``). Answers 200 for any
    JSON object; a body that is not an object, or a ``revoked`` entry that is not a key id, is
    refused with 422."""
    try:
        ids = parse_keyids([k for v in revoked or () for k in v.split(",")], "revoked")
    except KeyLoadError as e:
        raise InvalidBodyError([("revoked", str(e).split(": ", 1)[-1])]) from None
    body = await json_body(request)
    if not isinstance(body, dict):
        # an envelope is an object (EnvelopePublic): an array, a string or a number is a
        # malformed request, not a certificate that fails to verify
        got = _JSON_KINDS.get(type(body), "a number")
        raise InvalidBodyError([("body", f"must be a JSON object (a DSSE envelope), not {got}")])
    return await run_in_threadpool(verify, body, state.keyring, ids)
