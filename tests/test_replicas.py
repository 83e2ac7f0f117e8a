"""Several real ``certify serve`` replicas on one real PostgreSQL store.

Each replica has its own data directory; they share the store and the signing key, nothing
else. Shown: jobs spread over the replicas; a replica SIGKILLed mid-job loses nothing — its
job's lease runs out and the other replica re-runs it to the result an uninterrupted run
gives; cancel, idempotency keys, tenants and the queue bound hold across replicas; a store
outage longer than the lease ends in a re-run, with /healthz unhealthy meanwhile.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
import pytest
from specs import case_study_spec
from test_service_e2e import _bound

from certify.pipeline import RunOptions, certify
from certify.statement import attest
from certify.statement.keys import generate_private_key, jwks_to_public_keys, write_keypair
from service.process import ServiceProcess
from service.store import open_store
from service.store.base import Store

pytestmark = pytest.mark.slow

ALICE, BOB, ADMIN = "alice-submit-token", "bob-submit-token", "replica-admin-token"
TOKENS = f"submit:{ALICE},submit:{BOB},admin:{ADMIN}"
LEASE_S = 3.0


def h(token: str, **extra: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}", **extra}


@pytest.fixture(scope="module")
def signing_key(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("keys") / "signing.pem"
    write_keypair(path, generate_private_key())
    return path


def replicas(
    n: int, url: str, root: Path, key: Path, workers: int = 1, **env: str
) -> list[ServiceProcess]:
    """``n`` replicas on the store at ``url``, started together."""
    base = {
        "CERTIFY_DATABASE_URL": url,
        "CERTIFY_SIGNING_KEY": str(key),
        "CERTIFY_LEASE_S": str(LEASE_S),
        "CERTIFY_N_JOBS": "1",
        "CERTIFY_PROGRESS_INTERVAL_S": "0.05",
        **env,
    }
    procs = [
        ServiceProcess(root / f"replica-{i}", tokens=TOKENS, workers=workers, env=base)
        for i in range(n)
    ]
    with ThreadPoolExecutor(n) as pool:
        list(pool.map(lambda p: p.start(), procs))
    return procs


@pytest.fixture
def store_on(postgres) -> Iterator[tuple[str, Store]]:
    url = postgres.create_database()
    store = open_store(url)
    yield url, store
    store.close()


def runs_on(job_lease_owner: str | None, svc: ServiceProcess) -> bool:
    return job_lease_owner is not None and f" pid={svc.proc.pid} " in job_lease_owner


def wait_until(predicate, timeout: float, what: str, interval: float = 0.05) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(interval)


def wait_done(url: str, job_id: str, token: str = ADMIN, timeout: float = 120) -> dict:
    def done() -> dict | None:
        r = httpx.get(f"{url}/jobs/{job_id}", headers=h(token), timeout=30)
        if r.status_code == 503:  # the store is unavailable: ask again
            return None
        assert r.status_code == 200, r.text
        job = r.json()
        return job if job["status"] not in ("queued", "running") else None

    return wait_until(done, timeout, f"job {job_id}", interval=0.2)


def verified_statement(url: str, job: dict, token: str = ADMIN) -> dict:
    envelope = httpx.get(f"{url}{job['certificate_url']}", headers=h(token), timeout=30).json()
    jwks = httpx.get(f"{url}/keys", timeout=30).json()
    return attest.verify_envelope(envelope, jwks_to_public_keys(jwks)).statement


def test_a_killed_replicas_jobs_are_finished_by_the_other(tmp_path, store_on, signing_key):
    url, store = store_on
    a, b = replicas(2, url, tmp_path, signing_key)
    try:
        specs = [case_study_spec(150_000, mc_seed=s) for s in range(3)]
        ids = []
        for i, spec in enumerate(specs):  # spread the submissions over both replicas
            svc = (a, b)[i % 2]
            r = httpx.post(f"{svc.url}/certify", json=spec, headers=h(ALICE), timeout=30)
            assert r.status_code == 202, r.text
            ids.append(r.json()["id"])
        first_owner: dict[str, str] = {}

        def a_is_mid_job() -> str | None:
            for job in store.list_jobs():
                if job.lease_owner and job.id not in first_owner:
                    first_owner[job.id] = job.lease_owner
                if (
                    runs_on(job.lease_owner, a)
                    and job.status == "running"
                    and job.stage == "montecarlo"
                    and 0 < job.done < job.total
                ):
                    return job.id
            return None

        killed = wait_until(a_is_mid_job, 90, "replica A to be in the middle of a job")
        a.kill()  # SIGKILL: no shutdown, no release; its lease must run out
        t_kill = time.monotonic()
        done = {job_id: wait_done(b.url, job_id) for job_id in ids}
        takeover_s = time.monotonic() - t_kill
        for job in store.list_jobs():
            first_owner.setdefault(job.id, job.lease_owner or "")

        # 0 lost, 0 duplicated: every accepted job exactly once, each succeeded once
        listing = httpx.get(f"{b.url}/jobs", headers=h(ADMIN), params={"limit": 100}).json()
        assert sorted(j["id"] for j in listing["jobs"]) == sorted(ids)
        assert all(job["status"] == "succeeded" for job in done.values()), done
        assert done[killed]["attempts"] == 2  # re-run by B, not resumed by an orphan of A
        rerun = store.get_job(killed)
        assert rerun is not None and runs_on(rerun.lease_owner, b)
        assert any(runs_on(first_owner[j], a) for j in ids)  # the work was spread
        assert any(runs_on(first_owner[j], b) for j in ids)
        # every certificate verifies against the keys of the surviving replica
        statements = {j: verified_statement(b.url, done[j]) for j in ids}
        assert takeover_s < 90
    finally:
        a.stop()
        b.stop()
    # the re-run gives what an uninterrupted run gives, bit for bit in the bound
    uninterrupted = certify(specs[ids.index(killed)], options=RunOptions(n_jobs=1)).statement
    assert _bound(statements[killed]) == _bound(uninterrupted)
    assert (
        statements[killed]["predicate"]["spec_digest"]
        == (uninterrupted["predicate"]["spec_digest"])
    )


def test_cancel_keys_tenants_and_queue_bound_hold_across_replicas(
    tmp_path, store_on, signing_key
) -> None:
    url, store = store_on
    a, b = replicas(2, url, tmp_path, signing_key, CERTIFY_QUEUE_SIZE="3")
    try:
        long_spec = case_study_spec(5_000_000, mc_seed=1)  # runs long enough to be canceled
        key = {"Idempotency-Key": "alice-retries"}
        first = httpx.post(f"{a.url}/certify", json=long_spec, headers=h(ALICE, **key))
        again = httpx.post(f"{b.url}/certify", json=long_spec, headers=h(ALICE, **key))
        assert first.status_code == again.status_code == 202
        job_id = first.json()["id"]
        assert again.json()["id"] == job_id and again.headers["Idempotent-Replayed"] == "true"
        other = dict(long_spec, noise_std=0.02)
        conflict = httpx.post(f"{b.url}/certify", json=other, headers=h(ALICE, **key))
        assert conflict.status_code == 422

        # tenants: bob sees nothing of alice's on either replica
        for svc in (a, b):
            assert httpx.get(f"{svc.url}/jobs/{job_id}", headers=h(ALICE)).status_code == 200
            assert httpx.get(f"{svc.url}/jobs/{job_id}", headers=h(BOB)).status_code == 404
            assert httpx.get(f"{svc.url}/jobs", headers=h(BOB)).json()["count"] == 0

        # the queue bound (3 unfinished jobs) counts the jobs of both replicas
        more = [
            httpx.post(
                f"{svc.url}/certify", json=case_study_spec(5_000_000, mc_seed=s), headers=h(BOB)
            )
            for s, svc in ((2, b), (3, a), (4, b))
        ]
        assert [r.status_code for r in more] == [202, 202, 429]

        # cancel through the replica that does not run the job
        running = wait_until(
            lambda: (j := store.get_job(job_id)) and j.status == "running" and j.done > 0 and j,
            60,
            "alice's job to run",
        )
        runner, other_replica = (a, b) if runs_on(running.lease_owner, a) else (b, a)
        assert runs_on(running.lease_owner, runner)
        r = httpx.post(f"{other_replica.url}/jobs/{job_id}/cancel", headers=h(ALICE))
        assert r.status_code == 202 and r.json()["cancel_requested"]
        t0 = time.monotonic()
        canceled = wait_done(runner.url, job_id, token=ALICE, timeout=30)
        assert canceled["status"] == "canceled" and time.monotonic() - t0 < 10
        assert canceled["progress"]["done"] < canceled["progress"]["total"]
        for r in more[:2]:  # end the rest quickly
            httpx.post(f"{a.url}/jobs/{r.json()['id']}/cancel", headers=h(BOB))
    finally:
        a.stop()
        b.stop()


def test_a_store_outage_longer_than_the_lease_ends_in_a_rerun(tmp_path, signing_key) -> None:
    from system_deps import require_postgres

    from service.store.pglocal import LocalPostgres

    require_postgres()
    spec = case_study_spec(150_000, mc_seed=7)
    with LocalPostgres() as pg:
        url = pg.create_database()
        (svc,) = replicas(1, url, tmp_path, signing_key, CERTIFY_LEASE_S="2")
        store = open_store(url)
        try:
            r = httpx.post(f"{svc.url}/certify", json=spec, headers=h(ALICE), timeout=30)
            job_id = r.json()["id"]
            wait_until(
                lambda: (j := store.get_job(job_id)) and j.stage == "montecarlo" and j.done > 0,
                60,
                "the Monte-Carlo stage",
            )
            pg.stop_server()  # the store is gone for longer than the lease
            t_down = time.monotonic()
            health = httpx.get(f"{svc.url}/healthz", timeout=30)  # waits for a connection
            assert health.status_code == 503, health.text
            assert health.json()["error"] == "UnhealthyError"
            assert {"store_read", "store_write"} <= set(health.json()["checks"])
            time.sleep(max(0.0, 2 * 2.0 - (time.monotonic() - t_down)))
            pg.start_server()
            job = wait_done(svc.url, job_id, token=ALICE, timeout=120)
            assert httpx.get(f"{svc.url}/healthz", timeout=30).status_code == 200
            assert job["status"] == "succeeded" and job["attempts"] == 2, job
            statement = verified_statement(svc.url, job, token=ALICE)
        finally:
            store.close()
            svc.stop()
    uninterrupted = certify(spec, options=RunOptions(n_jobs=1)).statement
    assert _bound(statement) == _bound(uninterrupted)
