"""One way to stop a computation: a cancel request or a wall-clock limit, polled by every stage.

The caller (the CLI, a service worker) builds a :class:`Checkpoint` from what it knows — a
``cancel()`` callable (the service reads its store's cancel flag) and a time limit — and hands
it to :func:`certify.pipeline.certify`. Each stage polls it at its natural boundaries (an
optimiser step, a block of points, a batch of realizations, a block of quadrature nodes, an
integrator step), through a :data:`Poll` bound to the stage's name, so a stop is noticed within
one such step. ``check`` raises :class:`~certify.base.errors.CanceledError` or
:class:`~certify.base.errors.TimedOutError`, both naming the stage. The library never learns where a
cancel request comes from.

Work that runs in other processes (joblib's loky workers) cannot call the caller's
``cancel()``: :func:`relay` polls it from a thread of the calling process and, once it says
stop, creates a flag file that the tasks' :class:`RemoteStop` (picklable) sees at their next
poll. On a cluster whose workers do not share the file system the flag is never seen there;
the calling process still stops between tasks.
"""

from __future__ import annotations

import contextlib
import functools
import multiprocessing
import os
import socket
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from certify.base.errors import CanceledError, TimedOutError

__all__ = ["NEVER", "Checkpoint", "Poll", "RemoteStop", "poll_every", "relay"]

#: A stage's poll: returns None, or raises CanceledError / TimedOutError naming the stage.
Poll = Callable[[], None]


@dataclass(frozen=True)
class Checkpoint:
    """When a run must stop: ``cancel()`` answers True, or ``time.monotonic()`` reached
    ``expires`` (``limit_s`` is the limit it came from, for the message)."""

    cancel: Callable[[], bool] | None = None
    expires: float | None = None
    limit_s: float | None = None

    @classmethod
    def within(cls, limit_s: float | None, cancel: Callable[[], bool] | None = None) -> Checkpoint:
        """A checkpoint whose limit of ``limit_s`` seconds (None: none) starts now."""
        if limit_s is not None and not limit_s > 0:
            raise ValueError("limit_s must be a positive number of seconds")
        expires = None if limit_s is None else time.monotonic() + float(limit_s)
        return cls(cancel, expires, None if limit_s is None else float(limit_s))

    def check(self, stage: str) -> None:
        """Raise CanceledError if a cancel was requested, TimedOutError if the limit passed."""
        if self.cancel is not None and self.cancel():
            raise CanceledError(f"canceled in stage {stage}", stage=stage)
        if self.expires is not None and time.monotonic() >= self.expires:
            raise TimedOutError(stage, self.limit_s)

    def at(self, stage: str) -> Poll:
        """``check`` bound to ``stage``: what a stage's functions take as their ``check``."""
        return functools.partial(self.check, stage)

    def poll(self, stage: str) -> Poll | None:
        """:meth:`at`, or None when nothing can stop this checkpoint (no cancel, no limit):
        a stage then skips its polls, and its relays."""
        if self.cancel is None and self.expires is None:
            return None
        return self.at(stage)

    def remaining(self) -> float | None:
        """Seconds left before the limit (None without one; ≤ 0 once it passed)."""
        return None if self.expires is None else self.expires - time.monotonic()


#: A checkpoint that never stops anything.
NEVER = Checkpoint()


def poll_every(poll: Poll | None, every: int) -> Poll | None:
    """``poll`` called on every ``every``-th call only (for loops of very cheap steps)."""
    if poll is None or every <= 1:
        return poll
    calls = [0]

    def throttled() -> None:
        calls[0] += 1
        if calls[0] % every == 0:
            poll()

    return throttled


@functools.cache
def _machine() -> str:
    """This machine and boot: a pid means the same process only where this matches."""
    try:
        with open("/proc/sys/kernel/random/boot_id", encoding="ascii") as f:
            boot = f.read().strip()
    except OSError:
        boot = ""
    return f"{socket.gethostname()} {boot}"


def _start_time(pid: int) -> str:
    """The start time of ``pid`` in clock ticks since boot (/proc, Linux); "" if unknown."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as f:
            fields = f.read().rpartition(")")[2].split()
    except OSError:
        return ""
    return fields[19] if len(fields) > 19 else ""


def _alive(pid: int, start: str) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, owned by someone else
        pass
    return not start or _start_time(pid) in ("", start)


#: How often an orphan watch looks at the parent's pid.
ORPHAN_POLL_S = 0.25
_WATCHED: set[int] = set()


@dataclass(frozen=True)
class RemoteStop:
    """The poll of a task in another process: raises CanceledError once ``flag`` exists.

    ``origin`` (pid, start time, machine) names the process that made it. A task that finds
    the origin gone — a service worker killed on purpose or with its server — stops instead of
    computing for nobody: a loky worker exits at once (also when its origin died while it was
    still starting up), anything else raises CanceledError. In a direct child of the origin
    the first poll also starts a thread that ends the process once it is orphaned, even while
    it waits idle for tasks. A pid on another machine is never judged.
    """

    flag: str
    stage: str
    origin: int = 0
    origin_start: str = ""
    machine: str = ""

    def __call__(self) -> None:
        if os.path.exists(self.flag):
            raise CanceledError(f"stopped in stage {self.stage} by the calling process", self.stage)
        if not self.origin or self.origin == os.getpid() or self.machine != _machine():
            return
        if os.getppid() == self.origin:
            if self.origin not in _WATCHED:
                _WATCHED.add(self.origin)
                _exit_with_parent(self.origin)
            return
        if not _alive(self.origin, self.origin_start):
            if multiprocessing.current_process().name.startswith("LokyProcess"):
                os._exit(1)
            raise CanceledError(f"stopped in stage {self.stage}: its caller is gone", self.stage)


def _exit_with_parent(parent: int) -> None:
    """A daemon thread that ends this process once ``parent`` is no longer its parent."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(ORPHAN_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="certify-orphan-watch", daemon=True).start()


@contextlib.contextmanager
def relay(poll: Poll | None, stage: str, interval_s: float = 0.05) -> Iterator[Poll | None]:
    """A picklable poll for tasks in other processes, driven by ``poll`` in this process.

    A thread calls ``poll`` every ``interval_s`` seconds while the block runs; once it raises,
    the flag file appears, the tasks' polls raise CanceledError, and the block's CanceledError
    is replaced by what ``poll`` raised (CanceledError or TimedOutError naming the stage).
    Yields None when ``poll`` is None.
    """
    if poll is None:
        yield None
        return
    folder = tempfile.mkdtemp(prefix="certify-stop-")
    flag = os.path.join(folder, "stop")
    why: list[CanceledError | TimedOutError] = []
    done = threading.Event()

    def watch() -> None:
        while not done.wait(interval_s):
            try:
                poll()
            except (CanceledError, TimedOutError) as exc:
                why.append(exc)
                with open(flag, "x", encoding="ascii"):
                    pass
                return

    watcher = threading.Thread(target=watch, name=f"certify-relay-{stage}", daemon=True)
    watcher.start()
    try:
        me = os.getpid()
        yield RemoteStop(flag, stage, me, _start_time(me), _machine())
    except CanceledError:
        done.set()
        watcher.join()
        if why:
            raise why[0] from None
        raise
    finally:
        done.set()
        watcher.join()
        with contextlib.suppress(OSError):
            os.remove(flag)
        with contextlib.suppress(OSError):
            os.rmdir(folder)
