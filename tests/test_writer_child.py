"""``capfit fit`` writes the USD layers in a child forked before the load
(``FitRequest.write_beside``): the child imports OpenUSD while the parent loads, fits and
checks the rig, then writes and validates while the parent draws the previews. The parent
never imports OpenUSD; the asset is the one an in-process fit writes; the write's failures
(an unwritable folder, a child that dies) are the asset's coded failure with nothing left
behind; a fit that fails before the write leaves no child.

The pipeline runs in a fresh interpreter here: this test process has imported OpenUSD, and a
process that has is never forked for a writer (the fallback is tested too).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from worker.core.synthetic import make_humanoid
from worker.exchange.glb_export import build_glb
from worker.issues import CapfitError
from worker.pipeline.beside import Ahead
from worker.pipeline.fit import FitRequest, fit_asset

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = r"""
import json, os, signal, sys
from pathlib import Path

import worker.pipeline.fit as pipeline_fit
from worker.exchange import sandbox
from worker.issues import CapfitError
from worker.pipeline.fit import FitRequest, fit_asset

case, source, out, marks = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3]), Path(sys.argv[4])
real_prepare = pipeline_fit.import_writer


def prepare():  # runs in the writer's child: mark it, then patch the writer there
    (marks / f"writer_{os.getpid()}").touch()
    real_prepare()
    import worker.usd.asset as asset

    def unwritable(*args, **kwargs):
        raise PermissionError(13, "Permission denied", str(args[0]))

    def dies(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGKILL)  # as a crash in OpenUSD would end it

    if case == "oserror":
        asset.write_asset = unwritable
    elif case == "dies":
        asset.write_asset = dies


pipeline_fit.import_writer = prepare
if case == "pxr_loaded":
    import pxr.Usd  # noqa: F401
    import worker.pipeline.preview as preview

    real_previews = preview.write_previews

    def recorded(folder, *args):
        (marks / f"previews_{os.getpid()}").touch()
        return real_previews(folder, *args)

    preview.write_previews = recorded
request = FitRequest(input_path=source, output_dir=out,
                     profile="no-such-profile" if case == "fails_before" else "auto",
                     bake=case == "bake_ragdoll",
                     physics="ragdoll" if case == "bake_ragdoll" else "kinematic",
                     write_beside=True)
answer = {"pid": os.getpid()}
try:
    result = fit_asset(request)
    answer.update(ok=result.ok, report=result.report_data)
except CapfitError as err:
    answer.update(code=err.issue.code, message=err.issue.message)
answer["pxr_loaded"] = "pxr" in sys.modules
sandbox.reap_children()
own = os.getpid()
answer["children"] = [pid for f in Path(f"/proc/{own}/task").glob("*/children")
                      for pid in f.read_text().split()]
print(json.dumps(answer))
"""


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("writer") / "synth_man.glb"
    path.write_bytes(build_glb(make_humanoid(frames=24).rig, asset_name="synth_man")[0])
    return path


def run_case(case: str, source: Path, tmp_path: Path) -> tuple[dict, Path, Path]:
    out, marks = tmp_path / "out" / "synth_man", tmp_path / "marks"
    marks.mkdir()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("CAPFIT_DEBUG", None)
    done = subprocess.run([sys.executable, "-c", SCRIPT, case, str(source), str(out), str(marks)],
                          capture_output=True, text=True, env=env, timeout=300, check=False)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1]), out, marks


def comparable(report: dict) -> dict:
    """A report without what differs between two runs (times, paths, the date)."""
    return {k: v for k, v in report.items() if k not in ("timings", "outputs", "created_at")}


@pytest.mark.parametrize("case", ["plain", "bake_ragdoll"])
def test_the_writer_child_writes_what_an_in_process_fit_writes(case: str, source: Path,
                                                               tmp_path: Path) -> None:
    answer, out, marks = run_case(case, source, tmp_path)
    writers = [int(p.name.split("_")[1]) for p in marks.glob("writer_*")]
    assert writers and writers[0] != answer["pid"]
    assert not answer["pxr_loaded"], "the fitting process imported OpenUSD"
    assert answer["children"] == []
    extra = case == "bake_ragdoll"
    here = fit_asset(FitRequest(input_path=source, output_dir=tmp_path / "here" / "synth_man",
                                bake=extra, physics="ragdoll" if extra else "kinematic"))
    assert answer["ok"] and here.ok
    assert comparable(answer["report"]) == comparable(json.loads(json.dumps(here.report_data)))
    files = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(here.output_dir) for p in here.output_dir.rglob("*")
                           if p.is_file())
    names = {str(f) for f in files}
    assert {"rig.usdc", "colliders.usda", "synth_man.usda", "preview_front.png"} <= names
    assert ("ragdoll.usda" in names and any(n.startswith("baked/") for n in names)) == extra
    for name in files:
        if name.name != "report.json":
            assert (out / name).read_bytes() == (here.output_dir / name).read_bytes(), name
    timings = answer["report"]["timings"]
    assert timings["write_s"] > 0 and timings["validate_s"] > 0 and timings["preview_s"] > 0


def test_an_unwritable_folder_in_the_writer_is_the_write_failure(source: Path,
                                                                tmp_path: Path) -> None:
    answer, out, _ = run_case("oserror", source, tmp_path)
    assert answer["code"] == "USD_WRITE_FAILED"
    assert "Permission denied" in answer["message"]
    assert not out.exists() and list(out.parent.iterdir()) == []  # nothing left behind
    assert answer["children"] == []


def test_a_writer_child_that_dies_is_the_write_failure(source: Path, tmp_path: Path) -> None:
    answer, out, _ = run_case("dies", source, tmp_path)
    assert answer["code"] == "USD_WRITE_FAILED"
    assert "writer process ended" in answer["message"] and "SIGKILL" in answer["message"]
    assert not out.exists() and list(out.parent.iterdir()) == []
    assert answer["children"] == []


def test_a_fit_that_fails_before_the_write_leaves_no_writer(source: Path,
                                                            tmp_path: Path) -> None:
    answer, out, marks = run_case("fails_before", source, tmp_path)
    assert answer["code"].startswith("PROFILE_")
    assert list(marks.glob("writer_*"))  # the writer was forked ...
    assert answer["children"] == []  # ... and is gone
    assert not out.exists()


def test_a_process_that_has_used_openusd_writes_itself(source: Path, tmp_path: Path) -> None:
    answer, out, marks = run_case("pxr_loaded", source, tmp_path)
    assert answer["ok"]
    assert not list(marks.glob("writer_*"))  # no writer forked from it
    drawn_by = [int(p.name.split("_")[1]) for p in marks.glob("previews_*")]
    assert drawn_by and drawn_by != [answer["pid"]]  # the previews beside, as before
    assert (out / "colliders.usda").is_file()


# --- Ahead itself ---------------------------------------------------------------------------

_prepared: list[int] = []


def _prepare() -> None:
    _prepared.append(os.getpid())


def _step(value: int) -> tuple[int, list[int]]:
    return value * 2, list(_prepared)


def _fails(message: str) -> None:
    raise ValueError(message)


def _dies() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def test_ahead_runs_its_step_in_the_prepared_child() -> None:
    ahead: Ahead[tuple[int, list[int]]] = Ahead(_prepare)
    ahead.start(_step, 21)
    value, prepared = ahead.result()
    assert value == 42
    assert len(prepared) == 1 and prepared[0] != os.getpid()  # prepared there, not here
    assert _prepared == []


def test_ahead_raises_the_steps_error_and_names_a_death() -> None:
    failing: Ahead[None] = Ahead(_prepare)
    failing.start(_fails, "no good")
    with pytest.raises(ValueError, match="no good"):
        failing.result()
    assert not failing.died
    dying: Ahead[None] = Ahead(_prepare)
    dying.start(_dies)
    with pytest.raises(CapfitError, match="SIGKILL"):
        dying.result()
    assert dying.died


def _checksum(arrays: list[np.ndarray]) -> list[tuple[tuple[int, ...], str, float, bool]]:
    return [(a.shape, str(a.dtype), float(a.sum()), a.flags.c_contiguous) for a in arrays]


def _slow_prepare() -> None:
    time.sleep(0.3)  # still preparing when the call is written: the parent waits for it


def test_ahead_hands_large_arrays_over_whole() -> None:
    """The call's arrays travel out of band (more than the pipe holds, while the child is
    still preparing); the child sees them equal, with their shapes and types."""
    rng = np.random.default_rng(3)
    arrays = [rng.random((700, 1000)), np.arange(10, dtype=np.int32),
              rng.random((50, 4, 4))[:, :3, 1:], np.zeros((0, 3))]
    ahead: Ahead[list[tuple[tuple[int, ...], str, float, bool]]] = Ahead(_slow_prepare)
    ahead.start(_checksum, arrays)
    assert ahead.result() == _checksum([np.ascontiguousarray(a) for a in arrays])


def test_stored_clips_kept_for_a_rig_must_match_its_clips() -> None:
    from worker.core.precision import keep_stored, stored_animations

    rig = make_humanoid(frames=6).rig
    stored = stored_animations(rig)
    with pytest.raises(ValueError, match="1 clips"):
        keep_stored(rig, [*stored, *stored])


def test_ahead_without_fork_runs_here() -> None:
    here: Ahead[tuple[int, list[int]]] = Ahead(_prepare, fork=False)
    here.start(_step, 2)
    assert here.result() == (4, [])  # no preparation: the step imports what it needs


def _sleeps(pid_file: Path) -> None:
    pid_file.write_text(str(os.getpid()))
    time.sleep(60)


def test_a_cancelled_ahead_leaves_no_child(tmp_path: Path) -> None:
    pid_file = tmp_path / "pid"
    ahead: Ahead[None] = Ahead(lambda: _sleeps(pid_file))
    deadline = time.monotonic() + 20
    while not pid_file.exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    started = time.monotonic()
    ahead.cancel()
    assert time.monotonic() - started < 5
    with pytest.raises(ProcessLookupError):  # killed and reaped
        os.kill(int(pid_file.read_text()), 0)
