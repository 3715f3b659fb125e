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
import logging
import os
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from worker.config import Settings
from worker.contracts.jobs import (
    MAX_COMMENT,
    MAX_REVIEWER,
    JobStatus,
    Review,
    ReviewStatus,
)
from worker.files import SignatureCache, atomic_path
from worker.issues import CapfitError
from worker.jobs.records import save_record
from worker.jobs.store import JobStore

log = logging.getLogger(__name__)

LAYER_KEY = "capfit"
"""``customLayerData`` dictionary that capfit owns (the writer puts ``source``, ``version``
there); the decision is its ``review`` entry."""
REVIEW_KEY = "review"


def clean_text(text: str, limit: int) -> str:
    """Strip control characters except newlines and tabs; trim; cap the length."""
    kept = "".join(c for c in text.replace("\r\n", "\n") if c in "\n\t" or c.isprintable())
    return kept.strip()[:limit]


def new_review(status: ReviewStatus, reviewer: str, comment: str = "", job_id: str = "",
               key: str = "") -> Review:
    """A decision made now (UTC, to the second), its free text cleaned.

    Parameters
    ----------
    status
        Approved or rejected.
    reviewer
        Who decided; control characters stripped, trimmed, at most ``MAX_REVIEWER`` characters.
    comment
        Why; cleaned the same way, at most ``MAX_COMMENT`` characters.
    job_id
        The job whose fit is decided on.
    key
        That job's content key; its first 16 hex digits are kept (the output folder's name).

    Returns
    -------
    Review
        Not yet stored anywhere: :func:`write_review`, then :func:`record_review`.

    Raises
    ------
    pydantic.ValidationError
        ``reviewer`` is empty once cleaned.
    """
    return Review(status=status, reviewer=clean_text(reviewer, MAX_REVIEWER),
                  comment=clean_text(comment, MAX_COMMENT),
                  time=datetime.now(UTC).isoformat(timespec="seconds"), job_id=job_id,
                  key=key[:16])


# --------------------------------------------------------------------------------------------
# The colliders layer
# --------------------------------------------------------------------------------------------

def read_review(colliders_layer: Path) -> Review | None:
    """The decision copied into ``colliders_layer``, or None (no decision, or no layer).

    This is the asset's travelling copy (its ``job_id`` says whose decision it is); what a
    job's decision *is* comes from its record (``JobStatus.review``).

    Cached per file signature (:class:`worker.files.SignatureCache`): the rename of a new
    decision changes it.
    """
    return _reviews.get(colliders_layer)


def _read_uncached(colliders_layer: Path) -> Review | None:
    if not colliders_layer.exists():
        return None
    return _parse(_layer_data(colliders_layer))


_reviews: SignatureCache[Review | None] = SignatureCache(_read_uncached)


def _layer_data(path: Path) -> dict[str, Any]:
    from pxr import Sdf  # usd-core is heavy: loaded only where a layer is read or written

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
    from pxr import Sdf  # usd-core is heavy: loaded only where a layer is read or written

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
            # The temporary keeps the layer's extension (Sdf picks the format by it) and gets
            # the mode of the layer it replaces.
            with atomic_path(path, suffix=path.suffix) as tmp:
                if not layer.Export(str(tmp)):
                    raise OSError(f"Sdf.Layer.Export({tmp}) returned false")
    except OSError as err:
        raise CapfitError("JOB_STORAGE", file=str(path),
                          detail=f"cannot record the review: {type(err).__name__}: {err}"
                          ) from None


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

    def change(status: JobStatus) -> JobStatus:
        status.review = review
        if status.output is not None:  # a record of the old per-key layout moves on save
            status.output.record = str(status.record_path(settings.output_root))
        return status

    updated = store.update(job_id, change)
    if updated is None:
        raise CapfitError("JOB_NOT_FOUND", job_id, id=job_id)
    save_record(updated, settings)
    log.info("job %s review: %s", job_id,
             f"{review.status} by {review.reviewer}" if review is not None else "cleared")
    return updated
