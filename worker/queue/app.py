"""The Celery application, built from :class:`worker.config.Settings` by :func:`make_celery`.

Nothing here reads the environment or builds an app at import time: the API, the CLI and the
sweeper build a client app (to send and revoke messages) from their settings; the worker's own
app, with the task and the process hooks, is :data:`worker.queue.main.app`.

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

from worker.config import Settings

TASK_NAME = "capfit.process_checkin"
"""The one task's name: the message contract between :func:`enqueuer` and the worker."""
MAX_MEMORY_PER_CHILD_KB = 4 * 1024 * 1024
"""A pool process that grew past 4 GiB resident is replaced after its current job."""


def celery_config(settings: Settings) -> dict[str, Any]:
    """The Celery configuration for ``settings`` (see the module doc for why each setting)."""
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


def make_celery(settings: Settings) -> Celery:
    """A Celery app configured for ``settings``, without tasks: enough to send and revoke
    messages (:func:`enqueuer`, :func:`revoker`). The worker adds its task and hooks
    (:func:`worker.queue.lifecycle.worker_app`)."""
    celery = Celery("capfit")
    celery.conf.update(celery_config(settings))
    return celery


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
