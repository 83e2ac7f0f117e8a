"""FastAPI dependencies: the app's state, the caller (bearer token), the JSON body."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.auth import Authenticator, Principal
from service.bodies import LARGE_BODY_BYTES, BodyGate, declared_length, parse_body, read_body
from service.health import HealthChecker
from service.jobs import JobManager
from service.metrics import ServiceMetrics
from service.problems import NotFoundError, PayloadTooLargeError, UnsupportedMediaTypeError
from service.settings import ServiceSettings
from service.store.base import JobRecord, Store


@dataclass(frozen=True)
class AppState:
    settings: ServiceSettings
    store: Store
    manager: JobManager
    keyring: Any
    metrics: ServiceMetrics
    auth: Authenticator
    limits: Any
    bodies: BodyGate
    health: HealthChecker


def get_state(request: Request) -> AppState:
    return request.app.state.certify


State = Annotated[AppState, Depends(get_state)]

_bearer = HTTPBearer(auto_error=False, description="a token of CERTIFY_API_TOKENS")


def get_principal(
    state: State,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> Principal:
    return state.auth.authenticate(credentials.credentials if credentials else None)


Caller = Annotated[Principal, Depends(get_principal)]


def get_admin(caller: Caller) -> Principal:
    caller.require_admin()
    return caller


Admin = Annotated[Principal, Depends(get_admin)]


def visible_job(job: JobRecord | None, caller: Principal, job_id: str) -> JobRecord:
    """The job if the caller may see it; otherwise 404 (whether or not it exists)."""
    if job is None or not (caller.is_admin or job.owner == caller.identity):
        raise NotFoundError(f"no job {job_id}")
    return job


async def json_body(
    request: Request,
    max_bytes: int | None = None,
    *,
    setting: str = "CERTIFY_MAX_BODY_BYTES",
    then: Callable[[Any], Any] | None = None,
) -> Any:
    """The body parsed by the one strict parser (:func:`certify.base.jsonio.loads`, as the CLI):
    415 if declared as non-JSON; 400 if not JSON or nested too deeply; 413 over ``max_bytes``
    (default ``max_body_bytes``; ``setting`` names it; the body-size middleware refuses bodies
    over ``max_body_bytes`` first); 422 for a repeated key (named by its JSON path). Every route
    reads its body here. A body over :data:`~service.bodies.LARGE_BODY_BYTES` (or of unknown
    length) is read only with a slot of the state's :class:`~service.bodies.BodyGate` (none
    free: 503 with Retry-After, before it is read) and parsed in the gate's worker processes;
    ``then`` (the route's work on the body, e.g. verifying it; picklable) runs there too, and
    its result is returned instead of the body. A small body is parsed on the loop and
    ``then`` runs in the thread pool."""
    ctype = request.headers.get("content-type", "application/json").split(";")[0].strip().lower()
    if ctype != "application/json" and not ctype.endswith("+json"):
        raise UnsupportedMediaTypeError(f"send the body as application/json, not {ctype}")
    state = get_state(request)
    limit = max_bytes if max_bytes is not None else state.settings.max_body_bytes
    declared = declared_length(request.headers)
    if declared is not None and declared > limit:
        raise PayloadTooLargeError(limit, setting)
    large = declared is None or declared > LARGE_BODY_BYTES
    async with state.bodies.admit(large):
        raw = await read_body(request.stream(), limit, setting)
        if large and len(raw) > LARGE_BODY_BYTES:
            return await state.bodies.parse(raw, limit, then)
    body = parse_body(raw, limit)
    return body if then is None else await run_in_threadpool(then, body)
