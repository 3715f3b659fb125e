"""The capfit command line: exit codes, coded one-line errors, nothing written on failure."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from worker.core.synthetic import make_humanoid
from worker.usd.skel import write_rig

ROOT = Path(__file__).resolve().parents[1]
SEED_SHEET = ROOT / "tests" / "data" / "profiles" / "seed_humanoid.csv"


def capfit(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "worker", *args], capture_output=True,
                          text=True, timeout=120)


def coded_lines(stderr: str) -> list[str]:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert "Traceback" not in stderr
    for line in lines:
        code = line.split(":", 1)[0]
        assert code.isupper() and "_" in code, line
    return lines


@pytest.fixture(scope="module")
def synthetic_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rig") / "synth.usda"
    write_rig(make_humanoid(frames=5).rig, path)
    return path


@pytest.mark.parametrize("kind", ["missing", "directory", "empty", "suffix", "png_as_fbx",
                                  "truncated_glb", "garbage_usda"])
def test_bad_input_is_coded_and_writes_nothing(kind: str, tmp_path: Path) -> None:
    src = tmp_path / "in"
    src.mkdir()
    path = {"missing": src / "nope.fbx", "directory": src, "empty": src / "empty.glb",
            "suffix": src / "rig.obj", "png_as_fbx": src / "pic.fbx",
            "truncated_glb": src / "cut.glb", "garbage_usda": src / "bad.usda"}[kind]
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "suffix":
        path.write_text("o cube\n")
    elif kind == "png_as_fbx":
        path.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 64)
    elif kind == "truncated_glb":
        path.write_bytes(b"glTF\x02\x00\x00\x00\xff\xff\x00\x00")
    elif kind == "garbage_usda":
        path.write_text("#usda 1.0\ndef Xform \"A\" {\n  this is not usd\n")
    out = tmp_path / "out"
    for command in (["convert", str(path), "-o", str(out / "x.usdc")],
                    ["fit", str(path), "-o", str(out)]):
        result = capfit(*command)
        assert result.returncode == 1, (kind, command, result.stderr)
        lines = coded_lines(result.stderr)
        assert len(lines) == 1, result.stderr
        assert lines[0].split(":")[0].startswith(("IMPORT_", "SKIN_")), lines
        assert str(path) in lines[0]
        assert not out.exists() or not any(out.rglob("*")), list(out.rglob("*"))


def test_profiles_list_and_check(synthetic_file: Path) -> None:
    listed = capfit("profiles", "list")
    assert listed.returncode == 0
    for name in ("mixamo", "mixamo_noprefix", "ue_mannequin", "fox", "mixamo_monster"):
        assert name in listed.stdout
    good = capfit("profiles", "check", "mixamo", "--rig", str(synthetic_file))
    assert good.returncode == 0, good.stderr
    assert "15/15 required Humanoid parts" in good.stdout
    seed = capfit("profiles", "check", str(SEED_SHEET), "--rig", str(synthetic_file))
    assert seed.returncode == 1
    lines = coded_lines(seed.stderr)
    codes = [line.split(":")[0] for line in lines]
    assert "PROFILE_BONE_NAMESPACE" in codes  # mixamorig6:Neck
    assert "PROFILE_NOT_A_CHAIN" in codes  # LeftUpLeg -> RightFoot
    assert any("LeftHips" in line for line in lines if line.startswith("PROFILE_NOT_A_CHAIN"))


def test_demo_runs_and_prints_where_output_went(tmp_path: Path) -> None:
    result = capfit("demo", "-o", str(tmp_path / "demo"))
    assert result.returncode == 0, result.stderr
    root = tmp_path / "demo" / "synthetic_humanoid" / "synthetic_humanoid.usda"
    assert root.exists()
    assert str(root) in result.stdout


def test_python_m_worker_cli_runs_every_command_group() -> None:
    # ``python -m worker.cli`` runs worker/cli/__main__.py; the old single-module CLI, run as
    # ``__main__``, imported itself again through its command groups and stopped on a
    # half-initialised worker.cli_queue.
    for module in ("worker", "worker.cli"):
        run = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True,
                             text=True, timeout=60)
        assert run.returncode == 0, run.stderr
        for command in ("fit", "submit", "worker", "profiles", "sweep"):
            assert command in run.stdout, (module, command)
