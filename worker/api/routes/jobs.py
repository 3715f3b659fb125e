"""``/v1/jobs`` and ``/v1/checkins``: check a rig in (by path or by upload), read, list and
cancel jobs. The routes validate, record and enqueue (:func:`worker.jobs.submit`); they fit
nothing."""

from __future__ import annotations

import json
import sys
from typing import Annotated, Any

from fastapi import APIRouter, File, Form, Query, Response, UploadFile
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError

from worker.api.deps import WRITE_ACCESS, EnqueueDep, RevokeDep, SettingsDep, StoreDep
from worker.api.problems import PROBLEM_RESPONSES
from worker.api.uploads import UPLOAD_PATH, remove_upload, store_upload
from worker.contracts.jobs import ASSET_PATTERN, TERMINAL_STATES, JobList, JobRequest, JobState, JobStatus
from worker.issues import CapfitError
from worker.jobs.submit import Submission, cancel, submit

router = APIRouter()

_ACCEPTED_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {"model": JobStatus, "description": "An identical check-in already succeeded: that job"},
    **PROBLEM_RESPONSES,
}


def _accepted(response: Response, submission: Submission) -> JobStatus:
    """202 and ``Location`` for a new (or still running) job; 200 for a finished one."""
    status = submission.status
    response.status_code = 202 if submission.created or status.state not in \
        TERMINAL_STATES else 200
    response.headers["Location"] = f"/v1/jobs/{status.id}"
    return status


@router.post("/v1/jobs", status_code=202, response_model=JobStatus, dependencies=WRITE_ACCESS,
             responses=_ACCEPTED_RESPONSES,
             summary="Check in a rig by path (inside CAPFIT_ASSET_ROOTS)")
def create_job(settings: SettingsDep, store: StoreDep, enqueue: EnqueueDep, body: JobRequest,  # noqa: D103 - a docstring would become the OpenAPI description
               response: Response) -> JobStatus:
    submission = submit(body, settings, store, enqueue, source="api", confine=True)
    return _accepted(response, submission)


@router.post(UPLOAD_PATH, status_code=202, response_model=JobStatus, dependencies=WRITE_ACCESS,
             responses=_ACCEPTED_RESPONSES,
             summary="Check in a rig by uploading it (multipart/form-data)")
def create_checkin(  # noqa: D103 - a docstring would become the OpenAPI description
    settings: SettingsDep,
    store: StoreDep,
    enqueue: EnqueueDep,
    response: Response,
    file: Annotated[UploadFile, File(description="The rig file")],
    profile: Annotated[str, Form()] = "auto",
    overrides: Annotated[str | None, Form(description="Overrides as JSON text")] = None,
    options: Annotated[str | None, Form(description="JobOptions as JSON text")] = None,
    asset: Annotated[str | None, Form()] = None,
) -> JobStatus:
    path, fresh = store_upload(file, settings)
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
            remove_upload(path)
        raise
    return _accepted(response, submission)


@router.get("/v1/jobs/{job_id}", response_model=JobStatus, responses=PROBLEM_RESPONSES,
            summary="A job's state, progress, issues and output paths")
def get_job(store: StoreDep, job_id: str) -> JobStatus:  # noqa: D103 - a docstring would become the OpenAPI description
    status = store.get(job_id)
    if status is None:
        raise CapfitError("JOB_NOT_FOUND", job_id, id=job_id)
    return status


@router.get("/v1/jobs", response_model=JobList, responses=PROBLEM_RESPONSES,
            summary="Jobs, newest first, filtered by state and/or asset")
def list_jobs(  # noqa: D103 - a docstring would become the OpenAPI description
    store: StoreDep,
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


@router.delete("/v1/jobs/{job_id}", response_model=JobStatus, dependencies=WRITE_ACCESS,
               responses=PROBLEM_RESPONSES, summary="Cancel a queued job")
def cancel_job(settings: SettingsDep, store: StoreDep, revoke: RevokeDep,  # noqa: D103 - a docstring would become the OpenAPI description
               job_id: str) -> JobStatus:
    return cancel(job_id, settings, store, revoke)


def _json_field(text: str, name: str) -> Any:
    """A form field holding JSON text, parsed; a coded 422 when it is not JSON."""
    code = "OVERRIDE_SYNTAX" if name == "overrides" else "JOB_BAD_REQUEST"
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise CapfitError(code, name, detail=f"{name} is not valid JSON: {err}") from None
    except RecursionError:  # the decoder recurses once per nested [ or {
        raise CapfitError(code, name, detail=f"{name} is nested too deeply (over "
                          f"{sys.getrecursionlimit()} levels)") from None
