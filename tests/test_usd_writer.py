"""Rig -> UsdSkel stage, read back with usd-core."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from pxr import Usd, UsdGeom, UsdPhysics, UsdSkel

from tests.usd_checks import max_bind_joint_error, max_skinning_error
from worker.core.rig import Animation, Mesh, validate_rig
from worker.core.synthetic import make_humanoid
from worker.issues import CapfitError
from worker.usd.skel import CLIP_VARIANT_SET, author_rig, write_rig
from worker.usd.validate import validate_stage


def two_clip_rig():
    rig = validate_rig(make_humanoid(bind_differs_from_rest=True, frames=40).rig)
    wave = rig.animations[0]
    # A second clip at another fps, reversed, so each variant must select its own samples.
    back = Animation("Back Wave", 24.0, 10.0, wave.translations[::-1].copy(),
                     wave.rotations[::-1].copy(), wave.scales[::-1].copy())
    return replace(rig, animations=[wave, back])


def test_stage_round_trip_in_memory() -> None:
    rig = two_clip_rig()
    stage = Usd.Stage.CreateInMemory()
    prims = author_rig(stage, rig, "Synth Man")
    assert str(prims.skel_root) == "/Synth_Man"
    assert validate_stage(stage) == []
    height = rig.height()
    assert max_skinning_error(rig, stage) < 1e-5 * height
    assert max_bind_joint_error(rig, stage) < 1e-9 * height
    # metadata
    assert UsdGeom.GetStageUpAxis(stage) == "Y"
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert UsdPhysics.GetStageKilogramsPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == stage.GetFramesPerSecond() == 30.0
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0.0, 39.0)
    # original joint names kept; clip variants
    skel = UsdSkel.Skeleton(stage.GetPrimAtPath(prims.skeleton))
    assert list(skel.GetJointNamesAttr().Get())[:2] == ["mixamorig:Hips", "mixamorig:Spine"]
    vset = stage.GetDefaultPrim().GetVariantSets().GetVariantSet(CLIP_VARIANT_SET)
    assert vset.GetVariantNames() == ["Back_Wave", "Wave"] or set(vset.GetVariantNames()) == {
        "Wave", "Back_Wave"}
    assert vset.GetVariantSelection() == "Wave"
    # the reversed clip lives at 24 fps retimed into 30 fps time codes: frame 10 -> tc 12.5
    anim = UsdSkel.Animation(stage.GetPrimAtPath(prims.animations["Back Wave"]))
    times = anim.GetTranslationsAttr().GetTimeSamples()
    assert times[0] == pytest.approx(12.5) and len(times) == 40


def test_rigid_mesh_constant_binding() -> None:
    rig = validate_rig(make_humanoid(frames=10).rig)
    head = rig.skeleton.names.index("mixamorig:Head")
    hat = Mesh("Hat", np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0.0]]), np.array([3], np.int32),
               np.array([0, 1, 2], np.int32), np.full((3, 1), head, np.int32), np.ones((3, 1)),
               geom_bind=rig.skeleton.bind_world[head], rigid_joint=head)
    rig = replace(rig, meshes=[*rig.meshes, hat])
    stage = Usd.Stage.CreateInMemory()
    prims = author_rig(stage, rig, "Robot")
    query = UsdSkel.BindingAPI(stage.GetPrimAtPath(prims.meshes[1]))
    assert query.GetJointIndicesPrimvar().GetInterpolation() == "constant"
    assert validate_stage(stage) == []
    assert max_skinning_error(rig, stage) < 1e-5 * rig.height()


def test_write_is_atomic_and_checks_suffix(tmp_path: Path) -> None:
    rig = validate_rig(make_humanoid(frames=3).rig)
    out = tmp_path / "deep" / "rig.usdc"
    write_rig(rig, out)
    assert out.exists() and [p.name for p in out.parent.iterdir()] == ["rig.usdc"]
    stage = Usd.Stage.Open(str(out))
    assert stage.GetDefaultPrim().IsA(UsdSkel.Root)
    with pytest.raises(CapfitError) as err:
        write_rig(rig, tmp_path / "rig.obj")
    assert err.value.code == "USD_WRITE_FAILED"
    assert not (tmp_path / "rig.obj").exists()


def test_write_into_unwritable_folder_is_coded(tmp_path: Path) -> None:
    rig = validate_rig(make_humanoid(frames=3).rig)
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(CapfitError) as err:
        write_rig(rig, blocker / "rig.usda")
    assert err.value.code == "USD_WRITE_FAILED"
