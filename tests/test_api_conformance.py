"""The API matches its OpenAPI document (issue 12, class 6), against a real ``certify serve``.

- schemathesis generates requests from ``/openapi.json`` for every operation (examples,
  coverage, fuzzing and stateful phases) and fails on any 5xx, any status, media type, header
  or body the document does not promise, a 405 whose ``Allow`` is not the documented methods,
  and an operation that answers without its token;
- every undocumented method of every path answers 405 naming all the documented ones;
- bodies that are JSON but not objects are 422 at ``/verify`` (generated with hypothesis);
- a body sent slowly is cut off with 408 at the deadline, headers sent slowly (or never) close
  the connection at theirs, an oversized header block is refused (raw sockets), and none of
  it costs the server anything;
- ``/docs`` loads nothing from outside (assets served here, a strict CSP), checked in the page
  source and in headless Chromium.
"""

from __future__ import annotations

import json
import re
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from specs import conformance_spec

from certify.statement.keys import generate_private_key, write_keypair
from service.problems import PROBLEM_JSON
from service.process import ServiceProcess
from service.routes.docs import ASSETS, DOCS_CSP

pytestmark = pytest.mark.slow

SUBMIT, ADMIN = "conformance-submit-" + "s" * 16, "conformance-admin-" + "a" * 16
BODY_TIMEOUT_S = 1.5
HEADER_TIMEOUT_S = 5.0  # = uvicorn's keep-alive: the schemathesis client's idle reuse is unaffected
#: Small limits: whatever the generator submits stays a job of a second or two.
ENV = {
    "CERTIFY_N_JOBS": "1",
    "CERTIFY_MAX_REALIZATIONS": "4000",
    "CERTIFY_MAX_GRID_POINTS": "900",
    "CERTIFY_MAX_POINTS": "60",
    "CERTIFY_MAX_RESTARTS": "2",
    "CERTIFY_MAX_VALIDATION_STARTS": "16",
    "CERTIFY_QUEUE_SIZE": "4",
    "CERTIFY_BODY_TIMEOUT_S": str(BODY_TIMEOUT_S),
    "CERTIFY_HEADER_TIMEOUT_S": str(HEADER_TIMEOUT_S),
    "CERTIFY_PROGRESS_INTERVAL_S": "0.05",
}
#: The checks the schemathesis run enforces (see `schemathesis run --help`).
CHECKS = (
    "not_a_server_error",
    "status_code_conformance",
    "content_type_conformance",
    "response_schema_conformance",
    "response_headers_conformance",
    "unsupported_method",
    "allow_header_conformance",
    "ignored_auth",
)
METHODS = ("GET", "POST", "PUT", "PATCH", "DELETE")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """A real server with one finished job, so the ids the run uses exist."""
    root = tmp_path_factory.mktemp("conformance")
    key = root / "signing.pem"
    write_keypair(key, generate_private_key())
    env = {**ENV, "CERTIFY_SIGNING_KEY": str(key)}
    with ServiceProcess(root / "data", tokens=f"submit:{SUBMIT},admin:{ADMIN}", env=env) as svc:
        h = {"Authorization": f"Bearer {SUBMIT}", "Prefer": "wait=120"}
        r = httpx.post(f"{svc.url}/certify", json=conformance_spec(), headers=h, timeout=150)
        assert r.status_code == 201, r.text
        job_id = r.headers["Link"].split("/jobs/")[1].split(">")[0]
        cert_id = r.headers["Location"].rsplit("/", 1)[1]
        svc.ids = {"job_id": job_id, "cert_id": cert_id}  # type: ignore[attr-defined]
        yield svc


def _doc(svc: ServiceProcess) -> dict:
    return httpx.get(f"{svc.url}/openapi.json").json()


def test_schemathesis_finds_no_failure(server, tmp_path: Path) -> None:
    pytest.importorskip("schemathesis")
    ids = server.ids
    config = tmp_path / "schemathesis.toml"
    config.write_text(
        "[parameters]\n" + "".join(f'{k} = "{v}"\n' for k, v in ids.items()), encoding="utf-8"
    )
    cmd = [
        sys.executable, "-m", "schemathesis.cli", "--config-file", str(config), "--no-color",
        "run", f"{server.url}/openapi.json",
        "--header", f"Authorization: Bearer {ADMIN}",
        "--checks", ",".join(CHECKS),
        "--max-examples", "25", "--seed", "12", "--workers", "1",
        "--request-timeout", "60", "--max-failures", "20",
        "--phases", "examples,coverage,fuzzing,stateful",
    ]  # fmt: skip
    started = time.monotonic()
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=400)
    elapsed = time.monotonic() - started
    tail = r.stdout[-12000:] + r.stderr[-3000:]
    assert r.returncode == 0, tail
    assert "12 selected" in r.stdout or "Operations:" in r.stdout, tail
    print(f"schemathesis: {elapsed:.1f} s")  # shown with -s; the budget is ≤ 90 s when idle


def test_every_undocumented_method_is_405_with_the_full_allow(server) -> None:
    doc = _doc(server)
    h = {"Authorization": f"Bearer {ADMIN}"}
    fill = {"{job_id}": "does-not-exist", "{cert_id}": "does-not-exist"}
    checked = 0
    for template, item in doc["paths"].items():
        documented = {m.upper() for m in item if m.upper() in METHODS}
        path = template
        for k, v in fill.items():
            path = path.replace(k, v)
        for method in sorted(set(METHODS) - documented):
            r = httpx.request(method, f"{server.url}{path}", headers=h)
            assert r.status_code == 405, (method, template, r.status_code, r.text)
            assert r.headers["content-type"] == PROBLEM_JSON
            allow = {m.strip() for m in r.headers["allow"].split(",")}
            # every documented method (GET brings HEAD), nothing else
            assert allow - {"HEAD"} == documented, (method, template, allow)
            checked += 1
    assert checked >= 20


def test_openapi_errors_are_problem_json_and_body_operations_say_so(server) -> None:
    doc = _doc(server)
    assert "HTTPValidationError" not in doc["components"]["schemas"]
    for template, item in doc["paths"].items():
        for method, op in item.items():
            responses = op["responses"]
            for status, response in responses.items():
                if int(status) >= 400:
                    assert list(response["content"]) == [PROBLEM_JSON], (method, template, status)
            assert "503" in responses
            if "requestBody" in op:
                assert {"400", "408", "413", "415", "422"} <= set(responses), (method, template)
            if op.get("security"):
                assert "401" in responses
    verify_body = doc["paths"]["/verify"]["post"]["requestBody"]["content"]["application/json"]
    assert verify_body["schema"]["type"] == "object"


_json_scalars = (
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text()
)
_non_objects = _json_scalars | st.lists(
    st.recursive(_json_scalars, lambda c: st.lists(c) | st.dictionaries(st.text(), c)),
    max_size=5,
)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(body=_non_objects)
def test_non_object_bodies_are_4xx_naming_the_body(server, body) -> None:
    data = json.dumps(body).encode()
    for path in ("/verify", "/certify"):
        r = httpx.post(
            f"{server.url}{path}",
            content=data,
            headers={"Content-Type": "application/json", "Authorization": f"Bearer {SUBMIT}"},
        )
        assert r.status_code == 422, (path, body, r.status_code, r.text)
        assert r.headers["content-type"] == PROBLEM_JSON
        fields = [e["field"] for e in r.json().get("errors", [])]
        assert fields, r.text
        if path == "/verify":
            assert fields == ["body"]


def _raw(server: ServiceProcess) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", server.port), timeout=10)
    return s


def _read_response(s: socket.socket, limit_s: float) -> bytes:
    s.settimeout(limit_s)
    chunks = []
    try:
        while True:
            chunk = s.recv(65536)
            if not chunk:
                break
            chunks.append(chunk)
    except TimeoutError:
        pass
    except ConnectionResetError:
        if not chunks:
            raise
    return b"".join(chunks)


@pytest.mark.parametrize("trickle", [False, True])
def test_a_slow_body_is_cut_off_with_408_at_the_deadline(server, trickle: bool) -> None:
    """Content-Length 1000, then (a) 10 bytes and silence, or (b) one byte every 0.2 s (each
    chunk well within any per-read timeout): both end at the one deadline on the body."""
    s = _raw(server)
    head = (
        "POST /verify HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        "Content-Length: 1000\r\n\r\n"
    )
    started = time.monotonic()
    s.sendall(head.encode() + b'{"payload"')
    if trickle:
        for _ in range(40):
            readable, _, _ = select.select([s], [], [], 0.2)
            if readable:  # the answer is there: stop writing (a write after it would reset)
                break
            s.sendall(b" ")
        answer = _read_response(s, 5)
    else:
        answer = _read_response(s, BODY_TIMEOUT_S + 5)
    elapsed = time.monotonic() - started
    s.close()
    assert answer.startswith(b"HTTP/1.1 408 "), answer[:200]
    head_part, _, body = answer.partition(b"\r\n\r\n")
    assert b"content-type: application/problem+json" in head_part.lower()
    assert b"connection: close" in head_part.lower()
    assert json.loads(body)["status"] == 408
    assert BODY_TIMEOUT_S - 0.1 <= elapsed <= BODY_TIMEOUT_S + 3.0, elapsed
    assert httpx.get(f"{server.url}/healthz").status_code == 200


@pytest.mark.parametrize("when", ["idle", "slow headers", "slow headers after a response"])
def test_slow_or_missing_headers_close_the_connection_at_the_deadline(server, when) -> None:
    """uvicorn alone would hold these connections for ever (slowloris)."""
    s = _raw(server)
    if when == "slow headers after a response":
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        first = b""
        while b'"status"' not in first:  # the whole (small) answer
            first += s.recv(65536)
        assert first.startswith(b"HTTP/1.1 200 ")
    started = time.monotonic()
    closed = False
    if when == "idle":
        closed = _read_response(s, HEADER_TIMEOUT_S + 5) == b""
    else:
        for _ in range(int(4 * (HEADER_TIMEOUT_S + 5))):
            readable, _, _ = select.select([s], [], [], 0.25)
            if readable:
                closed = s.recv(1) == b""
                break
            s.sendall(b"X")  # a header line that never ends
    elapsed = time.monotonic() - started
    s.close()
    assert closed and HEADER_TIMEOUT_S - 0.2 <= elapsed <= HEADER_TIMEOUT_S + 3, (closed, elapsed)


@pytest.mark.parametrize("size", [20 * 1024, 200 * 1024])
def test_an_oversized_header_block_is_refused(server, size: int) -> None:
    """20 KiB of headers arrive in one read (uvicorn's h11 limit only bounds an incomplete
    block): the middleware answers 431. 200 KiB overflow h11's buffer first: uvicorn answers
    400 and drops the connection (the unread rest may reset it before the answer is read)."""
    s = _raw(server)
    answer = b""
    try:
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * size + b"\r\n\r\n")
        answer = _read_response(s, 5)
    except ConnectionResetError:
        assert size > 64 * 1024  # only a block too large for h11's buffer is dropped unanswered
    s.close()
    if answer or size <= 64 * 1024:
        status = int(answer.split(b" ", 2)[1]) if answer else 0
        assert status == (431 if size <= 64 * 1024 else 400), answer[:300]
    assert httpx.get(f"{server.url}/healthz").status_code == 200


def test_a_body_over_the_cap_is_413(server) -> None:
    r = httpx.post(
        f"{server.url}/verify",
        content=b"[" * (8 * 1024 * 1024 + 1),
        headers={"Content-Type": "application/json"},
    )
    assert r.status_code == 413 and r.headers["content-type"] == PROBLEM_JSON


def test_docs_load_only_local_assets_under_a_strict_csp(server) -> None:
    r = httpx.get(f"{server.url}/docs")
    assert r.status_code == 200
    assert r.headers["content-security-policy"] == DOCS_CSP
    assert "'unsafe-inline'" not in DOCS_CSP.split("script-src")[1].split(";")[0]
    assert r.headers["x-content-type-options"] == "nosniff"
    page = r.text
    assert "://" not in page  # no absolute URL at all: nothing from another origin
    scripts = re.findall(r"<script([^>]*)>(.*?)</script>", page, re.S)
    assert scripts and all('src="' in attrs and not body.strip() for attrs, body in scripts)
    urls = re.findall(r'(?:src|href)="([^"]+)"', page)
    assert sorted(u.rsplit("/", 1)[1] for u in urls) == sorted(ASSETS)
    for url in urls:
        a = httpx.get(f"{server.url}{url}")
        assert a.status_code == 200 and len(a.content) > 100, url
        assert a.headers["content-type"].split(";")[0] in ("text/javascript", "text/css")
        assert a.headers["x-content-type-options"] == "nosniff"
    assert httpx.get(f"{server.url}/docs/assets/../openapi.json").status_code == 404
    assert httpx.get(f"{server.url}/docs/assets/index.html").status_code == 404
    assert httpx.get(f"{server.url}/redoc").status_code == 404
    # the JSON API's own default policy
    j = httpx.get(f"{server.url}/healthz").headers
    assert j["content-security-policy"].startswith("default-src 'none'")
    assert j["x-frame-options"] == "DENY" and j["x-content-type-options"] == "nosniff"


def test_docs_render_in_chromium_with_no_violation_and_no_foreign_request(server) -> None:
    from browser import Browser
    from system_deps import require_chromium

    require_chromium()
    with Browser(timeout=60) as browser:
        tab = browser.page(1280, 900)
        browser.call(
            "Page.addScriptToEvaluateOnNewDocument",
            tab.session,
            source="window.__csp = []; document.addEventListener('securitypolicyviolation', "
            "e => window.__csp.push(e.violatedDirective + ' ' + e.blockedURI));",
        )
        tab.goto(f"{server.url}/docs")
        deadline = time.monotonic() + 30
        title = None
        while time.monotonic() < deadline:
            title = tab.evaluate(
                "(document.querySelector('.swagger-ui .info .title') || {}).textContent || null"
            )
            ops = tab.evaluate("document.querySelectorAll('.opblock').length")
            if title and ops:
                break
            time.sleep(0.2)
        assert title and "funnel-certify" in title, title
        assert ops >= 12, ops
        assert tab.evaluate("window.__csp") == []
        assert tab.exceptions() == []
        foreign = [u for u in tab.requests() if not u.startswith(server.url)]
        assert foreign == [] or all(u.startswith("data:") for u in foreign), foreign
