"""Submission and cancellation: a check-in accepted (validated, deduplicated, recorded in
Redis and on disk, then sent to the broker), or a queued job cancelled.

The HTTP API, ``capfit submit`` / ``capfit watch`` (straight to the broker) all call
:func:`submit`; the broker itself stays outside: the caller passes an :data:`Enqueue`.
"""

from __future__ import annotations

import logging
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import redis

from worker.config import Settings
from worker.contracts.issue import IssueModel
from worker.contracts.jobs import (
    TERMINAL_STATES,
    JobProgress,
    JobRequest,
    JobState,
    JobStatus,
    now_iso,
)
from worker.issues import CapfitError
from worker.jobs.intake import prepare
from worker.jobs.records import save_record
from worker.jobs.store import JobStore, unavailable

log = logging.getLogger(__name__)

Enqueue = Callable[[JobStatus], None]
"""Sends the job's message to the broker (the queue layer's ``enqueuer``)."""


@dataclass
class Submission:
    """What :func:`submit` did with a check-in: a new job, or the identical one that answers it."""

    status: JobStatus
    """The job's record as stored: the new job's, or the existing job's."""
    created: bool
    """False: an identical check-in exists and ``status`` is that job."""


def new_job_id() -> str:
    """A new job's id: uuid4 hex."""
    return uuid.uuid4().hex


def submit(request: JobRequest, settings: Settings, store: JobStore, enqueue: Enqueue,
           source: str = "api", confine: bool = True, input_path: Path | None = None
           ) -> Submission:
    """Accept a check-in: validate, deduplicate, record (Redis, then disk), then enqueue.

    The record exists before the message, so a worker always finds it; the durable record is
    on disk before the message too, so nothing acknowledged to the caller depends on Redis
    alone. An identical check-in that is queued, running or succeeded (with its output still on
    disk) is returned instead of a new job.
    """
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
        raise unavailable(err) from None
    if not created:
        return Submission(_checked_in_again(owner, settings, store), False)
    try:
        save_record(status, settings)
        enqueue(status)
    # The broker's client raises its own errors (kombu, redis, socket): each one fails the job.
    except Exception as err:  # noqa: BLE001 - turned into the coded error raised below
        failure = err.issue if isinstance(err, CapfitError) else unavailable(err).issue
        log.info("job %s not queued: %s", status.id, failure.line())  # the caller reports it
        # The runner imports the fit pipeline (numpy, the core): only on this failure path, so
        # the API, the sweeper and reindex, which import this module, do not load it.
        from worker.jobs.runner import finish

        try:
            finish(status.id, settings, store, JobState.FAILED, [IssueModel.of(failure)])
        except Exception as second:  # noqa: BLE001 - the caller gets the first failure, below
            log.warning("job %s: its failure could not be recorded (%s: %s)", status.id,
                        type(second).__name__, second)
        raise CapfitError(failure.code, failure.pointer, failure.file, **failure.args) from None
    return Submission(status, True)


def _checked_in_again(owner: JobStatus, settings: Settings, store: JobStore) -> JobStatus:
    """An identical check-in returned ``owner``: record it, so the asset's latest check-in is
    this job again (approve v1, check in v2, check in v1's bytes again: v1 is the latest).

    The durable record is written here only for a job that has ended; a queued or running
    job's worker writes it when the job ends, from the Redis record that has the change.
    """
    try:
        updated = store.checked_in_again(owner.id, now_iso())
    except redis.RedisError as err:
        raise unavailable(err) from None
    if updated is None:
        return owner
    if updated.state in TERMINAL_STATES:
        try:
            save_record(updated, settings)
        except CapfitError as err:  # the order in Redis is what matters now
            log.warning("job %s: durable record not rewritten: %s", updated.id, err.issue.line())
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
    try:
        save_record(result, settings)
    except CapfitError as err:  # the cancel stands in Redis, which the worker reads
        log.warning("job %s: durable record not rewritten: %s", job_id, err.issue.line())
    if revoke is not None:
        try:
            revoke(job_id)
        except Exception as err:  # noqa: BLE001 - best effort: the worker re-checks the record
            log.warning("job %s: revoke failed (%s: %s)", job_id, type(err).__name__, err)
    return result
