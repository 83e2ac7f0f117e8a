"""A client-side deadline for database calls on a socket: past it, the socket is shut down.

A PostgreSQL server that hangs (stopped by SIGSTOP, a frozen VM, a dead NFS mount under it)
keeps its TCP connections open: the kernel still acknowledges every byte, so neither TCP
keep-alives nor ``tcp_user_timeout`` fire, and the server's own ``statement_timeout`` never
runs. A call waits for ever (issue 23 §2: ``GET /jobs`` took 54.6 s). :class:`Watchdog` is one
thread that holds the deadlines of the calls in flight; when one passes, it shuts the call's
socket down (``shutdown(SHUT_RDWR)`` on a duplicate of the descriptor), so the blocked call
returns at once with a connection error, which the store reports as unavailable (503). The
broken connection is then discarded by the pool.
"""

from __future__ import annotations

import contextlib
import itertools
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass

__all__ = ["DEFAULT_TIMEOUTS", "StoreTimeouts", "Watchdog", "shut_down"]


@dataclass(frozen=True)
class StoreTimeouts:
    """How long a store call may take (the settings ``CERTIFY_DATABASE_*_TIMEOUT_S``).

    ``connect_s``: PostgreSQL, to open a connection or get a free one of the pool (and the
    pool's check of it); ``statement_s``: one transaction (PostgreSQL: on the server and by
    the watchdog; SQLite: the busy timeout, and the wait for this process's writer lock)."""

    connect_s: float = 3.0
    statement_s: float = 5.0


def shut_down(fd: int) -> None:
    """Shut the socket ``fd`` down for both directions (the descriptor stays open)."""
    with contextlib.suppress(OSError):
        s = socket.socket(fileno=socket.dup(fd))  # our own descriptor of the same socket
        try:
            s.shutdown(socket.SHUT_RDWR)
        finally:
            s.close()


class Watchdog:
    """``with watchdog.deadline(fd, seconds): call()`` — the socket is shut down if the call
    is still running after ``seconds``. One daemon thread, started on first use."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._calls: dict[int, tuple[float, int]] = {}  # token → (deadline, fd)
        self._tokens = itertools.count()
        self._thread: threading.Thread | None = None
        self._wakes_at = float("inf")  # when the thread looks next
        self.fired = 0  # sockets shut down so far (for tests and logs)

    @contextlib.contextmanager
    def deadline(self, fd: int, seconds: float) -> Iterator[None]:
        token = next(self._tokens)
        due = time.monotonic() + seconds
        with self._cond:
            self._calls[token] = (due, fd)
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._run, name="certify-store-watchdog", daemon=True
                )
                self._thread.start()
            if due < self._wakes_at:  # else the thread wakes in time by itself
                self._cond.notify()
        try:
            yield
        finally:
            with self._cond:  # once removed, the socket is never shut down for this call
                self._calls.pop(token, None)

    def _run(self) -> None:
        with self._cond:
            while True:
                now = time.monotonic()
                for token, (due, fd) in list(self._calls.items()):
                    if due <= now:
                        del self._calls[token]
                        shut_down(fd)
                        self.fired += 1
                nearest = min((due for due, _ in self._calls.values()), default=now + 3600)
                self._wakes_at = nearest
                self._cond.wait(max(0.005, nearest - now))


#: The defaults of the settings (the server passes its settings; worker processes use these).
DEFAULT_TIMEOUTS = StoreTimeouts()
