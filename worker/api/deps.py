"""What the routes depend on: the app's settings, job store, queue client, and the token checks.

:func:`worker.api.app.create_app` builds these once per app and keeps them in ``app.state``;
the routes receive them through FastAPI dependencies (``SettingsDep``, ``StoreDep``, ...), so
a route module holds no state of its own and any number of apps can live in one process
(the tests build one per configuration). The dependencies take only the request, so they add
no parameter to the OpenAPI document.
"""

from __future__ import annotations

import hmac
import urllib.parse
from collections.abc import Callable
from typing import Annotated, Any

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from worker.config import Settings
from worker.issues import CapfitError
from worker.jobs.store import JobStore
from worker.jobs.submit import Enqueue

READ_COOKIE = "capfit_token"
"""Cookie the dashboard sets (path ``/qa/files``, ``SameSite=Strict``) so that ``<img>`` and
download links, which cannot send a header, carry the token to the asset files."""

bearer = HTTPBearer(auto_error=False)
"""The ``Authorization: Bearer`` header, or None (a missing token is refused by the checks
below with the API's own 401 problem, not FastAPI's 403)."""

BearerDep = Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]


def get_settings(request: Request) -> Settings:
    """The app's settings (``app.state.settings``)."""
    settings: Settings = request.app.state.settings
    return settings


def get_store(request: Request) -> JobStore:
    """The app's job store."""
    store: JobStore = request.app.state.store
    return store


def get_enqueue(request: Request) -> Enqueue:
    """Sends an accepted job's message to the queue."""
    enqueue: Enqueue = request.app.state.enqueue
    return enqueue


def get_revoke(request: Request) -> Callable[[str], None]:
    """Tells the workers to drop a cancelled job's message."""
    revoke: Callable[[str], None] = request.app.state.revoke
    return revoke


def get_broker(request: Request) -> Any:
    """A Redis client of the broker (health and queue depth)."""
    return request.app.state.broker


SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[JobStore, Depends(get_store)]
EnqueueDep = Annotated[Enqueue, Depends(get_enqueue)]
RevokeDep = Annotated[Callable[[str], None], Depends(get_revoke)]
BrokerDep = Annotated[Any, Depends(get_broker)]


def require_token(request: Request, credentials: BearerDep) -> None:
    """Every write needs the configured bearer token (compared in constant time)."""
    expected = request.app.state.settings.api_token
    if not expected and request.app.state.insecure:
        return
    given = credentials.credentials if credentials is not None else ""
    if not expected or not hmac.compare_digest(given.encode(), expected.encode()):
        raise CapfitError("JOB_UNAUTHORIZED")


def require_read_token(request: Request, credentials: BearerDep) -> None:
    """Reads of asset files need the token when ``CAPFIT_READ_TOKEN_REQUIRED`` is on: the
    bearer header or the dashboard's cookie (a cookie is not accepted for writes, so it adds
    no cross-site write)."""
    if not request.app.state.read_token_required:
        return
    expected = request.app.state.settings.api_token or ""
    given = credentials.credentials if credentials is not None else \
        urllib.parse.unquote(request.cookies.get(READ_COOKIE, ""))  # the page encodes it
    if not expected or not hmac.compare_digest(given.encode(), expected.encode()):
        raise CapfitError("JOB_UNAUTHORIZED")


WRITE_ACCESS = [Depends(require_token)]
"""``dependencies=`` of every write route."""
READ_FILE_ACCESS = [Depends(require_read_token)]
"""``dependencies=`` of the routes that serve a fitted asset's files."""
