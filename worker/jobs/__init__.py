"""Check-in jobs: versioned job models, the Redis job store, submission and the job runner.

The HTTP API, ``capfit submit`` / ``capfit watch`` (straight to the broker) and the Celery task
all go through this module, and the runner calls the one pipeline function,
:func:`worker.pipeline.fit_asset`. Nothing here imports Celery or FastAPI.

Where things live
-----------------
- **Output**: ``<output root>/<asset>/<key16>/`` is the asset folder that ``fit_asset`` writes
  (temp folder + rename), ``key16`` the first 16 hex digits of :func:`content_key`, a hash of
  the input bytes, every profile file, the overrides and the options. The same check-in
  therefore always lands in the same folder, and a folder that holds a ``report.json`` is a
  finished result: a re-submitted or redelivered job reuses it without refitting.
- **Job record, durable**: ``<output root>/<asset>/<key16>.<job id>.job.json`` (a
  :class:`JobStatus`), one per job, written atomically when the job is accepted and again when
  it ends (or is reviewed). One per job, not per content key: an identical check-in that
  makes a new job (the earlier one failed or was cancelled) must not overwrite the earlier
  job's record and its review. :func:`rebuild_index` restores the Redis index from these
  files, from records of the old per-key layout (``<key16>.job.json``, moved to the per-job
  name on the way), and from bare ``report.json`` folders.
- **Job record, live**: Redis (the result-backend URL) under ``capfit:``; updates are
  compare-and-set on a revision number, so a cancel and a worker start cannot both win.
"""

from __future__ import annotations

import contextlib
import enum
import hashlib
import json
import os
import re
import shutil
import socket
import time
import uuid
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from worker import __version__
from worker.config import Settings
from worker.issues import CapfitError, Issue, issue
from worker.models import FitReport, IssueModel
from worker.overrides import Overrides
from worker.review import Review

if TYPE_CHECKING:
    import redis

JOB_REQUEST_SCHEMA = "JobRequest.1"
JOB_STATUS_SCHEMA = "JobStatus.1"
JOB_LIST_SCHEMA = "JobList.1"
KEY_DIGITS = 16
"""Hex digits of the content key used in folder names (64 bits)."""
ASSET_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$"
JOB_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_-]{0,127}$"
"""Job ids (uuid4 hex when capfit makes them): also a Redis key part and a Celery task id."""
RECORD_SUFFIX = ".job.json"

TRANSIENT_CODES = frozenset({"USD_WRITE_FAILED", "JOB_STORAGE", "JOB_UNAVAILABLE"})
"""Failures worth retrying: storage and broker trouble. Everything else is the input's fault
(or a bug) and fails the job at once."""


# ============================================================================================
# Models (the single source of the job contracts; ``capfit schemas`` exports them)
# ============================================================================================


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class JobState(enum.StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"


TERMINAL_STATES = frozenset({JobState.SUCCEEDED, JobState.FAILED, JobState.CANCELLED})
REUSABLE_STATES = frozenset({JobState.QUEUED, JobState.RUNNING, JobState.SUCCEEDED})
"""A new check-in identical to a job in one of these states returns that job."""


class JobOptions(_Model):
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


class JobProgress(_Model):
    stage: str = Field(default="queued", description="queued, start, import, profile, fit, "
                       "write, validate, done, retry or cancelled")
    fraction: float = Field(default=0.0, ge=0.0, le=1.0)


class JobOutput(_Model):
    folder: str
    root_layer: str
    rig_layer: str
    colliders_layer: str
    report: str
    record: str = Field(description="The durable job record (this document) on disk")
    baked_layers: dict[str, str] = Field(default_factory=dict)


class JobDurations(_Model):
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
        (read by :func:`rebuild_index`, removed once the per-job record is written)."""
        return output_root / self.asset / f"{self.key[:KEY_DIGITS]}{RECORD_SUFFIX}"

    def output_dir(self, output_root: Path) -> Path:
        return output_root / self.asset / self.key[:KEY_DIGITS]


class JobList(_Model):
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


# ============================================================================================
# Small helpers
# ============================================================================================


def now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="microseconds")


def _seconds_between(start: str | None, end: str | None) -> float | None:
    if not start or not end:
        return None
    return round((datetime.fromisoformat(end) - datetime.fromisoformat(start)).total_seconds(), 6)


def new_job_id() -> str:
    return uuid.uuid4().hex


def asset_id_for(path: Path) -> str:
    """A folder-safe asset id from a file name (``Hero Run.fbx`` -> ``Hero_Run``)."""
    stem = path.name
    for suffix in path.suffixes[-1:]:
        stem = stem[: -len(suffix)]
    cleaned = re.sub(r"[^A-Za-z0-9._-]+", "_", stem).strip("._-")[:128]
    return cleaned or "asset"


def sha256_file(path: Path) -> str:
    """The input fingerprint: the same helper the report's ``input.sha256`` uses."""
    from worker.pipeline import sha256_of

    return sha256_of(path)


def _canonical(doc: Any) -> bytes:
    return json.dumps(doc, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode()


def write_atomically(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file + fsync + rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with tmp.open("w", encoding="utf-8") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


# ============================================================================================
# Forward-compatible reads, malformed queue messages
# ============================================================================================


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
    import types
    import typing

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


class MalformedMessage(Exception):
    """A task message that does not validate: it is dead-lettered, never run or requeued."""


MAX_MESSAGE_CHARS = 1024 * 1024
"""Longest message body kept in a dead letter (the rest is cut)."""
MAX_DEAD_LETTERS = 10_000
"""Dead letters kept (the oldest go first)."""


def parse_message(args: tuple[Any, ...] | list[Any], kwargs: Mapping[str, Any]
                  ) -> tuple[str, JobStatus]:
    """(job id, record as accepted) from a task message's arguments, or
    :class:`MalformedMessage` saying why not. Nothing is looked up or written here: a message
    that fails names no job record it may touch."""
    values = list(args)
    for name in ("job_id", "job"):
        if name in kwargs:
            values.append(kwargs[name])
    unexpected = sorted(set(kwargs) - {"job_id", "job"})
    if unexpected or len(values) != 2:
        raise MalformedMessage(f"expected (job_id, job), got {len(values)} argument(s)"
                               + (f" and keyword(s) {', '.join(unexpected)}" if unexpected
                                  else ""))
    job_id, job = values
    if not isinstance(job_id, str) or not re.fullmatch(JOB_ID_PATTERN, job_id):
        raise MalformedMessage("job_id is not a job id")
    if not isinstance(job, Mapping):
        raise MalformedMessage("job is not an object")
    try:
        status = read_status(job)
    except ValidationError as err:
        where = "; ".join(f"{'.'.join(str(x) for x in e['loc']) or '(job)'}: {e['msg']}"
                          for e in err.errors()[:5])
        raise MalformedMessage(f"job record does not validate: {where}") from None
    if status.id != job_id:
        raise MalformedMessage("job_id differs from the record's id")
    return job_id, status


def dead_letter(store: JobStore, body: str, reason: str) -> None:
    """Keep a refused message once: ``<prefix>:dead`` (newest first: the body, the reason and
    when), and count it (``capfit_dead_letters_total``).

    Raises
    ------
    redis.RedisError
        The store is unreachable (then the message is given back, as for any outage).
    """
    entry = json.dumps({"at": now_iso(), "reason": reason, "body": body[:MAX_MESSAGE_CHARS],
                        "truncated": len(body) > MAX_MESSAGE_CHARS})
    pipe = store.client.pipeline()
    pipe.lpush(store.dead_key, entry)
    pipe.ltrim(store.dead_key, 0, MAX_DEAD_LETTERS - 1)
    pipe.incr(store.dead_count_key)
    pipe.execute()


# ============================================================================================
# Paths: confinement to the asset roots, file-type sniffing
# ============================================================================================


def inside_output(path: Path, settings: Settings) -> Path:
    """``path`` if it lies inside the output root once resolved (symlinks too), else
    ``JOB_PATH_OUTSIDE_ROOTS``: checked where a job writes, whatever built the path."""
    root = settings.output_root.resolve()
    resolved = path.resolve()
    if resolved == root or not resolved.is_relative_to(root):
        raise CapfitError("JOB_PATH_OUTSIDE_ROOTS", "output", path=str(path))
    return path


NAME_MAX = 255
"""Longest file-name component in bytes (Linux file systems)."""
PATH_MAX = 4096
"""Longest path in bytes the kernel takes (Linux)."""


def _shown(raw: str, width: int = 80) -> str:
    return raw if len(raw) <= width else f"{raw[:width]}... ({len(raw)} characters)"


def check_path_text(raw: str, what: str = "input") -> None:
    """Refuse a path the file system cannot take, before any file-system call sees it (which
    would raise ``OSError: File name too long`` or ``ValueError: embedded null byte``).

    Raises
    ------
    CapfitError
        ``JOB_BAD_REQUEST`` for a NUL byte; ``JOB_PATH_INVALID`` for a path longer than
        :data:`PATH_MAX` bytes, a component longer than :data:`NAME_MAX` bytes, or text that
        is no file name (a lone surrogate).
    """
    if "\x00" in raw:
        raise CapfitError("JOB_BAD_REQUEST", what, detail=f"{what} path contains a NUL byte")
    try:
        encoded = os.fsencode(raw)
    except UnicodeError:
        raise CapfitError("JOB_PATH_INVALID", what, path=_shown(raw), what=what,
                          detail="it is not encodable as a file name") from None
    if len(encoded) > PATH_MAX:
        raise CapfitError("JOB_PATH_INVALID", what, path=_shown(raw), what=what,
                          detail=f"{len(encoded)} bytes, longer than a path may be "
                          f"({PATH_MAX})")
    longest = max((len(os.fsencode(part)) for part in Path(raw).parts), default=0)
    if longest > NAME_MAX:
        raise CapfitError("JOB_PATH_INVALID", what, path=_shown(raw), what=what,
                          detail=f"a component of {longest} bytes, longer than a file name "
                          f"may be ({NAME_MAX})")


def confine_path(raw: str, roots: Iterable[Path], what: str = "input") -> Path:
    """Resolve ``raw`` (absolute, or relative to a root) and require it inside ``roots``.

    ``..`` components are refused outright; symlinks are resolved before the check, so a
    link that points out of the roots is refused too.

    Raises
    ------
    CapfitError
        ``JOB_PATH_OUTSIDE_ROOTS`` (``pointer`` names the field), ``JOB_BAD_REQUEST``,
        ``JOB_PATH_INVALID`` (:func:`check_path_text`, or the file system refusing the path).
    """
    roots = [Path(r).resolve() for r in roots]
    check_path_text(raw, what)
    candidate = Path(raw).expanduser()
    if not roots or ".." in candidate.parts:
        raise CapfitError("JOB_PATH_OUTSIDE_ROOTS", what, path=raw)
    if candidate.is_absolute():
        options = [candidate]
    else:
        options = [root / candidate for root in roots]
        # The first root that has the file wins; otherwise report against the first root.
        try:
            options = [p for p in options if p.exists()] or options[:1]
        except OSError as err:  # a root plus the relative path past PATH_MAX
            raise CapfitError("JOB_PATH_INVALID", what, path=_shown(raw), what=what,
                              detail=err.strerror or type(err).__name__) from None
    resolved = options[0].resolve()
    if not any(resolved == root or resolved.is_relative_to(root) for root in roots):
        raise CapfitError("JOB_PATH_OUTSIDE_ROOTS", what, path=raw)
    return resolved


_TEXT_FBX = re.compile(rb"^\s*(;|FBXHeaderExtension\s*:)")


_SNIFFED = frozenset({"fbx", "glb", "gltf", "usdc", "usda", "usd", "usdz"})
"""The built-in suffixes :func:`sniff_format` checks the first bytes of."""


def sniff_format(path: Path, suffix: str | None = None) -> None:
    """Check that the file's first bytes match its suffix (before anything is queued).

    Raises
    ------
    CapfitError
        ``IMPORT_UNSUPPORTED_FORMAT`` for an unknown suffix, ``IMPORT_FORMAT_MISMATCH`` when the
        content does not look like the format the suffix claims.
    """
    from worker.exchange import supported_suffixes

    file = str(path)
    key = (suffix if suffix is not None else path.suffix).lower().lstrip(".")
    # Built-in suffixes first: listing the plugins scans every installed distribution's
    # entry points (tens of ms per job).
    if key not in _SNIFFED and key not in supported_suffixes():
        raise CapfitError("IMPORT_UNSUPPORTED_FORMAT", file=file, suffix=f".{key}" if key else "",
                          supported=", ".join("." + s for s in supported_suffixes()))
    with path.open("rb") as handle:
        head = handle.read(4096)
    checks: dict[str, tuple[str, Callable[[bytes], bool]]] = {
        "fbx": ("FBX (binary or ASCII)",
                lambda h: h.startswith(b"Kaydara FBX Binary") or bool(_TEXT_FBX.match(h))),
        "glb": ("binary glTF", lambda h: h.startswith(b"glTF")),
        "gltf": ("glTF JSON", lambda h: h.lstrip(b"\xef\xbb\xbf \t\r\n")[:1] == b"{"),
        "usdc": ("USD crate", lambda h: h.startswith(b"PXR-USDC")),
        "usda": ("USD text", lambda h: h.startswith(b"#usda")),
        "usd": ("USD", lambda h: h.startswith((b"PXR-USDC", b"#usda"))),
        "usdz": ("USDZ (zip)", lambda h: h.startswith(b"PK\x03\x04")),
    }
    assert set(checks) == _SNIFFED
    if key in checks:
        expected, ok = checks[key]
        if not ok(head):
            shown = head[:16].decode("latin-1").encode("unicode_escape").decode("ascii")
            raise CapfitError("IMPORT_FORMAT_MISMATCH", file=file, expected=expected,
                              detail=f"the file starts with '{shown}'")


# ============================================================================================
# The content key
# ============================================================================================


def profile_fingerprint(extra: Path | None = None) -> list[list[str]]:
    """(folder rank, file name, sha256) of every profile and types file the worker would see.

    All of them, not only the requested profile: ``auto`` may choose any, and overrides may
    name another. A changed, added or removed profile file therefore changes the key.
    """
    from worker import profiles

    rows: list[list[str]] = []
    for rank, folder in enumerate(profiles.profile_dirs()):
        if not folder.is_dir():
            continue
        for path in sorted(folder.glob("*.csv")):
            if path.is_file():
                rows.append([str(rank), path.name, sha256_file(path)])
    if extra is not None:
        rows.append(["path", extra.name, sha256_file(extra)])
    return rows


def content_key(input_sha256: str, profile: str, profile_path: Path | None,
                overrides: Overrides | Path | None, options: JobOptions,
                asset_name: str | None) -> str:
    """The sha256 (hex) that names a job's output folder.

    Parameters
    ----------
    input_sha256 : str
        Of the input file's bytes.
    profile : str
        The request's profile spec; ``profile_path`` is its file when the spec is a path.
    overrides : Overrides or Path or None
        Inline overrides (hashed as canonical JSON) or an overrides file (hashed as bytes).
    options : JobOptions
    asset_name : str or None
        Names the default prim, so it is part of the content.
    """
    if isinstance(overrides, Overrides):
        overrides_fp: Any = ["inline", hashlib.sha256(
            _canonical(overrides.model_dump(mode="json"))).hexdigest()]
    elif overrides is not None:
        overrides_fp = ["file", sha256_file(overrides)]
    else:
        overrides_fp = None
    doc = {
        "key": 1,
        "capfit": __version__,
        "input": input_sha256,
        "profile": profile if profile_path is None else "path",
        "profiles": profile_fingerprint(profile_path),
        "overrides": overrides_fp,
        "options": options.model_dump(mode="json"),
        "asset_name": asset_name,
    }
    return hashlib.sha256(_canonical(doc)).hexdigest()


@dataclass
class Prepared:
    """A request checked and resolved against the file system."""

    request: JobRequest
    input: Path
    input_sha256: str
    asset: str
    key: str
    profile_path: Path | None
    overrides: Overrides | Path | None


def _roots_for(settings: Settings) -> list[Path]:
    return [*settings.asset_roots, settings.upload_dir]


def prepare(request: JobRequest, settings: Settings, confine: bool = True,
            input_path: Path | None = None, input_sha256: str | None = None) -> Prepared:
    """Validate a request before it is accepted; every refusal is a coded :class:`CapfitError`.

    Parameters
    ----------
    confine : bool
        Require the input, a profile path and an overrides path inside the asset roots (always
        for the API; for direct submission only when roots are configured).
    input_path : Path, optional
        An already resolved input (an upload that the API wrote itself).
    input_sha256 : str, optional
        The input's hash when the caller has just computed it.
    """
    from worker import profiles
    from worker.exchange import check_input_path
    from worker.overrides import find_overrides, load_overrides

    roots = _roots_for(settings)

    def resolve(raw: str, what: str) -> Path:
        if confine:
            return confine_path(raw, roots, what)
        check_path_text(raw, what)
        return Path(raw).expanduser().resolve()

    path = input_path if input_path is not None else resolve(request.input, "input")
    # The job's file-size limit (the upload limit is for HTTP bodies): refused before queueing.
    check_input_path(path, settings.limits)
    sniff_format(path)

    # auto, auto-bones, a profile folder's profile by name (never a file of the working
    # folder), or a profile file by path: inside the asset or profile roots for the API.
    profile_roots = [*roots, *profiles.profile_dirs()]
    profile_path = profiles.load_request_profile(
        request.profile,
        (lambda raw: confine_path(raw, profile_roots, "profile")) if confine else None)

    overrides: Overrides | Path | None
    if isinstance(request.overrides, Overrides):
        overrides = request.overrides
    elif isinstance(request.overrides, str):
        overrides = resolve(request.overrides, "overrides")
        load_overrides(overrides)  # a bad file is refused at check-in, not by the worker
    else:
        # The file found next to the input gets the explicit path's confinement: a link out
        # of the roots is refused before it is read (issue 12, item 6).
        overrides = find_overrides(
            path, (lambda raw: confine_path(raw, roots, "overrides")) if confine else None
        ) if request.find_overrides else None
        if overrides is not None:
            load_overrides(overrides)

    sha = input_sha256 or sha256_file(path)
    asset = request.asset or asset_id_for(path)
    key = content_key(sha, request.profile, profile_path, overrides, request.options,
                      request.asset)
    return Prepared(request, path, sha, asset, key, profile_path, overrides)


# ============================================================================================
# The store
# ============================================================================================

_CREATE = """
-- KEYS[1] ref index, KEYS[2] job hash; ARGV id, doc, state, score, asset, prefix, force
local existing = redis.call('GET', KEYS[1])
if existing and ARGV[7] ~= '1' then
  local st = redis.call('HGET', ARGV[6] .. ':job:' .. existing, 'state')
  if st == 'queued' or st == 'running' or st == 'succeeded' then return existing end
end
if redis.call('EXISTS', KEYS[2]) == 1 then return ARGV[1] end
redis.call('HSET', KEYS[2], 'doc', ARGV[2], 'state', ARGV[3], 'rev', 1, 'asset', ARGV[5],
           'score', ARGV[4])
redis.call('SET', KEYS[1], ARGV[1])
redis.call('ZADD', ARGV[6] .. ':state:' .. ARGV[3], ARGV[4], ARGV[1])
redis.call('ZADD', ARGV[6] .. ':jobs', ARGV[4], ARGV[1])
redis.call('ZADD', ARGV[6] .. ':asset:' .. ARGV[5], ARGV[4], ARGV[1])
return ARGV[1]
"""

_UPDATE = """
-- KEYS[1] job hash; ARGV expected rev, doc, state, prefix, id, ref key (or '')
local rev = redis.call('HGET', KEYS[1], 'rev')
if not rev then return -2 end
if rev ~= ARGV[1] then return -1 end
local old = redis.call('HGET', KEYS[1], 'state')
local score = redis.call('HGET', KEYS[1], 'score')
local newrev = tonumber(rev) + 1
redis.call('HSET', KEYS[1], 'doc', ARGV[2], 'state', ARGV[3], 'rev', newrev)
if old ~= ARGV[3] then
  redis.call('ZREM', ARGV[4] .. ':state:' .. old, ARGV[5])
  redis.call('ZADD', ARGV[4] .. ':state:' .. ARGV[3], score, ARGV[5])
end
if ARGV[6] ~= '' then redis.call('SET', ARGV[6], ARGV[5]) end
return newrev
"""

_PUT = """
-- KEYS[1] job hash, KEYS[2] ref index; ARGV id, doc, state, score, asset, prefix
local old = redis.call('HGET', KEYS[1], 'state')
local rev = tonumber(redis.call('HGET', KEYS[1], 'rev') or '0') + 1
if old then redis.call('ZREM', ARGV[6] .. ':state:' .. old, ARGV[1]) end
redis.call('HSET', KEYS[1], 'doc', ARGV[2], 'state', ARGV[3], 'rev', rev, 'asset', ARGV[5],
           'score', ARGV[4])
redis.call('SET', KEYS[2], ARGV[1])
redis.call('ZADD', ARGV[6] .. ':state:' .. ARGV[3], ARGV[4], ARGV[1])
redis.call('ZADD', ARGV[6] .. ':jobs', ARGV[4], ARGV[1])
redis.call('ZADD', ARGV[6] .. ':asset:' .. ARGV[5], ARGV[4], ARGV[1])
return rev
"""

_RESCORE = """
-- KEYS[1] job hash; ARGV id, score, prefix: move the job in every index it is in
local state = redis.call('HGET', KEYS[1], 'state')
if not state then return 0 end
local asset = redis.call('HGET', KEYS[1], 'asset')
redis.call('HSET', KEYS[1], 'score', ARGV[2])
redis.call('ZADD', ARGV[3] .. ':jobs', ARGV[2], ARGV[1])
redis.call('ZADD', ARGV[3] .. ':state:' .. state, ARGV[2], ARGV[1])
if asset then redis.call('ZADD', ARGV[3] .. ':asset:' .. asset, ARGV[2], ARGV[1]) end
return 1
"""

_LEASE_TAKE = """
-- KEYS[1] lease key; ARGV value, ttl ms, value to replace ('' : only if free)
if ARGV[3] == '' then
  if redis.call('SET', KEYS[1], ARGV[1], 'NX', 'PX', ARGV[2]) then return '' end
  return redis.call('GET', KEYS[1]) or ''
end
local held = redis.call('GET', KEYS[1])
if held == false or held == ARGV[3] then
  redis.call('SET', KEYS[1], ARGV[1], 'PX', ARGV[2])
  return ''
end
return held
"""

_LEASE_RENEW = """
-- KEYS[1] lease key; ARGV value, ttl ms: renew our own lease, or take it back if it lapsed
-- (Redis was away longer than the lease) and nobody else took it
local held = redis.call('GET', KEYS[1])
if held == ARGV[1] or held == false then
  redis.call('SET', KEYS[1], ARGV[1], 'PX', ARGV[2])
  return 1
end
return 0
"""

_LEASE_DROP = """
if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end
return 0
"""


def _process_start(pid: int) -> str:
    """The kernel's start time of ``pid`` (clock ticks since boot), '' if there is none: with
    the pid it tells a live process from a later one that reuses the number."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return ""
    return stat.rsplit(")", 1)[-1].split()[19]


@dataclass(frozen=True)
class Lease:
    """Who runs a job: held in Redis with a time to live, renewed while the job runs.

    A delivery that finds the lease held stands down (the holder finishes the job) unless the
    holder is a process of this machine that is gone (a SIGKILLed pool process): then it takes
    over at once. A holder on another machine that stops renewing loses the lease after
    ``lease_seconds``; the sweeper then queues its ``running`` job again.
    """

    host: str
    pid: int
    started: str
    node: str = ""
    token: str = field(default_factory=lambda: uuid.uuid4().hex[:12])

    @classmethod
    def mine(cls, node: str = "") -> Lease:
        pid = os.getpid()
        return cls(host=socket.gethostname(), pid=pid, started=_process_start(pid), node=node)

    def value(self) -> str:
        return json.dumps({"host": self.host, "pid": self.pid, "started": self.started,
                           "node": self.node, "token": self.token}, sort_keys=True)

    @classmethod
    def parse(cls, value: str) -> Lease | None:
        try:
            doc = json.loads(value)
            return cls(host=str(doc["host"]), pid=int(doc["pid"]), started=str(doc["started"]),
                       node=str(doc.get("node", "")), token=str(doc["token"]))
        except (ValueError, KeyError, TypeError):
            return None

    def stale(self) -> bool:
        """True only when the holder is known to have ended: this very process (it runs one job
        at a time, so that delivery is over), or a process of this machine whose pid is free or
        now belongs to a later process. A holder on another machine is never stale here."""
        if self.host != socket.gethostname():
            return False
        if self.pid == os.getpid() and self.started == _process_start(self.pid):
            return True
        return not self.started or _process_start(self.pid) != self.started


class LeaseLost(Exception):
    """Another delivery took this job's lease: this one stops without recording an end."""


class Heartbeat:
    """Renews a job's lease from a daemon thread every quarter of ``seconds`` while the job
    runs; :meth:`check` (called at every progress step) raises :class:`LeaseLost` once another
    delivery holds the lease. Redis being away only skips renewals."""

    def __init__(self, store: JobStore, job_id: str, lease: Lease, seconds: float) -> None:
        import threading

        self.store, self.job_id, self.lease, self.seconds = store, job_id, lease, seconds
        self._stop = threading.Event()
        self._lost = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"lease-{job_id[:8]}",
                                        daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.seconds / 4):
            try:
                if not self.store.renew_lease(self.job_id, self.lease, self.seconds):
                    self._lost.set()
                    return
            except Exception:  # Redis away: try again at the next beat
                continue

    def check(self) -> None:
        if self._lost.is_set():
            raise LeaseLost(self.job_id)

    def __enter__(self) -> Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        with contextlib.suppress(Exception):  # Redis away: the lease lapses by itself
            self.store.drop_lease(self.job_id, self.lease)


class ProgressWriter:
    """Writes a running job's progress to the store from a daemon thread, the latest value
    only: the pipeline hands a stage over and goes on, instead of waiting for a read and a
    compare-and-set per stage. A write fails quietly (progress is not worth a job);
    :meth:`close` drops what is still pending (the job's end record follows) and waits for a
    write in flight, so it cannot race the end record's compare-and-set."""

    def __init__(self, store: JobStore, job_id: str) -> None:
        import threading

        self.store, self.job_id = store, job_id
        self._cond = threading.Condition()
        self._pending: tuple[str, float] | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=f"progress-{job_id[:8]}",
                                        daemon=True)

    def set(self, stage: str, fraction: float) -> None:
        with self._cond:
            self._pending = (stage, min(max(fraction, 0.0), 1.0))
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._pending is None and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                assert self._pending is not None
                (stage, fraction), self._pending = self._pending, None

            def change(s: JobStatus, stage: str = stage, fraction: float = fraction
                       ) -> JobStatus | None:
                if s.state is not JobState.RUNNING:
                    return None
                s.progress = JobProgress(stage=stage, fraction=fraction)
                return s

            with contextlib.suppress(Exception):
                self.store.update(self.job_id, change)

    def __enter__(self) -> ProgressWriter:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()
        if self._thread.is_alive():
            self._thread.join(timeout=5)


FIT_SECONDS_BUCKETS = (0.25, 0.5, 1.0, 2.0, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0)


def _score(status: JobStatus) -> float:
    """Index order: the job's latest check-in (a re-check-in of identical content moves it)."""
    return datetime.fromisoformat(status.last_checkin_at or status.created_at).timestamp()


class JobStore:
    """Job records in Redis: one hash per job plus sorted-set indices.

    Keys (prefix ``capfit``): ``job:<id>`` (doc, state, rev), ``jobs`` (all, by check-in
    time), ``state:<state>``, ``asset:<asset>``, ``ref:<asset>/<key16>`` (the job that owns an
    output location; deduplicates check-ins), ``metrics:fit_seconds``, ``dead`` (dead-lettered
    task messages, newest first) and ``metrics:dead_letters``.
    """

    def __init__(self, client: redis.Redis, prefix: str = "capfit") -> None:
        self.client = client
        self.prefix = prefix
        self._create = client.register_script(_CREATE)
        self._update = client.register_script(_UPDATE)
        self._put = client.register_script(_PUT)
        self._rescore = client.register_script(_RESCORE)
        self._lease_take = client.register_script(_LEASE_TAKE)
        self._lease_renew = client.register_script(_LEASE_RENEW)
        self._lease_drop = client.register_script(_LEASE_DROP)

    @classmethod
    def from_url(cls, url: str, prefix: str = "capfit") -> JobStore:
        import redis

        client = redis.Redis.from_url(url, decode_responses=True, socket_timeout=15,
                                      socket_connect_timeout=5, health_check_interval=30,
                                      retry_on_timeout=True)
        return cls(client, prefix)

    def _k(self, *parts: str) -> str:
        return ":".join([self.prefix, *parts])

    @property
    def dead_key(self) -> str:
        return self._k("dead")

    @property
    def dead_count_key(self) -> str:
        return self._k("metrics", "dead_letters")

    def dead_letters(self) -> int:
        """Task messages dead-lettered since the store began (``capfit_dead_letters_total``)."""
        return int(self.client.get(self.dead_count_key) or 0)

    def ping(self) -> bool:
        return bool(self.client.ping())

    # --- reading -------------------------------------------------------------------------

    def get(self, job_id: str) -> JobStatus | None:
        found = self._get(job_id)
        return found[0] if found else None

    def read(self, job_id: str) -> tuple[JobStatus, str] | None:
        """The record and its revision (for :meth:`update`'s ``known``)."""
        return self._get(job_id)

    def _get(self, job_id: str) -> tuple[JobStatus, str] | None:
        doc, rev = self.client.hmget(self._k("job", job_id), ["doc", "rev"])
        if doc is None:
            return None
        return read_status(doc), str(rev)

    def find_ref(self, ref: str) -> str | None:
        value = self.client.get(self._k("ref", ref))
        return str(value) if value is not None else None

    def list_jobs(self, state: JobState | None = None, asset: str | None = None, offset: int = 0,
             limit: int = 50) -> tuple[list[JobStatus], int]:
        """Jobs, newest first, filtered by state and/or asset; returns (page, total)."""
        c = self.client
        if asset is not None:
            ids = [str(i) for i in c.zrevrange(self._k("asset", asset), 0, -1)]
            if state is not None:
                pipe = c.pipeline()
                for job_id in ids:
                    pipe.zscore(self._k("state", state.value), job_id)
                ids = [i for i, s in zip(ids, pipe.execute(), strict=True) if s is not None]
            total, page = len(ids), ids[offset:offset + limit]
        else:
            index = self._k("state", state.value) if state is not None else self._k("jobs")
            total = int(c.zcard(index))
            page = ([str(i) for i in c.zrevrange(index, offset, offset + limit - 1)]
                    if limit > 0 else [])
        pipe = c.pipeline()
        for job_id in page:
            pipe.hget(self._k("job", job_id), "doc")
        docs = pipe.execute() if page else []
        return [read_status(d) for d in docs if d is not None], total

    def counts(self) -> dict[str, int]:
        pipe = self.client.pipeline()
        for state in JobState:
            pipe.zcard(self._k("state", state.value))
        return {s.value: int(n) for s, n in zip(JobState, pipe.execute(), strict=True)}

    # --- writing -------------------------------------------------------------------------

    def create_or_get(self, status: JobStatus, force: bool = False) -> tuple[JobStatus, bool]:
        """Store a new job unless an identical one (same output location) is queued, running
        or succeeded; returns (the job that owns the check-in, created)."""
        got = self._create(keys=[self._k("ref", status.ref), self._k("job", status.id)],
                           args=[status.id, status.model_dump_json(), status.state.value,
                                 _score(status), status.asset, self.prefix, "1" if force else "0"])
        if got == status.id:
            return status, True
        existing = self.get(str(got))
        if existing is None:  # removed in between: try once more without dedup
            return self.create_or_get(status, force=True)
        return existing, False

    def update(self, job_id: str, change: Callable[[JobStatus], JobStatus | None],
               attempts: int = 100, known: tuple[JobStatus, str] | None = None
               ) -> JobStatus | None:
        """Compare-and-set ``change(current)``; ``change`` returns None to leave it alone.

        Returns the stored result (the unchanged record when ``change`` declined), or None when
        there is no such job. ``known``: the record and revision the caller has just read
        (:meth:`read`), tried first instead of reading again; a stale one only costs a retry.
        """
        for attempt in range(attempts):
            found = known if attempt == 0 and known is not None else self._get(job_id)
            if found is None:
                return None
            current, rev = found
            new = change(current.model_copy(deep=True))
            if new is None:
                return current
            new.updated_at = now_iso()
            ref_key = self._k("ref", new.ref) if new.ref != current.ref else ""
            got = self._update(keys=[self._k("job", job_id)],
                               args=[rev, new.model_dump_json(), new.state.value, self.prefix,
                                     job_id, ref_key])
            if int(got) > 0:
                return new
            if int(got) == -2:
                return None
        raise CapfitError("JOB_STORAGE", detail=f"job {job_id} kept changing under the update")

    def put(self, status: JobStatus) -> None:
        """Store ``status`` unconditionally (index rebuild, a record recreated by a worker)."""
        self._put(keys=[self._k("job", status.id), self._k("ref", status.ref)],
                  args=[status.id, status.model_dump_json(), status.state.value, _score(status),
                        status.asset, self.prefix])

    def checked_in_again(self, job_id: str, stamp: str) -> JobStatus | None:
        """Note an identical check-in that ``job_id`` answers: ``last_checkin_at``,
        ``checkins``, and its place in the indices (so the asset's latest is this job
        again). Returns the updated record, or None when there is no such job."""

        def change(s: JobStatus) -> JobStatus:
            s.last_checkin_at = stamp
            s.checkins += 1
            return s

        updated = self.update(job_id, change)
        if updated is not None:
            self._rescore(keys=[self._k("job", job_id)],
                          args=[job_id, _score(updated), self.prefix])
        return updated

    # --- leases (who runs a job) ----------------------------------------------------------

    def lease_key(self, job_id: str) -> str:
        return self._k("lease", job_id)

    def take_lease(self, job_id: str, lease: Lease, seconds: float,
                   replacing: Lease | None = None) -> Lease | None:
        """Take the job's lease; returns None when taken, else the current holder.

        ``replacing``: take it over from that (dead) holder, atomically, unless someone else
        took it in between.
        """
        held = self._lease_take(keys=[self.lease_key(job_id)],
                                args=[lease.value(), int(seconds * 1000),
                                      replacing.value() if replacing else ""])
        if not held:
            return None
        return Lease.parse(str(held)) or Lease(host="?", pid=0, started="", token=str(held))

    def renew_lease(self, job_id: str, lease: Lease, seconds: float) -> bool:
        return bool(self._lease_renew(keys=[self.lease_key(job_id)],
                                      args=[lease.value(), int(seconds * 1000)]))

    def drop_lease(self, job_id: str, lease: Lease) -> None:
        self._lease_drop(keys=[self.lease_key(job_id)], args=[lease.value()])

    def leased(self, job_ids: list[str]) -> list[bool]:
        pipe = self.client.pipeline()
        for job_id in job_ids:
            pipe.exists(self.lease_key(job_id))
        return [bool(n) for n in pipe.execute()] if job_ids else []

    def state_ids(self, state: JobState) -> list[str]:
        return [str(i) for i in self.client.zrange(self._k("state", state.value), 0, -1)]

    # --- metrics -------------------------------------------------------------------------

    def record_fit_seconds(self, seconds: float) -> None:
        bucket = next((f"{b:g}" for b in FIT_SECONDS_BUCKETS if seconds <= b), "+Inf")
        pipe = self.client.pipeline()
        key = self._k("metrics", "fit_seconds")
        pipe.hincrby(key, bucket, 1)
        pipe.hincrby(key, "count", 1)
        pipe.hincrbyfloat(key, "sum", seconds)
        pipe.execute()

    def fit_seconds(self) -> tuple[list[tuple[str, int]], float, int]:
        """(cumulative buckets ``[(le, count)]`` ending with ``+Inf``, sum, count)."""
        raw = self.client.hgetall(self._k("metrics", "fit_seconds"))
        cumulative, running = [], 0
        for le in [*(f"{b:g}" for b in FIT_SECONDS_BUCKETS), "+Inf"]:
            running += int(raw.get(le, 0))
            cumulative.append((le, running))
        return cumulative, float(raw.get("sum", 0.0)), int(raw.get("count", 0))


def queue_lists(queue: str) -> list[str]:
    """The Redis lists a kombu Redis queue is made of: the queue and its priority sub-lists."""
    return [queue, *(f"{queue}\x06\x16{p}" for p in range(1, 10))]


def queue_depth(client: redis.Redis, queue: str) -> int:
    """Messages waiting in a kombu Redis queue (all priority sub-lists)."""
    pipe = client.pipeline()
    for name in queue_lists(queue):
        pipe.llen(name)
    return sum(int(n) for n in pipe.execute())


_stores: dict[tuple[str, str, int], JobStore] = {}


def store_for(settings: Settings) -> JobStore:
    """One store per process (and per fork: a pool child must not share its parent's socket)."""
    key = (settings.store_url, settings.key_prefix, os.getpid())
    if key not in _stores:
        _stores[key] = JobStore.from_url(settings.store_url, settings.key_prefix)
    return _stores[key]


def _unavailable(err: Exception) -> CapfitError:
    return CapfitError("JOB_UNAVAILABLE", detail=f"{type(err).__name__}: {err}")


# ============================================================================================
# Submission, cancellation
# ============================================================================================

Enqueue = Callable[[JobStatus], None]
"""Sends the job's message to the broker (``worker.celery_app.enqueue``)."""


@dataclass
class Submission:
    status: JobStatus
    created: bool
    """False: an identical check-in exists and ``status`` is that job."""


def save_record(status: JobStatus, settings: Settings) -> None:
    """Write the job's durable record next to its output (``JOB_STORAGE`` if the disk refuses).

    One file per job (:meth:`JobStatus.record_path`). A record of the old per-key layout that
    holds this same job is removed once the new one is written (it would only be older), and
    the ``output.record`` written says where the record now is.
    """
    path = inside_output(status.record_path(settings.output_root), settings)
    doc = status
    if status.output is not None and status.output.record != str(path):
        doc = status.model_copy(update={"output": status.output.model_copy(
            update={"record": str(path)})})
    try:
        write_atomically(path, doc.model_dump_json(indent=2) + "\n")
    except OSError as err:
        raise CapfitError("JOB_STORAGE", file=str(path),
                          detail=f"{type(err).__name__}: {err}") from None
    _drop_legacy_record(status, settings.output_root)


def _drop_legacy_record(status: JobStatus, output_root: Path) -> None:
    """Remove ``<key16>.job.json`` if it is this job's (another job's stays: it is history)."""
    legacy = status.legacy_record_path(output_root)
    with contextlib.suppress(OSError, ValidationError, ValueError):
        if legacy.is_file() and read_status(legacy.read_bytes()).id == status.id:
            legacy.unlink()


def _remove_record(status: JobStatus, output_root: Path) -> None:
    """Remove this job's record files under its current key (before it moves to another)."""
    with contextlib.suppress(OSError):
        status.record_path(output_root).unlink(missing_ok=True)
    _drop_legacy_record(status, output_root)


def submit(request: JobRequest, settings: Settings, store: JobStore, enqueue: Enqueue,
           source: str = "api", confine: bool = True, input_path: Path | None = None
           ) -> Submission:
    """Accept a check-in: validate, deduplicate, record (Redis, then disk), then enqueue.

    The record exists before the message, so a worker always finds it; the durable record is
    on disk before the message too, so nothing acknowledged to the caller depends on Redis
    alone. An identical check-in that is queued, running or succeeded (with its output still on
    disk) is returned instead of a new job.
    """
    import redis

    prepared = prepare(request, settings, confine=confine, input_path=input_path)
    stamp = now_iso()
    status = JobStatus(id=new_job_id(), state=JobState.QUEUED, asset=prepared.asset,
                       key=prepared.key, input=str(prepared.input),
                       input_sha256=prepared.input_sha256, request=request, source=source,
                       queue=settings.queue, created_at=stamp, updated_at=stamp)
    try:
        owner, created = store.create_or_get(status)
        if not created and owner.state is JobState.SUCCEEDED and not (
                owner.output and Path(owner.output.report).is_file()):
            owner, created = store.create_or_get(status, force=True)  # output was deleted
    except redis.RedisError as err:
        raise _unavailable(err) from None
    if not created:
        return Submission(_checked_in_again(owner, settings, store), False)
    try:
        save_record(status, settings)
        enqueue(status)
    except Exception as err:
        failure = err.issue if isinstance(err, CapfitError) else _unavailable(err).issue
        with contextlib.suppress(Exception):
            finish(status.id, settings, store, JobState.FAILED, [IssueModel.of(failure)])
        raise CapfitError(failure.code, failure.pointer, failure.file, **failure.args) from None
    return Submission(status, True)


def _checked_in_again(owner: JobStatus, settings: Settings, store: JobStore) -> JobStatus:
    """An identical check-in returned ``owner``: record it, so the asset's latest check-in is
    this job again (approve v1, check in v2, check in v1's bytes again: v1 is the latest).

    The durable record is written here only for a job that has ended; a queued or running
    job's worker writes it when the job ends, from the Redis record that has the change.
    """
    import redis

    try:
        updated = store.checked_in_again(owner.id, now_iso())
    except redis.RedisError as err:
        raise _unavailable(err) from None
    if updated is None:
        return owner
    if updated.state in TERMINAL_STATES:
        with contextlib.suppress(CapfitError):  # the order in Redis is what matters now
            save_record(updated, settings)
    return updated


def cancel(job_id: str, settings: Settings, store: JobStore,
           revoke: Callable[[str], None] | None = None) -> JobStatus:
    """Cancel a queued job (``JOB_NOT_FOUND``, ``JOB_NOT_CANCELLABLE`` otherwise)."""
    refusal: list[JobState] = []

    def change(s: JobStatus) -> JobStatus | None:
        if s.state is not JobState.QUEUED:
            refusal.append(s.state)
            return None
        s.state = JobState.CANCELLED
        s.finished_at = now_iso()
        s.progress = JobProgress(stage="cancelled", fraction=0.0)
        return s

    result = store.update(job_id, change)
    if result is None:
        raise CapfitError("JOB_NOT_FOUND", id=job_id, pointer=job_id)
    if refusal:
        raise CapfitError("JOB_NOT_CANCELLABLE", id=job_id, state=refusal[0].value)
    with contextlib.suppress(CapfitError):
        save_record(result, settings)
    if revoke is not None:
        with contextlib.suppress(Exception):
            revoke(job_id)  # best effort: the worker re-checks the record before starting
    return result


# ============================================================================================
# The runner (called by the Celery task)
# ============================================================================================


class TransientJobError(Exception):
    """Storage or broker trouble: the task retries with backoff."""

    def __init__(self, item: Issue) -> None:
        super().__init__(item.line())
        self.issue = item


class StageClock:
    """Where one delivery's time goes on the worker: wall seconds per stage, in order.

    :meth:`mark` closes the stage that ran since the previous mark (or since the message
    reached the task). ``pipeline`` holds :func:`worker.pipeline.fit_asset`'s own timings and
    ``progress_s`` the time spent writing progress to the store from inside it.
    """

    def __init__(self) -> None:
        self.received_at = time.time()
        """Wall-clock time (epoch seconds) the task began: comparable to a client's clock."""
        self._start = self._last = time.perf_counter()
        self.stages: dict[str, float] = {}
        self.pipeline: dict[str, float] = {}
        self.progress_s = 0.0

    def mark(self, stage: str) -> None:
        now = time.perf_counter()
        self.stages[stage] = self.stages.get(stage, 0.0) + now - self._last
        self._last = now

    def elapsed(self) -> float:
        return time.perf_counter() - self._start

    def summary(self, job_id: str, state: str) -> dict[str, Any]:
        """The breakdown as one JSON-able document (the worker logs it after each job)."""
        return {"id": job_id, "state": state, "received_at": round(self.received_at, 6),
                "total_s": round(self.elapsed(), 6),
                "stages": {k: round(v, 6) for k, v in self.stages.items()},
                "pipeline": dict(self.pipeline), "progress_s": round(self.progress_s, 6)}


@dataclass
class RunContext:
    settings: Settings
    store: JobStore
    retries: int = 0
    """How many times this job was retried so far (Celery's ``request.retries``)."""
    host: str = field(default_factory=socket.gethostname)
    pid: int = field(default_factory=os.getpid)
    timeout_errors: tuple[type[BaseException], ...] = ()
    """Exceptions that mean the job ran out of time (Celery's ``SoftTimeLimitExceeded``)."""
    heartbeat: Heartbeat | None = None
    """Set while this delivery holds the job's lease."""
    clock: StageClock = field(default_factory=StageClock)
    """This delivery's time per stage."""


def finish(job_id: str, settings: Settings, store: JobStore, state: JobState,
           issues: list[IssueModel], result: FitReport | None = None, reused: bool = False,
           pipeline_s: float | None = None, template: JobStatus | None = None,
           clock: StageClock | None = None) -> JobStatus:
    """Record a job's end: the durable file first, then Redis."""
    stamp = now_iso()

    def change(s: JobStatus) -> JobStatus | None:
        if s.state in TERMINAL_STATES and s.state is not state:
            return None  # already ended (cancelled, or a previous delivery finished it)
        s.state = state
        s.issues = list(issues)
        s.finished_at = stamp
        s.progress = JobProgress(stage="done", fraction=1.0)
        s.reused = reused
        s.ok = not any(i.severity == "error" for i in issues)
        if result is not None:
            out = result.outputs
            s.output = JobOutput(folder=out.folder, root_layer=out.root_layer,
                                 rig_layer=out.rig_layer, colliders_layer=out.colliders_layer,
                                 report=out.report, baked_layers=dict(out.baked_layers),
                                 record=str(s.record_path(settings.output_root)))
        s.durations = JobDurations(
            queued_s=_seconds_between(s.created_at, s.started_at),
            run_s=_seconds_between(s.started_at, s.finished_at),
            pipeline_s=round(pipeline_s, 6) if pipeline_s is not None else None,
            total_s=_seconds_between(s.created_at, s.finished_at))
        return s

    found = store.read(job_id)
    current = found[0] if found is not None else template
    if current is None:
        raise CapfitError("JOB_NOT_FOUND", id=job_id)
    final = change(current.model_copy(deep=True))
    if final is None:
        return current
    final.updated_at = stamp
    try:
        save_record(final, settings)
    except CapfitError as err:
        if state is JobState.SUCCEEDED:
            raise TransientJobError(err.issue) from None  # the retry reuses the output
        # A failure is still recorded (in Redis) when the disk will not take the record.
        issues = [*issues, IssueModel.of(err.issue)]
        final = change(current.model_copy(deep=True)) or final
    if clock is not None:
        clock.mark("record")
    stored = store.update(job_id, change, known=found)  # one read for the record and the CAS
    if clock is not None:
        clock.mark("status")
    if stored is None:  # the record vanished from Redis: restore it from what we know
        store.put(final)
        return final
    return stored



def _read_report(path: Path) -> FitReport | None:
    try:
        return FitReport.model_validate_json(path.read_bytes())
    except (OSError, ValidationError, ValueError):
        return None


def _clean_stale(destination: Path) -> None:
    """Remove temp folders a killed attempt left beside ``destination``.

    Safe because one output location has one job at a time: the ``ref`` index hands an
    identical check-in the existing job, and earlier attempts of this job are dead (a live
    one would still hold the message, which is what was redelivered to us).
    """
    for pattern in (f".{destination.name}.tmp-*", f".{destination.name}.old-*"):
        for stale in destination.parent.glob(pattern):
            shutil.rmtree(stale, ignore_errors=True)


def run_job(job_id: str, message: Mapping[str, Any] | JobStatus, ctx: RunContext
            ) -> JobStatus:
    """Run one delivery of a job and return its final record.

    ``message`` is the job's record as accepted (the task message carries it, so a job whose
    Redis record was lost still runs). A job that already ended is returned untouched; a job
    whose worker died more than ``max_worker_lost`` times fails with ``JOB_WORKER_LOST``; bad
    input fails with its code; a timeout with ``JOB_TIMEOUT``.

    Raises
    ------
    TransientJobError
        Storage or Redis trouble: worth a retry.
    """
    import redis

    try:
        template = message if isinstance(message, JobStatus) else read_status(message)
        return _run_job(job_id, template, ctx)
    except redis.RedisError as err:
        raise TransientJobError(_unavailable(err).issue) from None


def _run_job(job_id: str, template: JobStatus, ctx: RunContext) -> JobStatus:
    """Take the job's lease (or stand down for the delivery that holds it), then run it."""
    store, seconds = ctx.store, ctx.settings.lease_seconds
    lease = Lease.mine(ctx.host)
    holder = store.take_lease(job_id, lease, seconds)
    if holder is not None and holder.stale():
        holder = store.take_lease(job_id, lease, seconds, replacing=holder)
    ctx.clock.mark("lease")
    if holder is not None:
        # The holder finishes the job; if it dies without a trace, its lease lapses and the
        # sweeper queues the job again.
        return store.get(job_id) or template
    try:
        with Heartbeat(store, job_id, lease, seconds) as beat:
            ctx.heartbeat = beat
            return _run_leased(job_id, template, ctx)
    except LeaseLost:
        return store.get(job_id) or template
    finally:
        ctx.heartbeat = None


def _run_leased(job_id: str, template: JobStatus, ctx: RunContext) -> JobStatus:
    import redis

    settings, store = ctx.settings, ctx.store
    lost_box: list[int] = []
    stamp = now_iso()
    began = time.monotonic()

    def start(s: JobStatus) -> JobStatus | None:
        if s.state in TERMINAL_STATES:
            return None
        # Starts that neither finished nor scheduled a retry: their worker process died.
        lost_box.append(max(0, s.attempts - ctx.retries))
        s.state = JobState.RUNNING
        s.attempts += 1
        s.retries = ctx.retries
        s.started_at = stamp
        s.worker_host = ctx.host
        s.worker_pid = ctx.pid
        s.progress = JobProgress(stage="start", fraction=0.0)
        return s

    status = store.update(job_id, start)
    if status is None:  # the record is gone (Redis lost and not rebuilt): recreate it
        store.put(template)
        status = store.update(job_id, start)
    ctx.clock.mark("started")
    if status is None or not lost_box:
        return status or template
    lost = lost_box[-1]

    def fail(item: Issue) -> JobStatus:
        return finish(job_id, settings, store, JobState.FAILED, [IssueModel.of(item)],
                      template=template, clock=ctx.clock)

    if lost > settings.max_worker_lost:
        return fail(issue("JOB_WORKER_LOST", count=lost))
    try:
        return _fit(status, ctx)
    except LeaseLost:
        raise
    except Exception as err:
        if _timed_out(err, began, settings, ctx):
            # The soft limit can strike anywhere, also inside a library that re-raises it
            # as its own error (a Redis call, a file write): it is a timeout, not a retry.
            return fail(issue("JOB_TIMEOUT", seconds=round(settings.soft_time_limit, 1)))
        if isinstance(err, TransientJobError | redis.RedisError):
            raise
        if isinstance(err, CapfitError):
            if err.code in TRANSIENT_CODES:
                raise TransientJobError(err.issue) from None
            return fail(err.issue)
        if isinstance(err, OSError):
            raise TransientJobError(issue("JOB_STORAGE", file=getattr(err, "filename", "") or "",
                                          detail=f"{type(err).__name__}: {err}")) from None
        return fail(issue("JOB_INTERNAL", detail=f"{type(err).__name__}: {err}"))  # a bug


def _timed_out(err: BaseException, began: float, settings: Settings, ctx: RunContext) -> bool:
    seen: set[int] = set()
    link: BaseException | None = err
    while link is not None and id(link) not in seen:
        if ctx.timeout_errors and isinstance(link, ctx.timeout_errors):
            return True
        seen.add(id(link))
        link = link.__cause__ or link.__context__
    return bool(ctx.timeout_errors) and time.monotonic() - began >= settings.soft_time_limit


def _spare(write: Callable[[], object], ctx: RunContext) -> None:
    """A Redis write the job can do without: a hiccup there must not cost the fit, but the
    job's own timeout (``ctx.timeout_errors``) still goes through."""
    try:
        write()
    except ctx.timeout_errors:
        raise
    except Exception:
        pass


def _fit(status: JobStatus, ctx: RunContext) -> JobStatus:
    from worker.core.fitting import FitOptions
    from worker.exchange import check_input_path
    from worker.pipeline import FitRequest, fit_asset

    settings, store = ctx.settings, ctx.store
    job_id = status.id
    request = status.request
    path = Path(status.input)
    confine = bool(settings.asset_roots)
    if confine:  # defence in depth: the submitter checked too
        confine_path(str(path), _roots_for(settings))
    check_input_path(path, settings.limits)
    sha = sha256_file(path)
    if sha != status.input_sha256:
        raise CapfitError("JOB_INPUT_CHANGED", file=str(path), expected=status.input_sha256[:12],
                          actual=sha[:12])
    prepared = prepare(request, settings, confine=confine, input_path=path, input_sha256=sha)
    if prepared.key != status.key:
        # A profile or overrides file changed since the check-in: the output goes where the
        # content it is made from says, and the record follows it.
        before = status.model_copy()

        def rekey(s: JobStatus) -> JobStatus:
            s.key = prepared.key
            return s

        status = store.update(job_id, rekey) or rekey(status)
        _remove_record(before, settings.output_root)
        save_record(status, settings)

    destination = inside_output(status.output_dir(settings.output_root), settings)
    existing = _read_report(destination / "report.json")
    if existing is not None:
        issues = [IssueModel.of(issue("JOB_RESULT_REUSED")), *existing.issues]
        state = JobState.SUCCEEDED if existing.ok else JobState.FAILED
        ctx.clock.mark("staged")
        return finish(job_id, settings, store, state, issues, existing, reused=True,
                      template=status, clock=ctx.clock)
    _clean_stale(destination)

    overrides_path: Path | None = None
    if isinstance(prepared.overrides, Overrides):
        overrides_path = inside_output(
            destination.parent / f"{destination.name}.overrides.json", settings)
        write_atomically(overrides_path, json.dumps(
            prepared.overrides.model_dump(mode="json", exclude_unset=True), indent=2) + "\n")
    elif isinstance(prepared.overrides, Path):
        overrides_path = prepared.overrides

    writer = ProgressWriter(store, job_id)

    def progress(stage: str, fraction: float) -> None:
        mark = time.perf_counter()
        if ctx.heartbeat is not None:
            ctx.heartbeat.check()  # another delivery took over: stop before writing more
        writer.set(stage, fraction)
        ctx.clock.progress_s += time.perf_counter() - mark

    options = request.options
    fit_request = FitRequest(
        input_path=path, output_dir=destination,
        profile=str(prepared.profile_path) if prepared.profile_path else request.profile,
        overrides=overrides_path, find_overrides=False, bake=options.bake,
        physics=options.physics, clip=options.clip, membership=options.membership,
        options=FitOptions(max_influences=options.max_influences,
                           min_vertices=options.min_vertices, weighting=options.weighting),
        limits=settings.limits,
        asset_name=request.asset)
    ctx.clock.mark("staged")
    began = time.perf_counter()
    with writer:
        result = fit_asset(fit_request, progress=progress, interruptions=ctx.timeout_errors)
    pipeline_s = time.perf_counter() - began
    ctx.clock.mark("pipeline")
    ctx.clock.pipeline = dict(result.report.timings)
    state = JobState.SUCCEEDED if result.ok else JobState.FAILED
    try:
        return finish(job_id, settings, store, state, [IssueModel.of(i) for i in result.issues],
                      result.report, pipeline_s=pipeline_s, template=status, clock=ctx.clock)
    finally:  # after the end is recorded: nobody waits for the time estimates' histogram
        _spare(lambda: store.record_fit_seconds(pipeline_s), ctx)
        ctx.clock.mark("metrics")


def mark_retrying(job_id: str, item: Issue, store: JobStore, retries: int) -> None:
    """Back to ``queued`` with the transient failure noted, until the retry runs."""

    def change(s: JobStatus) -> JobStatus | None:
        if s.state in TERMINAL_STATES:
            return None
        s.state = JobState.QUEUED
        s.retries = retries
        s.last_error = IssueModel.of(item)
        s.progress = JobProgress(stage="retry", fraction=0.0)
        return s

    store.update(job_id, change)


def fail_if_active(job_id: str, item: Issue, settings: Settings, store: JobStore,
                   template: JobStatus | None = None) -> JobStatus | None:
    """Fail a job that has not ended (hard time limit, retries exhausted)."""
    current = store.get(job_id) or template
    if current is None or current.state in TERMINAL_STATES:
        return current
    return finish(job_id, settings, store, JobState.FAILED, [IssueModel.of(item)],
                  template=current)


# ============================================================================================
# Rebuilding the index from disk
# ============================================================================================


@dataclass
class RebuildReport:
    restored: int = 0
    requeued: int = 0
    synthesized: int = 0
    unchanged: int = 0
    migrated: int = 0
    """Records of the old per-key layout rewritten under their per-job name."""
    errors: list[str] = field(default_factory=list)



def _physics_of(value: str) -> Literal["kinematic", "none", "ragdoll"]:
    if value == "none":
        return "none"
    if value == "ragdoll":
        return "ragdoll"
    return "kinematic"


def _membership_of(value: str | None) -> Literal["segment", "seed", "any", "dominant"] | None:
    for rule in ("segment", "seed", "any", "dominant"):
        if value == rule:
            return rule
    return None

def _synthesized(report: FitReport, folder: Path) -> JobStatus:
    """A record for an asset folder that has a report but no job record (fitted elsewhere)."""
    asset, key16 = folder.parent.name, folder.name
    created = report.created_at
    request = JobRequest(input=report.input.path, profile=report.profile.path or
                         report.profile.name,
                         options=JobOptions(max_influences=report.options.max_influences,
                                            min_vertices=report.options.min_vertices,
                                            bake=report.options.bake,
                                            physics=_physics_of(report.options.physics),
                                            clip=report.options.clip,
                                            membership=_membership_of(
                                                report.options.membership),
                                            weighting=("vertex" if report.options.weighting
                                                       == "vertex" else "area")))
    out = report.outputs
    job_id = "r" + hashlib.sha256(f"{asset}/{key16}".encode()).hexdigest()[:31]
    return JobStatus(
        id=job_id,
        state=JobState.SUCCEEDED if report.ok else JobState.FAILED, asset=asset, key=key16,
        input=report.input.path, input_sha256=report.input.sha256, request=request,
        source="rebuild", issues=list(report.issues), ok=report.ok,
        output=JobOutput(folder=str(folder), root_layer=out.root_layer, rig_layer=out.rig_layer,
                         colliders_layer=out.colliders_layer, report=out.report,
                         baked_layers=dict(out.baked_layers),
                         record=str(folder.parent / f"{key16}.{job_id}{RECORD_SUFFIX}")),
        progress=JobProgress(stage="done", fraction=1.0), created_at=created,
        started_at=created, finished_at=created, updated_at=now_iso())


def _record_files(root: Path) -> list[Path]:
    """Every durable record under ``root`` (both layouts), hidden folders and files left out."""
    return [p for p in sorted(root.glob(f"*/*{RECORD_SUFFIX}"))
            if not p.name.startswith(".") and not p.parent.name.startswith(".")]


def _has_record(folder: Path) -> bool:
    """Whether any job (either layout) has a record for the output folder ``folder``."""
    parent, key16 = folder.parent, folder.name
    return (parent / f"{key16}{RECORD_SUFFIX}").exists() or any(
        parent.glob(f"{key16}.*{RECORD_SUFFIX}"))


def rebuild_index(settings: Settings, store: JobStore, enqueue: Enqueue | None = None
                  ) -> RebuildReport:
    """Restore the Redis records from the durable files under the output root.

    Every job record (``<asset>/<key16>.<id>.job.json``, and the old per-key
    ``<asset>/<key16>.job.json``) whose job Redis does not know (or knows in an older,
    unfinished state) is restored, its review with it; jobs whose file says queued or running
    are queued again (sent with ``enqueue``; they resume idempotently). When two files hold
    the same job (an old-layout copy beside the per-job one), the ended or else the later one
    counts, and an old-layout record is rewritten under its per-job name (``migrated``). Jobs
    are restored oldest check-in first, so the newest job of an output location owns it for
    deduplication. An asset folder with a ``report.json`` and no job record gets a
    synthesized succeeded/failed record.
    """
    result = RebuildReport()
    root = settings.output_root
    if not root.is_dir():
        return result
    found: dict[str, tuple[JobStatus, list[Path]]] = {}
    for record in _record_files(root):
        try:
            saved = read_status(record.read_bytes())
        except (OSError, ValidationError, ValueError) as err:
            result.errors.append(f"{record}: {type(err).__name__}: {err}")
            continue
        seen = found.get(saved.id)
        if seen is None:
            found[saved.id] = (saved, [record])
            continue
        rank = (saved.state in TERMINAL_STATES, saved.updated_at)
        best = seen[0] if (seen[0].state in TERMINAL_STATES, seen[0].updated_at) >= rank \
            else saved
        found[saved.id] = (best, [*seen[1], record])
    for saved, paths in sorted(found.values(), key=lambda f: (_score(f[0]), f[0].id)):
        if any(p != saved.record_path(root) for p in paths):
            try:  # old layout: one file per job from now on (the old file goes)
                if saved.output is not None:
                    saved.output.record = str(saved.record_path(root))
                save_record(saved, settings)
                result.migrated += 1
            except CapfitError as err:
                result.errors.append(f"{paths[0]}: {err.issue.line()}")
        current = store.get(saved.id)
        if current is not None and (current.state in TERMINAL_STATES
                                    or saved.state not in TERMINAL_STATES):
            result.unchanged += 1
            continue
        if saved.state in TERMINAL_STATES:
            store.put(saved)
            result.restored += 1
            continue
        saved.state = JobState.QUEUED
        saved.progress = JobProgress(stage="queued", fraction=0.0)
        saved.updated_at = now_iso()
        store.put(saved)
        result.restored += 1
        if enqueue is not None:
            enqueue(saved)
            result.requeued += 1
    for report_path in sorted(root.glob("*/*/report.json")):
        folder = report_path.parent
        if folder.name.startswith(".") or folder.parent.name.startswith("."):
            continue
        if _has_record(folder):
            continue
        report = _read_report(report_path)
        if report is None:
            result.errors.append(f"{report_path}: not a readable FitReport")
            continue
        synthesized = _synthesized(report, folder)
        if store.get(synthesized.id) is None:
            store.put(synthesized)
            result.synthesized += 1
        else:
            result.unchanged += 1
    return result
