"""One run of one job: the worker's side (runs in a worker process or thread).

:func:`run_job` reads the job's spec from the store, calls :func:`certify.pipeline.certify`,
writes progress while it runs (:class:`_Watch`, which also tells the run to stop: cancel,
delete, a lost lease, the service's shutdown), and writes the signed certificate or the
problem. Every write is fenced by the run's attempt number (see :mod:`service.store`); a write
the store refuses for a while is retried for at most the lease (:func:`_retry_write`).
:class:`JobTask` is everything a worker needs (picklable), :class:`JobOutcome` what it ended
with. The dispatcher and the executors are :mod:`service.jobs` and :mod:`service.executors`.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import os
import threading
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, TypeVar

from certify.base.deadline import Checkpoint
from certify.base.errors import CanceledError, ConvergenceWarning, StageError, TimedOutError
from certify.daskrun import backend_for
from service.problems import problem_for
from service.store import open_store
from service.store.base import JobRecord, Store, StoreRefusedError, StoreUnavailableError

logger = logging.getLogger("service.jobs")

DEFAULT_CERTIFY_FN = "certify.pipeline:certify"
W = TypeVar("W")
CertifyFn = Callable[..., Any]


@dataclass(frozen=True)
class JobTask:
    """Everything a worker needs to run one attempt of one job (picklable)."""

    job_id: str
    attempt: int
    store_url: str
    data_dir: str
    signing_key: str | None
    n_jobs: int | None = None
    progress_interval_s: float = 0.2
    limits: Mapping[str, int] = field(default_factory=dict)
    certify_fn: str | CertifyFn = DEFAULT_CERTIFY_FN
    dask_scheduler: str | None = None
    lease_s: float = 30.0  # how long a result write is retried while the store is unavailable
    pool_size: int = 2  # connections of the worker process's store (PostgreSQL)
    job_timeout_s: float | None = None  # wall-clock limit of the run (CERTIFY_JOB_TIMEOUT)


@dataclass(frozen=True)
class JobOutcome:
    """What one run ended with. ``superseded``: another attempt owns the job, or its lease
    expired, or the store could not be written: nothing was written, the job is (re-)run by
    whoever owns it now."""

    job_id: str
    attempt: int
    status: str
    realizations: int = 0
    duration_s: float | None = None
    montecarlo_s: float | None = None


_KEYRINGS: dict[tuple[str | None, str], Any] = {}
_STORES: dict[str, Store] = {}
_STORES_LOCK = threading.Lock()
_WORKER_STOP: Any = None  # the shutdown flag of process workers (set by init_worker)


class SharedFlag:
    """A set-once flag in shared memory (no semaphores to leak), with Event's two methods."""

    def __init__(self, ctx: Any) -> None:
        self._value = ctx.RawValue("b", 0)

    def set(self) -> None:
        self._value.value = 1

    def is_set(self) -> bool:
        return bool(self._value.value)


def init_worker(stop_event: Any, log_level: str, log_json: bool) -> None:
    """Set up a worker process: the executor's shutdown flag and the log format."""
    global _WORKER_STOP
    _WORKER_STOP = stop_event
    from service import logs

    logs.configure(log_level, log_json)


def _resolve(fn: str | CertifyFn) -> CertifyFn:
    if callable(fn):
        return fn
    module, _, attr = fn.partition(":")
    return getattr(importlib.import_module(module), attr)


def _keyring(signing_key: str | None, data_dir: str) -> Any:
    from certify.statement.keys import load_keyring

    key = (signing_key, data_dir)
    if key not in _KEYRINGS:
        _KEYRINGS[key] = load_keyring(signing_key, data_dir)
    return _KEYRINGS[key]


def _store(url: str, pool_size: int) -> Store:
    """One store per worker process and URL (a PostgreSQL store keeps a connection pool)."""
    with _STORES_LOCK:
        if url not in _STORES:
            try:  # never a new one: a store gone under the service is unavailable, not empty
                _STORES[url] = open_store(url, pool_size=pool_size, create=False)
            except StoreRefusedError as e:
                raise StoreUnavailableError(str(e)) from e
        return _STORES[url]


def _retry_write(write: Callable[[], W], window_s: float, log: Mapping[str, Any]) -> W | None:
    """``write()`` retried while the store is unavailable, for at most ``window_s`` seconds;
    None if it never got through (the lease then runs out and the job is re-run)."""
    deadline = time.monotonic() + window_s
    delay = 0.1
    while True:
        try:
            return write()
        except StoreUnavailableError as exc:
            if time.monotonic() + delay > deadline:
                logger.error("result not written: the store stays unavailable", extra=dict(log))
                return None
            logger.warning("store unavailable; retrying the write", extra={**log, "why": str(exc)})
            time.sleep(delay)
            delay = min(2 * delay, 2.0)


class _Watch:
    """The progress and cancel callbacks of one run; both read and write the store, throttled."""

    def __init__(self, store: Store, task: JobTask, stop_event: Any) -> None:
        self.store, self.task, self.stop_event = store, task, stop_event
        self.parent = os.getppid()
        self.reason: str | None = None
        self._lock = threading.RLock()  # polled by the run's thread and its relay threads
        self._last_write = 0.0
        self._last_check = 0.0
        self._stage: str | None = None
        self._detail: dict[str, Any] | None = None  # not yet written

    def _check(self, force: bool = False) -> bool:
        with self._lock:
            return self._check_locked(force)

    def _check_locked(self, force: bool) -> bool:
        now = time.monotonic()
        if self.reason is None and (
            force or now - self._last_check >= self.task.progress_interval_s
        ):
            self._last_check = now
            if self.stop_event is not None and self.stop_event.is_set():
                self.reason = "shutdown"
            elif os.getppid() != self.parent:
                self.reason = "orphaned"  # the service died; the re-run owns the job now
            else:
                # store unavailable: go on; if the outage outlasts the lease, a check says so
                with contextlib.suppress(StoreUnavailableError):
                    self.reason = self.store.should_stop(self.task.job_id, self.task.attempt)
        return self.reason is not None

    def cancel(self) -> bool:
        return self._check()

    def sequential(self, state: Any) -> None:
        """The running confidence sequence (``montecarlo.stop``), written with the next progress."""
        self._detail = {
            "sequential": {  # schemas.SequentialPublic
                "drawn": state.drawn,
                "successes": state.successes,
                "interval": [state.lower, state.interval.hi],
                "decision": state.decision,
            }
        }
        if state.decision != "continue":
            self._stage = None  # a decision is written at once

    def progress(self, stage: str, done: int, total: int) -> None:
        with self._lock:
            self._progress(stage, done, total)

    def _progress(self, stage: str, done: int, total: int) -> None:
        now = time.monotonic()
        changed = stage != self._stage or done >= total
        if changed or now - self._last_write >= self.task.progress_interval_s:
            self._stage, self._last_write = stage, now
            detail, self._detail = self._detail, None
            try:
                owned = self.store.set_progress(
                    self.task.job_id, self.task.attempt, stage, done, total, detail
                )
            except StoreUnavailableError:
                owned = True  # progress is best effort; fencing and the lease decide
                self._detail = self._detail or detail  # written with the next progress
            if not owned:
                self._check(force=True)
                self.reason = self.reason or "superseded"
        if self._check():
            raise CanceledError(f"stopped: {self.reason}", stage)


def _spec_digest(result: Any) -> str | None:
    """The certificate's spec_digest (the store keeps the job's spec under it, for replay)."""
    statement = getattr(result, "statement", None) or {}
    digest = (statement.get("predicate") or {}).get("spec_digest")
    return digest if isinstance(digest, str) else None


def run_job(task: JobTask, stop_event: Any = None) -> JobOutcome:
    """Run one attempt of one job and write its outcome to the store (the worker's body)."""
    # imported before the time limit starts: a fresh worker's first import of the stack is slow
    import certify.pipeline
    import certify.statement.spec  # noqa: F401

    t0 = time.monotonic()
    log = {"job_id": task.job_id, "attempt": task.attempt}
    store = _store(task.store_url, task.pool_size)
    job = store.get_job(task.job_id)
    if job is None or job.attempt != task.attempt or job.status != "running":
        return JobOutcome(task.job_id, task.attempt, "superseded")
    watch = _Watch(store, task, stop_event if stop_event is not None else _WORKER_STOP)
    # the time limit; the pipeline folds ``cancel=watch.cancel`` (the store's flag) into it
    checkpoint = Checkpoint.within(task.job_timeout_s)
    logger.info("job started", extra={**log, "realizations": job.realizations})
    try:
        result = _certify(task, job, watch, checkpoint)
    except TimedOutError as exc:
        logger.warning("job timed out", extra={**log, "stage": exc.stage})
        return _unsuccessful(store, task, "failed", exc, t0)
    except CanceledError as exc:
        if watch.reason in (None, "canceled"):
            return _unsuccessful(store, task, "canceled", exc, t0)
        logger.info("job run stopped", extra={**log, "reason": watch.reason})
        return JobOutcome(task.job_id, task.attempt, "superseded")
    except Exception as exc:
        _log_failure(exc, log)
        return _unsuccessful(store, task, "failed", exc, t0)
    return _succeeded(store, task, job, result, t0)


def _certify(task: JobTask, job: JobRecord, watch: _Watch, checkpoint: Checkpoint) -> Any:
    """The certification of ``job``'s spec, signed, with the run's progress and stop callbacks."""
    from certify.pipeline import RunOptions
    from certify.statement.spec import Limits

    watch.progress("start", 0, 1)
    with backend_for(task.dask_scheduler), warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # stored with the job instead
        return _resolve(task.certify_fn)(
            job.spec,
            signer=_keyring(task.signing_key, task.data_dir),
            progress=watch.progress,
            cancel=watch.cancel,
            options=RunOptions(n_jobs=task.n_jobs),
            limits=Limits(**task.limits),
            on_sequential=watch.sequential,
            checkpoint=checkpoint,
        )


def _log_failure(exc: Exception, log: Mapping[str, Any]) -> None:
    """A failed run's log line: the traceback of a bug (5xx), the cause of a stage's error."""
    if problem_for(exc).status >= 500:
        logger.exception("job failed unexpectedly", extra=dict(log))
    elif isinstance(exc, StageError):  # the cause's traceback, for the operator
        cause = exc.__cause__ or exc
        logger.warning(
            "job failed in a stage",
            exc_info=(type(cause), cause, cause.__traceback__),
            extra={**log, "stage": exc.stage},
        )


def _unsuccessful(
    store: Store,
    task: JobTask,
    status: Literal["failed", "canceled"],
    exc: BaseException,
    t0: float,
) -> JobOutcome:
    """Write the problem of a run that failed or was canceled; ``superseded`` if fenced out."""
    log = {"job_id": task.job_id, "attempt": task.attempt}
    problem = problem_for(exc).to_dict(f"/jobs/{task.job_id}")
    if status == "canceled":
        problem["detail"] = canceled_detail(getattr(exc, "stage", None))
    written = _retry_write(
        lambda: store.finish_unsuccessful(task.job_id, task.attempt, status, problem),
        task.lease_s,
        log,
    )
    logger.info(f"job {status}", extra={**log, "error": problem.get("error", "")})
    return JobOutcome(
        task.job_id,
        task.attempt,
        status if written else "superseded",
        duration_s=time.monotonic() - t0,
    )


def _succeeded(store: Store, task: JobTask, job: JobRecord, result: Any, t0: float) -> JobOutcome:
    """Write the signed certificate of a finished run (or the cancel that came just before)."""
    log = {"job_id": task.job_id, "attempt": task.attempt}
    envelope = result.envelope
    timings = dict(getattr(result, "timings", {}) or {})
    notes = tuple(getattr(result, "warnings", ()))
    for note in notes:
        logger.warning("convergence warning", extra={**log, "warning": note})
    late_cancel = problem_for(CanceledError()).to_dict(f"/jobs/{task.job_id}")
    late_cancel["detail"] = (
        canceled_detail("sign") + ": the computation had just finished; its certificate was "
        "discarded"
    )
    written = _retry_write(
        lambda: store.finish_succeeded(
            task.job_id,
            task.attempt,
            envelope=envelope,
            keyid=envelope["signatures"][0]["keyid"],
            timings=timings,
            warnings=notes,
            canceled_error=late_cancel,
            spec_digest=_spec_digest(result),
        ),
        task.lease_s,
        log,
    )
    duration = time.monotonic() - t0
    logger.info(
        f"job {written}" if written else "job result discarded (superseded)",
        extra={**log, "duration_s": round(duration, 3)},
    )
    return JobOutcome(
        task.job_id,
        task.attempt,
        written or "superseded",
        realizations=getattr(getattr(result, "montecarlo", None), "realizations", job.realizations),
        duration_s=duration,
        montecarlo_s=timings.get("montecarlo"),
    )


def canceled_detail(stage: str | None) -> str:
    """The ``detail`` of a canceled job's problem."""
    return "canceled on request" + ("" if stage is None else f" (in stage {stage})")
