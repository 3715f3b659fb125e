"""Every real rig in ../shared/rigs: import, convert, validate, skin round trip, fit.

Skipped with a reason when ../shared is absent. The importers' own tests compare each rig
with its source library (ufbx skinning, glTF LBS, UsdSkel); here the written stage is read back
with usd-core and compared with the imported rig.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import shared_rig, shared_rigs_with_suffix
from fit_checks import (
    check_colliders_match_report,
    max_baked_error,
    max_collider_follow_error,
    open_asset,
    validation_errors,
)
from pxr import Usd
from usd_checks import max_bind_joint_error, max_skinning_error

from worker.issues import Severity
from worker.pipeline.fit import FitRequest, fit_asset
from worker.pipeline.load import load_normalized
from worker.profiles.library import load_types
from worker.usd.skel import write_rig

RIGS = shared_rigs_with_suffix(".fbx", ".glb", ".gltf", ".usd", ".usda", ".usdc", ".usdz")

# Rigs a shipped profile covers, and the profile auto choice must pick.
FITTED = {
    "mixamo_ybot.fbx": "mixamo",
    "mixamo_Michelle.glb": "mixamo",
    "quaternius_AnimatedHuman.fbx": "mixamo_noprefix",
    "AnimLabSimpleMale.usd": "mixamo_noprefix",
    "AnimLabSimpleMale.fbx": "mixamo_noprefix",
    "ufbx_maya_kenney_character_7700_binary.fbx": "mixamo_noprefix",
    "mannequiny.glb": "ue_mannequin",
    "Fox.glb": "fox",
    "quaternius_Stegosaurus.fbx": "stegosaurus",
}


@pytest.mark.shared
@pytest.mark.parametrize("name", RIGS)
def test_convert_round_trip(name: str, tmp_path: Path) -> None:
    path = shared_rig(name)
    rig = load_normalized(path)
    out = tmp_path / f"{path.stem}.usdc"
    write_rig(rig, out)
    stage = Usd.Stage.Open(str(out))
    assert validation_errors(stage) == []
    height = rig.height()
    assert height > 0
    assert max_bind_joint_error(rig, stage) < 1e-6 * height
    assert max_skinning_error(rig, stage, samples=3) < 1e-4 * height


@pytest.mark.shared
@pytest.mark.parametrize("name", sorted(FITTED) if RIGS[0] != "<shared rigs absent>" else RIGS)
def test_fit_shared_rig(name: str, tmp_path: Path) -> None:
    path = shared_rig(name)
    result = fit_asset(FitRequest(input_path=path, output_dir=tmp_path / path.stem, bake=True))
    report = result.report
    assert report.profile.name == FITTED[name], report.profile.reason
    errors = [i.line() for i in result.issues if i.severity is Severity.ERROR]
    assert errors == []
    required = set(load_types()[report.profile.character_type])
    assert required <= {c.part for c in report.colliders}
    height = report.stage.height
    for collider in report.colliders:
        assert 0 < collider.radius < height, collider.part
        assert collider.vertex_count > 0
    stage, report_json = open_asset(tmp_path / path.stem)
    assert validation_errors(stage) == []
    check_colliders_match_report(stage, report_json)
    if result.rig.animations:
        assert max_collider_follow_error(stage, result.rig, samples=3) < 1e-6
        assert max_baked_error(tmp_path / path.stem, report_json, result.rig) < 1e-6
