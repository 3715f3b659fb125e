"""``GET /metrics``: Prometheus text read from the job store at scrape time.

The numbers live in Redis (written by the workers), so every API replica reports the same
values and nothing is lost when one restarts.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
    Metric,
)
from prometheus_client.exposition import CONTENT_TYPE_LATEST
from prometheus_client.registry import Collector

from worker.jobs.store import JobStore, queue_depth


class JobCollector(Collector):
    """A Prometheus collector that reads the job store and the broker's queue afresh at every
    scrape (no in-process counters, so every API replica reports the same values).

    Parameters
    ----------
    store : JobStore
        The job store holding the state counts, dead letters and fit-time histogram.
    broker : Any
        A connection to the Celery broker, to measure the queue depth.
    queue : str
        The name of the job queue.
    """

    def __init__(self, store: JobStore, broker: Any, queue: str) -> None:
        self.store = store
        self.broker = broker
        self.queue = queue

    def collect(self) -> Iterator[Metric]:
        """Jobs by state, queue depth, dead letters and the fit-duration histogram."""
        jobs = GaugeMetricFamily("capfit_jobs", "Jobs by state", labels=["state"])
        for state, count in self.store.counts().items():
            jobs.add_metric([state], count)
        yield jobs
        depth = GaugeMetricFamily("capfit_queue_depth", "Messages waiting in the job queue",
                                  labels=["queue"])
        depth.add_metric([self.queue], queue_depth(self.broker, self.queue))
        yield depth
        yield CounterMetricFamily("capfit_dead_letters", "Malformed task messages kept in "
                                  "capfit:dead instead of being run or requeued",
                                  value=self.store.dead_letters())
        buckets, total, _count = self.store.fit_seconds()
        yield HistogramMetricFamily("capfit_fit_duration_seconds",
                                    "Wall time of fits run by the workers",
                                    buckets=buckets, sum_value=total)


def render(store: JobStore, broker: Any, queue: str) -> tuple[bytes, str]:
    """The ``/metrics`` body and its content type, from a fresh registry holding only the job
    collector (so the process's own default metrics are not exported)."""
    registry = CollectorRegistry(auto_describe=False)
    registry.register(JobCollector(store, broker, queue))
    return generate_latest(registry), CONTENT_TYPE_LATEST
