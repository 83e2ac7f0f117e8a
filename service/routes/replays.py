"""``POST /certificates/{id}/replay``: recompute a stored certificate from its spec.

Same access as the certificate itself (its owner or an admin; anyone else gets 404). The spec
is the one the service kept under the certificate's ``spec_digest`` (``specs``; for a
certificate stored before schema version 6, its job's spec when that has the digest), or the
body's ``{"spec": ...}``; :func:`certify.replay.replay` verifies the envelope against the
service's keys, refuses a spec of another digest (422 ``spec-mismatch``), recomputes and
compares. The answer is 200 either way: ``reproduced`` says whether every number is within
its tolerance. The recomputation runs in the thread pool, one at a time per server process
(429 ``replay-busy`` otherwise), under ``CERTIFY_JOB_TIMEOUT``.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request
from fastapi.concurrency import run_in_threadpool

from certify.base.deadline import Checkpoint
from certify.base.errors import SignatureError
from certify.pipeline import RunOptions
from certify.replay import replay
from certify.statement import attest
from service.datasets import resolve_dataset
from service.deps import AppState, Caller, State, json_body
from service.errors import ReplayBusyError
from service.problems import PROBLEM_JSON, InvalidBodyError, NotFoundError
from service.schemas import ProblemPublic, ReplayPublic
from service.store.base import CertificateRecord

router = APIRouter(prefix="/certificates", tags=["certificates"])
_PROBLEM = {"model": ProblemPublic, "content": {PROBLEM_JSON: {}}}
#: One replay at a time in this process: each is a whole certification.
_RUNNING = threading.BoundedSemaphore(1)
RETRY_AFTER_S = 10


def stored_spec(state: AppState, cert: CertificateRecord) -> dict[str, Any] | None:
    """The spec the service kept for ``cert`` (by its digest), or its job's spec when that has
    the certificate's digest (certificates stored before the specs table); else None."""
    digest = cert.spec_digest
    if digest is None:
        try:  # unverified, only to look the spec up: replay verifies the envelope itself
            digest = attest.statement_from_envelope(cert.envelope)["predicate"]["spec_digest"]
        except (ValueError, KeyError, TypeError, SignatureError):
            return None
    spec = state.store.get_spec(str(digest))
    if spec is not None:
        return spec
    job = state.store.get_job(cert.job_id)
    if job is not None and attest.spec_digest(job.spec) == digest:
        return job.spec
    return None


async def _body_spec(request: Request, state: AppState, owner: str) -> Any:
    """The body's ``spec`` (data.dataset resolved as for POST /certify), or None (no body)."""
    if not (await request.body()).strip():
        return None
    body = await json_body(request)
    if not isinstance(body, Mapping) or set(body) - {"spec"}:
        raise InvalidBodyError([("body", 'send nothing, or {"spec": <the certificate\'s spec>}')])
    spec = body.get("spec")
    if spec is None:
        return None
    if not isinstance(spec, Mapping):
        raise InvalidBodyError([("spec", "must be a JSON object (a spec)")])
    return await run_in_threadpool(resolve_dataset, state.store, dict(spec), owner)


def _replay(state: AppState, envelope: Mapping[str, Any], spec: Mapping[str, Any]) -> Any:
    if not _RUNNING.acquire(blocking=False):
        raise ReplayBusyError(RETRY_AFTER_S)
    try:
        settings = state.settings
        return replay(
            envelope,
            spec,
            state.keyring,
            options=RunOptions(n_jobs=settings.n_jobs),
            limits=state.limits,
            checkpoint=Checkpoint.within(settings.job_timeout),
        )
    finally:
        _RUNNING.release()


@router.post(
    "/{cert_id}/replay",
    response_model=ReplayPublic,
    responses={
        400: {**_PROBLEM, "description": "the body is not JSON"},
        401: _PROBLEM,
        404: {**_PROBLEM, "description": "no such certificate, or no spec kept for it"},
        413: {**_PROBLEM, "description": "the body is too large"},
        415: {**_PROBLEM, "description": "the body is not application/json"},
        422: {
            **_PROBLEM,
            "description": "the spec is not the certificate's (spec-mismatch), is invalid, or "
            "the certificate does not verify with this service's keys",
        },
        429: {**_PROBLEM, "description": "another replay is running; see Retry-After"},
    },
    summary="Recompute a certificate from its spec and compare every number",
    openapi_extra={
        "requestBody": {
            "required": False,
            "content": {
                "application/json": {
                    "schema": {
                        "type": "object",
                        "properties": {"spec": {"$ref": "#/components/schemas/Spec"}},
                        "additionalProperties": False,
                        "description": "optional: the spec to replay (default: the one the "
                        "service kept for this certificate)",
                    }
                }
            },
        }
    },
)
async def replay_certificate(
    cert_id: str,
    request: Request,
    state: State,
    caller: Caller,
    all_rows: Annotated[
        bool, Query(alias="all", description="list every number, not only those that differ")
    ] = False,
) -> dict[str, Any]:
    """Verify the certificate, recompute it from its spec with this server's numerical stack,
    and answer the table of what differed, by how much and under which tolerance, with both
    stacks. ``reproduced: false`` (still 200) when a number is out of tolerance."""
    cert = await run_in_threadpool(state.store.get_certificate, cert_id)
    if cert is None or not (caller.is_admin or cert.owner == caller.identity):
        raise NotFoundError(f"no certificate {cert_id}")
    spec = await _body_spec(request, state, caller.identity)
    if spec is None:
        spec = await run_in_threadpool(stored_spec, state, cert)
    if spec is None:
        raise NotFoundError(
            f"the service keeps no spec for certificate {cert_id}; send it as "
            '{"spec": ...} in the body'
        )
    result = await run_in_threadpool(_replay, state, cert.envelope, spec)
    return result.to_json(all_rows=all_rows)
