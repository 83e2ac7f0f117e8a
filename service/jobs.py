"""Jobs: the worker that runs one certification, the executors it runs on, and the dispatcher.

The event loop never computes. :class:`JobManager` takes queued jobs from the store (oldest
first, at most ``workers`` at a time), hands each to a :class:`JobExecutor` as a picklable
:class:`JobTask`, and :func:`run_job` — in a worker process — reads the spec from the store,
calls :func:`certify.pipeline.certify`, writes progress while it runs, checks the cancel flag
between Monte-Carlo batches, and writes the signed certificate. Every write is fenced by the
run's attempt number (see :mod:`service.store`). On start-up, jobs a crash left running are
queued again and re-run from their spec; the seed in the spec makes the re-run's numbers
identical.

An executor is anything with ``submit(task) -> Future`` and ``shutdown()``: a spawn process pool
(default), a thread pool (tests, small deployments), or a Dask cluster.

Many replicas (``certify serve`` processes on one PostgreSQL store) each run a JobManager; they
share nothing but the store. A replica renews the lease of every job it runs; when it dies
(or cannot reach the store) the leases run out and any replica re-claims those jobs. A run
whose lease expired stops at its next check; every write it would still make is fenced.
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import logging
import os
import threading
import time
import warnings
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Any, Literal, Protocol, TypeVar

from certify.base.deadline import Checkpoint
from certify.base.errors import CanceledError, ConvergenceWarning, StageError, TimedOutError
from certify.daskrun import backend_for
from service import leases
from service.errors import WorkerLostError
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


# --------------------------------------------------------------------------------------------
# Worker side (runs in a worker process or thread)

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
    from certify.pipeline import RunOptions
    from certify.statement.spec import Limits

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

    def unsuccessful(status: str, exc: BaseException) -> JobOutcome:
        problem = problem_for(exc).to_dict(f"/jobs/{task.job_id}")
        if status == "canceled":
            problem["detail"] = canceled_detail(getattr(exc, "stage", None))
        written = _retry_write(
            lambda: store.finish_unsuccessful(task.job_id, task.attempt, status, problem),  # type: ignore[arg-type]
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

    try:
        watch.progress("start", 0, 1)
        with backend_for(task.dask_scheduler), warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)  # stored with the job instead
            result = _resolve(task.certify_fn)(
                job.spec,
                signer=_keyring(task.signing_key, task.data_dir),
                progress=watch.progress,
                cancel=watch.cancel,
                options=RunOptions(n_jobs=task.n_jobs),
                limits=Limits(**task.limits),
                on_sequential=watch.sequential,
                checkpoint=checkpoint,
            )
    except TimedOutError as exc:
        logger.warning("job timed out", extra={**log, "stage": exc.stage})
        return unsuccessful("failed", exc)
    except CanceledError as exc:
        if watch.reason in (None, "canceled"):
            return unsuccessful("canceled", exc)
        logger.info("job run stopped", extra={**log, "reason": watch.reason})
        return JobOutcome(task.job_id, task.attempt, "superseded")
    except Exception as exc:
        if problem_for(exc).status >= 500:
            logger.exception("job failed unexpectedly", extra=log)
        elif isinstance(exc, StageError):  # the cause's traceback, for the operator
            cause = exc.__cause__ or exc
            logger.warning(
                "job failed in a stage",
                exc_info=(type(cause), cause, cause.__traceback__),
                extra={**log, "stage": exc.stage},
            )
        return unsuccessful("failed", exc)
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


# --------------------------------------------------------------------------------------------
# Executors


class JobExecutor(Protocol):
    """Where job runs execute. ``submit`` must not block; ``shutdown`` stops runs between
    batches (they stay ``running`` in the store and are re-run on the next start). An executor
    that can end one run by force also has ``kill(job_id, attempt, reason) -> bool`` (its
    future then fails with WorkerLostError(killed=reason)); see service.workers."""

    def submit(self, task: JobTask) -> Future[JobOutcome]: ...

    def shutdown(self, grace_s: float = 5.0) -> None: ...


class ThreadJobExecutor:
    """Runs jobs in threads of this process (numpy releases the GIL in the heavy parts)."""

    def __init__(self, workers: int) -> None:
        self._stop = threading.Event()
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="certify-job")

    def submit(self, task: JobTask) -> Future[JobOutcome]:
        return self._pool.submit(run_job, task, self._stop)

    def shutdown(self, grace_s: float = 5.0) -> None:
        self._stop.set()
        self._pool.shutdown(wait=True, cancel_futures=True)


class DaskJobExecutor:
    """Whole jobs as tasks on a Dask cluster (``CERTIFY_EXECUTOR=dask``).

    Each job runs :func:`run_job` on one cluster worker; that worker must reach the same store
    (the PostgreSQL URL, or the SQLite file of a shared data directory) and the signing key.
    Inside the job the Monte-Carlo runs in the worker's own process (``n_jobs=1``, no nested
    cluster client: Dask workers are daemonic and may not start process pools), so the
    cluster's parallelism is across jobs. Cancel and progress go through the store as with the
    process pool; a job lost with its worker is retried by the scheduler, and ``attempt``
    fencing keeps a stale run from writing.
    """

    def __init__(self, address: str) -> None:
        from distributed import Client

        self._client = Client(address, set_as_default=False)
        self._futures: set[Any] = set()
        self._lock = threading.Lock()

    def submit(self, task: JobTask) -> Future[JobOutcome]:
        on_cluster = replace(task, dask_scheduler=None, n_jobs=1)
        remote = self._client.submit(
            run_job, on_cluster, pure=False, key=f"certify-job-{task.job_id}-{task.attempt}"
        )
        out: Future[JobOutcome] = Future()
        out.set_running_or_notify_cancel()

        def relay(f: Any) -> None:
            with self._lock:
                self._futures.discard(f)
            try:
                out.set_result(f.result())
            except BaseException as exc:
                out.set_exception(exc)

        with self._lock:
            self._futures.add(remote)
        remote.add_done_callback(relay)
        return out

    def shutdown(self, grace_s: float = 5.0) -> None:
        with self._lock:
            pending = list(self._futures)
        for f in pending:
            f.cancel()  # the job stays `running` in the store and is re-run on the next start
        self._client.close(timeout=grace_s)


# --------------------------------------------------------------------------------------------
# Dispatcher (runs in the server process)


def lost_problem(max_attempts: int) -> dict[str, Any]:
    """The error of a job whose runs were lost ``max_attempts`` times (no further re-run)."""
    problem = problem_for(RuntimeError()).to_dict()
    problem["detail"] = (
        f"the job's run was lost {max_attempts} times (its replica or worker died, or could "
        "not reach the store, each time); it is not re-run again. Submit it again, or raise "
        "CERTIFY_MAX_ATTEMPTS"
    )
    return problem


@dataclass
class _Run:
    """A run in flight, as the manager sees it."""

    future: Future[JobOutcome]
    started: float  # time.monotonic() when handed to the executor
    told: tuple[str, float] | None = None  # (why it must stop, since when)
    killed: bool = False


class JobManager:
    """Feeds claimable jobs to the executor, at most ``workers`` at a time, and keeps the
    leases of the jobs it runs.

    One dispatcher thread claims jobs; :meth:`wake` (after a job is created or a run
    finishes) makes it look at once, and it looks every ``sweep_s`` anyway, which is also how
    jobs whose lease expired on another replica are found. A second thread renews the lease of
    every job in flight every ``lease_s / 4`` seconds. A third one polices the runs: a run is
    told to stop by the store (cancel, delete, lost lease) or by its time limit
    (``job_timeout_s``) and polls for that itself; one that has not stopped ``stop_grace_s``
    seconds later is killed through the executor (``kill``), so a stuck run never holds a
    worker. A killed run's job ends ``canceled``, or ``failed`` as timed out; one whose lease
    was lost is left to its new owner.
    """

    def __init__(
        self,
        store: Store,
        executor: JobExecutor,
        task_for: Callable[[JobRecord], JobTask],
        workers: int,
        on_finished: Callable[[JobOutcome], None] | None = None,
        sweep_s: float = 1.0,
        *,
        lease_s: float = 30.0,
        max_attempts: int = 5,
        replica: str | None = None,
        job_timeout_s: float | None = None,
        stop_grace_s: float = 10.0,
    ) -> None:
        self.store, self.executor, self.task_for, self.workers = store, executor, task_for, workers
        self.on_finished = on_finished or (lambda outcome: None)
        self.sweep_s = sweep_s
        self.lease_s, self.max_attempts = lease_s, max_attempts
        self.replica = replica or leases.this_replica()
        self._lost_problem = lost_problem(max_attempts)
        self._lock = threading.RLock()  # one claimer at a time
        self._flight = threading.Lock()  # guards _in_flight (never held around a store call)
        self._in_flight: dict[tuple[str, int], _Run] = {}  # (job id, attempt)
        self.job_timeout_s, self.stop_grace_s = job_timeout_s, stop_grace_s
        self._stopping = threading.Event()
        self._wakeup = threading.Event()
        self._threads: list[threading.Thread] = []
        self._store_down_since: float | None = None

    @property
    def in_flight(self) -> int:
        with self._flight:
            return len(self._in_flight)

    def start(self) -> None:
        try:
            for job_id in self.store.expire_leases(leases.is_dead):
                logger.warning(
                    "re-running a job whose replica died (a crash before this start)",
                    extra={"job_id": job_id},
                )
        except StoreUnavailableError:
            logger.warning("store unavailable at start; dead replicas' jobs wait for their lease")
        start = getattr(self.executor, "start", None)
        if start is not None:
            start()  # warm workers before the first job
        for target, name in (
            (self._dispatch, "certify-dispatch"),
            (self._renew, "certify-lease"),
            (self._police, "certify-police"),
        ):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)

    def wake(self) -> None:
        """Ask the dispatcher to look for queued jobs now (non-blocking)."""
        self._wakeup.set()

    def _store_state(self, exc: StoreUnavailableError | None) -> None:
        """Log an outage of the store once when it starts and once when it ends."""
        if exc is not None and self._store_down_since is None:
            self._store_down_since = time.monotonic()
            logger.error("the store is unavailable", extra={"error": str(exc)})
        elif exc is None and self._store_down_since is not None:
            down = time.monotonic() - self._store_down_since
            self._store_down_since = None
            logger.warning("the store is available again", extra={"down_s": round(down, 3)})

    def _dispatch(self) -> None:
        while not self._stopping.is_set():
            try:
                if self.kick():
                    self._store_state(None)
            except StoreUnavailableError as exc:
                self._store_state(exc)
            except Exception:  # keep dispatching; the error is in the log
                logger.exception("dispatch failed")
            self._wakeup.wait(self.sweep_s)
            self._wakeup.clear()

    def _renew(self) -> None:
        while not self._stopping.wait(self.lease_s / 4):
            with self._flight:
                running = list(self._in_flight)
            for job_id, attempt in running:
                try:
                    held = self.store.renew_lease(job_id, attempt, self.lease_s)
                except StoreUnavailableError as exc:
                    self._store_state(exc)
                    continue
                except Exception:
                    logger.exception("lease renewal failed", extra={"job_id": job_id})
                    continue
                self._store_state(None)
                if not held:  # finished just now, re-claimed elsewhere, or expired: it stops
                    logger.info("lease not renewed", extra={"job_id": job_id, "attempt": attempt})

    def kick(self) -> bool:
        """Start claimable jobs while there is a free worker. True if the store was asked."""
        asked = False
        with self._lock:
            while not self._stopping.is_set() and self.in_flight < self.workers:
                asked = True
                job = self.store.claim_next(
                    owner=self.replica,
                    lease_s=self.lease_s,
                    max_attempts=self.max_attempts,
                    lost_error=self._lost_problem,
                )
                if job is None:
                    return asked
                logger.info("job dispatched", extra={"job_id": job.id, "attempt": job.attempt})
                try:
                    future = self.executor.submit(self.task_for(job))
                except Exception as exc:
                    # never leave a claimed job `running` with nothing running it
                    logger.exception("job could not be started", extra={"job_id": job.id})
                    problem = problem_for(exc).to_dict(f"/jobs/{job.id}")
                    problem["detail"] = "the job could not be handed to a worker"
                    self.store.finish_unsuccessful(job.id, job.attempt, "failed", problem)
                    self.on_finished(JobOutcome(job.id, job.attempt, "failed"))
                    continue
                with self._flight:
                    self._in_flight[(job.id, job.attempt)] = _Run(future, time.monotonic())
                future.add_done_callback(functools.partial(self._finished, job))
        return asked

    def _police(self) -> None:
        """Kill runs that were told to stop ``stop_grace_s`` ago and are still going."""
        period = min(1.0, self.stop_grace_s / 4)
        while not self._stopping.wait(period):
            with self._flight:
                runs = [(key, run) for key, run in self._in_flight.items() if not run.killed]
            for key, run in runs:
                try:
                    self._police_run(key, run)
                except StoreUnavailableError:
                    pass  # the lease decides; the next round asks again
                except Exception:
                    logger.exception("policing a run failed", extra={"job_id": key[0]})

    def _police_run(self, key: tuple[str, int], run: _Run) -> None:
        now = time.monotonic()
        limit = self.job_timeout_s
        since = self._running_since(key, run)
        if run.told is None and limit is not None and since is not None and now >= since + limit:
            run.told = ("timed out", since + limit)
        if run.told is None:
            why = self.store.should_stop(*key)
            if why is not None:
                run.told = (why, now)
        if run.told is None or now < run.told[1] + self.stop_grace_s or run.future.done():
            return
        kill = getattr(self.executor, "kill", None)
        run.killed = True
        if kill is not None and kill(key[0], key[1], run.told[0]):
            return
        # A thread or a Dask task cannot be killed: the job is recorded all the same (the
        # run's later writes are fenced out), so it never stays `running` for ever.
        logger.error(
            "a run that was told to stop goes on, and this executor cannot kill it",
            extra={"job_id": key[0], "attempt": key[1], "reason": run.told[0]},
        )
        outcome = self._killed(key[0], key[1], run.told[0], how="abandoned")
        if outcome.status != "superseded":
            self.on_finished(outcome)

    def _running_since(self, key: tuple[str, int], run: _Run) -> float | None:
        """When the run began: the executor knows (a worker process may take seconds to
        start), else when it was handed over."""
        since = getattr(self.executor, "running_since", None)
        return run.started if since is None else since(*key)

    def _killed(self, job_id: str, attempt: int, reason: str, how: str = "killed") -> JobOutcome:
        """Record the job of a run the manager stopped by force (``reason``: why it had to
        stop; ``how``: ``killed``, or ``abandoned`` where the executor cannot kill)."""
        status: Literal["failed", "canceled"]
        what = "its worker was killed" if how == "killed" else "it was abandoned, still running"
        if reason == "timed out":
            current = self.store.get_job(job_id)
            stage = (current.stage if current is not None else None) or "start"
            problem = problem_for(TimedOutError(stage, self.job_timeout_s)).to_dict(
                f"/jobs/{job_id}"
            )
            problem["detail"] += f" (the run did not stop by itself; {what})"
            status = "failed"
        elif reason == "canceled":
            problem = problem_for(CanceledError()).to_dict(f"/jobs/{job_id}")
            problem["detail"] = canceled_detail(None) + f"; the run did not stop by itself: {what}"
            status = "canceled"
        else:  # deleted, superseded, expired: nothing of this run may be written
            return JobOutcome(job_id, attempt, "superseded")
        logger.warning(f"job {status}: {what}", extra={"job_id": job_id})
        written = self.store.finish_unsuccessful(job_id, attempt, status, problem)
        return JobOutcome(job_id, attempt, status if written else "superseded")

    def _finished(self, job: JobRecord, future: Future[JobOutcome]) -> None:
        with self._flight:
            self._in_flight.pop((job.id, job.attempt), None)
        if future.cancelled() or self._stopping.is_set():
            return
        exc = future.exception()
        if isinstance(exc, WorkerLostError) and exc.killed is not None:
            try:
                outcome = self._killed(job.id, job.attempt, exc.killed)
            except StoreUnavailableError:
                logger.error("kill not recorded; the job is re-run", extra={"job_id": job.id})
                outcome = JobOutcome(job.id, job.attempt, "superseded")
        elif isinstance(exc, StoreUnavailableError):
            # the run could not read or write the store: its lease runs out and it is re-run
            logger.error("job run lost: the store is unavailable", extra={"job_id": job.id})
            outcome = JobOutcome(job.id, job.attempt, "superseded")
        elif exc is not None:
            logger.error("job run crashed", extra={"job_id": job.id, "error": type(exc).__name__})
            problem = problem_for(RuntimeError()).to_dict(f"/jobs/{job.id}")
            problem["detail"] = "the worker running this job exited unexpectedly"
            try:
                self.store.finish_unsuccessful(job.id, job.attempt, "failed", problem)
            except StoreUnavailableError:
                logger.error("crash not recorded; the job is re-run", extra={"job_id": job.id})
            outcome = JobOutcome(job.id, job.attempt, "failed")
        else:
            outcome = future.result()
        try:
            self.on_finished(outcome)
        finally:
            self.wake()

    def stop(self, grace_s: float = 5.0) -> None:
        """Stop claiming, stop the runs (between batches), and give their jobs back to the
        store at once so that another replica (or the next start) takes them over."""
        self._stopping.set()
        self._wakeup.set()
        for thread in self._threads:
            thread.join(timeout=max(self.sweep_s, self.lease_s / 4) + 1)
        with self._flight:
            interrupted = list(self._in_flight)
        self.executor.shutdown(grace_s)
        for job_id, attempt in interrupted:
            try:
                if self.store.release(job_id, attempt):
                    logger.info("job released at shutdown", extra={"job_id": job_id})
            except StoreUnavailableError:
                logger.warning("job not released (store unavailable); its lease runs out",
                               extra={"job_id": job_id})  # fmt: skip
