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

import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from pxr import Gf, Sdf, Usd, UsdGeom, UsdPhysics, UsdSkel, Vt

from worker import __version__
from worker.core.precision import stored_animations
from worker.core.rig import Animation, Rig
from worker.issues import CapfitError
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
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if rig.up_axis == "Z" else UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, rig.meters_per_unit)
    UsdPhysics.SetStageKilogramsPerUnit(stage, 1.0)
    tcps = time_codes_per_second(rig)
    stage.SetTimeCodesPerSecond(tcps)
    stage.SetFramesPerSecond(tcps)  # BakeSkinning and players step by frames: keep them equal
    if rig.animations:
        times = clip_time_codes(rig.animations[0], tcps)
        stage.SetStartTimeCode(float(times[0]))
        stage.SetEndTimeCode(float(times[-1]))
    stage.SetDefaultPrim(default_prim)
    layer = stage.GetRootLayer()
    data = dict(layer.customLayerData)
    data["capfit"] = {
        "version": __version__,
        "source": rig.source_path,
        "sourceFormat": rig.source_format,
        "sourceApplication": rig.source_app,
    }
    layer.customLayerData = data


def author_rig(stage: Usd.Stage, rig: Rig, asset_name: str) -> RigPrims:
    """Author the rig into ``stage`` (which may be in memory) and set the stage metadata."""
    root_path = Sdf.Path.absoluteRootPath.AppendChild(valid_prim_name(asset_name, "Asset"))
    skel_root = UsdSkel.Root.Define(stage, root_path)
    skel_path = root_path.AppendChild("Skeleton")
    skel = UsdSkel.Skeleton.Define(stage, skel_path)
    sk = rig.skeleton
    skel.CreateJointsAttr(Vt.TokenArray(sk.paths))
    skel.CreateJointNamesAttr(Vt.TokenArray(sk.names))
    skel.CreateBindTransformsAttr(matrices_to_vt(sk.bind_world))
    skel.CreateRestTransformsAttr(matrices_to_vt(sk.rest_local))
    prims = RigPrims(skel_root=root_path, skeleton=skel_path,
                     time_codes_per_second=time_codes_per_second(rig))

    geom_path = root_path.AppendChild("Geometry")
    UsdGeom.Scope.Define(stage, geom_path)
    mesh_names = NameCache()
    for mesh in rig.meshes:
        path = geom_path.AppendChild(mesh_names.claim(mesh.name, "Mesh"))
        usd_mesh = UsdGeom.Mesh.Define(stage, path)
        points = np.ascontiguousarray(mesh.points, dtype=np.float32)
        usd_mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points))
        usd_mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(
            np.ascontiguousarray(mesh.face_vertex_counts, dtype=np.int32)))
        usd_mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(
            np.ascontiguousarray(mesh.face_vertex_indices, dtype=np.int32)))
        usd_mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(
            np.stack([points.min(axis=0), points.max(axis=0)])))
        usd_mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        binding = UsdSkel.BindingAPI.Apply(usd_mesh.GetPrim())
        binding.CreateSkeletonRel().SetTargets([skel_path])
        k = mesh.influences_per_vertex
        rigid = mesh.rigid_joint is not None
        interp_constant = rigid and k == 1
        indices = mesh.joint_indices[:1] if interp_constant else mesh.joint_indices
        weights = mesh.joint_weights[:1] if interp_constant else mesh.joint_weights
        binding.CreateJointIndicesPrimvar(interp_constant, k).Set(
            Vt.IntArray.FromNumpy(np.ascontiguousarray(indices.reshape(-1), dtype=np.int32)))
        binding.CreateJointWeightsPrimvar(interp_constant, k).Set(
            Vt.FloatArray.FromNumpy(np.ascontiguousarray(weights.reshape(-1), dtype=np.float32)))
        binding.CreateGeomBindTransformAttr(matrix_to_gf(mesh.geom_bind))
        prims.meshes.append(path)

    if rig.animations:
        anim_root = root_path.AppendChild("Animations")
        UsdGeom.Scope.Define(stage, anim_root)
        clip_names = NameCache()
        # half3 scales: rounded with error feedback so errors don't accumulate down chains
        for anim, stored in zip(rig.animations, stored_animations(rig), strict=True):
            path = anim_root.AppendChild(clip_names.claim(anim.name, "Clip"))
            author_animation(stage, path, stored, sk.paths, prims.time_codes_per_second)
            prims.animations[anim.name] = path
        _author_clip_variants(stage, skel_root.GetPrim(), skel_path, prims.animations)
        prims.default_clip = rig.animations[0].name

    set_stage_metadata(stage, rig, skel_root.GetPrim())
    return prims


def author_animation(stage: Usd.Stage, path: Sdf.Path, anim: Animation, joints: list[str],
                     tcps: float) -> UsdSkel.Animation:
    """One SkelAnimation; one Set per attribute per frame (arrays cover all joints at once)."""
    skel_anim = UsdSkel.Animation.Define(stage, path)
    skel_anim.CreateJointsAttr(Vt.TokenArray(joints))
    t_attr = skel_anim.CreateTranslationsAttr()
    r_attr = skel_anim.CreateRotationsAttr()
    s_attr = skel_anim.CreateScalesAttr()
    translations = np.ascontiguousarray(anim.translations, dtype=np.float32)
    rotations = np.ascontiguousarray(anim.rotations, dtype=np.float32)
    scales = np.ascontiguousarray(anim.scales, dtype=np.float16)
    # Sdf-level writes into the edit target inside one change block (the Usd API's per-call
    # edit-target mapping and value checks cost more than the copies of the arrays).
    layer = stage.GetEditTarget().GetLayer()
    t_path, r_path, s_path = t_attr.GetPath(), r_attr.GetPath(), s_attr.GetPath()
    with Sdf.ChangeBlock():
        for frame, time in enumerate(clip_time_codes(anim, tcps).tolist()):
            layer.SetTimeSample(t_path, time, Vt.Vec3fArray.FromNumpy(translations[frame]))
            layer.SetTimeSample(r_path, time, Vt.QuatfArray.FromNumpy(rotations[frame]))
            layer.SetTimeSample(s_path, time, Vt.Vec3hArray.FromNumpy(scales[frame]))
    return skel_anim


def _author_clip_variants(stage: Usd.Stage, root: Usd.Prim, skel_path: Sdf.Path,
                          clips: dict[str, Sdf.Path]) -> None:
    """A variant per clip that points the Skeleton's animationSource at that clip."""
    skel_prim = stage.GetPrimAtPath(skel_path)
    UsdSkel.BindingAPI.Apply(skel_prim)
    vset = root.GetVariantSets().AddVariantSet(CLIP_VARIANT_SET)
    names = NameCache()
    first = None
    for anim_path in clips.values():
        variant = names.claim(anim_path.name, "Clip")
        first = first or variant
        vset.AddVariant(variant)
        vset.SetVariantSelection(variant)
        with vset.GetVariantEditContext():
            UsdSkel.BindingAPI(skel_prim).CreateAnimationSourceRel().SetTargets([anim_path])
    if first:
        vset.SetVariantSelection(first)


def export_atomically(layer: Sdf.Layer, path: str | Path) -> None:
    """Export ``layer`` to ``path`` via a temporary file in the same folder and a rename."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
        os.close(fd)
    except OSError as err:
        raise CapfitError("USD_WRITE_FAILED", file=str(path), path=str(path),
                          detail=f"{type(err).__name__}: {err}") from None
    try:
        # mkstemp makes 0600; the layer is for readers running as other users too.
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)
        if not layer.Export(tmp):
            raise CapfitError("USD_WRITE_FAILED", file=str(path), path=str(path),
                              detail="Sdf.Layer.Export returned false")
        os.replace(tmp, path)
    except CapfitError:
        Path(tmp).unlink(missing_ok=True)
        raise
    except Exception as err:
        Path(tmp).unlink(missing_ok=True)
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
