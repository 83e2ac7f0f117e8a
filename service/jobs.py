"""Jobs: the dispatcher that feeds queued jobs to the workers and keeps their leases.

The event loop never computes. :class:`JobManager` takes queued jobs from the store (oldest
first, at most ``workers`` at a time), hands each to a :class:`~service.executors.JobExecutor`
as a picklable :class:`~service.run.JobTask`, and :func:`~service.run.run_job` — in a worker
process — reads the spec from the store, calls :func:`certify.pipeline.certify`, writes progress
while it runs, checks the cancel flag between Monte-Carlo batches, and writes the signed
certificate. Every write is fenced by the run's attempt number (see :mod:`service.store`). On
start-up, jobs a crash left running are queued again and re-run from their spec; the seed in
the spec makes the re-run's numbers identical.

An executor is anything with ``submit(task) -> Future`` and ``shutdown()``: a spawn process pool
(default, :mod:`service.workers`), a thread pool (tests, small deployments), or a Dask cluster
(:mod:`service.executors`). This module re-exports the names its users import from it.

Many replicas (``certify serve`` processes on one PostgreSQL store) each run a JobManager; they
share nothing but the store. A replica renews the lease of every job it runs; when it dies
(or cannot reach the store) the leases run out and any replica re-claims those jobs. A run
whose lease expired stops at its next check; every write it would still make is fenced.
"""

from __future__ import annotations

import functools
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any, Literal

from certify.base.errors import CanceledError, TimedOutError
from service import leases
from service.errors import WorkerLostError
from service.executors import DaskJobExecutor as DaskJobExecutor  # re-exported
from service.executors import JobExecutor
from service.executors import ThreadJobExecutor as ThreadJobExecutor  # re-exported
from service.problems import problem_for
from service.run import JobOutcome, JobTask, canceled_detail
from service.run import _Watch as _Watch  # re-exported
from service.store.base import JobRecord, Store, StoreUnavailableError

logger = logging.getLogger("service.jobs")


# --------------------------------------------------------------------------------------------
# Dispatcher (runs in the server process)


def lost_problem(max_attempts: int, last: str | None = None) -> dict[str, Any]:
    """The error of a job whose runs were lost ``max_attempts`` times (no further re-run);
    ``last``: how the last one was lost, when known. Not the spec's fault: ``worker-lost``."""
    how = f"; the last time: {last}" if last else ""
    problem = problem_for(WorkerLostError("lost")).to_dict()
    problem["detail"] = (
        f"the job's run was lost {max_attempts} times, the most allowed (CERTIFY_MAX_ATTEMPTS): "
        f"its worker process or replica died, or could not reach the store, each time{how}. "
        "This is not the spec's fault; it is not re-run again. Submit it again, or raise "
        "CERTIFY_MAX_ATTEMPTS"
    )
    problem["attempts"] = max_attempts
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
    was lost is left to its new owner. A run whose worker process died by itself (the OOM
    killer, a crash) is not the spec's fault: its job is queued again after a back-off
    (``retry_backoff_s``, doubled per attempt) and fails ``worker-lost`` only after
    ``max_attempts`` runs. Claims are fair across tenants, each within ``tenant_max_running``
    (see :mod:`service.store.queue`).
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
        tenant_max_running: int = 0,
        retry_backoff_s: float = 2.0,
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
        self.tenant_max_running, self.retry_backoff_s = tenant_max_running, retry_backoff_s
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
                    tenant_max_running=self.tenant_max_running,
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
        elif isinstance(exc, WorkerLostError):  # died by itself: OOM killer, a crash
            outcome = self._worker_lost(job, str(exc))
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

    def _worker_lost(self, job: JobRecord, reason: str) -> JobOutcome:
        """The worker running ``job`` died: not the spec's fault, so the job is queued again
        after a back-off, on whichever worker claims it, until ``max_attempts`` runs."""
        problem = lost_problem(max(job.attempt, self.max_attempts), reason)  # used if final
        problem["instance"] = f"/jobs/{job.id}"
        try:
            status = self.store.requeue_lost(
                job.id,
                job.attempt,
                reason=reason,
                replica=self.replica,
                max_attempts=self.max_attempts,
                backoff_s=self.retry_backoff_s,
                lost_error=problem,
            )
        except StoreUnavailableError:  # the lease runs out and the job is re-claimed
            logger.error("worker loss not recorded; the job is re-run", extra={"job_id": job.id})
            return JobOutcome(job.id, job.attempt, "superseded")
        extra = {"job_id": job.id, "attempt": job.attempt, "reason": reason, "outcome": status}
        logger.warning("job run lost with its worker", extra=extra)
        if status in ("failed", "canceled"):
            return JobOutcome(job.id, job.attempt, status)
        return JobOutcome(job.id, job.attempt, "superseded")  # queued again (or fenced out)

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
