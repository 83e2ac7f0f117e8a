"""The service with a Dask cluster: Monte-Carlo batches on it (CERTIFY_DASK_SCHEDULER), or
whole jobs as cluster tasks (CERTIFY_EXECUTOR=dask). Either way the certificate is the one a
local run gives."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from specs import case_study_spec

from certify.pipeline import RunOptions, certify
from certify.statement import attest
from certify.statement.keys import generate_private_key, write_keypair
from service.jobs import DaskJobExecutor, JobExecutor, ThreadJobExecutor
from service.main import create_app
from service.settings import ServiceSettings

distributed = pytest.importorskip("distributed")
pytestmark = pytest.mark.slow

H = {"Authorization": "Bearer t"}
COMPARED = ("successes", "interval", "per_dimension", "scenario_beta")


def settings(tmp_path: Path, scheduler: str, executor: str) -> ServiceSettings:
    key = tmp_path / "k.pem"
    write_keypair(key, generate_private_key())
    return ServiceSettings(
        data_dir=tmp_path / "data", signing_key=key, api_tokens="submit:t", executor=executor,
        dask_scheduler=scheduler,
    )  # fmt: skip


def certify_through(c: TestClient, spec: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    """Submit, wait for success, fetch and verify: (job id, verified statement)."""
    job = c.post("/certify", json=spec, headers=H).json()
    deadline = time.monotonic() + 240
    while (j := c.get(f"/jobs/{job['id']}", headers=H).json())["status"] in ("queued", "running"):
        assert time.monotonic() < deadline, j
        time.sleep(0.1)
    assert j["status"] == "succeeded", j
    env = c.get(j["certificate_url"], headers=H).json()
    return job["id"], attest.verify_envelope(env, c.get("/keys").json()).statement


def assert_same_bound(remote: dict[str, Any], spec: dict[str, Any]) -> None:
    local = certify(spec, options=RunOptions(n_jobs=1)).statement
    for k in COMPARED:
        assert (
            remote["predicate"]["probabilistic_bound"][k]
            == local["predicate"]["probabilistic_bound"][k]
        ), k


def test_configured_dask_scheduler_is_used_and_agrees_with_local(tmp_path) -> None:
    spec = case_study_spec(20_000, mc_seed=5)
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None
    ) as cluster:
        s = settings(tmp_path, cluster.scheduler_address, "thread")
        executor: JobExecutor = ThreadJobExecutor(1)
        with TestClient(create_app(s, executor=executor)) as c:
            _, remote = certify_through(c, spec)
        events = cluster.scheduler.get_events("all")
        assert any(e.get("action") == "add-client" for _, e in events)  # the job connected
    assert_same_bound(remote, spec)


def test_dask_executor_runs_whole_jobs_on_the_cluster(tmp_path) -> None:
    spec = case_study_spec(5_000, mc_seed=9)
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        s = settings(tmp_path, cluster.scheduler_address, "dask")
        app = create_app(s, executor=DaskJobExecutor(cluster.scheduler_address))
        with (
            distributed.Client(cluster.scheduler_address) as observer,
            TestClient(app) as c,
            distributed.get_task_stream(observer) as stream,
        ):
            job_id, remote = certify_through(c, spec)
        # the job itself was a task on the cluster's worker
        assert any(t["key"].startswith(f"certify-job-{job_id}") for t in stream.data)
    assert_same_bound(remote, spec)
