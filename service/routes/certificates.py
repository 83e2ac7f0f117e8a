"""``/certificates``: the signed DSSE envelopes, kept until deleted."""

from __future__ import annotations

import logging

from fastapi import APIRouter, Response
from fastapi.responses import JSONResponse

from service.deps import Admin, Caller, State
from service.problems import PROBLEM_JSON, NotFoundError
from service.schemas import EnvelopePublic, ProblemPublic

logger = logging.getLogger("service.routes.certificates")
router = APIRouter(prefix="/certificates", tags=["certificates"])
_PROBLEM = {"model": ProblemPublic, "content": {PROBLEM_JSON: {}}}


@router.get(
    "/{cert_id}",
    response_model=EnvelopePublic,
    responses={401: _PROBLEM, 404: _PROBLEM},
    summary="A certificate (DSSE envelope)",
)
def get_certificate(cert_id: str, state: State, caller: Caller) -> JSONResponse:
    cert = state.store.get_certificate(cert_id)
    if cert is None or not (caller.is_admin or cert.owner == caller.identity):
        raise NotFoundError(f"no certificate {cert_id}")
    return JSONResponse(
        cert.envelope,
        headers={"Link": f'</jobs/{cert.job_id}>; rel="related"', "Cache-Control": "private"},
    )


@router.delete(
    "/{cert_id}",
    status_code=204,
    responses={401: _PROBLEM, 403: _PROBLEM, 404: _PROBLEM},
    summary="Delete a certificate (admin)",
)
def delete_certificate(cert_id: str, state: State, admin: Admin) -> Response:
    if not state.store.delete_certificate(cert_id):
        raise NotFoundError(f"no certificate {cert_id}")
    logger.info("certificate deleted", extra={"certificate_id": cert_id, "by": admin.identity})
    return Response(status_code=204)
