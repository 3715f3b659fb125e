"""The job contracts: a check-in (:class:`JobRequest`), a job's record (:class:`JobStatus`),
a page of jobs (:class:`JobList`), a reviewer's decision (:class:`Review`) and an error
response (:class:`Problem`). ``capfit schemas`` exports them; :func:`read_status` reads a
record written by another version.
"""

from __future__ import annotations

import enum
import json
import types
import typing
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from worker.contracts.issue import IssueModel
from worker.contracts.overrides import Overrides

JOB_REQUEST_SCHEMA = "JobRequest.1"
JOB_STATUS_SCHEMA = "JobStatus.1"
JOB_LIST_SCHEMA = "JobList.1"
KEY_DIGITS = 16
"""Hex digits of the content key used in folder names (64 bits)."""
ASSET_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$"
JOB_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_-]{0,127}$"
"""Job ids (uuid4 hex when capfit makes them): also a Redis key part and a Celery task id."""
RECORD_SUFFIX = ".job.json"

REVIEW_SCHEMA = "Review.1"
MAX_COMMENT = 4000
MAX_REVIEWER = 120

ReviewStatus = Literal["approved", "rejected"]


class Review(BaseModel):
    """A reviewer's decision on one fitted asset folder."""

    model_config = ConfigDict(extra="forbid")

    schema_version: Literal["Review.1"] = "Review.1"
    status: ReviewStatus
    reviewer: str = Field(min_length=1, max_length=MAX_REVIEWER)
    time: str = Field(description="ISO 8601 UTC, when the decision was recorded")
    comment: str = Field(default="", max_length=MAX_COMMENT)
    job_id: str = Field(default="", description="The job whose output was reviewed")
    key: str = Field(default="", description="Content key (16 hex digits) of the reviewed fit")

    def layer_dict(self) -> dict[str, str]:
        """The decision as the string fields stored in the colliders layer's ``customLayerData``."""
        return {"status": self.status, "reviewer": self.reviewer, "time": self.time,
                "comment": self.comment, "job_id": self.job_id, "key": self.key}


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class JobState(enum.StrEnum):  # noqa: D101 - a docstring would become the schema's description
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"


TERMINAL_STATES = frozenset({JobState.SUCCEEDED, JobState.FAILED, JobState.CANCELLED})
REUSABLE_STATES = frozenset({JobState.QUEUED, JobState.RUNNING, JobState.SUCCEEDED})
"""A new check-in identical to a job in one of these states returns that job."""


class JobOptions(_Model):  # noqa: D101 - a docstring would become the schema's description
    max_influences: int = Field(default=4, ge=1, le=64, description="Influences kept per vertex")
    min_vertices: int = Field(default=8, ge=0, description="Fewer member vertices -> a warning")
    bake: bool = Field(default=False,
                       description="Also write time-sampled collider transforms per clip")
    physics: Literal["kinematic", "none", "ragdoll"] = Field(
        default="kinematic",
        description="kinematic: animated kinematic bodies; none: colliders only; ragdoll: "
        "also a ragdoll layer (dynamic bodies and joints)")
    clip: str | None = Field(
        default=None, min_length=1, max_length=1024,
        description="The default clip by name (the stage's time range, the selected "
        "animationClip variant, the colliders' time samples); default: the file's active "
        "clip, else the clip with the most joint motion. An unknown name is CLIP_UNKNOWN")
    membership: Literal["segment", "seed", "any", "dominant"] | None = Field(
        default=None,
        description="Membership rule of the parts whose profile row does not set one: "
        "segment (the part's own segment), seed (the seed tool's rule and counting), any (the "
        "seed's members, each vertex counted once), "
        "dominant; default: segment (dominant for auto-bones parts)")
    weighting: Literal["area", "vertex"] = Field(
        default="area",
        description="How a part's members weigh in its radius median: area (each vertex by "
        "the surface around it) or vertex (each once, as the seed); seed and any parts always "
        "count per vertex")


class JobRequest(_Model):
    """A check-in: fit this input with this profile, these overrides and options."""

    schema_version: Literal["JobRequest.1"] = "JobRequest.1"
    input: str = Field(min_length=1, description="Path of the rig file: absolute inside one of "
                       "CAPFIT_ASSET_ROOTS, or relative to one of them")
    profile: str = Field(default="auto", min_length=1,
                         description="auto, a profile name, or a path to a CSV profile")
    overrides: Overrides | str | None = Field(
        default=None, description="Per-asset overrides: an object in the overrides format "
        "(overrides.schema.json) or the path of an overrides file")
    find_overrides: bool = Field(default=True, description="Without 'overrides', use "
                                 "<input>.capfit.yaml|yml|json next to the input if present")
    options: JobOptions = Field(default_factory=lambda: JobOptions())
    asset: str | None = Field(default=None, pattern=ASSET_PATTERN,
                              description="Asset id (output folder name); default: the "
                              "input's file stem")


class JobProgress(_Model):  # noqa: D101 - a docstring would become the schema's description
    stage: str = Field(default="queued", description="queued, start, import, profile, fit, "
                       "write, validate, done, retry or cancelled")
    fraction: float = Field(default=0.0, ge=0.0, le=1.0)


class JobOutput(_Model):  # noqa: D101 - a docstring would become the schema's description
    folder: str
    root_layer: str
    rig_layer: str
    colliders_layer: str
    report: str
    record: str = Field(description="The durable job record (this document) on disk")
    baked_layers: dict[str, str] = Field(default_factory=dict)


class JobDurations(_Model):  # noqa: D101 - a docstring would become the schema's description
    queued_s: float | None = Field(default=None, description="Check-in until the last attempt started")
    run_s: float | None = Field(default=None, description="Last attempt's start until the end")
    pipeline_s: float | None = Field(default=None, description="Wall time of the fit itself")
    total_s: float | None = Field(default=None, description="Check-in until the end")


class JobStatus(_Model):
    """A job's record: its request, state, progress, result and every issue."""

    schema_version: Literal["JobStatus.1"] = "JobStatus.1"
    id: str = Field(pattern=JOB_ID_PATTERN)
    state: JobState
    asset: str = Field(pattern=ASSET_PATTERN, description="Asset id: the output folder name "
                       "(validated: a message naming '../x' is refused before any path is built)")
    key: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_-]{15,127}$",
                     description="Content hash of input bytes, profiles, overrides, options")
    input: str = Field(description="Resolved input path")
    input_sha256: str
    request: JobRequest
    source: str = Field(default="api", description="api, upload, cli, watch or rebuild")
    queue: str = Field(default="", description="The queue its message went to ('' in "
                       "records written before queues were recorded)")
    issues: list[IssueModel] = Field(default_factory=list)
    last_error: IssueModel | None = Field(default=None, description="Latest transient failure (retried)")
    output: JobOutput | None = None
    progress: JobProgress = Field(default_factory=lambda: JobProgress())
    ok: bool | None = Field(default=None, description="Finished without an error-severity issue")
    reused: bool = Field(default=False, description="An identical earlier result was reused (no refit)")
    attempts: int = Field(default=0, description="Times a worker started this job")
    retries: int = Field(default=0, description="Retries after transient failures")
    worker_host: str = ""
    worker_pid: int | None = None
    created_at: str = Field(description="ISO 8601 UTC, when the check-in was accepted")
    started_at: str | None = None
    finished_at: str | None = None
    updated_at: str
    durations: JobDurations = Field(default_factory=lambda: JobDurations())
    review: Review | None = Field(default=None, description="The reviewer's decision on this "
                                  "job's fit: the source of truth (its colliders layer keeps a "
                                  "copy that travels with the asset); None: needs review")
    last_checkin_at: str | None = Field(
        default=None, description="ISO 8601 UTC, the latest check-in of identical content "
        "that this job answered (None: only the first, created_at); it orders the asset's "
        "history, so a re-check-in of earlier content makes this job the latest again")
    checkins: int = Field(default=1, ge=1, description="Check-ins this job answered (an "
                          "identical check-in returns the job instead of a new one)")

    @property
    def ref(self) -> str:
        """The output location relative to the output root: ``<asset>/<key16>``."""
        return f"{self.asset}/{self.key[:KEY_DIGITS]}"

    def record_path(self, output_root: Path) -> Path:
        """``<asset>/<key16>.<id>.job.json``: one durable record per job."""
        return output_root / self.asset / f"{self.key[:KEY_DIGITS]}.{self.id}{RECORD_SUFFIX}"

    def legacy_record_path(self, output_root: Path) -> Path:
        """``<asset>/<key16>.job.json``: where versions before one record per job wrote it
        (read by :func:`worker.jobs.reindex.rebuild_index`, removed once the per-job record
        is written)."""
        return output_root / self.asset / f"{self.key[:KEY_DIGITS]}{RECORD_SUFFIX}"

    def output_dir(self, output_root: Path) -> Path:
        """The job's asset folder under ``output_root``."""
        return output_root / self.asset / self.key[:KEY_DIGITS]


class JobList(_Model):  # noqa: D101 - a docstring would become the schema's description
    schema_version: Literal["JobList.1"] = "JobList.1"
    items: list[JobStatus]
    total: int
    offset: int
    limit: int
    next_offset: int | None = Field(default=None, description="Offset of the next page, if any")


class Problem(_Model):
    """An error response: an RFC 9457 problem document (``application/problem+json``)."""

    model_config = ConfigDict(extra="allow")

    type: str = Field(description="URI reference naming the problem: /v1/issues/<code>")
    title: str
    status: int
    detail: str
    instance: str | None = None
    code: str = Field(description="The capfit issue code (schemas/ISSUES.md)")
    issues: list[IssueModel] = Field(default_factory=list)


def now_iso() -> str:
    """Now as the records write it: ISO 8601 UTC with microseconds (``created_at`` ...)."""
    return datetime.now(UTC).isoformat(timespec="microseconds")


def read_status(doc: str | bytes | Mapping[str, Any]) -> JobStatus:
    """A :class:`JobStatus` from a stored record or a task message, tolerating fields this
    version does not know.

    During a rolling upgrade a newer API or worker may write records with fields an older
    worker lacks. Those are dropped (wherever they are nested), so the older worker runs the
    job instead of refusing it forever; anything else that does not validate still raises.
    The record it writes back then lacks them: a newer field must have a default.

    Raises
    ------
    pydantic.ValidationError
    """
    if isinstance(doc, str | bytes | bytearray):
        try:
            return JobStatus.model_validate_json(doc)
        except ValidationError as err:
            if not any(e["type"] == "extra_forbidden" for e in err.errors()):
                raise
        data: Any = json.loads(doc)
    else:
        data = doc
        try:
            return JobStatus.model_validate(dict(data))
        except ValidationError as err:
            if not any(e["type"] == "extra_forbidden" for e in err.errors()):
                raise
    return JobStatus.model_validate(_known_fields(JobStatus, data))


def _known_fields(annotation: Any, value: Any) -> Any:
    """``value`` without the mapping keys the (model) type ``annotation`` has no field for."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        if not isinstance(value, Mapping) or annotation.model_config.get("extra") != "forbid":
            return value
        fields = annotation.model_fields
        return {k: _known_fields(fields[k].annotation, v) for k, v in value.items()
                if k in fields}
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        models = [a for a in args if isinstance(a, type) and issubclass(a, BaseModel)]
        if isinstance(value, Mapping) and len(models) == 1:
            return _known_fields(models[0], value)
        return value
    if origin is typing.Annotated:
        return _known_fields(args[0], value)
    if origin in (list, tuple) and isinstance(value, list) and args:
        return [_known_fields(args[0], v) for v in value]
    if origin is dict and isinstance(value, Mapping) and len(args) == 2:
        return {k: _known_fields(args[1], v) for k, v in value.items()}
    return value
