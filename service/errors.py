"""The service's own named errors, free of any HTTP type (FastAPI, Starlette).

The store, the job manager and the routes raise these; :mod:`service.problems` alone maps them
(and the library's errors in :mod:`certify.base.errors`) to RFC 9457 problems and status codes.
"""

from __future__ import annotations

__all__ = [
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
    "QueueFullError",
    "ReplayBusyError",
    "RequestTimeoutError",
    "ServerBusyError",
    "ServiceError",
    "StoreUnavailableError",
    "TenantQuotaError",
    "UnsupportedMediaTypeError",
    "WorkerLostError",
]


class ServiceError(Exception):
    """Base of the errors the service raises on purpose."""


class MalformedBodyError(ServiceError):
    """The request body is not JSON (or not a JSON object)."""


class InvalidBodyError(ServiceError):
    """The body is JSON but not of the shape the endpoint reads (e.g. an array where an object
    is required); ``problems`` name the parts, as ``(field, message)`` pairs."""

    def __init__(self, problems: list[tuple[str, str]]) -> None:
        self.problems = tuple(problems)
        super().__init__("; ".join(f"{f}: {m}" for f, m in self.problems))


class RequestTimeoutError(ServiceError):
    """The request body did not arrive in full within ``body_timeout_s`` seconds."""

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds
        super().__init__(
            f"the request body did not arrive within {seconds:g} s; send it at once (or "
            "raise CERTIFY_BODY_TIMEOUT_S)"
        )


class UnsupportedMediaTypeError(ServiceError):
    """The request body has a Content-Type the endpoint does not read."""


class PayloadTooLargeError(ServiceError):
    """The request body exceeds ``limit`` bytes (the setting ``setting``)."""

    def __init__(self, limit: int, setting: str = "CERTIFY_MAX_BODY_BYTES") -> None:
        self.limit, self.setting = limit, setting
        super().__init__(
            f"the request body exceeds {limit} bytes ({setting}); send a smaller body"
            + (", or send a bearer token" if setting == OPEN_BODY_SETTING else "")
        )


#: The limit of a body sent without a valid bearer token (``POST /verify`` answers anyone).
OPEN_BODY_SETTING = "CERTIFY_MAX_OPEN_BODY_BYTES"


class ServerBusyError(ServiceError):
    """Too many large request bodies are being read at once (``max_large_bodies``); try again
    after ``retry_after`` seconds. Refused before the body is read."""

    setting = "CERTIFY_MAX_LARGE_BODIES"

    def __init__(self, limit: int, retry_after: int) -> None:
        self.limit, self.retry_after = limit, retry_after
        super().__init__(
            f"{limit} large request bodies are being read already (the most at once, "
            f"{self.setting}); retry after {retry_after} s"
        )


class HeadersTooLargeError(ServiceError):
    """The request line and headers exceed ``max_header_bytes``."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        super().__init__(f"the request line and headers exceed {limit} bytes")


class AuthRequiredError(ServiceError):
    """No bearer token, or one that is not configured."""


class ForbiddenError(ServiceError):
    """The token's role may not do this."""


class NotFoundError(ServiceError):
    """No such job or certificate (or not one this client may see)."""


class QueueFullError(ServiceError):
    """Too many unfinished jobs (of every client together); try again after ``retry_after``
    seconds. ``quota`` and ``setting`` name the limit that was hit."""

    quota = "queue"
    setting = "CERTIFY_QUEUE_SIZE"

    def __init__(self, pending: int, limit: int, retry_after: int) -> None:
        self.pending, self.limit, self.retry_after = pending, limit, retry_after
        super().__init__(
            f"the service's queue is full: {pending} jobs are queued or running (limit {limit}, "
            f"{self.setting}); retry after {retry_after} s"
        )

    def retry_in(self, seconds: int) -> QueueFullError:
        """The same error with another ``retry_after``."""
        return QueueFullError(self.pending, self.limit, seconds)


class TenantQuotaError(QueueFullError):
    """This client already has ``limit`` jobs queued (its own quota; other clients are not
    affected). ``pending`` is its queued jobs, ``running`` its running ones, ``tenants`` the
    clients with unfinished jobs (for the Retry-After)."""

    quota = "tenant_queued"
    setting = "CERTIFY_TENANT_MAX_QUEUED"

    def __init__(
        self, queued: int, limit: int, retry_after: int, *, running: int = 0, tenants: int = 1
    ) -> None:
        self.pending, self.limit, self.retry_after = queued, limit, retry_after
        self.running, self.tenants = running, tenants
        ServiceError.__init__(
            self,
            f"this client has {queued} jobs queued, its quota ({self.setting} = {limit}); retry "
            f"after {retry_after} s, when one of them has started, or cancel one",
        )

    def retry_in(self, seconds: int) -> TenantQuotaError:
        return TenantQuotaError(
            self.pending, self.limit, seconds, running=self.running, tenants=self.tenants
        )


class ReplayBusyError(ServiceError):
    """A replay is already running in this server process (one at a time: each recomputes a
    whole certificate); try again after ``retry_after`` seconds."""

    def __init__(self, retry_after: int) -> None:
        self.retry_after = retry_after
        super().__init__(f"another replay is running on this server; retry after {retry_after} s")


class IdempotencyConflictError(ServiceError):
    """An Idempotency-Key was reused with a different body."""


class JobFinishedError(ServiceError):
    """The job has already finished; it cannot be canceled any more."""


class StoreUnavailableError(ServiceError):
    """The job store cannot be reached or written right now (a retry later may succeed)."""


class DatasetTooLargeError(ServiceError):
    """An uploaded dataset is larger than ``max_dataset_bytes`` (as canonical JSON)."""

    setting = "CERTIFY_MAX_DATASET_BYTES"

    def __init__(self, size: int, limit: int) -> None:
        self.size, self.limit = size, limit
        super().__init__(
            f"the dataset is {size} bytes as canonical JSON, over the limit of {limit} bytes "
            f"({self.setting}); send fewer rows, or ask the operator to raise the limit"
        )


class DatasetQuotaError(ServiceError):
    """This client already has ``max_datasets`` datasets."""

    setting = "CERTIFY_MAX_DATASETS"

    def __init__(self, count: int, limit: int) -> None:
        self.count, self.limit = count, limit
        super().__init__(
            f"this client has {count} datasets, the most allowed ({self.setting} = {limit}); "
            "delete one it no longer needs (DELETE /datasets/{id}) and upload again"
        )


class WorkerLostError(ServiceError):
    """The worker process running a job ended before it answered: it crashed (``killed`` is
    None), or the job manager killed it on purpose because the run did not stop by itself
    (``killed`` says why: ``canceled``, ``timed out``, ``deleted``, ``superseded``,
    ``expired``, ``shutdown``). Never answered to a client; the manager records the job."""

    def __init__(self, message: str, killed: str | None = None) -> None:
        self.killed = killed
        super().__init__(message)

    def __reduce__(self) -> tuple[type, tuple[str, str | None]]:
        return type(self), (str(self), self.killed)
