"""QA plausibility (issue 11): a character lying down (QA_ORIENTATION), an unusual size
(QA_UNUSUAL_SIZE), a capsule too big for the body (QA_CAPSULE_OVERSIZE); none of them on the
standing synthetic humanoid or on the shared rigs standing correctly."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import shared_rig

from worker.core import transforms as tf
from worker.core.fitting import FitOptions, PartSpec, fit_rig
from worker.core.qa.evaluate import evaluate as evaluate_qa
from worker.core.qa.plausibility import plausibility
from worker.core.qa.results import QAResult
from worker.core.qa.settings import QASettings
from worker.core.rig import Rig, validate_rig
from worker.core.synthetic import make_humanoid
from worker.exchange.glb_export import build_glb
from worker.pipeline.fit import FitRequest, fit_asset, resolve_parts
from worker.pipeline.load import load_normalized

NEW = {"QA_ORIENTATION", "QA_UNUSUAL_SIZE", "QA_CAPSULE_OVERSIZE"}


def turned(rig: Rig, matrix: np.ndarray) -> Rig:
    """``rig`` with rig space turned by the (4, 4) ``matrix`` (no animation to carry)."""
    assert not rig.animations
    skel = rig.skeleton
    rest = skel.rest_local.copy()
    roots = skel.parents < 0
    rest[roots] = matrix @ rest[roots]
    skeleton = replace(skel, bind_world=matrix @ skel.bind_world, rest_local=rest)
    meshes = [replace(m, geom_bind=matrix @ m.geom_bind) for m in rig.meshes]
    return replace(rig, skeleton=skeleton, meshes=meshes)


def rotation(axis: str, degrees: float) -> np.ndarray:
    """(4, 4) rotation about a rig axis."""
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    i, k = [(1, 2), (2, 0), (0, 1)]["XYZ".index(axis)]
    m = np.eye(4)
    m[i, i], m[i, k], m[k, i], m[k, k] = c, -s, s, c
    return m


def humanoid(scale: float = 1.0) -> Rig:
    return validate_rig(make_humanoid(scale=scale, frames=0).rig)


def evaluate(rig: Rig, **part_changes: dict) -> tuple[list, QAResult]:
    parts, _, _ = resolve_parts(rig, FitRequest(Path("synthetic.usda"), Path("/nonexistent")))
    parts = [replace(p, **part_changes.get(p.name, {})) for p in parts]
    fits, issues = fit_rig(rig, parts, FitOptions(keep_members=True))
    assert not issues
    return fits, evaluate_qa(rig, fits, volume=False)


def codes(result: QAResult) -> list[str]:
    return [i.code for i in result.issues if i.code in NEW]


def test_the_standing_humanoid_raises_none_of_them() -> None:
    rig = humanoid()
    _, result = evaluate(rig)
    assert codes(result) == []
    figures = result.plausibility
    assert figures is not None and not figures.lying
    assert figures.size == pytest.approx(1.8, abs=0.02)
    spine = figures.spine
    assert spine is not None
    names = rig.skeleton.names
    assert (names[spine.hips], names[spine.chest]) == ("mixamorig:Hips", "mixamorig:Spine2")
    assert spine.tilt == pytest.approx(0.0, abs=1e-9)
    assert all(t < 15 for t in spine.limb_tilts) and len(spine.limb_tilts) == 2


@pytest.mark.parametrize(("axis", "degrees", "how"), [
    ("X", 90, "on its side or back"), ("X", -90, "on its side or back"),
    ("Z", 90, "on its side or back"), ("X", 180, "upside down")])
def test_a_lying_humanoid_is_flagged(axis: str, degrees: float, how: str) -> None:
    rig = turned(humanoid(), rotation(axis, degrees))
    fits, result = evaluate(rig)
    assert codes(result) == ["QA_ORIENTATION"]
    item = next(i for i in result.issues if i.code == "QA_ORIENTATION")
    assert item.severity.value == "warning"
    assert item.args["how"] == how
    assert item.pointer == "joint mixamorig:Hips, joint mixamorig:Spine2"
    assert result.plausibility is not None and result.plausibility.lying
    # The figures of the fit itself do not change with the turn: only the new check sees it.
    upright_fits, _ = evaluate(humanoid())
    assert [f.radius for f in fits] == pytest.approx([f.radius for f in upright_fits])


def test_a_standing_quadruped_is_not_lying() -> None:
    """A horizontal spine alone is not lying: the synthetic humanoid on all fours (the legs
    stay down, the spine and arms turned forward) passes."""
    rig = humanoid()
    skel = rig.skeleton
    hips = skel.index("mixamorig:Hips")
    pivot = skel.bind_world[hips, :3, 3]
    turn = np.eye(4)
    turn[:3, 3] = pivot
    turn = turn @ rotation("X", 80)
    back = np.eye(4)
    back[:3, 3] = -pivot
    turn = turn @ back
    upper = {j for j in range(skel.joint_count)
             if skel.index("mixamorig:Spine") in (j, *skel.ancestors(j))}
    bind = skel.bind_world.copy()
    bind[list(upper)] = turn @ bind[list(upper)]
    mesh = rig.meshes[0]
    moved = np.isin(mesh.joint_indices[:, 0], list(upper))
    points = mesh.points.copy()
    points[moved] = tf.transform_points(turn, points[moved])
    rig = replace(rig, skeleton=replace(skel, bind_world=bind),
                  meshes=[replace(mesh, points=points)])
    figures, found = plausibility(rig, [], QASettings())
    assert figures is not None and figures.spine is not None
    assert figures.spine.tilt == pytest.approx(80, abs=1e-6)
    assert found == [] and not figures.lying


@pytest.mark.parametrize(("scale", "fires"), [(100.0, True), (1.0, False), (0.02, True),
                                              (0.03, False), (10.0, False)])
def test_unusual_size(scale: float, fires: bool) -> None:
    rig = humanoid(scale)
    _, result = evaluate(rig)
    assert codes(result) == (["QA_UNUSUAL_SIZE"] if fires else [])
    if fires:
        item = next(i for i in result.issues if i.code == "QA_UNUSUAL_SIZE")
        assert item.severity.value == "info"
        assert float(item.args["size"]) == pytest.approx(1.8 * scale, rel=0.02)


def test_size_is_in_metres() -> None:
    """182 stage units of centimetres are a 1.82 m character."""
    rig = validate_rig(make_humanoid(meters_per_unit=0.01, frames=0).rig)
    assert rig.height() > 100
    _, result = evaluate(rig)
    assert codes(result) == []
    assert result.plausibility is not None
    assert result.plausibility.size == pytest.approx(1.8, abs=0.02)


def test_an_oversized_capsule_is_flagged() -> None:
    rig = humanoid()
    _, result = evaluate(rig, Spine={"fixed_radius": 0.6})
    assert codes(result) == ["QA_CAPSULE_OVERSIZE"]
    item = next(i for i in result.issues if i.code == "QA_CAPSULE_OVERSIZE")
    assert item.pointer == "part Spine" and item.args["part"] == "Spine"
    assert item.args["radius"] == "0.6" and item.args["share"] == "33%"
    spine = next(p for p in result.parts if p.part == "Spine")
    assert "QA_CAPSULE_OVERSIZE" in spine.codes and spine.severity == "warning"
    # Just under a quarter of the body's largest extent (1.81 m): no finding.
    _, result = evaluate(rig, Spine={"fixed_radius": 0.44})
    assert codes(result) == []
    # A profile can move the limit, per part too.
    fits, _ = fit_rig(rig, [PartSpec("Spine", rig.skeleton.index("mixamorig:Spine"),
                                     rig.skeleton.index("mixamorig:Spine1"), fixed_radius=0.6)])
    loose = QASettings.from_pairs([("Spine.capsule_radius_fraction_max", "0.4")])
    assert codes(evaluate_qa(rig, fits, loose, volume=False)) == []


def test_the_findings_reach_report_json(tmp_path: Path) -> None:
    """The lying, 100 times too big humanoid with a fat spine capsule (from an overrides
    file) through ``fit_asset``: the three codes are in report.json."""
    rig = turned(humanoid(100.0), rotation("X", 90))
    glb, _ = build_glb(rig, asset_name="giant")
    source = tmp_path / "giant.glb"
    source.write_bytes(glb)
    (tmp_path / "giant.capfit.yaml").write_text(
        "schema_version: 1\nparts:\n  Spine:\n    fixed_radius: 60\n")
    result = fit_asset(FitRequest(input_path=source, output_dir=tmp_path / "out" / "giant",
                                  previews=False, physics="none"))
    report = json.loads((tmp_path / "out" / "giant" / "report.json").read_text())
    found = {i["code"]: i for i in report["issues"] if i["code"] in NEW}
    assert set(found) == NEW, [i["code"] for i in report["issues"]]
    assert found["QA_UNUSUAL_SIZE"]["severity"] == "info"
    assert found["QA_ORIENTATION"]["severity"] == "warning"
    assert found["QA_CAPSULE_OVERSIZE"]["pointer"] == "part Spine"
    assert result.qa is not None and result.qa.plausibility is not None
    assert result.qa.plausibility.size == pytest.approx(180, rel=0.02)
    body = report["qa"]["body"]
    assert body["lying"] is True and body["up_axis"] == "Y"
    assert body["size_m"] == pytest.approx(180, rel=0.02)
    assert body["spine"]["hips"] == "mixamorig:Hips" and body["spine"]["chest"] == "mixamorig:Spine2"
    assert body["spine"]["tilt_deg"] == pytest.approx(90, abs=1e-3)
    assert report["qa"]["thresholds"]["size_max_m"] == 20


@pytest.mark.parametrize("name", ["mixamo_ybot.fbx", "Fox.glb", "quaternius_Stegosaurus.fbx",
                                  "tinyusdz_skintest-blender-4.1.usda"])
def test_shared_rigs_standing_correctly_are_not_lying(name: str) -> None:
    """Upright humanoid, standing quadrupeds (horizontal spines, legs down), a flat grid (no
    spine: two bones)."""
    rig = load_normalized(shared_rig(name))
    figures, found = plausibility(rig, [], QASettings())
    assert figures is not None and not figures.lying
    assert "QA_ORIENTATION" not in [i.code for i, _ in found]


@pytest.mark.parametrize(("name", "axis", "degrees"), [
    ("CesiumMan.glb", "X", -90),  # how it lay before the glTF ancestors fix (Z up read as Y up)
    ("mixamo_ybot.fbx", "Z", 90), ("Fox.glb", "Z", 90), ("quaternius_Stegosaurus.fbx", "X", 180)])
def test_shared_rigs_turned_over_are_lying(name: str, axis: str, degrees: float) -> None:
    rig = replace(load_normalized(shared_rig(name)), animations=[])
    figures, found = plausibility(turned(rig, rotation(axis, degrees)), [], QASettings())
    assert figures is not None and figures.lying
    assert [i.code for i, _ in found if i.code == "QA_ORIENTATION"] == ["QA_ORIENTATION"]
