"""The sweeper process beside each worker: ``python -m worker.queue.sweeper --parent PID``.

The sweep itself is :mod:`worker.jobs.sweeper` (no Celery there); this entry point hands it
the Celery enqueuer that sends the messages of the jobs it queues again.
"""

from __future__ import annotations

import sys

from worker.config import Settings
from worker.jobs import sweeper
from worker.jobs.submit import Enqueue
from worker.logs import configure
from worker.queue.app import enqueuer, make_celery


def celery_enqueue(settings: Settings) -> Enqueue:
    """Sends a job's message through a Celery app made from ``settings``."""
    return enqueuer(make_celery(settings), settings)


def main(argv: list[str] | None = None) -> int:
    """Run the sweeper process (``--parent PID``; ``--help`` for the options); its exit code."""
    configure("json")  # a service: JSON lines, the level from CAPFIT_LOG_LEVEL
    return sweeper.main(argv, celery_enqueue)


if __name__ == "__main__":
    sys.exit(main())
