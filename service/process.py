"""Run ``certify serve`` as a child process on a free loopback port (tests and benchmarks).

The child gets its own session, so :meth:`ServiceProcess.stop` can end the server *and* every
process it started (worker processes lead process groups of their own, but stay in the
session), and :meth:`kill` can simulate a crash (SIGKILL of the server process only; its
workers must then exit by themselves, see ``service.workers``). :func:`session_processes` lists
what is left of a session (from ``/proc``).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import IO, Any

import httpx


def session_processes(sid: int) -> list[int]:
    """PIDs of the live (not zombie) processes of session ``sid``, from ``/proc`` (Linux)."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", encoding="ascii", errors="replace") as f:
                fields = f.read().rpartition(")")[2].split()
        except OSError:
            continue
        # fields[0] is the state (field 3 of stat), fields[3] the session id (field 6)
        if len(fields) > 3 and fields[0] not in ("Z", "X") and int(fields[3]) == sid:
            out.append(int(entry))
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServiceProcess:
    """``with ServiceProcess(data_dir, tokens="submit:x") as svc: svc.url``."""

    def __init__(
        self,
        data_dir: str | Path,
        *,
        tokens: str = "",
        no_auth: bool = False,
        workers: int = 1,
        env: dict[str, str] | None = None,
        log_path: str | Path | None = None,
        port: int | None = None,
    ) -> None:
        self.data_dir = Path(data_dir)
        self.tokens, self.no_auth, self.workers = tokens, no_auth, workers
        self.extra_env = dict(env or {})
        self.log_path = Path(log_path) if log_path else self.data_dir / "service.log"
        self.port = port or free_port()
        self.proc: subprocess.Popen[bytes] | None = None
        self._groups: list[int] = []
        self._log: IO[bytes] | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def _env(self) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("CERTIFY_")}
        env.update(
            {
                "CERTIFY_DATA_DIR": str(self.data_dir),
                "CERTIFY_API_TOKENS": self.tokens,
                "NO_COLOR": "1",
            }
        )
        env.update(self.extra_env)
        return env

    def start(self, timeout: float = 60.0) -> ServiceProcess:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "ab")  # noqa: SIM115 - closed in stop()
        cmd = [sys.executable, "-m", "certify.cli", "serve", "--host", "127.0.0.1"]
        cmd += ["--port", str(self.port), "--workers", str(self.workers)]
        if self.no_auth:
            cmd.append("--no-auth")
        self.proc = subprocess.Popen(
            cmd, env=self._env(), stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True
        )
        self._groups.append(self.proc.pid)  # session leader: pgid == pid
        deadline = time.monotonic() + timeout
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(
                    f"the service exited with {self.proc.returncode}: {self.log(4000)}"
                )
            try:
                if httpx.get(self.url + "/healthz", timeout=1.0).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                self.stop()
                raise TimeoutError(f"the service did not start in {timeout} s: {self.log(4000)}")
            time.sleep(0.1)

    def log(self, tail: int | None = None) -> str:
        """The server's output so far (the last ``tail`` characters if given)."""
        try:
            text = self.log_path.read_text(encoding="utf-8", errors="replace")
            return text[-tail:] if tail else text
        except OSError:
            return ""

    def kill(self) -> None:
        """SIGKILL the server process alone (a crash); its workers are left orphaned."""
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)

    def stop(self, grace_s: float = 20.0) -> None:
        """SIGTERM the server (graceful), then SIGKILL whatever is left of its process groups."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        for pgid in self._groups:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(pgid, signal.SIGKILL)
            if os.path.isdir("/proc"):
                for pid in session_processes(pgid):  # worker groups of the same session
                    with contextlib.suppress(ProcessLookupError, PermissionError):
                        os.kill(pid, signal.SIGKILL)
        self._groups.clear()
        if self._log is not None:
            self._log.close()
            self._log = None

    def __enter__(self) -> ServiceProcess:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()
