"""End parts and flat parts (worker/core/shaping.py) on synthetic rigs with known extents, and
the end-part tips of a real Mixamo rig."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import shared_rig

from worker.core.fitting import CapsuleFit, FitOptions, PartSpec, fit_parts
from worker.core.geometry import point_segment_distances
from worker.core.rig import Skeleton, build_skeleton
from worker.core.shaping import (
    ShapeOptions,
    cross_span,
    end_tip,
    shape_fits,
    slab_of,
    surface_samples,
    thickness_bound,
)

KEEP = FitOptions(keep_members=True)
RNG = np.random.default_rng(20261217)


def skeleton_of(joints: list[tuple[str, int, tuple[float, float, float]]]) -> Skeleton:
    """Joints (name, parent, rig-space position), no rotation; parents first."""
    rest = np.repeat(np.eye(4)[None], len(joints), axis=0)
    for j, (_, parent, p) in enumerate(joints):
        base = np.zeros(3) if parent < 0 else np.array(joints[parent][2])
        rest[j, :3, 3] = np.array(p) - base
    world = rest.copy()
    for j, (_, parent, _) in enumerate(joints):
        if parent >= 0:
            world[j] = world[parent] @ rest[j]
    skeleton, _, _ = build_skeleton([n for n, _, _ in joints], [p for _, p, _ in joints], rest,
                                    world, np.ones(len(joints), dtype=bool))
    return skeleton


def rigid(joint_of_vertex: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One influence per vertex, weight 1."""
    return joint_of_vertex.astype(np.int32)[:, None], np.ones((len(joint_of_vertex), 1))


def sphere_points(centre: tuple[float, float, float], radius: float, n: int) -> np.ndarray:
    v = RNG.normal(size=(n, 3))
    return np.array(centre) + radius * v / np.linalg.norm(v, axis=1, keepdims=True)


def cylinder_points(a: tuple[float, float, float], b: tuple[float, float, float], radius: float,
                    n: int) -> np.ndarray:
    start, end = np.array(a), np.array(b)
    axis = (end - start) / np.linalg.norm(end - start)
    helper = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    w = np.cross(axis, u)
    t = RNG.uniform(0, 1, n)
    phi = RNG.uniform(0, 2 * np.pi, n)
    return (start + t[:, None] * (end - start)
            + radius * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * w))


def box_surface(lo: tuple[float, float, float], hi: tuple[float, float, float], n: int
                ) -> np.ndarray:
    """Points on the six faces of an axis-aligned box, by area."""
    lo_a, hi_a = np.array(lo), np.array(hi)
    size = hi_a - lo_a
    areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]])
    pts = []
    for axis in range(3):
        k = round(n * areas[axis] / areas.sum() / 2)
        for side in (lo_a[axis], hi_a[axis]):
            p = lo_a + RNG.uniform(0, 1, (k, 3)) * size
            p[:, axis] = side
            pts.append(p)
    return np.concatenate(pts)


def far_reach(fit: CapsuleFit, direction: np.ndarray) -> float:
    """The capsule's furthest point along ``direction`` (unit)."""
    z = fit.bind_transform[:3, 2]
    c = fit.bind_transform[:3, 3]
    ends = (c - z * fit.spine_length / 2, c + z * fit.spine_length / 2)
    return max(float(e @ direction) for e in ends) + fit.radius


def fit_and_shape(points: np.ndarray, joints: np.ndarray, skeleton: Skeleton,
                  parts: list[PartSpec], options: ShapeOptions | None = None
                  ) -> tuple[list[CapsuleFit], list[CapsuleFit], list]:
    idx, wts = rigid(joints)
    fits, issues = fit_parts(points, idx, wts, skeleton, parts, KEEP)
    assert not issues
    height = float(np.ptp(points[:, 1]))
    shaped, notes = shape_fits(points, idx, wts, skeleton, fits, height, "Y", KEEP, options)
    return fits, shaped, notes


# --------------------------------------------------------------------------------------------
# A figure: body, neck, head (with an end bone far above the skull), one foot with toes
# --------------------------------------------------------------------------------------------

HEAD_TOP = 1.45  # the skull's crown; HeadTop_End sits 0.15 above it
TOE_TIP = 0.25


def figure(head_sphere: bool = False
           ) -> tuple[Skeleton, np.ndarray, np.ndarray, list[PartSpec]]:
    skeleton = skeleton_of([
        ("Hips", -1, (0.0, 0.6, 0.0)),
        ("Neck", 0, (0.0, 1.15, 0.0)),
        ("Head", 1, (0.0, 1.21, 0.0)),
        ("HeadTop_End", 2, (0.0, 1.6, 0.0)),
        ("Leg", 0, (0.0, 0.6, 0.0)),
        ("Foot", 4, (0.0, 0.1, 0.0)),
        ("ToeBase", 5, (0.0, 0.03, 0.12)),
        ("Toe_End", 6, (0.0, 0.03, 0.3)),
    ])
    body = cylinder_points((0, 0.6, 0), (0, 1.15, 0), 0.15, 3000)
    neck = cylinder_points((0, 1.15, 0), (0, 1.21, 0), 0.06, 300)
    head = sphere_points((0.0, 1.33, 0.0), 0.12, 2000)
    leg = cylinder_points((0, 0.6, 0), (0, 0.1, 0), 0.06, 1500)
    foot = box_surface((-0.04, 0.0, -0.05), (0.04, 0.08, TOE_TIP), 2000)
    toes = foot[:, 2] >= 0.12
    points = np.concatenate([body, neck, head, leg, foot])
    joints = np.concatenate([np.full(len(body), 0), np.full(len(neck), 1), np.full(len(head), 2),
                             np.full(len(leg), 4), np.where(toes, 6, 5)])
    names = skeleton.names
    j = names.index
    head_part = (PartSpec("Head", j("Head"), j("Head")) if head_sphere
                 else PartSpec("HeadTop", j("Head"), j("HeadTop_End")))
    parts = [PartSpec("Body", j("Hips"), j("Neck")), PartSpec("Neck", j("Neck"), j("Head")),
             head_part, PartSpec("Leg", j("Leg"), j("Foot")),
             PartSpec("Foot", j("Foot"), j("ToeBase"))]
    return skeleton, points, joints, parts


def test_end_part_tip_stops_at_the_skull():
    skeleton, points, joints, parts = figure()
    fits, shaped, notes = fit_and_shape(points, joints, skeleton, parts)
    height = float(np.ptp(points[:, 1]))
    up = np.array([0.0, 1.0, 0.0])
    before = {f.part: f for f in fits}["HeadTop"]
    after = {f.part: f for f in shaped}["HeadTop"]
    # On the bone the cap pokes above the crown (the end bone is 0.15 above it).
    assert far_reach(before, up) - HEAD_TOP > 0.1 * height
    assert abs(far_reach(after, up) - HEAD_TOP) < 0.03 * height
    assert after.head == before.head  # still bound to the head joint
    assert "FIT_END_PART" in [n.code for n in notes]
    # The skull is a ball of radius 0.12 around (0, 1.33, 0): so is the capsule.
    assert abs(after.radius - 0.12) < 0.05 * 0.12
    assert float(np.linalg.norm(after.bind_transform[:3, 3] - [0.0, 1.33, 0.0])) < 0.01
    head_pts = points[joints == 2]
    dist = point_segment_distances(head_pts, *capsule_ends(after))
    assert np.mean(dist <= after.radius * 1.05) > 0.9


def capsule_ends(fit: CapsuleFit) -> tuple[np.ndarray, np.ndarray]:
    z = fit.bind_transform[:3, 2]
    c = fit.bind_transform[:3, 3]
    return c - z * fit.spine_length / 2, c + z * fit.spine_length / 2


def test_sphere_end_part_leaves_the_joint():
    skeleton, points, joints, parts = figure(head_sphere=True)
    fits, shaped, _ = fit_and_shape(points, joints, skeleton, parts)
    height = float(np.ptp(points[:, 1]))
    up = np.array([0.0, 1.0, 0.0])
    joint = skeleton.bind_world[skeleton.names.index("Head"), :3, 3]
    before = {f.part: f for f in fits}["Head"]
    after = {f.part: f for f in shaped}["Head"]
    assert np.allclose(before.bind_transform[:3, 3], joint)  # the seed's sphere on the joint
    assert HEAD_TOP - far_reach(before, up) > 0.03 * height  # crown bare
    assert float(np.linalg.norm(after.bind_transform[:3, 3] - joint)) > 0.05
    assert abs(far_reach(after, up) - HEAD_TOP) < 0.03 * height
    # It does not reach down over the neck and chest: not below the head joint by more
    # than the neck's length.
    assert far_reach(after, -up) < -(1.21 - 0.1)


def test_foot_reaches_the_toes_and_does_not_sink():
    skeleton, points, joints, parts = figure()
    fits, shaped, _ = fit_and_shape(points, joints, skeleton, parts)
    height = float(np.ptp(points[:, 1]))
    forward = np.array([0.0, 0.0, 1.0])
    down = np.array([0.0, -1.0, 0.0])
    before = {f.part: f for f in fits}["Foot"]
    after = {f.part: f for f in shaped}["Foot"]
    assert TOE_TIP - far_reach(before, forward) > 0.03 * height  # ToeBase's toes bare
    assert abs(far_reach(after, forward) - TOE_TIP) < 0.03 * height
    assert far_reach(after, down) < 0.03 * height  # the sole is at y = 0
    # The toes (ToeBase heads no part) count as the foot's vertices now.
    assert after.vertex_count == int(np.sum((joints == 5) | (joints == 6)))


def test_end_tip_for_a_part_still_to_fit():
    skeleton, points, joints, _ = figure()
    head = skeleton.bind_world[skeleton.names.index("Head"), :3, 3]
    tip = end_tip(points[joints == 2], head, np.array([0.0, 1.0, 0.0]), np.array([0, 1.0, 0]),
                  1.45)
    assert tip is not None
    radius_guess = 0.12
    assert abs(tip[1] + radius_guess - HEAD_TOP) < 0.03 * 1.45


def test_middle_parts_are_not_end_parts():
    skeleton, points, joints, parts = figure()
    fits, shaped, _ = fit_and_shape(points, joints, skeleton, parts)
    for before, after in zip(fits, shaped, strict=True):
        if before.part in ("Body", "Neck", "Leg"):
            assert after is before


# --------------------------------------------------------------------------------------------
# A bird: a round body and two flat wings of known thickness
# --------------------------------------------------------------------------------------------

WING_HALF_THICKNESS = 0.02
WING_SPAN, WING_CHORD = 0.7, 0.3


def bird() -> tuple[Skeleton, np.ndarray, np.ndarray, list[PartSpec]]:
    skeleton = skeleton_of([
        ("Body", -1, (0.0, 1.0, -0.3)),
        ("Neck", 0, (0.0, 1.0, 0.3)),
        ("LeftWing", 0, (0.15, 1.0, 0.0)),
        ("LeftWingTip", 2, (0.15 + WING_SPAN, 1.0, 0.0)),
        ("RightWing", 0, (-0.15, 1.0, 0.0)),
        ("RightWingTip", 4, (-0.15 - WING_SPAN, 1.0, 0.0)),
    ])
    body = cylinder_points((0, 1.0, -0.3), (0, 1.0, 0.3), 0.15, 3000)
    h, c = WING_HALF_THICKNESS, WING_CHORD / 2
    left = box_surface((0.15, 1.0 - h, -c), (0.15 + WING_SPAN, 1.0 + h, c), 4000)
    right = left * np.array([-1.0, 1.0, 1.0])
    points = np.concatenate([body, left, right])
    joints = np.concatenate([np.zeros(len(body)), np.full(len(left), 2), np.full(len(right), 4)])
    j = skeleton.names.index
    parts = [PartSpec("Body", j("Body"), j("Neck")),
             PartSpec("LeftWing", j("LeftWing"), j("LeftWingTip")),
             PartSpec("RightWing", j("RightWing"), j("RightWingTip"))]
    return skeleton, points, joints.astype(int), parts


def test_flat_wing_gets_its_thickness_and_enough_capsules():
    skeleton, points, joints, parts = bird()
    fits, shaped, notes = fit_and_shape(points, joints, skeleton, parts)
    before = {f.part: f for f in fits}["LeftWing"]
    assert before.radius > 4 * WING_HALF_THICKNESS  # balloons: set by the chord
    wing = [f for f in shaped if f.part == "LeftWing" or f.spec.split_of == "LeftWing"]
    assert len(wing) >= 2
    names = [f.part for f in shaped]
    assert len(set(names)) == len(names)
    for f in wing:
        assert f.head == before.head  # bound to the wing's joint: follows its animation
        assert f.radius <= 1.5 * WING_HALF_THICKNESS
        assert f.radius >= 0.9 * WING_HALF_THICKNESS
    wing_pts = points[joints == 2]
    covered = np.zeros(len(wing_pts), dtype=bool)
    for f in wing:
        covered |= point_segment_distances(wing_pts, *capsule_ends(f)) <= f.radius * (1 + 1e-9)
    assert covered.mean() >= 0.9
    split = [n for n in notes if n.code == "FIT_FLAT_PART_SPLIT"]
    assert {n.args["part"] for n in split} == {"LeftWing", "RightWing"}
    assert int(split[0].args["count"]) == len(wing)
    # Mirrored wings stay mirrored.
    right = [f for f in shaped if f.part == "RightWing" or f.spec.split_of == "RightWing"]
    assert sorted(round(f.radius, 9) for f in right) == sorted(round(f.radius, 9) for f in wing)
    # The body is round: one capsule of its own radius (Neck is a leaf: an end part, so its
    # caps end at the body's ends).
    body = [f for f in shaped if f.part == "Body" or f.spec.split_of == "Body"]
    assert len(body) == 1 and abs(body[0].radius - 0.15) < 0.01
    assert abs(body[0].spine_length + 2 * body[0].radius - 0.6) < 0.02


def test_slab_measure_of_a_wing_and_a_limb():
    _, points, joints, _ = bird()
    slab = slab_of(points[joints == 2])
    assert slab.ratio < 0.3
    assert abs(slab.half_thickness - WING_HALF_THICKNESS) < 0.1 * WING_HALF_THICKNESS
    assert abs(abs(float(slab.thin[1])) - 1.0) < 1e-3
    limb = slab_of(cylinder_points((0, 0, 0), (0, 0.5, 0), 0.05, 2000))
    assert limb.ratio > 0.8


def test_round_limb_is_not_flat():
    skeleton = skeleton_of([("Arm", -1, (0.0, 1.0, 0.0)), ("ForeArm", 0, (0.4, 1.0, 0.0)),
                            ("Hand", 1, (0.8, 1.0, 0.0)), ("Hand_End", 2, (0.9, 1.0, 0.0))])
    arm = cylinder_points((0, 1.0, 0), (0.4, 1.0, 0), 0.05, 1500)
    fore = cylinder_points((0.4, 1.0, 0), (0.8, 1.0, 0), 0.04, 1500)
    floor = np.array([[0.0, 0.0, 0.0], [0.0, 1.1, 0.0]])  # sets the height; no part's
    points = np.concatenate([arm, fore, floor])
    joints = np.concatenate([np.zeros(len(arm)), np.ones(len(fore)), [0, 0]]).astype(int)
    parts = [PartSpec("Arm", 0, 1), PartSpec("ForeArm", 1, 2)]
    fits, shaped, notes = fit_and_shape(points, joints, skeleton, parts)
    assert not [n for n in notes if n.code.startswith("FIT_FLAT")]
    assert shaped[0] is fits[0]
    assert abs(shaped[1].radius - 0.04) < 0.004


PALM_HALF_THICKNESS = 0.01


def flat_hand() -> tuple[Skeleton, np.ndarray, np.ndarray, list[PartSpec]]:
    """An arm along +x ending in a flat hand (a box 0.02 thick, 0.08 wide, 0.1 long): the
    palm on ``Hand``, the merged fingers on ``Fingers``, which no part has (the hand takes
    them: an end part), as a low-poly mitten is skinned."""
    skeleton = skeleton_of([("Arm", -1, (0.0, 1.0, 0.0)), ("Hand", 0, (0.5, 1.0, 0.0)),
                            ("Fingers", 1, (0.55, 1.0, 0.0)), ("Fingers_End", 2, (0.6, 1.0, 0.0))])
    arm = cylinder_points((0, 1.0, 0), (0.5, 1.0, 0), 0.03, 1500)
    t = PALM_HALF_THICKNESS
    hand = box_surface((0.5, 1.0 - t, -0.04), (0.6, 1.0 + t, 0.04), 3000)
    floor = np.array([[0.0, 0.0, 0.0], [0.0, 1.1, 0.0]])  # sets the height; no part's
    points = np.concatenate([arm, hand, floor])
    joints = np.concatenate([np.zeros(len(arm)), np.where(hand[:, 0] < 0.55, 1, 2),
                             [0, 0]]).astype(int)
    return skeleton, points, joints, [PartSpec("Arm", 0, 1), PartSpec("Hand", 1, 2)]


def test_flat_end_part_is_no_thicker_than_its_thickness_bound():
    skeleton, points, joints, parts = flat_hand()
    # Wider than 1.5 times thick: the hand's shape is that of a flat part, but its palm alone
    # is not flat enough for the flat-part rule (as a low-poly mitten's).
    assert slab_of(points[joints == 1]).ratio > 0.3
    unbound = ShapeOptions(flat_cover=np.inf)
    _, before, _ = fit_and_shape(points, joints, skeleton, parts, unbound)
    _, shaped, notes = fit_and_shape(points, joints, skeleton, parts)
    hand_before = {f.part: f for f in before}["Hand"]
    hand = {f.part: f for f in shaped}["Hand"]
    assert "FIT_END_PART" in [n.code for n in notes]
    bound = np.sqrt(2) * PALM_HALF_THICKNESS
    assert hand_before.radius > 2 * bound  # set by the hand's width: a ball through both faces
    # sqrt 2 times the p90 half-thickness along the members' thinnest principal axis (which
    # the box's rim tilts a little): within 5 % of the box's own.
    assert hand.radius == pytest.approx(bound, rel=0.05)
    # The capsule still runs to the finger tips and stays in the hand's mid-plane.
    x = np.array([1.0, 0.0, 0.0])
    assert abs(far_reach(hand, x) - 0.6) < 0.01
    a, b = capsule_ends(hand)
    assert abs(a[1] - 1.0) < 1e-3 and abs(b[1] - 1.0) < 1e-3
    assert thickness_bound(points[joints >= 1], x, -x) == pytest.approx(bound, rel=0.05)


def test_round_end_parts_are_not_bound_by_thickness():
    # The figure's skull, foot and a sphere head: round across their lines (or thinnest
    # towards the parent), so the bound leaves them as they were.
    for head_sphere in (False, True):
        skeleton, points, joints, parts = figure(head_sphere)
        _, free, _ = fit_and_shape(points, joints, skeleton, parts,
                                   ShapeOptions(flat_cover=np.inf))
        _, shaped, _ = fit_and_shape(points, joints, skeleton, parts)
        for a, b in zip(free, shaped, strict=True):
            assert a.radius == b.radius, a.part
            assert np.array_equal(a.bind_transform, b.bind_transform), a.part
    # A plane has no thickness: no bound (rather than a capsule of radius 0).
    plane = np.c_[RNG.uniform(0, 1, 200), np.zeros(200), RNG.uniform(0, 1, 200)]
    assert thickness_bound(plane, np.array([1.0, 0, 0]), None) == np.inf


def test_seed_membership_and_adjusted_parts_are_left_alone():
    skeleton, points, joints, parts = figure()
    seed = [PartSpec(p.name, p.head, p.tail, membership="seed") for p in parts]
    fits, shaped, notes = fit_and_shape(points, joints, skeleton, seed)
    assert all(a is b for a, b in zip(fits, shaped, strict=True)) and not notes
    fixed = [PartSpec(p.name, p.head, p.tail, fixed_radius=0.1) for p in parts]
    fits, shaped, notes = fit_and_shape(points, joints, skeleton, fixed)
    assert all(a is b for a, b in zip(fits, shaped, strict=True)) and not notes


def test_flat_split_off_keeps_the_one_capsule():
    skeleton, points, joints, parts = bird()
    fits, shaped, notes = fit_and_shape(points, joints, skeleton, parts,
                                        ShapeOptions(flat_parts=False))
    assert len(shaped) == len(fits)
    assert not [n for n in notes if n.code.startswith("FIT_FLAT")]


# --------------------------------------------------------------------------------------------
# A real rig: Mixamo Y Bot's feet, hands and head top
# --------------------------------------------------------------------------------------------


def test_mixamo_end_parts_reach_their_vertices():
    from worker.pipeline.fit import FitRequest, fit_parts_of, resolve_parts
    from worker.pipeline.load import load_normalized

    path = shared_rig("mixamo_ybot.fbx")
    rig = load_normalized(path)
    parts, _, _ = resolve_parts(rig, FitRequest(Path(path), Path("/nonexistent")))
    fits, issues = fit_parts_of(rig, parts, KEEP)
    height = rig.height()
    pts = rig.bind_points()
    pos = rig.skeleton.bind_positions()
    shaped = {i.args["part"] for i in issues if i.code == "FIT_END_PART"}
    assert {"HeadTop", "LeftFoot", "RightFoot", "LeftHand", "RightHand"} <= shaped
    by_name = {f.part: f for f in fits}
    for name in ("HeadTop", "LeftFoot", "RightFoot", "LeftHand", "RightHand"):
        fit = by_name[name]
        start, end = capsule_ends(fit)
        if np.linalg.norm(start - pos[fit.head]) > np.linalg.norm(end - pos[fit.head]):
            start, end = end, start
        # Along the capsule, away from the joint (a ball: from the joint to its centre).
        u = end - start if fit.spine_length > 0 else end - pos[fit.head]
        u = u / np.linalg.norm(u)
        assert fit.member_vertices is not None
        tip_of_vertices = float((pts[np.unique(fit.member_vertices)] @ u).max())
        assert abs(far_reach(fit, u) - tip_of_vertices) <= 0.03 * height, name
    floor = float(pts[:, 1].min())
    for name in ("LeftFoot", "RightFoot"):
        assert floor - (-far_reach(by_name[name], np.array([0.0, -1.0, 0.0]))) <= 0.03 * height


# --------------------------------------------------------------------------------------------
# A split part through the whole pipeline: USD writer, QA, previews, report
# --------------------------------------------------------------------------------------------


def test_split_wings_through_fit_asset(tmp_path: Path) -> None:
    import json

    from creatures import make_bird
    from pxr import Usd, UsdGeom

    from worker.pipeline.fit import FitRequest, fit_asset
    from worker.usd.skel import write_rig

    source = tmp_path / "bird.usda"
    write_rig(make_bird().rig, source)
    result = fit_asset(FitRequest(input_path=source, output_dir=tmp_path / "out",
                                  profile="auto-bones", find_overrides=False))
    codes = [i.code for i in result.issues]
    assert result.ok and "QA_FAILED" not in codes and "QA_PREVIEW_FAILED" not in codes
    assert "FIT_FLAT_PART_SPLIT" in codes
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    pieces = [c for c in report["colliders"] if c["split_of"]]
    assert pieces and {c["split_of"] for c in pieces} >= {"Wing2.L", "Wing2.R"}
    assert len({c["prim_path"] for c in report["colliders"]}) == len(report["colliders"])
    # Every piece of a wing bone is bound to that bone, as its whole part would be.
    heads = {c["part"]: c["head_joint"] for c in report["colliders"]}
    for c in pieces:
        assert c["head_joint"] == heads[c["split_of"]]
    stage = Usd.Stage.Open(str(tmp_path / "out" / "colliders.usda"))
    for c in pieces:
        prim = stage.GetPrimAtPath(c["prim_path"])
        assert prim.IsValid() and prim.IsA(UsdGeom.Capsule)
        assert prim.GetAttribute("capfit:headJoint").Get() == c["head_joint"]
    assert set(report["outputs"]["previews"]) >= {"front", "side"}


def test_hand_with_merged_fingers_is_not_split() -> None:
    """A robot's palm with merged fingers is flat, but strips bound to the hand joint cannot
    follow curling fingers: the hand stays one capsule; with every member its own, the same
    slab would be split."""
    from creatures import make_robot

    from worker.core.autobones import auto_parts_for_rig
    from worker.core.fitting import fit_rig
    from worker.core.shaping import shape_rig_fits

    robot = make_robot()
    rig = robot.rig
    names = rig.skeleton.names
    parts = auto_parts_for_rig(rig).parts
    fits, _ = fit_rig(rig, parts, FitOptions(keep_members=True))
    shaped, _ = shape_rig_fits(rig, fits, FitOptions(keep_members=True))
    for hand in robot.digits:
        on_hand = [f for f in shaped if names[f.spec.head] == hand]
        assert len(on_hand) == 1, [f.part for f in on_hand]
        assert on_hand[0].spec.split_of is None
    # The rule is the share of the part's own vertices: asked to split anyway (a share of 0),
    # the same palm becomes several strips.
    forced, _ = shape_rig_fits(rig, fits, FitOptions(keep_members=True),
                               ShapeOptions(flat_rigid=0.0))
    assert any(names[f.spec.head] in robot.digits and f.spec.split_of for f in forced)


def test_short_end_part_runs_back_to_its_joint():
    """A closed 0.01 x 0.04 x 0.01 box of five rings of four corners: the end part's own two
    rings (0.03, 0.04) are shorter than two radii of the square's 0.0071; its segment runs
    back to the joint instead of a ball growing to the corners past the box's end."""
    half, corners = 0.005, [(-1, -1), (-1, 1), (1, 1), (1, -1)]
    rings = [0.0, 0.01, 0.02, 0.03, 0.04]
    points = np.array([(half * a, y, half * b) for y in rings for a, b in corners])
    joints = np.repeat([0, 0, 0, 1, 1], 4)
    skeleton = skeleton_of([("joint1", -1, (0.0, 0.0, 0.0)), ("joint2", 0, (0.0, 0.02, 0.0))])
    parts = [PartSpec("joint1", 0, 1, membership="dominant"),
             PartSpec("joint2", 1, 1, membership="dominant", tail_point=(0.0, 0.035, 0.0))]
    _, shaped, _ = fit_and_shape(points, joints, skeleton, parts)
    end = {f.part: f for f in shaped}["joint2"]
    corner = math.hypot(half, half)
    assert end.radius == pytest.approx(corner, rel=1e-6)
    start, tip = capsule_ends(end)
    assert start[1] == pytest.approx(0.02 + corner, abs=1e-9)  # its back cap ends at the joint
    assert tip[1] + end.radius == pytest.approx(0.04, abs=1e-9)  # no reach past the box
    assert end.inside_fraction == pytest.approx(0.5)  # the 0.03 ring; the end face's corners not


def thigh(offset: float, n_rings: int = 12, per_ring: int = 16
          ) -> tuple[Skeleton, np.ndarray, np.ndarray, list[PartSpec]]:
    """A flattened limb: elliptic rings (half-axes 0.15 across x, 0.3 across z) from y = 0.95
    down to 0.05, its bone ``offset`` off the middle along x; a short shin below it."""
    phi = np.linspace(0, 2 * np.pi, per_ring, endpoint=False)
    ring = np.column_stack([0.15 * np.cos(phi), np.zeros(per_ring), 0.3 * np.sin(phi)])
    ys = np.linspace(0.95, 0.05, n_rings)
    upper = np.concatenate([ring + np.array([0.0, y, 0.0]) for y in ys])
    lower = np.concatenate([0.3 * ring + np.array([0.0, y, 0.0]) for y in (-0.1, -0.3, -0.5)])
    points = np.concatenate([upper, lower])
    joints = np.concatenate([np.zeros(len(upper), int), np.ones(len(lower), int)])
    skeleton = skeleton_of([("Thigh", -1, (offset, 1.0, 0.0)), ("Shin", 0, (offset, 0.0, 0.0)),
                            ("Foot", 1, (offset, -0.6, 0.0))])
    parts = [PartSpec("Thigh", 0, 1), PartSpec("Shin", 1, 2)]
    return skeleton, points, joints, parts


def test_off_centre_bone_in_a_flattened_limb_is_recentred():
    skeleton, points, joints, parts = thigh(offset=0.08)
    fits, shaped, notes = fit_and_shape(points, joints, skeleton, parts)
    before = {f.part: f for f in fits}["Thigh"]
    after = {f.part: f for f in shaped}["Thigh"]
    assert before.bind_transform[:3, 3] == pytest.approx([0.08, 0.5, 0.0])  # on the bone
    # The report says so, with the move and the radii as shares of the height.
    (note,) = [n for n in notes if n.args.get("part") == "Thigh"]
    height = float(np.ptp(points[:, 1]))
    assert note.code == "FIT_RECENTRED" and note.args["offset"] == f"{0.08 / height:.4f}"
    assert note.args["radius"] == f"{after.radius / height:.4f}"
    assert note.args["before"] == f"{before.radius / height:.4f}"
    # Moved to the ellipse's middle, parallel to the bone, as long; the spec is the bone's.
    assert after.bind_transform[:3, 3] == pytest.approx([0.0, 0.5, 0.0], abs=1e-9)
    assert after.spine_length == pytest.approx(before.spine_length)
    assert after.spec.head_point is None and after.spec.tail_point is None
    # Radius: the median distance to the moved segment, bounded by sqrt 2 times the p90
    # half-thickness across, but keeping 40 % of the vertices inside.
    own = points[joints == 0]
    dist = np.sort(point_segment_distances(own, *capsule_ends(after)))
    bound = math.sqrt(2) * float(np.percentile(np.abs(own[:, 0]), 90))
    floor = dist[math.ceil(0.4 * len(dist)) - 1]
    expected = max(min(float(np.median(dist)), bound), floor)
    assert after.radius == pytest.approx(expected, rel=1e-9)
    assert after.radius < 0.95 * before.radius
    assert after.inside_fraction >= 0.4


def test_centred_bone_and_bone_outside_its_members_are_not_moved():
    # The bone in the middle: nothing to correct.
    skeleton, points, joints, parts = thigh(offset=0.0)
    fits, shaped, _ = fit_and_shape(points, joints, skeleton, parts)
    assert {f.part: f for f in shaped}["Thigh"] is {f.part: f for f in fits}["Thigh"]
    # The bone outside the ring (a sheet on one side of it): kept on the bone.
    skeleton, points, joints, parts = thigh(offset=0.45)
    fits, shaped, _ = fit_and_shape(points, joints, skeleton, parts)
    assert {f.part: f for f in shaped}["Thigh"] is {f.part: f for f in fits}["Thigh"]
    # Off by too little of the radius to matter: with recentre_min above the offset's share.
    skeleton, points, joints, parts = thigh(offset=0.08)
    fits, shaped, _ = fit_and_shape(points, joints, skeleton, parts,
                                    ShapeOptions(recentre_min=0.9))
    assert {f.part: f for f in shaped}["Thigh"] is {f.part: f for f in fits}["Thigh"]


# --------------------------------------------------------------------------------------------
# Coarse parts: the radius over their own faces; members behind the head joint
# --------------------------------------------------------------------------------------------


def tube_mesh(rings: list[float], around: int, radius: float, phase: float = 0.0
              ) -> tuple[np.ndarray, np.ndarray]:
    """An open tube along x: ``around`` vertices on each ring (a circle of ``radius``), its
    quads cut into triangles. Returns points (rings * around, 3), triangles (t, 3)."""
    angle = phase + 2 * np.pi * np.arange(around) / around
    points = np.array([(x, radius * math.cos(a), radius * math.sin(a))
                       for x in rings for a in angle])
    tris = []
    for r in range(len(rings) - 1):
        for k in range(around):
            a, b = r * around + k, r * around + (k + 1) % around
            c, d = a + around, b + around
            tris += [(a, b, d), (a, d, c)]
    return points, np.array(tris, dtype=np.int64)


def corner_areas(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """A third of each triangle's area at each of its corners (as the pipeline's)."""
    a, b, c = (points[tris[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    out = np.zeros(len(points))
    for k in range(3):
        np.add.at(out, tris[:, k], area / 3)
    return out


def fit_and_shape_mesh(points: np.ndarray, tris: np.ndarray, joints: np.ndarray,
                       skeleton: Skeleton, parts: list[PartSpec], with_faces: bool = True,
                       options: ShapeOptions | None = None, notes: list | None = None
                       ) -> tuple[dict[str, CapsuleFit], dict[str, CapsuleFit]]:
    """Fitted and shaped parts, area-weighted as the pipeline fits (faces passed or not;
    ``notes`` gets the shaping's issues)."""
    idx, wts = rigid(joints)
    areas = corner_areas(points, tris)
    fits, issues = fit_parts(points, idx, wts, skeleton, parts, KEEP, areas)
    assert not issues
    height = float(np.ptp(points[:, 1]))
    shaped, found = shape_fits(points, idx, wts, skeleton, fits, height, "Y", KEEP, options,
                               vertex_areas=areas, triangles=tris if with_faces else None)
    if notes is not None:
        notes.extend(found)
    return {f.part: f for f in fits}, {f.part: f for f in shaped}


def bar_rig(around: int, phase: float, rings: list[float], split: float, radius: float
            ) -> tuple[Skeleton, np.ndarray, np.ndarray, np.ndarray, list[PartSpec]]:
    """A tube along x on joints at x = 0, 2, 4: the rings before ``split`` are the first
    joint's, the others the second's; parts Upper (0 -> 2, a middle part) and Lower (2 -> 4,
    an end part)."""
    skeleton = skeleton_of([("Upper", -1, (0.0, 0.0, 0.0)), ("Lower", 0, (2.0, 0.0, 0.0)),
                            ("End", 1, (4.0, 0.0, 0.0))])
    points, tris = tube_mesh(rings, around, radius, phase)
    joints = np.where(points[:, 0] < split, 0, 1)
    parts = [PartSpec("Upper", 0, 1), PartSpec("Lower", 1, 2)]
    return skeleton, points, tris, joints, parts


def test_surface_samples_are_even_over_the_area():
    points = np.array([[0.0, 0, 0], [3.0, 0, 0], [0.0, 1.0, 0], [0.0, 0, 2.0]])
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    samples, weights = surface_samples(points, tris, 0.25)
    assert weights.sum() == pytest.approx(1.5 + 1.0)
    # Uniform over each triangle: the samples' weighted mean is the area-weighted centroid.
    centroids = points[tris].mean(axis=1)
    expected = (1.5 * centroids[0] + 1.0 * centroids[1]) / 2.5
    assert (weights @ samples) / weights.sum() == pytest.approx(expected)
    assert len(samples) == 13 ** 2 + 9 ** 2  # longest edges sqrt 10 and sqrt 5 over 0.25
    # A corner weight of 0 at one corner fades linearly: a third of the area's weight lost.
    _, faded = surface_samples(points, tris[:1], 0.25, np.array([1.0, 0.0, 1.0, 1.0]))
    assert faded.sum() == pytest.approx(1.5 * 2 / 3)


def test_cross_span_of_a_box_and_a_round_limb():
    box, box_tris = tube_mesh([0.0, 1.0], 4, 1.0, math.pi / 4)
    round_, round_tris = tube_mesh([0.0, 1.0], 12, 1.0)
    x = np.array([1.0, 0.0, 0.0])
    assert math.degrees(cross_span(box, box_tris, np.zeros(3), x)) == pytest.approx(90.0)
    assert math.degrees(cross_span(round_, round_tris, np.zeros(3), x)) == pytest.approx(30.0)


def test_box_part_radius_from_its_faces_not_its_corners():
    # A square bar of half-side a: its only vertices are corners at the half-diagonal, so
    # the vertices' median is the circumscribed radius sqrt(2) a. Over the side faces the
    # distance to the bone is sqrt(a^2 + t^2), t uniform in -a..a: the median is sqrt(5)/2 a.
    a = 0.25
    skeleton, points, tris, joints, parts = bar_rig(4, math.pi / 4, [0.0, 1.0, 2.0, 3.0, 4.0],
                                                    1.5, a * math.sqrt(2))
    fits, vertex_only = fit_and_shape_mesh(points, tris, joints, skeleton, parts, False)
    notes: list = []
    _, shaped = fit_and_shape_mesh(points, tris, joints, skeleton, parts, notes=notes)
    assert [n.code for n in notes if n.args.get("part") == "Upper"] == ["FIT_COARSE_PART"]
    assert fits["Upper"].radius == pytest.approx(math.sqrt(2) * a)
    assert vertex_only["Upper"].radius == pytest.approx(math.sqrt(2) * a)
    upper = shaped["Upper"]
    assert upper.radius == pytest.approx(math.sqrt(5) / 2 * a, rel=0.02)
    # On its bone, as long; the corners are all outside it (QA counts vertices).
    assert upper.bind_transform[:3, 3] == pytest.approx([1.0, 0.0, 0.0])
    assert upper.spine_length == pytest.approx(2.0)
    assert upper.inside_fraction == 0.0
    # The end part's faces are as coarse: its radius is between the inscribed and the
    # circumscribed one, not the corners' (its segment, cut to the faces' extent less the
    # radius, puts the samples past its ends a little further away than across).
    lower_vertex, lower = vertex_only["Lower"], shaped["Lower"]
    assert a < lower.radius < 0.85 * min(lower_vertex.radius, math.sqrt(2) * a)
    # A statistic that counts vertices is left to them.
    covered = [replace(p, radius_mode="cover", cover_fraction=0.9) for p in parts]
    _, kept = fit_and_shape_mesh(points, tris, joints, skeleton, covered)
    assert kept["Upper"].radius == pytest.approx(math.sqrt(2) * a)


def test_round_limb_faces_change_nothing():
    skeleton, points, tris, joints, parts = bar_rig(16, 0.0, list(np.linspace(0, 4, 17)),
                                                    1.9, 0.25)
    _, without = fit_and_shape_mesh(points, tris, joints, skeleton, parts, False)
    _, with_faces = fit_and_shape_mesh(points, tris, joints, skeleton, parts)
    for name in ("Upper", "Lower"):
        assert with_faces[name].radius == without[name].radius
        assert np.array_equal(with_faces[name].bind_transform, without[name].bind_transform)


def test_members_behind_the_head_move_the_capsule_along_its_bone():
    # The skin weights sit one bone behind the skeleton: the first joint's vertices lie
    # before it (x -2..0). On the bone 0..2 the capsule's radius is their distance to the
    # segment, mostly the gap along it; moved back along the bone over them, it is the tube's.
    skeleton, points, tris, joints, parts = bar_rig(16, 0.0, list(np.linspace(-2, 4, 25)),
                                                    -1e-9, 0.25)
    parts = [replace(p, membership="dominant") for p in parts]  # the head joint's vertices
    notes: list = []
    fits, shaped = fit_and_shape_mesh(points, tris, joints, skeleton, parts, notes=notes)
    before, after = fits["Upper"], shaped["Upper"]
    (note,) = [n for n in notes if n.args.get("part") == "Upper"]
    moved_by = float(np.linalg.norm(after.bind_transform[:3, 3] - before.bind_transform[:3, 3]))
    assert note.code == "FIT_AXIAL_SHIFT"
    assert note.args["offset"] == f"{moved_by / float(np.ptp(points[:, 1])):.4f}"
    assert before.radius > 0.8  # the median member is ~1 behind the head joint
    assert after.radius == pytest.approx(0.25)
    # The members' rings run from -2 to -0.25: their middle is -1.125 (by area, the end
    # rings weigh half as much).
    assert after.bind_transform[:3, 3] == pytest.approx([-1.125, 0.0, 0.0], abs=0.15)
    assert after.bind_transform[:3, 2] == pytest.approx(before.bind_transform[:3, 2])
    assert after.spine_length == pytest.approx(before.spine_length)
    assert after.spec == before.spec and after.inside_fraction >= 0.4
    # The same per vertex (no areas): the rule does not need the surface.
    idx, wts = rigid(joints)
    plain, _ = fit_parts(points, idx, wts, skeleton, parts, KEEP)
    moved, _ = shape_fits(points, idx, wts, skeleton, plain, float(np.ptp(points[:, 1])), "Y",
                          KEEP)
    assert moved[0].radius == pytest.approx(0.25)
    assert moved[0].bind_transform[:3, 3] == pytest.approx([-1.125, 0.0, 0.0])
    # On the line instead, the capsule stays on the bone with the members' distance to the
    # line (0.25), but at least the radius keeping 40 % of them inside the segment: with
    # every member behind the head that is the gap along the bone again, and nothing shrinks.
    _, line = fit_and_shape_mesh(points, tris, joints, skeleton, parts,
                                 options=ShapeOptions(axial_gap="line"))
    dist = np.sort(point_segment_distances(points[joints == 0], *capsule_ends(before)))
    assert dist[math.ceil(0.4 * len(dist)) - 1] >= before.radius
    assert line["Upper"].radius == before.radius
    assert np.array_equal(line["Upper"].bind_transform, before.bind_transform)
    # Off: the capsule stays on its bone.
    _, kept = fit_and_shape_mesh(points, tris, joints, skeleton, parts,
                                 options=ShapeOptions(axial_gap="off"))
    assert kept["Upper"].radius == before.radius
    assert np.array_equal(kept["Upper"].bind_transform, before.bind_transform)


def test_single_quad_sheet_becomes_strips_in_its_plane():
    # One open quad, 2 x 2 in the x-y plane, on one joint at its middle: 4 vertices are too
    # few for the flat-part rule (and their ring is hollow), so it was a ball of radius
    # sqrt 2 around the corners. From samples of its two faces it is a flat part of no
    # thickness: max_split strips across it, each of radius half its strip's width
    # (2 / 8 / 2), edge to edge along a side of the square (not its diagonal).
    skeleton = skeleton_of([("Sheet", -1, (0.0, 0.0, 0.0))])
    points = np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]])
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    joints = np.zeros(4, dtype=np.int64)
    parts = [PartSpec("Sheet", 0, 0, membership="dominant")]
    fits, ball = fit_and_shape_mesh(points, tris, joints, skeleton, parts, with_faces=False)
    assert fits["Sheet"].radius == pytest.approx(math.sqrt(2))
    assert list(ball) == ["Sheet"]  # without its faces the part stays one capsule
    _, shaped = fit_and_shape_mesh(points, tris, joints, skeleton, parts)
    strips = list(shaped.values())
    assert len(strips) == ShapeOptions().max_split
    assert [s.part for s in strips] == ["Sheet"] + [f"Sheet_{k}" for k in range(2, 9)]
    extent = 2.0
    across = []
    for s in strips:
        assert s.radius == pytest.approx(extent / 16, rel=1e-6)
        assert s.radius <= extent / 4
        z = s.bind_transform[:3, 2]
        centre = s.bind_transform[:3, 3]
        assert abs(centre[2]) < 1e-9 and abs(z[2]) < 1e-9  # in the sheet's plane
        side = int(np.argmax(np.abs(z)))
        assert abs(z[side]) == pytest.approx(1.0)  # along a side of the square
        direction = np.eye(3)[side]
        for d in (direction, -direction):  # the caps end at the sheet's edges (3 % of it)
            assert abs(far_reach(s, d) - 1.0) <= 0.03 * extent
        across.append(float(centre[1 - side]))
        assert s.spec.split_of == "Sheet" and s.spec.head == 0
        # Its members are the corners of the faces it covers (both triangles cross every
        # strip): all 4, none inside it. Its coverage is measured over its own points on
        # those faces instead, which all lie in its strip of the sheet.
        assert s.member_vertices is not None and list(s.member_vertices) == [0, 1, 2, 3]
        assert s.vertex_count == 4
        assert s.surface is not None and s.sample_count == len(s.surface) >= 16
        on_faces = s.surface.points(points)
        assert np.allclose(s.surface.barycentric.sum(axis=1), 1.0)
        assert np.all(s.surface.barycentric >= -1e-9)
        offset = on_faces[:, 1 - side] - centre[1 - side]
        assert np.all(np.abs(offset) <= extent / 16 + 1e-9)
        dist = point_segment_distances(on_faces, *ends_of(s))
        assert s.inside_fraction == pytest.approx(float(np.mean(dist <= s.radius * (1 + 1e-9))))
        assert s.inside_fraction >= 0.9
    assert sorted(across) == pytest.approx(list(np.linspace(-0.875, 0.875, 8)))
    # The part's own warnings (4 vertices) are about the part: on its first strip only.
    assert [s.issues for s in strips[1:]] == [[]] * 7


def test_sheet_of_enough_vertices_is_not_measured_on_its_faces():
    # A sheet of 5 x 5 vertices is split by the flat-part rule on its vertices, as before:
    # no surface points.
    skeleton = skeleton_of([("Sheet", -1, (0.0, 0.0, 0.0))])
    grid = np.linspace(-1.0, 1.0, 5)
    points = np.array([[x, y, 0.0] for y in grid for x in grid])
    tris = np.array([t for r in range(4) for c in range(4) for t in
                     ([5 * r + c, 5 * r + c + 1, 5 * r + c + 6],
                      [5 * r + c, 5 * r + c + 6, 5 * r + c + 5])])
    joints = np.zeros(len(points), dtype=np.int64)
    parts = [PartSpec("Sheet", 0, 0, membership="dominant")]
    _, shaped = fit_and_shape_mesh(points, tris, joints, skeleton, parts)
    assert len(shaped) > 1 and all(s.surface is None for s in shaped.values())


def ends_of(fit: CapsuleFit) -> tuple[np.ndarray, np.ndarray]:
    half = 0.5 * fit.spine_length * fit.bind_transform[:3, 2]
    return fit.bind_transform[:3, 3] - half, fit.bind_transform[:3, 3] + half
