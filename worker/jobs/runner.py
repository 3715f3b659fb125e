"""The runner: one delivery of a job, from its lease to its end record (the Celery task in
the queue layer calls :func:`parse_message` and :func:`run_job`; nothing here knows Celery).

A delivery takes the job's lease (or stands down for the delivery that holds it), marks the
job running, checks the input again, reuses a finished output of the same content or calls
the one pipeline function, :func:`worker.pipeline.fit.fit_asset`, and records the end: the
durable file first, then Redis. Storage and broker trouble raises
:class:`TransientJobError` (the task retries); everything else ends the job with its code.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import socket
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import redis
from pydantic import ValidationError

from worker.config import Settings
from worker.contracts.issue import IssueModel
from worker.contracts.jobs import (
    JOB_ID_PATTERN,
    TERMINAL_STATES,
    JobDurations,
    JobOutput,
    JobProgress,
    JobState,
    JobStatus,
    now_iso,
    read_status,
)
from worker.contracts.overrides import Overrides
from worker.contracts.report import FitReport
from worker.core.fitting import FitOptions
from worker.exchange import check_input_path
from worker.files import atomic_write, sha256_of
from worker.issues import CapfitError, Issue, issue
from worker.jobs.intake import confine_path, inside_output, prepare, roots_for
from worker.jobs.lease import Heartbeat, Lease, LeaseLost
from worker.jobs.records import read_report, remove_record, save_record
from worker.jobs.store import JobStore, unavailable
from worker.pipeline.fit import FitRequest, fit_asset

log = logging.getLogger(__name__)

TRANSIENT_CODES = frozenset({"USD_WRITE_FAILED", "JOB_STORAGE", "JOB_UNAVAILABLE"})
"""Failures worth retrying: storage and broker trouble. Everything else is the input's fault
(or a bug) and fails the job at once."""


def _seconds_between(start: str | None, end: str | None) -> float | None:
    if not start or not end:
        return None
    return round((datetime.fromisoformat(end) - datetime.fromisoformat(start)).total_seconds(), 6)


class MalformedMessage(Exception):
    """A task message that does not validate: it is dead-lettered, never run or requeued."""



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



class ProgressWriter:
    """Writes a running job's progress to the store from a daemon thread, the latest value
    only: the pipeline hands a stage over and goes on, instead of waiting for a read and a
    compare-and-set per stage. A failed write is only logged (progress is not worth a job);
    :meth:`close` drops what is still pending (the job's end record follows) and waits for a
    write in flight, so it cannot race the end record's compare-and-set."""

    def __init__(self, store: JobStore, job_id: str) -> None:
        self.store, self.job_id = store, job_id
        self._cond = threading.Condition()
        self._pending: tuple[str, float] | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=f"progress-{job_id[:8]}",
                                        daemon=True)

    def set(self, stage: str, fraction: float) -> None:
        """Hand over the job's progress; returns at once (the thread writes it).

        A value not yet written is replaced: only the latest progress is worth a write.

        Parameters
        ----------
        stage
            The pipeline stage now running.
        fraction
            How far the job is, clamped to [0, 1].
        """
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

            try:
                self.store.update(self.job_id, change)
            except Exception as err:  # noqa: BLE001 - progress is not worth a job
                log.warning("job %s: progress %s not written (%s: %s)", self.job_id, stage,
                            type(err).__name__, err)

    def __enter__(self) -> ProgressWriter:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the thread: drop the progress not yet written and wait (up to 5 s) for a write
        in flight, so the job's end record is not overwritten by a late progress write."""
        with self._cond:
            self._closed = True
            self._cond.notify()
        if self._thread.is_alive():
            self._thread.join(timeout=5)


class TransientJobError(Exception):
    """Storage or broker trouble: the task retries with backoff."""

    def __init__(self, item: Issue) -> None:
        super().__init__(item.line())
        self.issue = item


class StageClock:
    """Where one delivery's time goes on the worker: wall seconds per stage, in order.

    :meth:`mark` closes the stage that ran since the previous mark (or since the message
    reached the task). ``pipeline`` holds :func:`worker.pipeline.fit.fit_asset`'s own timings and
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
        """Close ``stage``: add the seconds since the previous mark to it (a stage marked twice
        adds up)."""
        now = time.perf_counter()
        self.stages[stage] = self.stages.get(stage, 0.0) + now - self._last
        self._last = now

    def elapsed(self) -> float:
        """Seconds since the clock began (the message reached the task)."""
        return time.perf_counter() - self._start

    def summary(self, job_id: str, state: str) -> dict[str, Any]:
        """The breakdown as one JSON-able document (the worker logs it after each job)."""
        return {"id": job_id, "state": state, "received_at": round(self.received_at, 6),
                "total_s": round(self.elapsed(), 6),
                "stages": {k: round(v, 6) for k, v in self.stages.items()},
                "pipeline": dict(self.pipeline), "progress_s": round(self.progress_s, 6)}


@dataclass
class RunContext:
    """What one delivery of a job runs with: the task's side of :func:`run_job`.

    The queue layer builds it from the Celery request (retries, worker name, soft time limit),
    so nothing here imports Celery; tests build it with the defaults.
    """

    settings: Settings
    store: JobStore
    retries: int = 0
    """How many times this job was retried so far (Celery's ``request.retries``)."""
    host: str = field(default_factory=socket.gethostname)
    """The worker's name, recorded as the job's ``worker_host`` and in its lease."""
    pid: int = field(default_factory=os.getpid)
    """The process that runs the job, recorded as the job's ``worker_pid``."""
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
    try:
        template = message if isinstance(message, JobStatus) else read_status(message)
        return _run_job(job_id, template, ctx)
    except redis.RedisError as err:
        raise TransientJobError(unavailable(err).issue) from None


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
    # Broad on purpose: every failure of the fit is sorted here (a timeout, a retry, the
    # input's fault, or a bug, logged with its traceback).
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
        log.exception("job %s: internal error", job_id)  # a bug
        return fail(issue("JOB_INTERNAL", detail=f"{type(err).__name__}: {err}"))


def _timed_out(err: BaseException, began: float, settings: Settings, ctx: RunContext) -> bool:
    seen: set[int] = set()
    link: BaseException | None = err
    while link is not None and id(link) not in seen:
        if ctx.timeout_errors and isinstance(link, ctx.timeout_errors):
            return True
        seen.add(id(link))
        link = link.__cause__ or link.__context__
    return bool(ctx.timeout_errors) and time.monotonic() - began >= settings.soft_time_limit


def _spare(write: Callable[[], object], ctx: RunContext, job_id: str) -> None:
    """A Redis write the job can do without: a hiccup there must not cost the fit, but the
    job's own timeout (``ctx.timeout_errors``) still goes through."""
    try:
        write()
    except ctx.timeout_errors:
        raise
    except Exception as err:  # noqa: BLE001 - the job has ended; only a metric is lost
        log.warning("job %s: fit time not recorded (%s: %s)", job_id, type(err).__name__, err)


def _fit(status: JobStatus, ctx: RunContext) -> JobStatus:
    settings, store = ctx.settings, ctx.store
    job_id = status.id
    request = status.request
    path = Path(status.input)
    confine = bool(settings.asset_roots)
    if confine:  # defence in depth: the submitter checked too
        confine_path(str(path), roots_for(settings))
    check_input_path(path, settings.limits)
    sha = sha256_of(path)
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
        remove_record(before, settings.output_root)
        save_record(status, settings)

    destination = inside_output(status.output_dir(settings.output_root), settings)
    existing = read_report(destination / "report.json")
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
        atomic_write(overrides_path, json.dumps(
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
        _spare(lambda: store.record_fit_seconds(pipeline_s), ctx, job_id)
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
