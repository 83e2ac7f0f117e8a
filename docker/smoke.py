"""The body of docker/smoke.sh: the compose stack, a certification, two kills, one comparison.

Prints one JSON object: what was run, how long each phase took, and whether the certificate
obtained through the stack (after a replica and a worker were SIGKILLed mid-job) has the
bound a local ``certify run`` of the same spec gives. Exit status 0 only if it does.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

from certify.control.systems import get_system
from certify.statement import attest
from certify.statement.keys import jwks_to_public_keys
from service.process import free_port

ROOT = Path(__file__).resolve().parent.parent
COMPOSE = ROOT / "docker" / "compose.yaml"
COMPARED = ("beta", "successes", "interval", "per_dimension", "scenario_beta", "realizations")


def sh(*cmd: str, env: dict[str, str] | None = None, timeout: float = 900) -> str:
    r = subprocess.run(
        cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout, check=False
    )
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:4])} … failed ({r.returncode}):\n{r.stderr[-3000:]}")
    return r.stdout


def spec(realizations: int) -> dict[str, Any]:
    """The paper's case study on 30 points, fitted, with a coarse grid (a job of ~10-30 s)."""
    return get_system("paper").spec(
        N=30,
        seed=11,
        gp={"restarts": 1},
        bound={"beta": [3.5, 3.5]},
        montecarlo={"realizations": realizations, "grid": [21, 21], "seed": 3},
        validation={"starts": 0},
    )


def wait_healthy(url: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while True:
        try:
            if httpx.get(f"{url}/healthz", timeout=3).status_code == 200:
                return
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            raise TimeoutError(f"{url} not healthy after {timeout} s")
        time.sleep(1)


class Stack:
    def __init__(self, project: str, env: dict[str, str]) -> None:
        self.project, self.env = project, env

    def compose(self, *args: str, timeout: float = 900) -> str:
        return sh(
            sys.executable, "-m", "podman_compose", "-p", self.project, "-f", str(COMPOSE),
            *args, env=self.env, timeout=timeout,
        )  # fmt: skip

    def containers(self) -> dict[str, str]:
        """service name (``api-a``, ``worker`` ...) + index → container name."""
        out = sh(
            "podman", "ps", "-a", "--filter", f"label=io.podman.compose.project={self.project}",
            "--format", "{{.Names}}",
        )  # fmt: skip
        return {name.removeprefix(f"{self.project}_"): name for name in out.split()}

    def volumes(self) -> list[str]:
        """Every volume the project's containers mount: the named ones of compose.yaml and the
        anonymous ones podman makes for an image's VOLUME that no mount covers (/data of the
        scheduler and the workers), which `compose down -v` leaves behind."""
        names = list(self.containers().values())
        if not names:
            return []
        out = sh(
            "podman", "inspect", "--format",
            '{{range .Mounts}}{{if eq .Type "volume"}}{{.Name}} {{end}}{{end}}', *names,
        )  # fmt: skip
        return sorted(set(out.split()))

    def remove_volumes(self, volumes: list[str]) -> list[str]:
        """Remove those of ``volumes`` that still exist; return the ones that could not be."""
        left = []
        for v in volumes:
            if subprocess.run(["podman", "volume", "exists", v], check=False).returncode != 0:
                continue  # gone with `down -v`
            rm = ["podman", "volume", "rm", "-f", v]
            if subprocess.run(rm, capture_output=True, check=False).returncode != 0:
                left.append(v)
        return left

    def logs(self, container: str) -> str:
        r = subprocess.run(["podman", "logs", container], capture_output=True, text=True)
        return r.stdout + r.stderr


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--realizations", type=int, default=2_000_000)
    p.add_argument("--pg-base", default="debian:bookworm-slim", help="base of the db image")
    p.add_argument("--keep", action="store_true", help="leave the stack up (debugging)")
    args = p.parse_args(argv)

    t0 = time.monotonic()
    phases: dict[str, float] = {}
    work = Path(tempfile.mkdtemp(prefix="certify-smoke-"))
    submit, admin = secrets.token_hex(24), secrets.token_hex(24)
    port_a, port_b = free_port(), free_port()
    key = work / "signing.pem"
    sh(sys.executable, "-m", "certify.cli", "keygen", "--out", str(key))
    key.chmod(0o644)  # read inside the containers by uid 10001 (a throwaway key)
    project = f"certify-smoke-{secrets.token_hex(3)}"
    env = {
        **os.environ,
        "CERTIFY_API_TOKENS": f"submit:{submit},admin:{admin}",
        "CERTIFY_DB_PASSWORD": secrets.token_hex(24),
        "CERTIFY_PORT_A": str(port_a),
        "CERTIFY_PORT_B": str(port_b),
        "CERTIFY_DASK_DASHBOARD_PORT": str(free_port()),
        "CERTIFY_SIGNING_KEY_FILE": str(key),
        "CERTIFY_LEASE_S": "5",
        "CERTIFY_PG_BASE_IMAGE": args.pg_base,
    }
    stack = Stack(project, env)
    report: dict[str, Any] = {"project": project, "realizations": args.realizations}
    ok = False
    try:
        t = time.monotonic()
        sh("podman", "build", "-q", "-t", "funnel-certify:latest", "-f", "docker/Dockerfile", ".")
        phases["build_service_image_s"] = time.monotonic() - t
        t = time.monotonic()
        sh("podman", "build", "-q", "-t", "funnel-certify-postgres:15", "--build-arg",
           f"BASE={args.pg_base}", "-f", "docker/postgres.Dockerfile", ".")  # fmt: skip
        phases["build_postgres_image_s"] = time.monotonic() - t

        t = time.monotonic()
        stack.compose("up", "-d")
        urls = {"api-a": f"http://127.0.0.1:{port_a}", "api-b": f"http://127.0.0.1:{port_b}"}
        for url in urls.values():
            wait_healthy(url, 180)
        phases["up_s"] = time.monotonic() - t
        names = stack.containers()
        report["containers"] = sorted(names)

        body = spec(args.realizations)
        (work / "spec.json").write_text(json.dumps(body))
        h = {"Authorization": f"Bearer {submit}"}
        t = time.monotonic()
        r = httpx.post(f"{urls['api-a']}/certify", json=body, headers=h, timeout=60)
        r.raise_for_status()
        job_id = r.json()["id"]

        # mid-job: find the replica that runs it, kill it and one Dask worker
        deadline = time.monotonic() + 300
        while True:
            job = httpx.get(f"{urls['api-b']}/jobs/{job_id}", headers=h, timeout=30).json()
            prog = job["progress"]
            if prog["stage"] == "montecarlo" and 0 < prog["done"] < prog["total"] // 2:
                break
            if job["status"] not in ("queued", "running") or time.monotonic() > deadline:
                raise RuntimeError(f"the job did not reach the Monte-Carlo stage: {job}")
            time.sleep(0.1)
        runner = next(
            svc for svc in ("api-a", "api-b")
            if f'"job dispatched", "job_id": "{job_id}"' in stack.logs(names[f"{svc}_1"])
        )  # fmt: skip
        survivor = "api-b" if runner == "api-a" else "api-a"
        sh("podman", "kill", names["worker_1"])
        sh("podman", "kill", names[f"{runner}_1"])
        report["killed"] = {
            "replica": names[f"{runner}_1"],
            "worker": names["worker_1"],
            "at_done": prog["done"],
            "of": prog["total"],
        }

        deadline = time.monotonic() + 600
        while True:
            r = httpx.get(f"{urls[survivor]}/jobs/{job_id}", headers=h, timeout=60)
            if r.status_code == 200 and r.json()["status"] not in ("queued", "running"):
                job = r.json()
                break
            if time.monotonic() > deadline:
                raise TimeoutError(f"the job did not finish: {r.text}")
            time.sleep(0.5)
        phases["job_s"] = time.monotonic() - t
        report["job"] = {k: job[k] for k in ("status", "attempts", "error")}
        if job["status"] != "succeeded":
            raise RuntimeError(f"the job ended {job['status']}: {job['error']}")
        envelope = httpx.get(f"{urls[survivor]}{job['certificate_url']}", headers=h).json()
        jwks = httpx.get(f"{urls[survivor]}/keys").json()
        remote = attest.verify_envelope(envelope, jwks_to_public_keys(jwks)).statement

        t = time.monotonic()
        sh(sys.executable, "-m", "certify.cli", "run", str(work / "spec.json"), "--out",
           str(work / "local"), "--key", str(key))  # fmt: skip
        phases["local_run_s"] = time.monotonic() - t
        local = json.loads((work / "local" / "statement.json").read_text())
        rb = remote["predicate"]["probabilistic_bound"]
        lb = local["predicate"]["probabilistic_bound"]
        differs = [k for k in COMPARED if rb[k] != lb[k]]
        if remote["predicate"]["spec_digest"] != local["predicate"]["spec_digest"]:
            differs.append("spec_digest")
        report["equal_to_local_run"] = not differs
        report["differs"] = differs
        report["interval"] = rb["interval"]
        ok = not differs and job["attempts"] >= 2
    except Exception as e:
        report["error"] = f"{type(e).__name__}: {e}"
        for name in stack.containers().values():
            report.setdefault("logs", {})[name] = stack.logs(name)[-1500:]
    finally:
        if not args.keep:
            t = time.monotonic()
            volumes: list[str] = []
            try:
                volumes = stack.volumes()  # before `down` removes the containers naming them
                stack.compose("down", "-v", timeout=300)
            except Exception as e:
                report["teardown_error"] = str(e)[-500:]
            phases["down_s"] = time.monotonic() - t
            left = stack.containers() if "teardown_error" not in report else {}
            report["containers_left"] = sorted(left)
            report["volumes_removed"] = len(volumes)
            report["volumes_left"] = stack.remove_volumes(volumes) if not left else volumes
    phases["total_s"] = time.monotonic() - t0
    report["phases"] = {k: round(v, 1) for k, v in phases.items()}
    report["ok"] = ok
    print(json.dumps(report, indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
