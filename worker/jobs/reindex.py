"""``capfit reindex``: the Redis index rebuilt from the durable job records under the output
root (and records synthesized for finished folders that have none)."""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from pydantic import ValidationError

from worker.config import Settings
from worker.contracts.jobs import (
    RECORD_SUFFIX,
    TERMINAL_STATES,
    JobOptions,
    JobOutput,
    JobProgress,
    JobRequest,
    JobState,
    JobStatus,
    now_iso,
    read_status,
)
from worker.contracts.report import FitReport
from worker.issues import CapfitError
from worker.jobs.records import read_report, save_record
from worker.jobs.store import JobStore, index_score
from worker.jobs.submit import Enqueue

log = logging.getLogger(__name__)


@dataclass
class RebuildReport:
    """What :func:`rebuild_index` did, by count."""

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
    for saved, paths in sorted(found.values(), key=lambda f: (index_score(f[0]), f[0].id)):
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
        report = read_report(report_path)
        if report is None:
            result.errors.append(f"{report_path}: not a readable FitReport")
            continue
        synthesized = _synthesized(report, folder)
        if store.get(synthesized.id) is None:
            store.put(synthesized)
            result.synthesized += 1
        else:
            result.unchanged += 1
    for error in result.errors:  # the caller reports them too (capfit reindex prints them)
        log.info("reindex: %s", error)
    log.info("reindex of %s: restored %d (requeued %d), synthesized %d, unchanged %d, "
             "migrated %d, errors %d", root, result.restored, result.requeued,
             result.synthesized, result.unchanged, result.migrated, len(result.errors))
    return result
