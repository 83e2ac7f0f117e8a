"""``/jobs``: status and progress, cancel, delete (admin), list."""

from __future__ import annotations

import logging
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Response
from fastapi.responses import JSONResponse

from service.deps import Admin, Caller, State, visible_job
from service.problems import PROBLEM_JSON, JobFinishedError, NotFoundError
from service.schemas import MAX_OFFSET, JobListPublic, JobPublic, ProblemPublic, job_public

logger = logging.getLogger("service.routes.jobs")
router = APIRouter(prefix="/jobs", tags=["jobs"])
_PROBLEM: dict[str, Any] = {"model": ProblemPublic, "content": {PROBLEM_JSON: {}}}
_ERRORS: dict[int | str, dict[str, Any]] = {401: _PROBLEM, 404: _PROBLEM}


@router.get("", response_model=JobListPublic, responses={401: _PROBLEM}, summary="List jobs")
def list_jobs(
    state: State,
    caller: Caller,
    status: Literal["queued", "running", "succeeded", "failed", "canceled"] | None = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=MAX_OFFSET)] = 0,
) -> dict:
    """The caller's jobs (an admin sees every job), oldest first."""
    owner = None if caller.is_admin else caller.identity
    jobs = state.store.list_jobs(owner=owner, status=status, limit=limit, offset=offset)
    return {"jobs": [job_public(j) for j in jobs], "count": len(jobs)}


@router.get("/{job_id}", response_model=JobPublic, responses=_ERRORS, summary="A job's status")
def get_job(job_id: str, state: State, caller: Caller) -> dict:
    """Status, progress of the current stage (done/total), error, and the certificate's URL."""
    return job_public(visible_job(state.store.get_job(job_id), caller, job_id))


@router.post(
    "/{job_id}/cancel",
    response_model=JobPublic,
    responses={
        **_ERRORS,
        202: {"model": JobPublic, "description": "cancel requested"},
        409: {**_PROBLEM, "description": "the job already finished"},
    },
    summary="Cancel a queued or running job",
)
def cancel_job(job_id: str, state: State, caller: Caller) -> JSONResponse:
    """A queued job is canceled at once (200); a running one stops at its next Monte-Carlo
    batch (202, ``cancel_requested: true``)."""
    job = visible_job(state.store.get_job(job_id), caller, job_id)
    if job.status in ("succeeded", "failed"):
        raise JobFinishedError(f"job {job_id} already {job.status}; nothing to cancel")
    job = visible_job(state.store.request_cancel(job_id), caller, job_id)
    logger.info("cancel requested", extra={"job_id": job_id, "status": job.status})
    return JSONResponse(job_public(job), status_code=200 if job.status == "canceled" else 202)


@router.delete(
    "/{job_id}",
    status_code=204,
    responses={**_ERRORS, 403: _PROBLEM},
    summary="Delete a job and its certificate (admin)",
)
def delete_job(job_id: str, state: State, admin: Admin) -> Response:
    if not state.store.delete_job(job_id):
        raise NotFoundError(f"no job {job_id}")
    logger.info("job deleted", extra={"job_id": job_id, "by": admin.identity})
    return Response(status_code=204)
