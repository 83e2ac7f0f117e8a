"""Issue 23, items 3 and 4, on both stores (SQLite file, real PostgreSQL server): per-tenant
quotas and round-robin claims across tenants; a run lost with its worker is queued again after
a back-off, logged on the job, and fails ``worker-lost`` only after the last attempt. Then a
real worker process SIGKILLed under a real app."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient

from service.errors import QueueFullError, TenantQuotaError
from service.jobs import lost_problem
from service.store import open_store
from service.store.base import Store


@pytest.fixture
def store(store_url: str) -> Iterator[Store]:
    s = open_store(store_url)
    yield s
    s.close()


def _create(store: Store, owner: str, *, cap: int = 100, tenant_cap: int = 0) -> str:
    job, _ = store.create_job(
        owner=owner,
        spec={"k": 1},
        body_digest="d",
        realizations=5,
        idempotency_key=None,
        max_pending=cap,
        retry_after=3,
        tenant_max_queued=tenant_cap,
    )
    return job.id


def _claim(store: Store, running_cap: int = 0, max_attempts: int = 5):
    return store.claim_next(
        owner="replica", lease_s=30.0, max_attempts=max_attempts, tenant_max_running=running_cap
    )


def round_robin(backlogs: dict[str, list[str]]) -> list[str]:
    """The reference order: tenants in order of their first job, one job each per round."""
    queues = {t: list(jobs) for t, jobs in backlogs.items()}
    out: list[str] = []
    while any(queues.values()):
        out += [queue.pop(0) for queue in queues.values() if queue]
    return out


def test_a_tenant_at_its_quota_is_refused_and_another_gets_in(store: Store) -> None:
    for _ in range(3):
        _create(store, "alice", cap=5, tenant_cap=3)
    with pytest.raises(TenantQuotaError) as err:
        _create(store, "alice", cap=5, tenant_cap=3)
    assert (err.value.quota, err.value.pending, err.value.limit) == ("tenant_queued", 3, 3)
    assert "CERTIFY_TENANT_MAX_QUEUED" in str(err.value)
    _create(store, "bob", cap=5, tenant_cap=3)  # bob's first job gets in
    _create(store, "bob", cap=5, tenant_cap=3)
    with pytest.raises(QueueFullError) as full:  # the global bound: 5 unfinished in all
        _create(store, "carol", cap=5, tenant_cap=3)
    assert not isinstance(full.value, TenantQuotaError) and full.value.quota == "queue"
    assert _claim(store).owner == "alice"  # running jobs do not count against the queued quota
    _create(store, "alice", cap=6, tenant_cap=3)


def test_claims_interleave_tenants_round_robin(store: Store) -> None:
    backlogs = {"alice": [_create(store, "alice") for _ in range(6)]}
    backlogs["bob"] = [_create(store, "bob") for _ in range(2)]
    backlogs["carol"] = [_create(store, "carol")]
    claimed = [_claim(store).id for _ in range(9)]
    assert claimed == round_robin(backlogs)
    assert _claim(store) is None
    # bob's jobs are claimed before alice's backlog drains: within the first 2 rounds
    assert max(claimed.index(j) for j in backlogs["bob"]) < 6


def test_the_running_quota_holds_a_tenants_further_jobs(store: Store) -> None:
    a = [_create(store, "alice") for _ in range(3)]
    b = _create(store, "bob")
    assert [_claim(store, running_cap=1).id for _ in range(2)] == [a[0], b]
    assert _claim(store, running_cap=1) is None  # alice is at her cap, bob has no more
    first = store.get_job(a[0])
    assert store.finish_unsuccessful(first.id, first.attempt, "failed", None)
    assert _claim(store, running_cap=1).id == a[1]


def test_a_run_lost_with_its_worker_is_requeued_after_a_backoff_then_fails(store: Store) -> None:
    job_id = _create(store, "alice")
    problem = lost_problem(2, "the worker process was killed by SIGKILL")
    kw: dict[str, Any] = dict(
        reason="killed", replica="r1", max_attempts=2, backoff_s=0.5, lost_error=problem
    )
    first = _claim(store, max_attempts=2)
    assert store.requeue_lost(job_id, 1, **kw) == "queued"
    assert store.requeue_lost(job_id, 1, **kw) is None  # fenced: no longer running
    queued = store.get_job(job_id)
    assert queued.status == "queued" and queued.not_before is not None
    assert queued.not_before - first.started == pytest.approx(0.5, abs=0.4)
    assert _claim(store, max_attempts=2) is None  # the back-off
    time.sleep(0.6)
    second = _claim(store, max_attempts=2)
    assert second.id == job_id and second.attempt == 2
    assert store.requeue_lost(job_id, 2, **kw) == "failed"
    failed = store.get_job(job_id)
    assert failed.status == "failed" and failed.error["type"].endswith("/worker-lost")
    assert "2 times" in failed.error["detail"] and "SIGKILL" in failed.error["detail"]
    assert [(a["attempt"], a["reason"]) for a in failed.attempt_log] == [
        (1, "killed"),
        (2, "killed"),
    ]
    assert failed.attempt_log[0]["at"] <= failed.attempt_log[1]["at"]


def test_lost_leases_and_releases_are_logged_too(store: Store) -> None:
    job_id = _create(store, "alice")
    job = _claim(store)
    assert store.release(job_id, job.attempt)
    job = _claim(store)
    store.expire_leases(lambda holder: True)
    job = _claim(store)
    assert job.attempt == 3
    assert [a["reason"] for a in job.attempt_log] == ["released at shutdown", "its lease expired"]


# ------------------------------------------------------------------- a real worker, SIGKILLed

TOKEN = "fair-queue-test-token-0000000"
H = {"Authorization": f"Bearer {TOKEN}"}


def _spec(seed: int) -> dict[str, Any]:
    from test_service_stop import tiny

    return tiny(seed)


def _running_pid(executor: Any, c: TestClient, job_id: str, attempt: int) -> int:
    """The pid of the worker process running ``attempt`` of the job, once it is in its stage."""
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        job = c.get(f"/jobs/{job_id}", headers=H).json()
        pid = executor.pid_of(job_id, attempt)
        if job["attempts"] == attempt and job["progress"]["stage"] == "fit" and pid:
            return int(pid)
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} did not start: {job}")


def _final(c: TestClient, job_id: str, timeout: float = 60) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = c.get(f"/jobs/{job_id}", headers=H).json()
        if job["status"] in ("succeeded", "failed", "canceled"):
            return job
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} did not finish: {job}")


@pytest.mark.slow
def test_a_sigkilled_worker_is_retried_then_fails_worker_lost(tmp_path, monkeypatch) -> None:
    from certify.statement.keys import generate_private_key, write_keypair
    from service.main import create_app
    from service.settings import ServiceSettings
    from service.workers import ProcessJobExecutor

    monkeypatch.setenv("CERTIFY_TEST_ONCE", str(tmp_path / "ran-once"))  # the workers see it
    key = tmp_path / "k.pem"
    write_keypair(key, generate_private_key())
    settings = ServiceSettings(
        data_dir=tmp_path / "data", signing_key=key, api_tokens=f"admin:{TOKEN}", workers=1,
        max_attempts=2, retry_backoff_s=0.2, progress_interval_s=0.05,
    )  # fmt: skip
    executor = ProcessJobExecutor(1)
    app = create_app(settings, executor=executor, certify_fn="_stop_tasks:stuck_or_quick")
    with TestClient(app) as c:
        # 1. killed once (the OOM killer: SIGKILL of the worker alone), re-run, succeeds
        job_id = c.post("/certify", json=_spec(5), headers=H).json()["id"]
        os.kill(_running_pid(executor, c, job_id, 1), signal.SIGKILL)
        job = _final(c, job_id)
        assert job["status"] == "succeeded" and job["attempts"] == 2, job
        assert [a["attempt"] for a in job["attempt_log"]] == [1]
        assert "SIGKILL" in job["attempt_log"][0]["reason"]
        # 2. killed on every attempt: failed worker-lost after the last one, naming the count
        job_id = c.post("/certify", json=_spec(1), headers=H).json()["id"]
        for attempt in (1, 2):
            os.kill(_running_pid(executor, c, job_id, attempt), signal.SIGKILL)
        job = _final(c, job_id)
        assert job["status"] == "failed" and job["error"]["type"].endswith("/worker-lost"), job
        assert "2 times" in job["error"]["detail"] and job["attempts"] == 2
        assert [a["attempt"] for a in job["attempt_log"]] == [1, 2]


def test_retry_after_fits_the_limit_that_was_hit(tmp_path) -> None:
    """The global queue: median job time × jobs ahead per worker (the issue's 551 s); a
    tenant's quota: until one of its jobs gets its fair share of the workers."""
    import sqlite3
    from types import SimpleNamespace

    from service.routes.certify import retry_after
    from service.settings import ServiceSettings

    store = open_store(f"sqlite:///{tmp_path / 's.db'}")
    for _ in range(3):
        _create(store, "alice")
        job = _claim(store)
        store.finish_unsuccessful(job.id, job.attempt, "failed", None)
        with sqlite3.connect(tmp_path / "s.db") as db:  # succeeded in 40 s
            db.execute("UPDATE jobs SET status='succeeded', finished=started+40 WHERE id=?",
                       (job.id,))  # fmt: skip
    settings = ServiceSettings(no_auth=True, workers=4, data_dir=tmp_path)
    state: Any = SimpleNamespace(settings=settings, store=store)
    assert retry_after(state, QueueFullError(58, 58, 0)) == 40 * (58 - 4 + 1) / 4 == 550
    assert retry_after(state, TenantQuotaError(32, 32, 0, tenants=2)) == 40 / (4 / 2)
    assert retry_after(state, TenantQuotaError(32, 32, 0, tenants=8)) == 40 / (4 / 8)
    capped: Any = SimpleNamespace(
        settings=settings.model_copy(update={"tenant_max_running": 1}), store=store
    )
    assert retry_after(capped, TenantQuotaError(32, 32, 0, tenants=2)) == 40 / 1
    store.close()
