"""Author fitted capsules as UsdPhysics colliders bound rigidly to skeleton joints.

Each collider is a plain ``UsdGeom.Capsule`` (physics importers we tried drop or reject
``Capsule_1``) under ``<SkelRoot>/Colliders``:

- ``radius``, ``height`` (the shaft, caps excluded), ``axis = "Z"``, ``purpose = guide``,
  an authored ``xformOp:transform`` placing it at bind pose (what non-UsdSkel consumers see);
- ``UsdPhysics.CollisionAPI``; by default a kinematic ``RigidBodyAPI`` (animated hit boxes);
- ``UsdSkelBindingAPI`` with constant ``jointIndices = [head]``, ``jointWeights = [1]`` and
  ``geomBindTransform`` = the bind placement, so UsdSkel moves it rigidly with the joint;
- time samples of that ``xformOp:transform`` over the default clip
  (:func:`author_baked_transforms`, written by :func:`worker.usd.asset.write_asset`; one
  sample when the capsule holds still over the whole clip);
- ``capfit:*`` attributes recording the part, joints and fit parameters;
- ``FilteredPairsAPI`` between colliders whose parts share a joint (neighbours touch at rest).

Two kinds of readers, one place. Readers that ignore UsdSkel rigid bindings of gprims (Blender
5.0's USD import, physics engines driving kinematic bodies) read the authored transform only:
its time samples move the capsule over the default clip, and its default value (the bind
placement) is what a reader asking for the default time gets. UsdSkel-aware readers compute a
rigidly bound prim's transform as ``geomBindTransform`` x the joint's skinning transform, in
skeleton space, and *replace* the prim's own transform with it (``UsdSkel.BakeSkinning`` gives
the same result whatever the authored samples are; the tests check it): no double transform,
and both kinds of readers put the capsule at :func:`collider_world_transforms`. The samples
cover the default clip only; another clip's come from its ``--bake`` layer.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pxr import Gf, Sdf, Vt  # schema tokens as strings (see skel.set_layer_metadata)

from worker.core import transforms as tf
from worker.core.fitting import CapsuleFit
from worker.core.rig import Animation, Rig, Skeleton
from worker.usd import specs
from worker.usd.names import NameCache
from worker.usd.skel import RigPrims, clip_time_codes, matrix_to_gf

COLLIDERS_SCOPE = "Colliders"


@dataclass
class ColliderPrim:
    """One authored collider: the fit it shows and its prim's path."""

    fit: CapsuleFit
    path: Sdf.Path


def author_colliders(
    layer: Sdf.Layer,
    rig: Rig,
    prims: RigPrims,
    fits: Sequence[CapsuleFit],
    kinematic: bool = True,
) -> list[ColliderPrim]:
    """Author one capsule collider per fit into ``layer``, which holds ``<SkelRoot>`` as an
    ``over`` (defined by the rig layer underneath).

    Sdf specs, field for field what the schema API (``UsdGeom.Capsule.Define``,
    ``Create*Attr``, ``AddTransformOp``, the physics and skel APIs' ``Apply``) authors on a stage
    composing the rig below this layer (:mod:`worker.usd.specs`).
    """
    scope_path = prims.skel_root.AppendChild(COLLIDERS_SCOPE)
    names = NameCache()
    out: list[ColliderPrim] = []
    joint_names = rig.skeleton.names
    skeleton = [prims.skeleton]
    with Sdf.ChangeBlock():
        scope = specs.define(specs.over(layer, prims.skel_root), COLLIDERS_SCOPE, "Scope")
        for fit in fits:
            name = names.claim(fit.part, "Part")
            capsule = specs.define(scope, name, "Capsule")
            schemas = [_COLLISION_API] + ([_RIGID_BODY_API] if kinematic else []) + [_BINDING_API]
            specs.apply_schemas(capsule, *schemas)
            placement = matrix_to_gf(fit.bind_transform)
            attribute = specs.attribute
            attribute(capsule, "radius", _DOUBLE, float(fit.radius))
            attribute(capsule, "height", _DOUBLE, float(fit.spine_length))
            attribute(capsule, "axis", _TOKEN, "Z", specs.UNIFORM)
            attribute(capsule, "purpose", _TOKEN, "guide", specs.UNIFORM)
            attribute(capsule, "extent", _FLOAT3_ARRAY, _capsule_extent(fit))
            attribute(capsule, _TRANSFORM_OP, _MATRIX, placement)
            attribute(capsule, "xformOpOrder", _TOKEN_ARRAY, _OP_ORDER, specs.UNIFORM)
            if kinematic:
                attribute(capsule, "physics:kinematicEnabled", _BOOL, True)
            specs.relationship(capsule, "skel:skeleton", skeleton)
            for primvar, type_name, value in (
                    ("primvars:skel:jointIndices", _INT_ARRAY, Vt.IntArray([int(fit.head)])),
                    ("primvars:skel:jointWeights", _FLOAT_ARRAY, _UNIT_WEIGHT)):
                spec = attribute(capsule, primvar, type_name, value)
                spec.SetInfo("interpolation", "constant")
                spec.SetInfo("elementSize", 1)
            attribute(capsule, "primvars:skel:geomBindTransform", _MATRIX, placement)
            _record_fit(capsule, fit, joint_names)
            out.append(ColliderPrim(fit, scope_path.AppendChild(name)))
        _filter_neighbours(layer, out)
    return out


_COLLISION_API = "PhysicsCollisionAPI"
_RIGID_BODY_API = "PhysicsRigidBodyAPI"
_BINDING_API = "SkelBindingAPI"
_FILTERED_PAIRS_API = "PhysicsFilteredPairsAPI"
_TRANSFORM_OP = "xformOp:transform"
_OP_ORDER = Vt.TokenArray([_TRANSFORM_OP])
_UNIT_WEIGHT = Vt.FloatArray([1.0])
_DOUBLE = Sdf.ValueTypeNames.Double
_TOKEN = Sdf.ValueTypeNames.Token
_BOOL = Sdf.ValueTypeNames.Bool
_MATRIX = Sdf.ValueTypeNames.Matrix4d
_TOKEN_ARRAY = Sdf.ValueTypeNames.TokenArray
_INT_ARRAY = Sdf.ValueTypeNames.IntArray
_FLOAT_ARRAY = Sdf.ValueTypeNames.FloatArray
_FLOAT3_ARRAY = Sdf.ValueTypeNames.Float3Array


def _capsule_extent(fit: CapsuleFit) -> Vt.Vec3fArray:
    half = fit.spine_length / 2 + fit.radius
    return Vt.Vec3fArray([Gf.Vec3f(-fit.radius, -fit.radius, -half),
                          Gf.Vec3f(fit.radius, fit.radius, half)])


def _record_fit(owner: Sdf.PrimSpec, fit: CapsuleFit, joint_names: list[str]) -> None:
    spec = fit.spec
    values: dict[str, tuple[Sdf.ValueTypeName, object]] = {
        "capfit:part": (Sdf.ValueTypeNames.String, fit.part),
        "capfit:headJoint": (Sdf.ValueTypeNames.String, joint_names[fit.head]),
        "capfit:tailJoint": (Sdf.ValueTypeNames.String, joint_names[fit.tail]),
        "capfit:membership": (Sdf.ValueTypeNames.Token, spec.membership),
        "capfit:radiusMode": (Sdf.ValueTypeNames.Token, spec.radius_mode),
        "capfit:minWeight": (Sdf.ValueTypeNames.Double, float(spec.min_weight)),
        "capfit:percentile": (Sdf.ValueTypeNames.Double, float(spec.percentile)),
        "capfit:coverFraction": (Sdf.ValueTypeNames.Double, float(spec.cover_fraction)),
        "capfit:radiusScale": (Sdf.ValueTypeNames.Double, float(spec.radius_scale)),
        "capfit:offset": (Sdf.ValueTypeNames.Double3, Gf.Vec3d(*spec.offset)),
        "capfit:vertexCount": (Sdf.ValueTypeNames.Int, int(fit.vertex_count)),
        "capfit:insideFraction": (Sdf.ValueTypeNames.Double, float(fit.inside_fraction)),
    }
    if spec.fixed_radius is not None:
        values["capfit:fixedRadius"] = (Sdf.ValueTypeNames.Double, float(spec.fixed_radius))
    for name, (type_name, value) in values.items():
        specs.attribute(owner, name, type_name, value, specs.UNIFORM, custom=True)


def _filter_neighbours(layer: Sdf.Layer, colliders: list[ColliderPrim]) -> None:
    """Filter collisions between colliders whose parts share a joint (one-way is enough)."""
    for i, a in enumerate(colliders):
        joints_a = {a.fit.head, a.fit.tail}
        partners = [b.path for b in colliders[i + 1:] if joints_a & {b.fit.head, b.fit.tail}]
        if partners:
            owner = layer.GetPrimAtPath(a.path)
            specs.apply_schemas(owner, _FILTERED_PAIRS_API)
            specs.relationship(owner, "physics:filteredPairs", partners)


def collider_world_transforms(skeleton: Skeleton, fits: Sequence[CapsuleFit], anim: Animation
                              ) -> NDArray[np.float64]:
    """(frames, parts, 4, 4) capsule-to-rig-space transforms over one clip.

    ``joint_world(t)[head] @ inverse(bind[head]) @ bind_placement``: exactly what UsdSkel's
    rigid skinning computes -- when ``anim`` is the clip as stored in the file
    (:func:`worker.core.precision.stored_animations`).
    """
    heads = np.array([f.head for f in fits], dtype=np.int64)
    # Only the heads and their ancestors (a joint's world transform is its chain's product):
    # the same products as over the whole skeleton, without the fingers and ends no capsule
    # hangs from (a third of a Mixamo skeleton's joints).
    chain = _with_ancestors(skeleton.parents, heads)
    remap = np.full(len(skeleton.parents), -1, dtype=np.int64)
    remap[chain] = np.arange(len(chain))
    parents = skeleton.parents[chain]
    sub_parents = np.where(parents >= 0, remap[np.maximum(parents, 0)], -1)
    local = tf.compose_trs(anim.translations[:, chain], anim.rotations[:, chain],
                           anim.scales[:, chain])
    world = tf.world_from_local(local, sub_parents)[:, remap[heads]]
    placements = np.stack([f.bind_transform for f in fits])
    inv_bind = tf.invert_affine(skeleton.bind_world[heads])
    return np.asarray(world @ (inv_bind @ placements)[None], dtype=np.float64)


def _with_ancestors(parents: NDArray[np.integer], joints: NDArray[np.integer]
                    ) -> NDArray[np.int64]:
    """(k,) sorted indices of ``joints`` and all their ancestors (parents-first order kept)."""
    keep = np.zeros(len(parents), dtype=bool)
    for joint in joints.tolist():
        while joint >= 0 and not keep[joint]:
            keep[joint] = True
            joint = int(parents[joint])
    return np.nonzero(keep)[0]


def author_baked_transforms(layer: Sdf.Layer, skeleton: Skeleton, prims: RigPrims,
                            colliders: Sequence[ColliderPrim], stored: Animation) -> None:
    """Time-sampled collider transforms of one clip, as local opinions in ``layer``.

    ``stored`` is the clip as written (:func:`worker.core.precision.stored_animations`).
    Local opinions beat variant opinions in USD's strength order, so a baked clip cannot live
    inside the clip variant (the samples in ``colliders.usda`` would shadow it); the default
    clip's samples live in ``colliders.usda`` itself, and ``--bake`` gives each clip its own
    layer, of which the root layer sublayers the default clip's (stronger, the same values).
    The attribute's spec in ``layer`` is used as it is (its default value kept) when there is
    one, else made as ``Usd.Prim.CreateAttribute`` would on an untyped ``over``: custom.
    """
    if not colliders:
        return
    fits = [c.fit for c in colliders]
    placements = collider_world_transforms(skeleton, fits, stored)
    rows = np.ascontiguousarray(np.swapaxes(placements, -1, -2))  # Gf is row-vector
    times = clip_time_codes(stored, prims.time_codes_per_second)
    # A capsule whose placement is the same at every frame (its joint chain holds still in
    # this clip) gets one sample: USD holds a lone sample for all time, so every time reads
    # exactly the value the full run of equal samples gave.
    still = (rows == rows[:1]).all(axis=(0, 2, 3)) if len(rows) else np.zeros(len(fits), bool)
    time_list = times.tolist()
    set_sample = layer.SetTimeSample
    # Sdf-level writes inside one change block: no recomposition per sample.
    # The matrices go to Gf in one array per part (Vt.Matrix4dArray.FromNumpy, a copy of the
    # same doubles): building each Gf.Matrix4d from nested lists cost 3x the writes.
    with Sdf.ChangeBlock():
        for part, collider in enumerate(colliders):
            attr_path = collider.path.AppendProperty(_TRANSFORM_OP)
            if not layer.GetAttributeAtPath(attr_path):
                specs.attribute(specs.over(layer, collider.path), _TRANSFORM_OP, _MATRIX,
                                custom=True)
            frames = rows[:1, part] if still[part] else rows[:, part]
            matrices = Vt.Matrix4dArray.FromNumpy(np.ascontiguousarray(frames))
            for time, matrix in zip(time_list, matrices, strict=False):
                set_sample(attr_path, time, matrix)
