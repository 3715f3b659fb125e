"""Uploaded check-ins: kept content-addressed under the upload folder, checked while they stream.

``POST /v1/checkins`` (:mod:`worker.api.routes.jobs`) stores the upload with :func:`store_upload`
before the job is submitted, and removes it with :func:`remove_upload` when the check-in is
refused.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import uuid
from pathlib import Path

from fastapi import UploadFile

from worker.config import Settings
from worker.files import fsync_folder
from worker.issues import CapfitError
from worker.jobs.intake import sniff_format

UPLOAD_PATH = "/v1/checkins"
"""The upload route (its body limit is the upload limit, not the JSON one)."""


def upload_limit_text(limit: int) -> str:
    """The upload limit as the 413 problem states it."""
    return f"{limit} (CAPFIT_MAX_UPLOAD_BYTES)"


def safe_name(name: str) -> str:
    """The client's file name reduced to one safe path component (letters, digits, ``._-``;
    no leading dot; at most 200 characters)."""
    base = Path(name.replace("\\", "/")).name
    cleaned = "".join(c if c.isalnum() or c in "._-" else "_" for c in base).lstrip(".")
    return cleaned[:200] or "upload"


def store_upload(upload: UploadFile, settings: Settings) -> tuple[Path, bool]:
    """Copy an upload into ``<upload dir>/<sha[:2]>/<sha256>/<name>`` (content-addressed, so
    the same upload twice is one file and one content key); checks size, suffix and content.
    Returns (path, whether this call created the file).

    The name depends on the bytes, so they cannot stream into :func:`worker.files.atomic_path`
    (which needs the destination first): they stream into ``.incoming/`` under the upload
    folder (the same file system), are synced, and are renamed into place once hashed.
    """
    from worker.exchange import supported_suffixes  # the importer registry: loaded on first use

    name = safe_name(upload.filename or "")
    suffix = Path(name).suffix.lower().lstrip(".")
    if suffix not in supported_suffixes():
        raise CapfitError("IMPORT_UNSUPPORTED_FORMAT", "file", suffix=f".{suffix}" if suffix
                          else "(none)",
                          supported=", ".join("." + s for s in supported_suffixes()))
    limit = settings.max_upload_bytes
    staging = settings.upload_dir / ".incoming"
    tmp = staging / f"{uuid.uuid4().hex}.part"
    try:
        staging.mkdir(parents=True, exist_ok=True)
        try:
            sha, size = _stream_to(tmp, upload, limit)
            if size == 0:
                raise CapfitError("IMPORT_EMPTY_FILE", "file", file=name)
            final = settings.upload_dir / sha[:2] / sha / name
            final.parent.mkdir(parents=True, exist_ok=True)
            fresh = not final.is_file()
            if fresh:
                os.replace(tmp, final)
                fsync_folder(final.parent)
        finally:
            tmp.unlink(missing_ok=True)  # refused, or the same bytes were already kept
    except OSError as err:
        raise CapfitError("JOB_STORAGE", detail=f"{type(err).__name__}: {err}") from None
    try:
        sniff_format(final)
    except CapfitError as err:
        if fresh:
            remove_upload(final)
        # Name the file as the client sent it, not where the server keeps it.
        raise CapfitError(err.code, "file", name, **err.issue.args) from None
    return final, fresh


def _stream_to(path: Path, upload: UploadFile, limit: int) -> tuple[str, int]:
    """Copy the upload to ``path`` in 1 MiB chunks and sync it; returns (sha256 hex, size).
    Stops with ``JOB_UPLOAD_TOO_LARGE`` as soon as it crosses ``limit`` bytes."""
    digest = hashlib.sha256()
    size = 0
    with path.open("wb") as out:
        while chunk := upload.file.read(1 << 20):
            size += len(chunk)
            if size > limit:
                raise CapfitError("JOB_UPLOAD_TOO_LARGE", "file", size=f"at least {size}",
                                  limit=upload_limit_text(limit))
            digest.update(chunk)
            out.write(chunk)
        out.flush()
        os.fsync(out.fileno())
    return digest.hexdigest(), size


def remove_upload(path: Path) -> None:
    """Remove a kept upload and its two hash folders (when empty); best effort."""
    with contextlib.suppress(OSError):
        path.unlink()
        path.parent.rmdir()
        path.parent.parent.rmdir()
