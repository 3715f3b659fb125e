"""Fit-quality metrics (worker/core/qa/): known answers on the synthetic humanoid and on
hand-built rigs, the geometry against brute force, and every collider of the real rigs."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tests.support import shared_rig, shared_rigs_with_suffix
from worker.core.fitting import FitOptions, PartSpec, fit_rig
from worker.core.geometry import (
    capsule_endpoints,
    capsule_volume,
    point_segment_distances,
    segment_segment_distance,
)
from worker.core.precision import stored_animations
from worker.core.qa.blas import _blas_threads, single_thread_blas
from worker.core.qa.coverage import outside_rows, surface_outside, worst_key
from worker.core.qa.evaluate import evaluate
from worker.core.qa.motion import _rigid_distances, _sole_joints, frame_budget, sample_frames
from worker.core.qa.overlaps import adjacency, collider_transforms, non_adjacent_pairs
from worker.core.qa.results import Outside, QAResult
from worker.core.qa.settings import QASampling, QASettings, QAThresholds
from worker.core.qa.sides import is_left, mirror_name
from worker.core.qa.volume import (
    _group_by_key,
    _surface_columns,
    _surface_samples,
    _voxelize_columns,
    _voxelize_samples,
    bind_solids,
    closed_volume,
    mesh_volume,
    voxel_volume,
    voxelize,
)
from worker.core.rig import Animation, Mesh, Rig, build_skeleton, triangles
from worker.core.skinning import BlendMatrix, skin_frame, skin_points, skin_points_batch, skin_poses
from worker.core.synthetic import make_humanoid
from worker.issues import Severity
from worker.pipeline.fit import FitRequest, resolve_parts
from worker.pipeline.load import load_normalized
from worker.profiles.csv_io import parse_profile

KEEP = FitOptions(keep_members=True)


@pytest.fixture(scope="module")
def synthetic():
    return make_humanoid(frames=30)


def _parts(rig: Rig, **changes: dict) -> list[PartSpec]:
    parts, _, _ = resolve_parts(rig, FitRequest(Path("synthetic.usda"), Path("/nonexistent")))
    return [replace(p, **changes.get(p.name, {})) for p in parts]


def _evaluate(rig: Rig, parts: list[PartSpec], settings: QASettings | None = None,
              **kwargs) -> tuple[list, QAResult]:
    fits, _ = fit_rig(rig, parts, KEEP)
    return fits, evaluate(rig, fits, settings, **kwargs)


def _codes(result: QAResult, part: str) -> set[str]:
    return {i.code for i in result.issues
            if part in (i.args.get("part"), i.args.get("other"))}


# --------------------------------------------------------------------------------------------
# Known answers on the synthetic humanoid (cylinders of known radius, rigid weights)
# --------------------------------------------------------------------------------------------


def test_well_fitted_synthetic_rig_has_no_warnings(synthetic) -> None:
    fits, result = _evaluate(synthetic.rig, _parts(synthetic.rig))
    assert result.severity == "ok", [i.line() for i in result.issues]
    assert [p.part for p in result.parts] == [f.part for f in fits]
    assert all(p.severity == "ok" and p.codes == [] for p in result.parts)
    # Mirrored parts of the symmetric rig: ratios exactly 1.
    assert {s.left for s in result.symmetry} >= {"LeftArm", "LeftHips", "LeftFoot"}
    for sym in result.symmetry:
        assert sym.radius_ratio == pytest.approx(1.0, abs=1e-12)
        assert sym.length_ratio == pytest.approx(1.0, abs=1e-12)


def test_perfect_cylinder_limb_has_no_outside_distance(synthetic) -> None:
    """The arm's own vertices lie exactly on a cylinder around the bone: with `cover` every
    figure is ~0, at bind pose and on every sampled frame (the weights are rigid)."""
    rig = synthetic.rig
    parts = _parts(rig, LeftArm={"membership": "dominant", "radius_mode": "cover"},
                   RightArm={"radius_mode": "cover"})
    _, result = _evaluate(rig, parts)
    by = {p.part: p for p in result.parts}
    arm = by["LeftArm"]
    radius = synthetic.radii["mixamorig:LeftArm"]
    assert arm.bind.radius == pytest.approx(radius, rel=1e-12)
    assert arm.bind.inside_fraction == 1.0
    assert arm.bind.p90 == pytest.approx(0.0, abs=1e-12)
    assert arm.bind.max == pytest.approx(0.0, abs=1e-12)
    assert arm.animation is not None and arm.animation_clip == "Wave"
    # float32 skinning: ~1e-6 relative noise on a rigid motion.
    assert arm.animation.outside.max_rel < 1e-4
    assert arm.animation.outside.inside_fraction == 1.0
    # `any` membership + cover 0.95: the p90 is inside by construction.
    assert by["RightArm"].bind.p90 == pytest.approx(0.0, abs=1e-12)
    assert by["RightArm"].bind.inside_fraction >= 0.95


def test_shrunk_radius_is_flagged(synthetic) -> None:
    rig = synthetic.rig
    _, result = _evaluate(rig, _parts(rig, LeftArm={"radius_scale": 0.5}))
    by = {p.part: p for p in result.parts}
    arm = by["LeftArm"]
    assert arm.bind.inside_fraction == 0.0
    # The arm's own vertices (segment membership) at r, capsule at r / 2: every one sticks
    # out exactly one capsule radius, not far enough for QA_OUTSIDE_FAR (4.5 radii).
    assert arm.bind.p50_rel == pytest.approx(1.0, rel=1e-9)
    assert arm.bind.p90_rel == pytest.approx(1.0, rel=1e-9)
    assert {"QA_LOW_COVERAGE", "QA_ASYMMETRIC"} <= set(arm.codes)
    assert "QA_OUTSIDE_FAR" not in arm.codes
    assert "QA_CAPSULE_MISSES_PART" not in arm.codes
    assert arm.severity == "warning"
    # The asymmetric pair is blamed on the side with its own findings.
    assert by["RightArm"].severity == "ok" and by["RightArm"].codes == []
    assert any(i.code == "QA_ASYMMETRIC" and i.args["other"] == "RightArm" for i in result.issues)
    assert by["LeftElbow"].severity == "ok"
    sym = next(s for s in result.symmetry if s.left == "LeftArm")
    assert sym.radius_ratio == pytest.approx(0.5, rel=1e-12)


def test_displaced_capsule_is_an_error(synthetic) -> None:
    rig = synthetic.rig
    _, result = _evaluate(rig, _parts(rig, LeftElbow={"offset": (0.0, 0.5, 0.0)}))
    elbow = next(p for p in result.parts if p.part == "LeftElbow")
    assert elbow.codes[0] == "QA_CAPSULE_MISSES_PART"
    assert "QA_LOW_COVERAGE" not in elbow.codes  # the error says it all
    assert elbow.severity == "error" and result.severity == "error"


def test_one_capsule_changing_leaves_the_others_outside_shares_alone(synthetic) -> None:
    # The voxel grid is the mesh's: a capsule growing past the body (here the head, above
    # the crown) must not move the cells the other capsules and the mesh volume are counted on.
    rig = synthetic.rig
    _, before = _evaluate(rig, _parts(rig), animations=[])
    _, after = _evaluate(rig, _parts(rig, Head={"radius_scale": 8.0}), animations=[])
    assert before.volume is not None and after.volume is not None
    assert after.volume.mesh.volume == before.volume.mesh.volume
    was = {p.part: p.outside_mesh for p in before.parts}
    now = {p.part: p.outside_mesh for p in after.parts}
    assert now["Head"] is not None and was["Head"] is not None and now["Head"] > was["Head"]
    assert {k: v for k, v in now.items() if k != "Head"} == \
        {k: v for k, v in was.items() if k != "Head"}


def test_fat_capsule_overlaps_and_sticks_out_of_the_mesh(synthetic) -> None:
    rig = synthetic.rig
    _, result = _evaluate(rig, _parts(rig, LeftHips={"radius_scale": 4.0}))
    by = {p.part: p for p in result.parts}
    overlap = next(i for i in result.issues if i.code == "QA_OVERLAP"
                   and {i.args["part"], i.args["other"]} == {"LeftHips", "RightHips"})
    assert float(overlap.args["depth_rel"]) > 1.5
    # The overlap counts against the larger capsule only.
    assert "QA_OVERLAP" in by["LeftHips"].codes and "QA_OVERLAP" not in by["RightHips"].codes
    assert "QA_CAPSULE_OUTSIDE_MESH" in by["LeftHips"].codes
    assert by["LeftHips"].outside_mesh is not None and by["LeftHips"].outside_mesh > 0.6
    assert by["RightHips"].outside_mesh is not None and by["RightHips"].outside_mesh < 0.3
    assert result.overlaps[0].rel == max(o.rel for o in result.overlaps)


def test_missing_parts(synthetic) -> None:
    rig = synthetic.rig
    parts = [p for p in _parts(rig) if p.name not in ("RightHand", "Neck")]
    _, result = _evaluate(rig, parts, requested=[p.name for p in parts] + ["Neck"],
                          required=["Neck", "Head"], missing_reasons={"Neck": "FIT_NO_VERTICES"})
    missing = {m.part: m for m in result.missing}
    assert missing["Neck"].reason == "FIT_NO_VERTICES" and missing["Neck"].required
    assert "mirror of LeftHand" in missing["RightHand"].reason
    assert not missing["RightHand"].required
    assert {i.args["part"] for i in result.issues if i.code == "QA_MISSING_PART"} == {
        "Neck", "RightHand"}


def test_profile_thresholds_apply(synthetic) -> None:
    text = ("# type: Humanoid\n# qa.inside_fraction_min: 0.9\n# qa.LeftArm.inside_fraction_min: 0\n"
            "Part Name,HeadBone,TailBone\nLeftArm,mixamorig:LeftArm,mixamorig:LeftForeArm\n"
            "RightArm,mixamorig:RightArm,mixamorig:RightForeArm\n")
    profile = parse_profile(text, "t", types={"Humanoid": ()})
    assert profile.issues == ()
    assert dict(profile.qa) == {"inside_fraction_min": 0.9, "LeftArm.inside_fraction_min": 0.0}
    settings = QASettings.from_pairs(profile.qa)
    assert settings.of("RightArm").inside_fraction_min == 0.9
    assert settings.of("LeftArm").inside_fraction_min == 0.0
    rig = synthetic.rig
    # Seed membership: the forearm's vertices are members too, so only about half of them
    # are inside (with segment membership every arm vertex is on the capsule).
    parts = [replace(p, membership="seed") for p in _parts(rig)
             if p.name in ("LeftArm", "RightArm")]
    _, result = _evaluate(rig, parts, settings)
    flagged = {i.args["part"] for i in result.issues if i.code == "QA_LOW_COVERAGE"}
    assert flagged == {"RightArm"}


@pytest.mark.parametrize(("line", "why"), [
    ("# qa.inside_fraction_mni: 0.4", "unknown threshold"),
    ("# qa.inside_fraction_min: 1.5", "fraction"),
    ("# qa.volume_ratio_max: many", "not a number"),
    ("# qa.Head.volume_ratio_max: 2", "per part"),
    ("# qa.frames_per_clip: 0", "at least one frame"),
])
def test_bad_profile_thresholds_are_syntax_errors(line: str, why: str) -> None:
    text = f"Part Name,HeadBone,TailBone\n{line}\nHead,Neck,Head\n"
    profile = parse_profile(text, "t", "t.csv", types={})
    assert [i.code for i in profile.issues] == ["PROFILE_SYNTAX"]
    assert profile.issues[0].pointer == "line 2" and why in profile.issues[0].message
    assert profile.qa == ()


# --------------------------------------------------------------------------------------------
# Animation on a hand-built rig: known motion, known answers
# --------------------------------------------------------------------------------------------


def _two_sticks(frames: int = 11) -> tuple[Rig, list[PartSpec]]:
    """Two vertical sticks (roots A at x=0 and B at x=2, 1 unit long, radius 0.1 cylinders).
    Over the clip, B slides onto A, and a third joint C (carrying half the weight of A's
    vertices) moves 0.4 along +Z."""
    names = ["A", "A_end", "B", "B_end", "C"]
    parents = [-1, 0, -1, 2, -1]
    pos = np.array([[0, 0, 0], [0, 1, 0], [2, 0, 0], [2, 1, 0], [0, 0, 0]], dtype=float)
    rest = np.tile(np.eye(4), (5, 1, 1))
    for j, p in enumerate(parents):
        rest[j, :3, 3] = pos[j] - (pos[p] if p >= 0 else 0)
    skel, _, _ = build_skeleton(names, parents, rest, None)
    theta = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ring = 0.1 * np.stack([np.cos(theta), np.zeros(16), np.sin(theta)], axis=1)
    heights = np.linspace(0.1, 0.9, 9)
    stick = (ring[None] + heights[:, None, None] * np.array([0, 1, 0])).reshape(-1, 3)
    points = np.concatenate([stick, stick + np.array([2, 0, 0])])
    n = len(stick)
    idx = np.zeros((2 * n, 2), dtype=np.int32)
    wts = np.zeros((2 * n, 2))
    idx[:n] = [0, 4]
    wts[:n] = [0.5, 0.5]
    idx[n:, 0], wts[n:, 0] = 2, 1.0
    mesh = Mesh("sticks", points, np.zeros(0, dtype=np.int32), np.zeros(0, dtype=np.int32),
                idx, wts)
    t = np.linspace(0, 1, frames)
    translations = np.repeat(rest[None, :, :3, 3], frames, axis=0)
    translations[:, 2, 0] = 2 - 2 * t  # B slides onto A
    translations[:, 4, 2] = 0.4 * t  # C drags half of A's vertices along +Z
    rotations = np.tile([0.0, 0.0, 0.0, 1.0], (frames, 5, 1))
    anim = Animation("slide", 10.0, 1.0, translations, rotations, np.ones((frames, 5, 3)))
    rig = Rig(skel, [mesh], [anim], source_path="<sticks>")
    parts = [PartSpec("A", 0, 1, radius_mode="max"), PartSpec("B", 2, 3, radius_mode="max")]
    return rig, parts


def test_animation_overlap_and_drift_on_known_motion() -> None:
    rig, parts = _two_sticks()
    settings = QASettings(replace(QAThresholds(), animation_overlap_rel_max=1.0))
    fits, result = _evaluate(rig, parts, settings, animations=rig.animations, volume=False)
    assert [f.radius for f in fits] == pytest.approx([0.1, 0.1])
    assert result.overlaps == []  # 2 apart at bind
    (clip,) = result.clips
    assert clip.sampled_frames == [1.0 + k for k in range(11)]
    # Last frame: B coincides with A -> depth = r + r, relative 2.
    worst = clip.worst_overlap
    assert worst is not None and (worst.a, worst.b) == ("A", "B")
    assert worst.frame == 11.0 and worst.rel == pytest.approx(2.0, abs=1e-6)
    assert worst.depth == pytest.approx(0.2, abs=1e-6)
    assert any(i.code == "QA_ANIMATION_OVERLAP" for i in result.issues)
    # A's vertices move 0.2 along +Z (half of C's 0.4) while A's capsule stays: on the last
    # frame the ring point farthest along +Z is 0.3 from the axis, 0.2 = 2 radii outside.
    a = next(p for p in result.parts if p.part == "A")
    assert a.animation is not None and a.animation.frame == 11.0
    assert a.animation.outside.max == pytest.approx(0.2, abs=1e-5)
    assert a.animation.outside.inside_fraction < 0.5
    assert "QA_ANIMATION_OUTSIDE" in a.codes
    b = next(p for p in result.parts if p.part == "B")
    assert b.animation is not None and b.animation.outside.max < 1e-5  # B is rigid


def test_blend_matrix_matches_skin_points(synthetic) -> None:
    rig = make_humanoid(blend=0.4, frames=12).rig
    anim = rig.animations[0]
    world = anim.world_matrices(rig.skeleton.parents)
    mesh = rig.meshes[0]
    got = skin_points_batch(mesh.bind_points(), mesh.joint_indices, mesh.joint_weights,
                               world @ np.linalg.inv(rig.skeleton.bind_world))
    for f in (0, 5, 11):
        ref = skin_points(mesh, rig.skeleton, world[f])
        assert np.abs(got[f] - ref).max() < 1e-12
    f32 = BlendMatrix(mesh.bind_points(), mesh.joint_indices, mesh.joint_weights,
                         np.float32).skin(world @ np.linalg.inv(rig.skeleton.bind_world))
    assert np.abs(f32 - got).max() < 1e-5 * rig.height()
    columns = BlendMatrix(mesh.bind_points(), mesh.joint_indices, mesh.joint_weights).skin_columns(
        world @ np.linalg.inv(rig.skeleton.bind_world))
    assert np.array_equal(columns.transpose(2, 0, 1), got)


def test_collider_transforms_match_the_usd_writer(synthetic) -> None:
    from worker.usd.colliders import collider_world_transforms

    rig = synthetic.rig
    fits, _ = fit_rig(rig, _parts(rig))
    anim = stored_animations(rig)[0]
    world = anim.world_matrices(rig.skeleton.parents)
    assert np.array_equal(collider_transforms(rig, fits, world),
                          collider_world_transforms(rig.skeleton, fits, anim))


# --------------------------------------------------------------------------------------------
# Geometry helpers
# --------------------------------------------------------------------------------------------


def _brute_segment_distance(p0, p1, q0, q1, n: int = 801) -> float:
    s = np.linspace(0, 1, n)
    a = p0 + s[:, None] * (p1 - p0)
    b = q0 + s[:, None] * (q1 - q0)
    # Refine: distance of each sample of one segment to the other segment, exactly.
    def point_seg(pts, u, v):
        d = v - u
        t = np.clip((pts - u) @ d / max(d @ d, 1e-300), 0, 1)
        return np.linalg.norm(pts - u - t[:, None] * d, axis=1).min()
    return min(point_seg(a, q0, q1), point_seg(b, p0, p1))


def test_segment_segment_distance_against_brute_force() -> None:
    rng = np.random.default_rng(7)
    cases = [rng.normal(size=(4, 3)) for _ in range(200)]
    base = rng.normal(size=3)
    d = rng.normal(size=3)
    cases += [
        np.array([base, base + d, base + np.array([1, 0, 0]), base + np.array([1, 0, 0]) + d]),  # parallel
        np.array([base, base + d, base + 0.5 * d, base + 2 * d]),  # collinear, overlapping
        # a point against a segment
        np.array([base, base, base + np.array([0, 1, 0]), base + np.array([1, 1, 0])]),
        # the other one a point; then two points
        np.array([base, base + d, base + np.array([0, 0, 3]), base + np.array([0, 0, 3])]),
        np.array([base, base, base + np.array([3, 4, 0]), base + np.array([3, 4, 0])]),
    ]
    got = segment_segment_distance(*np.stack(cases).transpose(1, 0, 2))
    for case, value in zip(cases, got, strict=True):
        ref = _brute_segment_distance(*case)
        # The brute force samples one segment: it is an upper bound, close to exact.
        assert value <= ref + 1e-12
        assert value == pytest.approx(ref, abs=2e-3 * np.abs(case).max())
    assert got[-1] == pytest.approx(5.0)


def test_adjacency_definition(synthetic) -> None:
    rig = synthetic.rig
    fits, _ = fit_rig(rig, _parts(rig))
    names = [f.part for f in fits]
    adj = adjacency(fits, rig.skeleton.parents)

    def adjacent(a: str, b: str) -> bool:
        return bool(adj[names.index(a), names.index(b)])

    assert adjacent("Spine", "Neck")  # share Spine2
    assert adjacent("LeftArm", "LeftElbow")  # share LeftForeArm
    assert adjacent("LeftShoulder", "Spine")  # LeftShoulder's parent Spine2 ends Spine
    assert adjacent("Spine", "Hips")
    assert adjacent("LeftShoulder", "Neck")  # Spine2 heads Neck
    assert not adjacent("LeftHips", "RightHips")  # siblings under Hips
    assert not adjacent("Head", "LeftShoulder")  # Neck and LeftShoulder: siblings
    assert not adjacent("LeftArm", "Spine")  # two joints apart
    assert adjacent("LeftHand", "LeftArm")  # LeftArm's tail LeftForeArm is LeftHand's parent
    assert not adjacent("LeftHand", "LeftShoulder")
    pairs = non_adjacent_pairs(fits, rig.skeleton.parents)
    assert len(pairs) == int((~adj).sum()) // 2
    assert (pairs[:, 0] < pairs[:, 1]).all()


def test_mirror_names() -> None:
    assert mirror_name("LeftArm") == "RightArm"
    assert mirror_name("HindRightPaw") == "HindLeftPaw"
    assert mirror_name("thigh_l") == "thigh_r"
    assert mirror_name("Leg.R") == "Leg.L"
    assert mirror_name("Head") is None and mirror_name("LLeg") is None
    assert is_left("FrontLeftFoot") and not is_left("clavicle_r")


def test_frame_sampling() -> None:
    assert sample_frames(10, 24).tolist() == list(range(10))
    picked = sample_frames(547, 24)
    assert len(picked) == 24 and picked[0] == 0 and picked[-1] == 546
    assert np.all(np.diff(picked) > 0)
    assert frame_budget([33, 29, 36, 6], 24, 1000) == [24, 24, 24, 6]
    budget = frame_budget([33, 29, 36, 6, 2], 24, 40)
    assert sum(budget) <= 40 and min(budget) >= 1


def test_voxel_volume_of_closed_and_open_solids() -> None:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    exact = 4 / 3 * np.pi
    assert voxel_volume(sphere.vertices[sphere.faces], 2 / 96) == pytest.approx(exact, rel=0.03)
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    corners = box.vertices[box.faces]
    open_box = corners[np.abs(box.face_normals[:, 2] - 1) > 1e-9]  # the top removed
    assert len(open_box) == len(corners) - 2
    for soup in (corners, open_box):
        assert voxel_volume(soup, 3 / 96) == pytest.approx(6.0, rel=0.05)
    assert capsule_volume(1.0, 2.0) == pytest.approx(2 * np.pi + 4 / 3 * np.pi)


@pytest.mark.shared
@pytest.mark.parametrize("name", ["mixamo_ybot.fbx", "Fox.glb", "quaternius_AnimatedHuman.fbx",
                                  "CesiumMan.glb", "mixamo_Michelle.glb", "mannequiny.glb"])
def test_closed_volume_agrees_with_trimesh(name: str) -> None:
    import trimesh

    rig = load_normalized(shared_rig(name))
    for mesh in rig.meshes:
        pts, tris = mesh.bind_points(), triangles(mesh)
        reference = trimesh.Trimesh(vertices=pts, faces=tris, process=False)
        reference.merge_vertices()
        closed = reference.is_watertight and reference.is_winding_consistent
        got = closed_volume(pts, tris)
        assert (got is not None) == closed, mesh.name
        if got is not None:
            assert got == pytest.approx(abs(reference.volume), rel=1e-9)


def test_mesh_volume_exact_for_one_closed_mesh() -> None:
    import trimesh

    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    skel, _, _ = build_skeleton(["root"], [-1], np.eye(4)[None], None)
    # Split every face's vertices (as exporters do along seams): still closed after welding.
    pts = box.vertices[box.faces].reshape(-1, 3)
    mesh = Mesh("box", pts, np.full(len(box.faces), 3, dtype=np.int32),
                np.arange(len(pts), dtype=np.int32), np.zeros((len(pts), 1), dtype=np.int32),
                np.ones((len(pts), 1)))
    volume = mesh_volume(Rig(skel, [mesh]))
    assert volume.method == "exact" and volume.volume == pytest.approx(6.0, rel=1e-9)
    opened = replace(mesh, face_vertex_counts=mesh.face_vertex_counts[:-2],
                     face_vertex_indices=mesh.face_vertex_indices[:-6])
    estimate = mesh_volume(Rig(skel, [opened]))
    assert estimate.method == "voxel" and estimate.open_meshes == ["box"]
    assert estimate.volume == pytest.approx(6.0, rel=0.06)
    assert estimate.encloses and estimate.beyond_surface is not None
    assert estimate.beyond_surface > 0.5  # an open box still has an inside
    assert volume.encloses


def test_an_open_sheet_encloses_no_volume_and_is_not_checked_for_it() -> None:
    # A flat 1 x 1 sheet of 10 x 10 quads, one joint: its voxel solid is only its surface.
    skel, _, _ = build_skeleton(["root"], [-1], np.eye(4)[None], None)
    u, v = np.meshgrid(np.linspace(0, 1, 11), np.linspace(0, 1, 11), indexing="ij")
    pts = np.stack([u.ravel(), np.zeros(u.size), v.ravel()], axis=1)
    quads = [[i * 11 + j, i * 11 + j + 1, (i + 1) * 11 + j + 1, (i + 1) * 11 + j]
             for i in range(10) for j in range(10)]
    sheet = Mesh("sheet", pts, np.full(len(quads), 4, dtype=np.int32),
                 np.asarray(quads, dtype=np.int32).ravel(), np.zeros((len(pts), 1), dtype=np.int32),
                 np.ones((len(pts), 1)))
    rig = Rig(skel, [sheet])
    volume = mesh_volume(rig)
    assert volume.method == "voxel" and volume.beyond_surface == 0.0 and not volume.encloses
    # A ball on the sheet's joint: most of it is "outside" a solid that has no inside.
    _, result = _evaluate(rig, [PartSpec("Sheet", 0, 0)], animations=[])
    codes = [i.code for i in result.issues]
    assert "QA_NO_ENCLOSED_VOLUME" in codes
    assert "QA_CAPSULE_OUTSIDE_MESH" not in codes and "QA_VOLUME_RATIO" not in codes
    assert result.parts[0].outside_mesh is not None and result.parts[0].outside_mesh > 0.6


# --------------------------------------------------------------------------------------------
# Real rigs: every collider gets its metrics
# --------------------------------------------------------------------------------------------

RIGS = shared_rigs_with_suffix(".fbx", ".glb", ".gltf", ".usd", ".usda", ".usdc", ".usdz")


@pytest.mark.shared
@pytest.mark.parametrize("name", RIGS)
def test_metrics_for_every_collider_of_real_rigs(name: str) -> None:
    from worker.issues import CapfitError

    rig = load_normalized(shared_rig(name))
    try:
        parts, _, _ = resolve_parts(rig, FitRequest(Path(name), Path("/nonexistent")))
    except CapfitError as err:
        if err.code == "PROFILE_NO_MATCH":
            pytest.skip(f"{name}: no profile matches")
        raise
    fits, _ = fit_rig(rig, parts, KEEP)
    if not fits:
        pytest.skip(f"{name}: nothing fitted")
    result = evaluate(rig, fits, requested=[p.name for p in parts])
    assert [p.part for p in result.parts] == [f.part for f in fits]
    sampled = sum(len(c.sampled_frames) for c in result.clips)
    assert sampled <= QAThresholds().max_frames + len(rig.animations)
    for part, fit in zip(result.parts, fits, strict=True):
        assert part.vertex_count == fit.vertex_count > 0
        figures = part.bind
        assert 0.0 <= figures.inside_fraction <= 1.0
        assert 0.0 <= figures.p50 <= figures.p90 <= figures.max < np.inf
        assert part.severity in ("ok", "warning", "error")
        if rig.animations:
            assert part.animation is not None, part.part
            assert np.isfinite(part.animation.outside.p90_rel)
    for clip in result.clips:
        assert {c.part for c in clip.parts} == {f.part for f in fits}
        assert 1 <= len(clip.sampled_frames) <= QAThresholds().frames_per_clip
    assert result.volume is not None and result.volume.mesh.volume > 0
    assert result.volume.union > 0 and np.isfinite(result.volume.ratio)
    for item in result.issues:
        assert item.code.startswith("QA_") and item.severity in Severity


def test_asymmetry_without_other_findings_counts_against_both_sides(synthetic) -> None:
    rig = synthetic.rig
    _, result = _evaluate(rig, _parts(rig, LeftArm={"radius_scale": 1.3}))
    by = {p.part: p for p in result.parts}
    assert by["LeftArm"].codes == ["QA_ASYMMETRIC"] == by["RightArm"].codes
    assert by["LeftElbow"].codes == []


def test_surface_samples_voxelize_like_the_triangle_lattice() -> None:
    """Vertices once plus the lattices of the long triangles fill the same voxels as every
    triangle's lattice (a dense patch and a few triangles longer than the spacing)."""
    rig = make_humanoid(frames=0).rig
    mesh = rig.meshes[0]
    pts, tris = mesh.bind_points(), triangles(mesh)
    extent = float(np.ptp(pts, axis=0).max())
    for pitch in (extent / 96, extent / 20):
        expected = voxelize(pts[tris], pitch)
        got = _voxelize_samples(_surface_samples(pts, tris, pitch / 2), pitch)
        assert np.array_equal(got.origin, expected.origin)
        assert np.array_equal(got.surface, expected.surface)
        assert np.array_equal(got.solid, expected.solid)


# --------------------------------------------------------------------------------------------
# Fast paths against the plain computations they replace
# --------------------------------------------------------------------------------------------


def _reference_voxelize(corners: np.ndarray, pitch: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The voxelization written plainly: every triangle's whole lattice (corners included,
    ``w p0 + u p1 + v p2``), cells by three index arrays, spans by first and last surface
    voxel per grid line. Returns origin, surface, solid."""
    tri = np.asarray(corners, dtype=np.float64)
    spacing = pitch / 2
    edges = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
    steps = np.maximum(np.ceil(edges / spacing), 1).astype(np.int64)
    samples = [tri.reshape(-1, 3)]
    for k in np.unique(steps[steps > 1]):
        group = tri[steps == k]
        i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1), indexing="ij")
        keep = (i + j) <= k
        u, v = i[keep] / k, j[keep] / k
        w = 1.0 - u - v
        samples.append((w[None, :, None] * group[:, None, 0] + u[None, :, None] * group[:, None, 1]
                        + v[None, :, None] * group[:, None, 2]).reshape(-1, 3))
    pts = np.concatenate(samples)
    lo = pts.min(axis=0) - pitch
    dims = np.floor((pts.max(axis=0) - lo) / pitch).astype(np.int64) + 2
    surface = np.zeros(tuple(int(d) for d in dims), dtype=bool)
    cells = np.floor((pts - lo) / pitch).astype(np.int64)
    surface[cells[:, 0], cells[:, 1], cells[:, 2]] = True
    votes = np.zeros(surface.shape, dtype=np.int8)
    for axis in range(3):
        any_surface = surface.any(axis=axis, keepdims=True)
        first = np.argmax(surface, axis=axis)
        last = surface.shape[axis] - 1 - np.argmax(np.flip(surface, axis=axis), axis=axis)
        ramp = np.moveaxis(np.indices(surface.shape)[axis], 0, 0)
        votes += (any_surface & (ramp >= np.expand_dims(first, axis))
                  & (ramp <= np.expand_dims(last, axis)))
    return lo, surface, (votes >= 2) | surface


@pytest.mark.parametrize("divisions", [96, 20])
def test_voxel_grid_equals_the_plain_lattice_voxelization(divisions: int) -> None:
    """The coordinate-major surface columns without the lattices' corners, the flat-index
    scatter and voxelize() fill exactly the cells of the plain computation (a dense body and
    a coarse grid whose triangles are long)."""
    rig = make_humanoid(frames=0).rig
    mesh = rig.meshes[0]
    pts, tris = mesh.bind_points(), triangles(mesh)
    pitch = float(np.ptp(pts, axis=0).max()) / divisions
    origin, surface, solid = _reference_voxelize(pts[tris], pitch)
    for grid in (voxelize(pts[tris], pitch),
                 _voxelize_columns(_surface_columns(pts, tris, pitch / 2), pitch)):
        assert np.array_equal(grid.origin, origin)
        assert np.array_equal(grid.surface, surface)
        assert np.array_equal(grid.solid, solid)


def test_group_by_key_is_numpys_unique() -> None:
    rng = np.random.default_rng(3)
    for top in (10, 1 << 20, 1 << 60):  # the last one is too wide to pack: numpy's path
        key = rng.integers(0, top, 5000)
        key[::7] = key[0]  # long runs of one key
        first, inverse = _group_by_key(key)
        _, want_first, want_inverse = np.unique(key, return_index=True, return_inverse=True)
        assert np.array_equal(first, want_first)
        assert np.array_equal(inverse, want_inverse.reshape(-1))


def test_closed_volume_rejects_open_and_non_manifold_meshes() -> None:
    cube = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    assert closed_volume(cube, faces) == pytest.approx(1.0)
    # A degenerate triangle (a repeated corner) changes nothing; a missing face opens it.
    assert closed_volume(cube, np.concatenate([faces, [[0, 0, 1]]])) == pytest.approx(1.0)
    assert closed_volume(cube, faces[1:]) is None
    # Two cubes sharing an edge: every edge's reversal is there (the quick test passes) but
    # the shared edge is used four times.
    other = cube + np.array([1.0, 1.0, 0.0])
    both = np.concatenate([cube, other])
    assert closed_volume(both, np.concatenate([faces, faces + 8])) is None


def test_skin_poses_matches_skin_frame() -> None:
    rig = make_humanoid(blend=0.4, frames=12).rig
    mesh = rig.meshes[0]
    world = rig.animations[0].world_matrices(rig.skeleton.parents, [0, 4, 11])
    poses = world @ np.linalg.inv(rig.skeleton.bind_world)
    pts = mesh.bind_points()[:3000]
    idx, wts = mesh.joint_indices[:3000], mesh.joint_weights[:3000]
    got = skin_poses(pts, idx, wts, poses)
    for f, pose in enumerate(poses):
        assert np.abs(got[f] - skin_frame(pts, idx, wts, pose)).max() < 1e-12


def test_rigid_distances_match_skinned_distances() -> None:
    """Vertices bound to one joint: distances from L^T L equal the skinned points' distances
    to the moved segment, for rotations (one row) and for scaled, sheared maps (per pose)."""
    rng = np.random.default_rng(5)
    pts = rng.normal(size=(500, 3))
    start, end = np.array([0.1, -0.2, 0.0]), np.array([0.3, 0.9, 0.4])
    angle = 0.7
    rot = np.eye(4)
    rot[:3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    rot[:3, 3] = [2.0, -1.0, 0.5]
    sheared = rot.copy()
    sheared[:3, :3] = rot[:3, :3] @ np.array([[1.3, 0.2, 0.0], [0.0, 0.8, 0.1], [0.0, 0.0, 1.1]])
    poses = np.stack([rot, sheared])

    def moved(m: np.ndarray) -> np.ndarray:
        p = pts @ m[:3, :3].T + m[:3, 3]
        a, b = m[:3, :3] @ start + m[:3, 3], m[:3, :3] @ end + m[:3, 3]
        ab = b - a
        t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
        return np.asarray(np.linalg.norm(p - (a + t[:, None] * ab), axis=1))

    once = _rigid_distances(pts, start, end, poses[:1])
    assert once.shape == (500,)
    assert np.abs(once - moved(rot)).max() < 1e-12
    per_pose = _rigid_distances(pts, start, end, poses)
    assert per_pose.shape == (2, 500)
    for f, m in enumerate(poses):
        assert np.abs(per_pose[f] - moved(m)).max() < 1e-12


def test_sole_joint_needs_weight_one_on_the_joint_alone() -> None:
    idx = np.array([[3, 0], [3, 5], [3, 5], [4, 3], [3, 3], [3, 3]])
    wts = np.array([[1.0, 0.0], [1.0, 0.0], [0.5, 0.5], [0.0, 1.0], [0.5, 0.5], [1.0, 0.5]])
    assert _sole_joints(idx, wts).tolist() == [3, 3, -1, 3, -1, -1]
    rng = np.random.default_rng(7)
    idx = rng.integers(0, 4, (400, 3))
    wts = rng.choice([0.0, 0.5, 1.0], (400, 3))
    sole = _sole_joints(idx, wts)
    for v in range(400):  # LBS by that joint alone: one non-zero weight, and it is 1
        live = wts[v] != 0
        expect = int(idx[v][live][0]) if live.sum() == 1 and wts[v][live][0] == 1.0 else -1
        assert sole[v] == expect


@pytest.mark.parametrize("sampled", [False, True])
def test_animation_figures_equal_brute_force_skinning(sampled: bool) -> None:
    """Every clip figure of every part is that of all its members skinned by skin_points at
    the reported frame, on a rig whose members are bound rigidly to their joints (measured
    without skinning) while the joints scale non-uniformly (no rigid motion). Unsampled (one
    float64 pass) the reported frame is the worst of the sampled frames by the ranking;
    sampled, the figures are the second pass's, exact on its candidate frames."""
    rig = make_humanoid(frames=20).rig
    anim = rig.animations[0]
    scales = anim.scales.copy()
    scales[:, :, 0] *= np.linspace(1.0, 1.3, anim.frame_count)[:, None]  # stretch along X
    anim = replace(anim, scales=scales)
    rig = replace(rig, animations=[anim])
    fits, result = _evaluate(rig, _parts(rig), animations=rig.animations, volume=False,
                             sampling=QASampling(vertices_per_part=40) if sampled else None)
    assert result.sampling is not None and result.sampling.sampled == sampled
    (clip,) = result.clips
    mesh = rig.meshes[0]
    lengths = np.array([f.spine_length for f in fits])
    frames = [int(fr - anim.start_frame) for fr in clip.sampled_frames]
    world = anim.world_matrices(rig.skeleton.parents, frames)
    start, end = capsule_endpoints(collider_transforms(rig, fits, world), lengths)
    posed = np.stack([skin_points(mesh, rig.skeleton, w) for w in world])
    for n, fit in enumerate(fits):
        members = np.unique(np.asarray(fit.member_vertices))
        dist = point_segment_distances(posed[:, members], start[:, n], end[:, n], exact=False)
        inside, p50, p90, mx = outside_rows(dist, fit.radius, 1e-9, 1e-12)
        cp = next(c for c in clip.parts if c.part == fit.part)
        row = frames.index(int(cp.frame - anim.start_frame))
        got = cp.outside
        assert got.inside_fraction == inside[row]
        assert [got.p50, got.p90, got.max] == pytest.approx([p50[row], p90[row], mx[row]],
                                                            abs=1e-9 * fit.radius)
        if sampled:
            continue
        worst = max(range(len(frames)), key=lambda r: worst_key(Outside(
            float(inside[r]), float(p50[r]), float(p90[r]), float(mx[r]), fit.radius)))
        assert worst_key(got) == worst_key(Outside(
            float(inside[worst]), float(p50[worst]), float(p90[worst]), float(mx[worst]),
            fit.radius))


def test_worst_clip_ties_go_to_the_first_clip_and_then_by_max() -> None:
    rig, parts = _two_sticks()
    anim = rig.animations[0]
    twin = replace(anim, name="again")
    _, result = _evaluate(rig, parts, animations=[anim, twin], volume=False)
    for p in result.parts:  # the same motion twice: every figure ties, the first clip wins
        assert p.animation_clip == anim.name
    a = Outside(0.5, 0.1, 0.2, 0.3, 1.0)
    assert worst_key(replace(a, p90=0.2 + 1e-12)) == worst_key(a)  # a tie
    assert worst_key(replace(a, max=0.31)) > worst_key(a)
    assert worst_key(replace(a, inside_fraction=0.4)) > worst_key(a)


def test_single_thread_blas_restores_the_thread_count() -> None:
    with single_thread_blas():
        controls = _blas_threads[0]
        if controls is None:
            pytest.skip("no OpenBLAS thread controls in this numpy")
        get, _ = controls
        inside = get()
    assert inside == 1
    before = get()
    with single_thread_blas():
        pass
    assert get() == before



# --------------------------------------------------------------------------------------------
# Coverage measured over points on a part's faces (a flat sheet's strips)
# --------------------------------------------------------------------------------------------


def _sheet_rig(frames: int = 5) -> Rig:
    """A 2 x 2 quad in the x-z plane on joints A (origin; corners at x = -1) and B (child at
    x = 1; corners at x = 1); the clip lifts B by 0.5 along +y, evenly over its frames."""
    names, parents = ["A", "B"], [-1, 0]
    rest = np.tile(np.eye(4), (2, 1, 1))
    rest[1, :3, 3] = [1.0, 0.0, 0.0]
    skel, _, _ = build_skeleton(names, parents, rest, None)
    points = np.array([[-1.0, 0, -1.0], [1.0, 0, -1.0], [1.0, 0, 1.0], [-1.0, 0, 1.0]])
    idx = np.array([[0], [1], [1], [0]], dtype=np.int32)
    mesh = Mesh("sheet", points, np.array([4], dtype=np.int32),
                np.array([0, 1, 2, 3], dtype=np.int32), idx, np.ones((4, 1)))
    translations = np.repeat(rest[None, :, :3, 3], frames, axis=0)
    translations[:, 1, 1] = np.linspace(0.0, 0.5, frames)
    rotations = np.tile([0.0, 0.0, 0.0, 1.0], (frames, 2, 1))
    anim = Animation("lift", 10.0, 1.0, translations, rotations, np.ones((frames, 2, 3)))
    return Rig(skel, [mesh], [anim], source_path="<sheet>")


def _strip_fit(cover, radius: float = 0.3, stored_inside: float = 0.0):
    """A capsule on A along x over -0.5..0.5 at z = 0, measured over ``cover``, with
    deliberately wrong stored figures (QA must measure the surface itself)."""
    from worker.core.fitting import CapsuleFit

    transform = np.eye(4)
    transform[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]  # local z -> rig +x
    spec = PartSpec("Strip", 0, 0, membership="dominant", head_point=(-0.5, 0, 0),
                    tail_point=(0.5, 0, 0))
    return CapsuleFit("Strip", 0, 0, radius, 1.0, transform, 4, stored_inside, 9.0, 9.0, 9.0,
                      spec, sample_count=len(cover), fitted_radius=radius,
                      member_vertices=np.arange(4, dtype=np.int64), surface=cover)


def _cover():
    from worker.core.fitting import SurfaceCover

    # Points on triangle (0, 1, 2) and (0, 2, 3) at known barycentric coordinates.
    bary = np.array([[1 / 3, 1 / 3, 1 / 3], [0.5, 0.5, 0.0], [0.1, 0.6, 0.3],
                     [0.2, 0.2, 0.6], [0.25, 0.5, 0.25], [0.6, 0.3, 0.1]])
    corners = np.array([[0, 1, 2], [0, 1, 2], [0, 1, 2], [0, 2, 3], [0, 2, 3], [0, 2, 3]])
    return SurfaceCover(corners=corners, barycentric=bary)


def test_surface_coverage_is_measured_on_the_faces_at_bind() -> None:
    rig = _sheet_rig()
    cover = _cover()
    fit = _strip_fit(cover)
    points = rig.meshes[0].bind_points()
    where = cover.points(points)
    # Brute force: distance to the segment x in [-0.5, 0.5] on the x axis.
    along = np.clip(where[:, 0], -0.5, 0.5)
    dist = np.linalg.norm(where - np.stack([along, 0 * along, 0 * along], axis=1), axis=1)
    outside = np.maximum(dist - 0.3, 0.0)
    got = surface_outside(fit, points)
    assert got.inside_fraction == pytest.approx(float(np.mean(dist <= 0.3 * (1 + 1e-9))))
    assert got.p50 == pytest.approx(float(np.percentile(outside, 50)))
    assert got.p90 == pytest.approx(float(np.percentile(outside, 90)))
    assert got.max == pytest.approx(float(outside.max()))
    # evaluate measures it itself (the stored figures say 0 % inside, 9 units out: a miss).
    result = evaluate(rig, [fit], animations=[], volume=False)
    (part,) = result.parts
    assert part.surface_samples == len(cover)
    assert part.bind.inside_fraction == pytest.approx(got.inside_fraction)
    assert part.bind.max == pytest.approx(got.max)
    assert "QA_CAPSULE_MISSES_PART" not in _codes(result, "Strip")
    # The same capsule judged on its member vertices (the sheet's corners) misses them.
    on_corners = replace(fit, surface=None, inside_fraction=0.0, outside_p50=1.0,
                         outside_p90=1.0, outside_max=1.0)
    missed = evaluate(rig, [on_corners], animations=[], volume=False)
    assert "QA_CAPSULE_MISSES_PART" in _codes(missed, "Strip")


def test_surface_coverage_follows_the_skinned_faces_in_animation() -> None:
    rig = _sheet_rig(frames=5)
    cover = _cover()
    fit = _strip_fit(cover)
    result = evaluate(rig, [fit], animations=rig.animations, volume=False)
    (clip,) = result.clips
    (cp,) = clip.parts
    # B's corners (1, 2) rise 0.5 on the last frame and the capsule stays with A: each point
    # rises by its barycentric weight on them times 0.5, the worst frame is the last.
    points = rig.meshes[0].bind_points()
    on_b = np.isin(cover.corners, [1, 2])
    lifted = cover.points(points) + np.outer(0.5 * (cover.barycentric * on_b).sum(axis=1),
                                             [0.0, 1.0, 0.0])
    along = np.clip(lifted[:, 0], -0.5, 0.5)
    dist = np.linalg.norm(lifted - np.stack([along, 0 * along, 0 * along], axis=1), axis=1)
    outside = np.maximum(dist - 0.3, 0.0)
    assert cp.frame == 5.0
    assert cp.outside.inside_fraction == pytest.approx(float(np.mean(dist <= 0.3 * (1 + 1e-9))))
    assert cp.outside.p90 == pytest.approx(float(np.percentile(outside, 90)), abs=1e-12)
    assert cp.outside.max == pytest.approx(float(outside.max()), abs=1e-12)
    assert cp.outside.max > 0.1  # the lift shows


def test_clustered_surface_keeps_the_full_grid_and_every_capsules_voxels() -> None:
    """A mesh above ``surface_triangles`` is voxelized from its vertex-clustered surface; the
    grid still lies where the full surface's does (the mesh's extreme vertices are among the
    samples), so the capsules cover the same voxels: the union volume is the full one, and the
    mesh volume and the capsules' outside shares differ only by the surface voxels the
    clustering moved (a small capsule's share can differ by several of its voxels: the
    figures the default sampling changes are listed by ``bench/bench_scale.py --sampling``).
    Before, cluster centres (half a cluster cell inside the mesh's box) moved the whole grid by
    1/32 of a voxel: every figure could change, 10 of 97 did on the 600k synthetic humanoid."""
    rig = make_humanoid(sides=32, ring_factor=16, frames=2).rig  # 150k vertices, 300k triangles
    fits = fit_rig(rig, resolve_parts(rig, FitRequest(Path("x"), Path("y")))[0])[0]
    start, end = capsule_endpoints(np.stack([f.bind_transform for f in fits]),
                                   np.array([f.spine_length for f in fits]))
    radii = np.array([f.radius for f in fits])
    triangle_count = sum(len(triangles(m)) for m in rig.meshes)
    clustered = bind_solids(rig, start, end, radii, surface_triangles=triangle_count - 1)
    full = bind_solids(rig, start, end, radii, surface_triangles=0)
    assert clustered.union == full.union
    assert clustered.mesh.volume == pytest.approx(full.mesh.volume, rel=0.01)
    assert [a is None for a in clustered.outside] == [b is None for b in full.outside]


@pytest.mark.parametrize("sampling", [QASampling(), QASampling.full(),
                                      QASampling(vertices_per_part=16)])
def test_frames_of_one_pose_are_measured_once_with_the_same_figures(monkeypatch,
                                                                     sampling) -> None:
    """A still clip's frames (and a clip starting at its pose) are one pose: skinned once,
    and every figure is the one measured frame by frame."""
    from tests.rigs import humanoid_with_clips
    from worker.core import transforms as tf

    rig = humanoid_with_clips(["Take 001", "Wave"])
    parents = rig.skeleton.parents

    def blended(mesh: Mesh) -> Mesh:  # 60/40 with the parent joint: the wave bends the skin
        idx, wts = mesh.joint_indices.copy(), np.zeros(mesh.joint_weights.shape)
        own = idx[:, 0]
        up = np.where(parents[own] >= 0, parents[own], own)
        idx[:, 1], wts[:, 0], wts[:, 1] = up, 0.6, 0.4
        return replace(mesh, joint_indices=idx, joint_weights=wts)

    rig = replace(rig, meshes=[blended(m) for m in rig.meshes])
    fits, _ = fit_rig(rig, _parts(rig), KEEP)
    once = evaluate(rig, fits, sampling=sampling)
    wave = next(c for c in once.clips if c.name == "Wave")
    assert len({p.frame for p in wave.parts}) > 1  # the parts' worst frames differ
    monkeypatch.setattr(tf, "distinct_poses",
                        lambda world: (np.arange(len(world)), np.arange(len(world))))
    each = evaluate(rig, fits, sampling=sampling)
    assert [c.parts for c in once.clips] == [c.parts for c in each.clips]
    assert [c.overlaps for c in once.clips] == [c.overlaps for c in each.clips]
    assert once.issues == each.issues
    used, used_each = once.sampling, each.sampling
    assert used is not None and used_each is not None
    assert used.sampled_frames == used_each.sampled_frames
    assert used.sampled == (sampling.vertices_per_part == 16)  # the ranking's sample
    # The still clip's sampled frames are one pose (the wave's first): skinned once.
    assert used.vertex_frames_skinned < used_each.vertex_frames_skinned
