"""The speed paths of one fit keep its results: half-precision clips computed once (and, for
several clips, in one pass), the writer's modules imported while the loader child reads the
file, the previews drawn in a forked child beside the USD write, and the coded outcomes when
QA, the previews or the job itself fail; no thread, child process or temporary folder
outlives a failed job."""

from __future__ import annotations

import gc
import os
import signal
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import worker.core.precision as precision
import worker.pipeline.fit as pipeline_fit
from worker.core.rig import Animation, Rig, validate_rig
from worker.core.synthetic import make_humanoid
from worker.issues import CapfitError
from worker.pipeline.fit import FitRequest, fit_asset
from worker.usd.skel import write_rig


def clips_with_off_scales():
    """The synthetic humanoid with three clips of different lengths whose scales are not
    float16-exact (as FBX files store 1 +- 1e-7) and one that is."""
    rig = validate_rig(make_humanoid(frames=30).rig)
    base = rig.animations[0]
    clips = []
    for n, frames in enumerate((30, 17, 5)):
        scales = base.scales[:frames].copy()
        phase = np.linspace(0, 2 * np.pi, frames)[:, None]
        scales[:, :, n % 3] = 1.0 + 0.027 * np.sin(phase + np.arange(scales.shape[1])[None])
        clips.append(Animation(f"clip{n}", base.fps, float(n), base.translations[:frames],
                               base.rotations[:frames], scales))
    clips.append(replace(base, name="exact"))
    return replace(rig, animations=clips)


def test_clips_in_one_pass_equal_clip_by_clip() -> None:
    rig = clips_with_off_scales()
    together = precision.stored_animations(rig)
    pivots = precision.scale_pivots(rig)
    for anim, stored in zip(rig.animations, together, strict=True):
        alone = precision.fit_to_half_scales(anim, rig.skeleton.parents, pivots)
        assert (stored.name, stored.fps, stored.start_frame) == (anim.name, anim.fps,
                                                                 anim.start_frame)
        assert np.array_equal(stored.translations,
                              alone.translations.astype(np.float32).astype(np.float64))
        assert np.array_equal(stored.rotations,
                              alone.rotations.astype(np.float32).astype(np.float64))
        assert np.array_equal(stored.scales, alone.scales.astype(np.float16).astype(np.float64))
        assert precision.half_exact(stored.scales)


def test_stored_clips_are_computed_once_per_rig(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[int] = []
    real = precision._stored_animations

    def counted(rig: Rig) -> Any:
        calls.append(1)
        return real(rig)

    monkeypatch.setattr(precision, "_stored_animations", counted)
    rig = clips_with_off_scales()
    first = precision.stored_animations(rig)
    again = precision.stored_animations(rig)
    assert len(calls) == 1 and first == again and first is not again
    assert all(not a.scales.flags.writeable for a in first)  # shared: read-only
    # Another rig with other clips (same skeleton and meshes) is computed for itself.
    other = replace(rig, animations=rig.animations[:1])
    assert len(precision.stored_animations(other)) == 1 and len(calls) == 2
    # The entry goes with the rig's objects.
    entries = len(precision._stored)
    del rig, other, first, again
    gc.collect()
    assert len(precision._stored) < entries


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("speed") / "synth_man.usda"
    write_rig(make_humanoid(frames=24, bind_differs_from_rest=True).rig, path)
    return path


def codes(result) -> list[str]:
    return [i.code for i in result.issues]


def test_qa_failure_is_an_issue_and_the_asset_is_written(source: Path, tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    def broken_qa(*args, **kwargs):
        raise RuntimeError("qa exploded")

    monkeypatch.setattr(pipeline_fit, "run_qa", broken_qa)
    result = fit_asset(FitRequest(input_path=source, output_dir=tmp_path / "out"))
    assert "QA_FAILED" in codes(result) and result.qa is None
    assert (tmp_path / "out" / "report.json").is_file()
    assert result.report.outputs.previews == {}  # no QA result, no pictures (as before)


def test_preview_failure_is_an_issue(source: Path, tmp_path: Path,
                                     monkeypatch: pytest.MonkeyPatch) -> None:
    import worker.pipeline.preview

    def broken(*args, **kwargs):
        raise ValueError("no pictures today")

    monkeypatch.setattr(worker.pipeline.preview, "write_previews", broken)
    result = fit_asset(FitRequest(input_path=source, output_dir=tmp_path / "out"))
    assert codes(result)[-1] == "QA_PREVIEW_FAILED"  # after validation, as when sequential
    assert result.qa is not None and (tmp_path / "out" / "colliders.usda").is_file()


def test_unwritable_previews_are_a_write_failure_and_leave_nothing(
        source: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import worker.pipeline.preview

    def unwritable(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(worker.pipeline.preview, "write_previews", unwritable)
    with pytest.raises(CapfitError) as caught:
        fit_asset(FitRequest(input_path=source, output_dir=tmp_path / "out"))
    assert caught.value.code == "USD_WRITE_FAILED"
    assert list(tmp_path.iterdir()) == []


class Stop(Exception):
    """Stands for Celery's soft time limit: raised on the job's thread from outside."""


@pytest.mark.parametrize("stage", ["write", "validate", "preview"])
def test_interrupted_job_leaves_nothing_and_no_thread(source: Path, tmp_path: Path,
                                                      stage: str) -> None:
    def progress(name: str, fraction: float) -> None:
        if name == stage:
            raise Stop

    with pytest.raises(Stop):
        fit_asset(FitRequest(input_path=source, output_dir=tmp_path / "out"), progress,
                  interruptions=(Stop,))
    assert list(tmp_path.iterdir()) == []
    assert not [t for t in threading.enumerate() if t.name == "capfit-qa"]


def test_progress_stages_keep_their_order(source: Path, tmp_path: Path) -> None:
    seen: list[str] = []
    result = fit_asset(FitRequest(input_path=source, output_dir=tmp_path / "out"),
                       lambda name, fraction: seen.append(name))
    assert seen == ["import", "profile", "fit", "qa", "write", "validate", "preview", "done"]
    assert list(result.report.timings) == ["import_s", "profile_s", "fit_s", "qa_s", "write_s",
                                           "validate_s", "preview_s", "total_s"]
    assert set(result.report.outputs.previews) == {"front", "side", "frames"}


# --------------------------------------------------------------------------------------------
# The previews beside the write (worker.pipeline.beside)
# --------------------------------------------------------------------------------------------


def _pixels(folder: Path) -> dict[str, bytes]:
    from PIL import Image

    return {p.name: Image.open(p).tobytes() for p in sorted(folder.glob("*.png"))}


def test_previews_are_drawn_in_a_child_and_equal_the_inline_ones(
        source: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import worker.pipeline.preview

    real = worker.pipeline.preview.write_previews

    def recorded(folder: Path, *args: Any) -> Any:
        (folder.parent / f"drawn_by_{os.getpid()}").touch()  # the child's memory is its own
        return real(folder, *args)

    monkeypatch.setattr(worker.pipeline.preview, "write_previews", recorded)
    forked = fit_asset(FitRequest(input_path=source, output_dir=tmp_path / "forked" / "a",
                                  previews_beside=True))
    drawn_by = [int(p.name.rsplit("_", 1)[1]) for p in (tmp_path / "forked").glob("drawn_by_*")]
    assert drawn_by and drawn_by != [os.getpid()]
    # By default (a queue worker, a library call) the previews are drawn in this process.
    inline = fit_asset(FitRequest(input_path=source, output_dir=tmp_path / "inline" / "a"))
    assert [int(p.name.rsplit("_", 1)[1]) for p in (tmp_path / "inline").glob("drawn_by_*")] \
        == [os.getpid()]
    monkeypatch.setenv("CAPFIT_DEBUG", "1")  # debug: in this process, asked or not
    debug = fit_asset(FitRequest(input_path=source, output_dir=tmp_path / "debug" / "a",
                                 previews_beside=True))
    assert [int(p.name.rsplit("_", 1)[1]) for p in (tmp_path / "debug").glob("drawn_by_*")] \
        == [os.getpid()]
    assert _pixels(tmp_path / "debug" / "a") == _pixels(tmp_path / "inline" / "a")
    assert codes(debug) == codes(inline)
    assert set(forked.report.outputs.previews) == {"front", "side", "frames"}
    assert forked.report.outputs.previews.keys() == inline.report.outputs.previews.keys()
    assert _pixels(tmp_path / "forked" / "a") == _pixels(tmp_path / "inline" / "a")
    assert forked.report.timings["preview_s"] > 0
    assert codes(forked) == codes(inline)


def test_a_preview_child_that_dies_is_a_preview_failure(source: Path, tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    import worker.pipeline.preview

    def dies(*args: object) -> None:
        os.kill(os.getpid(), signal.SIGKILL)  # as a crash in native code would end it

    monkeypatch.setattr(worker.pipeline.preview, "write_previews", dies)
    result = fit_asset(FitRequest(input_path=source, output_dir=tmp_path / "out",
                                  previews_beside=True))
    assert codes(result)[-1] == "QA_PREVIEW_FAILED"
    assert "SIGKILL" in result.issues[-1].message
    assert result.report.ok and result.report.outputs.previews == {}
    assert (tmp_path / "out" / "colliders.usda").is_file()
    assert not list((tmp_path / "out").glob("*.png"))


def test_an_interrupted_job_stops_its_preview_child(source: Path, tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    import worker.pipeline.preview

    pid_file = tmp_path / "child.pid"

    def slow(*args: object) -> None:
        pid_file.write_text(str(os.getpid()))
        time.sleep(60)

    def progress(name: str, fraction: float) -> None:
        if name == "validate":
            deadline = time.monotonic() + 20
            while not pid_file.exists() and time.monotonic() < deadline:
                time.sleep(0.01)
            raise Stop

    monkeypatch.setattr(worker.pipeline.preview, "write_previews", slow)
    started = time.monotonic()
    with pytest.raises(Stop):
        fit_asset(FitRequest(input_path=source, output_dir=tmp_path / "out" / "a",
                             previews_beside=True), progress, interruptions=(Stop,))
    assert time.monotonic() - started < 30  # the child's minute was not waited for
    child = int(pid_file.read_text())
    with pytest.raises(ProcessLookupError):  # killed and reaped: no such process
        os.kill(child, 0)
    assert not (tmp_path / "out").exists() or list((tmp_path / "out").iterdir()) == []


def test_a_fit_leaves_no_child_once_reaped(source: Path, tmp_path: Path) -> None:
    """The preview child is reaped at the next load, or at exit (``reap_children`` is an
    atexit handler): a process that ends leaves no child to init, and the children's CPU
    time is counted as its own children's."""
    from worker.exchange import sandbox

    fit_asset(FitRequest(input_path=source, output_dir=tmp_path / "out", previews_beside=True))
    sandbox.reap_children()
    own = os.getpid()
    children = [c for c in Path(f"/proc/{own}/task").glob("*/children") if c.read_text().split()]
    reserve = sandbox._reserved
    assert not children or (reserve is not None and children_pids(children) == {reserve.pid})


def children_pids(files: list[Path]) -> set[int]:
    return {int(pid) for f in files for pid in f.read_text().split()}


def test_capfit_fit_draws_its_previews_beside_the_write(source: Path, tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    from typer.testing import CliRunner

    import worker.pipeline.preview
    from worker.cli.main import app

    real = worker.pipeline.preview.write_previews

    def recorded(folder: Path, *args: Any) -> Any:
        (tmp_path / f"drawn_by_{os.getpid()}").touch()
        return real(folder, *args)

    monkeypatch.setattr(worker.pipeline.preview, "write_previews", recorded)
    done = CliRunner().invoke(app, ["fit", str(source), "-o", str(tmp_path / "out"), "-q"])
    assert done.exit_code in (0, 1), done.output
    drawn_by = [int(p.name.rsplit("_", 1)[1]) for p in tmp_path.glob("drawn_by_*")]
    assert drawn_by and drawn_by != [os.getpid()]
    assert len(list((tmp_path / "out").glob("*/preview_*.png"))) == 3
