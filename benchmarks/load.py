"""Load test of the certification service on loopback (bounded: at most 500 jobs, 64 clients).

Starts ``certify serve`` on 127.0.0.1 (or uses ``--server``, which must be a loopback URL),
submits many small jobs from concurrent clients, replays some submissions with the same
Idempotency-Key (as a client retrying after a lost answer would), waits for all of them, and
reports: POST /certify latency percentiles, submission and completion throughput, and the
bookkeeping — every accepted job exists exactly once on the server, every replay found its
original job, every certificate verifies against GET /keys.

    python benchmarks/load.py --jobs 40 --concurrency 8 --workers 2
    python benchmarks/load.py --quick      # a smoke run of a few seconds

With ``--replicas`` it starts a PostgreSQL server (service.store.pglocal) and runs the same
jobs three times, each on a fresh database: on one replica, on two replicas (submissions
spread over both, replays sent to the other one), and on two replicas of which the first is
SIGKILLed as soon as it runs a job (clients fail over to the other, which re-runs the lost
jobs when their leases expire). It prints lost and duplicated jobs, re-runs, how many results
are identical to the one-replica run's, and the throughput of two replicas against one.

    python benchmarks/load.py --replicas --jobs 24 --concurrency 8 --workers 1 --realizations 20000
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
import time
import uuid
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import httpx
import numpy as np

from certify.control.systems import get_system
from certify.sdk.client import parse_retry_after
from certify.statement import attest
from certify.statement.keys import generate_private_key, write_keypair
from service.process import ServiceProcess
from service.settings import is_loopback
from service.store import open_store
from service.store.base import Store

MAX_JOBS, MAX_CONCURRENCY = 500, 64


def small_spec(seed: int, realizations: int) -> dict[str, Any]:
    """The paper's task with given hyperparameters (no fit), a coarse grid, no random starts."""
    hyper = {"signal_std": 3.0, "lengthscales": [2.0, 2.0]}
    return get_system("paper").spec(
        N=30,
        seed=5,
        gp={"hyperparameters": [hyper, hyper]},
        bound={"beta": [3.5, 3.5]},
        montecarlo={"realizations": realizations, "grid": [11, 11], "seed": seed},
        validation={"starts": 0},
    )


@dataclass
class Tally:
    latencies_ms: list[float] = field(default_factory=list)
    accepted: dict[int, str] = field(default_factory=dict)  # job index → job id
    replays: int = 0
    replays_matched: int = 0
    too_many: int = 0
    errors: list[str] = field(default_factory=list)


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def bound_of(statement: dict[str, Any]) -> dict[str, Any]:
    """What must not change when a job is re-run: the probabilistic bound and the spec."""
    pb = statement["predicate"]["probabilistic_bound"]
    keys = ("beta", "successes", "interval", "per_dimension", "scenario_beta")
    return {"spec_digest": statement["predicate"]["spec_digest"], **{k: pb[k] for k in keys}}


class Replicas:
    """HTTP clients of one or more replicas; a request to a dead replica goes to the next."""

    def __init__(self, urls: list[str], token: str, concurrency: int) -> None:
        limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
        auth = {"Authorization": f"Bearer {token}"}
        self.clients = [
            httpx.AsyncClient(base_url=u, headers=auth, timeout=60, limits=limits) for u in urls
        ]
        self.failovers = 0

    async def request(self, first: int, method: str, path: str, **kw: Any) -> httpx.Response:
        n = len(self.clients)
        for k in range(n):
            try:
                return await self.clients[(first + k) % n].request(method, path, **kw)
            except httpx.TransportError:
                if k == n - 1:
                    raise
                self.failovers += 1  # that replica is gone: the same request to the next one
        raise AssertionError("unreachable")

    async def aclose(self) -> None:
        for c in self.clients:
            await c.aclose()


async def submit_one(http: Replicas, i: int, spec: dict, key: str, tally: Tally) -> str | None:
    for _ in range(50):
        t0 = time.perf_counter()
        r = await http.request(i, "POST", "/certify", json=spec, headers={"Idempotency-Key": key})
        tally.latencies_ms.append(1000 * (time.perf_counter() - t0))
        if r.status_code in (429, 503):
            tally.too_many += r.status_code == 429
            await asyncio.sleep(parse_retry_after(r.headers.get("retry-after")) or 1.0)
            continue
        if r.status_code != 202:
            tally.errors.append(f"job {i}: {r.status_code} {r.text[:200]}")
            return None
        return r.json()["id"]
    tally.errors.append(f"job {i}: still 429 after 50 tries")
    return None


async def run_load(
    urls: list[str], submit: str, admin: str, jobs: int, concurrency: int, realizations: int,
    replay_every: int, chaos: Callable[[], Awaitable[dict[str, Any]]] | None = None,
) -> tuple[dict[str, Any], dict[int, dict[str, Any]]]:  # fmt: skip
    """Submit ``jobs`` specs spread over ``urls`` (job i to replica i mod n, failing over to
    the next), wait for all, verify every certificate. ``chaos`` runs meanwhile (a kill).
    Returns the figures and the bound of each job's certificate by job index."""
    run = uuid.uuid4().hex[:8]
    tally = Tally()
    gate = asyncio.Semaphore(concurrency)
    http = Replicas(urls, submit, concurrency)
    as_admin = {"Authorization": f"Bearer {admin}"}
    try:

        async def client(i: int) -> None:
            async with gate:
                spec, key = small_spec(i, realizations), f"load-{run}-{i}"
                job_id = await submit_one(http, i, spec, key, tally)
                if job_id is None:
                    return
                tally.accepted[i] = job_id
                if replay_every and i % replay_every == 0:  # the same call, retried
                    tally.replays += 1
                    again = await submit_one(http, i + 1, spec, key, tally)  # another replica
                    tally.replays_matched += again == job_id

        t_start = time.perf_counter()
        chaos_task = asyncio.ensure_future(chaos()) if chaos else None
        await asyncio.gather(*(client(i) for i in range(jobs)))
        t_submitted = time.perf_counter()

        pending = set(tally.accepted.values())
        status: dict[str, str] = {}
        attempts: dict[str, int] = {}
        while pending:  # one listing per poll: the poller must not load the server itself
            await asyncio.sleep(0.5)
            r = await http.request(-1, "GET", "/jobs", params={"limit": 1000}, headers=as_admin)
            if r.status_code != 200:
                continue
            for j in r.json()["jobs"]:
                if j["id"] in pending and j["status"] in ("succeeded", "failed", "canceled"):
                    status[j["id"]] = j["status"]
                    attempts[j["id"]] = j["attempts"]
                    pending.discard(j["id"])
        t_done = time.perf_counter()
        chaos_report = await chaos_task if chaos_task else None

        # read back through the last replica (the one a kill spares)
        jwks = (await http.request(-1, "GET", "/keys")).json()
        bounds: dict[int, dict[str, Any]] = {}
        for i, job_id in tally.accepted.items():
            if status.get(job_id) == "succeeded":
                env = (await http.request(-1, "GET", f"/certificates/{job_id}")).json()
                bounds[i] = bound_of(attest.verify_envelope(env, jwks).statement)
        r = await http.request(-1, "GET", "/jobs", params={"limit": 1000}, headers=as_admin)
        listing = r.json()
        metrics = (await http.request(-1, "GET", "/metrics")).text
    finally:
        await http.aclose()

    on_server = [j["id"] for j in listing["jobs"]]
    accepted = list(tally.accepted.values())
    rps = [float(line.split()[-1]) for line in metrics.splitlines()
           if line.startswith("certify_realizations_per_second ")]  # fmt: skip
    lat = tally.latencies_ms
    result = {
        "replicas": len(urls),
        "jobs": jobs,
        "concurrency": concurrency,
        "realizations_per_job": realizations,
        "accepted": len(accepted),
        "distinct_job_ids": len(set(accepted)),
        "jobs_on_server": len(on_server),
        "lost": len(set(accepted) - set(on_server)),
        "duplicated": len(on_server) - len(set(on_server)) + len(set(on_server) - set(accepted)),
        "replays": tally.replays,
        "replays_matched": tally.replays_matched,
        "answers_429": tally.too_many,
        "failovers": http.failovers,
        "succeeded": sum(s == "succeeded" for s in status.values()),
        "failed": sum(s == "failed" for s in status.values()),
        "rerun": sum(a > 1 for a in attempts.values()),
        "certificates_verified": len(bounds),
        "post_requests": len(lat),
        "post_latency_ms": {
            "p50": percentile(lat, 50),
            "p90": percentile(lat, 90),
            "p99": percentile(lat, 99),
            "max": max(lat) if lat else float("nan"),
        },
        "submit_seconds": t_submitted - t_start,
        "submissions_per_second": len(lat) / (t_submitted - t_start),
        "total_seconds": t_done - t_start,
        "jobs_per_second": len(status) / (t_done - t_start),
        "realizations_per_second_last_job": rps[0] if rps else None,
        "errors": tally.errors[:10],
    }
    if chaos_report is not None:
        result["chaos"] = chaos_report
    return result, bounds


def passed(result: dict[str, Any]) -> bool:
    return (
        result["lost"] == 0
        and result["duplicated"] == 0
        and result["replays_matched"] == result["replays"]
        and result["succeeded"] == result["accepted"] == result["jobs"]
        and result["certificates_verified"] == result["succeeded"]
    )


def summary(name: str, result: dict[str, Any]) -> str:
    lat = result["post_latency_ms"]
    extra = ""
    if "chaos" in result:
        c = result["chaos"]
        extra = (
            f"\n  killed replica {c.get('killed', '-')} at {c.get('at_s', float('nan')):.1f} s "
            f"while it ran {c.get('running_on_killed', 0)} job(s); {result['failovers']} "
            f"request(s) failed over; {result['rerun']} job(s) re-run; "
            f"{result.get('identical', '?')}/{result['succeeded']} results identical to the "
            "uninterrupted run"
        )
    return (
        f"{name}: {result['accepted']}/{result['jobs']} accepted, {result['succeeded']} "
        f"succeeded, {result['failed']} failed; lost {result['lost']}, duplicated "
        f"{result['duplicated']}; replays {result['replays_matched']}/{result['replays']} "
        f"matched; {result['answers_429']} × 429\n"
        f"  POST /certify latency ms: p50 {lat['p50']:.1f}  p90 {lat['p90']:.1f}  "
        f"p99 {lat['p99']:.1f}  max {lat['max']:.1f}  ({result['post_requests']} requests, "
        f"{result['submissions_per_second']:.1f}/s)\n"
        f"  completion: {result['jobs_per_second']:.2f} jobs/s over "
        f"{result['total_seconds']:.1f} s" + extra
    )


def killer(store: Store, victim: ServiceProcess, t0: float) -> Callable[[], Awaitable[dict]]:
    """A coroutine that SIGKILLs ``victim`` as soon as it runs a job (a crash mid-job)."""
    mark = f" pid={victim.proc.pid} " if victim.proc else "?"

    def running_on_victim() -> int:
        return sum(
            1 for j in store.list_jobs(status="running", limit=1000)
            if j.lease_owner and mark in j.lease_owner and j.stage not in (None, "start")
        )  # fmt: skip

    async def kill() -> dict[str, Any]:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            n = await asyncio.to_thread(running_on_victim)
            if n:
                victim.kill()
                return {"killed": victim.url, "at_s": time.monotonic() - t0, "running_on_killed": n}
            await asyncio.sleep(0.02)
        return {"killed": None}

    return kill


def run_replicas(args: argparse.Namespace) -> dict[str, Any]:
    """On one PostgreSQL: 1 replica, 2 replicas, 2 replicas with one SIGKILLed mid-run."""
    from service.store.pglocal import LocalPostgres

    submit, admin = uuid.uuid4().hex, uuid.uuid4().hex
    out: dict[str, Any] = {}
    with LocalPostgres(durable=True) as pg, tempfile.TemporaryDirectory() as tmp:
        key = Path(tmp) / "signing.pem"
        write_keypair(key, generate_private_key())

        def start(n: int, db: str) -> list[ServiceProcess]:
            env = {
                "CERTIFY_QUEUE_SIZE": str(args.queue_size or args.jobs),
                "CERTIFY_N_JOBS": "1",
                "CERTIFY_LOG_LEVEL": "warning",
                "CERTIFY_DATABASE_URL": db,
                "CERTIFY_SIGNING_KEY": str(key),
                "CERTIFY_LEASE_S": str(args.lease),
            }
            procs = [
                ServiceProcess(Path(tmp) / f"{db[-6:]}-{i}", env=env, workers=args.workers,
                               tokens=f"submit:{submit},admin:{admin}")
                for i in range(n)
            ]  # fmt: skip
            for svc in procs:
                svc.start()
            return procs

        def phase(name: str, n: int, kill: bool) -> dict[str, Any]:
            db = pg.create_database(f"load_{name}")
            procs = start(n, db)
            store = open_store(db, pool_size=2)
            try:
                chaos = killer(store, procs[0], time.monotonic()) if kill else None
                result, bounds = asyncio.run(
                    run_load([p.url for p in procs], submit, admin, args.jobs, args.concurrency,
                             args.realizations, args.replay_every, chaos)
                )  # fmt: skip
            finally:
                store.close()
                for svc in procs:
                    svc.stop()
            result["server_workers"] = args.workers
            result["_bounds"] = bounds
            return result

        out["one_replica"] = phase("one", 1, kill=False)
        out["two_replicas"] = phase("two", 2, kill=False)
        out["two_replicas_one_killed"] = phase("kill", 2, kill=True)
    reference = out["one_replica"].pop("_bounds")
    for name in ("two_replicas", "two_replicas_one_killed"):
        bounds = out[name].pop("_bounds")
        out[name]["identical"] = sum(bounds[i] == reference.get(i) for i in bounds)
    out["throughput_two_over_one"] = (
        out["two_replicas"]["jobs_per_second"] / out["one_replica"]["jobs_per_second"]
    )
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--jobs", type=int, default=40)
    p.add_argument("--concurrency", type=int, default=8)
    p.add_argument("--workers", type=int, default=2, help="concurrent jobs of each server started")
    p.add_argument("--realizations", type=int, default=2000)
    p.add_argument("--replay-every", type=int, default=4, help="replay every k-th submission")
    p.add_argument("--queue-size", type=int, default=None, help="server queue (default: --jobs)")
    p.add_argument("--server", help="a running loopback server (default: start one)")
    p.add_argument("--token", help="submit token of --server")
    p.add_argument("--admin-token", help="admin token of --server (to list all jobs)")
    p.add_argument(
        "--replicas",
        action="store_true",
        help="on a local PostgreSQL: one replica, two replicas, and two with one SIGKILLed",
    )
    p.add_argument("--lease", type=float, default=3.0, help="CERTIFY_LEASE_S of --replicas")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quick", action="store_true", help="a smoke run: 4 jobs of 200 realizations")
    args = p.parse_args(argv)
    if args.quick:
        args.jobs, args.concurrency, args.realizations, args.replay_every = 4, 2, 200, 2
    if not (1 <= args.jobs <= MAX_JOBS and 1 <= args.concurrency <= MAX_CONCURRENCY):
        p.error(f"--jobs must be in 1..{MAX_JOBS} and --concurrency in 1..{MAX_CONCURRENCY}")

    if args.replicas:
        out = run_replicas(args)
        if args.json:
            print(json.dumps(out, indent=2))
        else:
            for name in ("one_replica", "two_replicas", "two_replicas_one_killed"):
                print(summary(name.replace("_", " "), out[name]))
            print(f"throughput, two replicas against one: {out['throughput_two_over_one']:.2f}x")
        killed = out["two_replicas_one_killed"]
        ok = all(passed(out[k]) for k in ("one_replica", "two_replicas")) and passed(killed)
        ok = ok and killed["identical"] == killed["succeeded"] and bool(killed["chaos"]["killed"])
        return 0 if ok else 1

    if args.server:
        host = urlparse(args.server).hostname or ""
        if not is_loopback(host):
            p.error("--server must be a loopback URL (this tool only loads a local service)")
        if not (args.token and args.admin_token):
            p.error("--server needs --token and --admin-token")
        result, _ = asyncio.run(
            run_load([args.server], args.token, args.admin_token, args.jobs, args.concurrency,
                     args.realizations, args.replay_every)
        )  # fmt: skip
    else:
        submit, admin = uuid.uuid4().hex, uuid.uuid4().hex
        data = Path(tempfile.mkdtemp(prefix="certify-load-"))
        env = {
            "CERTIFY_QUEUE_SIZE": str(args.queue_size or args.jobs),
            "CERTIFY_N_JOBS": "1",
            "CERTIFY_LOG_LEVEL": "warning",
        }
        with ServiceProcess(
            data, tokens=f"submit:{submit},admin:{admin}", workers=args.workers, env=env
        ) as svc:
            result, _ = asyncio.run(
                run_load([svc.url], submit, admin, args.jobs, args.concurrency,
                         args.realizations, args.replay_every)
            )  # fmt: skip
        result["server_workers"] = args.workers
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(summary("one server", result))
    return 0 if passed(result) else 1


if __name__ == "__main__":
    sys.exit(main())
