"""Who gets the next worker: per-tenant quotas, the fair claim, and the log of lost runs.

Written once in portable SQL for every backend, called by :class:`service.store.base.Store`
inside its transactions (``db``) with the backend's :class:`~service.store.schema.Dialect`.

- **Quotas** (:func:`check_quotas`, at submission, in the serialized transaction that inserts
  the job): a tenant (a job's ``owner``, the client's identity) may have at most
  ``tenant_max_queued`` jobs ``queued``, and everyone together at most ``max_pending``
  unfinished ones; the error names which limit was hit.
- **Fair claims** (:func:`claim`): runs whose lease expired are taken back first (oldest
  first: they were claimed before). Then, among the tenants with a claimable ``queued`` job and
  fewer than ``tenant_max_running`` jobs ``running``, the one served least recently (the
  latest ``claim_seq`` of its jobs, a counter every claim advances; never served first) gets its
  oldest job: round-robin across tenants, unweighted, so a tenant with a long backlog cannot
  hold back another tenant's first job. Claims are serialized, so the order is exact. A
  job re-queued after its worker died waits until its ``not_before`` (the back-off).
- **Lost runs** (:func:`requeue_lost`, :func:`log_attempt`): a run whose worker process died
  by itself puts its job back in the queue after a back-off, until ``max_attempts`` runs;
  every lost run is logged on the job (``attempt_log``).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from typing import Any, Literal

from service.errors import QueueFullError, TenantQuotaError
from service.store.schema import Connection, Dialect, render

logger = logging.getLogger("service.store")

#: Entries kept in a job's attempt log (the newest; max_attempts is at most 100).
MAX_LOG = 100
#: Longest back-off before a re-queued job may run again.
MAX_BACKOFF_S = 300.0
#: "No cap" for the running quota (0 in the settings).
_NO_CAP = 2**31 - 1

_LOAD = (
    "SELECT COUNT(*), COALESCE(SUM(CASE WHEN owner=? AND status='queued' THEN 1 ELSE 0 END), 0), "
    "COALESCE(SUM(CASE WHEN owner=? AND status='running' THEN 1 ELSE 0 END), 0), "
    "COUNT(DISTINCT owner) FROM jobs WHERE status IN ('queued','running')"
)
_EXPIRED = (
    "SELECT id, status, attempt, cancel_requested, lease_owner FROM jobs WHERE status='running' "
    "AND (lease_expires IS NULL OR lease_expires < {now}) ORDER BY created, {seq} LIMIT 1"
    "{claim_lock}"
)
_FAIR = (
    "SELECT j.id, j.status, j.attempt, j.cancel_requested, j.lease_owner FROM jobs j "
    "WHERE j.status='queued' AND (j.not_before IS NULL OR j.not_before <= {now}) "
    "AND (SELECT COUNT(*) FROM jobs r WHERE r.owner=j.owner AND r.status='running') < ? "
    "ORDER BY (SELECT COALESCE(MAX(s.claim_seq), 0) FROM jobs s WHERE s.owner=j.owner), "
    "j.created, j.{seq} LIMIT 1{claim_lock}"
)


def check_quotas(
    db: Connection, owner: str, *, max_pending: int, tenant_max_queued: int, retry_after: int
) -> None:
    """Raise TenantQuotaError if ``owner`` has ``tenant_max_queued`` jobs queued (0: no such
    limit), else QueueFullError if ``max_pending`` jobs are unfinished in all."""
    row = db.execute(_LOAD, (owner, owner)).fetchone()
    assert row is not None
    pending, queued, running, tenants = (int(v) for v in row)
    if tenant_max_queued and queued >= tenant_max_queued:
        raise TenantQuotaError(
            queued, tenant_max_queued, retry_after, running=running, tenants=tenants
        )
    if pending >= max_pending:
        raise QueueFullError(pending, max_pending, retry_after)


def claim(
    db: Connection,
    dialect: Dialect,
    *,
    replica: str,
    lease_s: float,
    max_attempts: int,
    tenant_max_running: int,
    lost_error: Mapping[str, Any] | None,
) -> str | None:
    """Claim the next job (see the module docstring) for ``replica``; its id, or None."""
    while True:
        row = db.execute(render(dialect, _EXPIRED)).fetchone()
        if row is None:
            row = db.execute(render(dialect, _FAIR), (tenant_max_running or _NO_CAP,)).fetchone()
        if row is None:
            return None
        job_id, status, attempt, cancel, previous = row
        if status == "running":
            log_attempt(db, dialect, job_id, attempt, "its lease expired", previous)
            extra = {"job_id": job_id, "attempt": attempt, "previous_owner": previous}
            if cancel or attempt >= max_attempts:
                _end_lost(db, dialect, job_id, None if cancel else lost_error)
                logger.warning(
                    "job canceled (its run was lost)" if cancel else "job failed: its runs "
                    "were lost too often", extra=extra,
                )  # fmt: skip
                continue
            logger.warning("re-claiming a job whose lease expired", extra=extra)
        db.execute(
            render(
                dialect,
                "UPDATE jobs SET status='running', attempt=attempt+1, started={now}, stage=NULL, "
                "done=0, total=0, error=NULL, progress_detail=NULL, not_before=NULL, "
                "lease_owner=?, lease_expires={now} + ?, claim_seq=? WHERE id=?",
            ),
            (replica, float(lease_s), _next_seq(db), job_id),
        )
        return str(job_id)


def _next_seq(db: Connection) -> int:
    row = db.execute("SELECT COALESCE(MAX(claim_seq), 0) FROM jobs").fetchone()
    return int(row[0] if row else 0) + 1


def _end_lost(
    db: Connection, dialect: Dialect, job_id: str, error: Mapping[str, Any] | None
) -> None:
    """A lost run's job that is not run again: ``canceled`` (no error: its cancel was
    requested) or ``failed`` with ``error`` (its runs were lost ``max_attempts`` times)."""
    status = "failed" if error is not None else "canceled"
    db.execute(
        render(dialect, "UPDATE jobs SET status=?, finished={now}, error=? WHERE id=?"),
        (status, json.dumps(dict(error)) if error is not None else None, job_id),
    )


def requeue_lost(
    db: Connection,
    dialect: Dialect,
    job_id: str,
    attempt: int,
    *,
    reason: str,
    replica: str | None,
    max_attempts: int,
    backoff_s: float,
    lost_error: Mapping[str, Any],
) -> Literal["queued", "failed", "canceled"] | None:
    """The run ``attempt`` of ``job_id`` was lost (its worker died): queue the job again, not
    before ``backoff_s × 2^(attempt-1)`` seconds (at most MAX_BACKOFF_S); ``failed`` with
    ``lost_error`` after ``max_attempts`` runs; ``canceled`` if a cancel was requested. None
    if the run no longer owns the job (fenced out)."""
    fence = " WHERE id=? AND attempt=? AND status='running'"
    if attempt >= max_attempts:
        sql = "UPDATE jobs SET status='failed', finished={now}, error=?, lease_expires=NULL"
        args: tuple[Any, ...] = (json.dumps(dict(lost_error)),)
    else:
        sql = (
            "UPDATE jobs SET status='queued', stage=NULL, done=0, total=0, progress_detail=NULL, "
            "lease_expires=NULL, not_before={now} + ?"
        )
        args = (min(MAX_BACKOFF_S, backoff_s * 2.0 ** max(0, attempt - 1)),)
    if db.execute(render(dialect, sql + fence), (*args, job_id, attempt)).rowcount != 1:
        return None
    log_attempt(db, dialect, job_id, attempt, reason, replica)
    row = db.execute("SELECT cancel_requested, status FROM jobs WHERE id=?", (job_id,)).fetchone()
    assert row is not None
    if row[0] and row[1] == "queued":  # canceled while running: not run again
        _end_lost(db, dialect, job_id, None)
        return "canceled"
    return "failed" if row[1] == "failed" else "queued"


def log_attempt(
    db: Connection, dialect: Dialect, job_id: str, attempt: int, reason: str, replica: str | None
) -> None:
    """Append a lost run to the job's attempt log (the time on the store's clock)."""
    row = db.execute(
        render(dialect, "SELECT attempt_log, {now} FROM jobs WHERE id=?"), (job_id,)
    ).fetchone()
    if row is None:
        return
    log = json.loads(row[0]) if row[0] else []
    log.append({"attempt": attempt, "reason": reason, "at": float(row[1]), "replica": replica})
    db.execute("UPDATE jobs SET attempt_log=? WHERE id=?", (json.dumps(log[-MAX_LOG:]), job_id))
