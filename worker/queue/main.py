"""The queue worker's Celery app, built once from the environment's settings.

This module is the target of ``celery -A worker.queue.main worker`` (Celery finds its ``app``
attribute); ``capfit worker`` runs the same app. Importing it reads the environment and
connects the worker's signal hooks, so only a worker process imports it; everything else builds
a client app with :func:`worker.queue.app.make_celery`.
"""

from __future__ import annotations

from worker.config import load_settings
from worker.queue.lifecycle import worker_app

app = worker_app(load_settings())
