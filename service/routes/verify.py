"""``POST /verify`` (open): check an envelope against the service's current and retired keys."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool

from certify.attest import verify_envelope
from certify.errors import SignatureError
from service.deps import State, json_body
from service.problems import PROBLEM_JSON
from service.schemas import ProblemPublic, VerifyPublic

router = APIRouter(tags=["certificates"])
_PROBLEM = {"model": ProblemPublic, "content": {PROBLEM_JSON: {}}}


def verify(envelope: object, keys: object) -> dict:
    try:
        v = verify_envelope(envelope, keys)  # type: ignore[arg-type]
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
    responses={400: _PROBLEM, 413: _PROBLEM},
    summary="Verify a certificate",
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {"schema": {"$ref": "#/components/schemas/EnvelopePublic"}}
            },
        }
    },
)
async def verify_certificate(request: Request, state: State) -> dict:
    """``valid: true`` with the signer's keyid and the statement, or ``valid: false`` with the
    named reason (e.g. SignatureMismatchError). Answers 200 either way."""
    body = await json_body(request)
    return await run_in_threadpool(verify, body, state.keyring)
