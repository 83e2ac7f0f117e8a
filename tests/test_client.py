"""The SDK against a scripted service (httpx.MockTransport): retries, backoff, Retry-After,
idempotency keys across retries, typed errors, progress, and verification against /keys.

Every test runs twice: against :class:`Client` and against :class:`AsyncClient` (driven to
completion on one event loop), so the generated twin and its source are both checked."""

from __future__ import annotations

import asyncio
import base64
import inspect
import json
from collections.abc import Callable
from datetime import UTC, datetime, timedelta
from email.utils import format_datetime
from typing import Any

import httpx
import pytest

from certify.base.errors import CanceledError, SignatureMismatchError, SpecError
from certify.sdk.client import (
    AsyncClient,
    AuthError,
    Client,
    JobCanceledError,
    JobFailedError,
    NotFoundError,
    RateLimitedError,
    RequestRejectedError,
    RetryPolicy,
    ServiceError,
    ServiceUnavailableError,
    SpecRejectedError,
    WaitTimeoutError,
    parse_retry_after,
)
from certify.statement import attest
from certify.statement.keys import KeyRing, generate_private_key

SPEC = {"version": 1, "montecarlo": {"seed": 4}}
PROBLEM = "application/problem+json"


def signed_envelope(key) -> dict[str, Any]:
    statement = attest.build_statement(
        data={"x": [[1.0]]}, spec=SPEC, predicate={"probabilistic_bound": {"successes": 7}}
    )
    return attest.sign_statement(statement, key)


def job(status: str, stage: str | None = None, done: int = 0, total: int = 0, **kw) -> dict:
    body = {
        "id": "j1",
        "status": status,
        "progress": {"stage": stage, "done": done, "total": total},
        "error": None,
        "certificate_url": "/certificates/j1" if status == "succeeded" else None,
        "attempts": 1,
    }
    body.update(kw)
    return body


class Scripted:
    """A MockTransport handler: per (method, path) a list of answers, served in order (the last
    one repeats). Records every request."""

    def __init__(self, routes: dict[tuple[str, str], list[Any]]) -> None:
        self.routes = routes
        self.requests: list[httpx.Request] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        answers = self.routes[(request.method, request.url.path)]
        answer = answers.pop(0) if len(answers) > 1 else answers[0]
        if isinstance(answer, Exception):
            raise answer
        if callable(answer):
            return answer(request)
        return answer

    def sent(self, method: str, path: str) -> list[httpx.Request]:
        return [r for r in self.requests if r.method == method and r.url.path == path]


def ok(body: Any, status: int = 200, **headers: str) -> httpx.Response:
    return httpx.Response(status, json=body, headers=headers)


def problem(status: int, slug: str, detail: str = "x", **extra: Any) -> httpx.Response:
    headers = {k.replace("_", "-"): v for k, v in extra.pop("headers", {}).items()}
    body = {
        "type": f"https://funnel-certify.dev/problems/{slug}",
        "title": slug,
        "status": status,
        "detail": detail,
        **extra,
    }
    return httpx.Response(
        status, content=json.dumps(body), headers={"content-type": PROBLEM, **headers}
    )


@pytest.fixture(scope="module")
def key():
    return generate_private_key()


class Blocking:
    """An AsyncClient whose coroutines run to completion on its own event loop, so the same
    test body drives either client."""

    def __init__(self, client: AsyncClient) -> None:
        self._client = client
        self._loop = asyncio.new_event_loop()

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._client, name)
        if not inspect.iscoroutinefunction(attr):
            return attr
        return lambda *a, **kw: self._loop.run_until_complete(attr(*a, **kw))

    def __enter__(self) -> Blocking:
        return self

    def __exit__(self, *exc: object) -> None:
        self._loop.run_until_complete(self._client.aclose())
        self._loop.close()


def make_client(flavour: str, base_url: str, sleep: Callable[[float], None], **kw) -> Any:
    if flavour == "sync":
        return Client(base_url, sleep=sleep, **kw)
    transport = kw.pop("transport", None)

    async def asleep(seconds: float) -> None:
        sleep(seconds)

    return Blocking(
        AsyncClient(
            base_url,
            sleep=asleep,
            transport=None if transport is None else httpx.MockTransport(transport.handler),
            **kw,
        )
    )


@pytest.fixture(params=["sync", "async"])
def flavour(request) -> str:
    return request.param


@pytest.fixture
def client_for(flavour) -> Callable[..., Any]:
    def build(handler: Callable, sleeps: list[float] | None = None, **kw) -> Any:
        record = sleeps if sleeps is not None else []
        return make_client(
            flavour,
            "http://svc.test",
            record.append,
            token="tok",
            transport=httpx.MockTransport(handler),
            retry=kw.pop("retry", RetryPolicy(attempts=4, backoff=0.5, jitter=False)),
            **kw,
        )

    return build


def routes_ok(key) -> dict:
    return {
        ("POST", "/certify"): [ok(job("queued"), 202, location="/jobs/j1")],
        ("GET", "/jobs/j1"): [
            ok(job("running", "fit", 0, 2)),
            ok(job("running", "montecarlo", 500, 1000)),
            ok(job("running", "montecarlo", 500, 1000)),
            ok(job("succeeded", "done", 1, 1)),
        ],
        ("GET", "/certificates/j1"): [ok(signed_envelope(key))],
        ("GET", "/keys"): [ok(KeyRing(key).jwks())],
    }


# ------------------------------------------------------------------------------------ certify


def test_certify_polls_reports_progress_and_verifies(key, client_for) -> None:
    svc = Scripted(routes_ok(key))
    seen: list[tuple[str, int, int]] = []
    with client_for(svc) as c:
        done = c.certify(SPEC, poll_interval=0.5, progress=lambda *a: seen.append(a))
    assert done.job_id == "j1" and done.keyid == KeyRing(key).keyid
    assert done.statement["predicate"]["probabilistic_bound"]["successes"] == 7
    assert done.envelope["signatures"][0]["keyid"] == done.keyid
    assert seen == [("fit", 0, 2), ("montecarlo", 500, 1000), ("done", 1, 1)]  # changes only
    post = svc.sent("POST", "/certify")[0]
    assert json.loads(post.content) == SPEC
    assert post.headers["authorization"] == "Bearer tok"
    assert len(post.headers["idempotency-key"]) >= 32


def test_certificate_signed_by_another_key_is_rejected(key, client_for) -> None:
    routes = routes_ok(key)
    routes[("GET", "/keys")] = [ok(KeyRing(generate_private_key()).jwks())]
    with client_for(Scripted(routes)) as c, pytest.raises(SignatureMismatchError):
        c.certify(SPEC, poll_interval=0.01)


def test_tampered_certificate_is_rejected(key, client_for) -> None:
    env = signed_envelope(key)
    statement = json.loads(attest.b64decode_any(env["payload"]))
    statement["predicate"]["probabilistic_bound"]["successes"] = 8
    env["payload"] = base64.b64encode(attest.canonical_json(statement)).decode()
    routes = routes_ok(key)
    routes[("GET", "/certificates/j1")] = [ok(env)]
    with client_for(Scripted(routes)) as c, pytest.raises(SignatureMismatchError):
        c.certify(SPEC, poll_interval=0.01)


def test_wait_false_returns_the_job(key, client_for) -> None:
    with client_for(Scripted(routes_ok(key))) as c:
        j = c.certify(SPEC, wait=False)
    assert j.id == "j1" and j.status == "queued" and not j.terminal


def test_prefer_wait_201_is_verified(key, client_for) -> None:
    routes = routes_ok(key)
    routes[("POST", "/certify")] = [ok(signed_envelope(key), 201, location="/certificates/j9")]
    svc = Scripted(routes)
    with client_for(svc) as c:
        done = c.submit(SPEC, prefer_wait=5)
    assert done.job_id == "j9" and done.keyid == KeyRing(key).keyid
    assert svc.sent("POST", "/certify")[0].headers["prefer"] == "wait=5"


def test_failed_canceled_and_timeout(key, client_for) -> None:
    err = {"type": "https://funnel-certify.dev/problems/infeasible", "detail": "X_b too small"}
    routes = routes_ok(key)
    routes[("GET", "/jobs/j1")] = [ok(job("failed", error=err))]
    with client_for(Scripted(routes)) as c, pytest.raises(JobFailedError) as e:
        c.certify(SPEC)
    assert "X_b too small" in str(e.value) and e.value.job.error == err

    routes[("GET", "/jobs/j1")] = [ok(job("canceled"))]
    with client_for(Scripted(routes)) as c, pytest.raises(JobCanceledError) as e2:
        c.certify(SPEC)
    assert isinstance(e2.value, CanceledError)

    routes[("GET", "/jobs/j1")] = [ok(job("running", "montecarlo", 1, 9))]
    with client_for(Scripted(routes)) as c, pytest.raises(WaitTimeoutError) as e3:
        c.certify(SPEC, timeout=0.0)
    assert e3.value.job.status == "running"


# ------------------------------------------------------------------------------------ retries


def test_retries_5xx_and_connection_errors_with_one_idempotency_key(key, client_for) -> None:
    routes = routes_ok(key)
    routes[("POST", "/certify")] = [
        httpx.ConnectError("refused"),
        problem(503, "unavailable"),
        problem(500, "internal"),
        ok(job("queued"), 202),
    ]
    svc = Scripted(routes)
    sleeps: list[float] = []
    with client_for(svc, sleeps) as c:
        c.certify(SPEC, wait=False)
    posts = svc.sent("POST", "/certify")
    assert len(posts) == 4
    assert len({p.headers["idempotency-key"] for p in posts}) == 1  # one key, every retry
    assert sleeps == [0.5, 1.0, 2.0]  # backoff · 2^k


def test_each_call_gets_its_own_idempotency_key(key, client_for) -> None:
    svc = Scripted(routes_ok(key))
    with client_for(svc) as c:
        c.certify(SPEC, wait=False)
        c.certify(SPEC, wait=False)
        c.certify(SPEC, wait=False, idempotency_key="mine")
    keys = [p.headers["idempotency-key"] for p in svc.sent("POST", "/certify")]
    assert keys[0] != keys[1] and keys[2] == "mine"


def test_backoff_is_capped_and_jittered() -> None:
    policy = RetryPolicy(backoff=1.0, max_backoff=4.0, jitter=False)
    assert [policy.delay(k, None) for k in range(5)] == [1.0, 2.0, 4.0, 4.0, 4.0]
    jittered = RetryPolicy(backoff=1.0, max_backoff=4.0)
    for k in range(5):
        d = jittered.delay(k, None)
        assert 0.5 * min(4.0, 2.0**k) <= d <= min(4.0, 2.0**k)


def test_429_honours_retry_after(key, client_for) -> None:
    routes = routes_ok(key)
    routes[("POST", "/certify")] = [
        problem(429, "queue-full", headers={"Retry-After": "7"}),
        ok(job("queued"), 202),
    ]
    sleeps: list[float] = []
    with client_for(Scripted(routes), sleeps) as c:
        c.certify(SPEC, wait=False)
    assert sleeps == [7.0]


def test_429_until_the_end_is_rate_limited(key, client_for) -> None:
    routes = routes_ok(key)
    routes[("POST", "/certify")] = [problem(429, "queue-full", headers={"Retry-After": "3"})]
    sleeps: list[float] = []
    with client_for(Scripted(routes), sleeps) as c, pytest.raises(RateLimitedError) as e:
        c.certify(SPEC)
    assert e.value.retry_after == 3.0 and isinstance(e.value, ServiceUnavailableError)
    assert sleeps == [3.0, 3.0, 3.0]  # 4 attempts, 3 waits


def test_unreachable_service_is_service_unavailable(client_for) -> None:
    sleeps: list[float] = []
    svc = Scripted({("GET", "/healthz"): [httpx.ConnectError("connection refused")]})
    with client_for(svc, sleeps) as c, pytest.raises(ServiceUnavailableError) as e:
        c.health()
    assert "svc.test" in str(e.value) and len(svc.requests) == 4 and len(sleeps) == 3


def test_unreachable_real_port(flavour) -> None:
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    c = make_client(
        flavour, f"http://127.0.0.1:{port}", lambda s: None, retry=RetryPolicy(attempts=2)
    )
    with c, pytest.raises(ServiceUnavailableError):
        c.certify(SPEC)


@pytest.mark.parametrize(
    ("make_response", "error"),
    [
        (lambda: problem(401, "unauthorized"), AuthError),
        (lambda: problem(403, "forbidden"), AuthError),
        (lambda: problem(404, "not-found"), NotFoundError),
        (lambda: problem(413, "payload-too-large"), RequestRejectedError),
        (lambda: problem(422, "idempotency-conflict"), RequestRejectedError),
        (lambda: problem(400, "malformed-body"), RequestRejectedError),
    ],
)
def test_client_errors_are_typed_and_not_retried(key, make_response, error, client_for) -> None:
    routes = routes_ok(key)
    response = make_response()
    routes[("POST", "/certify")] = [response]
    svc = Scripted(routes)
    with client_for(svc) as c, pytest.raises(error) as e:
        c.certify(SPEC)
    assert len(svc.requests) == 1 and e.value.status == response.status_code
    assert e.value.problem["status"] == response.status_code


def test_spec_rejection_lists_the_fields(key, client_for) -> None:
    errors = [
        {"field": "noise_std", "message": "use a larger value"},
        {"field": "a.b", "message": "m"},
    ]
    routes = routes_ok(key)
    routes[("POST", "/certify")] = [problem(422, "spec-invalid", errors=errors)]
    with client_for(Scripted(routes)) as c, pytest.raises(SpecRejectedError) as e:
        c.certify(SPEC)
    assert isinstance(e.value, SpecError) and isinstance(e.value, ServiceError)
    assert [(p.field, p.message) for p in e.value.problems] == [
        ("noise_std", "use a larger value"),
        ("a.b", "m"),
    ]


def test_parse_retry_after_forms() -> None:
    now = datetime(2026, 1, 1, tzinfo=UTC)
    assert parse_retry_after("12") == 12.0
    assert parse_retry_after(format_datetime(now + timedelta(seconds=30), usegmt=True), now) == 30
    assert parse_retry_after(format_datetime(now - timedelta(seconds=30), usegmt=True), now) == 0
    assert parse_retry_after("soon") is None and parse_retry_after(None) is None


def test_retry_after_is_capped(key, client_for) -> None:
    routes = routes_ok(key)
    routes[("POST", "/certify")] = [
        problem(503, "x", headers={"Retry-After": "86400"}),
        ok(job("queued"), 202),
    ]
    sleeps: list[float] = []
    policy = RetryPolicy(attempts=2, max_retry_after=60.0, jitter=False)
    with client_for(Scripted(routes), sleeps, retry=policy) as c:
        c.certify(SPEC, wait=False)
    assert sleeps == [60.0]


def test_cancel_verify_keys(key, client_for) -> None:
    env = signed_envelope(key)
    svc = Scripted(
        {
            ("POST", "/jobs/j1/cancel"): [ok(job("running", cancel_requested=True), 202)],
            ("POST", "/verify"): [ok({"valid": True, "keyid": "k", "statement": {"a": 1}})],
            ("GET", "/keys"): [ok(KeyRing(key).jwks())],
        }
    )
    with client_for(svc) as c:
        assert c.cancel("j1").cancel_requested
        v = c.verify(env)
        assert v.valid and v.keyid == "k"
        assert c.keys()["keys"][0]["kid"] == KeyRing(key).keyid
        c.keys()
    assert json.loads(svc.sent("POST", "/verify")[0].content) == env
    assert len(svc.sent("GET", "/keys")) == 1  # cached


# ------------------------------------------------------------------------------------ async


def test_async_client_mirrors_the_sync_one(key) -> None:
    routes = routes_ok(key)
    routes[("POST", "/certify")] = [problem(502, "bad-gateway"), ok(job("queued"), 202)]
    svc = Scripted(routes)
    sleeps: list[float] = []

    async def record(d: float) -> None:
        sleeps.append(d)

    async def main() -> Any:
        async with AsyncClient(
            "http://svc.test",
            token="tok",
            transport=httpx.MockTransport(svc),
            sleep=record,
            retry=RetryPolicy(attempts=3, backoff=0.25, jitter=False),
        ) as c:
            seen: list[tuple] = []
            done = await c.certify(SPEC, poll_interval=0.5, progress=lambda *a: seen.append(a))
            return done, seen

    done, seen = asyncio.run(main())
    assert done.keyid == KeyRing(key).keyid and done.job_id == "j1"
    assert seen[-1] == ("done", 1, 1)
    posts = svc.sent("POST", "/certify")
    assert (
        len(posts) == 2
        and posts[0].headers["idempotency-key"] == posts[1].headers["idempotency-key"]
    )
    assert sleeps[0] == 0.25


# ------------------------------------------------------------------------------- one source


def test_the_sync_client_is_generated_from_the_async_source() -> None:
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    check = subprocess.run(
        [sys.executable, str(root / "tools" / "unasync.py"), "--check"],
        capture_output=True,
        text=True,
    )
    assert check.returncode == 0, check.stderr


def test_both_clients_have_the_same_methods_and_signatures() -> None:
    def public(cls: type) -> dict[str, inspect.Signature]:
        return {
            name: inspect.signature(f)
            for name, f in vars(cls).items()
            if callable(f) and not name.startswith("_")
        }

    sync, asyn = public(Client), public(AsyncClient)
    assert set(sync) - {"close"} == set(asyn) - {"aclose"}
    for name in set(sync) - {"close"}:
        assert list(sync[name].parameters) == list(asyn[name].parameters), name
        assert inspect.iscoroutinefunction(getattr(AsyncClient, name)), name


# ------------------------------------------------------------------------------------ datasets

DATASET = {
    "id": "sha256:" + "c" * 64,
    "rows": 1,
    "n": 1,
    "m": 0,
    "form": "x_y",
    "encoding": "json",
    "bytes": 21,
    "created": "2026-01-01T00:00:00.000Z",
}


def test_datasets_upload_reference_read_delete(client_for, tmp_path) -> None:
    data = {"x": [[1.0]], "y": [[2.0]]}
    svc = Scripted(
        {
            # a 503 first: the upload is idempotent by content, so it is simply retried
            ("POST", "/datasets"): [problem(503, "store-unavailable"), ok(DATASET, 201)],
            ("GET", f"/datasets/{DATASET['id']}"): [ok({**DATASET, "data": data})],
            ("GET", "/datasets"): [ok({"datasets": [DATASET], "count": 1})],
            ("DELETE", f"/datasets/{DATASET['id']}"): [httpx.Response(204)],
        }
    )
    with client_for(svc) as c:
        assert c.upload_dataset(data) == DATASET["id"]
        sent = svc.sent("POST", "/datasets")
        assert len(sent) == 2 and all(json.loads(r.content) == data for r in sent)
        csv = tmp_path / "d.csv"
        csv.write_text("x1,y1\n1,2\n")
        c.upload_dataset(csv)
        assert json.loads(svc.sent("POST", "/datasets")[-1].content) == {"csv": "x1,y1\n1,2\n"}
        spec = {"version": 1, "data": data, "noise_std": 0.1}
        assert c.with_dataset(spec) == {**spec, "data": {"dataset": DATASET["id"]}}
        by_ref = {**spec, "data": {"dataset": DATASET["id"]}}
        before = len(svc.sent("POST", "/datasets"))
        assert c.with_dataset(by_ref) == by_ref and len(svc.sent("POST", "/datasets")) == before
        info = c.dataset(DATASET["id"], include_data=True)
        assert info.data == data and info.rows == 1 and info.form == "x_y"
        assert svc.sent("GET", f"/datasets/{DATASET['id']}")[0].url.params["include"] == "data"
        assert [d.id for d in c.datasets(limit=5)] == [DATASET["id"]]
        c.delete_dataset(DATASET["id"])
        assert len(svc.sent("DELETE", f"/datasets/{DATASET['id']}")) == 1


@pytest.mark.parametrize(
    "answer,uploaded",
    [
        (ok(DATASET, 201), True),
        (problem(404, "about:blank"), False),  # a service without /datasets
        (problem(409, "dataset-quota", setting="CERTIFY_MAX_DATASETS"), False),
    ],
)
def test_certify_submit_refers_to_the_uploaded_data(answer, uploaded) -> None:
    from certify import cli_commands

    svc = Scripted({("POST", "/datasets"): [answer]})
    notes: list[str] = []
    console = type("C", (), {"info": notes.append, "warn": notes.append})()
    spec = {"version": 1, "data": {"x": [[1.0]], "y": [[2.0]]}}
    with Client("http://svc.test", transport=httpx.MockTransport(svc)) as c:
        sent = cli_commands._by_reference(c, spec, console)
    assert (sent["data"] == {"dataset": DATASET["id"]}) is uploaded
    assert (sent == spec) is not uploaded and bool(notes) is not uploaded
