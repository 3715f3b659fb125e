"""What a queue worker does as it starts and stops, and the worker's Celery app.

:func:`worker_app` builds the app a worker runs: :func:`worker.queue.app.make_celery`, the task
(:func:`worker.queue.tasks.register_tasks`) and the hooks below, connected to Celery's worker
signals by :func:`connect_worker_hooks`:

- ``worker_init`` (main process, before the pool forks): :func:`worker.queue.warmup.preload_parent`;
- ``worker_process_init`` (each pool process, also a replacement for a recycled one): the warm-up
  fit, then :func:`worker.queue.warmup.reuse_between_jobs` switches on loader reuse, the rig
  cache and the reserved loader fork;
- ``worker_ready`` / ``worker_shutdown``: the sweeper process beside the worker.

Celery's signals are process-wide: only the worker connects them (the API and the CLI build a
client app with :func:`worker.queue.app.make_celery` alone).
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import time
from typing import Any

from celery import Celery
from celery.signals import (
    setup_logging,
    worker_init,
    worker_process_init,
    worker_ready,
    worker_shutdown,
)

from worker.config import Settings
from worker.logs import configure
from worker.queue.app import make_celery
from worker.queue.tasks import register_tasks
from worker.queue.warmup import preload_parent, reuse_between_jobs, warm_pool_process

log = logging.getLogger(__name__)

SWEEPER_STOP_SECONDS = 10.0
"""How long the worker waits for its sweeper to exit after SIGTERM before killing it."""


def worker_app(settings: Settings) -> Celery:
    """The Celery app of a queue worker for ``settings``: the task registered, the hooks of
    this module connected."""
    celery = make_celery(settings)
    register_tasks(celery)
    connect_worker_hooks(settings)
    return celery


def connect_worker_hooks(settings: Settings) -> None:
    """Connect this module's start and stop hooks to Celery's worker signals (once per
    process: calling it again replaces the earlier connection)."""
    hooks = _WorkerHooks(settings)
    for signal, hook in ((setup_logging, hooks.setup_logging),
                         (worker_init, hooks.preload),
                         (worker_process_init, hooks.start_pool_process),
                         (worker_ready, hooks.start_sweeper),
                         (worker_shutdown, hooks.stop_sweeper)):
        uid = f"capfit.{hook.__name__}"
        signal.disconnect(dispatch_uid=uid)
        signal.connect(hook, weak=False, dispatch_uid=uid)


class _WorkerHooks:
    """The hooks of one worker, with its settings and its sweeper process."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.sweeper: subprocess.Popen[bytes] | None = None

    def setup_logging(self, loglevel: int | str | None = None, **_: Any) -> None:
        """Capfit's one logging configuration, JSON lines (:mod:`worker.logs`), instead of
        Celery's: with a receiver connected to ``setup_logging`` Celery configures nothing.
        The level is the worker's ``--loglevel``; the pool processes inherit the handler."""
        configure("json", loglevel)

    def preload(self, **_: Any) -> None:
        """Import what every job uses and is safe before a fork (no usd-core) in the main
        process: each pool process starts with it."""
        preload_parent()

    def start_pool_process(self, **_: Any) -> None:
        """Warm each pool process before its first job arrives, then switch on what it
        reuses between jobs (:mod:`worker.queue.warmup`)."""
        began = time.perf_counter()
        warm_pool_process()
        reuse_between_jobs()
        log.info("pool process warmed up in %.2f s", time.perf_counter() - began)

    def start_sweeper(self, **_: Any) -> None:
        """Start the sweeper (:mod:`worker.queue.sweeper`, running :mod:`worker.jobs.sweeper`)
        beside this worker, as its own process:
        no thread of it lives in the process that forks the pool. It exits with the worker."""
        if self.settings.sweep_interval <= 0 or self.sweeper is not None:
            return
        self.sweeper = subprocess.Popen(
            [sys.executable, "-m", "worker.queue.sweeper", "--parent", str(os.getpid())],
            stdin=subprocess.DEVNULL)

    def stop_sweeper(self, **_: Any) -> None:
        proc, self.sweeper = self.sweeper, None
        if proc is None:
            return
        proc.terminate()
        try:
            proc.wait(SWEEPER_STOP_SECONDS)
        except subprocess.TimeoutExpired:
            proc.kill()
