"""The SDK's pure core: errors, results, retry policy, error mapping and polling cadence.

No I/O happens here; :mod:`certify.sdk._client_async` (the one source of the client logic) and the
synchronous :mod:`certify.sdk._client_sync` generated from it use these pieces, and
:mod:`certify.sdk.client` re-exports everything. The SDK as a whole:

>>> with Client("http://127.0.0.1:8000", token="...") as client:        # doctest: +SKIP
...     done = client.certify(spec, progress=lambda stage, done, total: None)
...     done.statement["predicate"]["probabilistic_bound"]["interval"]

Every call has timeouts and retries with exponential backoff on connection errors, ``429``
(honouring ``Retry-After``) and ``5xx``. A submission carries an ``Idempotency-Key`` generated
once per call and reused by its retries, so a retried POST never creates a second job. Errors
are typed (:class:`ServiceUnavailableError`, :class:`AuthError`, :class:`SpecRejectedError`
with the service's field problems, :class:`JobFailedError`, :class:`NotFoundError`, ...). A
finished certificate is verified against the service's published keys (``GET /keys``) before
it is returned; a bad signature raises :class:`certify.base.errors.SignatureError`.
"""

from __future__ import annotations

import email.utils
import json
import random
import time
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import httpx

from certify import __version__
from certify.base import jsonio
from certify.base.errors import CanceledError, CertifyError, FieldProblem, SpecError

ProgressFn = Callable[[str, int, int], None]
SpecLike = Mapping[str, Any] | str | Path
#: A spec's ``data`` object, or a file holding one: ``.csv`` (sent as ``{"csv": text}``) or JSON.
DataLike = Mapping[str, Any] | str | Path

RETRY_STATUSES = frozenset({429, 500, 502, 503, 504})
UNAVAILABLE_STATUSES = frozenset({502, 503, 504})


# --------------------------------------------------------------------------------------------
# Errors


class ServiceError(CertifyError):
    """The service answered with an error (``status`` and its RFC 9457 ``problem``)."""

    def __init__(
        self, message: str, *, status: int | None = None, problem: Mapping[str, Any] | None = None
    ) -> None:
        super().__init__(message)
        self.status = status
        self.problem: dict[str, Any] = dict(problem or {})


class ServiceUnavailableError(ServiceError):
    """The service cannot be reached, or kept answering 502/503/504 (after the retries)."""


class RateLimitedError(ServiceUnavailableError):
    """The service kept answering 429 (queue full) after the retries; see ``retry_after``."""

    def __init__(self, message: str, *, retry_after: float | None = None, **kw: Any) -> None:
        super().__init__(message, **kw)
        self.retry_after = retry_after


class AuthError(ServiceError):
    """401 (no or unknown token) or 403 (the token's role may not do this)."""


class NotFoundError(ServiceError):
    """404: no such job or certificate, or one this token may not see."""


class ConflictError(ServiceError):
    """409: e.g. canceling a job that has already finished."""


class RequestRejectedError(ServiceError):
    """Another 4xx: malformed body, too large, unsupported type, Idempotency-Key reuse, ..."""


class SpecRejectedError(ServiceError, SpecError):
    """422: the service rejected the spec; ``problems`` lists every field (as SpecError)."""

    def __init__(
        self, problems: list[FieldProblem], *, status: int, problem: Mapping[str, Any]
    ) -> None:
        SpecError.__init__(self, problems or [FieldProblem("spec", "rejected by the service")])
        self.status = status
        self.problem = dict(problem)


class JobFailedError(ServiceError):
    """The job ended ``failed``; ``job.error`` is the service's problem (e.g. infeasible)."""

    def __init__(self, message: str, job: JobInfo) -> None:
        super().__init__(message, status=None, problem=job.error)
        self.job = job


class JobCanceledError(JobFailedError, CanceledError):
    """The job ended ``canceled``."""


class WaitTimeoutError(ServiceError, TimeoutError):
    """The job did not finish within ``timeout``; it goes on running (``job.id``)."""

    def __init__(self, message: str, job: JobInfo) -> None:
        super().__init__(message)
        self.job = job


# --------------------------------------------------------------------------------------------
# Results


@dataclass(frozen=True)
class Progress:
    stage: str | None
    done: int
    total: int
    #: with ``montecarlo.stop``: {drawn, successes, interval, decision} of the running CS
    sequential: dict[str, Any] | None = None


@dataclass(frozen=True)
class JobInfo:
    """A job as ``GET /jobs/{id}`` describes it."""

    id: str
    status: Literal["queued", "running", "succeeded", "failed", "canceled"]
    progress: Progress
    error: dict[str, Any] | None
    certificate_url: str | None
    attempts: int = 0
    cancel_requested: bool = False
    raw: Mapping[str, Any] = field(default_factory=dict, repr=False)

    @property
    def terminal(self) -> bool:
        return self.status in ("succeeded", "failed", "canceled")

    @classmethod
    def from_json(cls, body: Mapping[str, Any]) -> JobInfo:
        p = body.get("progress") or {}
        return cls(
            id=str(body["id"]),
            status=body["status"],
            progress=Progress(
                p.get("stage"), int(p.get("done", 0)), int(p.get("total", 0)), p.get("sequential")
            ),
            error=body.get("error"),
            certificate_url=body.get("certificate_url"),
            attempts=int(body.get("attempts", 0)),
            cancel_requested=bool(body.get("cancel_requested", False)),
            raw=dict(body),
        )


@dataclass(frozen=True)
class Certified:
    """A finished certification whose envelope verified against the service's keys."""

    job_id: str
    envelope: dict[str, Any]
    statement: dict[str, Any]
    keyid: str
    certificate_url: str


@dataclass(frozen=True)
class DatasetInfo:
    """A dataset as ``GET /datasets/{id}`` describes it (``data`` with ``include_data``)."""

    id: str
    rows: int
    n: int
    m: int
    form: str
    encoding: str
    bytes: int
    created: str
    data: dict[str, Any] | None = None
    raw: Mapping[str, Any] = field(default_factory=dict, repr=False)

    @classmethod
    def from_json(cls, body: Mapping[str, Any]) -> DatasetInfo:
        return cls(
            id=str(body["id"]),
            rows=int(body["rows"]),
            n=int(body["n"]),
            m=int(body["m"]),
            form=str(body["form"]),
            encoding=str(body["encoding"]),
            bytes=int(body["bytes"]),
            created=str(body["created"]),
            data=body.get("data"),
            raw=dict(body),
        )


@dataclass(frozen=True)
class VerifyResult:
    valid: bool
    keyid: str | None
    statement: dict[str, Any] | None
    error: str | None = None
    detail: str | None = None


# --------------------------------------------------------------------------------------------
# Shared pieces (pure)


@dataclass(frozen=True)
class RetryPolicy:
    """``attempts`` tries in all; delay ``backoff · 2^k`` (capped, jittered) or Retry-After."""

    attempts: int = 5
    backoff: float = 0.5
    max_backoff: float = 30.0
    max_retry_after: float = 120.0
    jitter: bool = True

    def delay(self, attempt: int, retry_after: float | None) -> float:
        if retry_after is not None:
            return min(max(retry_after, 0.0), self.max_retry_after)
        d = min(self.max_backoff, self.backoff * 2.0**attempt)
        return d * (0.5 + 0.5 * random.random()) if self.jitter else d


def parse_retry_after(value: str | None, now: datetime | None = None) -> float | None:
    """Seconds of a ``Retry-After`` header: delta-seconds or an HTTP-date (RFC 9110 §10.2.3)."""
    if not value:
        return None
    value = value.strip()
    if value.isdigit():
        return float(value)
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=UTC)
    return max(0.0, (when - (now or datetime.now(UTC))).total_seconds())


def _problem_body(response: httpx.Response) -> dict[str, Any]:
    try:
        body = response.json()
    except (json.JSONDecodeError, UnicodeDecodeError):
        return {}
    return body if isinstance(body, dict) else {}


def error_for(response: httpx.Response) -> ServiceError:
    """The typed error of a non-2xx answer."""
    status = response.status_code
    problem = _problem_body(response)
    detail = problem.get("detail") or problem.get("title") or response.reason_phrase
    message = f"{response.request.method} {response.request.url.path}: {status} {detail}"
    kw: dict[str, Any] = {"status": status, "problem": problem}
    if status in (401, 403):
        return AuthError(message, **kw)
    if status == 404:
        return NotFoundError(message, **kw)
    if status == 409:
        return ConflictError(message, **kw)
    if status == 422 and problem.get("errors") and "spec" in str(problem.get("type", "")):
        problems = [
            FieldProblem(str(e.get("field", "spec")), str(e.get("message", "")))
            for e in problem["errors"]
        ]
        return SpecRejectedError(problems, **kw)
    if status == 429:
        return RateLimitedError(
            message, retry_after=parse_retry_after(response.headers.get("retry-after")), **kw
        )
    if status in UNAVAILABLE_STATUSES:
        return ServiceUnavailableError(message, **kw)
    if status >= 500:
        return ServiceError(message, **kw)
    return RequestRejectedError(message, **kw)


def json_of(response: httpx.Response) -> Any:
    """A response's body through the one strict parser (certify.base.jsonio), as the service reads
    requests: an envelope or JWKS with a repeated key is refused, never read last-wins."""

    return jsonio.loads(response.content)


def load_spec(spec: SpecLike) -> dict[str, Any]:
    if isinstance(spec, str | Path):
        from certify.statement.spec import load_spec_file

        return load_spec_file(spec)
    return dict(spec)


def load_data(data: DataLike) -> dict[str, Any]:
    """A data object: a mapping as is; a ``.csv`` file as ``{"csv": text}``; a JSON file's."""
    if not isinstance(data, str | Path):
        return dict(data)
    path = Path(data)
    text = path.read_text(encoding="utf-8-sig")  # a byte-order mark (spreadsheets) dropped
    if path.suffix.lower() == ".csv":
        return {"csv": text}
    obj = jsonio.loads(text)  # the one strict parser, as the service reads it
    if not isinstance(obj, dict):
        raise SpecError(FieldProblem("data", f"{path.name} must hold a JSON object"))
    return obj


def inline_data(spec: Mapping[str, Any]) -> dict[str, Any] | None:
    """The spec's data object if it is given inline (None: it refers to a dataset, or the
    spec has no data object for the service to judge)."""
    data = spec.get("data")
    if not isinstance(data, Mapping) or "dataset" in data:
        return None
    return dict(data)


def refer_to(spec: Mapping[str, Any], dataset_id: str) -> dict[str, Any]:
    """``spec`` with its data replaced by a reference to the uploaded dataset ``dataset_id``."""
    return {**spec, "data": {"dataset": dataset_id}}


def datasets_params(limit: int, offset: int) -> dict[str, Any]:
    return {"limit": limit, "offset": offset}


def job_id_from_location(location: str) -> str:
    return location.rstrip("/").rsplit("/", 1)[-1]


def finished(job: JobInfo) -> JobInfo:
    """The job if it succeeded; otherwise its typed error."""
    if job.status == "failed":
        detail = (job.error or {}).get("detail") or (job.error or {}).get("title") or "failed"
        raise JobFailedError(f"job {job.id} failed: {detail}", job)
    if job.status == "canceled":
        raise JobCanceledError(f"job {job.id} was canceled", job)
    return job


def verified(
    job_id: str,
    url: str,
    envelope: dict[str, Any],
    jwks: Mapping[str, Any],
    revoked: Iterable[str] = (),
) -> Certified:
    """The envelope verified against ``jwks`` (``GET /keys``), with the key ids ``revoked``
    (the caller's revocation list) refused too; SignatureError subclasses if it does not."""
    from certify.statement import attest

    v = attest.verify_envelope(envelope, jwks, revoked=revoked)
    return Certified(job_id, envelope, v.statement, v.keyid, url)


class Poll:
    """Polling cadence (short first, growing to ``interval``) and progress reporting."""

    def __init__(self, interval: float, timeout: float | None, progress: ProgressFn | None) -> None:
        self.interval, self.progress = interval, progress
        self.deadline = None if timeout is None else time.monotonic() + timeout
        self._delay = min(0.1, interval)
        self._last: Progress | None = None

    def report(self, job: JobInfo) -> None:
        p = job.progress
        if self.progress is not None and p.stage is not None and p != self._last:
            self._last = p
            self.progress(p.stage, p.done, p.total)

    def next_delay(self, job: JobInfo) -> float:
        if self.deadline is not None and time.monotonic() >= self.deadline:
            raise WaitTimeoutError(f"job {job.id} is still {job.status} after the timeout", job)
        d = self._delay
        self._delay = min(self._delay * 1.6, self.interval)
        if self.deadline is not None:
            d = min(d, max(0.0, self.deadline - time.monotonic()))
        return d


def headers_for(token: str | None) -> dict[str, str]:
    h = {"User-Agent": f"funnel-certify-sdk/{__version__}", "Accept": "application/json"}
    if token:
        h["Authorization"] = f"Bearer {token}"
    return h


DEFAULT_TIMEOUT = httpx.Timeout(30.0, connect=5.0)


def submit_headers(idempotency_key: str | None, prefer_wait: float | None) -> dict[str, str]:
    """Headers of ``POST /certify``: one Idempotency-Key per call (reused by its retries)."""
    headers = {"Idempotency-Key": idempotency_key or str(uuid.uuid4())}
    if prefer_wait is not None:
        headers["Prefer"] = f"wait={prefer_wait:g}"
    return headers


def jobs_params(status: str | None, limit: int, offset: int) -> dict[str, Any]:
    params: dict[str, Any] = {"limit": limit, "offset": offset}
    if status:
        params["status"] = status
    return params


def verify_result(body: Mapping[str, Any]) -> VerifyResult:
    return VerifyResult(
        body["valid"],
        body.get("keyid"),
        body.get("statement"),
        body.get("error"),
        body.get("detail"),
    )


class Attempts:
    """The retry loop's decisions, free of I/O: what to raise, whether and how long to wait."""

    def __init__(self, policy: RetryPolicy, base_url: str) -> None:
        self.policy, self.base_url = policy, base_url
        self.last: ServiceError | None = None

    def __iter__(self) -> Iterator[int]:
        return iter(range(self.policy.attempts))

    def failed_to_connect(self, exc: httpx.TransportError) -> None:
        self.last = ServiceUnavailableError(f"cannot reach {self.base_url}: {exc!s}")
        self.retry_after: float | None = None

    def answered(self, response: httpx.Response) -> bool:
        """True for a 2xx; raises the typed error of an answer that is not worth retrying."""
        if response.is_success:
            return True
        self.last = error_for(response)
        if response.status_code not in RETRY_STATUSES:
            raise self.last
        self.retry_after = parse_retry_after(response.headers.get("retry-after"))
        return False

    def delay(self, attempt: int) -> float | None:
        """Seconds to wait before the next attempt, or None after the last one."""
        if attempt + 1 >= self.policy.attempts:
            return None
        return self.policy.delay(attempt, self.retry_after)

    def give_up(self) -> ServiceError:
        assert self.last is not None
        return self.last
