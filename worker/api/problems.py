"""Errors as RFC 9457 problem documents (``application/problem+json``) carrying the issue code."""

from __future__ import annotations

from typing import Any

from fastapi.responses import JSONResponse

from worker.contracts.issue import IssueModel
from worker.contracts.jobs import Problem
from worker.issues import CATALOGUE, CapfitError, Issue, issue

PROBLEM_MEDIA_TYPE = "application/problem+json"

_STATUS: dict[str, int] = {
    "JOB_UNAUTHORIZED": 401,
    "JOB_PATH_OUTSIDE_ROOTS": 403,
    "JOB_NOT_FOUND": 404,
    "IMPORT_FILE_NOT_FOUND": 404,
    "OVERRIDE_NOT_FOUND": 404,
    "PROFILE_NOT_FOUND": 422,
    "JOB_NOT_CANCELLABLE": 409,
    "JOB_UPLOAD_TOO_LARGE": 413,
    "IMPORT_LIMIT_EXCEEDED": 413,
    "IMPORT_UNSUPPORTED_FORMAT": 415,
    "IMPORT_FORMAT_MISMATCH": 415,
    "JOB_UNAVAILABLE": 503,
    "JOB_STORAGE": 503,
    "JOB_CONFIG": 500,
    "JOB_INTERNAL": 500,
}

_TITLES = {
    400: "Bad request", 401: "Unauthorized", 403: "Forbidden", 404: "Not found",
    405: "Method not allowed", 409: "Conflict", 413: "Content too large",
    415: "Unsupported media type", 422: "Unprocessable content", 500: "Internal error",
    503: "Service unavailable",
}


def status_for(code: str) -> int:
    """HTTP status of an issue code: fixed for the API's own codes, 422 for bad content."""
    return _STATUS.get(code, 422)


def problem(item: Issue, status: int | None = None, instance: str | None = None,
            extra: dict[str, Any] | None = None) -> Problem:
    """The problem document of one issue.

    Parameters
    ----------
    item : Issue
        The issue; its code names the problem (``type`` ``/v1/issues/<code>``) and its message
        is the ``detail``.
    status : int, optional
        HTTP status; default :func:`status_for` the code.
    instance : str, optional
        The request path the problem is about.
    extra : dict, optional
        Further members of the document (e.g. pydantic's ``errors`` of a 422).
    """
    status = status or status_for(item.code)
    doc = Problem(type=f"/v1/issues/{item.code}", title=_TITLES.get(status, "Error"),
                  status=status, detail=item.message, instance=instance, code=item.code,
                  issues=[IssueModel.of(item)], **(extra or {}))
    return doc


def problem_response(item: Issue | CapfitError, status: int | None = None,
                     instance: str | None = None, headers: dict[str, str] | None = None,
                     extra: dict[str, Any] | None = None) -> JSONResponse:
    """:func:`problem` as an ``application/problem+json`` response (a 401 also carries the
    ``WWW-Authenticate`` challenge); a :class:`CapfitError` stands for its issue."""
    if isinstance(item, CapfitError):
        item = item.issue
    doc = problem(item, status, instance, extra)
    if doc.status == 401:
        headers = {"WWW-Authenticate": 'Bearer realm="capfit"', **(headers or {})}
    return JSONResponse(doc.model_dump(mode="json", exclude_none=True), status_code=doc.status,
                        media_type=PROBLEM_MEDIA_TYPE, headers=headers)


def bad_request(detail: str, pointer: str = "") -> Issue:
    """A ``JOB_BAD_REQUEST`` issue: a request the API cannot take, ``detail`` saying why."""
    return issue("JOB_BAD_REQUEST", pointer, detail=detail)


def catalogue_entry(code: str) -> dict[str, str] | None:
    """The ``/v1/issues`` entry of ``code`` (code, severity, message template); None when the
    code is not in the catalogue."""
    kind = CATALOGUE.get(code)
    if kind is None:
        return None
    return {"code": kind.code, "severity": kind.severity.value, "template": kind.template}


PROBLEM_RESPONSES: dict[int | str, dict[str, Any]] = {
    status: {"model": Problem, "description": _TITLES[status],
             "content": {PROBLEM_MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/Problem"}}}}
    for status in (401, 403, 404, 409, 413, 415, 422, 503)
}
"""OpenAPI ``responses=`` entries documenting the problem documents."""
