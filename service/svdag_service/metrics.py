"""Prometheus metrics of the API (``GET /metrics``).

Two kinds, each gathered where it is correct:

- **Cluster-wide**, read from the shared job state at each scrape
  (:class:`SharedStateCollector`): ``svdag_queue_depth`` (jobs waiting for a
  worker), ``svdag_queue_messages`` (messages in the Huey queue), ``svdag_jobs``
  by status, ``svdag_workers`` (live workers) and the
  ``svdag_build_duration_seconds`` histogram by outcome, which the workers write
  into the shared state as each build ends (workers have no HTTP port to scrape).
  Every API process answers the same values for these.
- **Per process**, counted in memory where the work happens (:class:`ApiMetrics`):
  ``svdag_dag_cache_hits_total``, ``svdag_dag_cache_misses_total`` and
  ``svdag_served_bytes_total``. A host running several uvicorn processes behind one
  port (``svdag serve --api-processes N``) uses prometheus-client's multiprocess
  mode (``PROMETHEUS_MULTIPROC_DIR``, set by ``svdag serve``), so one scrape of that
  port sums that host's processes; each host is then its own scrape target.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from prometheus_client import CollectorRegistry, Counter, generate_latest
from prometheus_client.metrics_core import GaugeMetricFamily, HistogramMetricFamily, Metric

from svdag_service.jobs.huey_queue import JobQueue
from svdag_service.jobs.models import BUILD_BUCKETS, JobStatus
from svdag_service.jobs.state import JobState

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


class SharedStateCollector:
    """Collects the cluster-wide metrics from the job state and the queue at each scrape.

    Args:
        state: the shared job state.
        queue: the Huey queue.
        live_seconds: a worker seen within this many seconds counts as live.
    """

    def __init__(self, state: JobState, queue: JobQueue, live_seconds: float) -> None:
        self.state = state
        self.queue = queue
        self.live_seconds = live_seconds

    def describe(self) -> list[Metric]:
        return []

    def collect(self) -> Iterator[Metric]:
        counts = self.state.status_counts()
        yield GaugeMetricFamily(
            "svdag_queue_depth", "Jobs queued, waiting for a worker", value=counts[JobStatus.QUEUED]
        )
        yield GaugeMetricFamily(
            "svdag_queue_messages", "Build messages waiting in the queue", value=self.queue.size()
        )
        jobs = GaugeMetricFamily("svdag_jobs", "Jobs in the job state by status", labels=["status"])
        for status, n in counts.items():
            jobs.add_metric([status], n)
        yield jobs
        workers = self.state.live_workers(time.time() - self.live_seconds)
        yield GaugeMetricFamily(
            "svdag_workers", "Workers that checked in recently", value=len(workers)
        )
        hist = HistogramMetricFamily(
            "svdag_build_duration_seconds",
            "Wall time of builds in the worker's builder process, by outcome "
            "(done, error, timeout, crashed)",
            labels=["outcome"],
        )
        for outcome, d in sorted(self.state.build_durations().items()):
            cumulative, buckets = 0, []
            for bound, n in zip(BUILD_BUCKETS, d.counts, strict=True):
                cumulative += n
                buckets.append(("+Inf" if math.isinf(bound) else str(float(bound)), cumulative))
            hist.add_metric([outcome], buckets, d.sum)
        yield hist


class ApiMetrics:
    """One API process's metrics: its own counters plus the shared-state collector.

    Args:
        state, queue: the shared job state and queue (for :class:`SharedStateCollector`).
        live_seconds: how recently a worker must have checked in to count.
        multiprocess_dir: prometheus-client's multiprocess directory when several
            processes serve one port (``PROMETHEUS_MULTIPROC_DIR``, which must be set
            before prometheus-client is imported); ``None``: this process alone.
    """

    def __init__(
        self,
        state: JobState,
        queue: JobQueue,
        live_seconds: float,
        multiprocess_dir: Path | None = None,
    ) -> None:
        self.multiprocess_dir = multiprocess_dir
        self.registry = CollectorRegistry(auto_describe=False)
        own: Any = None if multiprocess_dir else self.registry
        self.cache_hits = Counter(
            "svdag_dag_cache_hits", "GET /dag requests served from the open-DAG cache", registry=own
        )
        self.cache_misses = Counter(
            "svdag_dag_cache_misses",
            "GET /dag requests that had to open the DAG (or found none)",
            registry=own,
        )
        self.bytes_served = Counter(
            "svdag_served_bytes", "Bytes of .svdag files sent to clients", registry=own
        )
        self.shared = SharedStateCollector(state, queue, live_seconds)
        if multiprocess_dir is None:
            self.registry.register(self.shared)

    def cache_lookup(self, hit: bool) -> None:
        """Count one DAG cache lookup."""
        (self.cache_hits if hit else self.cache_misses).inc()

    def sent(self, n: int) -> None:
        """Count ``n`` bytes of a DAG sent."""
        self.bytes_served.inc(n)

    def render(self) -> bytes:
        """The Prometheus text exposition of every metric."""
        if self.multiprocess_dir is None:
            return bytes(generate_latest(self.registry))
        from prometheus_client import multiprocess

        registry = CollectorRegistry(auto_describe=False)
        collector: Any = multiprocess.MultiProcessCollector
        collector(registry, path=str(self.multiprocess_dir))
        registry.register(self.shared)
        return bytes(generate_latest(registry))
