"""FastAPI dependencies: the app's state, the caller (bearer token), the JSON body."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from certify.base import jsonio
from service.auth import Authenticator, Principal
from service.jobs import JobManager
from service.metrics import ServiceMetrics
from service.problems import MalformedBodyError, NotFoundError, UnsupportedMediaTypeError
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


async def json_body(request: Request, max_bytes: int | None = None) -> Any:
    """The body parsed by the one strict parser (:func:`certify.base.jsonio.loads`, as the CLI):
    415 if declared as non-JSON; 400 if not JSON or nested too deeply; 413 over ``max_bytes``
    (default ``max_body_bytes``; the body-size middleware refuses larger bodies first); 422 for
    a repeated key (named by its JSON path). Every route reads its body here."""
    ctype = request.headers.get("content-type", "application/json").split(";")[0].strip().lower()
    if ctype != "application/json" and not ctype.endswith("+json"):
        raise UnsupportedMediaTypeError(f"send the body as application/json, not {ctype}")
    raw = await request.body()
    if not raw.strip():
        raise MalformedBodyError("the body is empty; send a JSON object")
    limit = max_bytes if max_bytes is not None else get_state(request).settings.max_body_bytes
    return jsonio.loads(raw, max_bytes=limit)
