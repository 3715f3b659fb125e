"""The job queue: the Celery app and its configuration (:mod:`worker.queue.app`), the one task
(:mod:`worker.queue.tasks`), what a worker process does as it starts and stops
(:mod:`worker.queue.lifecycle`, :mod:`worker.queue.warmup`) and the worker's app instance
(:mod:`worker.queue.main`, the ``celery -A worker.queue.main worker`` target).

The job logic itself lives in :mod:`worker.jobs`, which knows nothing of Celery.
"""
