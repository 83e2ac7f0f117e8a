"""``GET /certificates/{id}/controller?lang=c|python``: the certificate's controller as code.

Same access as the certificate itself (its owner or an admin; anyone else gets 404). The files
are :func:`certify.export.exporter.export_controller` of the stored envelope, verified first
against the service's current and retired keys (422 ``signature-invalid`` otherwise), with the
spec the service kept for the certificate (used only where the certificate holds just the digest
of its data). The answer is JSON: what was embedded and ``files``, file name → text (C: the
header and the source; Python: one module). Generation reads and formats numbers only (no
fit, no sampling), in the thread pool.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query
from fastapi.concurrency import run_in_threadpool

from certify.export.exporter import export_controller
from service.deps import AppState, Caller, State
from service.problems import PROBLEM_JSON, NotFoundError
from service.routes.replays import stored_spec
from service.schemas import ControllerPublic, ProblemPublic
from service.store.base import CertificateRecord

router = APIRouter(prefix="/certificates", tags=["certificates"])
_PROBLEM = {"model": ProblemPublic, "content": {PROBLEM_JSON: {}}}


def _export(state: AppState, cert: CertificateRecord, lang: str) -> dict[str, Any]:
    spec = stored_spec(state, cert)
    return export_controller(cert.envelope, state.keyring, lang, spec=spec).to_json()


@router.get(
    "/{cert_id}/controller",
    response_model=ControllerPublic,
    responses={
        401: _PROBLEM,
        404: _PROBLEM,
        422: {
            **_PROBLEM,
            "description": "lang is not c or python, the certificate does not verify with "
            "this service's keys (signature-invalid), or its model is too large to export "
            "(export-too-large)",
        },
    },
    summary="The certificate's controller as C99 or standard-library Python source",
)
async def get_controller(
    cert_id: str,
    state: State,
    caller: Caller,
    lang: Annotated[
        Literal["c", "python"],
        Query(description="c: fc_controller.h + fc_controller.c; python: fc_controller.py"),
    ],
) -> dict[str, Any]:
    """The control law of eq. (13) as certified, with its GP posterior embedded and a runtime
    monitor (status 0 inside the funnel, 1 outside it, 2 outside X), generated from the
    verified certificate with its digest and assumptions in the header comment."""
    cert = await run_in_threadpool(state.store.get_certificate, cert_id)
    if cert is None or not (caller.is_admin or cert.owner == caller.identity):
        raise NotFoundError(f"no certificate {cert_id}")
    return await run_in_threadpool(_export, state, cert, lang)
