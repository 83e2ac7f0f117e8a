"""``POST /verify`` (open): check an envelope against the service's current and retired keys."""

from __future__ import annotations

from functools import partial
from typing import Annotated

from fastapi import APIRouter, Query, Request

from certify.base.errors import KeyLoadError
from certify.statement.revocation import MAX_REVOKED_KEYIDS, parse_keyids
from service.deps import AppState, State, json_body
from service.errors import OPEN_BODY_SETTING
from service.problems import PROBLEM_JSON, AuthRequiredError, InvalidBodyError
from service.schemas import ProblemPublic, VerifyPublic
from service.verifying import verify_object

router = APIRouter(tags=["certificates"])
_PROBLEM = {"model": ProblemPublic, "content": {PROBLEM_JSON: {}}}


@router.post(
    "/verify",
    response_model=VerifyPublic,
    responses={
        400: {**_PROBLEM, "description": "the body is not JSON"},
        413: {
            **_PROBLEM,
            "description": "the body is too large: over CERTIFY_MAX_OPEN_BODY_BYTES without "
            "a bearer token, over CERTIFY_MAX_BODY_BYTES with one",
        },
        415: {**_PROBLEM, "description": "the body is not application/json"},
        422: {**_PROBLEM, "description": "the body is JSON but not an object"},
        503: {
            **_PROBLEM,
            "description": "too many large bodies are being read (CERTIFY_MAX_LARGE_BODIES); "
            "retry after Retry-After seconds",
        },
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
    refused with 422. Anyone may call it: without a bearer token a body may have at most
    ``CERTIFY_MAX_OPEN_BODY_BYTES`` (4 MiB, well above the largest certificate), with one
    ``CERTIFY_MAX_BODY_BYTES``; a large body waits for no one: beyond
    ``CERTIFY_MAX_LARGE_BODIES`` at once it is refused with 503 and Retry-After."""
    try:
        ids = parse_keyids([k for v in revoked or () for k in v.split(",")], "revoked")
    except KeyLoadError as e:
        raise InvalidBodyError([("revoked", str(e).split(": ", 1)[-1])]) from None
    then = partial(verify_object, keys=state.keyring.jwks(), revoked=ids)
    if _has_valid_token(request, state):
        return await json_body(request, then=then)
    return await json_body(
        request, state.settings.max_open_body_bytes, setting=OPEN_BODY_SETTING, then=then
    )


def _has_valid_token(request: Request, state: AppState) -> bool:
    """Whether the request carries a configured bearer token (then it may send bodies up to
    ``max_body_bytes``; without one, up to ``max_open_body_bytes``)."""
    scheme, _, token = request.headers.get("authorization", "").partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        return state.auth.no_auth
    try:
        state.auth.authenticate(token.strip())
    except AuthRequiredError:
        return False
    return True
