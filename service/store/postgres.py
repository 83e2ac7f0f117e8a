"""The PostgreSQL backend of the store: shared by every API replica and worker (psycopg 3).

Selected with ``CERTIFY_DATABASE_URL=postgresql://USER:PASSWORD@HOST:PORT/DB``; needs the
``postgres`` extra (``pip install 'funnel-certify[postgres]'``). Each process keeps one
connection pool (``CERTIFY_DATABASE_POOL_SIZE`` connections at most); a connection is checked
before it is handed out, so the pool recovers by itself when the server comes back after an
outage. The transactions that claim a job (fair across tenants, within their running quota)
and those that check the quotas and the Idempotency-Key take a transaction-level advisory
lock, so all of them hold across replicas; a claim also locks its row (``FOR UPDATE``).
Times (``created``, leases) come from the server's clock.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager
from functools import cache
from typing import Any

from service.store.base import Store, StoreUnavailableError
from service.store.schema import Connection, Cursor, Dialect
from service.store.urls import StoreConfigError, redact_url
from service.store.watchdog import Watchdog

try:
    import psycopg
    from psycopg_pool import ConnectionPool
except ImportError as _e:  # pragma: no cover - depends on the installed extras
    _IMPORT_ERROR: ImportError | None = _e
else:
    _IMPORT_ERROR = None

# pg_advisory_xact_lock key of the serialized transactions (ASCII "funnelce")
ADVISORY_LOCK_KEY = 0x66756E6E656C6365

POSTGRESQL = Dialect(
    name="postgresql",
    # clock_timestamp(), not now(): the time of the statement, not of the transaction's start
    now="CAST(EXTRACT(EPOCH FROM clock_timestamp()) AS DOUBLE PRECISION)",
    greatest="GREATEST",
    seq="seq",
    claim_lock=" FOR UPDATE SKIP LOCKED",
    real="DOUBLE PRECISION",
    bigint="BIGINT",
    seq_column="    seq BIGINT GENERATED ALWAYS AS IDENTITY,\n",
)


@cache
def _pg_sql(sql: str) -> str:
    return sql.replace("?", "%s")  # the store's SQL has no other '?' and no '%'


class _PgConnection:
    """The store's :class:`Connection` over a psycopg connection (``?`` → ``%s``)."""

    def __init__(self, conn: Any) -> None:
        self._conn = conn

    def execute(self, sql: str, params: Sequence[Any] = ()) -> Cursor:
        return self._conn.execute(_pg_sql(sql), tuple(params))


def _transient_errors() -> tuple[type[BaseException], ...]:
    """Errors that mean "the server cannot serve now": connection lost or refused, shutdown,
    pool exhausted, deadlock or serialization failure, read-only (fail-over), disk full."""
    e = psycopg.errors
    return (
        psycopg.OperationalError,  # includes PoolTimeout, AdminShutdown, CannotConnectNow
        e.TransactionRollback,  # deadlock, serialization failure
        e.ReadOnlySqlTransaction,
        e.InsufficientResources,
    )


class PostgresStore(Store):
    """The store in a PostgreSQL database (schema created or migrated on open)."""

    dialect = POSTGRESQL

    def __init__(
        self,
        url: str,
        *,
        pool_size: int = 10,
        timeout_s: float = 3.0,
        statement_timeout_s: float = 5.0,
        connect_timeout_s: float = 30.0,
        create: bool = True,
    ) -> None:
        if _IMPORT_ERROR is not None:
            raise StoreConfigError(
                "CERTIFY_DATABASE_URL names PostgreSQL but psycopg is not installed; "
                "pip install 'funnel-certify[postgres]'"
            ) from _IMPORT_ERROR
        self.url = url
        self._transient = _transient_errors()
        # timeout_s: how long a request waits for a connection (a new one, or a free one of
        # the pool) before it answers 503; statement_timeout_s: how long one transaction may
        # take, on the server (statement_timeout) and on the client (the watchdog, for a
        # server that hangs and so never times anything out)
        self.timeout_s, self.statement_timeout_s = timeout_s, statement_timeout_s
        self._watchdog = Watchdog()
        ms = max(1, int(statement_timeout_s * 1000))
        self._pool = ConnectionPool(
            url,
            min_size=1,
            max_size=max(1, pool_size),
            timeout=timeout_s,
            open=False,
            check=self._check,
            # after an outage the pool's reconnection back-off grows without bound (1, 2, 4 ...
            # s): giving a failing slot up after timeout_s lets the next request start afresh,
            # so the store is usable within about a second of the server's return
            reconnect_timeout=timeout_s,
            name="certify-store",
            kwargs={
                "application_name": "funnel-certify",
                "connect_timeout": max(2, round(timeout_s)),  # libpq: whole seconds, ≥ 2
                "options": f"-c statement_timeout={ms}",
            },
        )
        self._pool.open(wait=False)
        try:
            self._wait_for_server(connect_timeout_s)
            self._migrate(create)
        except BaseException:
            self._pool.close()
            raise

    def close(self) -> None:
        self._pool.close()

    def _wait_for_server(self, timeout_s: float) -> None:
        """Wait until the server answers (it may still be starting, as in a compose stack)."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                # short tries: each one lets the pool start a new connection attempt
                with self._pool.connection(
                    timeout=min(1.0, max(0.1, deadline - time.monotonic()))
                ) as c:
                    c.execute("SELECT 1")
                return
            except psycopg.OperationalError as e:  # refused, or PoolTimeout
                if time.monotonic() >= deadline:
                    raise StoreUnavailableError(
                        f"cannot reach the PostgreSQL store at {redact_url(self.url)} within "
                        f"{timeout_s:g} s ({type(e).__name__}); check CERTIFY_DATABASE_URL and "
                        "that the server runs"
                    ) from e
                time.sleep(0.2)

    def _check(self, conn: Any) -> None:
        """The pool's check of a connection before it is handed out, within ``timeout_s``."""
        with self._watchdog.deadline(conn.fileno(), self.timeout_s):
            ConnectionPool.check_connection(conn)

    @contextmanager
    def _transaction(self, durable: bool, serialize: bool) -> Iterator[Connection]:
        try:
            conn = self._pool.getconn()
            try:
                # one transaction (committed on exit, rolled back on an exception), the
                # commit included within statement_timeout_s
                with self._watchdog.deadline(conn.fileno(), self.statement_timeout_s), conn:
                    db = _PgConnection(conn)
                    if not durable:
                        db.execute("SET LOCAL synchronous_commit TO OFF")
                    if serialize:
                        db.execute("SELECT pg_advisory_xact_lock(?)", (ADVISORY_LOCK_KEY,))
                    yield db
            finally:
                self._pool.putconn(conn)
        except self._transient as e:
            raise StoreUnavailableError(
                f"the PostgreSQL store is unavailable: {type(e).__name__}: "
                f"{str(e).strip().splitlines()[0] if str(e).strip() else 'no detail'}"
            ) from e

    def _read(self) -> AbstractContextManager[Connection]:
        return self._transaction(durable=True, serialize=False)

    def _write(
        self, *, durable: bool = True, serialize: bool = False
    ) -> AbstractContextManager[Connection]:
        return self._transaction(durable=durable, serialize=serialize)

    def _tables(self, db: Connection) -> set[str]:
        rows = db.execute(
            "SELECT table_name FROM information_schema.tables WHERE table_schema = "
            "current_schema() AND table_type = 'BASE TABLE'"
        ).fetchall()
        return {r[0] for r in rows}

    def _schema_version(self, db: Connection) -> int:
        db.execute("CREATE TABLE IF NOT EXISTS certify_schema (version INTEGER NOT NULL)")
        row = db.execute("SELECT MAX(version) FROM certify_schema").fetchone()
        return int(row[0]) if row and row[0] is not None else 0

    def _set_schema_version(self, db: Connection, version: int) -> None:
        db.execute("DELETE FROM certify_schema")
        db.execute("INSERT INTO certify_schema (version) VALUES (?)", (int(version),))
