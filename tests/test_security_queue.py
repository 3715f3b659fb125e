"""Issue 12, items 3 and 4: malformed task messages and the ``asset`` name, against a real
Redis and a real ``capfit worker`` (Celery prefork pool).

A message that does not validate is dead-lettered once (``capfit:dead``: raw body and reason;
``capfit_dead_letters_total``; a log line), acknowledged, never requeued, and touches no job
record. A message carrying fields this worker does not know (a newer sender) still runs. An
asset name that is not a folder name is refused, and whatever a job writes stays inside the
output root.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from tests.queue_support import Worker, flush_db, synthetic, wait_for
from worker.config import Settings, load_settings
from worker.contracts.jobs import TERMINAL_STATES, JobRequest, JobState, JobStatus
from worker.issues import CapfitError
from worker.jobs.store import JobStore, queue_depth
from worker.jobs.submit import new_job_id, submit
from worker.queue.app import TASK_NAME, enqueuer, make_celery

pytestmark = pytest.mark.slow

DB = 11
QUEUE = "q-sec"
DEAD_WAIT = 20.0
"""Seconds to wait for a dead letter (the worker handles one in well under a second)."""


@dataclass
class Env:
    root: Path
    assets: Path
    out: Path
    settings: Settings
    store: JobStore
    celery: Any
    worker: Worker

    def send(self, task_id: str, args: list[Any], kwargs: dict[str, Any] | None = None) -> None:
        self.celery.send_task(TASK_NAME, args=args, kwargs=kwargs or {}, task_id=task_id,
                              queue=QUEUE)

    def dead(self) -> list[dict[str, Any]]:
        return [json.loads(e) for e in self.store.client.lrange(self.store.dead_key, 0, -1)]

    def accept(self, path: Path, **fields: Any) -> JobStatus:
        """A job accepted (record in Redis and on disk) whose message is not sent yet."""
        request = JobRequest.model_validate({"input": str(path), **fields})
        held: list[JobStatus] = []
        return submit(request, self.settings, self.store, held.append, source="cli").status

    def wait(self, job_id: str, timeout: float = 90.0) -> JobStatus:
        def ended() -> JobStatus | None:
            s = self.store.get(job_id)
            return s if s is not None and s.state in TERMINAL_STATES else None

        return wait_for(ended, timeout, what=f"job {job_id}")


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory, redis_base_url: str) -> Iterator[Env]:
    root = tmp_path_factory.mktemp("secqueue")
    assets, out = root / "assets", root / "out"
    assets.mkdir()
    out.mkdir()
    url = f"{redis_base_url}/{DB}"
    flush_db(url)
    environ = {**os.environ, "CAPFIT_BROKER_URL": url, "CAPFIT_OUTPUT_ROOT": str(out),
               "CAPFIT_ASSET_ROOTS": str(assets), "CAPFIT_QUEUE": QUEUE,
               "CAPFIT_SWEEP_INTERVAL": "0"}
    environ.pop("CAPFIT_RESULT_BACKEND", None)
    settings = load_settings(environ)
    worker = Worker(environ, "sec", root / "logs" / "sec.log").start()
    try:
        worker.wait_ready()
        yield Env(root, assets, out, settings, JobStore.from_url(settings.store_url),
                  make_celery(settings), worker)
    finally:
        worker.stop()


def _dead_for(env: Env, task_id: str) -> list[dict[str, Any]]:
    return [d for d in env.dead() if json.loads(d["body"]).get("id") == task_id]


def test_a_malformed_copy_of_a_real_jobs_message_is_dead_lettered_and_the_job_untouched(
        env: Env) -> None:
    job = env.accept(synthetic(env.assets, "victim", frames=3, sides=6))
    doc_before = env.store.client.hget(env.store.redis_key("job", job.id), "doc")
    # The right task name and the real job's id, a record that does not validate.
    env.send(job.id, [job.id, {"id": job.id, "state": "queued", "garbage": True}])
    letters = wait_for(lambda: _dead_for(env, job.id), DEAD_WAIT, what="the dead letter")
    assert len(letters) == 1
    assert "does not validate" in letters[0]["reason"]
    assert json.loads(letters[0]["body"])["args"][1]["garbage"] is True
    # The job's record was not touched (before the fix: failed with JOB_INTERNAL).
    assert env.store.client.hget(env.store.redis_key("job", job.id), "doc") == doc_before
    assert env.store.get(job.id).state is JobState.QUEUED  # type: ignore[union-attr]
    # The real message still runs it.
    enqueuer(env.celery, env.settings)(job)
    assert env.wait(job.id).state is JobState.SUCCEEDED
    assert "dead-lettered task message" in env.worker.text()


def test_a_malformed_message_is_not_requeued_and_does_not_delay_real_jobs(env: Env) -> None:
    before = env.store.dead_letters()
    ghost = new_job_id()  # no such job: before the fix, requeued every 5 s forever
    env.send(ghost, [ghost, {"not": "a job"}])
    env.send(f"{ghost}x", [1, 2, 3])  # wrong arguments altogether
    env.send(f"{ghost}y", [], {"job_id": ghost, "job": [], "extra": 1})
    wait_for(lambda: env.store.dead_letters() >= before + 3, DEAD_WAIT, what="three dead letters")
    job = env.accept(synthetic(env.assets, "bystander", frames=3, sides=6))
    began = time.monotonic()
    enqueuer(env.celery, env.settings)(job)
    assert env.wait(job.id).state is JobState.SUCCEEDED
    waited = time.monotonic() - began
    time.sleep(6)  # longer than the old requeue pause: a looping message would come back
    assert env.store.dead_letters() == before + 3
    assert len(_dead_for(env, ghost)) == 1
    assert queue_depth(env.store.client, QUEUE) == 0
    assert env.store.get(ghost) is None  # no record was made for it
    assert waited < 30, waited

    from worker.api.metrics import render

    text = render(env.store, env.store.client, QUEUE)[0].decode()
    assert f"capfit_dead_letters_total {float(before + 3)}" in text


def test_a_message_with_fields_this_worker_does_not_know_still_runs(env: Env) -> None:
    job = env.accept(synthetic(env.assets, "from_the_future", frames=3, sides=6))
    newer = job.model_dump(mode="json")
    newer["priority_hint"] = "high"  # fields a newer API added
    newer["request"]["retention_days"] = 30
    newer["progress"]["eta_s"] = 1.5
    env.send(job.id, [job.id, newer])
    final = env.wait(job.id)
    assert final.state is JobState.SUCCEEDED, final.issues
    assert not _dead_for(env, job.id)


def test_an_asset_name_that_climbs_out_of_the_output_root_is_refused(env: Env) -> None:
    job = env.accept(synthetic(env.assets, "climber", frames=3, sides=6))
    forged = job.model_dump(mode="json")
    forged["asset"] = "../../outside/pwned"
    # Its record lost from Redis (or never made): before the fix the worker recreated it from
    # the message and wrote the asset folder to <output root>/../../outside/pwned.
    env.store.client.delete(env.store.redis_key("job", job.id))
    env.send(job.id, [job.id, forged])
    letters = wait_for(lambda: _dead_for(env, job.id), DEAD_WAIT, what="the dead letter")
    assert "asset" in letters[0]["reason"]
    assert not (env.out / "../../outside").resolve().exists()
    assert env.store.get(job.id) is None
    with pytest.raises(Exception, match="asset"):
        JobStatus.model_validate(forged)


def test_output_paths_are_confined_where_they_are_written(env: Env) -> None:
    # An asset folder that is a symlink to somewhere else: the record is not written there.
    elsewhere = env.root / "elsewhere"
    elsewhere.mkdir(exist_ok=True)
    (env.out / "linked").symlink_to(elsewhere, target_is_directory=True)
    with pytest.raises(CapfitError) as refused:
        env.accept(synthetic(env.assets, "linked", frames=3, sides=6))
    assert refused.value.code == "JOB_PATH_OUTSIDE_ROOTS"
    assert list(elsewhere.iterdir()) == []
