"""What a warm queue worker reuses between jobs, without Redis or Celery: the forked loader
child kept in reserve, the rigs kept by input content, the stage clock, the progress writer,
and the warm-up fit itself."""

from __future__ import annotations

import os
import platform
import signal
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from tests.queue_support import assert_same_asset
from tests.rigs import write_humanoid_glb
from tests.support import churn_faults
from worker.contracts.jobs import JobRequest, JobState, JobStatus
from worker.core.limits import Limits
from worker.exchange import load_rig, rig_cache, sandbox
from worker.issues import CapfitError
from worker.jobs.runner import ProgressWriter, StageClock
from worker.pipeline.fit import FitRequest, fit_asset


@pytest.fixture
def reserve() -> Iterator[None]:
    sandbox.reserve_forks(True)
    try:
        yield
    finally:
        sandbox.reserve_forks(False)
        time.sleep(0.05)
        sandbox.refill_reserve()  # reaps what the tests left


@pytest.fixture
def cache() -> Iterator[None]:
    rig_cache.enable(True)
    try:
        yield
    finally:
        rig_cache.enable(False)


@pytest.fixture
def glb(tmp_path: Path) -> Path:
    path = tmp_path / "walker.glb"
    return write_humanoid_glb(path, asset_name="walker", sides=8, frames=6)


def _crash() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def _pid() -> int:
    return os.getpid()


def _child_of(pid: int) -> bool:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1] == str(os.getpid())


# --- the forked loader child in reserve ---------------------------------------------------


def test_reserve_child_answers_and_each_load_gets_its_own(reserve: None) -> None:
    first = sandbox._reserved
    assert first is not None and _child_of(first.pid)
    assert sandbox.run_isolated(_pid) == first.pid  # the call ran in the reserved child
    assert sandbox._reserved is None  # used up: the next call forks as before...
    assert sandbox.run_isolated(_pid) != first.pid
    sandbox.refill_reserve()  # ...until the worker refills it between jobs
    second = sandbox._reserved
    assert second is not None and second.pid != first.pid
    assert sandbox.run_isolated(_pid) == second.pid
    time.sleep(0.05)
    sandbox.refill_reserve()
    assert first.pid not in sandbox._unreaped  # used children are reaped, not left as zombies
    assert not Path(f"/proc/{first.pid}").exists()


def test_reserve_child_keeps_the_outcomes_of_a_direct_fork(reserve: None) -> None:
    with pytest.raises(CapfitError) as err:
        sandbox.run_isolated(_crash, file="a.fbx")
    assert err.value.code == "IMPORT_LOADER_CRASHED" and "SIGKILL" in err.value.issue.line()
    sandbox.refill_reserve()
    began = time.monotonic()
    with pytest.raises(CapfitError) as err:
        sandbox.run_isolated(time.sleep, 30, timeout=0.5, file="b.fbx")
    assert err.value.code == "IMPORT_LOADER_TIMEOUT" and time.monotonic() - began < 5
    sandbox.refill_reserve()
    with pytest.raises(CapfitError) as err:  # the memory limit counts from the child's size
        sandbox.run_isolated(np.ones, 2**31, memory_bytes=256 * 2**20, file="c.fbx")
    assert err.value.code == "IMPORT_LIMIT_EXCEEDED"


_CHURN_IN_A_FRESH_PROCESS = """
import sys
from tests.support import churn_faults
from worker.exchange import sandbox
if sys.argv[1] == "keep":
    sandbox._keep_freed_memory()
print(churn_faults())
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's malloc only")
def test_loader_children_keep_the_memory_they_free(reserve: None) -> None:
    """A forked loader child reuses what it frees (sandbox._keep_freed_memory): the reserve
    child and a direct fork alike; a fresh process without it faults its pages in again."""
    import subprocess
    import sys

    assert sandbox.run_isolated(churn_faults) < 100  # the reserve child
    assert sandbox.run_isolated(churn_faults) < 100  # a direct fork (the reserve is used up)
    # (This process's own heap may happen to spare its children the faults; a fresh one not.)
    faults = {how: int(subprocess.run(
        [sys.executable, "-c", _CHURN_IN_A_FRESH_PROCESS, how], capture_output=True,
        text=True, check=True, cwd=Path(__file__).parent.parent).stdout)
        for how in ("keep", "defaults")}
    assert faults["keep"] < 100 < 1000 < faults["defaults"], faults


def test_a_dead_reserve_child_or_an_unpicklable_call_falls_back_to_a_fork(reserve: None
                                                                          ) -> None:
    dead = sandbox._reserved
    assert dead is not None
    os.kill(dead.pid, signal.SIGKILL)
    time.sleep(0.05)
    assert sandbox.run_isolated(_pid) not in (dead.pid, os.getpid())
    sandbox.refill_reserve()
    held = sandbox._reserved
    assert held is not None
    assert sandbox.run_isolated(lambda: os.getpid()) not in (held.pid, os.getpid())


def test_an_unused_reserve_child_exits_when_let_go(reserve: None) -> None:
    held = sandbox._reserved
    assert held is not None
    sandbox.reserve_forks(False)
    deadline = time.monotonic() + 5
    while Path(f"/proc/{held.pid}").exists() and time.monotonic() < deadline:
        sandbox.refill_reserve()
        time.sleep(0.02)
    assert not Path(f"/proc/{held.pid}").exists()


# --- rigs kept by content -----------------------------------------------------------------


def test_same_bytes_same_rig_other_bytes_a_new_load(cache: None, glb: Path, tmp_path: Path
                                                    ) -> None:
    first = load_rig(glb)
    assert load_rig(glb) is first  # no second load
    copy = tmp_path / "copy.glb"
    copy.write_bytes(glb.read_bytes())
    assert load_rig(copy) is first  # keyed by content, not by name
    assert load_rig(glb, Limits(max_vertices=10**6)) is not first  # other limits: other key
    write_humanoid_glb(glb, asset_name="walker", sides=8, frames=7)
    changed = load_rig(glb)
    assert changed is not first and changed.animations[0].frame_count == 7


def test_a_kept_rig_cannot_be_changed_in_place(cache: None, glb: Path) -> None:
    rig = load_rig(glb)
    with pytest.raises(ValueError, match="read-only"):
        rig.meshes[0].points[0, 0] = 1.0
    with pytest.raises(ValueError, match="read-only"):
        rig.animations[0].rotations[...] = 0.0


def test_the_cache_is_bounded(cache: None, tmp_path: Path) -> None:
    paths = []
    for n in range(rig_cache.MAX_ENTRIES + 2):
        path = tmp_path / f"r{n}.glb"
        write_humanoid_glb(path, asset_name="asset", sides=8, frames=3 + n)
        paths.append(path)
        load_rig(path)
    assert len(rig_cache._entries) == rig_cache.MAX_ENTRIES
    oldest = load_rig(paths[0])
    assert load_rig(paths[0]) is oldest  # was dropped, loaded again, kept again


def test_a_file_that_changes_while_it_is_read_is_not_kept(cache: None, glb: Path,
                                                          monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    real = rig_cache._identity
    calls = []

    def moving(st: os.stat_result) -> tuple[int, ...]:
        calls.append(1)
        return (*real(st), len(calls))  # a different identity at every look

    monkeypatch.setattr(rig_cache, "_identity", moving)
    first = load_rig(glb)
    assert load_rig(glb) is not first and not rig_cache._entries


def test_fits_from_kept_rigs_are_the_fits_from_fresh_loads(cache: None, glb: Path,
                                                           tmp_path: Path) -> None:
    rig_cache.enable(False)
    fresh = tmp_path / "fresh" / "walker"
    fit_asset(FitRequest(input_path=glb, output_dir=fresh))
    rig_cache.enable(True)
    for name in ("miss", "hit"):
        fit_asset(FitRequest(input_path=glb, output_dir=tmp_path / name / "walker"))
        assert_same_asset(tmp_path / name / "walker", fresh)
    assert rig_cache.hits >= 1


# --- the stage clock and the progress writer -----------------------------------------------


def test_stage_clock_adds_up() -> None:
    clock = StageClock()
    time.sleep(0.01)
    clock.mark("lease")
    time.sleep(0.02)
    clock.mark("staged")
    doc = clock.summary("j1", "succeeded")
    assert list(doc["stages"]) == ["lease", "staged"]
    assert doc["stages"]["lease"] >= 0.01 and doc["stages"]["staged"] >= 0.02
    assert doc["total_s"] >= sum(doc["stages"].values())
    assert abs(doc["received_at"] - time.time()) < 5


class _Store:
    """Records progress the way :meth:`worker.jobs.store.JobStore.update` applies a change."""

    def __init__(self, status: JobStatus, delay: float = 0.0) -> None:
        self.status, self.delay = status, delay
        self.writes: list[str] = []

    def update(self, job_id: str, change: Callable[[JobStatus], JobStatus | None]
               ) -> JobStatus:
        time.sleep(self.delay)
        new = change(self.status.model_copy(deep=True))
        if new is not None:
            self.status = new
            self.writes.append(new.progress.stage)
        return self.status


def _running() -> JobStatus:
    return JobStatus(id="j1", state=JobState.RUNNING, asset="a", key="k" * 16, input="/x",
                     input_sha256="0", request=JobRequest(input="/x"), created_at="t",
                     updated_at="t")


def _writer(store: _Store) -> ProgressWriter:
    return ProgressWriter(store, "j1")  # type: ignore[arg-type]  # the store's one method


def test_progress_writer_writes_the_latest_stage_without_blocking() -> None:
    store = _Store(_running(), delay=1.0)
    with _writer(store) as writer:
        began = time.perf_counter()
        for stage in ("import", "profile", "fit", "qa"):
            writer.set(stage, 0.5)
        # The caller never waits for the store: a blocking write would take a whole second
        # (a wide margin, so a loaded machine's scheduling cannot fail it).
        assert time.perf_counter() - began < 0.5
        deadline = time.monotonic() + 5
        while store.status.progress.stage != "qa" and time.monotonic() < deadline:
            time.sleep(0.01)
    assert store.writes[-1] == "qa" and len(store.writes) < 4  # coalesced, latest last


def test_progress_writer_never_overwrites_an_ended_job() -> None:
    store = _Store(_running())
    writer = _writer(store)
    with writer:
        writer.set("write", 0.6)
        time.sleep(0.1)
        store.status.state = JobState.SUCCEEDED
        writer.set("preview", 0.9)
        time.sleep(0.1)
    writer.set("late", 1.0)  # after close: dropped
    time.sleep(0.05)
    assert store.writes == ["write"]


# --- the warm-up -------------------------------------------------------------------------


def test_warm_up_fit_runs_every_stage(tmp_path: Path) -> None:
    from worker.queue.warmup import warm_fit

    warm_fit(tmp_path)
    names = {p.name for p in (tmp_path / "out").iterdir()}
    assert {"report.json", "preview_front.png", "preview_side.png",
            "preview_frames.png"} <= names


def test_clip_motions_of_a_kept_rig_are_measured_once(cache: None, glb: Path) -> None:
    from dataclasses import replace

    from worker.core.clips import choose_default_clip, clip_motion, deforming_joints
    from worker.pipeline.load import load_normalized

    rig = load_normalized(glb)
    again = load_normalized(glb)
    assert again is rig  # the kept rig's normalized form is kept too
    first = choose_default_clip(rig).clips
    assert choose_default_clip(again).clips is first
    joints = deforming_joints(rig)
    assert first == tuple(clip_motion(rig, a, joints) for a in rig.animations)
    other = replace(rig, animations=[replace(a) for a in rig.animations])  # new clip objects
    assert choose_default_clip(other).clips is not first
    assert choose_default_clip(other).clips == first
