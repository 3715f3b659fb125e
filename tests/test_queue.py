"""The queue end to end: a real Redis, real ``capfit worker`` processes (Celery prefork pools),
real rigs. Jobs go in through :func:`worker.jobs.submit` (what the API and ``capfit submit``
call) and come out as asset folders that must equal ``capfit fit``'s."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from tests.queue_support import (
    CAPFIT,
    RedisServer,
    Worker,
    assert_same_asset,
    cli_fit,
    flush_db,
    output_of,
    stop_all,
    synthetic,
    wait_for,
)
from tests.support import SHARED_RIGS, shared_rig
from worker.config import Settings, load_settings
from worker.contracts.jobs import TERMINAL_STATES, JobRequest, JobState, JobStatus
from worker.files import sha256_of
from worker.issues import CapfitError
from worker.jobs.reindex import rebuild_index
from worker.jobs.store import JobStore, queue_depth
from worker.jobs.submit import Submission, cancel, submit
from worker.queue.app import enqueuer, make_celery

pytestmark = pytest.mark.slow

DB = 1
REAL_RIGS = ["Fox.glb", "ufbx_maya_kenney_character_7700_binary.fbx",
             "quaternius_AnimatedHuman.fbx", "AnimLabSimpleMale.usd", "mixamo_ybot.fbx"]


@dataclass
class Env:
    root: Path
    assets: Path
    out: Path
    profiles: Path
    base: dict[str, str]
    url: str

    def env(self, queue: str, **extra: str) -> dict[str, str]:
        return {**self.base, "CAPFIT_QUEUE": queue, **extra}

    def settings(self, queue: str, **extra: str) -> Settings:
        return load_settings(self.env(queue, **extra))

    def worker(self, name: str, queue: str, *, concurrency: int = 1, **extra: str) -> Worker:
        return Worker(self.env(queue, **extra), name, self.root / "logs" / f"{name}.log",
                      concurrency)


class Client:
    """Submits like the API does and reads the store."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.store = JobStore.from_url(settings.store_url)
        self.enqueue = enqueuer(make_celery(settings), settings)

    def submit(self, path: Path, **fields: object) -> Submission:
        request = JobRequest.model_validate({"input": str(path), **fields})
        return submit(request, self.settings, self.store, self.enqueue, source="cli")

    def get(self, job_id: str) -> JobStatus:
        status = self.store.get(job_id)
        assert status is not None
        return status

    def wait(self, job_id: str, timeout: float = 90.0) -> JobStatus:
        return wait_for(lambda: (s := self.get(job_id)).state in TERMINAL_STATES and s,
                        timeout, what=f"job {job_id}")


@pytest.fixture(scope="module")
def qenv(tmp_path_factory: pytest.TempPathFactory, redis_base_url: str) -> Iterator[Env]:
    root = tmp_path_factory.mktemp("queue")
    assets, out, profiles = root / "assets", root / "out", root / "profiles"
    for folder in (assets, out, profiles):
        folder.mkdir()
    with pytest.MonkeyPatch.context() as mp:
        url = f"{redis_base_url}/{DB}"
        flush_db(url)
        # The test process computes content keys too: it must see the workers' profile dirs.
        mp.setenv("CAPFIT_PROFILE_DIRS", str(profiles))
        base = {**os.environ, "CAPFIT_BROKER_URL": url, "CAPFIT_OUTPUT_ROOT": str(out),
                "CAPFIT_ASSET_ROOTS": f"{assets}:{SHARED_RIGS}",
                "CAPFIT_PROFILE_DIRS": str(profiles)}
        base.pop("CAPFIT_RESULT_BACKEND", None)
        base.pop("CAPFIT_API_URL", None)
        yield Env(root, assets, out, profiles, base, url)


@pytest.fixture(scope="module")
def pair(qenv: Env) -> Iterator[list[Worker]]:
    workers = [qenv.worker(f"pair{i}", "q-pair").start() for i in (1, 2)]
    try:
        yield [w.wait_ready() for w in workers]
    finally:
        stop_all(workers)


@pytest.fixture(scope="module")
def solo(qenv: Env) -> Iterator[Worker]:
    worker = qenv.worker("solo", "q-solo").start()
    try:
        yield worker.wait_ready()
    finally:
        worker.stop()


def _slow_rig(qenv: Env) -> Path:
    # 6000 frames: reading and writing the animation take ~0.5 s each, long enough to kill
    # the pool process reliably in the middle of the write.
    return synthetic(qenv.assets, "slow_walker", ".usdc", frames=6000, sides=16)


# --------------------------------------------------------------------------------------------


def test_batch_of_20_on_two_workers_matches_capfit_fit(qenv: Env, pair: list[Worker]) -> None:
    client = Client(qenv.settings("q-pair"))
    inputs: list[tuple[Path, dict[str, object], list[str]]] = []
    variants: list[dict[str, Any]] = [
        {"prefix": "mixamorig:"}, {"prefix": ""}, {"prefix": "Model:"},
        {"scale": 0.8}, {"scale": 1.25, "sides": 12}, {"meters_per_unit": 0.01},
        {"blend": 0.25}, {"blend": 0.5, "prefix": ""}, {"ring_factor": 2},
        {"bind_differs_from_rest": True}, {"sides": 8, "frames": 5}, {"frames": 90},
        {"scale": 0.6, "prefix": ""}, {"meters_per_unit": 0.01, "prefix": "Model:"},
        {"ring_factor": 3, "blend": 0.1},
    ]
    for i, kw in enumerate(variants):
        path = synthetic(qenv.assets, f"synth_{i:02d}", frames=int(kw.pop("frames", 20)), **kw)
        options = {"bake": True} if i % 5 == 0 else {}
        inputs.append((path, {"options": options} if options else {},
                       ["--bake"] if options else []))
    real = [SHARED_RIGS / name for name in REAL_RIGS if (SHARED_RIGS / name).is_file()]
    inputs += [(path, {}, []) for path in real]
    for i in range(len(variants), 20 - len(real)):  # without ../shared: synthetic only
        inputs.append((synthetic(qenv.assets, f"synth_{i:02d}", frames=10, scale=0.5 + i / 50),
                       {}, []))
    assert len(inputs) == 20

    submitted = [client.submit(path, **fields) for path, fields, _ in inputs]
    assert all(s.created for s in submitted)
    references = [cli_fit(path, qenv.root / "reference", *args) for path, _, args in inputs]
    finals = [client.wait(s.status.id) for s in submitted]

    for (path, _, _), final, reference in zip(inputs, finals, references, strict=True):
        assert final.state is JobState.SUCCEEDED, (path.name, final.issues)
        assert final.attempts == 1 and final.retries == 0 and not final.reused
        assert final.output is not None
        folder = Path(output_of(final).folder)
        assert folder == final.output_dir(qenv.out)
        assert Path(output_of(final).root_layer).is_file()
        assert_same_asset(folder, reference)
        on_disk = JobStatus.model_validate_json(Path(output_of(final).record).read_bytes())
        assert on_disk.model_dump(exclude={"updated_at"}) == final.model_dump(
            exclude={"updated_at"})
    hosts = {f.worker_host for f in finals}
    assert len(hosts) == 2, f"both workers should have taken jobs, got {hosts}"

    # The same check-in again is the same job (no new job, no refit).
    again = client.submit(inputs[0][0], **inputs[0][1])
    assert not again.created and again.status.id == finals[0].id

    # With the index lost, a new job finds the finished folder and reuses it without refitting.
    report = Path(output_of(finals[1]).report)
    mtime = report.stat().st_mtime_ns
    client.store.client.delete(client.store.redis_key("ref", finals[1].ref))
    fresh = client.submit(inputs[1][0], **inputs[1][1])
    assert fresh.created and fresh.status.id != finals[1].id
    reused = client.wait(fresh.status.id)
    assert reused.state is JobState.SUCCEEDED and reused.reused
    assert reused.issues[0].code == "JOB_RESULT_REUSED"
    assert report.stat().st_mtime_ns == mtime
    assert reused.output == output_of(finals[1]).model_copy(update={"record": output_of(reused).record})


def test_sigkill_of_the_pool_process_mid_job_is_redelivered(qenv: Env, solo: Worker) -> None:
    client = Client(qenv.settings("q-solo"))
    source = _slow_rig(qenv)
    job = client.submit(source).status

    def writing() -> JobStatus | None:
        s = client.get(job.id)
        assert s.state not in TERMINAL_STATES, ("ended before the kill", s.issues)
        return s if s.state is JobState.RUNNING and s.progress.stage == "write" else None

    running = wait_for(writing, 60, interval=0.01, what="the job to reach the write stage")
    victim = running.worker_pid
    assert victim in solo.pool_pids()
    os.kill(victim, signal.SIGKILL)
    asset_dir = job.output_dir(qenv.out).parent
    final = client.wait(job.id, 120)

    assert final.state is JobState.SUCCEEDED, final.issues
    assert final.attempts == 2 and final.retries == 0
    assert final.worker_pid != victim and solo.alive()
    reference = cli_fit(source, qenv.root / "reference")
    assert_same_asset(Path(output_of(final).folder), reference)
    # Exactly one result: one job for the asset, one folder, one record, no torn temp folder.
    listed, total = client.store.list_jobs(asset=job.asset)
    assert total == 1 and listed[0].id == job.id
    assert sorted(p.name for p in asset_dir.iterdir()) == [
        job.key[:16], f"{job.key[:16]}.{job.id}.job.json"]
    assert json.loads(Path(output_of(final).record).read_text())["state"] == "succeeded"


def test_corrupt_file_fails_with_its_code_and_the_worker_goes_on(qenv: Env, solo: Worker
                                                                  ) -> None:
    client = Client(qenv.settings("q-solo"))
    real = shared_rig("ufbx_maya_kenney_character_7700_binary.fbx").read_bytes()
    corrupt = qenv.assets / "corrupt_kenney.fbx"
    corrupt.write_bytes(real[: len(real) // 2])
    bad = client.wait(client.submit(corrupt).status.id)
    good = client.wait(client.submit(synthetic(qenv.assets, "after_corrupt")).status.id)

    assert bad.state is JobState.FAILED
    assert [i.code for i in bad.issues] == ["IMPORT_TRUNCATED"]
    assert bad.issues[0].file == str(corrupt)
    assert bad.attempts == 1 and bad.retries == 0 and bad.output is None
    assert good.state is JobState.SUCCEEDED and good.worker_host == bad.worker_host
    time.sleep(1.0)
    assert client.get(bad.id).attempts == 1, "bad input must not be retried"


def test_loader_child_crash_is_a_coded_failure(qenv: Env, solo: Worker) -> None:
    """SIGKILL the forked loader process (the ufbx sandbox) while it reads an FBX: the job
    fails with IMPORT_LOADER_CRASHED at once; the pool process survives and goes on. A kill
    that finds only the child the worker keeps in reserve (forked, waiting for the next load)
    costs nothing: that job loads in a fresh fork and succeeds."""
    client = Client(qenv.settings("q-solo"))
    crashed: list[JobStatus] = []
    spared = 0
    for k in range(1, 13):  # the load takes ~0.1 s: try a few (different) inputs
        # Different bytes each time: the worker keeps rigs it loaded by content.
        source = qenv.assets / f"crash_{k}.fbx"
        source.write_bytes(shared_rig("AnimLabSimpleMale.fbx").read_bytes() + b"\0" * k)
        (pool,) = solo.pool_pids()
        job = client.submit(source).status
        deadline = time.monotonic() + 20
        killed = False
        # Kill every loader child for as long as the job runs: a kill before the load begins
        # finds only the reserve (the load then forks afresh, and that child is killed too).
        # Loads take ~70 ms since issue 14, so one kill at the first `running` mostly missed.
        while time.monotonic() < deadline:
            state = client.get(job.id).state
            if state in TERMINAL_STATES:
                break
            if state is JobState.RUNNING:
                for child in _children(pool):
                    try:
                        os.kill(child, signal.SIGKILL)
                    except ProcessLookupError:  # it ended between the listing and the kill
                        continue
                    killed = True
        final = client.wait(job.id)
        assert solo.pool_pids() == [pool], "the pool process itself must survive"
        if killed and final.state is JobState.FAILED:
            crashed.append(final)
            break
        assert final.state is JobState.SUCCEEDED, final.issues
        spared += killed
    assert crashed, f"could not catch the loader process in 12 tries ({spared} spared)"
    final = crashed[0]
    assert final.state is JobState.FAILED and final.attempts == 1
    assert [i.code for i in final.issues] == ["IMPORT_LOADER_CRASHED"]
    after = client.wait(client.submit(synthetic(qenv.assets, "after_crash")).status.id)
    assert after.state is JobState.SUCCEEDED


def _children(pid: int) -> list[int]:
    """The pool process's forked loader children (not its reused USD loader, a separate
    interpreter that waits for the next USD job; not children already gone)."""
    from tests.queue_support import children_of, runs_module

    try:
        found = children_of(pid)
    except OSError:
        return []
    return [c for c in found if _alive(c) and not runs_module(c, "worker.exchange.sandbox")]


def _alive(pid: int) -> bool:
    """Running, not a zombie the pool process has yet to reap."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_cancel_a_queued_job(qenv: Env, solo: Worker) -> None:
    client = Client(qenv.settings("q-solo"))
    busy = client.submit(_slow_rig(qenv), options={"max_influences": 3}).status
    waiting = client.submit(synthetic(qenv.assets, "to_cancel")).status
    wait_for(lambda: client.get(busy.id).state is JobState.RUNNING, 60, what="busy job")
    cancelled = cancel(waiting.id, client.settings, client.store)
    assert cancelled.state is JobState.CANCELLED
    with pytest.raises(CapfitError) as err:
        cancel(busy.id, client.settings, client.store)
    assert err.value.code == "JOB_NOT_CANCELLABLE"
    assert client.wait(busy.id, 120).state is JobState.SUCCEEDED
    after = client.wait(client.submit(synthetic(qenv.assets, "after_cancel")).status.id)
    assert after.state is JobState.SUCCEEDED
    final = client.get(waiting.id)
    assert final.state is JobState.CANCELLED and final.attempts == 0 and final.output is None
    assert not waiting.output_dir(qenv.out).exists()
    # A cancelled check-in does not block the same check-in later.
    assert client.submit(synthetic(qenv.assets, "to_cancel")).created


def test_workers_pick_up_new_and_changed_profiles_without_restart(qenv: Env, solo: Worker
                                                                   ) -> None:
    from worker.profiles.library import SHIPPED_PROFILE_DIR

    client = Client(qenv.settings("q-solo"))
    source = synthetic(qenv.assets, "studio_rig")
    profile = qenv.profiles / "studio_custom.csv"
    shutil.copyfile(SHIPPED_PROFILE_DIR / "mixamo.csv", profile)  # added after the start
    first = client.wait(client.submit(source, profile="studio_custom").status.id)
    assert first.state is JobState.SUCCEEDED, first.issues
    report = json.loads(Path(output_of(first).report).read_text())
    assert report["profile"]["name"] == "studio_custom"

    lines = profile.read_text().splitlines()
    kept = [line for line in lines if not line.startswith(("LeftHand,", "RightHand,"))]
    assert len(kept) == len(lines) - 2, "the shipped mixamo profile changed: update the test"
    profile.write_text("\n".join(kept) + "\n")
    second = client.submit(source, profile="studio_custom")
    assert second.created and second.status.key != first.key  # the profile is in the key
    changed = client.wait(second.status.id)
    assert changed.state is JobState.SUCCEEDED, changed.issues
    parts = {c["part"] for c in json.loads(Path(output_of(changed).report).read_text())["colliders"]}
    assert parts and not parts & {"LeftHand", "RightHand"}
    assert len(json.loads(Path(output_of(first).report).read_text())["colliders"]) == \
        len(parts) + 2
    profile.unlink()


def test_storage_failures_retry_with_backoff_then_give_up(qenv: Env) -> None:
    """A worker whose output storage is broken (its output root is a file): the job goes back to
    queued with the error noted, and succeeds once the storage is back; if it never comes
    back, the job fails with the storage code after CAPFIT_MAX_RETRIES retries."""
    broken, healthy = qenv.root / "broken_storage", qenv.root / "healthy_storage"
    broken.write_text("not a folder")
    healthy.mkdir()
    mount = qenv.root / "flaky_mount"
    mount.symlink_to(broken)

    def remount(target: Path) -> None:  # atomically, like a storage failover
        tmp = qenv.root / "flaky_mount.new"
        tmp.symlink_to(target)
        os.replace(tmp, mount)

    worker = qenv.worker("flaky", "q-flaky", CAPFIT_OUTPUT_ROOT=str(mount / "out"),
                         CAPFIT_MAX_RETRIES="2").start()
    try:
        worker.wait_ready()
        client = Client(qenv.settings("q-flaky"))
        job = client.submit(synthetic(qenv.assets, "flaky_one")).status
        noted = wait_for(lambda: (s := client.get(job.id)).last_error is not None and s, 60,
                         what="the first storage failure")
        assert noted.last_error.code == "USD_WRITE_FAILED"
        assert noted.state is JobState.QUEUED and noted.progress.stage == "retry"
        remount(healthy)
        final = client.wait(job.id, 60)
        assert final.state is JobState.SUCCEEDED and final.retries >= 1, final.issues
        assert Path(output_of(final).root_layer).is_relative_to(healthy / "out")  # resolved

        remount(broken)
        doomed = client.wait(client.submit(synthetic(qenv.assets, "flaky_two")).status.id, 90)
        assert doomed.state is JobState.FAILED and doomed.retries == 2
        assert doomed.attempts == 3
        # The disk took no record either: the failure is in Redis, with that noted too.
        assert [i.code for i in doomed.issues] == ["USD_WRITE_FAILED", "JOB_STORAGE"]
    finally:
        worker.stop()


def test_soft_time_limit_fails_the_job_with_job_timeout(qenv: Env) -> None:
    # The soft limit leaves room for the quick job on a busy machine (2.5 s seen with every
    # core taken); the slow one is 30,000 baked frames (about 15 s, 3x that limit, on an idle
    # machine: 12,000 frames took 4.9 s once fitting got faster, and sometimes finished).
    # The loader gets its own generous budget: left to its default (80 % of the soft limit)
    # a busy machine's read of the long rig could end as IMPORT_LOADER_TIMEOUT instead.
    worker = qenv.worker("limited", "q-limited", CAPFIT_JOB_SOFT_LIMIT="5",
                         CAPFIT_JOB_HARD_LIMIT="60", CAPFIT_MAX_TASKS_PER_CHILD="1",
                         CAPFIT_LOAD_SECONDS="40").start()
    try:
        worker.wait_ready()
        client = Client(qenv.settings("q-limited"))
        longest = synthetic(qenv.assets, "slower_walker", ".usdc", frames=30000, sides=16)
        slow = client.wait(client.submit(longest, options={"bake": True}).status.id, 120)
        assert slow.state is JobState.FAILED
        assert [i.code for i in slow.issues] == ["JOB_TIMEOUT"] and slow.attempts == 1
        assert not list(slow.output_dir(qenv.out).parent.glob(".*tmp-*")), "temp folder left"
        quick = client.wait(client.submit(synthetic(qenv.assets, "quick_one")).status.id)
        assert quick.state is JobState.SUCCEEDED
        # CAPFIT_MAX_TASKS_PER_CHILD=1: every job gets a fresh pool process.
        assert quick.worker_pid != slow.worker_pid
    finally:
        worker.stop()


def test_redis_restart_and_index_rebuild_lose_nothing_accepted(qenv: Env) -> None:
    """Accepted jobs survive a Redis restart (AOF); with Redis wiped, the index is rebuilt from
    the records on disk and unfinished jobs run again under their ids."""
    server = RedisServer(qenv.root / "aof-redis").start()
    try:
        env = {"CAPFIT_BROKER_URL": f"{server.url}/0", "CAPFIT_OUTPUT_ROOT":
               str(qenv.root / "aof-out")}
        settings = qenv.settings("q-aof", **env)
        client = Client(settings)
        first = [client.submit(synthetic(qenv.assets, f"aof_{i}")).status for i in range(3)]

        server.stop()
        server.start()  # same folder, same port: the AOF is replayed
        client = Client(settings)
        assert [client.get(j.id).state for j in first] == [JobState.QUEUED] * 3
        assert queue_depth(client.store.client, "q-aof") == 3

        # env: CAPFIT_* settings only, never a "concurrency" key.
        worker = qenv.worker("aof", "q-aof", **env).start().wait_ready()  # type: ignore[arg-type]
        done = [client.wait(j.id) for j in first]
        worker.stop()
        assert all(d.state is JobState.SUCCEEDED for d in done)

        late = [client.submit(synthetic(qenv.assets, f"aof_late_{i}")).status for i in range(2)]
        client.store.client.flushall()  # records and messages gone
        assert client.store.get(late[0].id) is None
        report = rebuild_index(settings, client.store, client.enqueue)
        assert (report.restored, report.requeued, report.errors) == (5, 2, [])
        for d in done:
            restored = client.get(d.id)
            assert restored.state is JobState.SUCCEEDED and restored.output == d.output
        _, total = client.store.list_jobs(state=JobState.SUCCEEDED)
        assert total == 3
        worker = qenv.worker("aof2", "q-aof", **env).start().wait_ready()  # type: ignore[arg-type]
        try:
            again = [client.wait(j.id) for j in late]
        finally:
            worker.stop()
        assert all(a.state is JobState.SUCCEEDED and a.id == j.id for a, j in
                   zip(again, late, strict=True))
        # Dedup works again after the rebuild.
        assert not client.submit(synthetic(qenv.assets, "aof_0")).created

        # A folder fitted elsewhere (report, no record) gets a synthesized record.
        elsewhere = cli_fit(synthetic(qenv.assets, "fitted_elsewhere"),
                            qenv.root / "aof-out" / "fitted_elsewhere")
        reindex = subprocess.run([CAPFIT, "reindex"], env=qenv.env("q-aof", **env),
                                 capture_output=True, text=True, timeout=60)
        assert reindex.returncode == 0, reindex.stderr
        assert "synthesized 1," in reindex.stdout and "errors 0" in reindex.stdout
        found, _ = client.store.list_jobs(asset="fitted_elsewhere")
        assert found[0].output is not None and found[0].output.folder == str(elsewhere)
    finally:
        server.stop()


def test_watch_submits_each_file_once_when_complete(qenv: Env) -> None:
    """``capfit watch`` (straight to the broker; no worker on its queue: the jobs stay queued)."""
    drop = qenv.root / "drop"
    drop.mkdir()
    env = qenv.env("q-watch", CAPFIT_ASSET_ROOTS=f"{qenv.assets}:{drop}")
    client = Client(load_settings(env))
    source = synthetic(qenv.assets, "dropped").read_bytes()
    log = (qenv.root / "logs" / "watch.log").open("ab")

    def start() -> subprocess.Popen[bytes]:
        return subprocess.Popen([CAPFIT, "watch", str(drop), "--broker", "--settle", "1.0",
                                 "--interval", "0.2"], env=env, stdout=log, stderr=log)

    def jobs_for(asset: str) -> list[JobStatus]:
        return client.store.list_jobs(asset=asset)[0]

    watcher = start()
    try:
        # 1. written slowly in pieces, with pauses shorter than the settle time
        target = drop / "dropped.usda"
        with target.open("wb") as handle:
            for i in range(0, len(source), len(source) // 5 + 1):
                handle.write(source[i:i + len(source) // 5 + 1])
                handle.flush()
                time.sleep(0.5)
            # 2. still open for writing, unchanged for longer than the settle time
            time.sleep(1.6)
            assert jobs_for("dropped") == [], "submitted while still open for writing"
        found = wait_for(lambda: jobs_for("dropped"), 20, what="the watcher's submission")
        assert len(found) == 1
        assert found[0].input_sha256 == sha256_of(target)
        # 3. copied under a temporary name, then renamed into place
        part = drop / "second.usda.part"
        part.write_bytes(synthetic(qenv.assets, "second_drop").read_bytes())
        part.rename(drop / "second.usda")
        wait_for(lambda: jobs_for("second"), 20, what="the renamed file")
        watcher.terminate()
        watcher.wait(10)

        # 4. a restart (and a touched, unchanged file) submits nothing again
        os.utime(target)
        watcher = start()
        time.sleep(3.0)
        assert len(jobs_for("dropped")) == 1 and len(jobs_for("second")) == 1
        state = json.loads((drop / ".capfit-watch.json").read_text())
        assert {k: v["state"] for k, v in state["files"].items()} == {
            "dropped.usda": "submitted", "second.usda": "submitted"}
        # 5. new content under the same name is a new check-in
        target.write_bytes(synthetic(qenv.assets, "dropped_v2", prefix="").read_bytes())
        wait_for(lambda: len(jobs_for("dropped")) == 2, 20, what="the rewritten file")
    finally:
        watcher.terminate()
        watcher.wait(10)
        log.close()
