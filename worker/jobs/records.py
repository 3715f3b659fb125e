"""A job's durable record on disk: ``<output root>/<asset>/<key16>.<job id>.job.json``.

Written whole or not at all (:func:`worker.files.atomic_write`) when a job is accepted and
again when it ends or is reviewed; ``capfit reindex`` (:mod:`worker.jobs.reindex`) restores
the Redis index from these files.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

from pydantic import ValidationError

from worker.config import Settings
from worker.contracts.jobs import JobStatus, read_status
from worker.contracts.report import FitReport
from worker.files import atomic_write
from worker.issues import CapfitError
from worker.jobs.intake import inside_output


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
        atomic_write(path, doc.model_dump_json(indent=2) + "\n")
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


def remove_record(status: JobStatus, output_root: Path) -> None:
    """Remove this job's record files under its current key (before it moves to another)."""
    with contextlib.suppress(OSError):
        status.record_path(output_root).unlink(missing_ok=True)
    _drop_legacy_record(status, output_root)


def read_report(path: Path) -> FitReport | None:
    """The :class:`FitReport` at ``path``, or None when it is missing or unreadable."""
    try:
        return FitReport.model_validate_json(path.read_bytes())
    except (OSError, ValidationError, ValueError):
        return None
