"""Auto-bones: parts from any skeleton, the fitter's merged joints / virtual tails, the fallback."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import shared_rig, shared_rig_names
from creatures import Creature, make_bird, make_dragon, make_quadruped, make_robot, make_spider

from worker.core.autobones import (
    AutoOptions,
    AutoResult,
    auto_parts,
    auto_parts_for_rig,
    part_name,
)
from worker.core.fitting import CapsuleFit, PartSpec, fit_parts, fit_rig
from worker.core.rig import Rig, build_skeleton
from worker.core.synthetic import make_humanoid
from worker.pipeline.fit import FitRequest, fit_asset
from worker.pipeline.load import load_normalized
from worker.usd.skel import write_rig


@pytest.fixture(scope="module")
def humanoid() -> Rig:
    return make_humanoid().rig


def by_name(result: AutoResult) -> dict[str, PartSpec]:
    return {p.name: p for p in result.parts}


def test_humanoid_parts_merges_and_skips(humanoid: Rig) -> None:
    result = auto_parts_for_rig(humanoid)
    parts = by_name(result)
    names = humanoid.skeleton.names
    local = [part_name(n) for n in names]
    decisions = {local[d.joint]: d for d in result.decisions}
    assert len(result.decisions) == humanoid.skeleton.joint_count  # one per joint
    # Toes are merged into the foot, whose capsule covers their vertices.
    for digit, owner in (("LeftToeBase", "LeftFoot"), ("RightToeBase", "RightFoot")):
        assert decisions[digit].action == "merged" and decisions[digit].part == owner
        assert "finger/toe" in decisions[digit].reason
        assert local.index(digit) in parts[owner].extra_joints
    # End bones that deform nothing are skipped, with the reason.
    assert decisions["HeadTop_End"].action == "skipped"
    assert "end bone" in decisions["HeadTop_End"].reason
    assert "leaf bone" in decisions["LeftHandMiddle1"].reason  # no vertices in the synthetic
    # Main children: the spine continues up the spine, not into a shoulder or a leg.
    assert local[parts["Hips"].tail] == "Spine"
    assert local[parts["Spine2"].tail] == "Neck"
    # End parts get a virtual tip along their vertices: the head's points up, the hand's out.
    head = parts["Head"]
    assert head.tail == head.head and head.tail_point is not None
    head_pos = humanoid.skeleton.bind_world[head.head, :3, 3]
    assert head.tail_point[1] > head_pos[1] + 0.05
    hand = parts["LeftHand"]
    assert hand.tail_point is not None
    assert hand.tail_point[0] > humanoid.skeleton.bind_world[hand.head, 0, 3]
    codes = [i.code for i in result.issues()]
    assert codes.count("FIT_AUTO_MERGED") == sum(d.action == "merged" for d in result.decisions)
    assert codes.count("FIT_AUTO_SKIPPED") == sum(d.action == "skipped" for d in result.decisions)
    assert codes[0] == "FIT_AUTO_PARTS"


def test_min_bone_size_is_relative_and_unit_aware(humanoid: Rig) -> None:
    default = auto_parts_for_rig(humanoid)
    # The same rig in centimetres gives the same parts (the threshold follows the height).
    scale = np.diag([100.0, 100.0, 100.0, 1.0])
    cm = replace(humanoid, meters_per_unit=0.01,
                 skeleton=replace(humanoid.skeleton, bind_world=scale @ humanoid.skeleton.bind_world),
                 meshes=[replace(m, geom_bind=scale @ m.geom_bind) for m in humanoid.meshes])
    in_cm = auto_parts_for_rig(cm)
    assert [p.name for p in in_cm.parts] == [p.name for p in default.parts]
    assert in_cm.min_size == pytest.approx(100 * default.min_size)
    # An absolute floor in metres merges more, whatever the units.
    coarse = AutoOptions(min_bone_size_m=0.3)
    assert (len(auto_parts_for_rig(cm, coarse).parts) == len(auto_parts_for_rig(humanoid, coarse).parts)
            < len(default.parts))
    # A larger relative threshold merges the (small, finger-less) synthetic hand.
    bigger = auto_parts_for_rig(humanoid, AutoOptions(min_bone_size=0.04))
    hand = next(d for d in bigger.decisions if humanoid.skeleton.names[d.joint].endswith("LeftHand"))
    assert hand.action == "merged" and hand.reason.startswith("small")
    assert len(bigger.parts) == len(default.parts) - 2


def test_extra_joints_and_tail_point_in_the_fitter() -> None:
    # Three joints on the X axis; vertices on a ring around each joint segment.
    skeleton, _, _ = build_skeleton(["a", "b", "c"], [-1, 0, 1], np.stack([
        np.eye(4), *(np.block([[np.eye(3), np.array([[1.0], [0], [0]])], [np.zeros((1, 3)), 1]])
                     for _ in range(2))]))
    ring = np.array([[0, np.cos(t), np.sin(t)] for t in np.linspace(0, 2 * np.pi, 8, endpoint=False)])
    points = np.concatenate([ring * 0.2 + [x, 0, 0] for x in (0.25, 0.75, 1.25, 1.75, 2.5)])
    owner = np.repeat([0, 0, 1, 1, 2], 8)
    idx = np.stack([owner, np.zeros_like(owner)], axis=1).astype(np.int32)
    wts = np.stack([np.ones(len(owner)), np.zeros(len(owner))], axis=1)
    for membership in ("any", "dominant"):
        plain = PartSpec("A", 0, 1, membership=membership)
        merged = replace(plain, extra_joints=(1, 2))
        fits, issues = fit_parts(points, idx, wts, skeleton, [plain, merged])
        assert not issues
        assert fits[1].vertex_count == 40  # every vertex once
        assert fits[0].vertex_count == (32 if membership == "any" else 16)
    # A virtual tail replaces the tail joint's position; head == tail with a tail_point is a
    # capsule, not a sphere, and no FIT_DEGENERATE_SEGMENT.
    tip = PartSpec("C", 2, 2, tail_point=(2.75, 0.0, 0.0))
    sphere = PartSpec("S", 2, 2)
    fits, issues = fit_parts(points, idx, wts, skeleton, [tip, sphere])
    assert not issues and not fits[0].issues
    assert fits[0].spine_length == pytest.approx(0.75)
    assert fits[0].bind_transform[:3, 3] == pytest.approx([2.375, 0, 0])
    assert fits[0].radius == pytest.approx(0.2)
    assert fits[1].spine_length == 0.0
    bad = [PartSpec("X", 0, 1, extra_joints=(7,)), PartSpec("Y", 0, 1, tail_point=(np.nan, 0, 0)),
           PartSpec("Z", 0, 1, joint="hinge")]  # type: ignore[arg-type]
    fits, issues = fit_parts(points, idx, wts, skeleton, bad)
    assert not fits and [i.code for i in issues] == ["FIT_BAD_PART"] * 3


def _all_rigs() -> list[str]:
    return shared_rig_names() or ["<shared rigs absent>"]


@pytest.mark.shared
@pytest.mark.parametrize("name", _all_rigs())
def test_auto_bones_on_every_shared_rig(name: str) -> None:
    rig = load_normalized(shared_rig(name))
    result = auto_parts_for_rig(rig)
    fits, issues = fit_rig(rig, result.parts)
    assert [i.code for i in issues] == [], [i.line() for i in issues]
    assert len(fits) == len(result.parts) >= 1
    points = rig.bind_points()
    diagonal = float(np.linalg.norm(np.ptp(points, axis=0)))
    for fit in fits:
        assert fit.vertex_count >= 1
        assert fit.spine_length + 2 * fit.radius <= diagonal * (1 + 1e-9), fit.part
    # A sensible number: at least one capsule, never more than the deforming bones.
    deforming = sum(d.action != "skipped" for d in result.decisions)
    assert len(fits) <= deforming
    for d in result.decisions:
        assert d.reason, d
    explained = {i.pointer for i in result.issues() if i.code in ("FIT_AUTO_MERGED",
                                                                  "FIT_AUTO_SKIPPED")}
    assert explained == {rig.skeleton.names[d.joint] for d in result.decisions
                         if d.action != "part"}
    # Mirrored bones get the same decision (the Stegosaurus's FrontLeg.L / .R once did not).
    from worker.core.autobones import mirror_joints

    mirror = mirror_joints(rig.skeleton, rig.up_axis, rig.height())
    action = {d.joint: d.action for d in result.decisions}
    for j, k in enumerate(mirror):
        if k >= 0:
            assert action[j] == action[int(k)], (rig.skeleton.names[j], rig.skeleton.names[k])


EXPECTED_COUNTS = {  # measured; a change here is a change of behaviour to look at
    "Fox.glb": 20, "mixamo_ybot.fbx": 20, "mixamo_Michelle.glb": 19,
    # 18 while ties went to the lower joint index: the rings on UpperChest's plane (0.5 / 0.5
    # Chest / UpperChest) were Chest's, UpperChest dominated 6 vertices and was merged.
    # On the plane they start UpperChest's bone (21 vertices, a part of its own).
    "ufbx_maya_kenney_character_7700_binary.fbx": 19,
    "quaternius_Stegosaurus.fbx": 27,  # 26 before FrontLeg.R followed FrontLeg.L
    "quad_skin.glb": 1, "CesiumMan.glb": 19,
}


@pytest.mark.shared
@pytest.mark.parametrize("name", sorted(EXPECTED_COUNTS))
def test_capsule_counts(name: str) -> None:
    result = auto_parts_for_rig(load_normalized(shared_rig(name)))
    assert len(result.parts) == EXPECTED_COUNTS[name]


@pytest.mark.shared
def test_kenney_control_bones_are_skipped() -> None:
    rig = load_normalized(shared_rig("ufbx_maya_kenney_character_7700_binary.fbx"))
    result = auto_parts_for_rig(rig)
    names = rig.skeleton.names
    skipped = {names[d.joint]: d.reason for d in result.decisions if d.action == "skipped"}
    assert "IK/control" in skipped["LeftFootIK"] and "IK/control" in skipped["HipsCtrl"]
    assert "twist/roll" in skipped["LeftHeelRoll"]
    assert {p.name for p in result.parts} >= {"Hips", "Head", "LeftHand", "LeftFoot"}
    # merge_digits off (and no size threshold) keeps a finger as its own part.
    kept = auto_parts_for_rig(rig, AutoOptions(merge_digits=False, min_vertices=1,
                                               min_bone_size=0.0))
    assert "LeftHandIndex1" in {p.name for p in kept.parts}
    assert "LeftHandIndex1" not in {p.name for p in result.parts}


def test_profile_auto_falls_back_to_auto_bones(tmp_path: Path) -> None:
    """A skeleton no shipped profile knows: --profile auto reports it and generates parts."""
    rig = make_humanoid().rig
    renamed = replace(rig.skeleton, names=[f"bone{j:02d}" for j in range(rig.skeleton.joint_count)],
                      paths=[p.replace("Hips", "Root") for p in rig.skeleton.paths])
    source = tmp_path / "nameless.usda"
    write_rig(replace(rig, skeleton=renamed, animations=[]), source)
    result = fit_asset(FitRequest(input_path=source, output_dir=tmp_path / "out",
                                  find_overrides=False))
    codes = [i.code for i in result.issues]
    assert "PROFILE_AUTO_BONES_FALLBACK" in codes and "FIT_AUTO_PARTS" in codes
    fallback = next(i for i in result.issues if i.code == "PROFILE_AUTO_BONES_FALLBACK")
    assert fallback.severity.value == "warning"
    assert result.ok and len(result.fits) >= 10
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["profile"]["name"] == "auto-bones"
    assert any(i["code"] == "FIT_AUTO_MERGED" for i in report["issues"])


def test_overrides_apply_to_auto_bones(tmp_path: Path) -> None:
    source = tmp_path / "synth.usda"
    write_rig(make_humanoid().rig, source)
    plain = fit_asset(FitRequest(input_path=source, output_dir=tmp_path / "a", profile="auto-bones",
                                 find_overrides=False, previews=False))
    overrides = tmp_path / "o.json"
    overrides.write_text(json.dumps({"schema_version": 1, "parts": {"Head": {"radius_scale": 2.0},
                                                                     "LeftFoot": {"delete": True}}}))
    changed = fit_asset(FitRequest(input_path=source, output_dir=tmp_path / "b",
                                   profile="auto-bones", overrides=overrides, previews=False))
    a = {f.part: f for f in plain.fits}
    b = {f.part: f for f in changed.fits}
    assert b["Head"].radius == pytest.approx(2 * a["Head"].radius)
    assert b["Head"].spine_length == pytest.approx(a["Head"].spine_length)  # tip kept
    assert b["LeftHand"].radius == pytest.approx(a["LeftHand"].radius)
    assert "LeftFoot" not in b and "LeftFoot" in a


def test_auto_parts_without_any_weight_on_a_root() -> None:
    """quad_skin-like input: many roots, few vertices -> one part, nothing empty."""
    count = 4
    skeleton, _, _ = build_skeleton([f"r{i}" for i in range(count)], [-1] * count,
                                    np.stack([np.eye(4)] * count))
    points = np.array([[1.0, 1, 0], [-1, 1, 0], [1, -1, 0], [-1, -1, 0]])
    idx = np.array([[0, 1], [0, 1], [2, 0], [0, 0]], dtype=np.int32)
    wts = np.array([[0.6, 0.4], [0.7, 0.3], [1.0, 0], [1.0, 0]])
    result = auto_parts(skeleton, points, idx, wts, height=2.0)
    assert [p.name for p in result.parts] == ["r0"]
    assert set(result.parts[0].extra_joints) == {2}
    assert {d.action for d in result.decisions} == {"part", "merged", "skipped"}


# --------------------------------------------------------------------------------------------
# Creatures: root chains, mirrored chains, digits by shape (tests/creatures.py)
# --------------------------------------------------------------------------------------------


def _owners(result: AutoResult) -> dict[str, str]:
    """Bone name -> the part whose capsule covers its vertices ("" for skipped bones)."""
    names = result.skeleton.names
    return {names[d.joint]: d.part for d in result.decisions}


def _capsule_bottom(fit: CapsuleFit) -> float:
    """Lowest Y of a fitted capsule (rig space, Y up)."""
    centre, axis = fit.bind_transform[:3, 3], fit.bind_transform[:3, 2]
    ends = (centre + axis * fit.spine_length / 2, centre - axis * fit.spine_length / 2)
    return min(float(e[1]) for e in ends) - fit.radius


def _assert_mirrored(result: AutoResult, mirrors: dict[str, str]) -> None:
    """The same decision for a bone and its mirror, and their parts mirror each other."""
    names = result.skeleton.names
    decision = {names[d.joint]: d for d in result.decisions}
    heads = {p.name: names[p.head] for p in result.parts}
    for bone, other in mirrors.items():
        a, b = decision[bone], decision[other]
        assert a.action == b.action, (bone, a, other, b)
        if a.part:
            assert mirrors.get(heads[a.part], heads[a.part]) == heads[b.part], (bone, a, b)


@pytest.mark.parametrize("leg_roots", ["separate", "under_root", "body"])
@pytest.mark.parametrize("sided_names", [True, False])
def test_spider_leg_chains_get_their_own_mirrored_parts(leg_roots: str, sided_names: bool) -> None:
    spider = make_spider(leg_roots, sided_names=sided_names)
    rig = spider.rig
    result = auto_parts_for_rig(rig)
    owners = _owners(result)
    heads = {p.name: rig.skeleton.names[p.head] for p in result.parts}
    assert len(spider.chains) == 8
    for chain, bones in spider.chains.items():
        own = {heads[p] for p in {owners[b] for b in bones}}
        # Below the coxa every leg bone is covered by a part of its own leg; a coxa that is a
        # root (or under a non-deforming root) goes to its leg too, not to the body.
        covered = bones if leg_roots != "body" else bones[1:]
        assert all(heads[owners[b]] in bones for b in covered), (chain, owners)
        assert len(own & set(bones)) >= 3, chain
    _assert_mirrored(result, spider.mirrors)
    assert {heads[p.name] for p in result.parts} >= {"Body", "Abdomen"}
    fits, issues = fit_rig(rig, result.parts)
    assert not issues and len(fits) == len(result.parts)
    points = rig.bind_points()
    largest = float(np.ptp(points, axis=0).max())
    height = rig.height()
    ground = float(points[:, 1].min())
    for fit in fits:
        assert fit.radius <= largest / 4, fit.part
        assert _capsule_bottom(fit) >= ground - 0.03 * height, fit.part
    # The body and the abdomen keep their own sizes: no leg vertices were merged into them (the
    # abdomen, a root part as big as the body under a non-deforming root, was a 0.5 m sphere
    # holding the 8 coxae; its ellipsoid's semi-axes are 0.26-0.42 m).
    body = next(f for f in fits if heads[f.part] == "Body")
    abdomen = next(f for f in fits if heads[f.part] == "Abdomen")
    assert body.radius < 0.25 and abdomen.radius < 0.35


def test_spider_mirrors_found_from_the_geometry() -> None:
    from worker.core.autobones import mirror_joints

    for sided in (True, False):
        spider = make_spider("under_root", sided_names=sided)
        skeleton = spider.rig.skeleton
        names = skeleton.names
        mirror = mirror_joints(skeleton, "Y", spider.rig.height())
        for bone, other in spider.mirrors.items():
            assert names[mirror[names.index(bone)]] == other
        for centre in ("Armature", "Body", "Abdomen"):
            assert mirror[names.index(centre)] == names.index(centre)


def test_mirror_names_with_serial_numbers() -> None:
    """Fox-style names: the side is in the name but the serial numbers differ (and the
    geometry alone, 5 % of the height off, would not pair the lower legs)."""
    from worker.core.autobones import mirror_joints

    names = ["b_Root_00", "b_Hip_01", "b_LeftLeg01_015", "b_LeftLeg02_016", "b_RightLeg01_019",
             "b_RightLeg02_020"]
    parents = [-1, 0, 1, 2, 1, 4]
    positions = [(0, 0, 0), (0, 1, 0), (0.2, 1, 0), (0.2, 0.5, 0), (-0.21, 1, 0), (-0.2, 0.5, 0.1)]
    bind = np.tile(np.eye(4), (len(names), 1, 1))
    bind[:, :3, 3] = positions
    skeleton, _, _ = build_skeleton(names, parents, bind, bind)
    mirror = mirror_joints(skeleton, "Y", 1.0)
    got = {skeleton.names[j]: skeleton.names[m] for j, m in enumerate(mirror)}
    assert got["b_LeftLeg01_015"] == "b_RightLeg01_019"
    assert got["b_RightLeg02_020"] == "b_LeftLeg02_016"
    assert got["b_Hip_01"] == "b_Hip_01"
    # Without the side in the names, the geometry pairs the upper legs only.
    plain = replace(skeleton, names=[n.replace("Left", "A").replace("Right", "B")
                                     for n in skeleton.names])
    mirror = mirror_joints(plain, "Y", 1.0)
    got = {plain.names[j]: (plain.names[m] if m >= 0 else None) for j, m in enumerate(mirror)}
    assert got["b_ALeg01_015"] == "b_BLeg01_019" and got["b_ALeg02_016"] is None
    # A side letter glued to a word (the robot's UpperArmL) names the mirror too.
    glued = replace(skeleton, names=[n.replace("Left", "").replace("Right", "")
                                     .replace("Leg01_015", "LegL_01").replace("Leg02_016", "LegL_02")
                                     .replace("Leg01_019", "LegR_01").replace("Leg02_020", "LegR_02")
                                     for n in skeleton.names])
    mirror = mirror_joints(glued, "Y", 1.0)
    got = {glued.names[j]: (glued.names[m] if m >= 0 else None) for j, m in enumerate(mirror)}
    assert got["b_LegL_01"] == "b_LegR_01" and got["b_LegL_02"] == "b_LegR_02"


def test_mirrored_pair_is_decided_together() -> None:
    """The right claws are 15 % smaller, below the size threshold on their own: they keep a
    part because the left ones do (and an exactly mirrored spider gives the same parts)."""
    spider = make_spider(right_claw_scale=0.85)
    result = auto_parts_for_rig(spider.rig)
    names = result.skeleton.names
    decision = {names[d.joint]: d for d in result.decisions}
    assert decision["Leg1_R_Pretarsus"].action == decision["Leg1_L_Pretarsus"].action == "part"
    assert decision["Leg1_R_Pretarsus"].reason.startswith("kept as the mirror of Leg1_L_Pretarsus")
    assert decision["Leg1_L_Pretarsus"].reason == "significant deforming bone"
    exact = auto_parts_for_rig(make_spider(right_claw_scale=1.0).rig)
    assert [p.name for p in exact.parts] == [p.name for p in result.parts]
    # Both smaller than the threshold: both merge.
    tiny = make_spider(right_claw_scale=0.85)
    merged = auto_parts_for_rig(tiny.rig, AutoOptions(min_bone_size=0.04))
    decision = {names[d.joint]: d for d in merged.decisions}
    assert decision["Leg1_R_Pretarsus"].action == decision["Leg1_L_Pretarsus"].action == "merged"


def test_robot_fingers_merge_into_the_hands() -> None:
    robot = make_robot()
    rig = robot.rig
    result = auto_parts_for_rig(rig)
    names = rig.skeleton.names
    owners = _owners(result)
    decision = {names[d.joint]: d for d in result.decisions}
    heads = {p.name: names[p.head] for p in result.parts}
    for hand, fingers in robot.digits.items():
        on_hand = {owners[b] for b in [hand, *fingers]}
        assert len(on_hand) <= 2, (hand, on_hand)
        assert heads[owners[hand]] == hand
        for finger in fingers:
            assert decision[finger].action == "merged", finger
            assert decision[finger].reason.startswith("digit"), decision[finger]
    _assert_mirrored(result, robot.mirrors)
    assert len(result.parts) == 19  # pelvis, torso, chest, neck, head; 2 x (4 arm + 3 leg)
    fits, issues = fit_rig(rig, result.parts)
    assert not issues
    hand_fit = next(f for f in fits if heads[f.part] == "HandL")
    assert hand_fit.radius < 0.08  # the palm and fingers' size, not the arm's
    # Merging digits is an option: off, the fingers are parts of their own.
    kept = auto_parts_for_rig(rig, AutoOptions(merge_digits=False))
    kept_heads = {names[p.head] for p in kept.parts}
    assert {f"HandL_0{f}_01" for f in range(1, 6)} <= kept_heads
    assert len(kept.parts) > len(result.parts) + 8


def test_digit_shape_spares_limbs_and_tails() -> None:
    """Legs under a spider's body, a humanoid's arms and neck, a tail: not digits."""
    for rig in (make_spider("body").rig, make_humanoid().rig, make_quadruped().rig):
        result = auto_parts_for_rig(rig)
        assert not [d for d in result.decisions if d.reason.startswith("digit")], rig.source_path
    quadruped = make_quadruped()
    result = auto_parts_for_rig(quadruped.rig)
    heads = {quadruped.rig.skeleton.names[p.head] for p in result.parts}
    assert {"Tail1", "Tail4", "Head", "FrontPaw.L", "FrontPaw.R", "BackPaw.L"} <= heads
    _assert_mirrored(result, quadruped.mirrors)


def test_small_root_chain_merges_into_the_nearest_part() -> None:
    """A small prop bone that is a root of its own goes to the part its vertices touch, not
    to the largest root part."""
    robot = make_robot()
    rig = robot.rig
    skeleton = rig.skeleton
    names = [*skeleton.names, "Badge"]
    parents = [*skeleton.parents.tolist(), -1]
    bind = np.concatenate([skeleton.bind_world, np.eye(4)[None]])
    bind[-1, :3, 3] = (0.0, 0.52, 0.07)  # on the front of the right shin... in front of ShinR
    bind[-1, 0, 3] = -0.1
    new_skeleton, _, _ = build_skeleton(names, parents, bind, bind)
    mesh = rig.meshes[0]
    badge = np.array([[-0.1 + dx, 0.52 + dy, 0.065] for dx in (-0.01, 0.01) for dy in
                      (-0.02, -0.01, 0.0, 0.01, 0.02)])
    points = np.concatenate([mesh.points, badge])
    joint = new_skeleton.names.index("Badge")
    idx = np.concatenate([mesh.joint_indices, np.full((len(badge), 2), joint)])
    wts = np.concatenate([mesh.joint_weights, np.tile([1.0, 0.0], (len(badge), 1))])
    result = auto_parts(new_skeleton, points, idx, wts, rig.height())
    decision = next(d for d in result.decisions if d.joint == joint)
    assert decision.action == "merged" and decision.part == "ShinR", decision
    assert "nearest part" in decision.reason


def test_a_profile_that_names_finger_bones_fits_them() -> None:
    """Merging digits is how auto-bones generates parts; a profile asks for fingers by naming
    them, and gets finger-sized capsules."""
    from worker.profiles.csv_io import parse_profile
    from worker.profiles.library import load_types
    from worker.profiles.matching import resolve

    robot = make_robot()
    rig = robot.rig
    rows = ["Part Name,HeadBone,TailBone", "LeftHand,HandL,HandL",
            *(f"LeftFinger{f},HandL_0{f}_01,HandL_0{f}_03" for f in range(1, 6))]
    profile = parse_profile("\n".join(rows), name="robot_fingers", types=load_types())
    parts, issues = resolve(profile, rig.skeleton)
    assert not issues and len(parts) == 6
    fits, fit_issues = fit_rig(rig, parts)
    assert not fit_issues
    fingers = [f for f in fits if f.part.startswith("LeftFinger")]
    assert len(fingers) == 5
    assert all(f.radius == pytest.approx(0.011, rel=0.1) for f in fingers)


CREATURES = {"spider": make_spider, "robot": make_robot, "quadruped": make_quadruped,
             "dragon": make_dragon, "bird": make_bird}


@pytest.mark.parametrize("kind", sorted(CREATURES))
def test_creatures_mirrored_bounded_and_above_ground(kind: str) -> None:
    """Every creature: mirrored bones decided alike, every chain with a part of its own, no
    radius above a quarter of the largest extent, nothing 3 % of the height below the ground,
    toes and fingers (where they are digits) merged."""
    creature: Creature = CREATURES[kind]()
    rig = creature.rig
    result = auto_parts_for_rig(rig)
    assert creature.mirrors
    _assert_mirrored(result, creature.mirrors)
    owners = _owners(result)
    heads = {p.name: rig.skeleton.names[p.head] for p in result.parts}
    for chain, bones in creature.chains.items():
        assert {heads[owners[b]] for b in bones} & set(bones), chain
    for hand, digits in creature.digits.items():
        assert {owners[d] for d in digits} == {owners[hand]}, hand
    fits, issues = fit_rig(rig, result.parts)
    assert not issues and len(fits) == len(result.parts)
    points = rig.bind_points()
    largest, height = float(np.ptp(points, axis=0).max()), rig.height()
    ground = float(points[:, 1].min())
    for fit in fits:
        assert fit.radius <= largest / 4, fit.part
        assert _capsule_bottom(fit) >= ground - 0.03 * height, fit.part


def test_dragon_wing_fingers_are_not_digits() -> None:
    """Named fingers as long as the wing keep their own parts; the toes merge into the feet."""
    dragon = make_dragon()
    result = auto_parts_for_rig(dragon.rig)
    heads = {dragon.rig.skeleton.names[p.head] for p in result.parts}
    for side in ("L", "R"):
        for f in (1, 2, 3):
            assert set(dragon.chains[f"wing_{side}_finger{f}"]) <= heads
        assert f"WingHand.{side}" in heads and f"FrontToe1.{side}" not in heads
