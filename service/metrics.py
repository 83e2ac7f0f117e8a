"""Prometheus metrics of one app instance (its own registry, so apps never share counters).

- ``certify_jobs{state}``: jobs in each state, read from the store at scrape time;
- ``certify_queue_depth``: jobs waiting for a worker;
- ``certify_job_duration_seconds{status}``: wall time from start to finish of each run;
- ``certify_realizations_per_second``: Monte-Carlo realizations per second of the last job;
- ``certify_realizations_total``, ``certify_jobs_finished_total{status}``,
  ``certify_http_requests_total{method,route,status}``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"

_DURATION_BUCKETS = (0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300, 600, 1800, 3600)


class _StoreCollector(Collector):
    def __init__(self, counts: Callable[[], Mapping[str, int]]) -> None:
        self._counts = counts

    def collect(self) -> Iterator[GaugeMetricFamily]:
        counts = self._counts()
        jobs = GaugeMetricFamily("certify_jobs", "Jobs in each state", labels=["state"])
        for state, n in counts.items():
            jobs.add_metric([state], n)
        yield jobs
        yield GaugeMetricFamily(
            "certify_queue_depth", "Jobs queued and waiting for a worker", value=counts["queued"]
        )


class ServiceMetrics:
    def __init__(self, counts: Callable[[], Mapping[str, int]]) -> None:
        self.registry = CollectorRegistry()
        self.registry.register(_StoreCollector(counts))
        self.job_duration = Histogram(
            "certify_job_duration_seconds",
            "Wall time of a job run, start to finish",
            ["status"],
            buckets=_DURATION_BUCKETS,
            registry=self.registry,
        )
        self.jobs_finished = Counter(
            "certify_jobs_finished", "Job runs finished", ["status"], registry=self.registry
        )
        self.realizations = Counter(
            "certify_realizations", "Monte-Carlo realizations drawn", registry=self.registry
        )
        self.realizations_per_second = Gauge(
            "certify_realizations_per_second",
            "Monte-Carlo realizations per second of the last succeeded job",
            registry=self.registry,
        )
        self.requests = Counter(
            "certify_http_requests",
            "HTTP requests answered",
            ["method", "route", "status"],
            registry=self.registry,
        )

    def job_finished(
        self, status: str, duration: float | None, realizations: int, montecarlo_s: float | None
    ) -> None:
        self.jobs_finished.labels(status).inc()
        if duration is not None:
            self.job_duration.labels(status).observe(duration)
        if status == "succeeded":
            self.realizations.inc(realizations)
            if montecarlo_s and montecarlo_s > 0:
                self.realizations_per_second.set(realizations / montecarlo_s)

    def render(self) -> bytes:
        return generate_latest(self.registry)
