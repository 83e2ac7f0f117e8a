"""Health: can the service do its work right now? The store read, the store written, the data
directory written — each for real, each answered in a few milliseconds.

``/healthz`` answers 200 only when every check passes and 503 (problem+json, one entry per
failed check) otherwise, so a load balancer, Docker's HEALTHCHECK and ``service.process`` all
see a store that turned read-only or vanished, not only a dead process.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from service.errors import ServiceError
from service.store.base import Store, StoreUnavailableError

__all__ = ["HealthReport", "UnhealthyError", "check_health"]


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


def check_health(store: Store, data_dir: Path) -> HealthReport:
    """Run every check (none stops the others)."""
    failures: dict[str, str] = {}
    checks = (
        ("store_read", lambda: _store_read(store)),
        ("store_write", store.probe),
        ("data_dir_write", lambda: _data_dir_write(data_dir)),
    )
    for name, check in checks:
        try:
            check()
        except (StoreUnavailableError, OSError) as e:  # anything else is a bug: a 500
            failures[name] = str(e) if isinstance(e, StoreUnavailableError) else _os_reason(e)
    return HealthReport(failures)


def _os_reason(e: OSError) -> str:
    """The reason of an OSError without the path (bodies never carry server paths)."""
    return f"the data directory is not writable ({e.strerror or type(e).__name__})"
