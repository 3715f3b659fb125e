"""The API's exception handlers: every error leaves as an RFC 9457 problem document
(:mod:`worker.api.problems`) carrying a capfit issue code."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from worker.api.problems import bad_request, problem_response
from worker.issues import CapfitError, issue

log = logging.getLogger(__name__)


async def _coded(request: Request, err: CapfitError) -> JSONResponse:
    return problem_response(err, instance=str(request.url.path))


async def _invalid(request: Request, err: RequestValidationError) -> JSONResponse:
    """422 for a request FastAPI could not validate; ``OVERRIDE_SYNTAX`` when the first error
    is in the overrides."""
    errors = err.errors()
    locs = [".".join(str(x) for x in e.get("loc", ()) if x != "body") for e in errors]
    detail = "; ".join(f"{loc or '(body)'}: {e.get('msg', '')}"
                       for loc, e in list(zip(locs, errors, strict=True))[:5])
    code = "OVERRIDE_SYNTAX" if locs and locs[0].startswith("overrides") else "JOB_BAD_REQUEST"
    item = issue(code, locs[0] if locs else "", detail=detail)
    return problem_response(item, 422, str(request.url.path),
                            extra={"errors": [{"loc": loc, "msg": str(e.get("msg", ""))}
                                              for loc, e in zip(locs, errors, strict=True)]})


async def _http(request: Request, err: StarletteHTTPException) -> JSONResponse:
    """Starlette's own errors (unknown path, wrong method) as problems."""
    if err.status_code == 404:
        detail = f"no such endpoint: {request.method} {request.url.path}"
    else:
        detail = str(err.detail)
    return problem_response(bad_request(detail), err.status_code, str(request.url.path))


async def _crash(request: Request, err: Exception) -> JSONResponse:
    """Anything else: logged with its traceback, answered 500 ``JOB_INTERNAL``."""
    log.exception("unhandled error on %s", request.url.path)
    return problem_response(issue("JOB_INTERNAL", detail=type(err).__name__), 500,
                            str(request.url.path))


def add_error_handlers(app: FastAPI) -> None:
    """Install the handlers above on ``app``."""
    app.exception_handler(CapfitError)(_coded)
    app.exception_handler(RequestValidationError)(_invalid)
    app.exception_handler(StarletteHTTPException)(_http)
    app.exception_handler(Exception)(_crash)
