"""Large bodies cannot starve the event loop (issue 23 §1), against the real server.

Without a token, ``POST /verify`` takes at most CERTIFY_MAX_OPEN_BODY_BYTES (413 naming it,
before the body is read); beyond CERTIFY_MAX_LARGE_BODIES large bodies at once the next one is
answered 503 ``server-busy`` with Retry-After before it is read; and under a flood of large
bodies ``/healthz`` answers within 1 s (before the fix: 4.9–13 s, benchmarks/verify_flood.py).
"""

from __future__ import annotations

import asyncio
import json
import socket
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import httpx
import pytest

from service.process import ServiceProcess

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
from verify_flood import flood, flood_body

TOKEN = "verify-flood-token-000000000"
MIB = 1024 * 1024
OPEN_CAP = 4 * MIB  # the default CERTIFY_MAX_OPEN_BODY_BYTES


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    data = tmp_path_factory.mktemp("flood")
    with ServiceProcess(data, tokens=f"submit:{TOKEN}", env={"CERTIFY_LOG_LEVEL": "warning"}) as s:
        yield s


def _connect(url: str, length: int, token: str | None = None) -> socket.socket:
    """A connection that has sent the headers of ``POST /verify`` with ``Content-Length``."""
    port = int(url.rsplit(":", 1)[1])
    sock = socket.create_connection(("127.0.0.1", port), timeout=30)
    auth = f"Authorization: Bearer {token}\r\n" if token else ""
    sock.sendall(
        f"POST /verify HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
        f"Content-Length: {length}\r\n{auth}\r\n".encode()
    )
    return sock


def _answer(sock: socket.socket) -> tuple[int, dict[str, str], dict]:
    """Status, headers and JSON body of the answer (the server closes the connection)."""
    data = b""
    while chunk := sock.recv(65536):
        data += chunk
        head, sep, rest = data.partition(b"\r\n\r\n")
        if sep:
            lines = head.decode("latin-1").split("\r\n")
            headers = {k.lower(): v.strip() for k, _, v in (x.partition(":") for x in lines[1:])}
            if len(rest) >= int(headers.get("content-length", "0")):
                sock.close()
                return int(lines[0].split()[1]), headers, json.loads(rest)
    raise AssertionError(f"no answer: {data[:200]!r}")


def test_a_body_without_a_token_over_the_open_cap_is_413_naming_the_limit(server) -> None:
    status, headers, body = _answer(_connect(server.url, OPEN_CAP + 1))  # no body sent at all
    assert status == 413, body
    assert headers["content-type"].startswith("application/problem+json")
    assert body["type"].endswith("/payload-too-large")
    assert body["limit"] == OPEN_CAP and body["setting"] == "CERTIFY_MAX_OPEN_BODY_BYTES"
    assert str(OPEN_CAP) in body["detail"] and "CERTIFY_MAX_OPEN_BODY_BYTES" in body["detail"]
    # with a token the same size is within CERTIFY_MAX_BODY_BYTES (8 MiB): not refused
    big = flood_body(OPEN_CAP + 1)
    r = httpx.post(
        server.url + "/verify",
        content=big,
        headers={"Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"},
        timeout=120,
    )
    assert r.status_code == 200 and r.json()["valid"] is False, r.text


def test_beyond_the_large_body_slots_the_next_is_503_with_retry_after(server) -> None:
    size = MIB
    body = flood_body(size)
    holders = [_connect(server.url, len(body)) for _ in range(2)]  # CERTIFY_MAX_LARGE_BODIES
    for h in holders:
        h.sendall(body[: size // 2])  # half sent: each holds its slot while it reads
    try:
        time.sleep(1.0)  # let the server read both holders' headers before any probe
        probe = flood_body(100 * 1024)  # large too (over 64 KiB), and sent whole
        deadline = time.monotonic() + 20
        while True:  # the holders are admitted as soon as the server reads their headers
            sock = _connect(server.url, len(probe))
            sock.sendall(probe)
            status, headers, problem = _answer(sock)
            if status == 503 or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        assert status == 503, problem
        assert problem["type"].endswith("/server-busy")
        assert int(headers["retry-after"]) >= 1 and problem["retry_after"] >= 1
        assert problem["limit"] == 2 and problem["setting"] == "CERTIFY_MAX_LARGE_BODIES"
        assert headers["content-type"].startswith("application/problem+json")
        for h in holders:
            h.sendall(body[size // 2 :])
        for h in holders:  # each parsed in a worker process and answered
            status, _, answer = _answer(h)
            assert status == 200 and answer["valid"] is False, answer
    finally:
        for h in holders:
            h.close()
    sock = _connect(server.url, len(probe))
    sock.sendall(probe)
    status, _, answer = _answer(sock)  # the slots are free again
    assert status == 200 and answer["valid"] is False, answer


@pytest.mark.slow
def test_healthz_answers_within_a_second_under_a_flood_of_large_bodies(server) -> None:
    latencies: list[float] = []
    statuses: Counter[int] = Counter()
    done = threading.Event()

    def poll() -> None:
        with httpx.Client(timeout=30) as c:
            while not done.is_set():
                t0 = time.perf_counter()
                statuses[c.get(server.url + "/healthz").status_code] += 1
                latencies.append(time.perf_counter() - t0)
                done.wait(0.05)

    poller = threading.Thread(target=poll)
    poller.start()
    try:
        with_token = asyncio.run(flood(server.url, flood_body(int(7.5 * MIB)), 12, 1, TOKEN))
        anonymous = asyncio.run(flood(server.url, flood_body(int(3.5 * MIB)), 12, 1, None))
    finally:
        done.set()
        poller.join()
    assert set(with_token) | set(anonymous) <= {200, 503}, (with_token, anonymous)
    assert with_token[200] >= 1 and anonymous[200] >= 1
    assert statuses == Counter({200: len(latencies)})
    assert max(latencies) < 1.0, sorted(latencies)[-5:]


@pytest.mark.slow
def test_the_body_workers_exit_when_the_server_is_killed(tmp_path) -> None:
    from service.process import session_processes

    svc = ServiceProcess(tmp_path, tokens=f"submit:{TOKEN}").start()
    try:
        probe = flood_body(100 * 1024)
        sock = _connect(svc.url, len(probe))
        sock.sendall(probe)
        assert _answer(sock)[0] == 200  # parsed in a body worker: the pool is running
        assert svc.proc is not None
        session = svc.proc.pid
        svc.kill()  # SIGKILL of the server alone
        deadline = time.monotonic() + 10
        while session_processes(session) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert session_processes(session) == []
    finally:
        svc.stop()
