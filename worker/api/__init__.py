"""The check-in HTTP API (``capfit serve``): see :mod:`worker.api.app`."""

from worker.api.app import create_app

__all__ = ["create_app"]
