"""A flood of large ``POST /verify`` bodies against the real server (issue 23 §1): does
``/healthz`` still answer, and how much memory does the server take?

Starts ``certify serve`` on 127.0.0.1 (SQLite store, one worker), then sends ``--clients``
concurrent clients, each posting ``--rounds`` JSON bodies of ``--mib`` MiB (an envelope-shaped
object padded with an array of numbers, as costly to parse per byte as a certificate's rows).
Meanwhile a thread polls ``GET /healthz`` every 50 ms. Prints, per flood, the answers by
status, the healthz latency (max, p95; goal ≤ 1 s), and the server's RSS (peak sampled during
the flood, and the kernel's high-water mark VmHWM). Two floods: without a token (anyone can
send it), again without one but with bodies under the open cap (``--open-mib``), and with a
submit token (``--no-auth-flood`` skips that one).

    .venv/bin/python benchmarks/verify_flood.py                     # 16 clients × 2 × 7.5 MiB
    .venv/bin/python benchmarks/verify_flood.py --clients 12 --rounds 1
    .venv/bin/python benchmarks/verify_flood.py --quick             # 4 clients × 2 MiB
    PYTHONPATH=/path/to/old/checkout .venv/bin/python benchmarks/verify_flood.py   # "before"
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import tempfile
import threading
import time
import uuid
from collections import Counter
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import httpx
import numpy as np

from service.process import ServiceProcess

MIB = 1024 * 1024


def flood_body(size: int) -> bytes:
    """A JSON object of about ``size`` bytes shaped like an envelope plus an array of floats."""
    row = b"[0.8055989350506487, 2.2918346882409595, -1.208451596251506, -3.8615241519361705],"
    head = b'{"payloadType": "application/vnd.in-toto+json", "payload": "", "signatures": [],'
    n = max(1, (size - len(head) - 16) // len(row))
    return head + b'"rows": [' + row * (n - 1) + row[:-1] + b"]}"


def rss_mb(pid: int, field: str = "VmRSS") -> float:
    """A memory figure of ``/proc/PID/status`` in MB (VmRSS now, VmHWM the peak)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def children(pid: int) -> list[int]:
    """The child processes of ``pid`` (its job workers and body-parsing workers)."""
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        with contextlib.suppress(OSError):
            out += [int(c) for c in (task / "children").read_text().split()]
    return out


class Watcher(threading.Thread):
    """Polls /healthz (one request at a time, timeout 30 s) and samples the server's RSS."""

    def __init__(self, url: str, pid: int) -> None:
        super().__init__(daemon=True)
        self.url, self.pid = url, pid
        self.latencies: list[float] = []
        self.statuses: Counter[int] = Counter()
        self.rss_peak = 0.0
        self.rss_children_peak = 0.0
        self.done = threading.Event()

    def run(self) -> None:
        with httpx.Client(timeout=30) as c:
            while not self.done.is_set():
                t0 = time.perf_counter()
                try:
                    self.statuses[c.get(self.url + "/healthz").status_code] += 1
                except httpx.HTTPError:
                    self.statuses[0] += 1
                self.latencies.append(time.perf_counter() - t0)
                self.rss_peak = max(self.rss_peak, rss_mb(self.pid))
                kids = sum(rss_mb(c) for c in children(self.pid))
                self.rss_children_peak = max(self.rss_children_peak, kids)
                self.done.wait(0.05)


async def post(url: str, body: bytes, token: str | None) -> int | str:
    """``POST /verify`` on a connection of its own, reading the answer while sending, as a
    client must to see an answer that comes before the whole body (413, 503): the status, or
    the name of the error that ended the connection first."""
    u = urlparse(url)
    reader, writer = await asyncio.open_connection(u.hostname, u.port)
    auth = f"Authorization: Bearer {token}\r\n" if token else ""
    head = (
        f"POST /verify HTTP/1.1\r\nHost: {u.hostname}\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(body)}\r\nConnection: close\r\n{auth}\r\n"
    )

    async def send() -> None:
        writer.write(head.encode())
        for i in range(0, len(body), 256 * 1024):
            writer.write(body[i : i + 256 * 1024])
            await writer.drain()

    sender = asyncio.ensure_future(send())
    try:
        line = await asyncio.wait_for(reader.readline(), 120)
        return int(line.split()[1]) if line else "closed"
    except (OSError, IndexError, ValueError) as e:
        return type(e).__name__
    finally:
        sender.cancel()
        with contextlib.suppress(BaseException):
            await sender
        writer.close()


async def flood(url: str, body: bytes, clients: int, rounds: int, token: str | None) -> Counter:
    answers: Counter[Any] = Counter()

    async def client() -> None:
        for _ in range(rounds):
            answers[await post(url, body, token)] += 1

    await asyncio.gather(*(client() for _ in range(clients)))
    return answers


def run_flood(
    svc: ServiceProcess, body: bytes, args: argparse.Namespace, token: str | None
) -> dict:
    assert svc.proc is not None
    watcher = Watcher(svc.url, svc.proc.pid)
    watcher.start()
    time.sleep(0.3)  # a few idle polls first
    t0 = time.perf_counter()
    answers = asyncio.run(flood(svc.url, body, args.clients, args.rounds, token))
    seconds = time.perf_counter() - t0
    watcher.done.set()
    watcher.join()
    lat = np.asarray(watcher.latencies) * 1000
    return {
        "answers": dict(sorted((str(k), v) for k, v in answers.items())),
        "flood_seconds": seconds,
        "healthz_polls": len(lat),
        "healthz_statuses": dict(watcher.statuses),
        "healthz_ms_max": float(lat.max()),
        "healthz_ms_p95": float(np.percentile(lat, 95)),
        "rss_mb_peak_sampled": watcher.rss_peak,
        "rss_mb_hwm": rss_mb(svc.proc.pid, "VmHWM"),
        "rss_mb_children_peak_sampled": watcher.rss_children_peak,
    }


def summary(name: str, r: dict) -> str:
    answers = ", ".join(f"{v} × {k}" for k, v in r["answers"].items())
    return (
        f"{name}: answers {answers} in {r['flood_seconds']:.1f} s\n"
        f"  healthz latency ms: max {r['healthz_ms_max']:.0f}  p95 {r['healthz_ms_p95']:.0f}  "
        f"({r['healthz_polls']} polls, statuses {r['healthz_statuses']}; goal max <= 1000)\n"
        f"  server RSS MB: peak sampled {r['rss_mb_peak_sampled']:.0f}, high-water mark "
        f"{r['rss_mb_hwm']:.0f}; its child processes (job and body workers) together, peak "
        f"sampled {r['rss_mb_children_peak_sampled']:.0f}"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clients", type=int, default=16, help="concurrent clients (1..64)")
    p.add_argument("--rounds", type=int, default=2, help="bodies each client sends in turn")
    p.add_argument("--mib", type=float, default=7.5, help="size of each body (below 8 MiB)")
    p.add_argument(
        "--open-mib",
        type=float,
        default=3.5,
        help="size of the second flood without a token (under CERTIFY_MAX_OPEN_BODY_BYTES, 4 MiB)",
    )
    p.add_argument("--no-auth-flood", action="store_true", help="skip the flood with a token")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quick", action="store_true", help="a smoke run: 4 clients × 1 × 2 MiB")
    args = p.parse_args(argv)
    if args.quick:
        args.clients, args.rounds, args.mib, args.open_mib = 4, 1, 2.0, 1.0
    if not (1 <= args.clients <= 64 and 1 <= args.rounds <= 20 and 0 < args.mib < 8):
        p.error("--clients must be in 1..64, --rounds in 1..20, --mib in (0, 8)")
    body = flood_body(int(args.mib * MIB))
    token = uuid.uuid4().hex
    env = {"CERTIFY_LOG_LEVEL": "warning"}
    out: dict[str, Any] = {"clients": args.clients, "rounds": args.rounds, "body_bytes": len(body)}
    with (
        tempfile.TemporaryDirectory(prefix="certify-flood-") as tmp,
        ServiceProcess(Path(tmp), tokens=f"submit:{token}", env=env) as svc,
    ):
        assert svc.proc is not None
        out["rss_mb_idle"] = rss_mb(svc.proc.pid)
        out["anonymous"] = run_flood(svc, body, args, None)
        out["anonymous_under_cap"] = run_flood(
            svc, flood_body(int(args.open_mib * MIB)), args, None
        )
        if not args.no_auth_flood:
            out["with_token"] = run_flood(svc, body, args, token)
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(
        f"{args.clients} clients × {args.rounds} bodies of {len(body) / MIB:.2f} MiB "
        f"(POST /verify); server RSS idle {out['rss_mb_idle']:.0f} MB"
    )
    print(summary("without a token", out["anonymous"]))
    print(summary(f"without a token, {args.open_mib:g} MiB bodies", out["anonymous_under_cap"]))
    if "with_token" in out:
        print(summary("with a submit token", out["with_token"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
