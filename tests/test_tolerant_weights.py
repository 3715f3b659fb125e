"""Tolerant skin weights (issue 11): float-noise negative weights are clamped, vertices without
weight are bound rigidly and left out of fitting; real defects stay coded errors.

The inputs are crafted files: GLBs of the synthetic humanoid plus a 122-vertex hair mesh
(written by ``build_glb``, then weights patched in the binary chunk and re-packed with
``pack_glb``) and a UsdSkel ``.usda`` whose ``jointWeights`` are edited with usd-core.
"""

from __future__ import annotations

import json
import struct
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pxr import Usd, UsdSkel
from usd_checks import skel_binding

from worker.core import transforms as tf
from worker.core.fitting import FitOptions, PartSpec, fit_rig
from worker.core.rig import (
    NEGATIVE_WEIGHT_TOLERANCE,
    Mesh,
    Rig,
    nearest_joints,
    validate_rig,
)
from worker.core.synthetic import make_humanoid
from worker.exchange import load_rig
from worker.exchange.glb_export import build_glb, pack_glb
from worker.issues import CapfitError
from worker.pipeline.fit import FitRequest, FitResult, fit_asset
from worker.usd.skel import clip_time_codes, write_rig

HAIR_VERTICES = 122
LONELY = (0, 61)
"""The hair vertices left without weight in the crafted files."""


def hair_rig(frames: int = 6) -> Rig:
    """The synthetic humanoid plus ``Hair``: two rings of 61 points around the head, every
    vertex weighted 1 to ``mixamorig:Head``."""
    rig = make_humanoid(frames=frames).rig
    head = rig.skeleton.index("mixamorig:Head")
    theta = 2 * np.pi * np.arange(61) / 61
    rings = [np.stack([0.11 * np.cos(theta), np.full(61, y), 0.11 * np.sin(theta)], axis=1)
             for y in (1.70, 1.76)]
    points = np.concatenate(rings)
    a = np.arange(61)
    quads = np.stack([a, (a + 1) % 61, (a + 1) % 61 + 61, a + 61], axis=1)
    hair = Mesh(name="Hair", points=points,
                face_vertex_counts=np.full(len(quads), 4, dtype=np.int32),
                face_vertex_indices=quads.reshape(-1).astype(np.int32),
                joint_indices=np.full((HAIR_VERTICES, 1), head, dtype=np.int32),
                joint_weights=np.ones((HAIR_VERTICES, 1)))
    return replace(rig, meshes=[*rig.meshes, hair], source_path="<hair rig>")


# --------------------------------------------------------------------------------------------
# GLB crafting
# --------------------------------------------------------------------------------------------


def unpack_glb(data: bytes) -> tuple[dict[str, Any], bytearray]:
    json_len = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + json_len])
    bin_len = struct.unpack_from("<I", data, 20 + json_len)[0]
    start = 28 + json_len
    return doc, bytearray(data[start:start + bin_len])


def weight_rows(doc: dict[str, Any], binary: bytearray, mesh: str) -> tuple[int, np.ndarray]:
    """(byte offset, (n, 4) float32 copy) of a mesh's WEIGHTS_0 accessor."""
    prim = next(m for m in doc["meshes"] if m["name"] == mesh)["primitives"][0]
    acc = doc["accessors"][prim["attributes"]["WEIGHTS_0"]]
    view = doc["bufferViews"][acc["bufferView"]]
    assert acc["componentType"] == 5126 and view.get("byteStride", 16) == 16
    offset = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    rows = np.frombuffer(bytes(binary[offset:offset + 16 * acc["count"]]), dtype="<f4")
    return offset, rows.reshape(-1, 4).copy()


def crafted_glb(folder: Path, name: str, body: dict[int, list[float]] | None = None,
                hair_zero: tuple[int, ...] = (), hair_under_head: bool = True) -> Path:
    """The hair rig as GLB with body weight rows replaced and hair rows zeroed; the hair mesh
    node moved under the Head joint node (its transform is ignored: it is skinned)."""
    rig = hair_rig()
    glb, _ = build_glb(rig, asset_name=name)
    doc, binary = unpack_glb(glb)
    for mesh, edits in (("Body", body or {}), ("Hair", dict.fromkeys(hair_zero, [0.0] * 4))):
        offset, rows = weight_rows(doc, binary, mesh)
        for row, values in edits.items():
            rows[row] = values
        raw = rows.astype("<f4").tobytes()
        binary[offset:offset + len(raw)] = raw
    if hair_under_head:
        head = rig.skeleton.index("mixamorig:Head")
        hair_node = next(i for i, n in enumerate(doc["nodes"]) if n.get("name") == "Hair")
        doc["scenes"][0]["nodes"].remove(hair_node)
        doc["nodes"][head].setdefault("children", []).append(hair_node)
    path = folder / f"{name}.glb"
    path.write_bytes(pack_glb(doc, bytes(binary)))
    return path


def fit(path: Path, out: Path) -> FitResult:
    return fit_asset(FitRequest(input_path=path, output_dir=out / path.stem, previews=False))


def codes(result: FitResult) -> list[str]:
    return [i.code for i in result.issues]


# --------------------------------------------------------------------------------------------
# Negative weights
# --------------------------------------------------------------------------------------------


def test_float_noise_negative_weights_are_clamped_with_one_warning(tmp_path: Path) -> None:
    noise = {10: [1.000056, -5.6e-5, 0, 0], 200: [1.00001, -1e-5, 0, 0],
             300: [0.5, 0.5, -2e-6, 0]}
    path = crafted_glb(tmp_path, "noisy", body=noise)
    result = fit(path, tmp_path)
    assert result.ok, [i.line() for i in result.issues if i.severity == "error"]
    clamped = [i for i in result.issues if i.code == "SKIN_NEGATIVE_WEIGHT_CLAMPED"]
    assert len(clamped) == 1
    warning = clamped[0]
    assert warning.severity == "warning"
    assert warning.args["count"] == 3
    assert "-5.6e-05" in warning.message and "3 " in warning.message
    assert warning.pointer == "mesh Body vertex 10"
    body = result.rig.meshes[0]
    assert (body.joint_weights >= 0).all()
    assert np.allclose(body.joint_weights.sum(axis=1), 1)
    report = json.loads((result.output_dir / "report.json").read_text())
    assert [i["code"] for i in report["issues"]].count("SKIN_NEGATIVE_WEIGHT_CLAMPED") == 1


def test_a_real_negative_weight_stays_an_error_with_its_accessor(tmp_path: Path) -> None:
    path = crafted_glb(tmp_path, "negative", body={10: [1.002, -2e-3, 0, 0]})
    with pytest.raises(CapfitError) as err:
        load_rig(path, isolate=False)
    assert err.value.code == "SKIN_NEGATIVE_WEIGHT"
    assert err.value.issue.pointer == "/meshes/0/primitives/0/attributes/WEIGHTS_0"
    assert err.value.issue.args["vertex"] == 10
    assert err.value.issue.args["value"] == pytest.approx(-2e-3)
    with pytest.raises(CapfitError) as err:  # the whole job too, no output folder
        fit(path, tmp_path)
    assert err.value.code == "SKIN_NEGATIVE_WEIGHT"
    assert not (tmp_path / "negative").exists()


@pytest.mark.parametrize(("value", "ok"), [(-NEGATIVE_WEIGHT_TOLERANCE, True),
                                           (-NEGATIVE_WEIGHT_TOLERANCE * 1.01, False)])
def test_the_tolerance_is_the_boundary(value: float, ok: bool) -> None:
    rig = make_humanoid(frames=0).rig
    mesh = rig.meshes[0]
    wts = mesh.joint_weights.copy()
    wts[7] = [1 - value, value]
    bad = replace(rig, meshes=[replace(mesh, joint_weights=wts)])
    if ok:
        out = validate_rig(bad)
        assert [n.code for n in out.notes][:1] == ["SKIN_NEGATIVE_WEIGHT_CLAMPED"]
        assert out.meshes[0].joint_weights[7].tolist() == [1.0, 0.0]
    else:
        with pytest.raises(CapfitError) as err:
            validate_rig(bad)
        assert err.value.code == "SKIN_NEGATIVE_WEIGHT"
        assert err.value.issue.pointer == "mesh Body vertex 7"


# --------------------------------------------------------------------------------------------
# Unweighted vertices
# --------------------------------------------------------------------------------------------


def _hair_offset(rig: Rig) -> int:
    names = [m.name for m in rig.meshes]
    return sum(m.vertex_count for m in rig.meshes[:names.index("Hair")])


def _check_unweighted_fit(result: FitResult) -> None:
    """Fitted; one warning with count 2; the lonely vertices on Head with weight 1, in no
    part's members (the other hair vertices are the HeadTop part's)."""
    assert result.ok, [i.line() for i in result.issues if i.severity == "error"]
    found = [i for i in result.issues if i.code == "SKIN_UNWEIGHTED_VERTICES"]
    assert len(found) == 1 and found[0].args["count"] == 2
    assert found[0].severity == "warning" and "'mixamorig:Head'" in found[0].message
    rig = result.rig
    hair = next(m for m in rig.meshes if m.name == "Hair")
    head = rig.skeleton.index("mixamorig:Head")
    assert hair.unweighted is not None and np.flatnonzero(hair.unweighted).tolist() == list(LONELY)
    assert hair.joint_indices[list(LONELY), 0].tolist() == [head, head]
    assert hair.joint_weights[list(LONELY), 0].tolist() == [1.0, 1.0]
    offset = _hair_offset(rig)
    lonely = {offset + v for v in LONELY}
    members = {f.part: set(np.asarray(f.member_vertices).tolist()) for f in result.fits}
    assert all(not (m & lonely) for m in members.values()), {
        p: sorted(m & lonely) for p, m in members.items() if m & lonely}
    other_hair = set(range(offset, offset + HAIR_VERTICES)) - lonely
    # The hair is above the Head joint: the skull part's (Head -> HeadTop_End), not the
    # Neck -> Head part's, whose segment it lies beyond.
    assert other_hair <= members["HeadTop"]
    assert not other_hair & members["Head"]


def _check_lonely_follow_head(result: FitResult) -> None:
    """UsdSkel's skinning of the written stage moves the lonely vertices rigidly with Head."""
    rig = result.rig
    stage = Usd.Stage.Open(str(result.output_dir / f"{result.output_dir.name}.usda"))
    skel_query, binding = skel_binding(stage)
    target = next(q for q in binding.GetSkinningTargets() if q.GetPrim().GetName() == "Hair")
    hair = next(m for m in rig.meshes if m.name == "Hair")
    head = rig.skeleton.index("mixamorig:Head")
    anim = rig.animations[0]
    times = clip_time_codes(anim, float(anim.fps))
    bind_pts = hair.bind_points()[list(LONELY)]
    world = anim.world_matrices(rig.skeleton.parents)
    moved = 0.0
    for frame in range(anim.frame_count):
        time = Usd.TimeCode(float(times[frame]))
        xforms = skel_query.ComputeSkinningTransforms(time)
        points = target.GetPrim().GetAttribute("points").Get(time)
        assert target.ComputeSkinnedPoints(xforms, points, time)
        got = np.array(points, dtype=np.float64)[list(LONELY)]
        rigid = world[frame, head] @ tf.invert_affine(rig.skeleton.bind_world[head])
        expected = tf.transform_points(rigid, bind_pts)
        assert np.abs(got - expected).max() < 1e-5
        moved = max(moved, float(np.abs(expected - bind_pts).max()))
    assert moved > 1e-3, "the clip does not move the head: the check proves nothing"


def test_two_unweighted_hair_vertices_glb(tmp_path: Path) -> None:
    path = crafted_glb(tmp_path, "hair", hair_zero=LONELY)
    rig = load_rig(path, isolate=False)
    hair = next(m for m in rig.meshes if m.name == "Hair")
    assert hair.parent_joint == rig.skeleton.index("mixamorig:Head")  # the node's parent
    result = fit(path, tmp_path)
    _check_unweighted_fit(result)
    _check_lonely_follow_head(result)


def crafted_usda(folder: Path, name: str, zero_rows: tuple[int, ...]) -> Path:
    """The hair rig as a UsdSkel stage with the hair's jointWeights rows set to 0."""
    path = folder / f"{name}.usda"
    write_rig(hair_rig(), path)
    stage = Usd.Stage.Open(str(path))
    prim = next(p for p in stage.Traverse() if p.GetName() == "Hair")
    primvar = UsdSkel.BindingAPI(prim).GetJointWeightsPrimvar()
    assert primvar.GetInterpolation() == "vertex" and primvar.GetElementSize() == 1
    weights = np.array(primvar.Get(), dtype=np.float32)
    weights[list(zero_rows)] = 0.0
    primvar.Set(weights.tolist())
    stage.Save()
    return path


def test_two_unweighted_hair_vertices_usd(tmp_path: Path) -> None:
    path = crafted_usda(tmp_path, "hair_usd", LONELY)
    rig = load_rig(path, isolate=False)
    hair = next(m for m in rig.meshes if m.name == "Hair")
    assert hair.parent_joint is None  # UsdSkel joints are no prims: the nearest joint is used
    result = fit(path, tmp_path)
    _check_unweighted_fit(result)
    _check_lonely_follow_head(result)


def test_mostly_unweighted_mesh_stays_an_error(tmp_path: Path) -> None:
    zero = tuple(range(86))  # 70 % of 122
    for path in (crafted_glb(tmp_path, "bald", hair_zero=zero),
                 crafted_usda(tmp_path, "bald_usd", zero)):
        with pytest.raises(CapfitError) as err:
            fit(path, tmp_path)
        assert err.value.code == "SKIN_ZERO_WEIGHTS", path
        assert err.value.issue.pointer == "mesh Hair vertex 0"
        assert err.value.issue.args == {"count": 86, "total": HAIR_VERTICES}
        assert not (tmp_path / path.stem).exists()


@pytest.mark.parametrize(("count", "ok"), [(61, True), (62, False)])
def test_more_than_half_is_the_boundary(count: int, ok: bool) -> None:
    rig = hair_rig(frames=0)
    hair = rig.meshes[1]
    wts = hair.joint_weights.copy()
    wts[:count] = 0
    bad = replace(rig, meshes=[rig.meshes[0], replace(hair, joint_weights=wts)])
    if ok:
        out = validate_rig(bad)
        assert out.meshes[1].unweighted is not None and out.meshes[1].unweighted.sum() == count
    else:
        with pytest.raises(CapfitError) as err:
            validate_rig(bad)
        assert err.value.code == "SKIN_ZERO_WEIGHTS"


def test_without_a_parent_joint_each_vertex_takes_its_nearest_deforming_joint() -> None:
    """Nearest among the joints that deform the mesh: a hand vertex goes to the hand even
    though the end joint ``LeftHandMiddle1`` (which deforms nothing) is nearer."""
    rig = make_humanoid(frames=0).rig
    skel = rig.skeleton
    body = rig.meshes[0]
    pos = skel.bind_positions()
    hand, tip = skel.index("mixamorig:LeftHand"), skel.index("mixamorig:LeftHandMiddle1")
    foot = skel.index("mixamorig:LeftFoot")
    points = body.points.copy()
    points[[0, 1]] = [pos[tip] + [0.005, 0, 0], pos[foot] + [0, 0.01, 0]]
    wts = body.joint_weights.copy()
    wts[[0, 1]] = 0
    out = validate_rig(replace(rig, meshes=[replace(body, points=points, joint_weights=wts)]))
    mesh = out.meshes[0]
    assert mesh.joint_indices[[0, 1], 0].tolist() == [hand, foot]
    note = next(n for n in out.notes if n.code == "SKIN_UNWEIGHTED_VERTICES")
    assert note.args["count"] == 2 and note.pointer == "mesh Body vertex 0"
    assert nearest_joints(points[[0]], pos, np.arange(skel.joint_count)).tolist() == [tip]


def test_unweighted_vertices_are_no_members_of_any_part() -> None:
    """Fitting on the rig itself (no files): with ``any`` and ``dominant`` membership."""
    rig = hair_rig(frames=0)
    hair = rig.meshes[1]
    wts = hair.joint_weights.copy()
    wts[list(LONELY)] = 0
    # The lonely vertices far out: were they members, the Head capsule's p90 would show it.
    points = hair.points.copy()
    points[list(LONELY)] *= [3.0, 1.0, 3.0]
    out = validate_rig(replace(rig, meshes=[rig.meshes[0],
                                            replace(hair, points=points, joint_weights=wts)]))
    skel = out.skeleton
    head, top = skel.index("mixamorig:Head"), skel.index("mixamorig:HeadTop_End")
    parts = [PartSpec("Head", head, top, membership=mode) for mode in ("any", "dominant")]
    parts[1] = replace(parts[1], name="HeadDominant")
    fits, issues = fit_rig(out, parts, FitOptions(keep_members=True))
    assert not issues
    offset = out.meshes[0].vertex_count
    for f in fits:
        members = set(np.asarray(f.member_vertices).tolist())
        assert not members & {offset + v for v in LONELY}, f.part
        assert f.outside_max < 0.05
