"""Every run can be stopped: a run deaf to cancel and to its time limit is killed after the
grace, its job ends canceled or failed as timed out, and the single worker takes the next job;
the real pipeline in a real server stops within seconds of a cancel or of its time limit."""

from __future__ import annotations

import time
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

from certify.control.systems import get_system
from certify.pipeline import STAGES
from certify.statement.keys import generate_private_key, write_keypair
from service.main import create_app
from service.process import ServiceProcess
from service.settings import ServiceSettings
from service.workers import ProcessJobExecutor

TOKEN = "stop-test-token-000000000000"
H = {"Authorization": f"Bearer {TOKEN}"}
FINAL = ("succeeded", "failed", "canceled")


def tiny(seed: int) -> dict[str, Any]:
    return {
        "version": 1,
        "data": {"x": [[-1.0, 0.5], [0.5, -1.0], [2.0, 2.0]], "y": [[-1.1, 0.4], [0.6, -1.0],
                                                                  [2.1, 1.9]]},
        "noise_std": 0.01,
        "sets": {"state": [[-5, 5], [-5, 5]], "initial": [[-3, -2], [-3, -2]],
                 "target": [[1, 3], [1, 3]]},
        "bound": {"band": [0.04, 0.04]},
        "montecarlo": {"realizations": 100, "grid": [5, 5], "seed": seed},
    }  # fmt: skip


def wait(get, job_id: str, timeout: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while True:
        job = get(f"/jobs/{job_id}").json()
        if job["status"] in FINAL or time.monotonic() > deadline:
            return job
        time.sleep(0.05)


def test_a_deaf_run_is_killed_and_the_single_worker_goes_on(tmp_path) -> None:
    key = tmp_path / "k.pem"
    write_keypair(key, generate_private_key())
    settings = ServiceSettings(
        data_dir=tmp_path / "data", signing_key=key, api_tokens=f"admin:{TOKEN}", workers=1,
        job_timeout=3.0, stop_grace_s=1.0, progress_interval_s=0.05,
    )  # fmt: skip
    app = create_app(
        settings, executor=ProcessJobExecutor(1), certify_fn="_stop_tasks:stuck_or_quick"
    )
    with TestClient(app) as c:
        get = lambda path: c.get(path, headers=H)  # noqa: E731
        # 1. deaf to its time limit: killed after limit + grace, failed as timed out, in "fit"
        t0 = time.monotonic()
        stuck = c.post("/certify", json=tiny(1), headers=H).json()["id"]
        job = wait(get, stuck, 30)
        took = time.monotonic() - t0
        assert job["status"] == "failed", job
        assert job["error"]["type"].endswith("/timed-out") and job["error"]["stage"] == "fit"
        assert "killed" in job["error"]["detail"] and "fit" in job["error"]["detail"]
        assert 3.0 <= took < 3.0 + 1.0 + 6.0, took
        # 2. the one worker was replaced: the next job runs
        quick = c.post("/certify", json=tiny(0), headers=H).json()["id"]
        assert wait(get, quick, 60)["status"] == "succeeded"
        # 3. deaf to cancel: killed after the grace, canceled
        stuck = c.post("/certify", json=tiny(1), headers=H).json()["id"]
        while get(f"/jobs/{stuck}").json()["progress"]["stage"] != "fit":
            time.sleep(0.05)
        t0 = time.monotonic()
        assert c.post(f"/jobs/{stuck}/cancel", headers=H).status_code == 202
        job = wait(get, stuck, 30)
        assert job["status"] == "canceled" and "killed" in job["error"]["detail"], job
        assert time.monotonic() - t0 < 1.0 + 3.0
        assert (
            wait(get, c.post("/certify", json=tiny(2), headers=H).json()["id"], 60)["status"]
            == "succeeded"
        )


def test_a_deaf_run_in_a_thread_is_recorded_timed_out_and_its_late_result_fenced(tmp_path):
    """A thread cannot be killed: past its limit and the grace, the job is recorded failed
    (timed out, "abandoned") all the same, and the result the run brings later is discarded."""
    from _stop_tasks import stuck_or_quick

    from service.jobs import ThreadJobExecutor

    key = tmp_path / "k.pem"
    write_keypair(key, generate_private_key())
    settings = ServiceSettings(
        data_dir=tmp_path / "data", signing_key=key, api_tokens=f"admin:{TOKEN}",
        executor="thread", job_timeout=1.0, stop_grace_s=0.5, progress_interval_s=0.05,
    )  # fmt: skip
    app = create_app(settings, executor=ThreadJobExecutor(1), certify_fn=stuck_or_quick)
    with TestClient(app) as c:
        get = lambda path: c.get(path, headers=H)  # noqa: E731
        job_id = c.post("/certify", json=tiny(3), headers=H).json()["id"]
        t0 = time.monotonic()
        job = wait(get, job_id, 30)
        assert time.monotonic() - t0 < 3.5  # recorded before the run itself ends (4 s)
        assert job["status"] == "failed" and "abandoned" in job["error"]["detail"], job
        time.sleep(4.5)  # the run ends and tries to write its certificate
        job = get(f"/jobs/{job_id}").json()
        assert job["status"] == "failed" and job["certificate_url"] is None, job
        assert (
            wait(get, c.post("/certify", json=tiny(0), headers=H).json()["id"], 30)["status"]
            == "succeeded"
        )


@pytest.mark.slow
def test_the_real_pipeline_stops_on_cancel_and_at_its_time_limit(tmp_path) -> None:
    """certify serve: cancel in the middle of a GP fit at N = 1000 (L-BFGS-B) and in the
    closed-loop validation of a slow funnel; a job past CERTIFY_JOB_TIMEOUT fails timed out."""
    paper = get_system("paper")
    grid = {"realizations": 2000, "grid": [21, 21], "seed": 0, "domain": "grid"}
    fit = paper.spec(1000, gp={"hyperparameters": None, "restarts": 2}, montecarlo=grid)
    hyper = [{"signal_std": 316.0, "lengthscales": [2.9, 177.0]},
             {"signal_std": 25.3, "lengthscales": [1.67, 50.5]}]  # fmt: skip
    slow = paper.spec(100, gp={"hyperparameters": hyper}, montecarlo=grid,
                      funnel={"decay": [0.01, 0.01], "rho_inf_fraction": 0.5, "eta": None},
                      validation={"starts": 64, "seed": 0})  # fmt: skip
    env = {"CERTIFY_JOB_TIMEOUT": "8", "CERTIFY_PROGRESS_INTERVAL_S": "0.1"}
    with (
        ServiceProcess(tmp_path / "data", tokens=f"admin:{TOKEN}", env=env) as svc,
        httpx.Client(base_url=svc.url, headers=H, timeout=30) as http,
    ):
        for spec, stage in ((fit, "fit"), (slow, "simulate")):
            job_id = http.post("/certify", json=spec).json()["id"]
            while (job := http.get(f"/jobs/{job_id}").json())["progress"]["stage"] != stage:
                assert job["status"] in ("queued", "running"), job
                time.sleep(0.02)
            time.sleep(0.5)  # in the middle of it
            t0 = time.monotonic()
            assert http.post(f"/jobs/{job_id}/cancel").status_code == 202
            job = wait(http.get, job_id, 30)
            assert job["status"] == "canceled" and job["error"]["stage"] == stage, job
            assert time.monotonic() - t0 < 4.0  # goal 2 s (benchmarks/cancel_latency.py)
        t0 = time.monotonic()
        job = wait(http.get, http.post("/certify", json=slow).json()["id"], 60)
        assert job["status"] == "failed" and job["error"]["type"].endswith("/timed-out"), job
        assert job["error"]["stage"] in STAGES and "8 s" in job["error"]["detail"]
        assert time.monotonic() - t0 < 8 + 5
