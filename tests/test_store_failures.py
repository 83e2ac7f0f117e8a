"""The store's failures are visible and recoverable (issue 12, class 3): private files; no silent
fresh start on a missing or foreign store; a store deleted or made unwritable under a running
server answers 503 and /healthz says so; the job in flight is re-run, never left running."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import sqlite3
import stat
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from specs import case_study_spec
from test_service_e2e import _bound

from certify.statement.keys import generate_private_key, write_keypair
from service.main import create_app
from service.process import ServiceProcess
from service.settings import ServiceSettings
from service.store import MARKER, open_service_store, open_store
from service.store.base import StoreForeignError, StoreMissingError

TOKEN = "store-failure-token-0000000"
H = {"Authorization": f"Bearer {TOKEN}"}


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_the_data_dir_and_database_files_are_created_private(tmp_path) -> None:
    data = tmp_path / "data"
    settings = ServiceSettings(data_dir=data, api_tokens=f"admin:{TOKEN}", executor="thread")
    with TestClient(create_app(settings)) as c:
        assert c.get("/healthz").status_code == 200
        db = data / "certify.sqlite3"
        assert mode(data) == 0o700 and mode(db) == 0o600
        # -wal and -shm exist while a connection is open (the last one to close removes
        # them); SQLite gives them the database file's permissions
        with contextlib.closing(sqlite3.connect(db)) as held:
            held.execute("SELECT COUNT(*) FROM jobs").fetchall()
            c.post("/certify", json=case_study_spec(1000), headers=H)  # a write through the service
            for suffix in ("-wal", "-shm"):
                assert mode(Path(f"{db}{suffix}")) == 0o600
        assert mode(data / MARKER) == 0o600 and mode(data / "keys") == 0o700


def test_a_store_that_existed_is_never_recreated_empty(tmp_path) -> None:
    data, db = tmp_path / "data", tmp_path / "data" / "certify.sqlite3"
    data.mkdir()
    url = f"sqlite:///{db}"
    store = open_service_store(url, data)
    job, _ = store.create_job(owner="o", spec={}, body_digest="d", realizations=1,
                              idempotency_key=None, max_pending=5, retry_after=1)  # fmt: skip
    assert json.loads((data / MARKER).read_text())["url"] == url
    assert open_service_store(url, data).get_job(job.id) is not None  # reopened as it is
    db.unlink()
    for suffix in ("-wal", "-shm"):
        Path(f"{db}{suffix}").unlink(missing_ok=True)
    with pytest.raises(StoreMissingError, match=MARKER):
        open_service_store(url, data)
    assert not db.exists()  # refused, not created
    db.write_bytes(b"")  # an empty file in its place is no better
    with pytest.raises(StoreMissingError):
        open_service_store(url, data)
    (data / MARKER).unlink()  # the operator's explicit choice: start over
    assert open_service_store(url, data).counts()["queued"] == 0


def test_foreign_databases_are_refused(tmp_path) -> None:
    other = tmp_path / "app.db"
    with contextlib.closing(sqlite3.connect(other)) as db:
        db.execute("CREATE TABLE customers (id INTEGER)")
        db.commit()
    with pytest.raises(StoreForeignError, match="customers"):
        open_store(f"sqlite:///{other}")
    text = tmp_path / "notes.txt"
    text.write_text("not a database at all, just a file someone pointed the URL at\n" * 20)
    with pytest.raises(StoreForeignError, match="not a SQLite database"):
        open_store(f"sqlite:///{text}")
    assert text.read_text().startswith("not a database")  # left untouched


def test_foreign_postgres_database_is_refused(postgres) -> None:
    import psycopg

    url = postgres.create_database()
    with psycopg.connect(url, autocommit=True) as conn:
        conn.execute("CREATE TABLE invoices (id INTEGER)")
    with pytest.raises(StoreForeignError, match="invoices"):
        open_store(url)


def test_certify_serve_refuses_a_missing_store_with_a_clear_message(tmp_path) -> None:
    data = tmp_path / "data"
    data.mkdir(mode=0o700)
    (data / MARKER).write_text(json.dumps({"url": f"sqlite:///{data / 'certify.sqlite3'}"}))
    env = {k: v for k, v in os.environ.items() if not k.startswith("CERTIFY_")}
    env.update({"CERTIFY_DATA_DIR": str(data), "NO_COLOR": "1"})
    r = subprocess.run(
        [sys.executable, "-m", "certify.cli", "serve", "--no-auth", "--port", "0"],
        capture_output=True, text=True, env=env, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert "refusing to start" in r.stderr and "Restore" in r.stderr and MARKER in r.stderr
    assert not (data / "certify.sqlite3").exists()


def test_a_database_deleted_under_a_running_server_answers_503(tmp_path) -> None:
    data = tmp_path / "data"
    settings = ServiceSettings(data_dir=data, api_tokens=f"admin:{TOKEN}", executor="thread")
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        assert c.get("/jobs", headers=H).status_code == 200
        db = data / "certify.sqlite3"
        for suffix in ("", "-wal", "-shm"):
            Path(f"{db}{suffix}").unlink(missing_ok=True)
        for method, path in (("GET", "/jobs"), ("GET", "/jobs/x"), ("GET", "/healthz"),
                             ("POST", "/certify")):  # fmt: skip
            r = c.request(method, path, headers=H, json=case_study_spec(1000))
            assert r.status_code == 503, (path, r.status_code, r.text)
            assert r.headers["content-type"].startswith("application/problem+json")
            assert str(tmp_path) not in r.text
        assert c.get("/healthz").json()["checks"].keys() >= {"store_read", "store_write"}
        assert not db.exists()  # never recreated behind the operator's back


@contextlib.contextmanager
def unwritable(*paths: Path) -> Iterator[None]:
    """Make files and directories really unwritable, for root too: ``chattr +i`` as root
    (an immutable inode refuses every write, root's included), ``chmod a-w`` otherwise."""
    root = os.geteuid() == 0
    done: list[tuple[Path, int]] = []
    try:
        for p in paths:
            if root:
                subprocess.run(["chattr", "+i", str(p)], check=True, capture_output=True)
            else:
                done.append((p, mode(p)))
                os.chmod(p, mode(p) & ~0o222)
            done.append((p, -1))
        yield
    finally:
        for p, old in reversed(done):
            if old == -1 and root:
                subprocess.run(["chattr", "-i", str(p)], check=False, capture_output=True)
            elif old >= 0:
                os.chmod(p, old)


def _can_make_unwritable(tmp: Path) -> bool:
    probe = tmp / "probe"
    probe.write_text("x")
    try:
        with unwritable(probe):
            with open(probe, "a") as f:
                f.write("y")
            return False  # the write went through: this mechanism does not work here
    except (OSError, subprocess.CalledProcessError, FileNotFoundError):
        return True


@pytest.mark.slow
def test_an_unwritable_store_mid_job_ends_in_a_rerun_and_healthz_says_so(tmp_path) -> None:
    """The real server on SQLite; the database file and data directory are made unwritable for
    longer than the lease in the middle of the Monte-Carlo stage. Meanwhile /healthz is 503
    (naming the failed checks); afterwards the job is re-run (or its write retried) to the
    same numbers, never left running."""
    if (shutil.which("chattr") is None and os.geteuid() == 0) or not _can_make_unwritable(tmp_path):
        pytest.skip("no way to make a file unwritable here (chattr +i or chmod)")
    from certify.pipeline import RunOptions, certify

    key, private = tmp_path / "k.pem", generate_private_key()
    write_keypair(key, private)
    data = tmp_path / "data"
    env = {"CERTIFY_SIGNING_KEY": str(key), "CERTIFY_LEASE_S": "2", "CERTIFY_N_JOBS": "1",
           "CERTIFY_PROGRESS_INTERVAL_S": "0.05"}  # fmt: skip
    spec = case_study_spec(50_000, mc_seed=5)
    with (
        ServiceProcess(data, tokens=f"admin:{TOKEN}", env=env) as svc,
        httpx.Client(base_url=svc.url, headers=H, timeout=30) as http,
    ):
        job_id = http.post("/certify", json=spec).json()["id"]
        while (p := http.get(f"/jobs/{job_id}").json()["progress"])["stage"] != "montecarlo":
            time.sleep(0.02)
        db = data / "certify.sqlite3"
        with unwritable(db, data):
            t0, seen = time.monotonic(), []
            while time.monotonic() - t0 < 5.0:  # > 2 leases
                r = http.get("/healthz")
                seen.append(r.status_code)
                if r.status_code == 503:
                    assert r.json()["checks"].keys() >= {"store_write", "data_dir_write"}
                time.sleep(0.25)
            assert set(seen) == {503}, seen
            # reads may fail too (SQLite cannot make its -shm file in the directory): 503
            assert http.get(f"/jobs/{job_id}").status_code in (200, 503)
        deadline = time.monotonic() + 120
        while (job := http.get(f"/jobs/{job_id}").json())["status"] in ("queued", "running"):
            assert time.monotonic() < deadline, f"job still {job['status']}: {job}"
            time.sleep(0.2)
        assert http.get("/healthz").status_code == 200
        assert job["status"] == "succeeded", job
        # re-run after its lease ran out (attempt 2) or, when the run was just finishing, its
        # result write retried until the store came back (attempt 1): either way, said so
        log = svc.log()
        assert (job["attempts"] == 2 and "re-claiming a job whose lease expired" in log) or (
            job["attempts"] == 1 and "retrying the write" in log
        ), (job, log[-3000:])
        envelope = http.get(job["certificate_url"]).json()
    from certify.statement import attest

    rerun = attest.verify_envelope(envelope, [private.public_key()]).statement
    assert _bound(rerun) == _bound(certify(spec, options=RunOptions(n_jobs=1)).statement)
    assert p["total"] == 50_000
