"""The service with the real pipeline (thread executor): a sequential job reports its running
confidence sequence and frees its worker as soon as the gate is decided (issue 13)."""

from __future__ import annotations

import time
from typing import Any

import pytest
from fastapi.testclient import TestClient
from specs import PAPER_HYPERPARAMETERS, paper_spec

from certify.bounds.stats import ConfidenceInterval
from certify.statement.keys import generate_private_key, write_keypair
from certify.statement.sequential import SequentialState
from service.jobs import JobTask, ThreadJobExecutor, _Watch
from service.main import create_app
from service.settings import ServiceSettings
from service.store import open_store

TOKEN = "submit-token-1"
HEAD = {"Authorization": f"Bearer {TOKEN}"}


def gate_spec(beta: float, gate: float, realizations: int) -> dict[str, Any]:
    return paper_spec(
        30,
        3,
        beta=beta,
        starts=1,
        gp={"hyperparameters": PAPER_HYPERPARAMETERS},
        montecarlo={
            "realizations": realizations,
            "grid": [15, 15],
            "seed": 1,
            "stop": {"min_probability": gate},
        },
    )


@pytest.fixture
def client(tmp_path):
    key = tmp_path / "signing.pem"
    write_keypair(key, generate_private_key())
    s = ServiceSettings(
        data_dir=tmp_path / "data",
        signing_key=key,
        api_tokens=f"submit:{TOKEN}",
        executor="thread",
        workers=1,
        n_jobs=1,
        progress_interval_s=0.01,
    )
    with TestClient(create_app(s, executor=ThreadJobExecutor(1))) as c:
        yield c


def wait(client: TestClient, job_id: str, timeout: float = 120.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while True:
        job = client.get(f"/jobs/{job_id}", headers=HEAD).json()
        if job["status"] in ("succeeded", "failed", "canceled"):
            return job
        assert time.monotonic() < deadline, job
        time.sleep(0.05)


def test_decided_job_frees_its_worker_and_shows_the_interval(client):
    # a cap of 10⁷ realizations would take minutes; both jobs finish in seconds on one worker
    # only because the first stops at its decision and hands the worker to the second
    first = client.post("/certify", json=gate_spec(5.0, 0.9, 10_000_000), headers=HEAD).json()
    second = client.post("/certify", json=gate_spec(2.0, 0.9, 10_000_000), headers=HEAD).json()
    a, b = wait(client, first["id"]), wait(client, second["id"])
    assert a["status"] == b["status"] == "succeeded", (a, b)
    for job, decision in ((a, "pass"), (b, "fail")):
        seq = job["progress"]["sequential"]
        assert seq["decision"] == decision and seq["drawn"] < 10_000
        env = client.get(job["certificate_url"], headers=HEAD).json()
        statement = client.post("/verify", json=env).json()["statement"]
        pb = statement["predicate"]["probabilistic_bound"]
        assert pb["decision"] == decision and pb["realizations"] == seq["drawn"]
        assert pb["interval"] == seq["interval"] and pb["successes"] == seq["successes"]


def _claimed_job(store):
    """One queued job, claimed by replica-a (the state a running job's _Watch sees)."""
    store.create_job(
        owner="x",
        spec={},
        body_digest="d",
        realizations=10,
        idempotency_key=None,
        max_pending=5,
        retry_after=1,
    )
    return store.claim_next(owner="replica-a", lease_s=60, max_attempts=5)


def test_watch_writes_the_running_interval_with_the_progress(tmp_path, store_url):
    store = open_store(store_url)
    job = _claimed_job(store)
    task = JobTask(job.id, job.attempt, store.url, str(tmp_path), None, progress_interval_s=3600.0)
    watch = _Watch(store, task, None)
    try:
        watch.progress("montecarlo", 0, 10)
        state = SequentialState(128, 120, ConfidenceInterval(0.8, 0.99), 0.8, "continue")
        watch.sequential(state)
        watch.progress("montecarlo", 128, 10_000)  # throttled (interval 1 h): nothing written
        assert store.get_job(job.id).progress_detail is None
        watch.sequential(SequentialState(256, 250, ConfidenceInterval(0.91, 0.99), 0.91, "pass"))
        watch.progress("montecarlo", 256, 10_000)  # a decision is written at once
        got = store.get_job(job.id)
        assert got.done == 256 and got.progress_detail == {
            "sequential": {
                "drawn": 256,
                "successes": 250,
                "interval": [0.91, 0.99],
                "decision": "pass",
            }
        }
        watch.progress("controller", 0, 1)  # later stages keep the last interval
        assert store.get_job(job.id).progress_detail["sequential"]["decision"] == "pass"
        assert store.claim_next(owner="replica-b", lease_s=60, max_attempts=5) is None
    finally:
        store.close()


def test_an_interval_not_written_during_an_outage_goes_with_the_next_progress(tmp_path):
    import sqlite3

    from service.store.sqlite import SqliteStore

    store = SqliteStore(tmp_path / "jobs.db", busy_timeout_s=0.2)
    job = _claimed_job(store)
    task = JobTask(job.id, job.attempt, store.url, str(tmp_path), None, progress_interval_s=0.0)
    watch = _Watch(store, task, None)
    blocker = sqlite3.connect(tmp_path / "jobs.db", isolation_level=None)
    blocker.execute("BEGIN IMMEDIATE")  # another process holds the write lock
    try:
        watch.sequential(SequentialState(256, 250, ConfidenceInterval(0.91, 0.99), 0.91, "pass"))
        watch.progress("montecarlo", 256, 10_000)  # best effort: the run goes on
        assert store.get_job(job.id).progress_detail is None
    finally:
        blocker.execute("ROLLBACK")
        blocker.close()
    watch.progress("controller", 0, 1)
    got = store.get_job(job.id)
    assert got.stage == "controller"
    assert got.progress_detail["sequential"]["decision"] == "pass"


def test_cli_submit_min_probability_gates_through_the_service(tmp_path):
    """`certify submit --min-probability` against `certify serve` (process pool): exit 0 on a
    pass, 1 on a fail decided early; the signed certificate is written either way."""
    import json
    import os
    import subprocess
    import sys

    from service.process import ServiceProcess

    key = tmp_path / "signing.pem"
    write_keypair(key, generate_private_key())
    env = {"CERTIFY_N_JOBS": "1", "CERTIFY_SIGNING_KEY": str(key)}
    cli_env = {k: v for k, v in os.environ.items() if not k.startswith("CERTIFY_")}
    with ServiceProcess(tmp_path / "data", tokens=f"submit:{TOKEN}", env=env) as svc:
        for beta, code in ((5.0, 0), (2.0, 1)):
            spec = gate_spec(beta, 0.5, 1_000_000)
            del spec["montecarlo"]["stop"]  # set by the flag
            path = tmp_path / f"spec-{beta}.json"
            path.write_text(json.dumps(spec))
            out = tmp_path / f"out-{beta}"
            r = subprocess.run(
                [sys.executable, "-m", "certify.cli", "submit", str(path), "--server", svc.url,
                 "--token", TOKEN, "--out", str(out), "--min-probability", "0.9"],
                capture_output=True, text=True, env=cli_env, timeout=180,
            )  # fmt: skip
            assert r.returncode == code, r.stderr
            pb = json.loads((out / "statement.json").read_text())["predicate"][
                "probabilistic_bound"
            ]
            assert pb["decision"] == ("pass" if code == 0 else "fail")
            assert pb["min_probability"] == 0.9 and pb["realizations"] < 10_000
            assert (out / "certificate.dsse.json").exists()
