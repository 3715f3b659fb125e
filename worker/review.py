"""Reviewer decisions (approve / reject with a comment) on fitted assets.

A decision is about one job's fit, and lives in two places, written in this order:

1. the asset's **colliders layer** (``<asset folder>/colliders.usda``), in its
   ``customLayerData["capfit"]["review"]`` dictionary (``status``, ``reviewer``, ``time``,
   ``comment``, ``job_id``, ``key``) -- a copy that travels with the asset wherever the layer
   goes. The layer is read with ``Sdf.Layer.OpenAsAnonymous`` (never the process-wide layer
   registry, which would hand back a stale copy), changed, and exported to a temporary file
   in the same folder that is renamed over the original, under an exclusive ``flock`` so that
   two decisions at once cannot lose one another;
2. the **job record** (``JobStatus.review``): Redis, then the job's own durable record
   (``<key16>.<job id>.job.json``), which ``capfit reindex`` restores.

**The job record is the source of truth**: ``/v1/jobs/<id>``, the QA JSON and therefore the
dashboard all read ``JobStatus.review``, never the layer. The layer is one per output folder
(per content key) while records are one per job, so the two can differ: an identical
check-in that makes a new job (the earlier one failed or was cancelled) reuses the folder,
whose layer still names the earlier job's decision (``job_id``); the new job has no decision
until a reviewer makes one, and the earlier job keeps its own. Writing the layer first means
that a decision the record holds is in the layer too. A re-fit of a changed asset has a new
content key, hence a new folder with a fresh colliders layer and no decision: it needs review
again. Nothing here imports pxr at module level.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import tempfile
import threading
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from worker.issues import CapfitError

if TYPE_CHECKING:
    from worker.config import Settings
    from worker.jobs import JobStatus, JobStore

REVIEW_SCHEMA = "Review.1"
LAYER_KEY = "capfit"
"""``customLayerData`` dictionary that capfit owns (the writer puts ``source``, ``version``
there); the decision is its ``review`` entry."""
REVIEW_KEY = "review"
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
        return {"status": self.status, "reviewer": self.reviewer, "time": self.time,
                "comment": self.comment, "job_id": self.job_id, "key": self.key}


def clean_text(text: str, limit: int) -> str:
    """Strip control characters except newlines and tabs; trim; cap the length."""
    kept = "".join(c for c in text.replace("\r\n", "\n") if c in "\n\t" or c.isprintable())
    return kept.strip()[:limit]


def new_review(status: ReviewStatus, reviewer: str, comment: str = "", job_id: str = "",
               key: str = "") -> Review:
    return Review(status=status, reviewer=clean_text(reviewer, MAX_REVIEWER),
                  comment=clean_text(comment, MAX_COMMENT),
                  time=datetime.now(UTC).isoformat(timespec="seconds"), job_id=job_id,
                  key=key[:16])


# --------------------------------------------------------------------------------------------
# The colliders layer
# --------------------------------------------------------------------------------------------

_cache: dict[str, tuple[tuple[int, int, int], Review | None]] = {}
_cache_lock = threading.Lock()


def _signature(path: Path) -> tuple[int, int, int]:
    st = path.stat()
    return st.st_ino, st.st_mtime_ns, st.st_size


def read_review(colliders_layer: Path) -> Review | None:
    """The decision copied into ``colliders_layer``, or None (no decision, or no layer).

    This is the asset's travelling copy (its ``job_id`` says whose decision it is); what a
    job's decision *is* comes from its record (``JobStatus.review``).

    Cached per file identity (inode, mtime, size): the rename of a new decision changes it.
    """
    try:
        signature = _signature(colliders_layer)
    except OSError:
        return None
    name = str(colliders_layer)
    with _cache_lock:
        hit = _cache.get(name)
    if hit is not None and hit[0] == signature:
        return hit[1]
    review = _parse(_layer_data(colliders_layer))
    with _cache_lock:
        if len(_cache) > 4096:
            _cache.clear()
        _cache[name] = (signature, review)
    return review


def _layer_data(path: Path) -> dict[str, Any]:
    from pxr import Sdf

    layer = Sdf.Layer.OpenAsAnonymous(str(path))
    if layer is None:
        return {}
    return dict(layer.customLayerData)


def _parse(data: dict[str, Any]) -> Review | None:
    owned = data.get(LAYER_KEY)
    raw = owned.get(REVIEW_KEY) if isinstance(owned, dict) else None
    if not isinstance(raw, dict):
        return None
    try:
        return Review.model_validate({k: str(v) for k, v in raw.items()
                                      if k in Review.model_fields})
    except ValueError:
        return None


@contextlib.contextmanager
def _locked(folder: Path) -> Iterator[None]:
    """An exclusive ``flock`` on the asset folder itself (between processes; no lock file
    is left in the folder)."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing releases the lock


def write_review(colliders_layer: Path, review: Review | None) -> None:
    """Record ``review`` (None: remove the decision) in the layer, atomically.

    Raises
    ------
    CapfitError
        ``JOB_STORAGE`` when the layer cannot be read or written.
    """
    from pxr import Sdf

    path = Path(colliders_layer)
    try:
        with _locked(path.parent):
            layer = Sdf.Layer.OpenAsAnonymous(str(path))
            if layer is None:
                raise OSError(f"not a readable USD layer: {path}")
            data = dict(layer.customLayerData)
            owned = dict(data.get(LAYER_KEY) or {})
            if review is None:
                owned.pop(REVIEW_KEY, None)
            else:
                owned[REVIEW_KEY] = review.layer_dict()
            data[LAYER_KEY] = owned
            layer.customLayerData = data
            fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.review-", suffix=path.suffix,
                                       dir=path.parent)
            os.close(fd)
            try:
                if not layer.Export(tmp):
                    raise OSError(f"Sdf.Layer.Export({tmp}) returned false")
                with open(tmp, "rb") as handle:
                    os.fsync(handle.fileno())
                os.chmod(tmp, path.stat().st_mode & 0o777)
                os.replace(tmp, path)
            finally:
                Path(tmp).unlink(missing_ok=True)
            _fsync_dir(path.parent)
    except OSError as err:
        raise CapfitError("JOB_STORAGE", file=str(path),
                          detail=f"cannot record the review: {type(err).__name__}: {err}"
                          ) from None


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


# --------------------------------------------------------------------------------------------
# The job record
# --------------------------------------------------------------------------------------------


def record_review(job_id: str, review: Review | None, settings: Settings, store: JobStore
                  ) -> JobStatus:
    """Record the decision in the job record, the source of truth (Redis, then the job's own
    durable file, so ``capfit reindex`` brings it back).

    Raises
    ------
    CapfitError
        ``JOB_NOT_FOUND``; ``JOB_STORAGE`` when the durable file cannot be written (or lies
        outside the output root).
    """
    from worker.jobs import save_record

    def change(status: JobStatus) -> JobStatus:
        status.review = review
        if status.output is not None:  # a record of the old per-key layout moves on save
            status.output.record = str(status.record_path(settings.output_root))
        return status

    updated = store.update(job_id, change)
    if updated is None:
        raise CapfitError("JOB_NOT_FOUND", job_id, id=job_id)
    save_record(updated, settings)
    return updated
