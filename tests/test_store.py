"""The job store on both backends (SQLite file, real PostgreSQL server): idempotency, the queue
bound, exclusive claims, attempt fencing, leases, cancel, migrations, and outages."""

from __future__ import annotations

import os
import sqlite3
import threading
import time
from collections.abc import Iterator

import pytest

from service import leases
from service.problems import DatasetQuotaError, IdempotencyConflictError, QueueFullError
from service.store import open_store
from service.store.base import (
    SCHEMA_VERSION,
    Store,
    StoreConfigError,
    StoreSchemaError,
    StoreUnavailableError,
    redact_url,
    store_kind,
)

LOST = {"title": "lost", "detail": "lost too often"}


@pytest.fixture
def store(store_url: str) -> Iterator[Store]:
    s = open_store(store_url)
    yield s
    s.close()


def _create(store: Store, owner: str = "o", key: str | None = None, digest: str = "d", cap=10):
    return store.create_job(
        owner=owner,
        spec={"k": 1},
        body_digest=digest,
        realizations=5,
        idempotency_key=key,
        max_pending=cap,
        retry_after=3,
    )


def _claim(store: Store, owner: str = "replica-a", lease_s: float = 30.0, max_attempts: int = 5):
    return store.claim_next(
        owner=owner, lease_s=lease_s, max_attempts=max_attempts, lost_error=LOST
    )


def _expire_all(store: Store) -> list[str]:
    return store.expire_leases(lambda owner: True)


# ------------------------------------------------------------------------------ basics


def test_idempotency_is_scoped_per_owner(store: Store) -> None:
    a, created = _create(store, "alice", "k1")
    again, created2 = _create(store, "alice", "k1")
    b, created3 = _create(store, "bob", "k1")
    assert created and not created2 and created3
    assert again.id == a.id and b.id != a.id
    with pytest.raises(IdempotencyConflictError):
        _create(store, "alice", "k1", digest="other")


def test_queue_bound_counts_unfinished_jobs(store: Store) -> None:
    for _ in range(2):
        _create(store, cap=2)
    with pytest.raises(QueueFullError) as err:
        _create(store, cap=2)
    assert (err.value.pending, err.value.limit) == (2, 2)
    job = _claim(store)
    assert job is not None
    assert store.finish_unsuccessful(job.id, job.attempt, "failed", {"detail": "x"})
    _create(store, cap=2)  # a finished job frees its slot


def test_jobs_are_claimed_oldest_first_and_listed_in_order(store: Store) -> None:
    ids = [_create(store)[0].id for _ in range(4)]
    assert [j.id for j in store.list_jobs()] == ids
    assert [j.id for j in store.list_jobs(limit=2, offset=1)] == ids[1:3]
    assert [_claim(store).id for _ in range(4)] == ids
    assert _claim(store) is None
    assert store.counts() == {"queued": 0, "running": 4, "succeeded": 0, "failed": 0, "canceled": 0}


def test_times_come_from_the_store_clock(store: Store) -> None:
    before = time.time()
    job, _ = _create(store)
    claimed = _claim(store, lease_s=20)
    after = time.time()
    # the server is this machine here: its clock agrees with ours to well under a second
    assert before - 1 <= job.created <= after + 1
    assert claimed.started is not None and claimed.lease_expires is not None
    assert claimed.lease_expires - claimed.started == pytest.approx(20, abs=0.5)


# ------------------------------------------------------------------------------ fencing, leases


def test_attempts_fence_out_a_run_whose_lease_was_lost(store: Store) -> None:
    job, _ = _create(store)
    first = _claim(store, owner="replica-a")
    assert first is not None and first.id == job.id and first.attempt == 1
    assert first.lease_owner == "replica-a"
    assert _claim(store) is None  # running jobs with a live lease are not handed out twice
    assert store.set_progress(job.id, 1, "montecarlo", 3, 10)
    assert _expire_all(store) == [job.id]  # replica-a died
    assert store.should_stop(job.id, 1) == "expired"
    assert not store.renew_lease(job.id, 1, 30)  # an expired lease cannot be renewed
    second = _claim(store, owner="replica-b")
    assert second is not None and second.attempt == 2 and second.done == 0
    assert second.lease_owner == "replica-b"
    # the run of attempt 1 may still be alive: none of its writes land
    assert not store.set_progress(job.id, 1, "montecarlo", 9, 10)
    assert store.should_stop(job.id, 1) == "superseded"
    assert not store.renew_lease(job.id, 1, 30)
    assert not store.finish_succeeded(job.id, 1, envelope={"e": 1}, keyid="k", timings={})
    assert store.get_certificate(job.id) is None
    assert store.should_stop(job.id, 2) is None
    assert store.renew_lease(job.id, 2, 30)
    assert store.finish_succeeded(job.id, 2, envelope={"e": 2}, keyid="k", timings={"x": 1.0})
    cert = store.get_certificate(job.id)
    assert cert is not None and cert.envelope == {"e": 2}
    done = store.get_job(job.id)
    assert done.certificate_id == job.id and done.status == "succeeded" and done.attempt == 2
    assert not store.finish_unsuccessful(job.id, 2, "failed", None)  # finished is final


def test_a_lease_runs_out_unless_renewed(store: Store) -> None:
    kept, _ = _create(store)
    dropped, _ = _create(store)
    assert _claim(store, lease_s=1.5).id == kept.id
    assert _claim(store, lease_s=1.5).id == dropped.id
    for _ in range(4):  # 2 s in all: only the renewed lease is still held
        time.sleep(0.5)
        assert store.renew_lease(kept.id, 1, 1.5)
    assert store.should_stop(kept.id, 1) is None
    assert store.should_stop(dropped.id, 1) == "expired"
    again = _claim(store, owner="replica-b")
    assert again is not None and again.id == dropped.id and again.attempt == 2
    assert _claim(store, owner="replica-b") is None


def test_a_job_whose_runs_keep_getting_lost_fails(store: Store) -> None:
    job, _ = _create(store)
    for attempt in (1, 2, 3):
        claimed = _claim(store, max_attempts=3)
        assert claimed is not None and claimed.attempt == attempt
        _expire_all(store)
    assert _claim(store, max_attempts=3) is None  # a fourth run is refused
    failed = store.get_job(job.id)
    assert failed.status == "failed" and failed.error == LOST and failed.finished is not None


def test_release_gives_a_job_back_at_once(store: Store) -> None:
    job, _ = _create(store)
    other, _ = _create(store)
    _claim(store), _claim(store)
    assert store.release(job.id, 1)
    assert not store.release(job.id, 1)  # only a running attempt can be released
    assert store.get_job(job.id).status == "queued"
    store.request_cancel(other.id)
    assert store.release(other.id, 1)  # a cancel was requested: canceled, not re-queued
    assert store.get_job(other.id).status == "canceled"
    again = _claim(store)
    assert again.id == job.id and again.attempt == 2


def test_progress_detail_round_trips_and_is_reset_by_a_new_attempt(store: Store) -> None:
    """The stage's own report (issue 13: the running confidence sequence) is kept until
    replaced, written only by the attempt that owns the job, and cleared when a new attempt
    starts (after a lost lease or a release)."""
    job, _ = _create(store)
    _claim(store, owner="replica-a")
    seq = {"sequential": {"drawn": 128, "successes": 127, "interval": [0.9, 1.0]}}
    assert store.get_job(job.id).progress_detail is None
    assert store.set_progress(job.id, 1, "montecarlo", 128, 1000, seq)
    assert store.get_job(job.id).progress_detail == seq
    assert store.set_progress(job.id, 1, "controller", 0, 1)  # no detail: the last one is kept
    got = store.get_job(job.id)
    assert (got.stage, got.progress_detail) == ("controller", seq)
    decided = {"sequential": {"drawn": 256, "successes": 256, "decision": "pass"}}
    assert store.set_progress(job.id, 1, "montecarlo", 256, 1000, decided)
    assert store.get_job(job.id).progress_detail == decided

    _expire_all(store)  # replica-a died: the re-run starts without the old interval
    second = _claim(store, owner="replica-b")
    assert second.attempt == 2 and second.progress_detail is None
    assert store.get_job(job.id).progress_detail is None
    assert not store.set_progress(job.id, 1, "montecarlo", 384, 1000, seq)  # fenced out
    assert store.get_job(job.id).progress_detail is None
    assert store.set_progress(job.id, 2, "montecarlo", 128, 1000, seq)
    assert store.release(job.id, 2)  # shut down: queued again, its detail cleared
    queued = store.get_job(job.id)
    assert queued.status == "queued" and queued.progress_detail is None
    third = _claim(store)
    assert third.attempt == 3 and third.progress_detail is None
    assert store.set_progress(job.id, 3, "montecarlo", 256, 1000, decided)
    assert store.finish_succeeded(job.id, 3, envelope={"e": 1}, keyid="k", timings={})
    assert store.get_job(job.id).progress_detail == decided  # a finished job keeps its last


def test_only_dead_holders_lose_their_leases_early(store: Store) -> None:
    mine, _ = _create(store)
    theirs, _ = _create(store)
    _claim(store, owner="dead-replica")
    _claim(store, owner="live-replica")
    assert store.expire_leases(lambda owner: owner == "dead-replica") == [mine.id]
    assert _claim(store).id == mine.id
    assert store.should_stop(theirs.id, 1) is None


def test_cancel_of_a_queued_and_of_a_lost_running_job(store: Store) -> None:
    running, _ = _create(store)
    claimed = _claim(store)
    assert claimed is not None and claimed.id == running.id
    queued, _ = _create(store)
    assert store.request_cancel(queued.id).status == "canceled"
    r = store.request_cancel(running.id)
    assert r.status == "running" and r.cancel_requested
    assert store.should_stop(running.id, 1) == "canceled"
    # its replica died before the run noticed: the job ends canceled, it is not re-run
    _expire_all(store)
    assert _claim(store) is None
    assert store.get_job(running.id).status == "canceled"
    assert store.request_cancel("no-such-job") is None


def test_a_cancel_answered_202_wins_over_a_result_that_comes_after_it(store: Store) -> None:
    """The cancel route answers 202 once the flag is set on a running job; the run may be past
    its last poll, but its result can no longer make the job succeed: it ends canceled, with
    the given error and no certificate (issue 12)."""
    job, _ = _create(store)
    _claim(store)
    flagged = store.request_cancel(job.id)
    assert flagged is not None and flagged.status == "running" and flagged.cancel_requested
    late = {"type": "canceled", "detail": "canceled on request"}
    assert (
        store.finish_succeeded(
            job.id, 1, envelope={"e": 1}, keyid="k", timings={"x": 1.0}, canceled_error=late
        )
        == "canceled"
    )
    done = store.get_job(job.id)
    assert done is not None and done.status == "canceled" and done.error == late
    assert done.certificate_id is None and store.get_certificate(job.id) is None
    # without a cancel the same write succeeds
    other, _ = _create(store, key="k2", digest="d2")
    _claim(store)
    assert store.finish_succeeded(other.id, 1, envelope={}, keyid="k", timings={}) == "succeeded"


def test_delete_stops_a_run_and_removes_the_certificate(store: Store) -> None:
    job, _ = _create(store)
    _claim(store)
    assert store.delete_job(job.id) and not store.delete_job(job.id)
    assert store.should_stop(job.id, 1) == "deleted"
    done, _ = _create(store)
    _claim(store)
    store.finish_succeeded(done.id, 1, envelope={"e": 1}, keyid="k", timings={})
    assert store.delete_certificate(done.id) and store.get_certificate(done.id) is None


# ------------------------------------------------------------------------------ many replicas


def _concurrently(n: int, fn) -> list:
    """``fn(i)`` in ``n`` threads started together; results (or exceptions) in order."""
    out: list = [None] * n
    barrier = threading.Barrier(n)

    def run(i: int) -> None:
        barrier.wait()
        try:
            out[i] = fn(i)
        except Exception as e:
            out[i] = e

    threads = [threading.Thread(target=run, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return out


def test_each_job_is_claimed_once_by_competing_replicas(store_url: str, store: Store) -> None:
    ids = {_create(store, cap=100)[0].id for _ in range(40)}
    replicas = [open_store(store_url) for _ in range(4)]  # own connections, own locks

    def drain(i: int) -> list[str]:
        got = []
        while (job := _claim(replicas[i], owner=f"r{i}")) is not None:
            got.append(job.id)
        return got

    try:
        claimed = [j for got in _concurrently(4, drain) for j in got]
    finally:
        for r in replicas:
            r.close()
    assert sorted(claimed) == sorted(ids)  # every job exactly once


def test_queue_bound_and_idempotency_hold_across_replicas(store_url: str, store: Store) -> None:
    replicas = [open_store(store_url) for _ in range(6)]
    try:
        results = _concurrently(6, lambda i: _create(replicas[i], cap=3))
        created = [r for r in results if isinstance(r, tuple)]
        refused = [r for r in results if isinstance(r, QueueFullError)]
        assert len(created) == 3 and len(refused) == 3, results
        assert store.counts()["queued"] == 3
        for job, _ in created:
            store.request_cancel(job.id)
        # the same key sent to six replicas at once (a client retrying): one job
        results = _concurrently(6, lambda i: _create(replicas[i], owner="c", key="retry", cap=50))
        assert {job.id for job, _ in results} == {results[0][0].id}
        assert sum(created for _, created in results) == 1
    finally:
        for r in replicas:
            r.close()


# ------------------------------------------------------------------------------ schema, URLs


@pytest.mark.parametrize("version", [1, 2, 3, 4, 5])
def test_schema_is_versioned_and_migrated(store_url: str, version: int) -> None:
    """A store written by an earlier schema (1: no warnings, 2: no leases, 3: no progress
    detail, 4: no datasets, 5: no specs) is migrated on open, jobs intact; a store from a newer
    version is refused."""
    from service.store.postgres import POSTGRESQL
    from service.store.sqlite import SQLITE

    dialect = SQLITE if store_kind(store_url) == "sqlite" else POSTGRESQL
    statements = [stmt for step in dialect.migrations[:version] for stmt in step]
    insert = (
        "INSERT INTO jobs (id, owner, status, spec, body_digest, realizations, created, attempt) "
        "VALUES ('old', 'o', 'running', '{}', 'd', 5, 1.0, 1)"
    )
    if dialect is SQLITE:
        path = store_url.removeprefix("sqlite:///")
        with sqlite3.connect(path) as db:
            for stmt in statements:
                db.execute(stmt)
            db.execute(insert)
            db.execute(f"PRAGMA user_version={version}")
    else:
        import psycopg

        with psycopg.connect(store_url, autocommit=True) as db:
            for stmt in statements:
                db.execute(stmt)
            db.execute(insert)
            db.execute("CREATE TABLE certify_schema (version INTEGER NOT NULL)")
            db.execute(f"INSERT INTO certify_schema VALUES ({version})")
    store = open_store(store_url)
    try:
        old = store.get_job("old")
        assert old is not None and old.lease_expires is None and old.status == "running"
        assert old.warnings == () and old.progress_detail is None  # v2's and v4's columns
        again = _claim(store)  # a run from before leases existed is claimable at once
        assert again.id == "old" and again.attempt == 2 and again.lease_expires is not None
        assert store.set_progress("old", 2, "montecarlo", 1, 2, {"sequential": {"drawn": 128}})
        assert store.get_job("old").progress_detail == {"sequential": {"drawn": 128}}
        assert _upload(store, "o", b'{"x":[[1]]}')[1]  # v5's table
        # v6: the spec of a certificate is kept by its digest
        assert store.finish_succeeded(
            "old", 2, envelope={"e": 1}, keyid="k", timings={}, spec_digest="d" * 64
        )
        assert store.get_spec("d" * 64) == {} and store.get_certificate("old").spec_digest
    finally:
        store.close()
    if dialect is SQLITE:
        with sqlite3.connect(path) as db:
            assert db.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
            db.execute(f"PRAGMA user_version={SCHEMA_VERSION + 1}")
    else:
        with psycopg.connect(store_url, autocommit=True) as db:
            assert db.execute("SELECT version FROM certify_schema").fetchone()[0] == SCHEMA_VERSION
            db.execute(f"UPDATE certify_schema SET version={SCHEMA_VERSION + 1}")
    with pytest.raises(StoreSchemaError, match="newer than this software"):
        open_store(store_url)


@pytest.mark.parametrize(
    "version,columns",
    [
        (2, ("progress_detail",)),  # issue 13 before issue 11: its version 2
        (3, ("warnings", "progress_detail")),  # issue 13 after issue 11: its version 3
    ],
)
def test_a_store_of_issue_13s_own_numbering_is_adopted(
    tmp_path, version: int, columns: tuple[str, ...]
) -> None:
    """Builds of issue 13 made before the leases added progress_detail as their version 2 or
    3 (SQLite only): such a store opens with every column of the current schema, its jobs and
    their progress detail intact."""
    from service.store.sqlite import SQLITE

    path = tmp_path / "issue13.db"
    with sqlite3.connect(path) as db:
        for stmt in SQLITE.migrations[0]:
            db.execute(stmt)
        for column in columns:
            db.execute(f"ALTER TABLE jobs ADD COLUMN {column} TEXT")
        db.execute(
            "INSERT INTO jobs (id, owner, status, spec, body_digest, realizations, created, "
            "attempt, progress_detail) VALUES ('old', 'o', 'succeeded', '{}', 'd', 5, 1.0, 1, "
            """'{"sequential": {"decision": "pass"}}')"""
        )
        db.execute(f"PRAGMA user_version={version}")
    store = open_store(f"sqlite:///{path}")
    fresh = open_store(f"sqlite:///{tmp_path / 'fresh.db'}")
    try:
        old = store.get_job("old")
        assert old is not None and old.progress_detail == {"sequential": {"decision": "pass"}}
        assert old.warnings == () and old.lease_owner is None
        _create(store)
        assert _claim(store).lease_expires is not None  # the lease columns were added
    finally:
        store.close()
        fresh.close()

    def schema(p) -> tuple[int, set[str]]:
        with sqlite3.connect(p) as db:
            names = {r[1] for r in db.execute("PRAGMA table_info(jobs)")}
            return db.execute("PRAGMA user_version").fetchone()[0], names

    assert schema(path) == schema(tmp_path / "fresh.db")
    assert schema(path)[0] == SCHEMA_VERSION == 7


def test_a_jobs_warnings_are_kept(store: Store) -> None:
    from service.schemas import job_public

    job, _ = _create(store)
    claimed = _claim(store)
    assert claimed is not None and claimed.warnings == ()
    assert store.finish_succeeded(
        job.id, 1, envelope={"e": 1}, keyid="k", timings={}, warnings=["gp output 0: x"]
    )
    done = store.get_job(job.id)
    assert done is not None and done.warnings == ("gp output 0: x",)
    assert job_public(done)["warnings"] == ["gp output 0: x"]


def test_a_certificates_spec_is_kept_by_digest_until_its_last_certificate_goes(
    store: Store,
) -> None:
    """Replay (issue 20): finishing a job keeps its spec under the certificate's spec_digest,
    once for every certificate of the same spec; deleting the last such certificate (or its
    job) deletes the spec too, and a certificate stored without a digest keeps none."""
    digest = "a" * 64
    ids = []
    for _ in range(2):
        job, _ = _create(store)
        claimed = _claim(store)
        assert claimed is not None
        assert store.finish_succeeded(
            job.id, 1, envelope={"e": 1}, keyid="k", timings={}, spec_digest=digest
        )
        ids.append(job.id)
    cert = store.get_certificate(ids[0])
    assert cert is not None and cert.spec_digest == digest
    assert store.get_spec(digest) == store.get_job(ids[0]).spec
    assert store.delete_certificate(ids[0])
    assert store.get_spec(digest) is not None  # the other certificate still has it
    assert store.delete_job(ids[1])
    assert store.get_spec(digest) is None
    job, _ = _create(store)
    _claim(store)
    assert store.finish_succeeded(job.id, 1, envelope={"e": 1}, keyid="k", timings={})
    assert store.get_certificate(job.id).spec_digest is None


# ------------------------------------------------------------------------------ datasets


def _upload(store: Store, owner: str, canonical: bytes, cap: int = 10):
    import hashlib

    return store.create_dataset(
        owner=owner,
        dataset_id="sha256:" + hashlib.sha256(canonical).hexdigest(),
        form="x_y",
        encoding="json",
        rows=1,
        n=1,
        m=0,
        canonical=canonical,
        max_datasets=cap,
    )


def test_datasets_are_content_addressed_per_owner(store: Store) -> None:
    a, created = _upload(store, "alice", b'{"x":[[1]],"y":[[2]]}')
    again, created2 = _upload(store, "alice", b'{"x":[[1]],"y":[[2]]}')
    b, created3 = _upload(store, "bob", b'{"x":[[1]],"y":[[2]]}')
    assert created and not created2 and created3
    assert again == a and b.id == a.id and b.owner == "bob"
    assert a.bytes == 21 and a.data is None and a.created > 0
    full = store.get_dataset("alice", a.id, with_data=True)
    assert full is not None and full.data == {"x": [[1]], "y": [[2]]}
    assert store.get_dataset("carol", a.id) is None
    assert store.delete_dataset("bob", a.id) and not store.delete_dataset("bob", a.id)
    assert store.get_dataset("alice", a.id) == a  # bob's delete was bob's only


def test_datasets_are_listed_in_order_and_counted_per_owner(store: Store) -> None:
    ids = [_upload(store, "alice", f'{{"x":[[{i}]]}}'.encode(), cap=3)[0].id for i in range(3)]
    assert [d.id for d in store.list_datasets("alice")] == ids
    assert [d.id for d in store.list_datasets("alice", limit=1, offset=2)] == ids[2:]
    assert store.list_datasets("bob") == []
    with pytest.raises(DatasetQuotaError) as err:
        _upload(store, "alice", b'{"x":[[9]]}', cap=3)
    assert (err.value.count, err.value.limit) == (3, 3)
    assert not _upload(store, "alice", b'{"x":[[0]]}', cap=3)[1]  # known: no new one
    assert _upload(store, "bob", b'{"x":[[9]]}', cap=3)[1]
    assert store.delete_dataset("alice", ids[0])
    assert _upload(store, "alice", b'{"x":[[9]]}', cap=3)[1]


def test_the_dataset_quota_holds_across_replicas(store_url: str, store: Store) -> None:
    replicas = [open_store(store_url) for _ in range(4)]
    try:
        results = _concurrently(
            4, lambda i: _upload(replicas[i], "alice", f'{{"x":[[{i}]]}}'.encode(), cap=2)
        )
        assert sum(isinstance(r, DatasetQuotaError) for r in results) == 2, results
        assert len(store.list_datasets("alice")) == 2
    finally:
        for r in replicas:
            r.close()


def test_concurrent_opens_migrate_once(store_url: str) -> None:
    stores = _concurrently(4, lambda i: open_store(store_url))
    assert all(isinstance(s, Store) for s in stores), stores
    _create(stores[0])
    assert all(s.counts()["queued"] == 1 for s in stores)
    for s in stores:
        s.close()


@pytest.mark.parametrize(
    "url", ["", "sqlite:///", "sqlite://relative.db", "mysql://db/x", "postgresql://", "/a/b"]
)
def test_unknown_store_urls_are_refused(url: str) -> None:
    with pytest.raises(StoreConfigError, match="CERTIFY_DATABASE_URL must be"):
        open_store(url)


def test_passwords_never_appear_in_messages() -> None:
    assert redact_url("postgresql://u:s3cret@h:5432/db") == "postgresql://u:***@h:5432/db"
    assert redact_url("postgresql://h/db") == "postgresql://h/db"
    with pytest.raises(StoreConfigError) as err:
        store_kind("mysql://u:s3cret@h/db")
    assert "s3cret" not in str(err.value)


# ------------------------------------------------------------------------------ outages


def test_a_locked_sqlite_store_is_unavailable_not_broken(tmp_path) -> None:
    from service.store.sqlite import SqliteStore

    store = SqliteStore(tmp_path / "s.db", busy_timeout_s=0.2)
    job, _ = _create(store)
    blocker = sqlite3.connect(tmp_path / "s.db", isolation_level=None)
    blocker.execute("BEGIN IMMEDIATE")  # another process holds the write lock
    try:
        with pytest.raises(StoreUnavailableError, match="locked"):
            _claim(store)
        assert store.get_job(job.id).status == "queued"  # reads go on (WAL)
    finally:
        blocker.execute("ROLLBACK")
        blocker.close()
    assert _claim(store).id == job.id
    with pytest.raises(sqlite3.OperationalError, match="no such column"), store._read() as db:
        db.execute("SELECT no_such_column FROM jobs")  # a bug stays a bug, not an "outage"


def test_a_lease_that_expires_during_a_postgres_outage_ends_in_a_rerun() -> None:
    """The server goes away for longer than the lease: meanwhile every call is a
    StoreUnavailableError; afterwards the old run must stop and the job is re-claimed."""
    from system_deps import require_postgres

    from service.store.pglocal import LocalPostgres
    from service.store.postgres import PostgresStore

    require_postgres()
    with LocalPostgres() as pg:
        store = PostgresStore(pg.create_database(), timeout_s=2.0)
        try:
            job, _ = _create(store)
            assert _claim(store, owner="replica-a", lease_s=1.0).attempt == 1
            pg.stop_server()
            t0 = time.monotonic()
            with pytest.raises(StoreUnavailableError):
                store.renew_lease(job.id, 1, 1.0)
            assert time.monotonic() - t0 < 10  # a bounded wait, then a clear error
            time.sleep(1.0)
            pg.start_server()
            assert not store.renew_lease(job.id, 1, 1.0)  # the pool reconnected; lease gone
            assert store.should_stop(job.id, 1) == "expired"
            again = _claim(store, owner="replica-b")
            assert again.id == job.id and again.attempt == 2
            assert not store.finish_succeeded(job.id, 1, envelope={}, keyid="k", timings={})
        finally:
            store.close()


def test_replica_names_tell_a_dead_local_process_from_a_live_one() -> None:
    import subprocess
    import sys

    me = leases.ReplicaId.parse(leases.this_replica())
    assert me is not None and me.pid == os.getpid() and me.boot and me.start
    assert not leases.is_dead(str(me))

    def holder(pid: int, start: str, host: str = me.host) -> str:
        return str(leases.ReplicaId(host, me.boot, me.pidns, pid, start))

    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        started = leases.ReplicaId.parse(holder(child.pid, "?"))
        assert started is not None
        assert not leases.is_dead(holder(child.pid, leases.start_time(child.pid)))  # alive
        assert leases.is_dead(holder(child.pid, "1"))  # the pid now names a younger process
    finally:
        child.kill()
        child.wait()
    assert leases.is_dead(holder(child.pid, "1"))  # reaped: the pid does not exist
    assert not leases.is_dead(holder(child.pid, "1", host="another-host"))  # never judged
    assert not leases.is_dead("not a replica name")


def test_a_replica_that_starts_before_its_database_waits_for_it() -> None:
    """As in a compose stack: the store opens once the server is up, within the timeout."""
    from system_deps import require_postgres

    from service.store.pglocal import LocalPostgres

    require_postgres()
    with LocalPostgres() as pg:
        url = pg.create_database()
        pg.stop_server()
        threading.Timer(2.0, pg.start_server).start()
        t0 = time.monotonic()
        store = open_store(url, connect_timeout_s=30)
        try:
            assert 2.0 <= time.monotonic() - t0 < 10
            assert store.counts()["queued"] == 0
        finally:
            store.close()
        pg.stop_server()
        with pytest.raises(StoreUnavailableError, match=r"within 1 s.*CERTIFY_DATABASE_URL"):
            open_store(url, connect_timeout_s=1)
