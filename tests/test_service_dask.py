"""With CERTIFY_DASK_SCHEDULER set, a job's pipeline runs inside certify.daskrun.dask_backend
(a client of that scheduler), and the certificate is the one a local run gives."""

from __future__ import annotations

import time

import pytest
from fastapi.testclient import TestClient
from test_service_e2e import small_spec

from certify import attest
from certify.keys import generate_private_key, write_keypair
from certify.pipeline import RunOptions, certify
from service.jobs import ThreadJobExecutor
from service.main import create_app
from service.settings import ServiceSettings

distributed = pytest.importorskip("distributed")
pytestmark = pytest.mark.slow


def test_configured_dask_scheduler_is_used_and_agrees_with_local(tmp_path) -> None:
    key = tmp_path / "k.pem"
    write_keypair(key, generate_private_key())
    spec = small_spec(20_000, seed=5)
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None
    ) as cluster:
        s = ServiceSettings(
            data_dir=tmp_path / "data", signing_key=key, api_tokens="submit:t", executor="thread",
            dask_scheduler=cluster.scheduler_address,
        )  # fmt: skip
        app = create_app(s, executor=ThreadJobExecutor(1))
        with TestClient(app) as c:
            h = {"Authorization": "Bearer t"}
            job = c.post("/certify", json=spec, headers=h).json()
            deadline = time.monotonic() + 240
            while (j := c.get(f"/jobs/{job['id']}", headers=h).json())["status"] in (
                "queued", "running",
            ):  # fmt: skip
                assert time.monotonic() < deadline
                time.sleep(0.1)
            assert j["status"] == "succeeded", j
            env = c.get(j["certificate_url"], headers=h).json()
            remote = attest.verify_envelope(env, c.get("/keys").json()).statement
        events = cluster.scheduler.get_events("all")
        assert any(e.get("action") == "add-client" for _, e in events)  # the job connected
    local = certify(spec, options=RunOptions(n_jobs=1)).statement
    pb_remote = remote["predicate"]["probabilistic_bound"]
    pb_local = local["predicate"]["probabilistic_bound"]
    for k in ("successes", "interval", "per_dimension", "scenario_beta"):
        assert pb_remote[k] == pb_local[k], k


def test_dask_executor_runs_whole_jobs_on_the_cluster(tmp_path) -> None:
    from service.jobs import DaskJobExecutor

    key = tmp_path / "k.pem"
    write_keypair(key, generate_private_key())
    spec = small_spec(5_000, seed=9)
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        s = ServiceSettings(
            data_dir=tmp_path / "data", signing_key=key, api_tokens="submit:t", executor="dask",
            dask_scheduler=cluster.scheduler_address,
        )  # fmt: skip
        executor = DaskJobExecutor(cluster.scheduler_address)
        app = create_app(s, executor=executor)
        with distributed.Client(cluster.scheduler_address) as observer, TestClient(app) as c:
            h = {"Authorization": "Bearer t"}
            with distributed.get_task_stream(observer) as stream:
                job = c.post("/certify", json=spec, headers=h).json()
                deadline = time.monotonic() + 240
                while (j := c.get(f"/jobs/{job['id']}", headers=h).json())["status"] in (
                    "queued", "running",
                ):  # fmt: skip
                    assert time.monotonic() < deadline
                    time.sleep(0.1)
            assert j["status"] == "succeeded", j
            env = c.get(j["certificate_url"], headers=h).json()
            remote = attest.verify_envelope(env, c.get("/keys").json()).statement
        # the job itself was a task on the cluster's worker
        assert any(t["key"].startswith(f"certify-job-{job['id']}") for t in stream.data)
    local = certify(spec, options=RunOptions(n_jobs=1)).statement
    for k in ("successes", "interval", "per_dimension", "scenario_beta"):
        assert (
            remote["predicate"]["probabilistic_bound"][k]
            == local["predicate"]["probabilistic_bound"][k]
        ), k
