"""A hung store answers 503 within seconds, and work resumes when it comes back (issue 23 §2).

The PostgreSQL server (the session's, service.store.pglocal) is stopped with SIGSTOP, every
process of it: a hung server, not a dead one — its TCP connections stay open and the kernel
acknowledges every byte, so only client-side deadlines end a call. Before the fix ``GET /jobs``
took 54.6 s and ``/healthz`` 56 s.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from service.process import ServiceProcess

TOKEN = "store-hang-token-00000000000"
H = {"Authorization": f"Bearer {TOKEN}"}


def server_processes(datadir: Path) -> list[int]:
    """The postmaster (first line of postmaster.pid) and its children."""
    postmaster = int((datadir / "postmaster.pid").read_text().split()[0])
    children: list[int] = []
    for task in Path(f"/proc/{postmaster}/task").iterdir():
        with contextlib.suppress(OSError):
            children += [int(c) for c in (task / "children").read_text().split()]
    return [postmaster, *children]


@contextlib.contextmanager
def stopped(pids: list[int]) -> Iterator[None]:
    """SIGSTOP every process, and SIGCONT them whatever happens."""
    try:
        for pid in pids:
            os.kill(pid, signal.SIGSTOP)
        yield
    finally:
        for pid in reversed(pids):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)


def timed(method: str, url: str) -> tuple[httpx.Response, float]:
    t0 = time.monotonic()
    r = httpx.request(method, url, headers=H, timeout=30)
    return r, time.monotonic() - t0


@pytest.mark.slow
def test_a_hung_postgres_answers_503_within_seconds_and_work_resumes(tmp_path, postgres) -> None:
    env = {"CERTIFY_DATABASE_URL": postgres.create_database(), "CERTIFY_LOG_LEVEL": "warning"}
    with ServiceProcess(tmp_path / "data", tokens=f"admin:{TOKEN}", env=env) as svc:
        assert httpx.get(svc.url + "/jobs", headers=H).status_code == 200
        with stopped(server_processes(postgres.datadir)):
            jobs, jobs_s = timed("GET", svc.url + "/jobs")
            health, health_s = timed("GET", svc.url + "/healthz")
            again, again_s = timed("GET", svc.url + "/jobs")  # no connection left to hang on
        assert jobs.status_code == 503, jobs.text
        assert jobs.headers["content-type"].startswith("application/problem+json")
        assert jobs.json()["type"].endswith("/store-unavailable") and "retry-after" in jobs.headers
        assert jobs_s < 6.0, jobs_s  # CERTIFY_DATABASE_CONNECT_TIMEOUT_S 3 s, plus slack
        assert again.status_code == 503 and again_s < 6.0, (again.status_code, again_s)
        assert health.status_code == 503, health.text
        assert health.json()["type"].endswith("/unhealthy")
        assert {"store_read", "store_write"} <= set(health.json()["checks"])
        assert health_s < 2.5, health_s  # the checks' budget is 1.5 s
        deadline = time.monotonic() + 20  # back: the pool reconnects by itself
        while time.monotonic() < deadline:
            if httpx.get(svc.url + "/healthz", timeout=10).status_code == 200:
                break
            time.sleep(0.2)
        assert httpx.get(svc.url + "/healthz", timeout=10).status_code == 200
        r = httpx.get(svc.url + "/jobs", headers=H, timeout=10)
        assert r.status_code == 200 and r.json()["count"] == 0


def test_a_locked_sqlite_store_answers_503_within_the_statement_timeout(tmp_path) -> None:
    """SQLite: another process holds the write lock; a write waits at most
    CERTIFY_DATABASE_STATEMENT_TIMEOUT_S (the busy timeout; it was a fixed 30 s)."""
    import sqlite3

    from fastapi.testclient import TestClient
    from specs import case_study_spec

    from service.main import create_app
    from service.settings import ServiceSettings

    settings = ServiceSettings(
        data_dir=tmp_path,
        api_tokens=f"admin:{TOKEN}",
        executor="thread",
        database_statement_timeout_s=0.5,
    )
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        blocker = sqlite3.connect(tmp_path / "certify.sqlite3", isolation_level=None)
        blocker.execute("BEGIN IMMEDIATE")
        try:
            t0 = time.monotonic()
            r = c.post("/certify", headers=H, json=case_study_spec(1000))
            took = time.monotonic() - t0
        finally:
            blocker.execute("ROLLBACK")
            blocker.close()
        assert r.status_code == 503 and r.json()["type"].endswith("/store-unavailable"), r.text
        assert took < 3.0, took
        assert c.get("/healthz").status_code == 200  # a real write again, once released
