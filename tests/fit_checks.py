"""Checks of fitted asset folders, read back with usd-core (shared by several test modules)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from pxr import Usd, UsdGeom, UsdPhysics, UsdSkel

from worker.core.rig import Rig
from worker.usd.skel import CLIP_VARIANT_SET, clip_time_codes, gf_to_matrix, time_codes_per_second
from worker.usd.validate import validate_stage


def open_asset(folder: Path) -> tuple[Usd.Stage, dict]:
    report = json.loads((folder / "report.json").read_text())
    stage = Usd.Stage.Open(report["outputs"]["root_layer"])
    assert stage, "root layer does not open"
    return stage, report


def validation_errors(stage: Usd.Stage) -> list[str]:
    return [f"{f.validator}: {f.message} {f.sites}" for f in validate_stage(stage)
            if f.severity == "error"]


def physics_capsules(stage: Usd.Stage) -> dict[str, tuple[float, float]]:
    """prim path -> (radius, half height) as UsdPhysics' own parser reports them."""
    parse = getattr(UsdPhysics, "UsdPhysicsLoadStageFromPrimRange", None)
    if parse is None:  # older name
        parse = UsdPhysics.LoadUsdPhysicsFromRange
    result = parse(stage, ["/"])
    out: dict[str, tuple[float, float]] = {}
    for kind, (paths, descs) in result.items():
        if str(kind).endswith("CapsuleShape"):
            for path, desc in zip(paths, descs, strict=True):
                out[str(path)] = (float(desc.radius), float(desc.halfHeight))
    return out


def check_colliders_match_report(stage: Usd.Stage, report: dict) -> None:
    shapes = physics_capsules(stage)
    assert len(shapes) == len(report["colliders"]), (sorted(shapes), len(report["colliders"]))
    for collider in report["colliders"]:
        radius, half_height = shapes[collider["prim_path"]]
        assert abs(radius - collider["radius"]) <= 1e-6 * max(collider["radius"], 1e-9) + 1e-7
        assert abs(half_height - collider["height"] / 2) <= 1e-6 * max(collider["height"], 1e-9) + 1e-7
        capsule = UsdGeom.Capsule(stage.GetPrimAtPath(collider["prim_path"]))
        assert capsule.GetPurposeAttr().Get() == "guide"
        assert capsule.GetPrim().HasAPI(UsdPhysics.CollisionAPI)


def max_collider_follow_error(stage: Usd.Stage, rig: Rig, samples: int = 4) -> float:
    """Largest relative difference between UsdSkel's rigid skinning of each capsule and
    ``joint_world(t) @ inverse(bind) @ geomBind``, over sampled frames of every clip."""
    root = UsdSkel.Root(stage.GetDefaultPrim())
    vset = stage.GetDefaultPrim().GetVariantSets().GetVariantSet(CLIP_VARIANT_SET)
    anim_scope = stage.GetDefaultPrim().GetChild("Animations")
    variants = [p.GetName() for p in anim_scope.GetChildren()] if rig.animations else []
    tcps = time_codes_per_second(rig)
    worst = 0.0
    scale = max(rig.height(), 1e-9)
    for index, anim in enumerate(rig.animations):
        vset.SetVariantSelection(variants[index])
        cache = UsdSkel.Cache()
        cache.Populate(root, Usd.PrimDefaultPredicate)
        binding = cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate)[0]
        skel_query = cache.GetSkelQuery(binding.GetSkeleton())
        bind = [gf_to_matrix(m) for m in skel_query.GetSkeleton().GetBindTransformsAttr().Get()]
        frames = sorted({round(float(x)) for x in np.linspace(0, anim.frame_count - 1, samples)})
        times = clip_time_codes(anim, tcps)
        for frame in frames:
            time = Usd.TimeCode(float(times[frame]))
            skinning = skel_query.ComputeSkinningTransforms(time)
            joint_world = [gf_to_matrix(m) for m in skel_query.ComputeJointSkelTransforms(time)]
            for query in binding.GetSkinningTargets():
                prim = query.GetPrim()
                if not prim.IsA(UsdGeom.Capsule):
                    continue
                assert query.IsRigidlyDeformed()
                got = gf_to_matrix(query.ComputeSkinnedTransform(skinning, time))
                joint = int(query.GetJointIndicesPrimvar().Get()[0])
                geom_bind = gf_to_matrix(query.GetGeomBindTransform())
                expected = joint_world[joint] @ np.linalg.inv(bind[joint]) @ geom_bind
                err = np.abs(got - expected)
                err[:3, 3] /= scale  # translations relative to the rig size
                worst = max(worst, float(err.max()))
    if variants:
        vset.SetVariantSelection(variants[0])
    return worst


def max_baked_error(folder: Path, report: dict, rig: Rig) -> float:
    """Baked default-clip transforms (what physics engines read) vs UsdSkel's skinning."""
    stage = Usd.Stage.Open(report["outputs"]["root_layer"])
    root = UsdSkel.Root(stage.GetDefaultPrim())
    cache = UsdSkel.Cache()
    cache.Populate(root, Usd.PrimDefaultPredicate)
    binding = cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate)[0]
    skel_query = cache.GetSkelQuery(binding.GetSkeleton())
    anim = rig.animations[0]
    times = clip_time_codes(anim, time_codes_per_second(rig))
    worst = 0.0
    scale = max(rig.height(), 1e-9)
    for frame in (0, anim.frame_count // 2, anim.frame_count - 1):
        time = Usd.TimeCode(float(times[frame]))
        skinning = skel_query.ComputeSkinningTransforms(time)
        for query in binding.GetSkinningTargets():
            prim = query.GetPrim()
            if not prim.IsA(UsdGeom.Capsule):
                continue
            skinned = gf_to_matrix(query.ComputeSkinnedTransform(skinning, time))
            baked = gf_to_matrix(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time))
            err = np.abs(skinned - baked)
            err[:3, 3] /= scale
            worst = max(worst, float(err.max()))
    return worst
