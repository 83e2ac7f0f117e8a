"""Health: can the service do its work right now? The store read, the store written, the data
directory written — each for real, each answered in a few milliseconds.

``/healthz`` answers 200 only when every check passes and 503 (problem+json, one entry per
failed check) otherwise, so a load balancer, Docker's HEALTHCHECK and ``service.process`` all
see a store that turned read-only or vanished, not only a dead process.
"""

from __future__ import annotations

import asyncio
import os
import tempfile
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from service.errors import ServiceError
from service.store.base import Store, StoreUnavailableError

__all__ = ["HEALTH_TIMEOUT_S", "HealthChecker", "HealthReport", "UnhealthyError", "check_health"]


@dataclass(frozen=True)
class HealthReport:
    """What failed (check name → why); empty when healthy."""

    failures: dict[str, str]

    @property
    def ok(self) -> bool:
        return not self.failures


class UnhealthyError(ServiceError):
    """A health check failed (HTTP 503); ``report`` says which and why."""

    def __init__(self, report: HealthReport) -> None:
        self.report = report
        super().__init__("; ".join(f"{k}: {v}" for k, v in report.failures.items()))


def _store_read(store: Store) -> None:
    if not store.ping():
        raise StoreUnavailableError("SELECT 1 gave no row")


def _data_dir_write(data_dir: Path) -> None:
    """Create, write, flush and remove a small file in the data directory."""
    fd, name = tempfile.mkstemp(prefix=".health-", dir=data_dir)
    try:
        os.write(fd, b"ok")
        os.fsync(fd)
    finally:
        os.close(fd)
        os.remove(name)


#: Most time ``/healthz`` waits for its checks: a store that does not answer within it is
#: reported as failing (the store's own timeouts end the call later, in the background).
HEALTH_TIMEOUT_S = 1.5
#: The checks of the store, in the order they run.
STORE_CHECKS = ("store_read", "store_write")


def check_health(
    store: Store, data_dir: Path, progress: dict[str, str] | None = None
) -> HealthReport:
    """Run every check (none stops the others); ``progress["check"]`` names the one running."""
    failures: dict[str, str] = {}
    checks = (
        ("store_read", lambda: _store_read(store)),
        ("store_write", store.probe),
        ("data_dir_write", lambda: _data_dir_write(data_dir)),
    )
    for name, check in checks:
        if progress is not None:
            progress["check"] = name
        try:
            check()
        except (StoreUnavailableError, OSError) as e:  # anything else is a bug: a 500
            failures[name] = str(e) if isinstance(e, StoreUnavailableError) else _os_reason(e)
    return HealthReport(failures)


def _os_reason(e: OSError) -> str:
    """The reason of an OSError without the path (bodies never carry server paths)."""
    return f"the data directory is not writable ({e.strerror or type(e).__name__})"


class HealthChecker:
    """:func:`check_health` in one thread of its own, one run at a time: callers that come
    while a run is in flight share it, and none waits longer than ``timeout_s`` (a hung store
    is then reported by the check that is still waiting for it). So a hung store neither holds
    ``/healthz`` nor piles up threads: at most one check waits on it."""

    def __init__(self, store: Store, data_dir: Path, timeout_s: float = HEALTH_TIMEOUT_S) -> None:
        self.store, self.data_dir, self.timeout_s = store, data_dir, timeout_s
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="certify-health")
        self._lock = threading.Lock()
        self._run: Future[HealthReport] | None = None
        self._progress: dict[str, str] = {}

    def _current(self) -> Future[HealthReport]:
        with self._lock:
            if self._run is None or self._run.done():
                self._progress = {"check": "store_read"}
                self._run = self._pool.submit(
                    check_health, self.store, self.data_dir, self._progress
                )
            return self._run

    async def report(self) -> HealthReport:
        run = self._current()
        try:
            return await asyncio.wait_for(asyncio.shield(asyncio.wrap_future(run)), self.timeout_s)
        except TimeoutError:  # the check running failed, and so does every later store check
            check = self._progress.get("check", "store_read")
            later = STORE_CHECKS[STORE_CHECKS.index(check) :] if check in STORE_CHECKS else ()
            why = f"no answer within {self.timeout_s:g} s"
            if later:
                return HealthReport({c: f"{why} (the store does not answer)" for c in later})
            return HealthReport({check: why})

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
