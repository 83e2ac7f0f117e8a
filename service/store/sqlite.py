"""The SQLite backend of the store: one file in WAL mode, the embedded default (one machine).

Every method opens its own short-lived connection, so the store is safe from any thread or
process and holds no state but the path. Writes are ``BEGIN IMMEDIATE`` transactions: SQLite
admits one writer at a time, which is what makes claiming, the queue bound and idempotency
exact between processes. Several processes on one machine may share the file; several
machines may not (SQLite's locks are not reliable over network file systems): use PostgreSQL.

The file is created private (0600; SQLite gives its ``-wal`` and ``-shm`` files the database
file's permissions) in a private directory (0700 when created here): it holds every tenant's
jobs. Once open, the file is only ever opened, never created (``mode=rw``): deleted under a
running service it makes every call unavailable instead of starting an empty store.
"""

from __future__ import annotations

import contextlib
import os
import sqlite3
import stat
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from service.store.base import (
    Store,
    StoreForeignError,
    StoreMissingError,
    StoreUnavailableError,
)
from service.store.schema import Connection, Dialect
from service.store.urls import sqlite_url

SQLITE = Dialect(
    name="sqlite",
    # julianday('now') has millisecond resolution; 2440587.5 is the Julian day of 1970-01-01
    now="((julianday('now') - 2440587.5) * 86400.0)",
    greatest="MAX",
    seq="rowid",
    claim_lock="",  # BEGIN IMMEDIATE already excludes every other writer
    real="REAL",
    bigint="INTEGER",
    seq_column="",
)

# Primary result codes that mean "not now" rather than "wrong SQL" (sqlite.org/rescode.html):
# BUSY, LOCKED, NOMEM, READONLY, IOERR, CORRUPT, FULL, CANTOPEN, PROTOCOL, NOTADB.
_UNAVAILABLE = frozenset({5, 6, 7, 8, 10, 11, 13, 14, 15, 26})


def _unavailable(exc: sqlite3.Error) -> bool:
    code = getattr(exc, "sqlite_errorcode", None)
    if code is None:  # raised before a statement ran (e.g. the file cannot be opened)
        return isinstance(exc, sqlite3.OperationalError)
    return (code & 0xFF) in _UNAVAILABLE


#: Permissions of the database file (and, through SQLite, of its -wal and -shm files).
FILE_MODE = 0o600


class SqliteStore(Store):
    """The store in one SQLite file at ``path`` (created with its schema if absent, unless
    ``create=False``: then an absent or empty file is refused with StoreMissingError)."""

    dialect = SQLITE

    def __init__(
        self, path: str | Path, *, busy_timeout_s: float = 30.0, create: bool = True
    ) -> None:
        self.path = Path(path)
        self.busy_timeout_s = busy_timeout_s  # how long a write waits for another writer
        self.url = sqlite_url(self.path)
        self._uri = f"{self.path.absolute().as_uri()}?mode=rw"
        # Threads of one process queue on a lock rather than in SQLite's busy handler, whose
        # sleeps (up to 100 ms each) would make a long latency tail under concurrent writes.
        self._write_lock = threading.Lock()
        self._create_file(create)
        try:
            with self._connect() as db:
                db.execute("PRAGMA journal_mode=WAL")
        except StoreUnavailableError as e:
            if isinstance(e.__cause__, sqlite3.DatabaseError) and "not a database" in str(e):
                raise StoreForeignError(
                    f"{self.path} is not a SQLite database (so not a funnel-certify store); "
                    "point CERTIFY_DATABASE_URL elsewhere or move the file away"
                ) from None
            raise
        self._migrate(create)
        for suffix in ("", "-wal", "-shm"):  # a store made by an older version: make it private
            _make_private(Path(f"{self.path}{suffix}"))

    def _create_file(self, create: bool) -> None:
        """The database file, created empty and private if absent (and allowed)."""
        if self.path.exists():
            return
        if not create:
            raise StoreMissingError(
                f"the store {self.path} does not exist, but this service created one there "
                "before: its jobs and certificates are gone. Restore the file from a backup; "
                "to start over with an empty store on purpose, delete store.json in "
                "CERTIFY_DATA_DIR"
            )
        if not self.path.parent.exists():
            self.path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
            os.chmod(self.path.parent, 0o700)
        with contextlib.suppress(FileExistsError):
            os.close(os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, FILE_MODE))

    def _tables(self, db: Connection) -> set[str]:
        rows = db.execute("SELECT name FROM sqlite_master WHERE type='table'").fetchall()
        return {r[0] for r in rows}

    @contextmanager
    def _connect(self, durable: bool = True) -> Iterator[sqlite3.Connection]:
        """A connection; ``durable=False`` (progress, leases) skips the fsync of the commit.
        ``mode=rw``: the file is never created here (see the module docstring)."""
        try:
            db = sqlite3.connect(
                self._uri,
                uri=True,
                timeout=self.busy_timeout_s,
                isolation_level=None,
            )
        except sqlite3.Error as e:
            raise StoreUnavailableError(f"the SQLite store cannot be opened: {e}") from e
        try:
            # FULL: an answered 202 survives power loss too; NORMAL (WAL): survives a crash
            db.execute(f"PRAGMA synchronous={'FULL' if durable else 'NORMAL'}")
            db.execute(f"PRAGMA busy_timeout={int(self.busy_timeout_s * 1000)}")
            yield db
        except sqlite3.Error as e:
            if _unavailable(e):
                raise StoreUnavailableError(f"the SQLite store is unavailable: {e}") from e
            raise
        finally:
            db.close()

    @contextmanager
    def _read(self) -> Iterator[Connection]:
        with self._connect() as db:
            yield db  # type: ignore[misc]  # sqlite3.Connection has the Connection protocol

    @contextmanager
    def _write(self, *, durable: bool = True, serialize: bool = False) -> Iterator[Connection]:
        if not self._write_lock.acquire(timeout=self.busy_timeout_s):
            raise StoreUnavailableError(
                f"the SQLite store is busy: no write of this process finished within "
                f"{self.busy_timeout_s:g} s (CERTIFY_DATABASE_STATEMENT_TIMEOUT_S)"
            )
        try:
            with self._connect(durable) as db:
                db.execute("BEGIN IMMEDIATE")  # the one writer, across processes
                try:
                    yield db  # type: ignore[misc]
                except BaseException:
                    db.execute("ROLLBACK")
                    raise
                db.execute("COMMIT")
        finally:
            self._write_lock.release()

    def _schema_version(self, db: Connection) -> int:
        row = db.execute("PRAGMA user_version").fetchone()
        return int(row[0]) if row else 0

    def _set_schema_version(self, db: Connection, version: int) -> None:
        db.execute(f"PRAGMA user_version={int(version)}")

    def _adopt(self, db: Connection, version: int) -> int:
        """Builds of issue 13 made before the leases numbered their progress_detail column 2
        (a store without warnings) or 3 (with warnings): such a store (progress_detail, no
        lease columns) gains what versions 2 and 3 add here and is then at version 4."""
        if version not in (2, 3):
            return version
        columns = {row[1] for row in db.execute("PRAGMA table_info(jobs)").fetchall()}
        if "progress_detail" not in columns or "lease_owner" in columns:
            return version
        v2, v3 = self.dialect.migrations[1], self.dialect.migrations[2]
        for statement in (() if "warnings" in columns else v2) + v3:
            db.execute(statement)
        return 4


def _make_private(path: Path) -> None:
    """Remove group and other permissions of ``path`` if it exists and has any."""
    try:
        mode = stat.S_IMODE(path.stat().st_mode)
        if mode & 0o077:
            os.chmod(path, mode & 0o700)
    except OSError:
        pass
