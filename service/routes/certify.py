"""``POST /certify``: validate a spec, persist a job, answer 202 (or 201 after ``Prefer: wait``)."""

from __future__ import annotations

import asyncio
import hashlib
import logging
import math
import re
import statistics
import time
from typing import Annotated, Any

from fastapi import APIRouter, Header, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from certify.statement.attest import canonical_json
from certify.statement.spec import parse_spec
from service.datasets import resolve_dataset
from service.deps import AppState, Caller, State, json_body
from service.problems import PROBLEM_JSON, QueueFullError, TenantQuotaError
from service.schemas import EnvelopePublic, JobPublic, ProblemPublic, job_public
from service.store.base import JobRecord

logger = logging.getLogger("service.routes.certify")
router = APIRouter(tags=["certification"])

_WAIT = re.compile(r"(?:^|[,;\s])wait\s*=\s*\"?(\d+(?:\.\d+)?)\"?", re.IGNORECASE)

EXAMPLE_SPEC: dict[str, Any] = {
    "version": 1,
    "data": {
        "x": [[-4.1, 2.0], [-1.0, 0.5], [0.3, -2.2], [2.5, 1.0], [4.0, -3.5]],
        "y": [[-3.9, 2.1], [-0.9, 0.7], [0.2, -2.3], [2.6, 0.6], [3.4, -3.9]],
    },
    "system": {"g": [[1, 0], [0, 1]]},
    "noise_std": 0.01,
    "sets": {
        "state": [[-5, 5], [-5, 5]],
        "initial": [[-3, -2], [-3, -2]],
        "target": [[1, 3], [1, 3]],
    },
    "gp": {"hyperparameters": None, "restarts": 2},
    "bound": {"band": [0.04, 0.04]},
    "montecarlo": {"realizations": 2000, "confidence": 0.9999999999, "grid": [21, 21], "seed": 0},
    "funnel": {"decay": [0.5, 0.5], "rho_inf_fraction": 0.5, "eta": None},
}


def prefer_wait(prefer: str | None, cap: float) -> float | None:
    """Seconds from ``Prefer: wait=N`` (RFC 7240), capped; None when absent."""
    if not prefer:
        return None
    m = _WAIT.search(prefer)
    return None if m is None else min(float(m.group(1)), cap)


def retry_after(state: AppState, exc: QueueFullError) -> int:
    """Seconds until the limit ``exc`` names likely lets a job in, from the median recent job
    time: the global queue, when enough jobs ahead have finished (jobs ahead per worker); a
    tenant's queued quota, when one of its queued jobs gets a worker — its fair share of the
    workers (round-robin among the tenants with work, within its running quota)."""
    durations = state.store.recent_durations()
    if not durations:
        return state.settings.retry_after_s
    median, workers = statistics.median(durations), state.settings.workers
    if isinstance(exc, TenantQuotaError):
        share = min(workers / max(1, exc.tenants), state.settings.tenant_max_running or workers)
        seconds = median / max(share, 1e-9)
    else:
        seconds = median * max(1, exc.pending - workers + 1) / workers
    return max(1, min(600, math.ceil(seconds)))


def accept(
    state: AppState, body: Any, owner: str, idempotency_key: str | None
) -> tuple[JobRecord, bool]:
    """Resolve ``data.dataset`` (the job keeps the data itself), validate (SpecError → 422)
    and store the job (one worker-thread hop per request). The Idempotency-Key's digest is
    that of the body as sent."""
    spec = resolve_dataset(state.store, body, owner)
    problem = parse_spec(spec, state.limits)
    digest = hashlib.sha256(canonical_json(body)).hexdigest()
    return state.store.create_job(
        owner=owner,
        spec=spec,
        body_digest=digest,
        realizations=problem.montecarlo.realizations,
        idempotency_key=idempotency_key,
        max_pending=state.settings.queue_size,
        retry_after=state.settings.retry_after_s,
        tenant_max_queued=state.settings.tenant_max_queued,
    )


async def _wait_until_done(state: AppState, job: JobRecord, seconds: float) -> JobRecord:
    deadline = time.monotonic() + seconds
    delay = 0.05
    while not job.terminal and time.monotonic() < deadline:
        await asyncio.sleep(min(delay, max(0.0, deadline - time.monotonic())))
        delay = min(delay * 1.5, 0.5)
        found = await run_in_threadpool(state.store.get_job, job.id)
        if found is None:
            break
        job = found
    return job


_PROBLEM = {"model": ProblemPublic, "content": {PROBLEM_JSON: {}}}


@router.post(
    "/certify",
    status_code=202,
    summary="Submit a spec for certification",
    response_model=JobPublic,
    responses={
        201: {
            "model": EnvelopePublic,
            "description": "done within `Prefer: wait`: the certificate",
        },
        400: {**_PROBLEM, "description": "the body is not JSON"},
        401: {**_PROBLEM, "description": "no or unknown bearer token"},
        413: {**_PROBLEM, "description": "the body is too large"},
        415: {**_PROBLEM, "description": "the body is not application/json"},
        422: {
            **_PROBLEM,
            "description": "spec problems, each naming its field (an unknown "
            "`data.dataset` too); or an Idempotency-Key reused with another body",
        },
        429: {
            **_PROBLEM,
            "description": "the queue is full (`queue-full`), or this client has its quota of "
            "queued jobs (`tenant-quota`); `quota` names the limit; see Retry-After",
        },
    },
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {
                    "schema": {"$ref": "#/components/schemas/Spec"},
                    "examples": {"small": {"summary": "a small 2-D task", "value": EXAMPLE_SPEC}},
                }
            },
        }
    },
)
async def create_certification(
    request: Request,
    state: State,
    caller: Caller,
    idempotency_key: Annotated[
        str | None,
        Header(
            alias="Idempotency-Key",
            max_length=255,
            description="same key and body → the same job; same key, other body → 422",
        ),
    ] = None,
    prefer: Annotated[
        str | None, Header(description="`wait=N`: wait up to N s and answer 201 when done")
    ] = None,
) -> JSONResponse:
    """Validate the spec (every problem listed at once, 422), store a job, answer 202 with
    ``Location: /jobs/{id}``. The job is on disk before the answer is sent. ``data:
    {"dataset": id}`` is replaced by this client's uploaded dataset first (the job keeps it)."""
    body = await json_body(request)
    try:
        job, created = await run_in_threadpool(
            accept, state, body, caller.identity, idempotency_key
        )
    except QueueFullError as e:  # the global queue, or this client's queued quota
        raise await run_in_threadpool(_refusal, state, e, caller.identity) from None
    headers = {"Location": f"/jobs/{job.id}"}
    if created:
        logger.info(
            "job queued",
            extra={"job_id": job.id, "owner": caller.identity, "realizations": job.realizations},
        )
        state.manager.wake()
    else:
        headers["Idempotent-Replayed"] = "true"
    wait_s = prefer_wait(prefer, state.settings.max_wait_s)
    if wait_s is None:
        return JSONResponse(job_public(job), status_code=202, headers=headers)
    headers["Preference-Applied"] = f"wait={wait_s:g}"
    return await _answer_after_waiting(state, job, wait_s, headers)


def _refusal(state: AppState, exc: QueueFullError, owner: str) -> QueueFullError:
    """The 429 of a full queue or quota, with the Retry-After of its limit (logged)."""
    retry_s = retry_after(state, exc)
    extra = {"quota": exc.quota, "owner": owner, "pending": exc.pending, "retry_after": retry_s}
    logger.warning("queue full", extra=extra)
    return exc.retry_in(retry_s)


async def _answer_after_waiting(
    state: AppState, job: JobRecord, wait_s: float, headers: dict[str, str]
) -> JSONResponse:
    """``Prefer: wait=N``: 201 with the certificate when the job is done in time, else 202."""
    job = await _wait_until_done(state, job, wait_s)
    if job.status == "succeeded" and job.certificate_id:
        cert = await run_in_threadpool(state.store.get_certificate, job.certificate_id)
        if cert is not None:
            headers["Location"] = f"/certificates/{cert.id}"
            headers["Link"] = f'</jobs/{job.id}>; rel="related"'
            return JSONResponse(cert.envelope, status_code=201, headers=headers)
    return JSONResponse(job_public(job), status_code=202, headers=headers)
