"""The default executor: supervised worker processes that die with the server and can be killed.

:class:`ProcessJobExecutor` keeps ``workers`` long-lived spawned processes, one job at a time
each. One supervisor thread starts them, hands each task to an idle one over a pipe, relays the
outcome, and notices a process that died. Compared with a ``ProcessPoolExecutor``:

- **One run can be killed** (:meth:`ProcessJobExecutor.kill`): its process and everything it
  started (joblib's loky workers share its process group) get SIGKILL, its future fails with
  :class:`~service.errors.WorkerLostError` naming the reason, and the slot gets a fresh
  process. The other slots go on. The job manager uses this for runs that were told to stop
  (cancel, time limit, lost lease) and did not stop by themselves (see ``service.jobs``).
- **Workers die with the server.** A worker asks the kernel for a signal when its parent dies
  (Linux ``prctl(PR_SET_PDEATHSIG)``; the kernel ties it to the *thread* that started the
  process, which is why the supervisor thread, alive until :meth:`shutdown`, starts them all),
  and a thread of its own checks the parent's pid every half second (other systems, and a
  second line of defence): once orphaned, it SIGKILLs its process group — itself and its loky
  workers, even those still starting up. Loky workers also watch their parent from their first
  stop poll (``certify.base.deadline.RemoteStop``).
- A worker that died by itself (out of memory, a crash) fails its run with a WorkerLostError
  without ``killed``; the slot is restarted, with a back-off if processes keep dying at start.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import logging
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from typing import Any

from service.errors import WorkerLostError
from service.run import JobOutcome, JobTask, SharedFlag, init_worker, run_job

logger = logging.getLogger("service.workers")

PR_SET_PDEATHSIG = 1
#: How often a worker's own thread checks that its parent is still there.
PARENT_POLL_S = 0.5
#: Longest wait between two restarts of a slot whose processes keep dying.
MAX_RESTART_DELAY_S = 30.0


# --------------------------------------------------------------------------------------------
# Worker process side


def die_with_parent(parent: int) -> None:
    """Make this process, and every process of its group, exit when ``parent`` is gone: the
    kernel's parent-death signal (Linux) and a thread that polls ``os.getppid()``
    (everywhere). Call it first thing, after making the process a group leader.

    The death signal is SIGUSR1, not SIGKILL: its handler kills the whole group — the loky
    workers too, which may still be starting up and not yet polling anything — where SIGKILL
    would end this process alone and leave them computing."""
    if sys.platform.startswith("linux"):
        signal.signal(signal.SIGUSR1, lambda signum, frame: _end_group())
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, signal.SIGUSR1, 0, 0, 0)
    if os.getppid() != parent:  # the parent died before the signal was asked for
        _end_group()
    thread = threading.Thread(target=_watch_parent, args=(parent,), name="certify-orphan")
    thread.daemon = True
    thread.start()


def _watch_parent(parent: int) -> None:
    while True:
        time.sleep(PARENT_POLL_S)
        if os.getppid() != parent:
            _end_group()


def _end_group() -> None:
    """SIGKILL this process's group if it leads one (itself and its loky workers), then exit."""
    if os.getpgrp() == os.getpid():
        with contextlib.suppress(OSError):
            os.killpg(os.getpgrp(), signal.SIGKILL)
    os._exit(1)


def _worker_main(
    conn: Connection, stop_flag: SharedFlag, log_level: str, log_json: bool, parent: int
) -> None:
    """A worker process: runs the tasks it receives, one at a time, until told to exit."""
    with contextlib.suppress(OSError):
        os.setpgid(0, 0)  # a group of its own, so a kill reaches its loky workers too
    die_with_parent(parent)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the server decides when workers stop
    init_worker(stop_flag, log_level, log_json)
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        try:
            conn.send(("started", None))  # the run's time limit counts from here
            message: tuple[str, Any] = ("done", run_job(task))
        except Exception as exc:  # e.g. the store unreachable before the run began
            message = ("error", exc)
        try:
            conn.send(message)
        except Exception:  # the exception does not pickle: send what it said
            try:
                conn.send(("error", RuntimeError(f"{type(message[1]).__name__}: {message[1]}")))
            except (OSError, ValueError):
                return


# --------------------------------------------------------------------------------------------
# Server side


@dataclass
class _Slot:
    """One worker process and the run it holds (if any)."""

    index: int
    process: Any = None  # multiprocessing.context.SpawnProcess
    conn: Connection | None = None
    task: JobTask | None = None
    future: Future[JobOutcome] | None = None
    killed: str | None = None  # why the manager killed its run
    started: float | None = None  # time.monotonic() when its process began the run
    failures: int = 0  # consecutive deaths without a finished run
    not_before: float = 0.0  # earliest (re)start
    ran: int = field(default=0)

    @property
    def busy(self) -> bool:
        return self.task is not None

    def key(self) -> tuple[str, int] | None:
        return None if self.task is None else (self.task.job_id, self.task.attempt)


class ProcessJobExecutor:
    """``workers`` supervised worker processes (see the module docstring)."""

    def __init__(self, workers: int, log_level: str = "info", log_json: bool = True) -> None:
        self._ctx = multiprocessing.get_context("spawn")
        self._stop = SharedFlag(self._ctx)
        self._log = (log_level, log_json)
        self._slots = [_Slot(i) for i in range(workers)]
        self._pending: deque[tuple[JobTask, Future[JobOutcome]]] = deque()
        self._lock = threading.Lock()
        self._wake_r, self._wake_w = self._ctx.Pipe(duplex=False)
        self._closing = False
        self._close_by = 0.0
        self._thread: threading.Thread | None = None

    # -- the JobExecutor interface ----------------------------------------------------------

    def start(self) -> None:
        """Start the supervisor and the worker processes (idempotent; ``submit`` does it too):
        the job manager calls it when the service starts, so the first job finds warm workers.
        An executor never started never spawns anything."""
        with self._lock:
            if self._thread is not None or self._closing:
                return
            self._thread = threading.Thread(target=self._supervise, name="certify-workers")
            self._thread.daemon = True
            self._thread.start()
        # multiprocessing joins live non-daemonic children at exit: end them first
        atexit.register(self.shutdown, 0.0)

    def submit(self, task: JobTask) -> Future[JobOutcome]:
        self.start()
        future: Future[JobOutcome] = Future()
        with self._lock:
            if self._closing:
                raise RuntimeError("the executor is shut down")
            self._pending.append((task, future))
        self._wake()
        return future

    def kill(self, job_id: str, attempt: int, reason: str) -> bool:
        """Kill the run (job_id, attempt) now: its worker's process group gets SIGKILL and its
        future fails with WorkerLostError(killed=reason). False if no such run is here."""
        key = (job_id, attempt)
        with self._lock:
            for i, (task, future) in enumerate(self._pending):
                if (task.job_id, task.attempt) == key:  # not started yet: never will be
                    del self._pending[i]
                    future.set_running_or_notify_cancel()
                    future.set_exception(WorkerLostError(f"run not started: {reason}", reason))
                    return True
            slot = next((s for s in self._slots if s.key() == key), None)
            if slot is None or slot.process is None:
                return False
            slot.killed = reason
            pid = slot.process.pid
        logger.warning(
            "killing a worker whose run did not stop by itself",
            extra={"job_id": job_id, "attempt": attempt, "reason": reason, "pid": pid},
        )
        _kill_group(pid)
        self._wake()
        return True

    def running_since(self, job_id: str, attempt: int) -> float | None:
        """``time.monotonic()`` when a process began the run; None while it waits for one."""
        with self._lock:
            slot = next((s for s in self._slots if s.key() == (job_id, attempt)), None)
            return None if slot is None else slot.started

    def pid_of(self, job_id: str, attempt: int) -> int | None:
        """The pid of the worker process running (job_id, attempt); None if none runs it."""
        with self._lock:
            slot = next((s for s in self._slots if s.key() == (job_id, attempt)), None)
            return None if slot is None or slot.process is None else slot.process.pid

    def shutdown(self, grace_s: float = 5.0) -> None:
        """Ask every run to stop (they stay ``running`` in the store; the manager releases
        them), wait up to ``grace_s`` seconds, kill what is left, and end the processes."""
        self._stop.set()
        with self._lock:
            already = self._closing
            self._closing = True
            if not already:
                self._close_by = time.monotonic() + grace_s
            pending, self._pending = list(self._pending), deque()
            thread = self._thread
        for _, future in pending:
            future.cancel()
        self._wake()
        if thread is not None:
            thread.join()
        if not already:
            atexit.unregister(self.shutdown)

    # -- supervisor thread ------------------------------------------------------------------

    def _wake(self) -> None:
        with contextlib.suppress(OSError, ValueError):
            self._wake_w.send_bytes(b"!")

    def _start(self, slot: _Slot) -> None:
        parent_end, child_end = self._ctx.Pipe()
        process = self._ctx.Process(
            target=_worker_main,
            args=(child_end, self._stop, *self._log, os.getpid()),
            name=f"certify-worker-{slot.index}",
        )
        process.start()
        child_end.close()
        slot.process, slot.conn = process, parent_end

    def _assign(self) -> None:
        """Hand pending tasks to idle live slots (called with the lock held)."""
        for slot in self._slots:
            if not self._pending:
                return
            if slot.busy or slot.process is None or slot.conn is None:
                continue
            task, future = self._pending.popleft()
            if not future.set_running_or_notify_cancel():
                continue
            try:
                slot.conn.send(task)
            except (OSError, ValueError) as exc:
                future.set_exception(WorkerLostError(f"the worker could not be reached: {exc}"))
                continue
            slot.task, slot.future, slot.killed, slot.started = task, future, None, None

    def _finish(self, slot: _Slot, message: tuple[str, Any] | None) -> None:
        """The slot's run ended: with a message from the worker, or (None) with its death."""
        future, killed = slot.future, slot.killed
        slot.task, slot.future, slot.killed = None, None, None
        if future is None:
            return
        if message is None:
            code = slot.process.exitcode if slot.process is not None else None
            why = f"killed ({killed})" if killed else _exit_text(code)
            future.set_exception(WorkerLostError(f"the worker process {why}", killed))
        elif message[0] == "done":
            slot.failures, slot.ran = 0, slot.ran + 1
            future.set_result(message[1])
        else:
            slot.failures = 0
            future.set_exception(message[1])

    def _reap(self, slot: _Slot) -> None:
        """The slot's process died: fail its run, schedule a restart."""
        with contextlib.suppress(OSError, ValueError, EOFError):
            while slot.conn is not None and slot.conn.poll():  # an answer sent before dying
                self._finish(slot, slot.conn.recv())
        if slot.process is not None:
            slot.process.join(1.0)  # first: the run's error names the exit code
        if slot.busy:
            self._finish(slot, None)
        if slot.process is not None and slot.process.exitcode not in (0, None, -signal.SIGKILL):
            slot.failures += 1
        if slot.conn is not None:
            slot.conn.close()
        slot.process, slot.conn = None, None
        delay = min(MAX_RESTART_DELAY_S, 0.5 * (2**slot.failures - 1))
        slot.not_before = time.monotonic() + delay

    def _supervise(self) -> None:
        try:
            while self._tick():
                pass
        finally:
            self._teardown()

    def _tick(self) -> bool:
        """One round: (re)start processes, assign tasks, wait for an event. False: stop."""
        now = time.monotonic()
        with self._lock:
            closing = self._closing
            if closing and (not any(s.busy for s in self._slots) or now >= self._close_by):
                return False
            for slot in self._slots:
                if slot.process is None and not closing and now >= slot.not_before:
                    try:
                        self._start(slot)
                    except Exception:
                        logger.exception("a worker process could not be started")
                        slot.failures += 1
                        slot.not_before = now + min(MAX_RESTART_DELAY_S, 2.0**slot.failures)
            self._assign()
            live = [s for s in self._slots if s.process is not None]
        waitables: list[Any] = [self._wake_r]
        waitables += [s.conn for s in live] + [s.process.sentinel for s in live]
        ready = wait(waitables, timeout=0.5)
        if self._wake_r in ready:
            with contextlib.suppress(OSError, EOFError):
                while self._wake_r.poll():
                    self._wake_r.recv_bytes()
        with self._lock:
            for slot in live:
                if slot.conn in ready:
                    try:
                        message = slot.conn.recv() if slot.conn is not None else None
                    except (EOFError, OSError):
                        message = None
                    if message is not None and message[0] == "started":
                        slot.started = time.monotonic()
                        continue
                    if message is not None:
                        self._finish(slot, message)
                        continue
                if slot.process is not None and (
                    slot.process.sentinel in ready or slot.conn in ready
                ):
                    self._reap(slot)
        return True

    def _teardown(self) -> None:
        """Kill runs still going, end idle processes, and fail what is left."""
        with self._lock:
            slots = [s for s in self._slots if s.process is not None]
            for slot in slots:
                if slot.busy:
                    slot.killed = "shutdown"
                    _kill_group(slot.process.pid)
                elif slot.conn is not None:
                    with contextlib.suppress(OSError, ValueError):
                        slot.conn.send(None)
        for slot in slots:
            slot.process.join(5.0)
            if slot.process.is_alive():
                _kill_group(slot.process.pid)
                slot.process.join(2.0)
            with self._lock:
                self._reap(slot)
        for conn in (self._wake_r, self._wake_w):
            conn.close()


def _exit_text(code: int | None) -> str:
    """How a worker process ended by itself, for the job's attempt log."""
    if code is not None and code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        oom = " (out of memory? the OOM killer sends it)" if code == -signal.SIGKILL else ""
        return f"was killed by {name}{oom}"
    return f"exited with code {code}"


def _kill_group(pid: int) -> None:
    """SIGKILL the process group led by ``pid`` (the worker and its loky workers), or the
    process alone if it leads none."""
    try:
        if os.getpgid(pid) == pid:
            os.killpg(pid, signal.SIGKILL)
            return
    except OSError:
        pass
    with contextlib.suppress(OSError):
        os.kill(pid, signal.SIGKILL)
