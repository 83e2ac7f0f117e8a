"""The job and certificate store: one interface, written once in portable SQL, two backends.

The factory :func:`service.store.open_store` gives a ``SqliteStore`` (``sqlite:///PATH``,
the embedded default: one file in WAL mode, one machine) or a ``PostgresStore``
(``postgresql://...``: shared by any number of API replicas and workers). Everything that
decides what happens to a job — idempotency, the queue bound, claiming, leases, attempt
fencing, cancel — is in this module and :mod:`service.store.queue` (quotas, the fair claim,
lost runs); the schema is :mod:`service.store.schema` (written once),
the records :mod:`service.store.records`, the URLs :mod:`service.store.urls`. A backend
(``service.store.sqlite``, ``service.store.postgres``, which import these modules and nothing
of each other) supplies connections, transactions and a :class:`Dialect` (a few SQL
fragments and the column types the migrations leave open). This module imports no backend.

Guarantees, on both backends:

- A job row is committed before ``202`` is answered, so an accepted job is never lost.
- **Claiming is exclusive and fair.** :meth:`Store.claim_next` runs in a serialized write
  transaction (``BEGIN IMMEDIATE`` on SQLite, the advisory lock and ``SELECT ... FOR UPDATE``
  on PostgreSQL), takes tenants round-robin within their running quota, and starts a new
  *attempt*.
- **Fencing.** A run writes progress and results only while its attempt is the job's current
  one and the job is ``running``, so a run orphaned by a crash never overwrites the re-run.
- **Leases.** A running job carries a lease (``lease_expires``, on the database's clock, so
  replicas need not agree on the time) that the replica running it renews. A lease that
  expired — its replica died, hung, or could not reach the store — can no longer be renewed,
  tells its run to stop (:meth:`Store.should_stop` answers ``"expired"``), and makes the job
  claimable again by any replica, which re-runs it under the next attempt number. After
  ``max_attempts`` lost runs a job fails instead of being re-run for ever. A run whose worker
  process died (:meth:`Store.requeue_lost`) is re-queued after a back-off, under the same bound;
  every lost run is logged on the job (``attempt_log``).
- Idempotency keys, the tenant's queued quota and the queue bound are checked and the job
  inserted in one serialized transaction (``BEGIN IMMEDIATE``; on PostgreSQL a
  transaction-level advisory lock), so they hold across replicas too.
- A driver error that means "the store cannot be used right now" (connection refused, server
  shut down, database locked or read-only, disk full or I/O error, the SQLite file deleted) is
  raised as :class:`StoreUnavailableError` (HTTP 503); anything else is a bug and propagates as
  is. :meth:`Store.probe` makes a real (tiny) write, for health checks.
- **No silent fresh start.** A store that is empty where one was expected (``create=False``;
  the service passes it when its data directory records that it created one, see
  :func:`open_service_store`) is refused with :class:`StoreMissingError`; a database holding
  tables of something else, or a file that is no SQLite database, with
  :class:`StoreForeignError`. A running store is never re-created: a deleted SQLite file makes
  every call unavailable (503) until it is restored.
"""

from __future__ import annotations

import json
import logging
import uuid
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from contextlib import AbstractContextManager
from typing import Any, Literal

from service.errors import DatasetQuotaError, IdempotencyConflictError, ServiceError
from service.errors import StoreUnavailableError as StoreUnavailableError  # re-exported
from service.store import queue
from service.store.records import (
    DATASET_COLUMNS,
    JOB_COLUMNS,
    STATUSES,
    CertificateRecord,
    DatasetRecord,
    JobRecord,
    StopReason,
    dataset_from_row,
    job_from_row,
)
from service.store.schema import OWN_TABLES, SCHEMA_VERSION, Connection, Dialect, render
from service.store.schema import StoreSchemaError as StoreSchemaError  # re-exported
from service.store.urls import MARKER, redact_url
from service.store.urls import StoreConfigError as StoreConfigError  # re-exported
from service.store.urls import sqlite_url as sqlite_url  # re-exported
from service.store.urls import store_kind as store_kind  # re-exported

logger = logging.getLogger("service.store")


class StoreRefusedError(ServiceError, RuntimeError):
    """The store is in a state the service refuses to start on; the message names the fix."""


class StoreMissingError(StoreRefusedError):
    """The store is missing or empty, but jobs were expected in it (it existed before)."""


class StoreForeignError(StoreRefusedError):
    """The database (or file) is not a funnel-certify store: it holds something else."""


class Store(ABC):
    """Jobs and certificates (see the module's docstring for what is guaranteed)."""

    dialect: Dialect
    url: str  # what a worker process passes to :func:`open_store` (may carry a password)

    # -- provided by a backend ------------------------------------------------------------

    @abstractmethod
    def _read(self) -> AbstractContextManager[Connection]:
        """A connection for reads (one short transaction)."""

    @abstractmethod
    def _write(
        self, *, durable: bool = True, serialize: bool = False
    ) -> AbstractContextManager[Connection]:
        """A write transaction, committed on exit and rolled back on an exception.
        ``durable=False``: the commit may skip the flush to disk (progress, lease renewals).
        ``serialize=True``: at most one such transaction at a time across every replica."""

    @abstractmethod
    def _schema_version(self, db: Connection) -> int: ...

    @abstractmethod
    def _set_schema_version(self, db: Connection, version: int) -> None: ...

    def _tables(self, db: Connection) -> set[str]:
        """Names of the tables the database holds (to tell a foreign database from ours)."""
        return set()

    def _adopt(self, db: Connection, version: int) -> int:
        """The version of this schema that a store recorded as ``version`` has (a backend
        that once numbered its schema differently brings such a store in line here)."""
        return version

    def close(self) -> None:  # noqa: B027 - optional for a backend
        """Release connections (a no-op where there are none to keep)."""

    @property
    def display_url(self) -> str:
        """The URL without its password, for logs and messages."""
        return redact_url(self.url)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.display_url!r})"

    # -- helpers --------------------------------------------------------------------------

    def _q(self, template: str) -> str:
        return render(self.dialect, template)

    def _select_job(self, db: Connection, job_id: str) -> JobRecord | None:
        row = db.execute(
            self._q(f"SELECT {JOB_COLUMNS} FROM jobs j WHERE j.id=?"), (job_id,)
        ).fetchone()
        return job_from_row(row) if row else None

    def _migrate(self, create: bool = True) -> None:
        """Bring the schema to SCHEMA_VERSION (one transaction; concurrent openers wait).
        An empty store is created only with ``create``; a foreign one is refused."""
        with self._write(serialize=True) as db:
            stored = self._schema_version(db)
            if stored == 0:
                self._refuse_unexpected(db, create)
            version = self._adopt(db, stored)
            if version > SCHEMA_VERSION:
                raise StoreSchemaError(
                    f"the store {self.display_url} has schema version {version}, newer than this "
                    f"software's ({SCHEMA_VERSION}); upgrade funnel-certify"
                )
            for step in self.dialect.migrations[version:SCHEMA_VERSION]:
                for statement in step:
                    db.execute(statement)
            if stored != SCHEMA_VERSION:
                self._set_schema_version(db, SCHEMA_VERSION)
                logger.info(
                    "store schema migrated",
                    extra={"from_version": stored, "to_version": SCHEMA_VERSION},
                )

    def _refuse_unexpected(self, db: Connection, create: bool) -> None:
        """A store without a schema version: ours before versioning, empty, or foreign."""
        tables = self._tables(db)
        foreign = sorted(tables - OWN_TABLES)
        if foreign:
            shown = ", ".join(foreign[:5]) + (" ..." if len(foreign) > 5 else "")
            raise StoreForeignError(
                f"{self.display_url} is not a funnel-certify store: it holds other tables "
                f"({shown}); point CERTIFY_DATABASE_URL at the service's own database"
            )
        if not create and not (tables & {"jobs", "certificates"}):
            raise StoreMissingError(
                f"the store {self.display_url} is empty, but this service created one there "
                "before: its jobs and certificates are gone. Restore the database from a "
                "backup (or point CERTIFY_DATABASE_URL at it); to start over with an empty "
                f"store on purpose, delete {MARKER} in CERTIFY_DATA_DIR"
            )

    def probe(self) -> None:
        """A real write, committed: raises StoreUnavailableError where the store can be read
        but not written (read-only file or database, disk full, I/O error)."""
        with self._write(durable=False) as db:
            self._set_schema_version(db, self._schema_version(db))

    # -- create, read ---------------------------------------------------------------------

    def create_job(
        self,
        *,
        owner: str,
        spec: Mapping[str, Any],
        body_digest: str,
        realizations: int,
        idempotency_key: str | None,
        max_pending: int,
        retry_after: int,
        tenant_max_queued: int = 0,
    ) -> tuple[JobRecord, bool]:
        """Insert a queued job; ``(job, True)``. An Idempotency-Key already used by ``owner``
        with the same body returns ``(that job, False)``; with another body it raises
        IdempotencyConflictError. With ``tenant_max_queued`` jobs of ``owner`` queued it raises
        TenantQuotaError, with ``max_pending`` unfinished jobs in all QueueFullError.
        """
        with self._write(serialize=True) as db:
            if idempotency_key is not None:
                row = db.execute(
                    self._q(
                        f"SELECT {JOB_COLUMNS} FROM jobs j WHERE j.owner=? AND j.idempotency_key=?"
                    ),
                    (owner, idempotency_key),
                ).fetchone()
                if row is not None:
                    job = job_from_row(row)
                    if job.body_digest != body_digest:
                        raise IdempotencyConflictError(
                            "this Idempotency-Key was used with a different body; use a new key "
                            "for a new spec"
                        )
                    return job, False
            queue.check_quotas(
                db,
                owner,
                max_pending=max_pending,
                tenant_max_queued=tenant_max_queued,
                retry_after=retry_after,
            )
            job_id = str(uuid.uuid4())
            db.execute(
                self._q(
                    "INSERT INTO jobs (id, owner, status, spec, body_digest, realizations, "
                    "idempotency_key, created) VALUES (?, ?, 'queued', ?, ?, ?, ?, {now})"
                ),
                (
                    job_id,
                    owner,
                    json.dumps(spec, separators=(",", ":")),
                    body_digest,
                    realizations,
                    idempotency_key,
                ),
            )
            inserted = self._select_job(db, job_id)
        assert inserted is not None
        return inserted, True

    def get_job(self, job_id: str) -> JobRecord | None:
        with self._read() as db:
            return self._select_job(db, job_id)

    def list_jobs(
        self, owner: str | None = None, status: str | None = None, limit: int = 100, offset: int = 0
    ) -> list[JobRecord]:
        where, args = [], []
        if owner is not None:
            where.append("j.owner=?")
            args.append(owner)
        if status is not None:
            where.append("j.status=?")
            args.append(status)
        clause = f"WHERE {' AND '.join(where)}" if where else ""
        with self._read() as db:
            rows = db.execute(
                self._q(
                    f"SELECT {JOB_COLUMNS} FROM jobs j {clause} ORDER BY j.created, j.{{seq}} "
                    "LIMIT ? OFFSET ?"
                ),
                (*args, limit, offset),
            ).fetchall()
        return [job_from_row(r) for r in rows]

    def counts(self) -> dict[str, int]:
        """Number of jobs in each status (every status present, 0 if none)."""
        with self._read() as db:
            rows = db.execute("SELECT status, COUNT(*) FROM jobs GROUP BY status").fetchall()
        out: dict[str, int] = dict.fromkeys(STATUSES, 0)
        out.update({s: c for s, c in rows})
        return out

    def recent_durations(self, limit: int = 20) -> list[float]:
        with self._read() as db:
            rows = db.execute(
                "SELECT finished - started FROM jobs WHERE status='succeeded' AND started IS NOT "
                "NULL ORDER BY finished DESC LIMIT ?",
                (limit,),
            ).fetchall()
        return [r[0] for r in rows]

    # -- scheduling -----------------------------------------------------------------------

    def claim_next(
        self,
        *,
        owner: str,
        lease_s: float,
        max_attempts: int,
        lost_error: Mapping[str, Any] | None = None,
        tenant_max_running: int = 0,
    ) -> JobRecord | None:
        """The next claimable job, now ``running`` under a new attempt with a lease of
        ``lease_s`` seconds held by ``owner`` (the replica); None if there is none.

        Claimable: ``running`` with an expired lease (first), or ``queued`` past its back-off,
        of a tenant with fewer than ``tenant_max_running`` jobs running (0: no cap), tenants
        served round-robin (:mod:`service.store.queue`). An expired job whose cancel was
        requested becomes ``canceled``; one that already had ``max_attempts`` runs becomes
        ``failed`` with ``lost_error``; neither is handed out. Serialized across replicas, so
        the running cap is exact.
        """
        with self._write(serialize=True) as db:
            job_id = queue.claim(
                db,
                self.dialect,
                replica=owner,
                lease_s=lease_s,
                max_attempts=max_attempts,
                tenant_max_running=tenant_max_running,
                lost_error=lost_error,
            )
            return None if job_id is None else self._select_job(db, job_id)

    def requeue_lost(
        self,
        job_id: str,
        attempt: int,
        *,
        reason: str,
        replica: str | None,
        max_attempts: int,
        backoff_s: float,
        lost_error: Mapping[str, Any],
    ) -> Literal["queued", "failed", "canceled"] | None:
        """The run ``attempt`` died with its worker: the job is queued again after a back-off,
        or fails with ``lost_error`` after ``max_attempts`` runs (see
        :func:`service.store.queue.requeue_lost`); the lost run is logged on the job."""
        with self._write() as db:
            return queue.requeue_lost(
                db,
                self.dialect,
                job_id,
                attempt,
                reason=reason,
                replica=replica,
                max_attempts=max_attempts,
                backoff_s=backoff_s,
                lost_error=lost_error,
            )

    def renew_lease(self, job_id: str, attempt: int, lease_s: float) -> bool:
        """Extend the lease of run ``attempt`` to ``lease_s`` seconds from now; False if that
        run no longer owns the job or its lease has already expired (it must stop)."""
        with self._write(durable=False) as db:
            cur = db.execute(
                self._q(
                    "UPDATE jobs SET lease_expires={now} + ? WHERE id=? AND attempt=? AND "
                    "status='running' AND lease_expires >= {now}"
                ),
                (float(lease_s), job_id, attempt),
            )
            return cur.rowcount == 1

    def release(self, job_id: str, attempt: int) -> bool:
        """Give a job back after its run was stopped on purpose (shutdown): queued again at
        once (canceled if a cancel was requested), without waiting for the lease to expire."""
        with self._write() as db:
            cur = db.execute(
                self._q(
                    "UPDATE jobs SET status=CASE WHEN cancel_requested=1 THEN 'canceled' ELSE "
                    "'queued' END, finished=CASE WHEN cancel_requested=1 THEN {now} ELSE NULL "
                    "END, stage=NULL, done=0, total=0, progress_detail=NULL, lease_expires=NULL "
                    "WHERE id=? AND attempt=? AND status='running'"
                ),
                (job_id, attempt),
            )
            if cur.rowcount == 1:
                queue.log_attempt(db, self.dialect, job_id, attempt, "released at shutdown", None)
            return cur.rowcount == 1

    def expire_leases(self, is_dead: Callable[[str], bool]) -> list[str]:
        """End now the leases held by owners that ``is_dead`` knows to be gone (e.g. this
        replica's previous process, after a crash), so their jobs are re-claimed at once
        instead of when the lease runs out. Returns the job ids."""
        with self._read() as db:
            rows = db.execute(
                "SELECT id, attempt, lease_owner FROM jobs WHERE status='running' AND "
                "lease_owner IS NOT NULL"
            ).fetchall()
        dead = [(job_id, attempt) for job_id, attempt, owner in rows if is_dead(owner)]
        expired = []
        for job_id, attempt in dead:
            with self._write() as db:
                cur = db.execute(
                    self._q(
                        "UPDATE jobs SET lease_expires={now} - 1 WHERE id=? AND attempt=? AND "
                        "status='running'"
                    ),
                    (job_id, attempt),
                )
                if cur.rowcount == 1:
                    expired.append(job_id)
        return expired

    # -- worker side ----------------------------------------------------------------------

    def set_progress(
        self,
        job_id: str,
        attempt: int,
        stage: str,
        done: int,
        total: int,
        detail: Mapping[str, Any] | None = None,
    ) -> bool:
        """Record progress, and ``detail`` (the stage's own report) if given: without one the
        last detail is kept. False if this attempt no longer owns the job."""
        with self._write(durable=False) as db:
            if detail is None:
                cur = db.execute(
                    "UPDATE jobs SET stage=?, done=?, total=? WHERE id=? AND attempt=? AND "
                    "status='running'",
                    (stage, done, total, job_id, attempt),
                )
            else:
                cur = db.execute(
                    "UPDATE jobs SET stage=?, done=?, total=?, progress_detail=? WHERE id=? AND "
                    "attempt=? AND status='running'",
                    (stage, done, total, json.dumps(dict(detail)), job_id, attempt),
                )
            return cur.rowcount == 1

    def should_stop(self, job_id: str, attempt: int) -> StopReason | None:
        """Why the run ``attempt`` must stop, or None: ``deleted``; ``superseded`` (another
        attempt owns the job, or it is no longer running); ``canceled``; ``expired`` (its lease
        ran out: the job will be re-run)."""
        with self._read() as db:
            row = db.execute(
                self._q(
                    "SELECT status, attempt, cancel_requested, CASE WHEN lease_expires < {now} "
                    "THEN 1 ELSE 0 END FROM jobs WHERE id=?"
                ),
                (job_id,),
            ).fetchone()
        if row is None:
            return "deleted"
        status, current, cancel, expired = row
        if current != attempt or status != "running":
            return "superseded"
        if cancel:
            return "canceled"
        return "expired" if expired else None

    def finish_succeeded(
        self,
        job_id: str,
        attempt: int,
        *,
        envelope: Mapping[str, Any],
        keyid: str,
        timings: Mapping[str, float],
        warnings: Sequence[str] = (),
        canceled_error: Mapping[str, Any] | None = None,
        spec_digest: str | None = None,
    ) -> Literal["succeeded", "canceled"] | None:
        """Store the certificate and mark the job succeeded, atomically; None if fenced out.
        With ``spec_digest`` (the certificate's) the job's spec is kept under that digest
        too (``specs``, once per digest), so the certificate can be replayed.

        A cancel requested while the run was going wins even now (its request was answered
        202): the job becomes ``canceled`` with ``canceled_error``, no certificate is kept,
        and the answer is ``"canceled"``."""
        with self._write() as db:
            cur = db.execute(
                self._q(
                    "UPDATE jobs SET status='canceled', finished={now}, timings=?, error=? WHERE "
                    "id=? AND attempt=? AND status='running' AND cancel_requested=1"
                ),
                (
                    json.dumps(dict(timings)),
                    json.dumps(dict(canceled_error)) if canceled_error else None,
                    job_id,
                    attempt,
                ),
            )
            if cur.rowcount == 1:
                return "canceled"
            cur = db.execute(
                self._q(
                    "UPDATE jobs SET status='succeeded', finished={now}, timings=?, warnings=?, "
                    "stage='done', done={greatest}(total, 1), total={greatest}(total, 1) WHERE "
                    "id=? AND attempt=? AND status='running'"
                ),
                (json.dumps(dict(timings)), json.dumps(list(warnings)), job_id, attempt),
            )
            if cur.rowcount != 1:
                return None
            row = db.execute("SELECT owner FROM jobs WHERE id=?", (job_id,)).fetchone()
            assert row is not None
            db.execute("DELETE FROM certificates WHERE job_id=?", (job_id,))
            db.execute(
                self._q(
                    "INSERT INTO certificates (id, job_id, owner, keyid, envelope, created, "
                    "spec_digest) VALUES (?, ?, ?, ?, ?, {now}, ?)"
                ),
                (job_id, job_id, row[0], keyid, json.dumps(dict(envelope)), spec_digest),
            )
            if spec_digest is not None:
                db.execute(
                    self._q(
                        "INSERT INTO specs (digest, spec, created) SELECT ?, spec, {now} FROM "
                        "jobs WHERE id=? ON CONFLICT (digest) DO NOTHING"
                    ),
                    (spec_digest, job_id),
                )
        return "succeeded"

    def finish_unsuccessful(
        self,
        job_id: str,
        attempt: int,
        status: Literal["failed", "canceled"],
        error: Mapping[str, Any] | None,
    ) -> bool:
        with self._write() as db:
            cur = db.execute(
                self._q(
                    "UPDATE jobs SET status=?, finished={now}, error=? WHERE id=? AND attempt=? "
                    "AND status='running'"
                ),
                (status, json.dumps(dict(error)) if error else None, job_id, attempt),
            )
            return cur.rowcount == 1

    # -- cancel, delete -------------------------------------------------------------------

    def request_cancel(self, job_id: str) -> JobRecord | None:
        """Queued → canceled at once; running → cancel flag (the run stops at its next check,
        on whichever replica it runs). Finished jobs are left as they are. None if no job."""
        with self._write() as db:
            db.execute(
                self._q("UPDATE jobs SET status='canceled', finished={now} WHERE id=? AND "
                        "status='queued'"),
                (job_id,),
            )  # fmt: skip
            db.execute(
                "UPDATE jobs SET cancel_requested=1 WHERE id=? AND status='running'", (job_id,)
            )
            return self._select_job(db, job_id)

    def delete_job(self, job_id: str) -> bool:
        """Delete a job and its certificate (a running worker notices and stops), and the
        certificate's spec when no other certificate has it."""
        with self._write() as db:
            self._delete_certificates(db, "job_id", job_id)
            cur = db.execute("DELETE FROM jobs WHERE id=?", (job_id,))
            return cur.rowcount == 1

    def get_certificate(self, cert_id: str) -> CertificateRecord | None:
        with self._read() as db:
            row = db.execute(
                "SELECT id, job_id, owner, keyid, envelope, created, spec_digest FROM "
                "certificates WHERE id=?",
                (cert_id,),
            ).fetchone()
        if row is None:
            return None
        return CertificateRecord(row[0], row[1], row[2], row[3], json.loads(row[4]), row[5], row[6])

    def delete_certificate(self, cert_id: str) -> bool:
        """Delete a certificate, and its spec when no other certificate has it."""
        with self._write() as db:
            return self._delete_certificates(db, "id", cert_id) > 0

    def _delete_certificates(self, db: Connection, column: str, value: str) -> int:
        digests = [
            r[0]
            for r in db.execute(
                f"SELECT spec_digest FROM certificates WHERE {column}=?", (value,)
            ).fetchall()
            if r[0] is not None
        ]
        cur = db.execute(f"DELETE FROM certificates WHERE {column}=?", (value,))
        for digest in digests:
            db.execute(
                "DELETE FROM specs WHERE digest=? AND NOT EXISTS (SELECT 1 FROM certificates "
                "WHERE spec_digest=?)",
                (digest, digest),
            )
        return cur.rowcount

    def get_spec(self, digest: str) -> dict[str, Any] | None:
        """The spec kept under ``digest`` (a certificate's spec_digest), or None. Access is
        the caller's business: it is reached through a certificate the caller may read."""
        with self._read() as db:
            row = db.execute("SELECT spec FROM specs WHERE digest=?", (digest,)).fetchone()
        return None if row is None else json.loads(row[0])

    # -- datasets -------------------------------------------------------------------------

    def create_dataset(
        self,
        *,
        owner: str,
        dataset_id: str,
        form: str,
        encoding: str,
        rows: int,
        n: int,
        m: int,
        canonical: bytes,
        max_datasets: int,
    ) -> tuple[DatasetRecord, bool]:
        """Store ``canonical`` (the data's RFC 8785 JSON) as ``owner``'s dataset ``dataset_id``;
        ``(dataset, True)``. The same id again is ``(the stored one, False)``: content-addressed,
        an upload is idempotent. A new one beyond ``max_datasets`` of this owner raises
        DatasetQuotaError."""
        with self._write(serialize=True) as db:
            found = self._select_dataset(db, owner, dataset_id)
            if found is not None:
                return found, False
            row = db.execute("SELECT COUNT(*) FROM datasets WHERE owner=?", (owner,)).fetchone()
            assert row is not None
            if row[0] >= max_datasets:
                raise DatasetQuotaError(row[0], max_datasets)
            db.execute(
                self._q(
                    f"INSERT INTO datasets ({DATASET_COLUMNS}, data) "
                    "VALUES (?, ?, ?, ?, ?, ?, ?, ?, {now}, ?)"
                ),
                (
                    dataset_id,
                    owner,
                    form,
                    encoding,
                    rows,
                    n,
                    m,
                    len(canonical),
                    canonical.decode("utf-8"),
                ),
            )
            inserted = self._select_dataset(db, owner, dataset_id)
        assert inserted is not None
        return inserted, True

    def _select_dataset(
        self, db: Connection, owner: str, dataset_id: str, with_data: bool = False
    ) -> DatasetRecord | None:
        data = ", data" if with_data else ""
        row = db.execute(
            f"SELECT {DATASET_COLUMNS}{data} FROM datasets WHERE owner=? AND id=?",
            (owner, dataset_id),
        ).fetchone()
        if row is None:
            return None
        return dataset_from_row(row, row[9] if with_data else None)

    def get_dataset(
        self, owner: str, dataset_id: str, *, with_data: bool = False
    ) -> DatasetRecord | None:
        """``owner``'s dataset ``dataset_id`` (with its data if asked), or None: datasets are
        per owner; another owner's is not found."""
        with self._read() as db:
            return self._select_dataset(db, owner, dataset_id, with_data)

    def list_datasets(self, owner: str, limit: int = 100, offset: int = 0) -> list[DatasetRecord]:
        """``owner``'s datasets without their data, oldest first."""
        with self._read() as db:
            rows = db.execute(
                self._q(
                    f"SELECT {DATASET_COLUMNS} FROM datasets WHERE owner=? "
                    "ORDER BY created, {seq} LIMIT ? OFFSET ?"
                ),
                (owner, limit, offset),
            ).fetchall()
        return [dataset_from_row(r) for r in rows]

    def delete_dataset(self, owner: str, dataset_id: str) -> bool:
        """Delete ``owner``'s dataset; False if there is none. Jobs are not touched: each
        stored its spec with the data in it when it was submitted."""
        with self._write() as db:
            cur = db.execute("DELETE FROM datasets WHERE owner=? AND id=?", (owner, dataset_id))
            return cur.rowcount == 1

    def ping(self) -> bool:
        with self._read() as db:
            row = db.execute("SELECT 1").fetchone()
            return row is not None and row[0] == 1
