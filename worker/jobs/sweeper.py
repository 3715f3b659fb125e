"""The sweeper: queues again the jobs that no message and no live process will finish.

Why it exists: a job's message can vanish while its record still says ``queued`` or
``running``. Measured case: Redis restarts while a pool process is mid-fit; Celery (with
``worker_cancel_long_running_tasks_on_connection_loss``) terminates the task, marks it revoked
and, after reconnecting, acknowledges its message, so nothing redelivers it (the cancel path
of celery/celery#7185; Celery 5.7, kombu's Redis transport). Other cases: a
retry whose new message could not be published, a whole machine lost with its prefetched
messages, a message lost in the AOF's last second.

What it does, every ``CAPFIT_SWEEP_INTERVAL`` seconds (one sweeper at a time across all
workers, by a Redis lock):

- ``running`` jobs whose lease lapsed (no process renewed it for ``CAPFIT_LEASE_SECONDS``) are
  queued again;
- ``queued`` jobs older than the lease whose message is in no queue list and no worker's
  unacknowledged set (Redis broker only), in two looks a moment apart, are queued again; a
  delivered message older than the lease whose job never started (and whose ``eta``, if any,
  has passed) counts as lost too: a worker that lost its broker connection dropped it, and
  kombu would hand it out again only after the visibility timeout. Its stale delivery is
  removed, so it is not delivered a second time an hour later.

Queuing again is always safe: a delivery of a job that already ended returns at once, and
two deliveries never run one job at the same time (the lease), so the worst outcome of a
needless requeue is a message that does nothing.

The worker starts it as a separate process (``python -m worker.queue.sweeper``, which passes
in the Celery enqueuer: nothing here imports Celery) when it is ready, so no thread of it
lives in the process that forks the pool; ``capfit sweep`` runs one sweep by hand.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import redis

from worker.config import Settings, load_settings
from worker.contracts.issue import IssueModel
from worker.contracts.jobs import TERMINAL_STATES, JobProgress, JobState, JobStatus
from worker.issues import CapfitError, issue
from worker.jobs.records import save_record
from worker.jobs.store import JobStore, queue_lists
from worker.jobs.submit import Enqueue

log = logging.getLogger(__name__)

UNACKED_KEY = "unacked"
"""kombu's Redis transport keeps delivered, unacknowledged messages in this hash."""
UNACKED_INDEX_KEY = "unacked_index"
"""... and the time of each delivery in this sorted set (delivery tag → Unix time)."""


@dataclass
class SweepReport:
    """What one :func:`sweep` looked at and what it queued again."""

    running_checked: int = 0
    """``running`` jobs looked at (their lease)."""
    queued_checked: int = 0
    """``queued`` jobs looked at (0 when the broker was not read)."""
    requeued: list[str] = field(default_factory=list)
    """Job ids queued again."""
    broker_checked: bool = False
    """False when the broker is not Redis: queued jobs were not checked against it."""

    def line(self) -> str:
        """The report as one line (``capfit sweep`` prints it; the sweeper logs it when it queued some)."""
        return (f"running checked {self.running_checked}, queued checked "
                f"{self.queued_checked}{'' if self.broker_checked else ' (broker not read)'}, "
                f"requeued {len(self.requeued)}")


def _message_doc(raw: bytes | str) -> dict[str, Any] | None:
    try:
        doc = json.loads(raw)
    except ValueError:
        return None
    if isinstance(doc, list) and doc:  # unacked entries: [message, exchange, routing key]
        doc = doc[0]
    return doc if isinstance(doc, dict) else None


def _headers(doc: dict[str, Any]) -> dict[str, Any]:
    headers = doc.get("headers") or {}
    return headers if isinstance(headers, dict) else {}


def _message_id(raw: bytes | str) -> str | None:
    doc = _message_doc(raw)
    found = _headers(doc).get("id") if doc is not None else None
    return str(found) if found else None


def _eta_seconds(doc: dict[str, Any]) -> float | None:
    """The message's ``eta`` (a retry's countdown) as a Unix time, or None."""
    eta = _headers(doc).get("eta")
    if not isinstance(eta, str):
        return None
    try:
        when = datetime.fromisoformat(eta)
    except ValueError:
        return None
    return (when if when.tzinfo else when.replace(tzinfo=UTC)).timestamp()


@dataclass
class BrokerView:
    """What the broker holds for a queue, by job id."""

    present: set[str] = field(default_factory=set)
    """Jobs with a message in a queue list or delivered to a worker that still holds it."""
    stale: dict[str, list[str]] = field(default_factory=dict)
    """Jobs whose only messages are delivered ones no worker holds any more: delivery tags."""


def broker_view(client: redis.Redis, queue: str, grace: float,
                now: float | None = None) -> BrokerView:
    """Read ``queue`` (all priority sub-lists) and the unacknowledged hash of a kombu Redis
    broker.

    A delivered message counts as held while it is younger than ``grace`` seconds or waits
    for its ``eta``. Why: a worker that loses its broker connection drops the messages it
    had reserved but not started (Celery's ``Consumer.on_close``), and kombu puts them back
    only after the visibility timeout (an hour by default). With a prefetch of one per
    process, a held message starts at once, so one delivered ``grace`` seconds ago whose job
    is still queued and unleased is held by nobody.
    """
    now = time.time() if now is None else now
    pipe = client.pipeline()
    for name in queue_lists(queue):
        pipe.lrange(name, 0, -1)
    pipe.hgetall(UNACKED_KEY)
    pipe.zrange(UNACKED_INDEX_KEY, 0, -1, withscores=True)
    *lists, unacked, index = pipe.execute()
    view = BrokerView()
    for items in lists:
        for raw in items:
            job_id = _message_id(raw)
            if job_id:
                view.present.add(job_id)
    delivered_at = {_text(tag): float(score) for tag, score in index}
    stale: dict[str, list[str]] = {}
    for raw_tag, raw in unacked.items():
        doc = _message_doc(raw)
        found = _headers(doc).get("id") if doc is not None else None
        if not found:
            continue
        job_id, tag = str(found), _text(raw_tag)
        eta = _eta_seconds(doc) if doc is not None else None
        since = delivered_at.get(tag)  # kombu writes both in one transaction
        if since is None or now - since < grace or (eta is not None and now - eta < grace):
            view.present.add(job_id)
        else:
            stale.setdefault(job_id, []).append(tag)
    view.stale = {i: tags for i, tags in stale.items() if i not in view.present}
    return view


def broker_job_ids(client: redis.Redis, queue: str, grace: float = float("inf")) -> set[str]:
    """Task ids of every message in ``queue`` and of the delivered ones still held (see
    :func:`broker_view`; the default ``grace`` counts every delivered message as held)."""
    return broker_view(client, queue, grace).present


def _text(value: bytes | str) -> str:
    return value.decode() if isinstance(value, bytes) else value


def _age_seconds(stamp: str) -> float:
    try:
        return (datetime.now(UTC) - datetime.fromisoformat(stamp)).total_seconds()
    except ValueError:
        return float("inf")


def requeue(job_id: str, reason: str, settings: Settings, store: JobStore,
            enqueue: Enqueue, expect: Callable[[JobStatus], bool]) -> bool:
    """Put the job back to ``queued`` (if ``expect`` still holds) and send its message."""
    note = IssueModel.of(issue("JOB_REQUEUED", reason=reason))
    changed: list[bool] = []

    def change(s: JobStatus) -> JobStatus | None:
        changed.clear()
        if s.state in TERMINAL_STATES or not expect(s):
            return None
        s.state = JobState.QUEUED
        s.last_error = note
        s.progress = JobProgress(stage="requeued", fraction=0.0)
        changed.append(True)
        return s

    status = store.update(job_id, change)
    if status is None or not changed:
        return False  # gone, ended or changed in between: nothing to do
    try:
        save_record(status, settings)
    except CapfitError as err:  # Redis has the change; the job's end rewrites the file
        log.warning("job %s: durable record not rewritten: %s", job_id, err.issue.line())
    enqueue(status)
    log.info("capfit sweeper: job %s queued again: %s", job_id, reason)
    return True


def sweep(settings: Settings, store: JobStore, enqueue: Enqueue,
          broker: redis.Redis | None = None, second_look: float = 1.0) -> SweepReport:
    """One sweep (see the module text). ``broker``: a client of the Redis broker, to check
    queued jobs against the messages; None skips that check."""
    report = SweepReport(broker_checked=broker is not None)
    grace = settings.lease_seconds

    def ours(s: JobStatus) -> bool:  # several queues may share one job store
        return s.queue in ("", settings.queue)

    running = store.state_ids(JobState.RUNNING)
    report.running_checked = len(running)
    for job_id, leased in zip(running, store.leased(running), strict=True):
        if leased:
            continue
        status = store.get(job_id)
        if status is None or status.state is not JobState.RUNNING or not ours(status):
            continue
        if _age_seconds(status.updated_at) < grace:
            continue  # a lease renewed within the last beat may just have been dropped
        stamp = status.updated_at

        def still_orphaned(s: JobStatus, stamp: str = stamp) -> bool:
            return s.state is JobState.RUNNING and s.updated_at == stamp

        if not store.leased([job_id])[0] and requeue(
                job_id, f"it was running with no live worker (no lease renewal for "
                f"{grace:g} s)", settings, store, enqueue, still_orphaned):
            report.requeued.append(job_id)

    if broker is None:
        return report
    queued = store.state_ids(JobState.QUEUED)
    report.queued_checked = len(queued)
    candidates: dict[str, str] = {}
    for job_id in queued:
        status = store.get(job_id)
        if status is None or status.state is not JobState.QUEUED or not ours(status):
            continue
        if _age_seconds(status.updated_at) >= grace:
            candidates[job_id] = status.updated_at
    if candidates:  # the broker is read only when some queued job is old enough to check
        view = broker_view(broker, settings.queue, grace)
        candidates = {i: stamp for i, stamp in candidates.items() if i not in view.present}
    if candidates:
        # A message moves from the queue list to the unacknowledged hash in two steps: look
        # again after a moment, so one caught in between is not taken for lost.
        time.sleep(second_look)
        view = broker_view(broker, settings.queue, grace)
        for job_id, stamp in candidates.items():
            if job_id in view.present or store.leased([job_id])[0]:
                continue

            def unchanged(s: JobStatus, stamp: str = stamp) -> bool:
                return s.state is JobState.QUEUED and s.updated_at == stamp

            stale = view.stale.get(job_id, [])
            reason = ("its message was delivered to a worker that no longer holds it"
                      if stale else "it was queued but its message was in no queue and with "
                      "no worker")
            if requeue(job_id, reason, settings, store, enqueue, unchanged):
                report.requeued.append(job_id)
                if stale:  # kombu would deliver it again after the visibility timeout
                    _forget_deliveries(broker, stale)
    return report


def _forget_deliveries(broker: redis.Redis, tags: list[str]) -> None:
    pipe = broker.pipeline()
    pipe.hdel(UNACKED_KEY, *tags)
    pipe.zrem(UNACKED_INDEX_KEY, *tags)
    pipe.execute()


def broker_client(settings: Settings) -> redis.Redis | None:
    """A client of the broker when it is Redis (the only broker whose messages we can read)."""
    if not settings.broker_url.startswith(("redis://", "rediss://", "unix://")):
        return None
    return redis.Redis.from_url(settings.broker_url, socket_timeout=10, socket_connect_timeout=5)


def sweep_once(settings: Settings, enqueue: Enqueue) -> SweepReport:
    """One sweep with fresh connections (``capfit sweep``); ``enqueue`` sends a message."""
    store = JobStore.from_url(settings.store_url, settings.key_prefix)
    return sweep(settings, store, enqueue, broker_client(settings))


def run_forever(settings: Settings, enqueue: Enqueue, parent_pid: int | None = None) -> None:
    """Sweep every ``settings.sweep_interval`` seconds while ``parent_pid`` lives.

    One sweeper per queue at a time: the lock ``<prefix>:sweeper:<queue>`` lasts a little less
    than the interval, so the workers' sweepers take turns and a dead one is replaced at the
    next tick. What it requeues is logged (warning: a lost message is worth a look).
    """
    store = JobStore.from_url(settings.store_url, settings.key_prefix)
    broker = broker_client(settings)
    interval = settings.sweep_interval
    me = f"{os.uname().nodename}:{os.getpid()}"
    while parent_pid is None or _alive(parent_pid):
        try:
            if store.take_sweep_turn(settings.queue, me, interval * 0.9):
                report = sweep(settings, store, enqueue, broker)
                if report.requeued:
                    log.warning("capfit sweeper: %s: %s", report.line(),
                                ", ".join(report.requeued))
        except redis.RedisError as err:
            log.warning("capfit sweeper: Redis unavailable (%s); next try in %g s",
                        type(err).__name__, interval)
        # Broad on purpose: one bad sweep (a broker error, a bug) must not end the sweeper.
        except Exception:
            log.exception("capfit sweeper: sweep failed")
        _sleep_watching(interval, parent_pid)


def _alive(pid: int) -> bool:
    return os.getppid() == pid  # re-parented to init (or a subreaper): the worker is gone


def _sleep_watching(seconds: float, parent_pid: int | None) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if parent_pid is not None and not _alive(parent_pid):
            return
        time.sleep(min(1.0, max(0.0, end - time.monotonic())))


def main(argv: list[str] | None, make_enqueue: Callable[[Settings], Enqueue],
         prog: str = "python -m worker.queue.sweeper") -> int:
    """The sweeper process: ``[--parent PID]``; ``make_enqueue`` builds the broker's
    :data:`~worker.jobs.submit.Enqueue` from the settings (the queue layer passes Celery's)."""
    parser = argparse.ArgumentParser(prog=prog)
    parser.add_argument("--parent", type=int, default=None,
                        help="exit when this process (the worker) is gone")
    args = parser.parse_args(argv)
    settings = load_settings()
    if settings.sweep_interval <= 0:
        return 0
    try:
        run_forever(settings, make_enqueue(settings), args.parent)
    except KeyboardInterrupt:
        pass
    return 0
