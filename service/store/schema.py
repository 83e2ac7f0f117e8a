"""The store's schema, written once: the migrations, the version, and what a backend provides.

:data:`MIGRATIONS` are portable SQL with ``{real}``, ``{bigint}`` and ``{seq_column}`` slots that
a backend's :class:`Dialect` fills; the dialect also supplies the few SQL fragments that differ
(the database clock, the claim lock). :class:`Connection` and :class:`Cursor` are the part of a
driver's connection the store uses (``?`` placeholders on every backend).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from typing import Any, Protocol

#: Version of the schema this software writes; a store at a lower version is migrated on open,
#: one at a higher version is refused. 1: jobs and certificates; 2: warnings; 3: leases;
#: 4: progress_detail (a stage's own report: with montecarlo.stop, the running confidence
#: sequence); 5: datasets (uploaded data, per owner, addressed by content); 6: specs (the
#: spec of each certificate, by its digest, for replay) and certificates.spec_digest; 7: the
#: attempt log (runs lost to a dead worker or an expired lease), the back-off of a re-queued
#: job (not_before), the order of claims (claim_seq) and the per-owner indexes of quotas and
#: fair claims.
SCHEMA_VERSION = 7


class StoreSchemaError(RuntimeError):
    """The store was written by a newer version of this software."""


#: Tables of this software's schema (any backend); a version-0 store holding others is foreign.
OWN_TABLES = frozenset(
    {"jobs", "certificates", "datasets", "specs", "certify_schema", "sqlite_sequence"}
)


# --------------------------------------------------------------------------------------------
# What a backend provides


class Cursor(Protocol):
    rowcount: int

    def fetchone(self) -> Sequence[Any] | None: ...

    def fetchall(self) -> list[Sequence[Any]]: ...


class Connection(Protocol):
    """A connection inside one transaction; SQL uses ``?`` placeholders on every backend."""

    def execute(self, sql: str, params: Sequence[Any] = ()) -> Cursor: ...


_V1 = (
    """CREATE TABLE IF NOT EXISTS jobs (
{seq_column}    id TEXT PRIMARY KEY,
    owner TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('queued','running','succeeded','failed','canceled')),
    spec TEXT NOT NULL,
    body_digest TEXT NOT NULL,
    realizations {bigint} NOT NULL,
    idempotency_key TEXT,
    created {real} NOT NULL,
    started {real},
    finished {real},
    attempt INTEGER NOT NULL DEFAULT 0,
    stage TEXT,
    done {bigint} NOT NULL DEFAULT 0,
    total {bigint} NOT NULL DEFAULT 0,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    error TEXT,
    timings TEXT
)""",
    "CREATE UNIQUE INDEX IF NOT EXISTS jobs_idempotency "
    "ON jobs(owner, idempotency_key) WHERE idempotency_key IS NOT NULL",
    "CREATE INDEX IF NOT EXISTS jobs_status ON jobs(status, created)",
    """CREATE TABLE IF NOT EXISTS certificates (
    id TEXT PRIMARY KEY,
    job_id TEXT NOT NULL,
    owner TEXT NOT NULL,
    keyid TEXT NOT NULL,
    envelope TEXT NOT NULL,
    created {real} NOT NULL
)""",
    "CREATE INDEX IF NOT EXISTS certificates_job ON certificates(job_id)",
)
_V2 = ("ALTER TABLE jobs ADD COLUMN warnings TEXT",)
_V3 = (
    "ALTER TABLE jobs ADD COLUMN lease_owner TEXT",
    "ALTER TABLE jobs ADD COLUMN lease_expires {real}",
)
_V4 = ("ALTER TABLE jobs ADD COLUMN progress_detail TEXT",)
_V5 = (
    """CREATE TABLE IF NOT EXISTS datasets (
{seq_column}    owner TEXT NOT NULL,
    id TEXT NOT NULL,
    form TEXT NOT NULL,
    encoding TEXT NOT NULL,
    row_count {bigint} NOT NULL,
    n INTEGER NOT NULL,
    m INTEGER NOT NULL,
    size_bytes {bigint} NOT NULL,
    created {real} NOT NULL,
    data TEXT NOT NULL,
    PRIMARY KEY (owner, id)
)""",
    "CREATE INDEX IF NOT EXISTS datasets_owner_created ON datasets(owner, created)",
)
_V6 = (
    # the specs certificates were computed from, by digest (replay); shared by certificates
    """CREATE TABLE IF NOT EXISTS specs (
    digest TEXT PRIMARY KEY,
    spec TEXT NOT NULL,
    created {real} NOT NULL
)""",
    "ALTER TABLE certificates ADD COLUMN spec_digest TEXT",
    "CREATE INDEX IF NOT EXISTS certificates_spec ON certificates(spec_digest)",
)

_V7 = (
    "ALTER TABLE jobs ADD COLUMN attempt_log TEXT",  # JSON list, one entry per lost run
    "ALTER TABLE jobs ADD COLUMN not_before {real}",  # a re-queued job waits until then
    "ALTER TABLE jobs ADD COLUMN claim_seq {bigint}",  # order of claims (fair scheduling)
    "CREATE INDEX IF NOT EXISTS jobs_owner_status ON jobs(owner, status)",
    "CREATE INDEX IF NOT EXISTS jobs_owner_claim ON jobs(owner, claim_seq)",
    "CREATE INDEX IF NOT EXISTS jobs_claim ON jobs(claim_seq)",
)

#: migrations[v]: the statements from schema version v to v + 1, with a dialect's type slots.
MIGRATIONS: tuple[tuple[str, ...], ...] = (_V1, _V2, _V3, _V4, _V5, _V6, _V7)


@dataclass(frozen=True)
class Dialect:
    """The SQL fragments that differ between backends (substituted into ``{name}`` slots)."""

    name: str
    now: str  # seconds since the epoch (float), on the database server's clock
    greatest: str  # two-argument maximum
    seq: str  # insertion order, the tie-break of ``created``
    claim_lock: str  # appended to the claim's SELECT
    # the schema's column types that differ (MIGRATIONS): a float64, a 64-bit integer, and the
    # insertion-order column of jobs and datasets ("" where the database has one: SQLite's rowid)
    real: str
    bigint: str
    seq_column: str

    def sql(self, template: str) -> str:
        return template.format(
            now=self.now, greatest=self.greatest, seq=self.seq, claim_lock=self.claim_lock
        )

    @property
    def migrations(self) -> tuple[tuple[str, ...], ...]:
        """migrations[v]: statements from version v to v+1 (MIGRATIONS in this dialect)."""
        return _migrations(self.real, self.bigint, self.seq_column)


@cache
def _migrations(real: str, bigint: str, seq_column: str) -> tuple[tuple[str, ...], ...]:
    slots = {"real": real, "bigint": bigint, "seq_column": seq_column}
    return tuple(tuple(s.format(**slots) for s in step) for step in MIGRATIONS)


@cache
def render(dialect: Dialect, template: str) -> str:
    return dialect.sql(template)
