"""Leases and the sweeper: no accepted job is left unfinished when its message vanishes.

Unit part: a real Redis, the store and :func:`worker.jobs.sweeper.sweep` called directly. End to end:
real ``capfit worker`` processes whose sweeper runs beside them, a Redis restarted mid-job
(the case that used to strand jobs in ``running``) and a whole worker killed mid-job.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest

from tests.queue_support import (
    RedisServer,
    Worker,
    assert_same_asset,
    cli_fit,
    flush_db,
    output_of,
    synthetic,
    wait_for,
)
from worker.config import Settings, load_settings
from worker.contracts.jobs import TERMINAL_STATES, JobRequest, JobState, JobStatus
from worker.jobs import sweeper
from worker.jobs.lease import Heartbeat, Lease, LeaseLost, _process_start
from worker.jobs.runner import ProgressWriter, RunContext, run_job
from worker.jobs.store import JobStore
from worker.jobs.submit import Enqueue, new_job_id, submit
from worker.queue.app import enqueuer, make_celery

DB = 4


@pytest.fixture()
def store(tmp_path: Path, redis_base_url: str) -> Iterator[tuple[Settings, JobStore]]:
    url = f"{redis_base_url}/{DB}"
    flush_db(url)
    settings = load_settings({"CAPFIT_BROKER_URL": url, "CAPFIT_OUTPUT_ROOT":
                              str(tmp_path / "out"), "CAPFIT_LEASE_SECONDS": "2",
                              "CAPFIT_QUEUE": "q-sweep"})
    yield settings, JobStore.from_url(settings.store_url)
    flush_db(url)


def _record(settings: Settings, state: JobState, age_s: float, name: str,
            queue: str | None = None) -> JobStatus:
    stamp = (datetime.now(UTC) - timedelta(seconds=age_s)).isoformat()
    path = f"/nowhere/{name}.usda"
    return JobStatus(id=new_job_id(), state=state, asset=name, key=name * 8, input=path,
                     input_sha256="0" * 64, request=JobRequest(input=path),
                     queue=settings.queue if queue is None else queue, created_at=stamp,
                     updated_at=stamp)


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


# --------------------------------------------------------------------------------------------
# Leases
# --------------------------------------------------------------------------------------------


def test_a_lease_has_one_holder_and_knows_a_dead_local_one(store: tuple[Settings, JobStore]
                                                            ) -> None:
    _, s = store
    mine = Lease.mine("me")
    other_machine = Lease(host="elsewhere", pid=os.getpid(), started="1")
    assert s.take_lease("j1", mine, 5) is None
    holder = s.take_lease("j1", other_machine, 5)
    assert holder is not None and holder.token == mine.token
    assert s.renew_lease("j1", mine, 5) and not s.renew_lease("j1", other_machine, 5)

    # A holder on another machine is never taken for dead; one of this machine whose process
    # has exited is, and so is an earlier delivery in this very process.
    assert not other_machine.stale()
    assert Lease(host=mine.host, pid=_dead_pid(), started="123").stale()
    assert Lease.mine().stale()
    reused_pid = Lease(host=mine.host, pid=os.getppid(), started="1")  # pid alive, other start
    assert reused_pid.stale()
    alive = Lease.mine()
    alive = Lease(host=alive.host, pid=os.getppid(), started=_process_start(os.getppid()))
    assert not alive.stale()

    # Taking over from a holder succeeds only while that holder still has it.
    assert s.take_lease("j1", other_machine, 5, replacing=mine) is None
    assert s.take_lease("j1", Lease.mine(), 5, replacing=mine) is not None
    s.drop_lease("j1", mine)  # not the holder: no effect
    assert s.leased(["j1"]) == [True]
    s.drop_lease("j1", other_machine)
    assert s.leased(["j1"]) == [False]

    # A lease that lapsed while Redis was away is taken back by its holder's next renewal.
    assert s.take_lease("j2", mine, 0.2) is None
    time.sleep(0.4)
    assert s.leased(["j2"]) == [False] and s.renew_lease("j2", mine, 5)
    assert s.leased(["j2"]) == [True]


def test_heartbeat_renews_and_notices_a_takeover(store: tuple[Settings, JobStore]) -> None:
    _, s = store
    lease = Lease.mine()
    assert s.take_lease("hb", lease, 1.0) is None
    with Heartbeat(s, "hb", lease, 1.0) as beat:
        time.sleep(1.6)  # longer than the lease: only renewals keep it
        assert s.leased(["hb"]) == [True]
        beat.check()
        s.client.set(s.lease_key("hb"), Lease(host="x", pid=1, started="1").value(), px=5000)
        with pytest.raises(LeaseLost):
            wait_for(lambda: beat.check(), 3, what="the heartbeat to notice")
    assert s.leased(["hb"]) == [True]  # someone else's lease is not dropped on exit


def test_a_delivery_stands_down_while_a_live_holder_runs_the_job(
        store: tuple[Settings, JobStore]) -> None:
    settings, s = store
    job = _record(settings, JobState.QUEUED, 0, "held")
    s.put(job)
    elsewhere = Lease(host="elsewhere", pid=1, started="1")
    assert s.take_lease(job.id, elsewhere, 30) is None
    ctx = RunContext(settings=settings, store=s)
    result = run_job(job.id, job.model_dump(mode="json"), ctx)
    assert result.state is JobState.QUEUED and result.attempts == 0
    assert s.get(job.id) == result


def test_a_delivery_takes_over_from_a_dead_local_holder(store: tuple[Settings, JobStore],
                                                        tmp_path: Path) -> None:
    settings, s = store
    source = synthetic(tmp_path, "takeover")
    request = JobRequest(input=str(source))
    enqueued: list[JobStatus] = []
    job = submit(request, settings, s, enqueued.append, confine=False).status
    dead = Lease(host=Lease.mine().host, pid=_dead_pid(), started="42")
    assert s.take_lease(job.id, dead, 30) is None
    final = run_job(job.id, enqueued[0].model_dump(mode="json"),
                         RunContext(settings=settings, store=s))
    assert final.state is JobState.SUCCEEDED, final.issues
    assert s.leased([job.id]) == [False]  # dropped when the delivery ended


def test_the_hard_time_limit_fails_the_job_with_job_timeout(
        store: tuple[Settings, JobStore], monkeypatch: pytest.MonkeyPatch) -> None:
    """When Celery's hard limit kills the pool process, the worker's main process runs the
    task's ``on_failure`` with ``TimeLimitExceeded``: the job must end ``failed`` with
    ``JOB_TIMEOUT`` instead of staying ``running`` (Celery calls the handler; here we do)."""
    from celery.exceptions import TimeLimitExceeded

    from worker.queue.tasks import CheckinTask

    settings, s = store
    for name, value in (("CAPFIT_BROKER_URL", settings.broker_url), ("CAPFIT_OUTPUT_ROOT",
                        str(settings.output_root)), ("CAPFIT_JOB_SOFT_LIMIT", "5"),
                        ("CAPFIT_JOB_HARD_LIMIT", "7")):
        monkeypatch.setenv(name, value)
    monkeypatch.delenv("CAPFIT_RESULT_BACKEND", raising=False)
    job = _record(settings, JobState.RUNNING, 8, "hard_limited")
    s.put(job)
    CheckinTask().on_failure(TimeLimitExceeded(7.0), job.id, [job.id, job.model_dump(
        mode="json")], {}, None)
    final = s.get(job.id)
    assert final is not None and final.state is JobState.FAILED
    assert [i.code for i in final.issues] == ["JOB_TIMEOUT"]
    assert "7" in final.issues[0].message
    record = json.loads(final.record_path(settings.output_root).read_text())
    assert record["state"] == "failed"
    # A job that had already ended is left alone (a late or repeated report).
    CheckinTask().on_failure(TimeLimitExceeded(7.0), job.id, [job.id, job.model_dump(
        mode="json")], {}, None)
    assert s.get(job.id) == final


class _SoftLimit(Exception):
    """Stands in for Celery's SoftTimeLimitExceeded, which also derives from Exception."""


@pytest.mark.parametrize("where", ["qa", "previews", "progress"])
def test_the_soft_time_limit_is_not_swallowed_by_a_step_that_survives_its_own_errors(
        where: str, store: tuple[Settings, JobStore], tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The soft limit strikes wherever the job is. QA and previews turn their own failures
    into issues and the progress writer shrugs off Redis errors: none of them may turn the
    limit into a finished job (seen under load: a 1.5 s job succeeding after 3.7 s). The
    progress goes to Redis from a thread of its own; the limit, a signal, strikes the job's
    thread, so it is tried where that thread hands a stage over."""
    import worker.pipeline.preview
    from worker.pipeline import fit

    settings, s = store

    def strike(*_: object, **__: object) -> None:
        raise _SoftLimit

    if where == "qa":
        monkeypatch.setattr(fit, "run_qa", strike)
    elif where == "previews":
        monkeypatch.setattr(worker.pipeline.preview, "write_previews", strike)
    else:
        handover = ProgressWriter.set

        def set_unless_writing(writer: ProgressWriter, stage: str, fraction: float
                               ) -> None:
            if stage == "write":
                strike()
            handover(writer, stage, fraction)

        monkeypatch.setattr(ProgressWriter, "set", set_unless_writing)
    enqueued: list[JobStatus] = []
    job = submit(JobRequest(input=str(synthetic(tmp_path, f"soft_{where}"))), settings, s,
                      enqueued.append, confine=False).status
    final = run_job(job.id, enqueued[0].model_dump(mode="json"),
                         RunContext(settings=settings, store=s, timeout_errors=(_SoftLimit,)))
    assert final.state is JobState.FAILED, final.issues
    assert [i.code for i in final.issues] == ["JOB_TIMEOUT"]
    asset = job.output_dir(settings.output_root).parent
    assert not asset.exists() or not [p for p in asset.iterdir() if p.is_dir()], \
        "an asset folder (or a temp folder) was left"


# --------------------------------------------------------------------------------------------
# The sweep
# --------------------------------------------------------------------------------------------


def _kombu_message(job_id: str, eta: str | None = None) -> str:
    return json.dumps({"body": "", "headers": {"id": job_id, "task": "capfit.process_checkin",
                                               "eta": eta},
                       "properties": {"delivery_tag": job_id}})


def _deliver(s: JobStore, tag: str, job_id: str, age_s: float, eta: str | None = None) -> None:
    """What kombu's Redis QoS writes when a worker takes a message (one transaction)."""
    pipe = s.client.pipeline()
    pipe.hset(sweeper.UNACKED_KEY, tag, json.dumps(
        [json.loads(_kombu_message(job_id, eta)), "", "q"]))
    pipe.zadd(sweeper.UNACKED_INDEX_KEY, {tag: time.time() - age_s})
    pipe.execute()


def test_sweep_requeues_exactly_the_orphans(store: tuple[Settings, JobStore]) -> None:
    settings, s = store
    orphan_running = _record(settings, JobState.RUNNING, 10, "orphan_running")
    leased_running = _record(settings, JobState.RUNNING, 10, "leased_running")
    fresh_running = _record(settings, JobState.RUNNING, 0, "fresh_running")
    orphan_queued = _record(settings, JobState.QUEUED, 10, "orphan_queued")
    listed_queued = _record(settings, JobState.QUEUED, 10, "listed_queued")
    reserved_queued = _record(settings, JobState.QUEUED, 10, "reserved_queued")
    # Delivered 10 s ago and never started: the worker lost its broker connection and
    # dropped it (kombu would hand it out again only after the visibility timeout).
    dropped_queued = _record(settings, JobState.QUEUED, 10, "dropped_queued")
    # Delivered 10 s ago too, but a retry waiting for its eta 20 s from now.
    waiting_queued = _record(settings, JobState.QUEUED, 10, "waiting_queued")
    fresh_queued = _record(settings, JobState.QUEUED, 0, "fresh_queued")
    other_queue = _record(settings, JobState.RUNNING, 10, "other_queue", queue="q-other")
    finished = _record(settings, JobState.SUCCEEDED, 10, "finished")
    for record in (orphan_running, leased_running, fresh_running, orphan_queued, listed_queued,
                   reserved_queued, dropped_queued, waiting_queued, fresh_queued, other_queue,
                   finished):
        s.put(record)
    assert s.take_lease(leased_running.id, Lease(host="elsewhere", pid=1, started="1"),
                        30) is None
    s.client.lpush(settings.queue, _kombu_message(listed_queued.id))
    _deliver(s, "tag-1", reserved_queued.id, 0.5)
    _deliver(s, "tag-2", dropped_queued.id, 10)
    _deliver(s, "tag-3", waiting_queued.id, 10,
             eta=(datetime.now(UTC) + timedelta(seconds=20)).isoformat())

    sent: list[JobStatus] = []
    report = sweeper.sweep(settings, s, sent.append, s.client, second_look=0.05)
    assert sorted(report.requeued) == sorted([orphan_running.id, orphan_queued.id,
                                              dropped_queued.id])
    assert sorted(j.id for j in sent) == sorted(report.requeued)
    # The running orphan is queued again first, so the queued pass sees it too (as fresh).
    assert (report.running_checked, report.queued_checked) == (4, 7)
    # The dropped delivery is forgotten, so it is not handed out again an hour later.
    assert sorted(s.client.hkeys(sweeper.UNACKED_KEY)) == ["tag-1", "tag-3"]
    assert sorted(s.client.zrange(sweeper.UNACKED_INDEX_KEY, 0, -1)) == ["tag-1", "tag-3"]
    for job_id in report.requeued:
        after = s.get(job_id)
        assert after is not None and after.state is JobState.QUEUED
        assert after.last_error is not None and after.last_error.code == "JOB_REQUEUED"
    for untouched in (leased_running, fresh_running, listed_queued, reserved_queued,
                      waiting_queued, fresh_queued, other_queue, finished):
        assert s.get(untouched.id) == untouched

    # Without a readable broker only running jobs are checked.
    report = sweeper.sweep(settings, s, sent.append, None)
    assert not report.broker_checked and report.queued_checked == 0


def test_capfit_sweep_requeues_and_reports_an_outage(store: tuple[Settings, JobStore],
                                                     tmp_path: Path) -> None:
    from tests.queue_support import CAPFIT, free_port

    settings, s = store
    orphan = _record(settings, JobState.RUNNING, 10, "cli_orphan")
    s.put(orphan)
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAPFIT_")}
    env.update(CAPFIT_BROKER_URL=settings.broker_url, CAPFIT_QUEUE=settings.queue,
               CAPFIT_LEASE_SECONDS="2", CAPFIT_OUTPUT_ROOT=str(tmp_path / "out"))
    done = subprocess.run([CAPFIT, "sweep"], env=env, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines() == [
        "running checked 1, queued checked 1, requeued 1", f"requeued {orphan.id}"]
    assert s.client.llen(settings.queue) == 1  # its message, sent through Celery
    env["CAPFIT_BROKER_URL"] = f"redis://127.0.0.1:{free_port()}/0"
    down = subprocess.run([CAPFIT, "sweep"], env=env, capture_output=True, text=True,
                          timeout=60)
    assert down.returncode == 1 and down.stderr.startswith("JOB_UNAVAILABLE:"), down.stderr
    assert "Traceback" not in down.stderr


# --------------------------------------------------------------------------------------------
# End to end: real workers, their sweepers, a Redis restart, a lost worker
# --------------------------------------------------------------------------------------------


class _Area:
    def __init__(self, root: Path, url: str) -> None:
        self.root, self.url = root, url
        self.assets, self.out = root / "assets", root / "out"
        self.assets.mkdir(parents=True, exist_ok=True)
        self.out.mkdir(parents=True, exist_ok=True)

    def env(self, queue: str) -> dict[str, str]:
        base = {k: v for k, v in os.environ.items() if not k.startswith("CAPFIT_")}
        return {**base, "CAPFIT_BROKER_URL": self.url, "CAPFIT_OUTPUT_ROOT": str(self.out),
                "CAPFIT_QUEUE": queue, "CAPFIT_LEASE_SECONDS": "4",
                "CAPFIT_SWEEP_INTERVAL": "1"}

    def worker(self, name: str, queue: str) -> Worker:
        return Worker(self.env(queue), name, self.root / "logs" / f"{name}.log")

    def client(self, queue: str) -> tuple[Settings, JobStore, Enqueue]:
        settings = load_settings(self.env(queue))
        return settings, JobStore.from_url(settings.store_url), enqueuer(
            make_celery(settings), settings)

    def submit(self, queue: str, path: Path) -> JobStatus:
        settings, s, enqueue = self.client(queue)
        return submit(JobRequest(input=str(path)), settings, s, enqueue,
                           confine=False).status


def _wait_all(s: JobStore, ids: list[str], timeout: float,
              workers: Sequence[Worker] = ()) -> dict[str, JobStatus]:
    def ended() -> dict[str, JobStatus] | None:
        got = {i: s.get(i) for i in ids}
        done = {i: v for i, v in got.items() if v is not None and v.state in
                TERMINAL_STATES}
        return done if len(done) == len(ids) else None

    try:
        return wait_for(ended, timeout, interval=0.2, what="every job to end")
    except AssertionError as err:  # say where each job stood, and what the workers said last
        states = {i: (v.state.value, v.progress.stage if v.progress else None,
                      v.last_error.code if v.last_error else None)
                  for i in ids if (v := s.get(i)) is not None}
        tails = "\n".join(f"--- {w.name}\n" + "\n".join(w.text().splitlines()[-25:])
                          for w in workers)
        raise AssertionError(f"{err}: {states}\n{tails}") from None


@pytest.mark.slow
def test_redis_restart_mid_job_loses_nothing(tmp_path: Path) -> None:
    """Redis (AOF) goes away while jobs run: Celery terminates the running tasks and
    acknowledges their messages; the sweeper queues them again and every job succeeds, with
    the same output as ``capfit fit``."""
    server = RedisServer(tmp_path / "redis").start()
    area = _Area(tmp_path, f"{server.url}/0")
    workers = [area.worker(f"rs{i}", "q-rs").start() for i in (1, 2)]
    try:
        for w in workers:
            w.wait_ready()
        wait_for(lambda: all(w.sweeper_pids() for w in workers), 20, what="the sweepers")
        slow = synthetic(area.assets, "rs_slow", ".usdc", frames=6000, sides=16)
        ids = [area.submit("q-rs", slow).id] + [
            area.submit("q-rs", synthetic(area.assets, f"rs_{i}", frames=300)).id
            for i in range(5)]
        _, s, _ = area.client("q-rs")
        wait_for(lambda: (j := s.get(ids[0])) is not None and j.state is JobState.RUNNING,
                 60, interval=0.02, what="the slow job to run")
        server.stop()
        time.sleep(2)
        server.start()
        _, s, _ = area.client("q-rs")
        done = _wait_all(s, ids, 120, workers)
        assert all(w.alive() for w in workers)
    finally:
        for w in workers:
            w.stop()
        server.stop()
    assert {d.state for d in done.values()} == {JobState.SUCCEEDED}, \
        {i: (d.state, d.issues) for i, d in done.items()}
    assert_same_asset(Path(output_of(done[ids[0]]).folder), cli_fit(slow, tmp_path / "reference"))
    folders = sorted(p.name for p in (area.out / "rs_slow").iterdir())
    assert len(folders) == 2  # one asset folder and its record: nothing duplicated or torn


@pytest.mark.slow
def test_a_worker_lost_mid_job_is_finished_by_another(tmp_path: Path, redis_base_url: str) -> None:
    """The whole worker (main process, pool, sweeper) is SIGKILLed mid-job, as when its
    machine goes away: its message stays reserved for the visibility timeout (an hour), yet a
    second worker's sweeper queues the job again once the lease lapses (4 s here)."""
    url = f"{redis_base_url}/{DB + 1}"
    flush_db(url)
    area = _Area(tmp_path, url)
    source = synthetic(area.assets, "lost_slow", ".usdc", frames=6000, sides=16)
    first = area.worker("lost1", "q-lost").start().wait_ready()
    job = area.submit("q-lost", source)
    _, s, _ = area.client("q-lost")
    try:
        wait_for(lambda: (j := s.get(job.id)) is not None and j.state is JobState.RUNNING,
                 60, interval=0.02, what="the job to run")
        assert first.proc is not None
        os.killpg(first.proc.pid, signal.SIGKILL)
        first.proc.wait()
        killed_at = time.monotonic()
        assert s.get(job.id).state is JobState.RUNNING  # type: ignore[union-attr]
        second = area.worker("lost2", "q-lost").start().wait_ready()
        try:
            final = wait_for(lambda: (j := s.get(job.id)) is not None and j.state in
                             TERMINAL_STATES and j, 90, interval=0.2,
                             what="the job to end")
            recovered_s = time.monotonic() - killed_at
        finally:
            second.stop()
    finally:
        first.stop()
        flush_db(url)
    assert final.state is JobState.SUCCEEDED, final.issues
    assert final.last_error is not None and final.last_error.code == "JOB_REQUEUED"
    assert final.attempts == 2
    print(f"lost worker: job done by the second worker {recovered_s:.1f} s after the kill")
    assert recovered_s < 60
    assert_same_asset(Path(output_of(final).folder), cli_fit(source, tmp_path / "reference"))


@pytest.mark.slow
def test_queued_jobs_whose_messages_vanished_are_run(tmp_path: Path, redis_base_url: str) -> None:
    """The messages of accepted jobs are gone from the broker (the AOF's last second, a flushed
    list): the worker's sweeper finds the queued records without a message once they are
    older than the lease and queues them again; each runs once."""
    url = f"{redis_base_url}/{DB + 2}"
    flush_db(url)
    area = _Area(tmp_path, url)
    _, s, _ = area.client("q-vanish")
    ids = [area.submit("q-vanish", synthetic(area.assets, f"vanish_{i}")).id
           for i in range(3)]
    assert s.client.llen("q-vanish") == 3
    s.client.delete("q-vanish")  # every message lost; the records say queued
    worker = area.worker("vanish", "q-vanish").start().wait_ready()
    try:
        done = _wait_all(s, ids, 90)
    finally:
        worker.stop()
        flush_db(url)
    assert {d.state for d in done.values()} == {JobState.SUCCEEDED}
    for d in done.values():
        assert d.last_error is not None and d.last_error.code == "JOB_REQUEUED"
        assert d.attempts == 1  # queued again once, run once
        assert "no queue" in d.last_error.message
