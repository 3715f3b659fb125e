"""capfit fit end to end on the synthetic humanoid: layers, report, physics, animation."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from fit_checks import (
    check_colliders_match_report,
    max_baked_error,
    max_collider_follow_error,
    open_asset,
    physics_capsules,
    validation_errors,
)
from pxr import Usd, UsdGeom, UsdPhysics, UsdSkel

from worker.core.synthetic import make_humanoid
from worker.pipeline.fit import FitRequest, fit_asset
from worker.usd.skel import write_rig

REQUIRED_HUMANOID = {"Head", "Neck", "Spine", "LeftShoulder", "LeftArm", "LeftElbow", "LeftHips",
                     "LeftKnee", "LeftFoot", "RightShoulder", "RightArm", "RightElbow",
                     "RightHips", "RightKnee", "RightFoot"}


@pytest.fixture(scope="module")
def synthetic_source(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    folder = tmp_path_factory.mktemp("synthetic")
    synthetic = make_humanoid(bind_differs_from_rest=True, frames=30)
    source = folder / "synth_man.usda"
    write_rig(synthetic.rig, source)
    return source, synthetic


@pytest.fixture(scope="module")
def fitted(synthetic_source, tmp_path_factory: pytest.TempPathFactory):
    source, _ = synthetic_source
    out = tmp_path_factory.mktemp("out") / "synth_man"
    result = fit_asset(FitRequest(input_path=source, output_dir=out, bake=True))
    return out, result


def test_asset_folder_layout(fitted) -> None:
    out, _result = fitted
    names = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert names == ["baked/Wave.usda", "colliders.usda", "preview_frames.png",
                     "preview_front.png", "preview_side.png", "report.json", "rig.usdc",
                     "synth_man.usda"]
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")], "temp folder left"
    root = Usd.Stage.Open(str(out / "synth_man.usda"))
    layer = root.GetRootLayer()
    assert list(layer.subLayerPaths) == ["./baked/Wave.usda", "./colliders.usda", "./rig.usdc"]
    assert root.GetDefaultPrim().GetName() == "synth_man"
    for stage in (root, Usd.Stage.Open(str(out / "colliders.usda"))):
        assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
        assert UsdGeom.GetStageUpAxis(stage) == "Y"
        assert UsdPhysics.GetStageKilogramsPerUnit(stage) == 1.0
        assert stage.GetTimeCodesPerSecond() == stage.GetFramesPerSecond()


def test_asset_is_readable_by_other_users(fitted) -> None:
    """Workers, API and readers may run as different users (umask decides, not mkdtemp)."""
    out, _ = fitted
    mask = os.umask(0)
    os.umask(mask)
    for path in [out, *out.rglob("*")]:
        expected = (0o777 if path.is_dir() else 0o666) & ~mask
        assert path.stat().st_mode & 0o777 == expected, path


def test_report_keys_and_required_parts(fitted) -> None:
    out, result = fitted
    report = json.loads((out / "report.json").read_text())
    for key in ("schema_version", "asset", "profile", "colliders", "issues"):
        assert key in report
    assert report["schema_version"] == "FitReport.1"
    assert report["ok"] is True and result.ok
    parts = {c["part"] for c in report["colliders"]}
    assert REQUIRED_HUMANOID <= parts
    for collider in report["colliders"]:
        for key in ("part", "head_joint", "tail_joint", "prim_path", "radius", "height",
                    "vertex_count"):
            assert key in collider
        assert 0 < collider["radius"] < report["stage"]["height"]
    for item in report["issues"]:
        assert set(item) >= {"code", "severity", "message", "pointer"}


def test_exact_radii_on_cylinder_limbs(fitted, synthetic_source) -> None:
    _, synthetic = synthetic_source
    _out, result = fitted
    by_part = {c.part: c for c in result.report.colliders}
    for part, bone in (("LeftArm", "mixamorig:LeftArm"), ("RightKnee", "mixamorig:RightLeg"),
                       ("LeftHips", "mixamorig:LeftUpLeg"), ("LeftElbow", "mixamorig:LeftForeArm"),
                       ("Head", "mixamorig:Neck"), ("Neck", "mixamorig:Spine2"),
                       ("Spine", "mixamorig:Spine"), ("Hips", "mixamorig:Hips")):
        expected = synthetic.radii[bone]
        assert by_part[part].radius == pytest.approx(expected, rel=0.01), part


def test_stage_valid_and_physics_parse(fitted) -> None:
    out, _ = fitted
    stage, report = open_asset(out)
    assert validation_errors(stage) == []
    check_colliders_match_report(stage, report)
    prim = stage.GetPrimAtPath(report["colliders"][0]["prim_path"])
    assert prim.GetTypeName() == "Capsule"
    assert prim.HasAPI(UsdPhysics.RigidBodyAPI)
    assert UsdPhysics.RigidBodyAPI(prim).GetKinematicEnabledAttr().Get() is True
    binding = UsdSkel.BindingAPI(prim)
    assert binding.GetJointIndicesPrimvar().GetInterpolation() == "constant"
    assert list(binding.GetJointWeightsPrimvar().Get()) == [1.0]
    assert prim.GetAttribute("capfit:part").Get() == report["colliders"][0]["part"]


def test_neighbours_filtered(fitted) -> None:
    out, _ = fitted
    stage, report = open_asset(out)
    by_part = {c["part"]: c["prim_path"] for c in report["colliders"]}
    arm = stage.GetPrimAtPath(by_part["LeftArm"])
    elbow = stage.GetPrimAtPath(by_part["LeftElbow"])
    pairs = set()
    for prim in (arm, elbow):
        if prim.HasAPI(UsdPhysics.FilteredPairsAPI):
            pairs |= {str(t) for t in UsdPhysics.FilteredPairsAPI(prim).GetFilteredPairsRel()
                      .GetTargets()}
    assert by_part["LeftElbow"] in pairs or by_part["LeftArm"] in pairs


def test_colliders_follow_animation_and_bake_matches(fitted) -> None:
    out, result = fitted
    stage, report = open_asset(out)
    assert max_collider_follow_error(stage, result.rig) < 1e-6
    assert max_baked_error(out, report, result.rig) < 1e-6


def test_refit_replaces_folder(synthetic_source, tmp_path: Path) -> None:
    source, _ = synthetic_source
    out = tmp_path / "a"
    fit_asset(FitRequest(input_path=source, output_dir=out, bake=True))
    fit_asset(FitRequest(input_path=source, output_dir=out, bake=False))
    assert not (out / "baked").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a"]


def test_cli_fit_exit_codes_and_lines(synthetic_source, tmp_path: Path) -> None:
    source, _ = synthetic_source
    ok = subprocess.run([sys.executable, "-m", "worker", "fit", str(source), "-o",
                         str(tmp_path), "-q"], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert (tmp_path / "synth_man" / "report.json").exists()
    bad_profile = tmp_path / "bad.csv"
    bad_profile.write_text("Part Name,HeadBone,TailBone\nLeftArm,mixamorig:LeftArm,mixamorig:LefForeArm\n")
    bad = subprocess.run([sys.executable, "-m", "worker", "fit", str(source), "-o",
                          str(tmp_path / "o2"), "--profile", str(bad_profile), "-q"],
                         capture_output=True, text=True)
    assert bad.returncode == 1
    assert "Traceback" not in bad.stderr
    lines = [line for line in bad.stderr.splitlines() if line.strip()]
    assert lines and all(line.split(":")[0].isupper() for line in lines), bad.stderr
    assert any(line.startswith("PROFILE_UNKNOWN_BONE:") and "mixamorig:LeftForeArm" in line
               for line in lines), bad.stderr


def test_failing_parts_do_not_stop_the_others(synthetic_source, tmp_path: Path) -> None:
    """A profile with one unknown bone and one non-chain part: the rest is still written."""
    source, _ = synthetic_source
    profile = tmp_path / "partly_bad.csv"
    profile.write_text(
        "Part Name,HeadBone,TailBone\n"
        "LeftArm,mixamorig:LeftArm,mixamorig:LeftForeArm\n"
        "Typo,mixamorig:LeftArm,mixamorig:LeftForArm\n"
        "Across,mixamorig:LeftUpLeg,mixamorig:RightFoot\n"
        "RightKnee,mixamorig:RightLeg,mixamorig:RightFoot\n")
    out = tmp_path / "out" / "synth_man"
    result = fit_asset(FitRequest(input_path=source, output_dir=out, profile=str(profile)))
    assert not result.ok
    codes = {i.code for i in result.issues}
    assert {"PROFILE_UNKNOWN_BONE", "PROFILE_NOT_A_CHAIN"} <= codes
    report = json.loads((out / "report.json").read_text())
    assert [c["part"] for c in report["colliders"]] == ["LeftArm", "RightKnee"]
    assert report["ok"] is False
    pointers = {i["code"]: i["pointer"] for i in report["issues"]}
    assert "Typo" in pointers["PROFILE_UNKNOWN_BONE"]
    assert "Across" in pointers["PROFILE_NOT_A_CHAIN"]
    stage, _ = open_asset(out)
    assert len(physics_capsules(stage)) == 2
