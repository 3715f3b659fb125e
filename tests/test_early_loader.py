"""``capfit fit`` forks its loader child before it imports the pipeline
(:func:`worker.exchange.start_loading`): the child imports the format's loader while the
parent imports the rest, and the parent never imports the loader. The rig and every outcome
are those of a child forked at the load; a child given no call is stopped at exit."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.rigs import write_humanoid_glb
from tests.support import shared_rig
from worker.exchange import BuiltinLoader, load_rig, sandbox, start_loading
from worker.issues import CapfitError

ROOT = Path(__file__).resolve().parents[1]
GLTF_READER = "worker.exchange.gltf.reader"


@pytest.fixture
def glb(tmp_path: Path) -> Path:
    return write_humanoid_glb(tmp_path / "walker.glb", asset_name="walker", sides=8, frames=6)


@pytest.fixture(autouse=True)
def no_child_left() -> Iterator[None]:
    yield
    sandbox._stop_unused_reserve()
    sandbox.reap_children()


def _pid() -> int:
    return os.getpid()


def test_the_waiting_child_reads_the_file(glb: Path) -> None:
    start_loading(glb)
    reserved = sandbox._reserved
    assert reserved is not None and sandbox.reserved_for() == GLTF_READER
    rig = load_rig(glb)
    assert sandbox.reserved_for() is None  # used up, and not replaced
    here = load_rig(glb, isolate=False)
    assert [m.name for m in rig.meshes] == [m.name for m in here.meshes]
    for mesh, other in zip(rig.meshes, here.meshes, strict=True):
        assert (mesh.points == other.points).all()
        assert (mesh.face_vertex_indices == other.face_vertex_indices).all()
        assert (mesh.joint_weights == other.joint_weights).all()
    assert rig.skeleton.names == here.skeleton.names
    assert [a.name for a in rig.animations] == [a.name for a in here.animations]
    assert all((a.rotations == b.rotations).all()
               for a, b in zip(rig.animations, here.animations, strict=True))


def test_the_call_goes_to_the_child_forked_ahead(glb: Path) -> None:
    start_loading(glb)
    reserved = sandbox._reserved
    assert reserved is not None
    assert sandbox.run_isolated(_pid) == reserved.pid


@pytest.mark.parametrize("name", ["missing.glb", "rig.usda", "rig.obj", "folder.glb"])
def test_no_child_for_what_is_not_read_in_a_fork(name: str, tmp_path: Path) -> None:
    path = tmp_path / name
    if name == "folder.glb":
        path.mkdir()
    elif name != "missing.glb":
        path.write_text("#usda 1.0\n")
    start_loading(path)
    assert sandbox._reserved is None
    if name == "missing.glb":
        with pytest.raises(CapfitError) as err:
            load_rig(path)
        assert err.value.code == "IMPORT_FILE_NOT_FOUND"


def test_a_bad_file_gives_the_code_a_direct_fork_gives(tmp_path: Path) -> None:
    bad = tmp_path / "bad.glb"
    bad.write_bytes(b"glTF" + b"\x02\x00\x00\x00" + b"\xff" * 64)
    with pytest.raises(CapfitError) as direct:
        load_rig(bad)
    start_loading(bad)
    assert sandbox.reserved_for() == GLTF_READER
    with pytest.raises(CapfitError) as ahead:
        load_rig(bad)
    assert ahead.value.code == direct.value.code and ahead.value.code.startswith("IMPORT_")
    assert str(bad) in ahead.value.issue.line()


def test_a_dead_waiting_child_falls_back_to_a_fork(glb: Path) -> None:
    start_loading(glb)
    reserved = sandbox._reserved
    assert reserved is not None
    os.kill(reserved.pid, signal.SIGKILL)
    time.sleep(0.05)
    rig = load_rig(glb)  # the named loader, in a child forked now, imports the reader there
    assert rig.skeleton.joint_count > 10


def test_the_work_meanwhile_runs_while_the_child_reads(glb: Path) -> None:
    start_loading(glb)
    ran: list[int] = []

    def meanwhile() -> None:
        ran.append(os.getpid())
        raise ValueError("preparation: what fails here fails again where it is needed")

    rig = load_rig(glb, meanwhile=meanwhile)
    assert ran == [os.getpid()] and rig.skeleton.joint_count > 10
    assert sandbox.reserved_for() is None


def test_an_interrupted_wait_stops_the_child(glb: Path) -> None:
    start_loading(glb)
    reserved = sandbox._reserved
    assert reserved is not None

    def interrupted() -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sandbox.run_isolated(time.sleep, 30, meanwhile=interrupted)
    assert not Path(f"/proc/{reserved.pid}").exists()  # killed and reaped


def test_the_named_loader_is_the_loader() -> None:
    loader = BuiltinLoader(GLTF_READER, "glb")
    assert loader == BuiltinLoader(GLTF_READER, "glb")
    with pytest.raises(CapfitError) as err:
        BuiltinLoader("worker.exchange.no_such_format", "xyz")(Path("a.xyz"), None)  # type: ignore[arg-type]
    assert err.value.code == "IMPORT_LOADER_UNAVAILABLE"


SCRIPT = r"""
import json, os, sys
from pathlib import Path

from worker.cli.fit_run import fit_rig
from worker.exchange import sandbox

source, out, case = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
if case == "unused":
    from worker.exchange import start_loading
    start_loading(source)
    print(json.dumps({"pid": os.getpid(), "waiting": sandbox._reserved.pid}))
    sys.exit(0)  # the child, given no call, is stopped at exit
if case == "convert":
    from worker.cli.fit_run import convert_command
    status = convert_command(source, out / "rig.usda")
else:
    status = fit_rig(source, out, "auto", None, False, "kinematic", 4, True, False)
sandbox.reap_children()
own = os.getpid()
print(json.dumps({
    "status": status, "pid": own,
    "loader_imported": [m for m in ("worker.exchange.fbx", "ufbx", "worker.exchange.gltf.reader")
                        if m in sys.modules],
    "pxr": "pxr" in sys.modules,
    "children": [pid for f in Path(f"/proc/{own}/task").glob("*/children")
                 for pid in f.read_text().split()]}))
"""


def _run(source: Path, out: Path, case: str = "fit") -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("CAPFIT_DEBUG", None)
    done = subprocess.run([sys.executable, "-c", SCRIPT, str(source), str(out), case],
                          capture_output=True, text=True, env=env, timeout=300, check=False)
    assert done.returncode == 0, done.stderr
    answer: dict = json.loads(done.stdout.strip().splitlines()[-1])
    return answer


def test_capfit_fit_never_imports_the_loader(glb: Path, tmp_path: Path) -> None:
    from worker.pipeline.fit import FitRequest, fit_asset

    answer = _run(glb, tmp_path / "out")
    assert answer["status"] == 0
    assert answer["loader_imported"] == [] and not answer["pxr"]
    assert answer["children"] == []
    report = json.loads((tmp_path / "out" / "walker" / "report.json").read_text())
    here = fit_asset(FitRequest(input_path=glb, output_dir=tmp_path / "here" / "walker"))
    assert report["colliders"] == json.loads(json.dumps(here.report_data))["colliders"]


def test_capfit_fit_of_an_fbx_never_imports_ufbx(tmp_path: Path) -> None:
    source = shared_rig("mixamo_ybot.fbx")
    answer = _run(source, tmp_path / "out")
    assert answer["status"] == 0 and answer["loader_imported"] == []
    report = json.loads((tmp_path / "out" / "mixamo_ybot" / "report.json").read_text())
    assert len(report["colliders"]) >= 15 and report["ok"]


def test_capfit_convert_never_imports_the_loader(glb: Path, tmp_path: Path) -> None:
    from pxr import Usd, UsdSkel

    (tmp_path / "out").mkdir()
    answer = _run(glb, tmp_path / "out", "convert")
    assert answer["status"] == 0 and answer["loader_imported"] == []
    assert answer["pxr"]  # convert writes in its own process, after the fork
    stage = Usd.Stage.Open(str(tmp_path / "out" / "rig.usda"))
    skeletons = [p for p in stage.Traverse() if p.IsA(UsdSkel.Skeleton)]
    assert len(skeletons) == 1
    assert len(UsdSkel.Skeleton(skeletons[0]).GetJointsAttr().Get()) > 10


def test_a_child_given_no_call_is_stopped_at_exit(glb: Path, tmp_path: Path) -> None:
    answer = _run(glb, tmp_path / "out", "unused")
    # Killed and reaped before the process ended, not left to finish its imports as an orphan.
    assert not Path(f"/proc/{answer['waiting']}").exists()
