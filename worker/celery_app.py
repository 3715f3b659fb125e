"""The Celery application, configured from the environment (:mod:`worker.config`).

Reliability settings, and why:

- JSON only, in and out (``accept_content``): no pickle reaches a worker from the broker.
- ``task_acks_late`` + ``task_reject_on_worker_lost``: a message is acknowledged only after
  the job ended; if the pool process dies mid-job the message goes back to the queue.
- ``worker_prefetch_multiplier = 1``: a worker reserves one job per process, so a long fit
  does not hold other jobs hostage.
- ``visibility_timeout`` longer than the hard time limit plus the longest retry wait (checked
  by :meth:`worker.config.Settings.check`), so Redis never hands a running job to a second
  worker.
- Soft/hard time limits; ``worker_max_tasks_per_child`` (the FBX loader leaks) and a memory cap
  per pool process.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from celery import Celery
from celery.signals import worker_init, worker_process_init, worker_ready, worker_shutdown

from worker.config import Settings, load_settings

TASK_NAME = "capfit.process_checkin"
MAX_MEMORY_PER_CHILD_KB = 4 * 1024 * 1024
"""A pool process that grew past 4 GiB resident is replaced after its current job."""


def celery_config(settings: Settings) -> dict[str, Any]:
    transport = {"visibility_timeout": int(settings.visibility_timeout)}
    return {
        "broker_url": settings.broker_url,
        "result_backend": settings.result_backend,
        "task_serializer": "json",
        "result_serializer": "json",
        "accept_content": ["json"],
        "result_accept_content": ["json"],
        "task_acks_late": True,
        "task_reject_on_worker_lost": True,
        "worker_prefetch_multiplier": 1,
        "broker_transport_options": transport,
        "result_backend_transport_options": transport,
        "broker_connection_retry_on_startup": True,
        "worker_cancel_long_running_tasks_on_connection_loss": True,
        "task_soft_time_limit": settings.soft_time_limit,
        "task_time_limit": settings.hard_time_limit,
        "worker_max_tasks_per_child": settings.max_tasks_per_child,
        "worker_max_memory_per_child": MAX_MEMORY_PER_CHILD_KB,
        "task_default_queue": settings.queue,
        "task_track_started": True,
        "task_send_sent_event": True,
        "worker_send_task_events": True,
        "result_expires": 7 * 24 * 3600,
        "worker_hijack_root_logger": False,
    }


def make_celery(settings: Settings | None = None) -> Celery:
    settings = settings or load_settings()
    celery = Celery("capfit", include=["worker.tasks"])
    config = celery_config(settings)
    celery.conf.update(config)
    return celery


app = make_celery()


def enqueuer(celery: Celery, settings: Settings) -> Callable[[Any], None]:
    """A ``worker.jobs.submit.Enqueue`` that sends through ``celery``: job id + record as accepted."""

    def enqueue(status: Any) -> None:
        celery.send_task(TASK_NAME, args=[status.id, status.model_dump(mode="json")],
                         task_id=status.id, queue=settings.queue)

    return enqueue


def revoker(celery: Celery) -> Callable[[str], None]:
    """Tells running workers to drop a cancelled job's message (best effort)."""

    def revoke(job_id: str) -> None:
        celery.control.revoke(job_id)

    return revoke


@worker_init.connect
def _preload(**_: Any) -> None:
    """Import what every job uses and is safe before a fork (no usd-core) in the main process:
    each pool process, also a replacement for a recycled one, starts with it."""
    from worker.warmup import preload_parent

    preload_parent()


@worker_process_init.connect
def _warm_up(**_: Any) -> None:
    """Warm each pool process before its first job arrives: imports, one small real fit, the
    reused USD loader and a forked loader child in reserve (:mod:`worker.warmup`)."""
    from worker.warmup import warm_pool_process

    warm_pool_process()


_sweeper: list[Any] = []


@worker_ready.connect
def _start_sweeper(**_: Any) -> None:
    """Start the sweeper (:mod:`worker.queue.sweeper`) beside this worker, as its own process: no
    thread of it lives in the process that forks the pool. It exits with the worker."""
    import os
    import subprocess
    import sys

    settings = load_settings()
    if settings.sweep_interval <= 0 or _sweeper:
        return
    _sweeper.append(subprocess.Popen(
        [sys.executable, "-m", "worker.queue.sweeper", "--parent", str(os.getpid())],
        stdin=subprocess.DEVNULL))


@worker_shutdown.connect
def _stop_sweeper(**_: Any) -> None:
    while _sweeper:
        proc = _sweeper.pop()
        proc.terminate()
        try:
            proc.wait(10)
        except Exception:
            proc.kill()
