"""--physics ragdoll: the ragdoll layer read back with usd-core's UsdPhysics parser and
UsdValidation; joint frames, masses, filtering; the optional engine drop test."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import ROOT, shared_rig
from pxr import Gf, Usd, UsdGeom, UsdPhysics, UsdSkel

from worker.core import synthetic
from worker.core.autobones import auto_parts_for_rig
from worker.core.fitting import fit_rig
from worker.core.geometry import capsule_volume, segment_segment_distance
from worker.core.mass import distribute_mass, rig_mass_shares
from worker.core.rig import Mesh, Rig, Skeleton, build_skeleton
from worker.core.synthetic import SyntheticRig, make_humanoid
from worker.pipeline.fit import FitRequest, fit_asset
from worker.pipeline.load import load_normalized
from worker.profiles.library import load_profile
from worker.profiles.matching import resolve
from worker.usd.ragdoll import capsule_mass, capsule_segment, forward_side, plan_ragdoll
from worker.usd.skel import write_rig
from worker.usd.validate import validation_errors

PARSE = getattr(UsdPhysics, "UsdPhysicsLoadStageFromPrimRange", None) or \
    UsdPhysics.LoadUsdPhysicsFromRange


@pytest.fixture(scope="module", params=["auto", "auto-bones"])
def ragdoll(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory):
    folder = tmp_path_factory.mktemp("ragdoll")
    source = folder / "synth.usda"
    write_rig(make_humanoid(bind_differs_from_rest=True, frames=10).rig, source)
    result = fit_asset(FitRequest(input_path=source, output_dir=folder / "synth",
                                  profile=request.param, physics="ragdoll", previews=False,
                                  find_overrides=False))
    assert result.ok, [i.line() for i in result.issues]
    stage = Usd.Stage.Open(str(folder / "synth" / "synth.usda"))
    return result, stage


def world(stage: Usd.Stage, path) -> np.ndarray:
    """Column-vector world matrix of a prim at the default time."""
    xf = UsdGeom.Xformable(stage.GetPrimAtPath(path))
    return np.array(xf.ComputeLocalToWorldTransform(Usd.TimeCode.Default())).T


def test_layout_and_validation(ragdoll) -> None:
    result, stage = ragdoll
    folder = result.output_dir
    assert (folder / "ragdoll.usda").is_file()
    assert list(stage.GetRootLayer().subLayerPaths) == ["./ragdoll.usda", "./colliders.usda",
                                                        "./rig.usdc"]
    assert validation_errors(stage) == []
    codes = [i.code for i in result.issues]
    assert "USD_RAGDOLL" in codes and "USD_RAGDOLL_FREE_BODY" not in codes


def test_parser_reports_every_body_joint_and_filtered_pair(ragdoll) -> None:
    result, stage = ragdoll
    parsed = PARSE(stage, ["/"])
    root = stage.GetDefaultPrim().GetPath()
    ragdoll_scope = root.AppendChild("Ragdoll")
    paths, bodies = parsed[UsdPhysics.ObjectType.RigidBody]
    rd = {p: d for p, d in zip(paths, bodies, strict=True) if p.HasPrefix(ragdoll_scope)}
    hit = [d for p, d in zip(paths, bodies, strict=True) if not p.HasPrefix(ragdoll_scope)]
    assert len(rd) == len(result.fits) == len(hit)
    assert not any(d.kinematicBody for d in rd.values())
    assert all(d.kinematicBody for d in hit)  # the animated hit boxes stay kinematic
    joints = []
    for kind in (UsdPhysics.ObjectType.SphericalJoint, UsdPhysics.ObjectType.RevoluteJoint,
                 UsdPhysics.ObjectType.FixedJoint):
        if kind in parsed:
            joints += [(kind, d) for d in parsed[kind][1]]
    assert len(joints) == len(rd) - 1  # one tree
    for _kind, d in joints:
        assert d.isValid and d.jointEnabled and not d.collisionEnabled
        assert d.body0 in rd and d.body1 in rd
        # Each jointed pair is also filtered, one way.
        assert d.body1 in rd[d.body0].filteredCollisions or d.body0 in rd[d.body1].filteredCollisions
    kinds = {k for k, _ in joints}
    assert UsdPhysics.ObjectType.SphericalJoint in kinds
    assert UsdPhysics.ObjectType.RevoluteJoint in kinds  # elbows / forearms, knees
    articulations = parsed[UsdPhysics.ObjectType.Articulation][1]
    assert len(articulations) == 1
    assert len(articulations[0].articulatedBodies) == len(rd)
    # The ragdoll's colliders are in a group that never collides with the hit boxes'.
    groups = dict(zip(*parsed[UsdPhysics.ObjectType.CollisionGroup], strict=True))
    ragdoll_group = groups[ragdoll_scope.AppendPath("CollisionGroups/RagdollBodies")]
    assert ragdoll_scope.AppendPath("CollisionGroups/HitBoxes") in ragdoll_group.filteredGroups
    # Every pair of capsules overlapping at rest is filtered.
    fits = {f.part: f for f in result.fits}
    names = {p: stage.GetPrimAtPath(p).GetAttribute("capfit:part").Get() for p in rd}
    filtered = {frozenset((a, b)) for a, d in rd.items() for b in d.filteredCollisions}
    for a in rd:
        for b in rd:
            if a < b:
                fa, fb = fits[names[a]], fits[names[b]]
                pa = (fa.bind_transform[:3, 3] - fa.bind_transform[:3, 2] * fa.spine_length / 2,
                      fa.bind_transform[:3, 3] + fa.bind_transform[:3, 2] * fa.spine_length / 2)
                pb = (fb.bind_transform[:3, 3] - fb.bind_transform[:3, 2] * fb.spine_length / 2,
                      fb.bind_transform[:3, 3] + fb.bind_transform[:3, 2] * fb.spine_length / 2)
                if segment_segment_distance(*pa, *pb) < fa.radius + fb.radius:
                    assert frozenset((a, b)) in filtered, (a, b)


def test_joint_frames_agree_in_both_bodies(ragdoll) -> None:
    _result, stage = ragdoll
    height = float(np.ptp(make_humanoid().rig.bind_points()[:, 1]))
    checked = 0
    for prim in stage.Traverse():
        if not prim.IsA(UsdPhysics.Joint):
            continue
        joint = UsdPhysics.Joint(prim)
        frames = []
        for rel, pos, rot in ((joint.GetBody0Rel(), joint.GetLocalPos0Attr(), joint.GetLocalRot0Attr()),
                              (joint.GetBody1Rel(), joint.GetLocalPos1Attr(), joint.GetLocalRot1Attr())):
            body = world(stage, rel.GetTargets()[0])
            q = rot.Get()
            local = np.eye(4)
            local[:3, :3] = np.array(Gf.Matrix3d(Gf.Rotation(q))).T
            local[:3, 3] = np.array(pos.Get())
            frames.append(body @ local)
        assert np.abs(frames[0][:3, 3] - frames[1][:3, 3]).max() < 1e-5 * height
        assert np.abs(frames[0][:3, :3] - frames[1][:3, :3]).max() < 1e-5
        checked += 1
    assert checked >= 10


def test_bodies_are_dynamic_unbound_unnested_with_mass(ragdoll) -> None:
    result, stage = ragdoll
    scope = stage.GetDefaultPrim().GetPath().AppendChild("Ragdoll")
    bodies = [p for p in stage.Traverse()
              if p.HasAPI(UsdPhysics.RigidBodyAPI) and p.GetPath().HasPrefix(scope)]
    assert len(bodies) == len(result.fits)
    for prim in bodies:
        assert not prim.HasAPI(UsdSkel.BindingAPI)  # the engine moves them, not the skeleton
        parent = prim.GetParent()
        while parent:
            assert not parent.HasAPI(UsdPhysics.RigidBodyAPI)
            parent = parent.GetParent()
        capsule = UsdGeom.Capsule(prim)
        r, h = capsule.GetRadiusAttr().Get(), capsule.GetHeightAttr().Get()
        mass_api = UsdPhysics.MassAPI(prim)
        mass = mass_api.GetMassAttr().Get()
        assert mass > 0
        # Inertia: a uniform capsule of the body's mass (the capsule's, scaled by the mass).
        own, own_inertia = capsule_mass(r, h, 1000.0)
        assert np.array(mass_api.GetDiagonalInertiaAttr().Get()) == pytest.approx(
            own_inertia * mass / own, rel=1e-5)
    ragdoll_scope = stage.GetPrimAtPath(scope)
    assert ragdoll_scope.GetAttribute("capfit:massRule").Get() == "mesh-voxel"  # open tubes
    total = sum(UsdPhysics.MassAPI(p).GetMassAttr().Get() for p in bodies)
    assert total == pytest.approx(ragdoll_scope.GetAttribute("capfit:meshMass").Get(), rel=1e-5)
    assert total == pytest.approx(1000 * synthetic_volume(make_humanoid()), rel=0.10)
    roots = [p for p in bodies if p.HasAPI(UsdPhysics.ArticulationRootAPI)]
    assert len(roots) == 1


def test_capsule_mass_matches_its_limits_and_sampling() -> None:
    m, inertia = capsule_mass(0.5, 0.0, 2.0)  # a sphere
    assert m == pytest.approx(2.0 * 4 / 3 * math.pi * 0.125)
    assert inertia == pytest.approx([0.4 * m * 0.25] * 3)
    # Against Monte Carlo integration over the solid.
    rng = np.random.default_rng(5)
    r, h = 0.2, 0.9
    pts = rng.uniform([-r, -r, -h / 2 - r], [r, r, h / 2 + r], size=(400_000, 3))
    z = np.clip(pts[:, 2], -h / 2, h / 2)
    inside = np.linalg.norm(pts - np.stack([0 * z, 0 * z, z], axis=1), axis=1) <= r
    box = (2 * r) ** 2 * (h + 2 * r)
    m, inertia = capsule_mass(r, h, 1.0)
    p = pts[inside]
    mc_mass = box * inside.mean()
    ixx = box / len(pts) * ((p[:, 1] ** 2 + p[:, 2] ** 2).sum())
    izz = box / len(pts) * ((p[:, 0] ** 2 + p[:, 1] ** 2).sum())
    assert m == pytest.approx(mc_mass, rel=0.01)
    assert inertia[0] == pytest.approx(ixx, rel=0.02)
    assert inertia[2] == pytest.approx(izz, rel=0.02)


def test_segment_distance() -> None:
    a, b = np.array([0.0, 0, 0]), np.array([1.0, 0, 0])
    assert segment_segment_distance(a, b, np.array([0.5, 1, 0]), np.array([0.5, 2, 0])) == pytest.approx(1)
    assert segment_segment_distance(a, b, np.array([2.0, 0, 1]), np.array([3.0, 0, 1])) == \
        pytest.approx(math.sqrt(2))
    assert segment_segment_distance(a, a, b, b) == pytest.approx(1)
    assert segment_segment_distance(a, b, np.array([0.0, 1, 0]), np.array([1.0, 1, 0])) == pytest.approx(1)


def test_hinges_and_profile_limits() -> None:
    rig = make_humanoid().rig
    parts, _ = resolve(load_profile("mixamo"), rig.skeleton)
    parts = [p if p.name != "LeftKnee" else
             type(p)(**{**p.__dict__, "hinge_lower": -3.0, "hinge_upper": 120.0}) for p in parts]
    parts = [p if p.name != "Neck" else type(p)(**{**p.__dict__, "cone_limit": 20.0})
             for p in parts]
    parts = [p if p.name != "HeadTop" else type(p)(**{**p.__dict__, "joint": "fixed"})
             for p in parts]
    fits, _ = fit_rig(rig, parts)
    plan = plan_ragdoll(rig.skeleton, fits, 1.0, "Y")
    by_child = {fits[j.child].part: j for j in plan.joints}
    assert by_child["LeftKnee"].kind == "revolute" and by_child["LeftElbow"].kind == "revolute"
    assert (by_child["LeftKnee"].lower, by_child["LeftKnee"].upper) == (-3.0, 120.0)
    assert by_child["Neck"].kind == "spherical" and by_child["Neck"].cone == 20.0
    assert by_child["HeadTop"].kind == "fixed"
    # The straight synthetic leg hinges about the left-right axis (X).
    assert abs(by_child["LeftKnee"].frame[:, 0] @ [1, 0, 0]) == pytest.approx(1, abs=1e-6)
    assert fits[plan.roots[0]].part == "Hips" and not plan.free


@pytest.mark.shared
def test_secondary_roots_hang_from_the_nearest_body() -> None:
    """The Stegosaurus's feet are root bones: they join the leg they touch, nothing is free."""
    rig = load_normalized(shared_rig("quaternius_Stegosaurus.fbx"))
    fits, _ = fit_rig(rig, auto_parts_for_rig(rig).parts)
    plan = plan_ragdoll(rig.skeleton, fits, rig.meters_per_unit, rig.up_axis)
    assert len(plan.roots) == 1 and not plan.free
    assert len(plan.joints) == len(fits) - 1
    feet = {fits[j.child].part: fits[j.parent].part for j in plan.joints
            if fits[j.child].part.startswith(("BackFoot", "FrontFoot"))}
    assert feet == {"BackFoot.R": "BackLowLeg.R", "BackFoot.L": "BackLowLeg.L",
                    "FrontFoot.R": "FrontLowLeg.R", "FrontFoot.L": "FrontLowLeg.L"}


@pytest.mark.shared
@pytest.mark.parametrize(("name", "profile"), [("Fox.glb", "auto"), ("mixamo_ybot.fbx", "auto-bones")])
def test_shared_rig_ragdolls_validate_and_parse(name: str, profile: str, tmp_path) -> None:
    result = fit_asset(FitRequest(input_path=shared_rig(name), output_dir=tmp_path / "a",
                                  profile=profile, physics="ragdoll", previews=False,
                                  find_overrides=False))
    assert result.ok, [i.line() for i in result.issues if i.severity.value == "error"]
    stage = Usd.Stage.Open(str(result.output_dir / Path(result.report.outputs.root_layer).name))
    assert validation_errors(stage) == []
    parsed = PARSE(stage, ["/"])
    scope = stage.GetDefaultPrim().GetPath().AppendChild("Ragdoll")
    bodies = [p for p in parsed[UsdPhysics.ObjectType.RigidBody][0] if p.HasPrefix(scope)]
    joints = sum(len(parsed[k][0]) for k in (UsdPhysics.ObjectType.SphericalJoint,
                                             UsdPhysics.ObjectType.RevoluteJoint) if k in parsed)
    assert len(bodies) == len(result.fits) and joints == len(bodies) - 1


# --------------------------------------------------------------------------------------------
# Mass: the mesh's mass shared over the bodies
# --------------------------------------------------------------------------------------------


def synthetic_volume(built: SyntheticRig, samples: int = 600_000) -> float:
    """The synthetic humanoid's solid volume (rig units^3), by Monte Carlo over the union of
    its tubes: each bone's cylinder from its first ring to its last (at 0.5 / rings and
    1 - 0.5 / rings of the segment) with the bone's radius. Independent of the voxelizer."""
    unit = 1.0 / built.rig.meters_per_unit
    joints = {name: np.array(p) * unit for name, _, p in synthetic._JOINTS}
    tubes = []
    for bone, (end, radius, rings) in synthetic._SEGMENTS.items():
        a, b = joints[bone], joints[end]
        tubes.append((a + (b - a) * 0.5 / rings, a + (b - a) * (1 - 0.5 / rings), radius * unit))
    lo = np.min([np.minimum(a, b) - r for a, b, r in tubes], axis=0)
    hi = np.max([np.maximum(a, b) + r for a, b, r in tubes], axis=0)
    pts = np.random.default_rng(11).uniform(lo, hi, size=(samples, 3))
    inside = np.zeros(samples, dtype=bool)
    for a, b, r in tubes:
        axis = b - a
        t = (pts - a) @ axis / (axis @ axis)
        radial = np.linalg.norm(pts - a - t[:, None] * axis, axis=1)
        inside |= (t >= 0) & (t <= 1) & (radial <= r)
    return float(np.prod(hi - lo) * inside.mean())


def mixamo_fits(rig: Rig):
    parts, _ = resolve(load_profile("mixamo"), rig.skeleton)
    fits, _ = fit_rig(rig, parts)
    return fits


def test_mass_is_the_mesh_volume_shared_by_the_capsules() -> None:
    built = make_humanoid(frames=0)
    fits = mixamo_fits(built.rig)
    plan = plan_ragdoll(built.rig.skeleton, fits, 1.0, "Y", rig=built.rig)
    truth = 1000 * synthetic_volume(built)
    assert plan.mass_rule == "mesh-voxel"  # open tubes: no exact volume
    assert float(plan.masses.sum()) == pytest.approx(truth, rel=0.10)
    assert plan.mesh_mass == pytest.approx(float(plan.masses.sum()))
    # The old rule (each capsule's own volume) double-counts the overlaps: far above.
    old = plan_ragdoll(built.rig.skeleton, fits, 1.0, "Y")
    assert old.mass_rule == "capsules" and old.mass_reason == "no mesh given"
    assert float(old.masses.sum()) > 1.5 * truth
    mass = {f.part: float(m) for f, m in zip(fits, plan.masses, strict=True)}
    assert mass["LeftHips"] > 3 * mass["LeftElbow"]  # thigh vs forearm
    # Mirror images weigh alike (the grid is centred on the mesh's box, so it is mirrored too).
    for left in ("LeftShoulder", "LeftArm", "LeftElbow", "LeftHand", "LeftHips", "LeftKnee",
                 "LeftFoot"):
        assert mass[left] == pytest.approx(mass[left.replace("Left", "Right")], rel=0.01)
    # A limb's own tube is what its capsule carries (the tube's mass, within 25 %).
    joints = {n: p for n, _, p in synthetic._JOINTS}
    for part, bone in (("LeftHips", "LeftUpLeg"), ("LeftKnee", "LeftLeg"),
                       ("LeftElbow", "LeftForeArm")):
        end, radius, rings = synthetic._SEGMENTS[bone]
        length = float(np.linalg.norm(np.subtract(joints[end], joints[bone])))
        tube = 1000 * math.pi * radius ** 2 * length * (1 - 1 / rings)
        assert mass[part] == pytest.approx(tube, rel=0.25), part
    # Same answer in centimetres: masses in kg do not depend on the stage unit.
    cm = make_humanoid(frames=0, meters_per_unit=0.01).rig
    plan_cm = plan_ragdoll(cm.skeleton, mixamo_fits(cm), 0.01, "Y", rig=cm)
    assert plan_cm.masses == pytest.approx(plan.masses, rel=0.03)


def closed_tube_rig(sides: int = 24, radius: float = 0.1) -> Rig:
    """Two bones along +Y (0 -> 0.5 -> 1 m) in one closed, capped tube of ``radius``."""
    names, parents = ["Root", "Mid", "Tip"], [-1, 0, 1]
    bind = np.tile(np.eye(4), (3, 1, 1))
    bind[:, 1, 3] = [0.0, 0.5, 1.0]
    rest = bind.copy()
    rest[1:, 1, 3] = 0.5
    skeleton, _, _ = build_skeleton(names, parents, rest, bind)
    theta = 2 * np.pi * np.arange(sides) / sides
    rings = np.linspace(0.0, 1.0, 11)
    ring_pts = np.stack([np.stack([radius * np.cos(theta), np.full(sides, y),
                                   radius * np.sin(theta)], axis=1) for y in rings])
    points = np.concatenate([ring_pts.reshape(-1, 3), [[0, 0, 0], [0, 1, 0]]])
    bottom, top = len(points) - 2, len(points) - 1
    faces, counts = [], []
    ring = np.arange(sides)
    for k in range(len(rings) - 1):
        a, b = k * sides + ring, k * sides + (ring + 1) % sides
        faces += list(np.stack([a, a + sides, b + sides, b], axis=1).reshape(-1))
        counts += [4] * sides
    last = (len(rings) - 1) * sides
    faces += list(np.stack([np.full(sides, bottom), ring, (ring + 1) % sides], axis=1).reshape(-1))
    faces += list(np.stack([np.full(sides, top), last + (ring + 1) % sides, last + ring],
                           axis=1).reshape(-1))
    counts += [3] * (2 * sides)
    joint = (points[:, 1] >= 0.5).astype(np.int32)
    mesh = Mesh("Tube", points, np.array(counts, dtype=np.int32), np.array(faces, dtype=np.int32),
                joint[:, None], np.ones((len(points), 1)))
    return Rig(skeleton, [mesh], source_path="<closed tube>")


def test_mass_of_a_closed_mesh_is_its_exact_volume() -> None:
    rig = closed_tube_rig()
    sides, r = 24, 0.1
    exact = 0.5 * sides * r * r * math.sin(2 * math.pi / sides) * 1.0  # prism, 1 m long
    starts = np.array([[0.0, 0.1, 0.0], [0.0, 0.6, 0.0]])
    ends = np.array([[0.0, 0.4, 0.0], [0.0, 0.9, 0.0]])
    shares = rig_mass_shares(rig, starts, ends, [0.1, 0.1], 1000.0)
    assert shares.rule == "mesh-exact" and not shares.raised
    assert float(shares.masses.sum()) == pytest.approx(1000 * exact, rel=1e-9)
    assert shares.masses[0] == pytest.approx(shares.masses[1], rel=0.02)  # the two halves
    # The same capsules, one overlapping the other by half: the shared half is split.
    wide = rig_mass_shares(rig, starts, np.array([[0.0, 0.9, 0.0], [0.0, 0.9, 0.0]]),
                           [0.1, 0.1], 1000.0)
    assert float(wide.masses.sum()) == pytest.approx(1000 * exact, rel=1e-9)
    assert wide.masses[0] > 2 * wide.masses[1]


def test_mass_falls_back_to_capsules_without_a_solid() -> None:
    starts, ends = np.array([[0.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]])
    own = 1000 * capsule_volume(np.array([0.1]), np.array([1.0]))
    none = distribute_mass(np.zeros((0, 3, 3)), starts, ends, np.array([0.1]), 1000.0)
    assert none.rule == "capsules" and none.reason == "no mesh triangles"
    assert none.masses == pytest.approx(own)
    # A flat sheet (a grid of triangles in the plane z = 0) encloses nothing.
    u, v = np.meshgrid(np.linspace(-0.5, 0.5, 21), np.linspace(-0.2, 1.2, 29), indexing="ij")
    grid = np.stack([u, v, 0 * u], axis=-1)
    quads = np.stack([grid[:-1, :-1], grid[1:, :-1], grid[1:, 1:], grid[:-1, 1:]], axis=2)
    tris = np.concatenate([quads[:, :, [0, 1, 2]], quads[:, :, [0, 2, 3]]]).reshape(-1, 3, 3)
    sheet = distribute_mass(tris, starts, ends, np.array([0.1]), 1000.0)
    assert sheet.rule == "capsules" and "encloses no volume" in sheet.reason
    assert sheet.masses == pytest.approx(own)


def test_a_capsule_far_from_the_flesh_keeps_a_floor_mass() -> None:
    rig = closed_tube_rig()
    starts = np.array([[0.0, 0.1, 0.0], [3.0, 0.5, 0.0]])
    ends = np.array([[0.0, 0.9, 0.0], [3.0, 0.6, 0.0]])
    shares = rig_mass_shares(rig, starts, ends, [0.1, 0.05], 1000.0)
    assert shares.raised == [1]
    own = 1000 * capsule_volume(np.array([0.05]), np.array([0.1]))[0]
    assert shares.masses[1] == pytest.approx(0.05 * own)


# --------------------------------------------------------------------------------------------
# Hinges: one-sided, flexing the right way, whichever way the character faces
# --------------------------------------------------------------------------------------------


def turned(rig: Rig, rotation: np.ndarray, up_axis: str) -> Rig:
    """The rig rotated rigidly by ``rotation`` (3, 3) at bind and rest, with ``up_axis``."""
    m = np.eye(4)
    m[:3, :3] = rotation
    sk = rig.skeleton
    rest = sk.rest_local.copy()
    roots = np.asarray(sk.parents) < 0
    rest[roots] = m @ rest[roots]
    skeleton = Skeleton(sk.names, sk.paths, sk.parents, m @ sk.bind_world, rest)
    meshes = [dataclasses.replace(mesh, geom_bind=m @ mesh.geom_bind) for mesh in rig.meshes]
    return dataclasses.replace(rig, skeleton=skeleton, meshes=meshes, animations=[],
                               up_axis=up_axis)


def _about(axis: np.ndarray, degrees: float) -> np.ndarray:
    """Rotation matrix about a unit axis (Rodrigues)."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = math.radians(degrees)
    return np.eye(3) + math.sin(a) * k + (1 - math.cos(a)) * k @ k


# (name, rotation of the Y-up, +Z-facing synthetic humanoid, up axis, its forward afterwards)
FACINGS = [
    ("Y-up, faces +Z", np.eye(3), "Y", (0, 0, 1)),
    ("Y-up, faces -Z", _about(np.array([0.0, 1, 0]), 180), "Y", (0, 0, -1)),
    ("Y-up, faces +X", _about(np.array([0.0, 1, 0]), 90), "Y", (1, 0, 0)),
    ("Z-up, faces -Y", _about(np.array([1.0, 0, 0]), 90), "Z", (0, -1, 0)),
    ("Z-up, faces +Y", _about(np.array([0.0, 0, 1]), 180) @ _about(np.array([1.0, 0, 0]), 90),
     "Z", (0, 1, 0)),
]


@pytest.fixture(scope="module", params=FACINGS, ids=[f[0] for f in FACINGS])
def facing_ragdoll(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory):
    _name, rotation, up_axis, forward = request.param
    rig = turned(make_humanoid(frames=0).rig, rotation, up_axis)
    folder = tmp_path_factory.mktemp("facing")
    write_rig(rig, folder / "turned.usda")
    result = fit_asset(FitRequest(input_path=folder / "turned.usda", output_dir=folder / "out",
                                  profile="auto", physics="ragdoll", previews=False,
                                  find_overrides=False))
    assert result.ok, [i.line() for i in result.issues]
    stage = Usd.Stage.Open(str(result.output_dir / "turned.usda"))
    assert str(UsdGeom.GetStageUpAxis(stage)) == up_axis
    return result, stage, np.array(forward, dtype=np.float64)


def _rotation(q) -> np.ndarray:  # type: ignore[no-untyped-def]
    return np.array(Gf.Matrix3d(Gf.Rotation(q))).T  # Gf is row-vector


def _hinges(stage: Usd.Stage) -> dict[str, dict[str, Any]]:
    """Every revolute joint as usd-core's UsdPhysics parser reads it, in world space: the
    hinge axis, the anchor, the child's far cap centre and the parent's far cap centre."""
    parsed = PARSE(stage, ["/"])
    out: dict[str, dict[str, Any]] = {}
    for path, d in zip(*parsed[UsdPhysics.ObjectType.RevoluteJoint], strict=True):
        assert d.axis == UsdPhysics.Axis.X and d.limit.enabled
        w0, w1 = world(stage, d.body0), world(stage, d.body1)
        axis = w0[:3, :3] @ _rotation(d.localPose0Orientation) @ np.array([1.0, 0, 0])
        anchor = (w0 @ np.array([*d.localPose0Position, 1.0]))[:3]

        def far_cap(w: np.ndarray, body, anchor: np.ndarray = anchor  # type: ignore[no-untyped-def]
                    ) -> np.ndarray:
            h = UsdGeom.Capsule(stage.GetPrimAtPath(body)).GetHeightAttr().Get()
            caps = [(w @ np.array([0, 0, s * h / 2, 1.0]))[:3] for s in (-1, 1)]
            return max(caps, key=lambda c: float(np.linalg.norm(c - anchor)))

        part = stage.GetPrimAtPath(d.body1).GetAttribute("capfit:part").Get()
        out[part] = {"axis": axis, "anchor": anchor, "lower": d.limit.lower,
                     "upper": d.limit.upper, "far": far_cap(w1, d.body1),
                     "parent_far": far_cap(w0, d.body0),
                     "rule": stage.GetPrimAtPath(path).GetAttribute("capfit:hingeRule").Get()}
    return out


def test_hinges_flex_the_right_way_whichever_way_the_rig_faces(facing_ragdoll) -> None:
    """Pose each knee and elbow at its limits (turning the child about the authored axis by
    the authored angle): a knee at its upper limit brings the ankle behind the knee and
    toward the hip, an elbow brings the wrist in front; at the lower limit at most a few
    degrees of hyperextension."""
    result, stage, forward = facing_ragdoll
    hinges = _hinges(stage)
    assert sorted(hinges) == ["LeftElbow", "LeftKnee", "RightElbow", "RightKnee"]
    scope = stage.GetDefaultPrim().GetPath().AppendChild("Ragdoll")
    found = np.array(stage.GetPrimAtPath(scope).GetAttribute("capfit:forward").Get())
    assert found == pytest.approx(forward, abs=1e-6)
    assert "USD_RAGDOLL_HINGE_GUESSED" not in [i.code for i in result.issues]
    for part, h in hinges.items():
        assert h["rule"] == "forward"  # straight at bind
        assert -10.0 <= h["lower"] <= 0.0 and h["upper"] == pytest.approx(140.0)
        anchor, far = h["anchor"], h["far"]
        length = float(np.linalg.norm(far - anchor))
        sign = -1.0 if "Knee" in part else 1.0  # knees flex backward, elbows forward

        def posed(angle: float) -> np.ndarray:
            return anchor + _about(h["axis"], angle) @ (far - anchor)  # noqa: B023

        assert sign * float((posed(h["upper"]) - anchor) @ forward) > 0.6 * length, part
        assert sign * float((posed(90.0) - anchor) @ forward) > 0.99 * length, part
        assert sign * float((posed(h["lower"]) - anchor) @ forward) > -0.1 * length, part
        if "Knee" in part:  # the heel toward the buttock
            hip = h["parent_far"]
            assert np.linalg.norm(posed(h["upper"]) - hip) < 0.5 * np.linalg.norm(far - hip)


def test_a_hinge_bent_at_bind_flexes_the_way_it_is_bent() -> None:
    """Knees bent forward at bind (the knee joint 8 cm in front of the hip-ankle line): the
    bend at bind is flexion already, the range counts from straight."""
    rig = make_humanoid(frames=0).rig
    bind = rig.skeleton.bind_world.copy()
    for knee in ("mixamorig:LeftLeg", "mixamorig:RightLeg"):
        bind[rig.skeleton.index(knee), 2, 3] += 0.08
    rig = dataclasses.replace(rig, skeleton=dataclasses.replace(rig.skeleton, bind_world=bind))
    fits = mixamo_fits(rig)
    plan = plan_ragdoll(rig.skeleton, fits, 1.0, "Y", rig=rig)
    for joint in plan.joints:
        part = fits[joint.child].part
        if "Knee" not in part:
            continue
        parent_axis = np.subtract(*capsule_segment(fits[joint.parent])[::-1])
        child_axis = np.subtract(*capsule_segment(fits[joint.child])[::-1])
        bend = math.degrees(math.acos(abs(parent_axis @ child_axis)
                                      / np.linalg.norm(parent_axis) / np.linalg.norm(child_axis)))
        assert joint.hinge_rule == "bind-bend" and bend > 15
        assert joint.lower == pytest.approx(-bend - 5) and joint.upper == pytest.approx(140 - bend)
        ankle = rig.skeleton.bind_world[fits[joint.child].tail, :3, 3]
        shin = ankle - joint.anchor
        flexed = _about(joint.frame[:, 0], 30.0) @ shin
        assert flexed[2] < shin[2] - 0.1 * np.linalg.norm(shin)  # further back (-Z)


def test_auto_bones_legs_on_ball_joints_still_show_the_feet() -> None:
    """auto-bones names the shin part after its bone (LeftLeg: a ball joint, no hinge); the
    forearm hinges still learn the front from the feet, and flex toward it."""
    rig = make_humanoid(frames=0).rig
    fits, _ = fit_rig(rig, auto_parts_for_rig(rig).parts)
    plan = plan_ragdoll(rig.skeleton, fits, 1.0, "Y", rig=rig)
    assert plan.forward_source == "feet" and plan.forward == pytest.approx([0, 0, 1])
    hinges = [j for j in plan.joints if j.kind == "revolute"]
    assert hinges and all(j.limb == "arm" and j.hinge_rule == "forward" for j in hinges)
    for joint in hinges:
        start, end = capsule_segment(fits[joint.child])
        far = max((start, end), key=lambda c: float(np.linalg.norm(c - joint.anchor)))
        lever = far - joint.anchor
        assert (_about(joint.frame[:, 0], 90.0) @ lever)[2] > 0.9 * np.linalg.norm(lever)


def test_no_forward_evidence_keeps_both_ways_and_says_so() -> None:
    from worker.usd.ragdoll import _Hinge

    rig = make_humanoid(frames=0).rig
    straight = _Hinge(0, 1, "leg", np.zeros(3), -1, np.array([0.0, -1, 0]), np.array([0.0, -1, 0]))
    forward, source = forward_side(rig.skeleton, [straight], np.array([1.0, 0, 0]),
                                   np.array([0.0, 1, 0]))
    assert forward is None and source == ""
    # The toe joints alone (no mesh given) show the synthetic humanoid's +Z.
    fits = mixamo_fits(rig)
    plan = plan_ragdoll(rig.skeleton, fits, 1.0, "Y")
    assert plan.forward_source == "toe joints"
    assert plan.forward == pytest.approx([0, 0, 1])


def test_hinge_limb_by_bone_names_then_part_then_height() -> None:
    from worker.usd.ragdoll import hinge_limb

    assert hinge_limb(["mixamorig:LeftLeg mixamorig:LeftFoot", "LeftKnee"], 0.5, 1.0) == "leg"
    assert hinge_limb(["mixamorig:LeftForeArm mixamorig:LeftHand", "LeftElbow"], 1.4, 1.0) == "arm"
    # A quadruped's front leg is a forelimb: an arm, whose elbow flexes forward.
    assert hinge_limb(["b_LeftForeArm_010 b_LeftHand_011", "FrontLeftLowerLeg"], 0.3, 1.0) == "arm"
    assert hinge_limb(["FrontLowLeg.L FrontLowLeg.L_end", "FrontLeftLowerLeg"], 0.3, 1.0) == "arm"
    assert hinge_limb(["BackLowLeg.L BackLowLeg.L_end", "HindLeftLowerLeg"], 0.3, 1.0) == "leg"
    # Names that say nothing: the lower half of the skeleton holds legs.
    assert hinge_limb(["joint_3 joint_4", "Part3"], 0.3, 1.0) == "leg"
    assert hinge_limb(["joint_3 joint_4", "Part3"], 1.3, 1.0) == "arm"


def _toes_forward(rig: Rig) -> np.ndarray:
    """The rig's forward side as its named toe joints show it (toe minus its parent foot,
    across the up axis): the reference for the shared rigs, read from the names alone."""
    sk = rig.skeleton
    up = np.eye(3)["XYZ".index(rig.up_axis)]
    pos = sk.bind_world[:, :3, 3]
    offsets = [pos[j] - pos[sk.parents[j]] for j, n in enumerate(sk.names)
               if ("toe" in n.lower() or "ball" in n.lower()) and "end" not in n.lower()
               and sk.parents[j] >= 0]
    assert offsets, "no toe joints"
    mean = np.mean(offsets, axis=0)
    mean -= (mean @ up) * up
    return mean / np.linalg.norm(mean)


@pytest.mark.shared
@pytest.mark.parametrize("name", ["mixamo_ybot.fbx", "mixamo_Michelle.glb", "AnimLabSimpleMale.fbx",
                                  "mannequiny.glb", "quaternius_AnimatedHuman.fbx"])
def test_shared_humanoids_flex_knees_back_and_elbows_forward(name: str) -> None:
    """The knees of every shared humanoid flex toward the back, the elbows toward the front,
    of the side its toes point to (quaternius_AnimatedHuman faces +X, the others +Z)."""
    from worker.profiles.matching import choose_profile

    rig = load_normalized(shared_rig(name))
    parts, _ = resolve(choose_profile(rig.skeleton)[0], rig.skeleton)
    fits, _ = fit_rig(rig, parts)
    plan = plan_ragdoll(rig.skeleton, fits, rig.meters_per_unit, rig.up_axis, rig=rig)
    toes = _toes_forward(rig)
    assert plan.forward is not None and float(plan.forward @ toes) > 0.9
    limbs = []
    for joint in plan.joints:
        if joint.kind != "revolute":
            continue
        start, end = capsule_segment(fits[joint.child])
        far = max((start, end), key=lambda c: float(np.linalg.norm(c - joint.anchor)))
        lever = far - joint.anchor
        moved = _about(joint.frame[:, 0], 30.0) @ lever - lever
        along = float(moved @ toes) / float(np.linalg.norm(moved))
        assert (along < -0.5) if joint.limb == "leg" else (along > 0.5), (fits[joint.child].part,
                                                                          along)
        # 5 deg past straight to 140 deg of flexion, counted from the bind pose.
        assert -40.0 <= joint.lower <= 0.0 and joint.upper - joint.lower == pytest.approx(145.0)
        limbs.append(joint.limb)
    assert sorted(limbs) == ["arm", "arm", "leg", "leg"]


@pytest.mark.shared
def test_stegosaurus_faces_its_head_and_its_legs_flex_like_an_animal_s() -> None:
    """Its feet are root bones hanging from the lower legs: they still show the forward side
    (+Z, where its head is); the front legs (forelimbs) flex forward, the hind legs back."""
    rig = load_normalized(shared_rig("quaternius_Stegosaurus.fbx"))
    fits, _ = fit_rig(rig, auto_parts_for_rig(rig).parts)
    plan = plan_ragdoll(rig.skeleton, fits, rig.meters_per_unit, rig.up_axis, rig=rig)
    head = rig.skeleton.bind_world[rig.skeleton.index("Head"), :3, 3]
    hips = rig.skeleton.bind_world[rig.skeleton.index("Hips"), :3, 3]
    assert plan.forward_source == "feet"
    assert plan.forward == pytest.approx([0, 0, 1]) and (head - hips)[2] > 0
    for joint in plan.joints:
        if joint.kind != "revolute":
            continue
        part = fits[joint.child].part
        start, end = capsule_segment(fits[joint.child])
        far = max((start, end), key=lambda c: float(np.linalg.norm(c - joint.anchor)))
        moved = _about(joint.frame[:, 0], 30.0) @ (far - joint.anchor) - (far - joint.anchor)
        front = rig.skeleton.names[fits[joint.child].head].startswith("Front")
        assert joint.limb == ("arm" if front else "leg"), part
        assert (moved[2] > 0) == front, part


PHYSICS_PYTHON = ROOT / ".venv-physics" / "bin" / "python"


@pytest.mark.slow
@pytest.mark.skipif(not PHYSICS_PYTHON.exists(),
                    reason="no physics venv: run `python bench/ragdoll_engine_check.py --setup` "
                           "(Newton + MuJoCo in .venv-physics; it pins usd-core < 26.9)")
def test_engine_drop(ragdoll) -> None:
    """A real engine (Newton's UsdPhysics importer, MuJoCo solver) drops the ragdoll."""
    result, _stage = ragdoll
    if result.report.profile.name == "auto-bones":
        pytest.skip("one engine run is enough for the suite (bench/ragdoll_engine_check.py "
                    "runs both profiles on every rig)")
    root = result.output_dir / "synth.usda"
    done = subprocess.run([str(PHYSICS_PYTHON), str(ROOT / "bench" / "ragdoll_engine_check.py"),
                           "--simulate", str(root), "--height", "1.8", "--seconds", "8"],
                          capture_output=True,
                          text=True, timeout=900, cwd=result.output_dir)
    assert done.returncode == 0, done.stderr[-2000:]
    found = json.loads([line for line in done.stdout.splitlines() if line.startswith("{")][-1])
    assert found["bodies"] == len(result.fits)
    assert found["max_speed"] <= found["max_speed_bound"]
    assert found["final_speed"] <= found["rest_speed_bound"]
    assert abs(found["rest_lowest_rel"]) <= 0.02
    assert found["max_joint_gap_rel"] <= 0.01
    assert found["passed"], found


@pytest.mark.slow
@pytest.mark.skipif(not PHYSICS_PYTHON.exists(),
                    reason="no physics venv: run `python bench/ragdoll_engine_check.py --setup`")
def test_engine_hinges_flex_one_way(ragdoll) -> None:
    """In the engine, each knee and elbow pinned by its parent swings 90 deg into flexion
    under gravity and stops at 5 deg of hyperextension the other way."""
    result, _stage = ragdoll
    if result.report.profile.name == "auto-bones":
        pytest.skip("one engine run is enough for the suite")
    done = subprocess.run([str(PHYSICS_PYTHON), str(ROOT / "bench" / "ragdoll_engine_check.py"),
                           "--simulate", str(result.output_dir / "synth.usda"), "--height", "1.8",
                           "--hinges"], capture_output=True, text=True, timeout=900,
                          cwd=result.output_dir)
    assert done.returncode == 0, done.stderr[-2000:]
    found = json.loads([line for line in done.stdout.splitlines() if line.startswith("{")][-1])
    rows = {row["joint"]: row for row in found["hinges"]}
    assert sorted(rows) == ["LeftElbow", "LeftKnee", "RightElbow", "RightKnee"]
    for name, row in rows.items():
        assert row["flex_deg"] == pytest.approx(90.0, abs=2.0), name
        assert row["extend_deg"] == pytest.approx(row["lower"], abs=2.0) and row["lower"] >= -10
        assert (row["flexes_toward_forward"] < 0) == ("Knee" in name)
    assert found["passed"]


def test_engine_check_script_compiles() -> None:
    subprocess.run([sys.executable, "-m", "py_compile",
                    str(ROOT / "bench" / "ragdoll_engine_check.py")], check=True)


def test_split_flat_part_is_one_rigid_piece() -> None:
    """The capsules a flat part is split into (a bird's wing) are welded to each other with
    fixed joints, not hung on ball joints from one another; what hangs below the wing still
    hangs from its first piece."""
    from creatures import make_bird

    from worker.core.autobones import auto_parts_for_rig
    from worker.core.fitting import FitOptions, fit_rig
    from worker.core.shaping import shape_rig_fits
    from worker.usd.ragdoll import plan_ragdoll

    rig = make_bird().rig
    fits, _ = fit_rig(rig, auto_parts_for_rig(rig).parts, FitOptions(keep_members=True))
    shaped, _ = shape_rig_fits(rig, fits, FitOptions(keep_members=True))
    groups: dict[str, list[int]] = {}
    for i, f in enumerate(shaped):
        if f.spec.split_of:
            groups.setdefault(f.spec.split_of, []).append(i)
    assert groups, "the bird's wings are expected to be split"
    plan = plan_ragdoll(rig.skeleton, shaped, rig=rig)
    joint_of = {j.child: j for j in plan.joints}
    for part, pieces in groups.items():
        first = next((i for i, f in enumerate(shaped) if f.part == part), pieces[0])
        members = set(pieces) | {first}
        for i in members - {first}:
            assert joint_of[i].kind == "fixed", (shaped[i].part, joint_of[i].kind)
            assert joint_of[i].parent in members
        # The first piece joins the rest of the body as the whole part would.
        if first in joint_of:
            assert joint_of[first].kind != "fixed"
            assert joint_of[first].parent not in members
