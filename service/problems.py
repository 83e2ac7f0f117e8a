"""Every error of the service as ``application/problem+json`` (RFC 9457), mapped in one place.

:func:`problem_for` turns any exception — the library's named errors, the service's own, HTTP
and request-validation errors, and anything unexpected — into a :class:`Problem`;
:func:`install` registers the one handler that renders it. A failed job stores the same
problem in its ``error`` field. Bodies never carry stack traces or file paths: unexpected
errors answer a generic 500 with a request id that the log line carries as well.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from certify.base.errors import (
    ArgumentError,
    BoxBoundError,
    BoxBoundUnresolvedError,
    CanceledError,
    CertifyError,
    DuplicateKeyError,
    ExportTooLargeError,
    FieldProblem,
    InfeasibleError,
    JSONDepthError,
    JSONSizeError,
    KeyLoadError,
    MalformedJSONError,
    ModelError,
    SignatureError,
    SimulationError,
    SpecError,
    SpecMismatchError,
    StageError,
    TimedOutError,
)
from service.errors import (
    AuthRequiredError,
    DatasetQuotaError,
    DatasetTooLargeError,
    ForbiddenError,
    HeadersTooLargeError,
    IdempotencyConflictError,
    InvalidBodyError,
    JobFinishedError,
    MalformedBodyError,
    NotFoundError,
    PayloadTooLargeError,
    QueueFullError,
    ReplayBusyError,
    RequestTimeoutError,
    ServerBusyError,
    ServiceError,
    StoreUnavailableError,
    TenantQuotaError,
    UnsupportedMediaTypeError,
    WorkerLostError,
)
from service.health import UnhealthyError

__all__ = [
    "PROBLEM_JSON",
    "AuthRequiredError",
    "DatasetQuotaError",
    "DatasetTooLargeError",
    "ForbiddenError",
    "HeadersTooLargeError",
    "IdempotencyConflictError",
    "InvalidBodyError",
    "JobFinishedError",
    "MalformedBodyError",
    "NotFoundError",
    "PayloadTooLargeError",
    "Problem",
    "QueueFullError",
    "ReplayBusyError",
    "RequestTimeoutError",
    "ServerBusyError",
    "ServiceError",
    "StoreUnavailableError",
    "TenantQuotaError",
    "UnsupportedMediaTypeError",
    "WorkerLostError",
    "install",
    "problem_for",
]

logger = logging.getLogger("service.problems")

PROBLEM_JSON = "application/problem+json"
TYPE_BASE = "https://funnel-certify.dev/problems/"


# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Problem:
    """An RFC 9457 problem: ``type``, ``title``, ``status``, ``detail`` (+ field errors)."""

    status: int
    slug: str
    title: str
    detail: str
    errors: tuple[FieldProblem, ...] = ()
    headers: Mapping[str, str] = field(default_factory=dict)
    extra: Mapping[str, Any] = field(default_factory=dict)

    @property
    def type(self) -> str:
        return "about:blank" if self.slug == "about:blank" else TYPE_BASE + self.slug

    def to_dict(self, instance: str | None = None) -> dict[str, Any]:
        body: dict[str, Any] = {
            "type": self.type,
            "title": self.title,
            "status": self.status,
            "detail": self.detail,
        }
        if instance is not None:
            body["instance"] = instance
        if self.errors:
            body["errors"] = [{"field": e.field, "message": e.message} for e in self.errors]
        body.update(self.extra)
        return body


# (exception class, status, slug, title); the first matching class wins, so subclasses first.
_TABLE: tuple[tuple[type[BaseException], int, str, str], ...] = (
    (SpecMismatchError, 422, "spec-mismatch", "The spec is not the certificate's"),
    (SpecError, 422, "spec-invalid", "The spec is invalid"),
    (ExportTooLargeError, 422, "export-too-large", "The model is too large to export"),
    (InfeasibleError, 422, "infeasible", "No funnel controller exists for this task"),
    (BoxBoundUnresolvedError, 422, "box-bound-unresolved", "The box lower end is unresolved"),
    (BoxBoundError, 422, "box-bound-unavailable", "No box statement for this model"),
    (ModelError, 422, "model-error", "The GP cannot be built from this data"),
    (CanceledError, 409, "canceled", "The job was canceled"),
    (StageError, 422, "stage-failed", "A certification stage failed on this spec"),
    (TimedOutError, 422, "timed-out", "The job ran past its time limit"),
    (SimulationError, 500, "simulation-failed", "The closed-loop simulation failed"),
    (SignatureError, 422, "signature-invalid", "The certificate is not valid"),
    (MalformedBodyError, 400, "malformed-body", "The request body is not valid JSON"),
    (InvalidBodyError, 422, "request-invalid", "The request is invalid"),
    (RequestTimeoutError, 408, "request-timeout", "The request body arrived too slowly"),
    # the strict parser (certify.base.jsonio) of every body: the same rules as the CLI's
    (MalformedJSONError, 400, "malformed-body", "The request body is not valid JSON"),
    (JSONDepthError, 400, "json-too-deep", "The request body is nested too deeply"),
    (JSONSizeError, 413, "payload-too-large", "The request body is too large"),
    (DuplicateKeyError, 422, "duplicate-key", "The request body repeats a key"),
    (UnsupportedMediaTypeError, 415, "unsupported-media-type", "Unsupported media type"),
    (PayloadTooLargeError, 413, "payload-too-large", "The request body is too large"),
    (HeadersTooLargeError, 431, "headers-too-large", "The request headers are too large"),
    (DatasetTooLargeError, 413, "dataset-too-large", "The dataset is too large"),
    (DatasetQuotaError, 409, "dataset-quota", "Too many datasets"),
    (AuthRequiredError, 401, "unauthorized", "A valid bearer token is required"),
    (ForbiddenError, 403, "forbidden", "This token's role may not do this"),
    (NotFoundError, 404, "not-found", "Not found"),
    (TenantQuotaError, 429, "tenant-quota", "This client has too many jobs waiting"),
    (QueueFullError, 429, "queue-full", "Too many jobs are waiting"),
    (ReplayBusyError, 429, "replay-busy", "Another replay is running"),
    (IdempotencyConflictError, 422, "idempotency-conflict", "Idempotency-Key reused"),
    (JobFinishedError, 409, "job-finished", "The job has already finished"),
    (StoreUnavailableError, 503, "store-unavailable", "The job store is unavailable"),
    (ServerBusyError, 503, "server-busy", "Too many large request bodies at once"),
    (UnhealthyError, 503, "unhealthy", "The service cannot work right now"),
    # a job's error only (never an answer): its runs were lost with their workers or replicas
    (WorkerLostError, 500, "worker-lost", "The job's runs were lost"),
)

# Messages of these may carry server paths or internals: the body gets a fixed text instead.
_OPAQUE: tuple[type[BaseException], ...] = (KeyLoadError,)
# A library function called wrongly is a bug of the service, never the client's fault.
_INTERNAL: tuple[type[BaseException], ...] = (ArgumentError,)


def _http_problem(exc: StarletteHTTPException) -> Problem:
    from http import HTTPStatus

    try:
        title = HTTPStatus(exc.status_code).phrase
    except ValueError:
        title = "Error"
    detail = exc.detail if isinstance(exc.detail, str) else title
    return Problem(exc.status_code, "about:blank", title, detail, headers=dict(exc.headers or {}))


def _validation_problem(exc: RequestValidationError) -> Problem:
    errors = tuple(
        FieldProblem(
            ".".join(str(p) for p in e.get("loc", ()) if p != "body") or "request",
            str(e.get("msg", "invalid")),
        )
        for e in exc.errors()
    )
    return Problem(
        422,
        "request-invalid",
        "The request is invalid",
        f"{len(errors)} problem(s) in the request",
        errors,
    )


def problem_for(exc: BaseException) -> Problem:
    """The one mapping from exceptions to HTTP problems."""
    if isinstance(exc, StarletteHTTPException):
        return _http_problem(exc)
    if isinstance(exc, RequestValidationError):
        return _validation_problem(exc)
    headers: dict[str, str] = {}
    extra: dict[str, Any] = {}
    if isinstance(exc, AuthRequiredError):
        headers["WWW-Authenticate"] = 'Bearer realm="funnel-certify"'
    if isinstance(exc, QueueFullError):
        headers["Retry-After"] = str(exc.retry_after)
        extra = {"retry_after": exc.retry_after, "pending": exc.pending, "limit": exc.limit}
        extra.update({"quota": exc.quota, "setting": exc.setting})
    if isinstance(exc, ReplayBusyError):
        headers["Retry-After"] = str(exc.retry_after)
        extra = {"retry_after": exc.retry_after}
    if isinstance(exc, StoreUnavailableError | UnhealthyError):
        headers["Retry-After"] = "5"
    if isinstance(exc, ServerBusyError):  # refused before the body was read: close
        headers |= {"Retry-After": str(exc.retry_after), "Connection": "close"}
        extra = {"retry_after": exc.retry_after, "limit": exc.limit, "setting": exc.setting}
    if isinstance(exc, RequestTimeoutError | PayloadTooLargeError):
        headers["Connection"] = "close"
    if isinstance(exc, PayloadTooLargeError):
        extra = {"limit": exc.limit, "setting": exc.setting}
    if isinstance(exc, StageError):
        extra = {"stage": exc.stage}
    if isinstance(exc, DatasetTooLargeError | DatasetQuotaError):
        extra = {"limit": exc.limit, "setting": exc.setting}
    if isinstance(exc, UnhealthyError):
        extra = {"checks": dict(exc.report.failures)}
    if isinstance(exc, (TimedOutError, CanceledError)) and exc.stage is not None:
        extra = {"stage": exc.stage}
    for cls, status, slug, title in _TABLE:
        if isinstance(exc, cls):
            errors: tuple[FieldProblem, ...] = ()
            if isinstance(exc, SpecError | DuplicateKeyError):
                errors = tuple(exc.problems)
            elif isinstance(exc, InvalidBodyError):
                errors = tuple(FieldProblem(f, m) for f, m in exc.problems)
            detail = str(exc) or title
            if isinstance(exc, SpecError) and not isinstance(exc, SpecMismatchError):
                detail = f"{len(errors)} problem(s) in the spec; each names its field and the fix"
            return Problem(
                status, slug, title, detail, errors, headers, {**extra, "error": cls.__name__}
            )
    if isinstance(exc, _OPAQUE):
        return Problem(
            500,
            "server-misconfigured",
            "The service is misconfigured",
            "the signing key could not be loaded; the operator must fix the key configuration",
        )
    if isinstance(exc, CertifyError) and not isinstance(exc, _INTERNAL):
        return Problem(
            422,
            "certify-error",
            "The certification failed",
            str(exc) or "failed",
            extra={"error": type(exc).__name__},
        )
    return Problem(
        500,
        "internal",
        "Internal error",
        "an unexpected error occurred; the server log has the details",
    )


def response_for(problem: Problem, instance: str | None, request_id: str | None) -> JSONResponse:
    body = problem.to_dict(instance)
    if request_id:
        body["request_id"] = request_id
    return JSONResponse(
        body, status_code=problem.status, media_type=PROBLEM_JSON, headers=dict(problem.headers)
    )


def _request_id(request: Request) -> str | None:
    return getattr(request.state, "request_id", None)


def _plain_routes(routes: Iterable[Any]) -> Iterator[Any]:
    """The routes of the app, included routers opened (FastAPI ≥ 0.16x keeps an included
    router as one ``_IncludedRouter`` entry; our routers carry their prefix themselves)."""
    for route in routes:
        original = getattr(route, "original_router", None)
        if original is not None:
            yield from _plain_routes(original.routes)
        else:
            yield route


def allowed_methods(request: Request) -> list[str]:
    """Every method some route serves at this path (Starlette's own 405 names only the first
    route that matched the path, e.g. GET but not DELETE of ``/jobs/{id}``)."""
    from starlette.routing import Match, Route

    methods: set[str] = set()
    for route in _plain_routes(request.app.router.routes):
        if isinstance(route, Route) and route.methods:
            match, _ = route.matches({**request.scope, "method": "\x00"})  # never a method
            if match is not Match.NONE:
                methods |= route.methods
    return sorted(methods)


async def _handle(request: Request, exc: Exception) -> JSONResponse:
    problem = problem_for(exc)
    if problem.status == 405:
        allow = ", ".join(allowed_methods(request))
        problem = dataclasses.replace(problem, headers={**problem.headers, "Allow": allow})
    if problem.status == 503:  # the store is down: said once by the job manager, not per request
        logger.warning("answered 503", extra={"path": request.url.path, "detail": problem.detail})
    elif problem.status >= 500:
        logger.error(
            "unhandled error",
            exc_info=(type(exc), exc, exc.__traceback__),
            extra={"request_id": _request_id(request), "path": request.url.path},
        )
    return response_for(problem, request.url.path, _request_id(request))


def install(app: FastAPI) -> None:
    """Register the one problem+json handler for every exception type."""
    app.add_exception_handler(StarletteHTTPException, _handle)
    app.add_exception_handler(RequestValidationError, _handle)
    app.add_exception_handler(CertifyError, _handle)
    app.add_exception_handler(ServiceError, _handle)
    app.add_exception_handler(Exception, _handle)  # the rest: a generic 500 (then re-raised)


def problem_json_bytes(problem: Problem, instance: str | None = None) -> bytes:
    """The body of a problem, for code outside FastAPI (the body-size middleware)."""
    return json.dumps(problem.to_dict(instance)).encode("utf-8")
