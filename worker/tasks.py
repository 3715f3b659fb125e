"""The one Celery task. It stays thin: retries, time limits and message plumbing only; the job
logic is :func:`worker.jobs.run_job`, which calls :func:`worker.pipeline.fit_asset`."""

from __future__ import annotations

import random
import time
from typing import Any, NoReturn

from celery import Task
from celery.exceptions import Reject, SoftTimeLimitExceeded, TimeLimitExceeded

from worker import jobs
from worker.celery_app import TASK_NAME, app
from worker.config import RETRY_BACKOFF_MAX, load_settings
from worker.issues import issue


def backoff(retries: int) -> float:
    """Seconds before retry number ``retries + 1``: 2, 4, 8, ... capped at
    ``RETRY_BACKOFF_MAX``, with "equal jitter" (between half and all of it), so a retry never
    comes at once and a crowd of failed jobs does not retry in lockstep."""
    ceiling = min(RETRY_BACKOFF_MAX, 2.0 * 2 ** retries)
    return ceiling / 2 + random.uniform(0, ceiling / 2)


class CheckinTask(Task):
    def on_failure(self, exc: BaseException, task_id: str, args: Any, kwargs: Any,
                   einfo: Any) -> None:
        """Runs in the worker's main process when the hard time limit killed the pool process:
        the job gets its coded failure instead of staying 'running' forever."""
        if isinstance(exc, TimeLimitExceeded):
            settings = load_settings()
            template = jobs.JobStatus.model_validate(args[1]) if len(args) > 1 else None
            jobs.fail_if_active(task_id, issue("JOB_TIMEOUT",
                                               seconds=round(settings.hard_time_limit, 1)),
                                settings, jobs.store_for(settings), template)


@app.task(bind=True, base=CheckinTask, name=TASK_NAME, acks_late=True,
          reject_on_worker_lost=True)
def process_checkin(self: Task, job_id: str, job: dict[str, Any]) -> dict[str, Any]:
    """Convert, fit, write the USD layers and the report, record the result."""
    settings = load_settings()
    store = jobs.store_for(settings)
    retries = int(self.request.retries or 0)
    ctx = jobs.RunContext(settings=settings, store=store, retries=retries,
                          host=str(self.request.hostname or ""),
                          timeout_errors=(SoftTimeLimitExceeded,))
    try:
        status = jobs.run_job(job_id, job, ctx)
    except jobs.TransientJobError as err:
        try:
            if retries >= settings.max_retries:
                status = jobs.fail_if_active(job_id, err.issue, settings, store) or \
                    jobs.JobStatus.model_validate(job)
                return {"id": job_id, "state": status.state.value}
            countdown = backoff(retries)
            jobs.mark_retrying(job_id, err.issue, store, retries + 1)
        except Exception:
            _give_back(err)
        raise self.retry(countdown=countdown, max_retries=settings.max_retries) from err
    except Exception as err:  # recording the end failed: record it as internal, or give back
        try:
            status = jobs.fail_if_active(
                job_id, issue("JOB_INTERNAL", detail=f"{type(err).__name__}: {err}"), settings,
                store) or jobs.JobStatus.model_validate(job)
        except Exception:
            _give_back(err)
    return {"id": job_id, "state": status.state.value}


def _give_back(err: BaseException) -> NoReturn:
    """The job store is unreachable: give the message back (after a pause, so an outage does
    not become a hot loop) rather than lose it."""
    time.sleep(5)
    raise Reject(str(err), requeue=True) from None
