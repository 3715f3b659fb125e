"""The check-in API (FastAPI): submit, inspect, list and cancel jobs; health and metrics.

Every write needs ``Authorization: Bearer $CAPFIT_API_TOKEN``; :func:`create_app` refuses to
build an app without a token unless ``insecure=True`` (``capfit serve --insecure-dev``).
Errors are RFC 9457 problem documents with the capfit issue code. The app does no fitting: it
validates, records and enqueues (:func:`worker.jobs.submit`), and reads the job store.

This module only assembles the app: what the routes share is in :mod:`worker.api.deps` (kept
in ``app.state``), the routes in :mod:`worker.api.routes`, the ASGI layers in
:mod:`worker.api.middleware` and the error handlers in :mod:`worker.api.errors`.
"""

from __future__ import annotations

from typing import Any

import redis
from fastapi import FastAPI
from fastapi.routing import APIRoute
from starlette.types import ASGIApp

from worker import __version__
from worker.api.errors import add_error_handlers
from worker.api.middleware import BodyLimit, HeadAsGet, SecurityHeaders, security_headers
from worker.api.routes import docs, health, issues, qa
from worker.api.routes import jobs as job_routes
from worker.api.web import inline_script_hashes
from worker.config import Settings, load_settings
from worker.issues import CapfitError
from worker.jobs.store import JobStore
from worker.queue.app import enqueuer, make_celery, revoker


class _CapfitAPI(FastAPI):
    """FastAPI with :class:`SecurityHeaders` and :class:`HeadAsGet` outside everything, so the
    500 answer of the outermost error handler carries the headers too."""

    security: dict[str, str]

    def build_middleware_stack(self) -> ASGIApp:
        return SecurityHeaders(HeadAsGet(super().build_middleware_stack()), self.security)


def _route_id(route: APIRoute) -> str:
    """OpenAPI operation ids are the route functions' names (``create_job``, ...)."""
    return route.name


def create_app(settings: Settings | None = None, insecure: bool = False) -> FastAPI:
    """Build the API for ``settings`` (default: from the environment).

    Raises
    ------
    CapfitError
        ``JOB_CONFIG`` when no API token is configured and ``insecure`` is not set, or when
        reads need the token and there is none.
    """
    settings = settings or load_settings()
    if not settings.api_token and not insecure:
        raise CapfitError("JOB_CONFIG", detail="CAPFIT_API_TOKEN is not set; refusing to serve "
                          "writes without authentication (use --insecure-dev for local "
                          "development only)")
    # The fitted asset's files are the asset itself: by default only token holders read them.
    read_token_required = (not insecure) if settings.read_token_required is None \
        else settings.read_token_required
    if read_token_required and not settings.api_token:
        raise CapfitError("JOB_CONFIG", detail="CAPFIT_READ_TOKEN_REQUIRED is on but "
                          "CAPFIT_API_TOKEN is not set")

    app = _CapfitAPI(
        title="capfit check-in API",
        version=__version__,
        description="Check in skinned rigs; capfit workers fit capsule colliders and write USD. "
                    "Writes need a bearer token. Errors are RFC 9457 problem documents whose "
                    "`code` is a capfit issue code (GET /v1/issues).",
        generate_unique_id_function=_route_id,
        # FastAPI's /docs and /redoc load their scripts from a CDN: off; the local /docs
        # (worker.api.routes.docs) when CAPFIT_API_DOCS=1. /openapi.json stays.
        docs_url=None, redoc_url=None, swagger_ui_oauth2_redirect_url=None,
    )
    app.security = security_headers(inline_script_hashes())

    # What the routes use (worker.api.deps reads it back).
    celery = make_celery(settings)
    app.state.settings = settings
    app.state.insecure = insecure
    app.state.read_token_required = read_token_required
    app.state.store = JobStore.from_url(settings.store_url, settings.key_prefix)
    app.state.enqueue = enqueuer(celery, settings)
    app.state.revoke = revoker(celery)
    app.state.broker = _broker_client(settings)

    app.add_middleware(BodyLimit, upload_limit=settings.max_upload_bytes)
    add_error_handlers(app)
    app.include_router(job_routes.router)
    app.include_router(issues.router)
    app.include_router(health.router)
    if settings.api_docs:
        app.include_router(docs.router)
    app.include_router(qa.router)  # the QA dashboard (/qa)
    return app


def _broker_client(settings: Settings) -> Any:
    """The broker's Redis, for ``/healthz`` and the queue depth."""
    return redis.Redis.from_url(settings.broker_url, socket_timeout=5, socket_connect_timeout=5)
