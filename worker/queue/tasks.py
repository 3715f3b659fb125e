"""The one Celery task. It stays thin: retries, time limits and message plumbing only; the job
logic is :func:`worker.jobs.run_job`, which calls :func:`worker.pipeline.fit.fit_asset`.

:func:`process_checkin` is a plain function until :func:`register_tasks` registers it with an
app (the worker's, :func:`worker.queue.lifecycle.worker_app`): no app exists at import time.
"""

from __future__ import annotations

import json
import logging
import random
import time
from typing import Any, NoReturn

from celery import Celery, Task
from celery.exceptions import Reject, SoftTimeLimitExceeded, TimeLimitExceeded
from pydantic import ValidationError

from worker.config import RETRY_BACKOFF_MAX, load_settings
from worker.exchange import sandbox
from worker.issues import issue
from worker.jobs.runner import (
    MalformedMessage,
    RunContext,
    StageClock,
    TransientJobError,
    fail_if_active,
    mark_retrying,
    parse_message,
    run_job,
)
from worker.jobs.store import JobStore, store_for
from worker.queue.app import TASK_NAME

log = logging.getLogger(__name__)
STAGES_LOG_PREFIX = "job stages:"
"""After each delivery the worker logs this and :meth:`worker.jobs.runner.StageClock.summary` as
JSON: where the job's time went, stage by stage (``bench/bench_queue.py --warm`` reads it)."""


def backoff(retries: int) -> float:
    """Seconds before retry number ``retries + 1``: 2, 4, 8, ... capped at
    ``RETRY_BACKOFF_MAX``, with "equal jitter" (between half and all of it), so a retry never
    comes at once and a crowd of failed jobs does not retry in lockstep."""
    ceiling = min(RETRY_BACKOFF_MAX, 2.0 * 2 ** retries)
    return ceiling / 2 + random.uniform(0, ceiling / 2)


class CheckinTask(Task):
    """The task class of :func:`process_checkin`: what happens when Celery itself ends it."""

    def on_failure(self, exc: BaseException, task_id: str, args: Any, kwargs: Any,
                   einfo: Any) -> None:
        """Runs in the worker's main process when the hard time limit killed the pool process:
        the job gets its coded failure instead of staying 'running' forever."""
        if isinstance(exc, TimeLimitExceeded):
            settings = load_settings()
            try:
                job_id, template = parse_message(args, kwargs)
            except MalformedMessage:
                return  # it never ran: the task dead-lettered it
            fail_if_active(job_id, issue("JOB_TIMEOUT",
                                         seconds=round(settings.hard_time_limit, 1)),
                           settings, store_for(settings), template)


def process_checkin(self: Task, *args: Any, **kwargs: Any) -> dict[str, Any]:
    """Convert, fit, write the USD layers and the report, record the result.

    The arguments are ``(job_id, job)``: the job's id and its record as accepted. They are
    taken as ``*args`` so that a message with other arguments reaches this function (Celery
    would otherwise fail it, or a validation error would give it back forever) and is
    dead-lettered once: kept in ``capfit:dead``, counted, logged, acknowledged, and no job
    record is touched.
    """
    clock = StageClock()
    settings = load_settings()
    store = store_for(settings)
    try:
        job_id, template = parse_message(args, kwargs)
    except MalformedMessage as err:
        return _dead_letter(self, store, args, kwargs, str(err))
    retries = int(self.request.retries or 0)
    ctx = RunContext(settings=settings, store=store, retries=retries,
                     host=str(self.request.hostname or ""),
                     timeout_errors=(SoftTimeLimitExceeded,), clock=clock)
    clock.mark("message")
    try:
        status = run_job(job_id, template, ctx)
        clock.mark("released")
        stages = clock.summary(job_id, status.state.value)
        # The document both in the message (plain logs) and as a field of the JSON line.
        log.info("%s %s", STAGES_LOG_PREFIX, json.dumps(stages, sort_keys=True),
                 extra={"job_id": job_id, "stages": stages})
        sandbox.refill_reserve()  # the next job's loader child, forked while nobody waits
    except TransientJobError as err:
        try:
            if retries >= settings.max_retries:
                status = fail_if_active(job_id, err.issue, settings, store) or template
                return {"id": job_id, "state": status.state.value}
            countdown = backoff(retries)
            mark_retrying(job_id, err.issue, store, retries + 1)
        except Exception:  # noqa: BLE001 - retry not recorded: requeue, never lose it
            _give_back(err)
        raise self.retry(countdown=countdown, max_retries=settings.max_retries) from err
    except Exception as err:  # noqa: BLE001 - recording the end failed: internal or give back
        try:
            status = fail_if_active(
                job_id, issue("JOB_INTERNAL", detail=f"{type(err).__name__}: {err}"), settings,
                store) or template
        except ValidationError as bad:  # the stored record itself does not validate
            return _dead_letter(self, store, args, kwargs,
                                f"the stored record of job {job_id} does not validate "
                                f"({bad.error_count()} error(s))")
        except Exception:  # noqa: BLE001 - the record cannot be written: give the message back
            _give_back(err)
    return {"id": job_id, "state": status.state.value}


def register_tasks(celery: Celery) -> Task:
    """Register :func:`process_checkin` with ``celery`` as :data:`TASK_NAME`; returns the task.

    Only with this app (``shared=False``): a client app (API, CLI) sends by name and needs none.
    """
    task: Task = celery.task(bind=True, base=CheckinTask, name=TASK_NAME, acks_late=True,
                             reject_on_worker_lost=True, shared=False)(process_checkin)
    return task


def _dead_letter(task: Task, store: JobStore, args: Any, kwargs: Any,
                 reason: str) -> dict[str, Any]:
    """Keep the message in ``capfit:dead`` and acknowledge it (it is not requeued)."""
    body = json.dumps({"id": task.request.id, "task": task.name, "args": args,
                       "kwargs": kwargs}, default=repr)
    try:
        store.dead_letter(body, reason)
    except Exception as err:  # noqa: BLE001 - the dead letter cannot be stored: give the message back
        _give_back(err)
    log.warning("dead-lettered task message %s: %s", task.request.id, reason)
    return {"id": str(task.request.id), "state": "dead-lettered", "reason": reason}


def _give_back(err: BaseException) -> NoReturn:
    """The job store is unreachable: give the message back (after a pause, so an outage does
    not become a hot loop) rather than lose it."""
    time.sleep(5)
    raise Reject(str(err), requeue=True) from None
