"""The HTTP API in-process (Starlette TestClient), jobs on a thread executor.

The job runs a stand-in for the pipeline (validates with the real parse_spec, reports
Monte-Carlo progress in batches, honours cancel between batches, signs a real statement with
the service's key), so these tests are about the service: auth, limits, idempotency, queueing,
cancel, errors. The real pipeline runs in tests/test_service_e2e.py.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from types import SimpleNamespace
from typing import Any

import pytest
from fastapi.testclient import TestClient
from specs import toy_spec

from certify.base.errors import CanceledError, InfeasibleError
from certify.statement import attest
from certify.statement.certificate import SCHEMA_PATH
from certify.statement.keys import generate_private_key, jwks_to_public_keys, keyid, write_keypair
from certify.statement.spec import parse_spec
from service.jobs import ThreadJobExecutor
from service.leases import ReplicaId, this_machine
from service.main import create_app
from service.settings import ServiceSettings
from service.store import open_store

SUBMIT, OTHER, ADMIN = "submit-token-1", "submit-token-2", "admin-token-1"
TOKENS = f"submit:{SUBMIT},submit:{OTHER},admin:{ADMIN}"


def auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


class FakePipeline:
    """Stands in for certify.pipeline.certify; ``gate`` cleared holds a run in its batches."""

    def __init__(self, batches: int = 5) -> None:
        self.batches = batches
        self.gate = threading.Event()
        self.gate.set()
        self.fail: Exception | None = None
        self.runs: list[int] = []
        self.in_batches = threading.Event()

    def __call__(self, spec, *, signer, progress, cancel, options, limits, **_) -> Any:
        problem = parse_spec(spec, limits)
        self.runs.append(problem.montecarlo.seed)
        n = problem.montecarlo.realizations
        progress("fit", 0, problem.n)
        for b in range(self.batches):
            progress("montecarlo", b * n // self.batches, n)
            self.in_batches.set()
            while not self.gate.wait(0.005):
                if cancel():
                    raise CanceledError("canceled between batches")
            if cancel():
                raise CanceledError("canceled between batches")
        progress("montecarlo", n, n)
        if self.fail is not None:
            raise self.fail
        statement = attest.build_statement(
            data=problem.data.source,
            spec=problem.spec,
            predicate={"probabilistic_bound": {"realizations": n, "seed": problem.montecarlo.seed}},
        )
        envelope = attest.sign_statement(statement, signer)
        return SimpleNamespace(statement=statement, envelope=envelope, timings={"montecarlo": 0.01})


@pytest.fixture
def fake() -> FakePipeline:
    return FakePipeline()


def make_settings(tmp_path, **kw) -> ServiceSettings:
    key = tmp_path / "signing.pem"
    if not key.exists():
        write_keypair(key, generate_private_key())
    base = {
        "data_dir": tmp_path / "data",
        "signing_key": key,
        "api_tokens": TOKENS,
        "executor": "thread",
        "workers": 1,
        "queue_size": 8,
        "progress_interval_s": 0.01,
        "max_body_bytes": 64 * 1024,
    }
    return ServiceSettings(**{**base, **kw})


@pytest.fixture
def make_client(tmp_path, fake) -> Iterator[Any]:
    opened: list[TestClient] = []

    def make(**kw: Any) -> TestClient:
        s = make_settings(tmp_path, **kw)
        app = create_app(s, executor=ThreadJobExecutor(s.workers), certify_fn=fake)
        client = TestClient(app, raise_server_exceptions=False)
        client.__enter__()
        opened.append(client)
        return client

    yield make
    fake.gate.set()
    for c in opened:
        c.__exit__(None, None, None)


@pytest.fixture
def client(make_client) -> TestClient:
    return make_client()


def wait_for(client: TestClient, job_id: str, token: str = SUBMIT, until=None, timeout=10.0):
    until = until or (lambda j: j["status"] in ("succeeded", "failed", "canceled"))
    deadline = time.monotonic() + timeout
    while True:
        job = client.get(f"/jobs/{job_id}", headers=auth(token)).json()
        if until(job):
            return job
        assert time.monotonic() < deadline, f"job never reached the state: {job}"
        time.sleep(0.01)


def assert_problem(r, status: int, slug: str | None = None) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    body = r.json()
    assert {"type", "title", "status", "detail", "instance"} <= set(body)
    assert body["status"] == status
    if slug:
        assert body["type"].endswith("/" + slug)
    text = json.dumps(body)
    assert "Traceback" not in text and ".py" not in text
    return body


# ------------------------------------------------------------------------------- happy path


def test_submit_progress_certificate_verify(client, fake) -> None:
    fake.gate.clear()
    r = client.post("/certify", json=toy_spec(), headers=auth(SUBMIT))
    assert r.status_code == 202
    job = r.json()
    assert r.headers["location"] == f"/jobs/{job['id']}"
    assert job["status"] in ("queued", "running")
    running = wait_for(client, job["id"], until=lambda j: j["progress"]["stage"] == "montecarlo")
    assert running["status"] == "running"
    assert 0 <= running["progress"]["done"] < running["progress"]["total"] == 1000
    fake.gate.set()
    done = wait_for(client, job["id"])
    assert done["status"] == "succeeded" and done["error"] is None
    assert done["progress"]["done"] == done["progress"]["total"]
    env = client.get(done["certificate_url"], headers=auth(SUBMIT)).json()
    keys = client.get("/keys").json()
    verified = attest.verify_envelope(env, jwks_to_public_keys(keys))
    assert verified.statement["predicate"]["probabilistic_bound"]["realizations"] == 1000
    assert verified.keyid == keys["keys"][0]["kid"]
    assert verified.statement["subject"][0]["digest"]["sha256"] == attest.dataset_digest(
        toy_spec()["data"]
    )
    v = client.post("/verify", json=env).json()
    assert v["valid"] and v["keyid"] == verified.keyid and v["statement"] == verified.statement


def test_keys_are_the_configured_key(client, tmp_path) -> None:
    from certify.statement.keys import load_private_key

    key = load_private_key(tmp_path / "signing.pem")
    (pub,) = jwks_to_public_keys(client.get("/keys").json())
    assert keyid(pub) == keyid(key)


def test_prefer_wait_answers_201_with_the_certificate(client) -> None:
    r = client.post(
        "/certify", json=toy_spec(seed=3), headers={**auth(SUBMIT), "Prefer": "wait=10"}
    )
    assert r.status_code == 201, r.text
    assert r.headers["preference-applied"] == "wait=10"
    env = r.json()
    assert env["payloadType"] == attest.PAYLOAD_TYPE
    assert client.post("/verify", json=env).json()["valid"]
    assert r.headers["location"].startswith("/certificates/")


def test_prefer_wait_times_out_with_202(client, fake) -> None:
    fake.gate.clear()
    r = client.post("/certify", json=toy_spec(), headers={**auth(SUBMIT), "Prefer": "wait=0.2"})
    assert r.status_code == 202 and r.json()["status"] in ("queued", "running")


def test_failed_job_carries_its_problem(client, fake) -> None:
    fake.fail = InfeasibleError("funnel.rho_inf_fraction: X_b too small for this band")
    job = client.post("/certify", json=toy_spec(), headers=auth(SUBMIT)).json()
    done = wait_for(client, job["id"])
    assert done["status"] == "failed" and done["certificate_url"] is None
    assert done["error"]["type"].endswith("/infeasible")
    assert "X_b too small" in done["error"]["detail"]


def test_unexpected_worker_error_is_opaque(client, fake) -> None:
    fake.fail = RuntimeError("boom at /home/secret/module.py line 12")
    job = client.post("/certify", json=toy_spec(), headers=auth(SUBMIT)).json()
    done = wait_for(client, job["id"])
    assert done["status"] == "failed" and done["error"]["status"] == 500
    assert "/home/secret" not in json.dumps(done)


# ------------------------------------------------------------------------------- auth


@pytest.mark.parametrize(
    ("method", "path"),
    [
        ("post", "/certify"),
        ("get", "/jobs/x"),
        ("get", "/jobs"),
        ("post", "/jobs/x/cancel"),
        ("get", "/certificates/x"),
        ("delete", "/jobs/x"),
        ("delete", "/certificates/x"),
    ],
)
@pytest.mark.parametrize("headers", [{}, auth("wrong"), {"Authorization": "Basic abc"}])
def test_protected_endpoints_need_a_valid_token(client, method, path, headers) -> None:
    r = getattr(client, method)(path, headers=headers)
    body = assert_problem(r, 401, "unauthorized")
    assert r.headers["www-authenticate"].startswith("Bearer")
    assert "wrong" not in json.dumps(body)


def test_open_endpoints(client) -> None:
    assert client.get("/healthz").json()["status"] == "ok"
    assert client.get("/keys").json()["keys"][0]["status"] == "current"
    assert client.post("/verify", json={"payload": "x"}).json()["valid"] is False
    assert "certify_jobs" in client.get("/metrics").text


def test_roles_and_ownership(client) -> None:
    job = client.post("/certify", json=toy_spec(), headers=auth(SUBMIT)).json()
    done = wait_for(client, job["id"])
    cert_url = done["certificate_url"]
    # another submit token sees neither the job nor its certificate (404, not 403: no leak)
    assert_problem(client.get(f"/jobs/{job['id']}", headers=auth(OTHER)), 404, "not-found")
    assert_problem(client.get(cert_url, headers=auth(OTHER)), 404)
    assert_problem(client.post(f"/jobs/{job['id']}/cancel", headers=auth(OTHER)), 404)
    assert client.get("/jobs", headers=auth(OTHER)).json()["count"] == 0
    assert client.get("/jobs", headers=auth(SUBMIT)).json()["count"] == 1
    # submit may not delete; admin sees and deletes everything
    assert_problem(client.delete(cert_url, headers=auth(SUBMIT)), 403, "forbidden")
    assert_problem(client.delete(f"/jobs/{job['id']}", headers=auth(SUBMIT)), 403)
    assert client.get(cert_url, headers=auth(ADMIN)).status_code == 200
    assert client.delete(cert_url, headers=auth(ADMIN)).status_code == 204
    assert_problem(client.get(cert_url, headers=auth(SUBMIT)), 404)
    assert client.get(f"/jobs/{job['id']}", headers=auth(SUBMIT)).json()["certificate_url"] is None
    assert client.delete(f"/jobs/{job['id']}", headers=auth(ADMIN)).status_code == 204
    assert_problem(client.get(f"/jobs/{job['id']}", headers=auth(ADMIN)), 404)
    assert_problem(client.delete(f"/jobs/{job['id']}", headers=auth(ADMIN)), 404)


def test_no_auth_on_loopback(make_client) -> None:
    c = make_client(no_auth=True, api_tokens="")
    r = c.post("/certify", json=toy_spec(), headers={"Prefer": "wait=10"})
    assert r.status_code == 201


# ------------------------------------------------------------------------------- bad requests


def test_spec_violations_are_422_listing_every_field(client, fake) -> None:
    bad = toy_spec()
    bad["sets"]["initial"] = [[-3, -2], [4, -4]]  # reversed interval
    bad["montecarlo"]["confidence"] = 1.5
    bad["noise_std"] = -1
    r = client.post("/certify", json=bad, headers=auth(SUBMIT))
    body = assert_problem(r, 422, "spec-invalid")
    fields = {e["field"] for e in body["errors"]}
    assert {"montecarlo.confidence", "noise_std"} <= fields
    assert client.get("/jobs", headers=auth(ADMIN)).json()["count"] == 0  # no job was created
    assert fake.runs == []


def test_semantic_spec_violation_names_the_field(client) -> None:
    bad = toy_spec()
    bad["sets"]["initial"] = [[-3, -2], [4, -4]]
    body = assert_problem(client.post("/certify", json=bad, headers=auth(SUBMIT)), 422)
    assert [e["field"] for e in body["errors"]] == ["sets.initial[1]"]


def test_dataset_over_the_limits_is_422(make_client, monkeypatch) -> None:
    monkeypatch.setenv("CERTIFY_MAX_REALIZATIONS", "500")
    monkeypatch.setenv("CERTIFY_MAX_POINTS", "2")
    c = make_client()
    r = c.post("/certify", json=toy_spec(realizations=1000), headers=auth(SUBMIT))
    body = assert_problem(r, 422, "spec-invalid")
    assert any(e["field"] == "data.x" and "limit" in e["message"] for e in body["errors"])
    small = toy_spec(realizations=1000)
    small["data"] = {"x": small["data"]["x"][:2], "y": small["data"]["y"][:2]}
    body = assert_problem(c.post("/certify", json=small, headers=auth(SUBMIT)), 422)
    assert [e["field"] for e in body["errors"]] == ["montecarlo.realizations"]


@pytest.mark.parametrize(
    ("content", "ctype", "status", "slug"),
    [
        (b"{not json", "application/json", 400, "malformed-body"),
        (b"", "application/json", 400, "malformed-body"),
        (b'{"version": NaN}', "application/json", 400, "malformed-body"),
        (b"\xff\xfe", "application/json", 400, "malformed-body"),
        (b"[1, 2]", "application/json", 422, "spec-invalid"),
        (b"version: 1", "text/yaml", 415, "unsupported-media-type"),
    ],
)
def test_malformed_bodies(client, content, ctype, status, slug) -> None:
    r = client.post("/certify", content=content, headers={**auth(SUBMIT), "Content-Type": ctype})
    assert_problem(r, status, slug)


def test_body_size_limit(client) -> None:
    big = toy_spec()
    big["data"]["pad"] = "x" * (70 * 1024)
    body = assert_problem(client.post("/certify", json=big, headers=auth(SUBMIT)), 413)
    assert "65536" in body["detail"]

    def chunks() -> Iterator[bytes]:  # no Content-Length: counted while reading
        yield b'{"version": 1, "pad": "'
        for _ in range(80):
            yield b"x" * 1024
        yield b'"}'

    r = client.post(
        "/certify", content=chunks(), headers={**auth(SUBMIT), "Content-Type": "application/json"}
    )
    assert_problem(r, 413, "payload-too-large")


def test_unknown_route_and_method_are_problems(client) -> None:
    assert_problem(client.get("/nope"), 404)
    assert_problem(client.put("/keys"), 405)


def test_unexpected_error_is_a_generic_500(client, monkeypatch) -> None:
    state = client.app.state.certify

    def broken() -> bool:
        raise RuntimeError("disk on fire at /var/lib/secret.db")

    monkeypatch.setattr(state.store, "ping", broken)
    body = assert_problem(client.get("/healthz"), 500, "internal")
    assert "secret" not in json.dumps(body) and body["request_id"]


# ------------------------------------------------------------------------------- queue, idempotency


def test_queue_full_is_429_with_retry_after(make_client, fake) -> None:
    c = make_client(queue_size=2)
    fake.gate.clear()
    ids = [
        c.post("/certify", json=toy_spec(seed=i), headers=auth(SUBMIT)).json()["id"] for i in (1, 2)
    ]
    r = c.post("/certify", json=toy_spec(seed=3), headers=auth(SUBMIT))
    body = assert_problem(r, 429, "queue-full")
    assert int(r.headers["retry-after"]) >= 1 and body["limit"] == 2
    assert (body["quota"], body["setting"]) == ("queue", "CERTIFY_QUEUE_SIZE")
    fake.gate.set()
    for i in ids:
        assert wait_for(c, i)["status"] == "succeeded"
    assert c.post("/certify", json=toy_spec(seed=3), headers=auth(SUBMIT)).status_code == 202


def test_a_tenant_at_its_quota_gets_429_naming_it_and_another_tenant_gets_in(
    make_client, fake
) -> None:
    """Issue 23.3: one client filling its queued quota does not lock the others out."""
    c = make_client(queue_size=8, tenant_max_queued=2, retry_after_s=7)
    fake.gate.clear()
    first = c.post("/certify", json=toy_spec(seed=1), headers=auth(SUBMIT)).json()["id"]
    assert fake.in_batches.wait(10)  # running: it does not count against the queued quota
    for seed in (2, 3):
        assert c.post("/certify", json=toy_spec(seed=seed), headers=auth(SUBMIT)).status_code == 202
    r = c.post("/certify", json=toy_spec(seed=4), headers=auth(SUBMIT))
    body = assert_problem(r, 429, "tenant-quota")
    assert (body["quota"], body["setting"], body["limit"]) == (
        "tenant_queued",
        "CERTIFY_TENANT_MAX_QUEUED",
        2,
    )
    assert r.headers["retry-after"] == "7" == str(body["retry_after"])  # no durations known yet
    assert "CERTIFY_TENANT_MAX_QUEUED" in body["detail"]
    other = c.post("/certify", json=toy_spec(seed=5), headers=auth(OTHER))
    assert other.status_code == 202, other.text  # another client's first job gets in
    fake.gate.set()
    assert wait_for(c, first)["status"] == "succeeded"


def test_idempotency_replay_conflict_and_scope(client, fake) -> None:
    h = {**auth(SUBMIT), "Idempotency-Key": "key-1"}
    first = client.post("/certify", json=toy_spec(seed=5), headers=h)
    # the same body in another key order and spacing is the same body (canonical JSON)
    same = json.dumps(dict(reversed(list(toy_spec(seed=5).items()))), indent=3)
    replay = client.post(
        "/certify", content=same, headers={**h, "Content-Type": "application/json"}
    )
    assert first.status_code == replay.status_code == 202
    assert replay.json()["id"] == first.json()["id"]
    assert replay.headers["idempotent-replayed"] == "true"
    conflict = client.post("/certify", json=toy_spec(seed=6), headers=h)
    assert_problem(conflict, 422, "idempotency-conflict")
    other = client.post(
        "/certify", json=toy_spec(seed=5), headers={**auth(OTHER), "Idempotency-Key": "key-1"}
    )
    assert other.status_code == 202 and other.json()["id"] != first.json()["id"]
    wait_for(client, first.json()["id"])
    wait_for(client, other.json()["id"], token=OTHER)
    assert sorted(fake.runs) == [5, 5]  # two jobs ran, not three
    done = client.post("/certify", json=toy_spec(seed=5), headers={**h, "Prefer": "wait=5"})
    assert done.status_code == 201  # a replay of a finished job answers its certificate


def test_idempotency_key_length_is_bounded(client) -> None:
    r = client.post(
        "/certify", json=toy_spec(), headers={**auth(SUBMIT), "Idempotency-Key": "k" * 300}
    )
    assert_problem(r, 422)


# ------------------------------------------------------------------------------- cancel


def test_cancel_running_job_stops_between_batches(client, fake) -> None:
    fake.gate.clear()
    job = client.post("/certify", json=toy_spec(), headers=auth(SUBMIT)).json()
    assert fake.in_batches.wait(5)
    r = client.post(f"/jobs/{job['id']}/cancel", headers=auth(SUBMIT))
    assert r.status_code in (200, 202) and r.json()["cancel_requested"]
    done = wait_for(client, job["id"])
    assert done["status"] == "canceled" and done["certificate_url"] is None
    assert done["progress"]["done"] < done["progress"]["total"]  # it did not run to the end
    assert_problem(client.get(f"/certificates/{job['id']}", headers=auth(SUBMIT)), 404)


def test_cancel_queued_job_never_runs(client, fake) -> None:
    fake.gate.clear()
    first = client.post("/certify", json=toy_spec(seed=1), headers=auth(SUBMIT)).json()
    second = client.post("/certify", json=toy_spec(seed=2), headers=auth(SUBMIT)).json()
    r = client.post(f"/jobs/{second['id']}/cancel", headers=auth(SUBMIT))
    assert r.status_code == 200 and r.json()["status"] == "canceled"
    fake.gate.set()
    assert wait_for(client, first["id"])["status"] == "succeeded"
    time.sleep(0.1)
    assert fake.runs == [1]
    assert client.get(f"/jobs/{second['id']}", headers=auth(SUBMIT)).json()["status"] == "canceled"


def test_cancel_finished_job_is_409(client) -> None:
    job = client.post("/certify", json=toy_spec(), headers=auth(SUBMIT)).json()
    wait_for(client, job["id"])
    assert_problem(client.post(f"/jobs/{job['id']}/cancel", headers=auth(SUBMIT)), 409)


# ------------------------------------------------------------------------------- restart, docs


def test_jobs_left_by_a_crash_are_rerun_on_start(tmp_path, fake) -> None:
    s = make_settings(tmp_path)
    s.data_dir.mkdir(parents=True, exist_ok=True)
    store = open_store(s.store_url())
    job, _ = store.create_job(
        owner="x",
        spec=toy_spec(seed=9),
        body_digest="d",
        realizations=1000,
        idempotency_key=None,
        max_pending=10,
        retry_after=1,
    )
    # it was running when its replica (a process of this machine that is gone now) died
    dead = str(ReplicaId(*this_machine(), pid=2**22 + 1, start="1"))
    store.claim_next(owner=dead, lease_s=3600, max_attempts=5)
    app = create_app(s, executor=ThreadJobExecutor(1), certify_fn=fake)
    with TestClient(app) as c:
        done = wait_for(c, job.id, token=ADMIN)
    assert done["status"] == "succeeded" and done["attempts"] == 2
    assert fake.runs == [9]


def test_metrics_count_jobs_and_durations(client) -> None:
    job = client.post("/certify", json=toy_spec(), headers=auth(SUBMIT)).json()
    wait_for(client, job["id"])
    text = client.get("/metrics").text
    assert 'certify_jobs{state="succeeded"} 1.0' in text
    assert "certify_queue_depth 0.0" in text
    assert 'certify_job_duration_seconds_count{status="succeeded"} 1.0' in text
    assert "certify_realizations_total 1000.0" in text
    assert "certify_realizations_per_second" in text
    assert 'route="/jobs/{job_id}"' in text  # labelled by template, never by id
    assert job["id"] not in text


def test_openapi_documents_the_contract(client) -> None:
    doc = client.get("/openapi.json").json()
    paths = doc["paths"]
    for path, method in [
        ("/certify", "post"),
        ("/jobs/{job_id}", "get"),
        ("/jobs/{job_id}/cancel", "post"),
        ("/jobs/{job_id}", "delete"),
        ("/certificates/{cert_id}", "get"),
        ("/certificates/{cert_id}", "delete"),
        ("/certificates/{cert_id}/replay", "post"),
        ("/certificates/{cert_id}/controller", "get"),
        ("/verify", "post"),
        ("/keys", "get"),
        ("/healthz", "get"),
        ("/metrics", "get"),
    ]:
        assert method in paths[path], (path, method)
    body = paths["/certify"]["post"]["requestBody"]["content"]["application/json"]
    example = body["examples"]["small"]["value"]
    parse_spec(example)  # the documented example is a valid spec
    assert "Spec" in doc["components"]["schemas"] and "BoundSpec" in doc["components"]["schemas"]
    # the certificate's schema is published too: resolved against the document's components it
    # is the same schema as docs/certificate.schema.json
    schemas = doc["components"]["schemas"]
    published = json.loads(SCHEMA_PATH.read_text())
    assert schemas["Statement"]["properties"].keys() == published["properties"].keys()
    for name in published["$defs"]:
        assert schemas[name] == json.loads(
            json.dumps(published["$defs"][name]).replace("#/$defs/", "#/components/schemas/")
        )
    assert "bearer" in json.dumps(doc["components"]["securitySchemes"]).lower()
    assert client.get("/docs").status_code == 200


def test_the_app_keeps_no_raw_token(client) -> None:
    state = client.app.state.certify
    assert SUBMIT not in repr(state.settings) and ADMIN not in state.settings.api_tokens
    assert SUBMIT not in repr(vars(state.auth))
    assert client.get("/jobs", headers=auth(SUBMIT)).status_code == 200  # still authenticates


class _RefusingExecutor(ThreadJobExecutor):
    """An executor whose submit fails (e.g. a cluster that went away)."""

    def submit(self, task):  # type: ignore[override]
        raise ConnectionError("scheduler unreachable")


def test_job_that_cannot_be_started_fails_instead_of_hanging(tmp_path, fake) -> None:
    s = make_settings(tmp_path)
    app = create_app(s, executor=_RefusingExecutor(1), certify_fn=fake)
    with TestClient(app, raise_server_exceptions=False) as c:
        job = c.post("/certify", json=toy_spec(), headers=auth(SUBMIT)).json()
        j = wait_for(c, job["id"], timeout=20)
        assert j["status"] == "failed"
        assert "scheduler" not in json.dumps(j["error"])  # no internals leak
