"""The executors a job runs on: threads of this process, or a Dask cluster.

An executor is anything with ``submit(task) -> Future`` and ``shutdown()`` (:class:`JobExecutor`);
the default, supervised spawned processes, is :mod:`service.workers`.
"""

from __future__ import annotations

import threading
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import replace
from typing import Any, Protocol

from service.run import JobOutcome, JobTask, run_job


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
