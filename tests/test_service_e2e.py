"""End to end: a real ``certify serve`` (uvicorn, spawn process pool) on 127.0.0.1, the real
pipeline, the SDK and the CLI as clients, and a crash (SIGKILL) in the middle of a job."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from specs import case_study_spec

from certify.sdk.client import Client
from certify.statement import attest
from certify.statement.keys import generate_private_key, jwks_to_public_keys, write_keypair
from service.process import ServiceProcess, free_port, session_processes

pytestmark = pytest.mark.slow

SUBMIT, ADMIN = "e2e-submit-token", "e2e-admin-token"
TOKENS = f"submit:{SUBMIT},admin:{ADMIN}"
ENV = {"CERTIFY_N_JOBS": "1", "CERTIFY_PROGRESS_INTERVAL_S": "0.05"}


@pytest.fixture(scope="module")
def signing_key(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("keys") / "signing.pem"
    write_keypair(path, generate_private_key())
    return path


def _bound(statement: dict) -> dict:
    pb = statement["predicate"]["probabilistic_bound"]
    return {k: pb[k] for k in ("successes", "interval", "per_dimension", "scenario_beta", "beta")}


def test_submit_poll_fetch_verify(tmp_path, signing_key) -> None:
    env = {**ENV, "CERTIFY_SIGNING_KEY": str(signing_key)}
    with ServiceProcess(tmp_path / "data", tokens=TOKENS, env=env) as svc:
        seen: list[tuple[str, int, int]] = []
        with Client(svc.url, token=SUBMIT) as client:
            done = client.certify(
                case_study_spec(20_000), poll_interval=0.1, progress=lambda *a: seen.append(a)
            )
        stages = [s for s, _, _ in seen]
        assert "montecarlo" in stages and stages[-1] == "done"
        mc = [(d, t) for s, d, t in seen if s == "montecarlo"]
        assert all(0 <= d <= t == 20_000 for d, t in mc)

        # fetch the certificate over plain HTTP and verify it with the public key of /keys
        h = {"Authorization": f"Bearer {SUBMIT}"}
        env_json = httpx.get(f"{svc.url}/certificates/{done.job_id}", headers=h).json()
        jwks = httpx.get(f"{svc.url}/keys").json()
        verified = attest.verify_envelope(env_json, jwks_to_public_keys(jwks))
        assert verified.statement == done.statement and verified.keyid == done.keyid
        pb = verified.statement["predicate"]["probabilistic_bound"]
        assert pb["realizations"] == 20_000 and 0 < pb["successes"] <= 20_000
        lo, hi = pb["interval"]
        assert lo <= pb["successes"] / 20_000 <= hi
        assert verified.statement["subject"][0]["digest"]["sha256"] == attest.dataset_digest(
            case_study_spec(20_000)["data"]
        )
        assert httpx.post(f"{svc.url}/verify", json=env_json).json()["valid"] is True

        job = httpx.get(f"{svc.url}/jobs/{done.job_id}", headers=h).json()
        assert job["status"] == "succeeded" and job["attempts"] == 1

        # the CLI's `certify submit` against the same server
        out = tmp_path / "out"
        spec_path = tmp_path / "spec.json"
        spec_path.write_text(json.dumps(case_study_spec(2_000, mc_seed=1)))
        cli_env = {k: v for k, v in os.environ.items() if not k.startswith("CERTIFY_")}
        r = subprocess.run(
            [sys.executable, "-m", "certify.cli", "submit", str(spec_path), "--server", svc.url,
             "--token", SUBMIT, "--out", str(out), "--json"],
            capture_output=True, text=True, env=cli_env, timeout=180,
        )  # fmt: skip
        assert r.returncode == 0, r.stderr
        cert = (out / "certificate.dsse.json").read_text()
        assert (
            attest.verify_envelope(cert, jwks_to_public_keys(jwks)).statement["predicate"][
                "probabilistic_bound"
            ]["realizations"]
            == 2_000
        )

        # structured logs: JSON lines carrying the job id
        lines = [json.loads(s) for s in svc.log().splitlines() if s.startswith("{")]
        assert any(
            e.get("job_id") == done.job_id and e["message"] == "job succeeded" for e in lines
        )
        metrics = httpx.get(f"{svc.url}/metrics").text
        assert 'certify_jobs{state="succeeded"} 2.0' in metrics

    # nothing listens any more: the CLI says "unreachable" with exit code 4
    r = subprocess.run(
        [sys.executable, "-m", "certify.cli", "submit", str(spec_path), "--server",
         f"http://127.0.0.1:{free_port()}", "--token", SUBMIT, "--out", str(out)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 4, r.stderr


def _survivors(sid: int, within_s: float) -> list[str]:
    """Command lines of the processes of session ``sid`` still alive after ``within_s`` s."""
    deadline = time.monotonic() + within_s
    while (pids := session_processes(sid)) and time.monotonic() < deadline:
        time.sleep(0.05)
    out = []
    for pid in pids:
        with contextlib.suppress(OSError):
            out.append(Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode())
    return out


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="walks /proc (Linux)")
def test_crash_mid_job_then_restart_gives_the_same_result(tmp_path, signing_key) -> None:
    """SIGKILL of the server mid-Monte-Carlo (two loky workers under the job's worker): no
    process of the server's session survives it, and the re-run gives the same numbers."""
    from certify.pipeline import RunOptions, certify

    spec = case_study_spec(400_000, mc_seed=3)
    env = {**ENV, "CERTIFY_SIGNING_KEY": str(signing_key), "CERTIFY_N_JOBS": "2"}
    h = {"Authorization": f"Bearer {SUBMIT}", "Idempotency-Key": "crash-test"}
    svc = ServiceProcess(tmp_path / "data", tokens=TOKENS, env=env)
    try:
        svc.start()
        r = httpx.post(f"{svc.url}/certify", json=spec, headers=h, timeout=30)
        assert r.status_code == 202
        job_id = r.json()["id"]
        deadline = time.monotonic() + 120
        while True:  # wait until the Monte-Carlo stage is under way
            job = httpx.get(f"{svc.url}/jobs/{job_id}", headers=h).json()
            p = job["progress"]
            if p["stage"] == "montecarlo" and 0 < p["done"] < p["total"]:
                break
            assert job["status"] in ("queued", "running"), job
            assert time.monotonic() < deadline, job
            time.sleep(0.02)
        assert svc.proc is not None
        sid = svc.proc.pid  # the server leads its session; workers and loky workers are in it
        assert len(session_processes(sid)) >= 3  # server, worker, loky workers
        svc.kill()  # SIGKILL: no shutdown, no cleanup
        assert _survivors(sid, within_s=5.0) == []  # the worker and its loky workers exited

        svc.start()  # same data dir, same port
        # the 202 was kept: the same Idempotency-Key finds the same job
        again = httpx.post(f"{svc.url}/certify", json=spec, headers=h, timeout=30)
        assert again.json()["id"] == job_id
        deadline = time.monotonic() + 240
        while True:
            job = httpx.get(f"{svc.url}/jobs/{job_id}", headers=h).json()
            if job["status"] not in ("queued", "running"):
                break
            assert time.monotonic() < deadline, job
            time.sleep(0.1)
        assert job["status"] == "succeeded", job
        assert job["attempts"] == 2  # it was re-run, not resumed by the orphan
        envelope = httpx.get(f"{svc.url}{job['certificate_url']}", headers=h).json()
        jwks = httpx.get(f"{svc.url}/keys").json()
    finally:
        svc.stop()
    rerun = attest.verify_envelope(envelope, jwks_to_public_keys(jwks)).statement
    uninterrupted = certify(spec, options=RunOptions(n_jobs=1)).statement
    assert _bound(rerun) == _bound(uninterrupted)
    assert rerun["predicate"]["spec_digest"] == uninterrupted["predicate"]["spec_digest"]


@pytest.mark.parametrize(
    ("args", "tokens", "fragment"),
    [
        (["--host", "0.0.0.0"], "", "no API tokens"),
        (["--host", "0.0.0.0", "--no-auth"], "", "loopback"),
        (["--host", "127.0.0.1"], "", "no API tokens"),
        (["--host", "127.0.0.1"], "root:abc", "role 'root'"),
    ],
)
def test_certify_serve_refuses_insecure_settings(tmp_path, args, tokens, fragment) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CERTIFY_")}
    env.update({"CERTIFY_DATA_DIR": str(tmp_path), "CERTIFY_API_TOKENS": tokens})
    r = subprocess.run(
        [sys.executable, "-m", "certify.cli", "serve", "--port", str(free_port()), *args],
        capture_output=True, text=True, env=env, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2 and fragment in r.stderr, r.stderr
    assert not (tmp_path / "certify.sqlite3").exists()  # refused before anything was created
