"""The store's records: a job, a certificate, a dataset as read back, and how a row becomes one.

Frozen dataclasses, the same on every backend; :mod:`service.store.base` selects the columns
(``JOB_COLUMNS``, ``DATASET_COLUMNS``) and decodes the rows with :func:`job_from_row` and
:func:`dataset_from_row`.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

Status = Literal["queued", "running", "succeeded", "failed", "canceled"]
STATUSES: tuple[Status, ...] = ("queued", "running", "succeeded", "failed", "canceled")
TERMINAL: frozenset[str] = frozenset({"succeeded", "failed", "canceled"})
StopReason = Literal["deleted", "superseded", "canceled", "expired"]


# Records


@dataclass(frozen=True)
class JobRecord:
    """One job as stored."""

    id: str
    owner: str
    status: Status
    spec: dict[str, Any]
    body_digest: str
    realizations: int
    idempotency_key: str | None
    created: float
    started: float | None
    finished: float | None
    attempt: int
    stage: str | None
    done: int
    total: int
    cancel_requested: bool
    error: dict[str, Any] | None
    timings: dict[str, float] | None
    certificate_id: str | None
    #: Convergence warnings of a succeeded run (certify.diagnostics).
    warnings: tuple[str, ...] = ()
    lease_owner: str | None = None  # the replica that runs (or last ran) the current attempt
    lease_expires: float | None = None  # seconds since the epoch, on the store's clock
    #: The stage's own report (with montecarlo.stop: the running confidence sequence), kept
    #: until replaced and cleared when a new attempt starts.
    progress_detail: dict[str, Any] | None = None
    #: The runs of this job that were lost (worker died, lease expired, released at shutdown),
    #: oldest first: ``{"attempt", "reason", "at", "replica"}`` each (``at``: epoch seconds).
    attempt_log: tuple[dict[str, Any], ...] = ()
    not_before: float | None = None  # a re-queued job is not claimed before (back-off)

    @property
    def terminal(self) -> bool:
        return self.status in TERMINAL

    @property
    def duration(self) -> float | None:
        if self.started is None or self.finished is None:
            return None
        return self.finished - self.started


@dataclass(frozen=True)
class CertificateRecord:
    id: str
    job_id: str
    owner: str
    keyid: str
    envelope: dict[str, Any]
    created: float
    #: the predicate's spec_digest (None for certificates stored before schema version 6)
    spec_digest: str | None = None


@dataclass(frozen=True)
class DatasetRecord:
    """One uploaded dataset of one owner. ``id`` is ``sha256:`` + the hex SHA-256 of its
    canonical JSON, which ``data`` holds (when it was asked for) decoded."""

    id: str
    owner: str
    form: str
    encoding: str
    rows: int
    n: int
    m: int
    bytes: int  # size of the canonical JSON
    created: float
    data: dict[str, Any] | None = None


DATASET_COLUMNS = "id, owner, form, encoding, row_count, n, m, size_bytes, created"


def dataset_from_row(row: Sequence[Any], data: str | None = None) -> DatasetRecord:
    return DatasetRecord(
        id=row[0],
        owner=row[1],
        form=row[2],
        encoding=row[3],
        rows=int(row[4]),
        n=int(row[5]),
        m=int(row[6]),
        bytes=int(row[7]),
        created=float(row[8]),
        data=json.loads(data) if data is not None else None,
    )


JOB_COLUMNS = (
    "j.id, j.owner, j.status, j.spec, j.body_digest, j.realizations, j.idempotency_key, "
    "j.created, j.started, j.finished, j.attempt, j.stage, j.done, j.total, j.cancel_requested, "
    "j.error, j.timings, (SELECT c.id FROM certificates c WHERE c.job_id = j.id LIMIT 1), "
    "j.warnings, j.lease_owner, j.lease_expires, j.progress_detail, j.attempt_log, j.not_before"
)


def job_from_row(row: Sequence[Any]) -> JobRecord:
    return JobRecord(
        id=row[0],
        owner=row[1],
        status=row[2],
        spec=json.loads(row[3]),
        body_digest=row[4],
        realizations=row[5],
        idempotency_key=row[6],
        created=row[7],
        started=row[8],
        finished=row[9],
        attempt=row[10],
        stage=row[11],
        done=row[12],
        total=row[13],
        cancel_requested=bool(row[14]),
        error=json.loads(row[15]) if row[15] else None,
        timings=json.loads(row[16]) if row[16] else None,
        certificate_id=row[17],
        warnings=tuple(json.loads(row[18])) if row[18] else (),
        lease_owner=row[19],
        lease_expires=row[20],
        progress_detail=json.loads(row[21]) if row[21] else None,
        attempt_log=tuple(json.loads(row[22])) if row[22] else (),
        not_before=row[23],
    )
