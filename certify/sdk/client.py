"""The Python SDK of the certification service: :class:`Client` and :class:`AsyncClient`.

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

One source: the client logic is written once, asynchronously (:mod:`certify.sdk._client_async`);
the synchronous :class:`Client` is generated from it (``tools/unasync.py``), and the pure
pieces (errors, results, retry and polling decisions) are in :mod:`certify.sdk.core`.
"""

from certify.sdk._client_async import AsyncClient
from certify.sdk._client_sync import Client
from certify.sdk.core import (
    DEFAULT_TIMEOUT,
    AuthError,
    Certified,
    ConflictError,
    DatasetInfo,
    JobCanceledError,
    JobFailedError,
    JobInfo,
    NotFoundError,
    Progress,
    RateLimitedError,
    RequestRejectedError,
    RetryPolicy,
    ServiceError,
    ServiceUnavailableError,
    SpecRejectedError,
    VerifyResult,
    WaitTimeoutError,
    error_for,
    parse_retry_after,
)

__all__ = [
    "DEFAULT_TIMEOUT",
    "AsyncClient",
    "AuthError",
    "Certified",
    "Client",
    "ConflictError",
    "DatasetInfo",
    "JobCanceledError",
    "JobFailedError",
    "JobInfo",
    "NotFoundError",
    "Progress",
    "RateLimitedError",
    "RequestRejectedError",
    "RetryPolicy",
    "ServiceError",
    "ServiceUnavailableError",
    "SpecRejectedError",
    "VerifyResult",
    "WaitTimeoutError",
    "error_for",
    "parse_retry_after",
]
