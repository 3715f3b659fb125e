"""Write a :class:`~worker.core.rig.Rig` as a UsdSkel stage.

Layout (``<Asset>`` is the valid-identifier form of the asset name, also the default prim)::

    /<Asset>                    SkelRoot; variant set "animationClip" selects the clip
        Skeleton                Skeleton: joints, jointNames, bindTransforms, restTransforms
        Geometry/<Mesh>         Mesh with UsdSkelBindingAPI (jointIndices/Weights, geomBind)
        Animations/<Clip>       SkelAnimation, one per clip

The first clip of the rig is the default clip (the pipeline puts it there,
:func:`worker.core.clips.choose_default_clip`): its variant is the one selected and the stage's
start/end time codes and time codes per second are its own.

Rig-space matrices are column-vector; Gf matrices are row-vector, so every matrix is
transposed on the way out. Unit scale is kept out of joint scales (SkelAnimation ``scales``
are half precision): call :func:`worker.core.rig.normalize_unit_scale` first (the pipeline does).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from pxr import Gf, Sdf, Usd, Vt  # schema tokens as the strings they are: see set_layer_metadata

from worker import __version__
from worker.core.precision import stored_animations
from worker.core.rig import Animation, Rig
from worker.files import atomic_path
from worker.issues import CapfitError
from worker.usd import specs
from worker.usd.names import NameCache, valid_prim_name

CLIP_VARIANT_SET = "animationClip"


@dataclass
class RigPrims:
    """Where the rig landed in the stage."""

    skel_root: Sdf.Path
    skeleton: Sdf.Path
    meshes: list[Sdf.Path] = field(default_factory=list)
    animations: dict[str, Sdf.Path] = field(default_factory=dict)
    """Clip name -> SkelAnimation path."""
    default_clip: str | None = None
    time_codes_per_second: float = 24.0


def matrices_to_vt(matrices: NDArray[np.floating]) -> Vt.Matrix4dArray:
    """(n, 4, 4) column-vector matrices -> Vt.Matrix4dArray (row-vector)."""
    return Vt.Matrix4dArray.FromNumpy(np.ascontiguousarray(np.swapaxes(matrices, -1, -2)))


def matrix_to_gf(matrix: NDArray[np.floating]) -> Gf.Matrix4d:
    return Gf.Matrix4d(np.asarray(matrix, dtype=np.float64).T.tolist())


def gf_to_matrix(matrix: Gf.Matrix4d) -> NDArray[np.float64]:
    return np.array(matrix, dtype=np.float64).T


def time_codes_per_second(rig: Rig) -> float:
    return float(rig.animations[0].fps) if rig.animations else 24.0


def clip_time_codes(anim: Animation, tcps: float) -> NDArray[np.float64]:
    """Stage time code of each sample of ``anim`` (clips at another fps are retimed)."""
    frames = anim.start_frame + np.arange(anim.frame_count, dtype=np.float64)
    return np.asarray(frames * (tcps / anim.fps), dtype=np.float64)


def set_stage_metadata(stage: Usd.Stage, rig: Rig, default_prim: Usd.Prim) -> None:
    """upAxis, metersPerUnit, kilogramsPerUnit, time codes (== frames) per second, range."""
    set_layer_metadata(stage.GetRootLayer(), rig, default_prim.GetName())


def set_layer_metadata(layer: Sdf.Layer, rig: Rig, default_prim: str) -> None:
    """The stage metadata of :func:`set_stage_metadata` authored on ``layer`` itself (what
    ``UsdGeom.SetStageUpAxis`` and the stage's setters write to its root layer, in that order).
    """
    root = layer.pseudoRoot
    # Schema tokens spelled out (UsdGeom.Tokens.upAxis is the str "upAxis"): importing
    # pxr.UsdGeom and pxr.UsdPhysics for them cost a fit ~25 ms of CPU.
    root.SetInfo("upAxis", "Z" if rig.up_axis == "Z" else "Y")
    root.SetInfo("metersPerUnit", float(rig.meters_per_unit))
    root.SetInfo("kilogramsPerUnit", 1.0)
    tcps = time_codes_per_second(rig)
    layer.timeCodesPerSecond = tcps
    layer.framesPerSecond = tcps  # BakeSkinning and players step by frames: keep them equal
    if rig.animations:
        times = clip_time_codes(rig.animations[0], tcps)
        layer.startTimeCode = float(times[0])
        layer.endTimeCode = float(times[-1])
    layer.defaultPrim = default_prim
    data = dict(layer.customLayerData)
    data["capfit"] = {
        "version": __version__,
        "source": rig.source_path,
        "sourceFormat": rig.source_format,
        "sourceApplication": rig.source_app,
    }
    layer.customLayerData = data


def author_rig(stage: Usd.Stage, rig: Rig, asset_name: str) -> RigPrims:
    """Author the rig into ``stage``'s edit target layer (the stage may be in memory) and set
    the stage metadata.

    Sdf specs in one change block, field for field what the UsdSkel / UsdGeom schema API
    authors (``Define``, ``Create*Attr``, ``BindingAPI.Apply``, the clip variant set): the
    stage recomposes once, not after every call.
    """
    layer = stage.GetEditTarget().GetLayer()
    with Sdf.ChangeBlock():
        prims = _author_rig_specs(layer, rig, asset_name)
    return prims


def _author_rig_specs(layer: Sdf.Layer, rig: Rig, asset_name: str) -> RigPrims:
    root_name = valid_prim_name(asset_name, "Asset")
    root_path = Sdf.Path.absoluteRootPath.AppendChild(root_name)
    root = specs.define(layer.pseudoRoot, root_name, "SkelRoot")
    skel_path = root_path.AppendChild("Skeleton")
    skel = specs.define(root, "Skeleton", "Skeleton")
    sk = rig.skeleton
    specs.attribute(skel, "joints", _TOKEN_ARRAY, Vt.TokenArray(sk.paths), specs.UNIFORM)
    specs.attribute(skel, "jointNames", _TOKEN_ARRAY, Vt.TokenArray(sk.names), specs.UNIFORM)
    specs.attribute(skel, "bindTransforms", _MATRIX_ARRAY, matrices_to_vt(sk.bind_world),
                    specs.UNIFORM)
    specs.attribute(skel, "restTransforms", _MATRIX_ARRAY, matrices_to_vt(sk.rest_local),
                    specs.UNIFORM)
    prims = RigPrims(skel_root=root_path, skeleton=skel_path,
                     time_codes_per_second=time_codes_per_second(rig))

    geom_path = root_path.AppendChild("Geometry")
    geometry = specs.define(root, "Geometry", "Scope")
    mesh_names = NameCache()
    for mesh in rig.meshes:
        name = mesh_names.claim(mesh.name, "Mesh")
        spec = specs.define(geometry, name, "Mesh")
        points = np.ascontiguousarray(mesh.points, dtype=np.float32)
        specs.attribute(spec, "points", Sdf.ValueTypeNames.Point3fArray,
                        Vt.Vec3fArray.FromNumpy(points))
        specs.attribute(spec, "faceVertexCounts", _INT_ARRAY, Vt.IntArray.FromNumpy(
            np.ascontiguousarray(mesh.face_vertex_counts, dtype=np.int32)))
        specs.attribute(spec, "faceVertexIndices", _INT_ARRAY, Vt.IntArray.FromNumpy(
            np.ascontiguousarray(mesh.face_vertex_indices, dtype=np.int32)))
        specs.attribute(spec, "extent", Sdf.ValueTypeNames.Float3Array,
                        Vt.Vec3fArray.FromNumpy(_extent(points)))
        specs.attribute(spec, "subdivisionScheme", _TOKEN, "none", specs.UNIFORM)
        specs.apply_schemas(spec, _BINDING_API)
        specs.relationship(spec, "skel:skeleton", [skel_path])
        k = mesh.influences_per_vertex
        rigid = mesh.rigid_joint is not None
        interp_constant = rigid and k == 1
        indices = mesh.joint_indices[:1] if interp_constant else mesh.joint_indices
        weights = mesh.joint_weights[:1] if interp_constant else mesh.joint_weights
        interpolation = "constant" if interp_constant else "vertex"
        for primvar, type_name, value in (
                ("primvars:skel:jointIndices", _INT_ARRAY, Vt.IntArray.FromNumpy(
                    np.ascontiguousarray(indices.reshape(-1), dtype=np.int32))),
                ("primvars:skel:jointWeights", Sdf.ValueTypeNames.FloatArray,
                 Vt.FloatArray.FromNumpy(
                     np.ascontiguousarray(weights.reshape(-1), dtype=np.float32)))):
            attr = specs.attribute(spec, primvar, type_name)
            attr.SetInfo("interpolation", interpolation)
            attr.SetInfo("elementSize", k)
            attr.default = value
        specs.attribute(spec, "primvars:skel:geomBindTransform", Sdf.ValueTypeNames.Matrix4d,
                        matrix_to_gf(mesh.geom_bind))
        prims.meshes.append(geom_path.AppendChild(name))

    if rig.animations:
        anim_root = root_path.AppendChild("Animations")
        animations = specs.define(root, "Animations", "Scope")
        clip_names = NameCache()
        # half3 scales: rounded with error feedback so errors don't accumulate down chains
        for anim, stored in zip(rig.animations, stored_animations(rig), strict=True):
            name = clip_names.claim(anim.name, "Clip")
            author_animation(layer, specs.define(animations, name, "SkelAnimation"), stored,
                             sk.paths, prims.time_codes_per_second)
            prims.animations[anim.name] = anim_root.AppendChild(name)
        _author_clip_variants(root, skel, prims.animations)
        prims.default_clip = rig.animations[0].name

    set_layer_metadata(layer, rig, root_name)
    return prims


def _extent(points: NDArray[np.float32]) -> NDArray[np.float32]:
    """(2, 3) per-axis minimum and maximum of ``(n, 3)`` points (``n >= 1``).

    One reduction per column: numpy's ``min(axis=0)`` over three-wide rows runs an inner loop
    three long per row, 20x slower on a 17k-vertex mesh; the values are the same.
    """
    columns = points.T
    return np.array([[c.min() for c in columns], [c.max() for c in columns]],
                    dtype=points.dtype)


_BINDING_API = "SkelBindingAPI"
_TOKEN = Sdf.ValueTypeNames.Token
_TOKEN_ARRAY = Sdf.ValueTypeNames.TokenArray
_INT_ARRAY = Sdf.ValueTypeNames.IntArray
_MATRIX_ARRAY = Sdf.ValueTypeNames.Matrix4dArray


def author_animation(layer: Sdf.Layer, spec: Sdf.PrimSpec, anim: Animation, joints: list[str],
                     tcps: float) -> None:
    """One SkelAnimation's attributes on its prim ``spec``; one time sample per attribute per
    frame (arrays cover all joints at once)."""
    specs.attribute(spec, "joints", _TOKEN_ARRAY, Vt.TokenArray(joints), specs.UNIFORM)
    t_path = specs.attribute(spec, "translations", Sdf.ValueTypeNames.Float3Array).path
    r_path = specs.attribute(spec, "rotations", Sdf.ValueTypeNames.QuatfArray).path
    s_path = specs.attribute(spec, "scales", Sdf.ValueTypeNames.Half3Array).path
    translations = np.ascontiguousarray(anim.translations, dtype=np.float32)
    rotations = np.ascontiguousarray(anim.rotations, dtype=np.float32)
    scales = np.ascontiguousarray(anim.scales, dtype=np.float16)
    set_sample = layer.SetTimeSample
    for frame, time in enumerate(clip_time_codes(anim, tcps).tolist()):
        set_sample(t_path, time, Vt.Vec3fArray.FromNumpy(translations[frame]))
        set_sample(r_path, time, Vt.QuatfArray.FromNumpy(rotations[frame]))
        set_sample(s_path, time, Vt.Vec3hArray.FromNumpy(scales[frame]))


def _author_clip_variants(root: Sdf.PrimSpec, skel: Sdf.PrimSpec, clips: dict[str, Sdf.Path]
                          ) -> None:
    """A variant per clip that points the Skeleton's animationSource at that clip (what
    ``AddVariantSet``, ``AddVariant`` and a variant edit context author)."""
    specs.apply_schemas(skel, _BINDING_API)
    vset = Sdf.VariantSetSpec(root, CLIP_VARIANT_SET)
    root.variantSetNameList.prependedItems = [CLIP_VARIANT_SET]
    names = NameCache()
    first = None
    for anim_path in clips.values():
        variant = names.claim(anim_path.name, "Clip")
        first = first or variant
        spec = Sdf.VariantSpec(vset, variant)
        root.variantSelections[CLIP_VARIANT_SET] = variant
        over = Sdf.PrimSpec(spec.primSpec, skel.name, Sdf.SpecifierOver)
        specs.relationship(over, "skel:animationSource", [anim_path])
    if first:
        root.variantSelections[CLIP_VARIANT_SET] = first


def export_atomically(layer: Sdf.Layer, path: str | Path) -> None:
    """Export ``layer`` to ``path`` whole or not at all (:func:`worker.files.atomic_path`).

    Raises
    ------
    CapfitError
        ``USD_WRITE_FAILED`` when the folder, the temporary file or the export fails.
    """
    path = Path(path)
    try:
        # The temporary keeps the layer's extension: Sdf chooses the file format by it. No
        # syncs: layers go into a staged asset folder that is published by one rename, and a
        # crash before it leaves the previous folder for the idempotent job to rebuild.
        with atomic_path(path, suffix=path.suffix, durable=False) as tmp:
            if not layer.Export(str(tmp)):
                raise CapfitError("USD_WRITE_FAILED", file=str(path), path=str(path),
                                  detail="Sdf.Layer.Export returned false")
    except (OSError, RuntimeError) as err:  # RuntimeError: pxr's Tf.ErrorException
        raise CapfitError("USD_WRITE_FAILED", file=str(path), path=str(path),
                          detail=f"{type(err).__name__}: {err}") from None


def write_rig(rig: Rig, path: str | Path, asset_name: str | None = None) -> RigPrims:
    """Write ``rig`` as a standalone UsdSkel stage at ``path`` (.usd, .usda or .usdc)."""
    path = Path(path)
    if path.suffix.lower() not in {".usd", ".usda", ".usdc"}:
        raise CapfitError("USD_WRITE_FAILED", file=str(path), path=str(path),
                          detail="output must end in .usd, .usda or .usdc")
    stage = Usd.Stage.CreateInMemory()
    prims = author_rig(stage, rig, asset_name or path.stem)
    export_atomically(stage.GetRootLayer(), path)
    return prims
