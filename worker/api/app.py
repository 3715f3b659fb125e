"""The check-in API (FastAPI): submit, inspect, list and cancel jobs; health and metrics.

Every write needs ``Authorization: Bearer $CAPFIT_API_TOKEN``; :func:`create_app` refuses to
build an app without a token unless ``insecure=True`` (``capfit serve --insecure-dev``).
Errors are RFC 9457 problem documents with the capfit issue code. The app does no fitting: it
validates, records and enqueues (:func:`worker.jobs.submit.submit`), and reads the job store.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import json
import logging
import os
import sys
import urllib.parse
import uuid
from pathlib import Path
from typing import Annotated, Any

from fastapi import Depends, FastAPI, File, Form, Query, Request, Response, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from worker import __version__
from worker.api.problems import (
    PROBLEM_MEDIA_TYPE,
    PROBLEM_RESPONSES,
    bad_request,
    catalogue_entry,
    problem,
    problem_response,
)
from worker.config import Settings, load_settings
from worker.contracts.jobs import ASSET_PATTERN, TERMINAL_STATES, JobList, JobRequest, JobState, JobStatus
from worker.issues import CATALOGUE, CapfitError, issue
from worker.jobs.intake import sniff_format
from worker.jobs.store import JobStore, queue_depth
from worker.jobs.submit import Submission, cancel, submit

log = logging.getLogger("capfit.api")

JSON_BODY_LIMIT = 1024 * 1024
"""Largest JSON request body (a job request with inline overrides is a few KiB)."""
MULTIPART_SLACK = 64 * 1024
"""Room for the multipart boundaries and form fields around an upload of the maximum size."""
UPLOAD_PATH = "/v1/checkins"


class _TooLarge(Exception):
    pass


def upload_limit_text(limit: int) -> str:
    return f"{limit} (CAPFIT_MAX_UPLOAD_BYTES)"


class BodyLimit:
    """Refuse request bodies over a limit with 413 while they stream in, not after.

    A declared ``Content-Length`` over the limit is refused before reading anything; a body
    that turns out longer is cut off as soon as it crosses the limit. Whatever response the
    app had started to produce for the cut-off body is replaced by the 413 problem.
    """

    def __init__(self, app: ASGIApp, upload_limit: int) -> None:
        self.app = app
        self.upload_limit = upload_limit

    def _limit_for(self, path: str) -> int:
        return self.upload_limit + MULTIPART_SLACK if path == UPLOAD_PATH else JSON_BODY_LIMIT

    def _limit_text(self, path: str) -> str:
        """The limit as the message states it: the setting's value, not the value plus the
        room for the multipart framing that the body check allows."""
        if path == UPLOAD_PATH:
            return upload_limit_text(self.upload_limit)
        return f"{JSON_BODY_LIMIT} (a JSON request body)"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("method") in ("GET", "HEAD", "DELETE"):
            await self.app(scope, receive, send)
            return
        limit = self._limit_for(scope.get("path", ""))
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            await self._send_413(send, int(declared), self._limit_text(scope.get("path", "")))
            return
        seen = 0
        exceeded = False
        replaced = False

        async def counted() -> Message:
            nonlocal seen, exceeded
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    exceeded = True
                    raise _TooLarge
            return message

        async def guarded_send(message: Message) -> None:
            nonlocal replaced
            if exceeded:
                if not replaced:
                    replaced = True
                    await self._send_413(send, seen, self._limit_text(scope.get("path", "")))
                return
            await send(message)

        try:
            await self.app(scope, counted, guarded_send)
        except _TooLarge:
            if not replaced:
                await self._send_413(send, seen, self._limit_text(scope.get("path", "")))

    async def _send_413(self, send: Send, size: int, limit: str) -> None:
        response = problem_response(issue("JOB_UPLOAD_TOO_LARGE", size=f"at least {size}"
                                          if size else "more", limit=limit))
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(k.encode("latin-1"), v.encode("latin-1"))
                                for k, v in response.headers.items()]})
        await send({"type": "http.response.body", "body": response.body})


def security_headers(script_hashes: tuple[str, ...] = ()) -> dict[str, str]:
    """The headers every response carries (issue 12, item 9).

    The Content-Security-Policy lets a page run only the server's own scripts (and the inline
    scripts whose sha256 is in ``script_hashes``: the dashboard's import map), load styles,
    images and data from the server only, post forms nowhere else, and be framed by no one.
    """
    scripts = " ".join(["'self'", *(f"'sha256-{h}'" for h in script_hashes)])
    policy = ("default-src 'none'; "
              f"script-src {scripts}; "
              "style-src 'self'; "
              "img-src 'self' data: blob:; "  # the 3D view's textures, if a GLB has any
              "connect-src 'self'; "
              "font-src 'self'; "
              "manifest-src 'self'; "
              "base-uri 'none'; "
              "form-action 'self'; "
              "frame-ancestors 'none'")
    return {"Content-Security-Policy": policy,
            "X-Content-Type-Options": "nosniff",
            "X-Frame-Options": "DENY",  # frame-ancestors for browsers that predate CSP 2
            "Referrer-Policy": "no-referrer",
            "Cross-Origin-Opener-Policy": "same-origin",
            "Cross-Origin-Resource-Policy": "same-origin"}


class SecurityHeaders:
    """Add :func:`security_headers` to every response that does not set them itself."""

    def __init__(self, app: ASGIApp, headers: dict[str, str]) -> None:
        self.app = app
        self.headers = [(k.lower().encode("latin-1"), v.encode("latin-1"))
                        for k, v in headers.items()]

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                present = {k.lower() for k, _ in message.get("headers", [])}
                extra = [(k, v) for k, v in self.headers if k not in present]
                message = {**message, "headers": [*message.get("headers", []), *extra]}
            await send(message)

        await self.app(scope, receive, with_headers)


class HeadAsGet:
    """Answer ``HEAD`` on every ``GET`` route (FastAPI's routes answer only the methods they
    declare): the request runs as ``GET`` and its body is dropped, headers kept."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("method") != "HEAD":
            await self.app(scope, receive, send)
            return
        ended = False

        async def headers_only(message: Message) -> None:
            nonlocal ended
            kind = message["type"]
            if kind == "http.response.pathsend" or (  # a file sent by path: its end too
                    kind == "http.response.body" and not message.get("more_body", False)):
                if not ended:
                    ended = True
                    await send({"type": "http.response.body", "body": b"", "more_body": False})
            elif kind != "http.response.body":
                await send(message)

        await self.app({**scope, "method": "GET"}, receive, headers_only)


class _CapfitAPI(FastAPI):
    """FastAPI with :class:`SecurityHeaders` and :class:`HeadAsGet` outside everything, so the
    500 answer of the outermost error handler carries the headers too."""

    security: dict[str, str]

    def build_middleware_stack(self) -> ASGIApp:
        return SecurityHeaders(HeadAsGet(super().build_middleware_stack()), self.security)


def _route_id(route: APIRoute) -> str:
    return route.name


_bearer = HTTPBearer(auto_error=False)


def require_token(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """Every write needs the configured bearer token (compared in constant time)."""
    expected = request.app.state.settings.api_token
    if not expected and request.app.state.insecure:
        return
    given = credentials.credentials if credentials is not None else ""
    if not expected or not hmac.compare_digest(given.encode(), expected.encode()):
        raise CapfitError("JOB_UNAUTHORIZED")


READ_COOKIE = "capfit_token"
"""Cookie the dashboard sets (path ``/qa/files``, ``SameSite=Strict``) so that ``<img>`` and
download links, which cannot send a header, carry the token to the asset files."""


def require_read_token(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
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


def create_app(settings: Settings | None = None, insecure: bool = False) -> FastAPI:
    """Build the API for ``settings`` (default: from the environment).

    Raises
    ------
    CapfitError
        ``JOB_CONFIG`` when no API token is configured and ``insecure`` is not set.
    """
    from celery import Celery

    from worker.celery_app import enqueuer, make_celery, revoker

    settings = settings or load_settings()
    if not settings.api_token and not insecure:
        raise CapfitError("JOB_CONFIG", detail="CAPFIT_API_TOKEN is not set; refusing to serve "
                          "writes without authentication (use --insecure-dev for local "
                          "development only)")
    store = JobStore.from_url(settings.store_url, settings.key_prefix)
    celery: Celery = make_celery(settings)
    enqueue = enqueuer(celery, settings)
    revoke = revoker(celery)
    broker_client = _broker_client(settings)

    from worker.api.qa import inline_script_hashes

    app = _CapfitAPI(
        title="capfit check-in API",
        version=__version__,
        description="Check in skinned rigs; capfit workers fit capsule colliders and write USD. "
                    "Writes need a bearer token. Errors are RFC 9457 problem documents whose "
                    "`code` is a capfit issue code (GET /v1/issues).",
        generate_unique_id_function=_route_id,
        # FastAPI's /docs and /redoc load their scripts from a CDN: off; the local /docs
        # below when CAPFIT_API_DOCS=1. /openapi.json stays.
        docs_url=None, redoc_url=None, swagger_ui_oauth2_redirect_url=None,
    )
    app.security = security_headers(inline_script_hashes())
    app.state.settings = settings
    app.state.store = store
    app.state.insecure = insecure
    # The fitted asset's files are the asset itself: by default only token holders read them.
    read_token = settings.read_token_required
    app.state.read_token_required = (not insecure) if read_token is None else read_token
    if app.state.read_token_required and not settings.api_token:
        raise CapfitError("JOB_CONFIG", detail="CAPFIT_READ_TOKEN_REQUIRED is on but "
                          "CAPFIT_API_TOKEN is not set")
    app.add_middleware(BodyLimit, upload_limit=settings.max_upload_bytes)

    write_access = [Depends(require_token)]

    # ---- errors ------------------------------------------------------------------------

    @app.exception_handler(CapfitError)
    async def _coded(request: Request, err: CapfitError) -> JSONResponse:
        return problem_response(err, instance=str(request.url.path))

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, err: RequestValidationError) -> JSONResponse:
        errors = err.errors()
        locs = [".".join(str(x) for x in e.get("loc", ()) if x != "body") for e in errors]
        detail = "; ".join(f"{loc or '(body)'}: {e.get('msg', '')}"
                           for loc, e in list(zip(locs, errors, strict=True))[:5])
        code = "OVERRIDE_SYNTAX" if locs and locs[0].startswith("overrides") else "JOB_BAD_REQUEST"
        item = issue(code, locs[0] if locs else "", detail=detail)
        return problem_response(item, 422, str(request.url.path),
                                extra={"errors": [{"loc": loc, "msg": str(e.get("msg", ""))}
                                                  for loc, e in zip(locs, errors, strict=True)]})

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, err: StarletteHTTPException) -> JSONResponse:
        if err.status_code == 404:
            detail = f"no such endpoint: {request.method} {request.url.path}"
        else:
            detail = str(err.detail)
        return problem_response(bad_request(detail), err.status_code, str(request.url.path))

    @app.exception_handler(Exception)
    async def _crash(request: Request, err: Exception) -> JSONResponse:
        log.exception("unhandled error on %s", request.url.path)
        return problem_response(issue("JOB_INTERNAL", detail=type(err).__name__), 500,
                                str(request.url.path))

    # ---- jobs --------------------------------------------------------------------------

    def accepted(response: Response, submission: Submission) -> JobStatus:
        status = submission.status
        response.status_code = 202 if submission.created or status.state not in \
            TERMINAL_STATES else 200
        response.headers["Location"] = f"/v1/jobs/{status.id}"
        return status

    @app.post("/v1/jobs", status_code=202, response_model=JobStatus, dependencies=write_access,
              responses={200: {"model": JobStatus, "description": "An identical check-in "
                               "already succeeded: that job"}, **PROBLEM_RESPONSES},
              summary="Check in a rig by path (inside CAPFIT_ASSET_ROOTS)")
    def create_job(body: JobRequest, response: Response) -> JobStatus:
        submission = submit(body, settings, store, enqueue, source="api", confine=True)
        return accepted(response, submission)

    @app.post(UPLOAD_PATH, status_code=202, response_model=JobStatus, dependencies=write_access,
              responses={200: {"model": JobStatus, "description": "An identical check-in "
                               "already succeeded: that job"}, **PROBLEM_RESPONSES},
              summary="Check in a rig by uploading it (multipart/form-data)")
    def create_checkin(
        response: Response,
        file: Annotated[UploadFile, File(description="The rig file")],
        profile: Annotated[str, Form()] = "auto",
        overrides: Annotated[str | None, Form(description="Overrides as JSON text")] = None,
        options: Annotated[str | None, Form(description="JobOptions as JSON text")] = None,
        asset: Annotated[str | None, Form()] = None,
    ) -> JobStatus:
        path, fresh = _store_upload(file, settings)
        try:
            fields: dict[str, Any] = {"input": str(path), "profile": profile}
            if overrides:
                fields["overrides"] = _json_field(overrides, "overrides")
            if options:
                fields["options"] = _json_field(options, "options")
            if asset:
                fields["asset"] = asset
            try:
                request = JobRequest.model_validate(fields)
            except ValidationError as err:
                raise RequestValidationError(err.errors()) from None
            submission = submit(request, settings, store, enqueue, source="upload",
                                confine=True, input_path=path)
        except BaseException:
            if fresh:  # refused: do not keep what nobody asked to fit
                _remove_upload(path)
            raise
        return accepted(response, submission)

    @app.get("/v1/jobs/{job_id}", response_model=JobStatus, responses=PROBLEM_RESPONSES,
             summary="A job's state, progress, issues and output paths")
    def get_job(job_id: str) -> JobStatus:
        status = store.get(job_id)
        if status is None:
            raise CapfitError("JOB_NOT_FOUND", job_id, id=job_id)
        return status

    @app.get("/v1/jobs", response_model=JobList, responses=PROBLEM_RESPONSES,
             summary="Jobs, newest first, filtered by state and/or asset")
    def list_jobs(
        request: Request,
        status: Annotated[JobState | None, Query(description="queued, running, succeeded, "
                                                 "failed or cancelled")] = None,
        asset: Annotated[str | None, Query(pattern=ASSET_PATTERN)] = None,
        offset: Annotated[int, Query(ge=0)] = 0,
        limit: Annotated[int, Query(ge=1, le=500)] = 50,
    ) -> JobList:
        items, total = store.list_jobs(status, asset, offset, limit)
        following = offset + len(items)
        return JobList(items=items, total=total, offset=offset, limit=limit,
                       next_offset=following if following < total else None)

    @app.delete("/v1/jobs/{job_id}", response_model=JobStatus, dependencies=write_access,
                responses=PROBLEM_RESPONSES, summary="Cancel a queued job")
    def cancel_job(job_id: str) -> JobStatus:
        return cancel(job_id, settings, store, revoke)

    # ---- catalogue, health, metrics ----------------------------------------------------

    @app.get("/v1/issues", summary="The issue-code catalogue")
    def list_issues() -> list[dict[str, str]]:
        return [e for code in CATALOGUE if (e := catalogue_entry(code)) is not None]

    @app.get("/v1/issues/{code}", responses=PROBLEM_RESPONSES, summary="One issue code")
    def get_issue(code: str) -> dict[str, str]:
        entry = catalogue_entry(code)
        if entry is None:
            raise CapfitError("JOB_NOT_FOUND", code, id=code)
        return entry

    @app.get("/healthz", summary="Liveness and Redis reachability",
             responses={503: PROBLEM_RESPONSES[503]})
    def healthz() -> Any:
        checks: dict[str, str] = {}
        try:
            store.ping()
            checks["store"] = "ok"
            broker_client.ping()
            checks["broker"] = "ok"
            depth = queue_depth(broker_client, settings.queue)
        except Exception as err:
            doc = problem(issue("JOB_UNAVAILABLE", detail=f"{type(err).__name__}: {err}"))
            body = {**doc.model_dump(mode="json", exclude_none=True), "checks": checks}
            return JSONResponse(body, status_code=503, media_type=PROBLEM_MEDIA_TYPE)
        return {"status": "ok", "version": __version__, "checks": checks, "queue_depth": depth}

    @app.get("/metrics", summary="Prometheus metrics", response_class=Response)
    def metrics() -> Response:
        from worker.api.metrics import render

        body, content_type = render(store, broker_client, settings.queue)
        return Response(body, media_type=content_type)

    if settings.api_docs:
        _add_docs(app)

    from worker.api.qa import router as qa_router  # the QA dashboard (/qa)

    app.include_router(qa_router)
    return app


DOCS_ASSETS = {"swagger-ui.css": "text/css", "swagger-ui-bundle.js": "text/javascript"}
"""Files of the npm package ``swagger-ui-dist`` that ``/docs`` serves (from the dashboard's
``node_modules``, like three.js)."""
DOCS_PAGE = """<!doctype html>
<html lang="en">
<head>
  <meta charset="utf-8">
  <title>capfit check-in API</title>
  <link rel="icon" href="/qa/static/favicon.svg" type="image/svg+xml">
  <link rel="stylesheet" href="/docs/assets/swagger-ui.css">
</head>
<body>
  <div id="swagger-ui"></div>
  <script src="/docs/assets/swagger-ui-bundle.js"></script>
  <script src="/qa/static/docs.js"></script>
</body>
</html>
"""


def _add_docs(app: FastAPI) -> None:
    """``/docs``: Swagger UI from local files only (no inline script, no CDN)."""
    from fastapi.responses import FileResponse, HTMLResponse

    from worker.api.qa import vendor_root

    def swagger_dir() -> Path:
        root = vendor_root()
        folder = root / "swagger-ui-dist" if root is not None else None
        if folder is None or not (folder / "swagger-ui-bundle.js").is_file():
            raise CapfitError("JOB_NOT_FOUND", "docs", id="swagger-ui-dist (run npm ci in "
                              "worker/qa_web)")
        return folder

    @app.get("/docs", include_in_schema=False)
    def docs_page() -> HTMLResponse:
        swagger_dir()
        return HTMLResponse(DOCS_PAGE, headers={"Cache-Control": "no-cache"})

    @app.get("/docs/assets/{name}", include_in_schema=False)
    def docs_asset(name: str) -> FileResponse:
        if name not in DOCS_ASSETS:
            raise CapfitError("JOB_NOT_FOUND", name, id=name)
        return FileResponse(swagger_dir() / name, media_type=DOCS_ASSETS[name],
                            headers={"Cache-Control": "public, max-age=3600"})


def _broker_client(settings: Settings) -> Any:
    import redis

    return redis.Redis.from_url(settings.broker_url, socket_timeout=5, socket_connect_timeout=5)


def _json_field(text: str, name: str) -> Any:
    code = "OVERRIDE_SYNTAX" if name == "overrides" else "JOB_BAD_REQUEST"
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise CapfitError(code, name, detail=f"{name} is not valid JSON: {err}") from None
    except RecursionError:  # the decoder recurses once per nested [ or {
        raise CapfitError(code, name, detail=f"{name} is nested too deeply (over "
                          f"{sys.getrecursionlimit()} levels)") from None


def _safe_name(name: str) -> str:
    base = Path(name.replace("\\", "/")).name
    cleaned = "".join(c if c.isalnum() or c in "._-" else "_" for c in base).lstrip(".")
    return cleaned[:200] or "upload"


def _store_upload(upload: UploadFile, settings: Settings) -> tuple[Path, bool]:
    """Copy an upload into ``<upload dir>/<sha[:2]>/<sha256>/<name>`` (content-addressed, so
    the same upload twice is one file and one content key); checks size, suffix and content.
    Returns (path, whether this call created the file)."""
    from worker.exchange import supported_suffixes

    name = _safe_name(upload.filename or "")
    suffix = Path(name).suffix.lower().lstrip(".")
    if suffix not in supported_suffixes():
        raise CapfitError("IMPORT_UNSUPPORTED_FORMAT", "file", suffix=f".{suffix}" if suffix
                          else "(none)",
                          supported=", ".join("." + s for s in supported_suffixes()))
    limit = settings.max_upload_bytes
    staging = settings.upload_dir / ".incoming"
    try:
        staging.mkdir(parents=True, exist_ok=True)
        tmp = staging / f"{uuid.uuid4().hex}.part"
        digest = hashlib.sha256()
        size = 0
        with tmp.open("wb") as out:
            while chunk := upload.file.read(1 << 20):
                size += len(chunk)
                if size > limit:
                    out.close()
                    tmp.unlink(missing_ok=True)
                    raise CapfitError("JOB_UPLOAD_TOO_LARGE", "file", size=f"at least {size}",
                                      limit=upload_limit_text(limit))
                digest.update(chunk)
                out.write(chunk)
            out.flush()
            os.fsync(out.fileno())
        if size == 0:
            tmp.unlink(missing_ok=True)
            raise CapfitError("IMPORT_EMPTY_FILE", "file", file=name)
        sha = digest.hexdigest()
        final = settings.upload_dir / sha[:2] / sha / name
        final.parent.mkdir(parents=True, exist_ok=True)
        fresh = not final.is_file()
        if fresh:
            os.replace(tmp, final)
        else:
            tmp.unlink(missing_ok=True)
    except OSError as err:
        raise CapfitError("JOB_STORAGE", detail=f"{type(err).__name__}: {err}") from None
    try:
        sniff_format(final)
    except CapfitError as err:
        if fresh:
            _remove_upload(final)
        # Name the file as the client sent it, not where the server keeps it.
        raise CapfitError(err.code, "file", name, **err.issue.args) from None
    return final, fresh


def _remove_upload(path: Path) -> None:
    with contextlib.suppress(OSError):
        path.unlink()
        path.parent.rmdir()
        path.parent.parent.rmdir()
