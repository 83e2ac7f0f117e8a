"""FastAPI dependencies: the app's state, the caller (bearer token), the JSON body."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.auth import Authenticator, Principal
from service.jobs import JobManager
from service.metrics import ServiceMetrics
from service.problems import MalformedBodyError, NotFoundError, UnsupportedMediaTypeError
from service.settings import ServiceSettings
from service.store import JobRecord, Store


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


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not valid JSON")


async def json_body(request: Request) -> Any:
    """The body parsed as strict JSON (no NaN/Infinity). 415 if it is declared as non-JSON."""
    ctype = request.headers.get("content-type", "application/json").split(";")[0].strip().lower()
    if ctype != "application/json" and not ctype.endswith("+json"):
        raise UnsupportedMediaTypeError(f"send the body as application/json, not {ctype}")
    raw = await request.body()
    if not raw.strip():
        raise MalformedBodyError("the body is empty; send a JSON object")
    try:
        return json.loads(raw, parse_constant=_reject_constant)
    except UnicodeDecodeError:
        raise MalformedBodyError("the body is not UTF-8 text") from None
    except json.JSONDecodeError as e:
        raise MalformedBodyError(f"not JSON: {e.msg} at line {e.lineno} column {e.colno}") from None
    except ValueError as e:
        raise MalformedBodyError(str(e)) from None
