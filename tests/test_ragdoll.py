"""--physics ragdoll: the ragdoll layer read back with usd-core's UsdPhysics parser and
UsdValidation; joint frames, masses, filtering; the optional engine drop test."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT, shared_rig
from pxr import Gf, Usd, UsdGeom, UsdPhysics, UsdSkel

from worker.core.autobones import auto_parts_for_rig
from worker.core.fitting import fit_rig
from worker.core.synthetic import make_humanoid
from worker.pipeline import FitRequest, fit_asset, load_normalized
from worker.usd.ragdoll import capsule_mass, plan_ragdoll, segment_distance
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
                if segment_distance(*pa, *pb) < fa.radius + fb.radius:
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
        mass = UsdPhysics.MassAPI(prim).GetMassAttr().Get()
        assert mass == pytest.approx(1000 * (math.pi * r * r * h + 4 / 3 * math.pi * r ** 3),
                                     rel=1e-6)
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
    assert segment_distance(a, b, np.array([0.5, 1, 0]), np.array([0.5, 2, 0])) == pytest.approx(1)
    assert segment_distance(a, b, np.array([2.0, 0, 1]), np.array([3.0, 0, 1])) == \
        pytest.approx(math.sqrt(2))
    assert segment_distance(a, a, b, b) == pytest.approx(1)
    assert segment_distance(a, b, np.array([0.0, 1, 0]), np.array([1.0, 1, 0])) == pytest.approx(1)


def test_hinges_and_profile_limits() -> None:
    rig = make_humanoid().rig
    from worker.profiles import load_profile, resolve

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


def test_engine_check_script_compiles() -> None:
    subprocess.run([sys.executable, "-m", "py_compile",
                    str(ROOT / "bench" / "ragdoll_engine_check.py")], check=True)
