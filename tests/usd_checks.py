"""Checks of written stages, read back with usd-core (shared by several test modules)."""

from __future__ import annotations

import numpy as np
from pxr import Usd, UsdSkel

from worker.core.rig import Animation, Rig
from worker.core.skinning import skin_points
from worker.usd.skel import CLIP_VARIANT_SET, clip_time_codes, gf_to_matrix, time_codes_per_second


def skel_binding(stage: Usd.Stage) -> tuple[UsdSkel.SkeletonQuery, UsdSkel.Binding]:
    root = UsdSkel.Root(stage.GetDefaultPrim())
    assert root, "default prim is not a SkelRoot"
    cache = UsdSkel.Cache()
    cache.Populate(root, Usd.PrimDefaultPredicate)
    bindings = cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate)
    assert len(bindings) == 1
    binding = bindings[0]
    return cache.GetSkelQuery(binding.GetSkeleton()), binding


def sample_frames(count: int, samples: int = 4) -> list[int]:
    return sorted({round(float(x)) for x in np.linspace(0, count - 1, samples)}) if count else []


def max_skinning_error(rig: Rig, stage: Usd.Stage, samples: int = 4) -> float:
    """Largest |UsdSkel-skinned point - capfit LBS point| over sampled frames of every clip.

    Each clip is selected through the SkelRoot's clip variant set, so this also checks that
    every variant binds its own animation.
    """
    worst = 0.0
    tcps = time_codes_per_second(rig)
    clips: list[Animation | None] = [*rig.animations] or [None]
    vset = stage.GetDefaultPrim().GetVariantSets().GetVariantSet(CLIP_VARIANT_SET)
    # Variants are named after the clips' SkelAnimation prims, authored in clip order.
    anim_scope = stage.GetDefaultPrim().GetChild("Animations")
    variants = [p.GetName() for p in anim_scope.GetChildren()] if rig.animations else []
    assert len(variants) == len(rig.animations)
    for clip_index, anim in enumerate(clips):
        if anim is not None:
            vset.SetVariantSelection(variants[clip_index])
        skel_query, binding = skel_binding(stage)
        targets = binding.GetSkinningTargets()
        assert len(targets) == len(rig.meshes)
        frames = sample_frames(anim.frame_count) if anim is not None else [0]
        times = clip_time_codes(anim, tcps) if anim is not None else [Usd.TimeCode.Default()]
        # With no animation UsdSkel poses the skeleton at its rest transforms.
        world = (anim.world_matrices(rig.skeleton.parents, frames) if anim is not None
                 else rig.skeleton.rest_world()[None])
        for k, frame in enumerate(frames):
            time = Usd.TimeCode(float(times[frame])) if anim is not None else times[0]
            xforms = skel_query.ComputeSkinningTransforms(time)
            for mesh, query in zip(rig.meshes, targets, strict=True):
                points = query.GetPrim().GetAttribute("points").Get(time)
                assert query.ComputeSkinnedPoints(xforms, points, time)
                got = np.array(points, dtype=np.float64)
                expected = skin_points(mesh, rig.skeleton, world[k])
                worst = max(worst, float(np.abs(got - expected).max()))
    if rig.animations:
        vset.SetVariantSelection(variants[0])
    return worst


def max_bind_joint_error(rig: Rig, stage: Usd.Stage) -> float:
    skel_query, _ = skel_binding(stage)
    bind = np.array([gf_to_matrix(m) for m in skel_query.GetSkeleton().GetBindTransformsAttr().Get()])
    order = skel_query.GetJointOrder()
    assert list(order) == rig.skeleton.paths
    return float(np.abs(bind - rig.skeleton.bind_world).max())
