"""The writer's cheaper paths keep the asset's meaning, checked with usd-core's own readers.

- A capsule that holds still over the default clip gets one time sample (USD holds it for all
  time): every frame still reads the placement UsdSkel computes, moving ones keep a sample
  per frame.
- The text layers just exported stay open under their paths while the ``AssetLayers`` lives:
  the validation's stage composes them instead of parsing the files again, and finds what a
  stage parsing the files finds.
- The rig and collider layers, authored as Sdf specs, are what the schema API authors: the
  same bytes.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdPhysics, UsdSkel, Vt
from test_default_clip import humanoid

from worker import __version__
from worker.core.fitting import CapsuleFit
from worker.core.precision import stored_animations
from worker.core.rig import Animation, Mesh, Rig
from worker.pipeline.fit import FitRequest, fit_parts_of, resolve_parts, validate_asset
from worker.usd.asset import write_asset
from worker.usd.colliders import collider_world_transforms
from worker.usd.skel import (
    CLIP_VARIANT_SET,
    RigPrims,
    author_rig,
    clip_time_codes,
    matrices_to_vt,
    matrix_to_gf,
    set_layer_metadata,
)
from worker.usd.validate import validate_stage


def _fitted(rig: Rig) -> list[CapsuleFit]:
    request = FitRequest(input_path=Path("hero.glb"), output_dir=Path("unused"))
    parts, _, _ = resolve_parts(rig, request)
    fits, _ = fit_parts_of(rig, parts, request.options)
    return fits


def _arm_only(rig: Rig) -> tuple[Rig, set[int]]:
    """The Wave clip with every joint but one arm's subtree held at its first frame; the
    joints that still move."""
    anim = rig.animations[0]
    parents = rig.skeleton.parents
    arm = next(j for j, name in enumerate(rig.skeleton.names) if "arm" in name.lower())
    moving = {arm}
    for joint, parent in enumerate(parents.tolist()):
        if parent in moving:
            moving.add(joint)
    held = np.array([j not in moving for j in range(len(parents))])

    def hold(values: np.ndarray) -> np.ndarray:
        out = values.copy()
        out[:, held] = values[:1, held]
        return out

    clip = Animation(anim.name, anim.fps, anim.start_frame, hold(anim.translations),
                     hold(anim.rotations), hold(anim.scales))
    return replace(rig, animations=[clip]), moving


def test_still_capsules_get_one_sample_and_read_the_skinned_placement(tmp_path: Path) -> None:
    rig, moving = _arm_only(humanoid(["Wave"]))
    fits = _fitted(rig)
    layers = write_asset(tmp_path, rig, fits, "hero")
    stored = stored_animations(rig)[0]
    stage = Usd.Stage.Open(str(layers.root_layer))
    times = clip_time_codes(stored, stage.GetTimeCodesPerSecond())
    expected = collider_world_transforms(rig.skeleton, fits, stored)
    layer = Sdf.Layer.FindOrOpen(str(layers.colliders_layer))
    counts: dict[bool, set[int]] = {}
    for k, collider in enumerate(layers.colliders):
        attr_path = collider.path.AppendProperty("xformOp:transform")
        counts[collider.fit.head in moving] = counts.get(collider.fit.head in moving, set())
        counts[collider.fit.head in moving].add(layer.GetNumTimeSamplesForPath(attr_path))
        attr = stage.GetAttributeAtPath(attr_path)
        got = np.stack([np.array(attr.Get(float(t)), dtype=np.float64).T for t in times])
        np.testing.assert_array_equal(got, expected[:, k])
        # Before and after the clip too: held, as the full run of samples held it.
        for t in (times[0] - 5.0, times[-1] + 5.0):
            edge = expected[0 if t < times[0] else -1, k]
            np.testing.assert_array_equal(np.array(attr.Get(t), dtype=np.float64).T, edge)
    assert counts == {False: {1}, True: {len(times)}}
    # UsdSkel's own rigid skinning of the capsules agrees at every frame (BakeSkinning-free:
    # the skinning query of the skeleton the capsules are bound to).
    cache = UsdSkel.Cache()
    root = UsdSkel.Root(stage.GetDefaultPrim())
    cache.Populate(root, Usd.TraverseInstanceProxies())
    assert layers.prims is not None
    skel_query = cache.GetSkelQuery(UsdSkel.Skeleton(stage.GetPrimAtPath(layers.prims.skeleton)))
    for frame in (0, len(times) // 2, len(times) - 1):
        skinning = np.array(skel_query.ComputeSkinningTransforms(float(times[frame])),
                            dtype=np.float64).transpose(0, 2, 1)
        for k, collider in enumerate(layers.colliders):
            placement = skinning[collider.fit.head] @ collider.fit.bind_transform
            np.testing.assert_allclose(placement, expected[frame, k], atol=1e-5)


def test_validation_composes_the_written_layers_and_finds_what_parsing_finds(
        tmp_path: Path) -> None:
    rig = humanoid(["Wave"])
    fits = _fitted(rig)
    layers = write_asset(tmp_path, rig, fits, "hero", bake=True, ragdoll=True)
    identifiers = [layer.identifier for layer in layers.open_layers]
    assert identifiers[0] == str(layers.colliders_layer.absolute())
    assert layers.ragdoll_layer is not None
    assert str(layers.ragdoll_layer.absolute()) in identifiers
    assert len(identifiers) == 2 + len(layers.baked_layers)
    stage = Usd.Stage.Open(str(layers.root_layer))
    stack = stage.GetLayerStack()
    for kept in layers.open_layers:
        assert any(layer == kept for layer in stack), kept.identifier
        # The file holds exactly what the open layer says.
        on_disk = Sdf.Layer.OpenAsAnonymous(kept.identifier)
        assert on_disk.ExportToString() == kept.ExportToString()
    reused = sorted(f.key() for f in validate_stage(stage))
    issues = validate_asset(layers.root_layer)
    del stage, stack
    del layers  # the open layers go: the next stage parses the files
    assert Sdf.Layer.Find(identifiers[0]) is None
    parsed = Usd.Stage.Open(str(tmp_path / "hero.usda"))
    assert sorted(f.key() for f in validate_stage(parsed)) == reused
    assert not issues


def test_a_second_write_into_the_same_folder_replaces_what_held_layers_say(
        tmp_path: Path) -> None:
    rig = humanoid(["Wave"])
    fits = _fitted(rig)
    first = write_asset(tmp_path, rig, fits, "hero")
    smaller = [replace(fit, radius=fit.radius / 2) for fit in fits]
    second = write_asset(tmp_path, rig, smaller, "hero")
    capsule = first.colliders[0].path.AppendProperty("radius")
    for layers in (first, second):  # the layer the first write holds follows the file
        assert layers.open_layers[0].GetAttributeAtPath(capsule).default == pytest.approx(
            smaller[0].radius)
    stage = Usd.Stage.Open(str(second.root_layer))
    assert stage.GetAttributeAtPath(capsule).Get() == pytest.approx(smaller[0].radius)
    del stage, first, second
    parsed = Sdf.Layer.OpenAsAnonymous(str(tmp_path / "colliders.usda"))
    assert parsed.GetAttributeAtPath(capsule).default == pytest.approx(smaller[0].radius)


# The writer authors Sdf specs directly (worker.usd.specs); these references author the same
# prims through the schema API, as the writer did before, and the exported bytes must agree.


def _schema_api_rig(stage: Usd.Stage, rig: Rig, asset: str) -> None:
    root_path = Sdf.Path("/" + asset)
    skel_root = UsdSkel.Root.Define(stage, root_path)
    skel_path = root_path.AppendChild("Skeleton")
    skel = UsdSkel.Skeleton.Define(stage, skel_path)
    sk = rig.skeleton
    skel.CreateJointsAttr(Vt.TokenArray(sk.paths))
    skel.CreateJointNamesAttr(Vt.TokenArray(sk.names))
    skel.CreateBindTransformsAttr(matrices_to_vt(sk.bind_world))
    skel.CreateRestTransformsAttr(matrices_to_vt(sk.rest_local))
    UsdGeom.Scope.Define(stage, root_path.AppendChild("Geometry"))
    for mesh in rig.meshes:
        usd_mesh = UsdGeom.Mesh.Define(stage, root_path.AppendChild("Geometry").AppendChild(
            mesh.name))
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
        constant = mesh.rigid_joint is not None and k == 1
        indices = mesh.joint_indices[:1] if constant else mesh.joint_indices
        weights = mesh.joint_weights[:1] if constant else mesh.joint_weights
        binding.CreateJointIndicesPrimvar(constant, k).Set(
            Vt.IntArray.FromNumpy(np.ascontiguousarray(indices.reshape(-1), dtype=np.int32)))
        binding.CreateJointWeightsPrimvar(constant, k).Set(
            Vt.FloatArray.FromNumpy(np.ascontiguousarray(weights.reshape(-1), dtype=np.float32)))
        binding.CreateGeomBindTransformAttr(matrix_to_gf(mesh.geom_bind))
    anim_root = root_path.AppendChild("Animations")
    UsdGeom.Scope.Define(stage, anim_root)
    clips = []
    for anim in stored_animations(rig):
        path = anim_root.AppendChild(anim.name.replace(" ", "_"))
        skel_anim = UsdSkel.Animation.Define(stage, path)
        skel_anim.CreateJointsAttr(Vt.TokenArray(sk.paths))
        attrs = (skel_anim.CreateTranslationsAttr(), skel_anim.CreateRotationsAttr(),
                 skel_anim.CreateScalesAttr())
        values = (anim.translations.astype(np.float32), anim.rotations.astype(np.float32),
                  anim.scales.astype(np.float16))
        for frame, time in enumerate(clip_time_codes(anim, rig.animations[0].fps).tolist()):
            for attr, array, kind in zip(attrs, values, (Vt.Vec3fArray, Vt.QuatfArray,
                                                         Vt.Vec3hArray), strict=True):
                attr.Set(kind.FromNumpy(np.ascontiguousarray(array[frame])), time)
        clips.append(path)
    skel_prim = skel.GetPrim()
    UsdSkel.BindingAPI.Apply(skel_prim)
    vset = skel_root.GetPrim().GetVariantSets().AddVariantSet(CLIP_VARIANT_SET)
    for path in clips:
        vset.AddVariant(path.name)
        vset.SetVariantSelection(path.name)
        with vset.GetVariantEditContext():
            UsdSkel.BindingAPI(skel_prim).CreateAnimationSourceRel().SetTargets([path])
    vset.SetVariantSelection(clips[0].name)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if rig.up_axis == "Z" else UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, rig.meters_per_unit)
    UsdPhysics.SetStageKilogramsPerUnit(stage, 1.0)
    fps = rig.animations[0].fps
    stage.SetTimeCodesPerSecond(fps)
    stage.SetFramesPerSecond(fps)
    times = clip_time_codes(rig.animations[0], fps)
    stage.SetStartTimeCode(float(times[0]))
    stage.SetEndTimeCode(float(times[-1]))
    stage.SetDefaultPrim(skel_root.GetPrim())
    stage.GetRootLayer().customLayerData = {"capfit": {
        "version": __version__, "source": rig.source_path, "sourceFormat": rig.source_format,
        "sourceApplication": rig.source_app}}


def _two_clips_and_a_hat() -> Rig:
    rig = humanoid(["Wave", "Small"])
    head = rig.skeleton.names.index("mixamorig:Head")
    hat = Mesh("Hat", np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0.0]]), np.array([3], np.int32),
               np.array([0, 1, 2], np.int32), np.full((3, 1), head, np.int32), np.ones((3, 1)),
               geom_bind=rig.skeleton.bind_world[head], rigid_joint=head)
    return replace(rig, meshes=[*rig.meshes, hat])


def test_rig_layer_is_what_the_schema_api_writes_byte_for_byte(tmp_path: Path) -> None:
    rig = _two_clips_and_a_hat()
    ours, reference = Usd.Stage.CreateInMemory(), Usd.Stage.CreateInMemory()
    author_rig(ours, rig, "hero")
    _schema_api_rig(reference, rig, "hero")
    assert ours.GetRootLayer().ExportToString() == reference.GetRootLayer().ExportToString()
    for name, stage in (("ours", ours), ("reference", reference)):
        stage.GetRootLayer().Export(str(tmp_path / f"{name}.usdc"))
    assert (tmp_path / "ours.usdc").read_bytes() == (tmp_path / "reference.usdc").read_bytes()


def _schema_api_colliders(layer: Sdf.Layer, rig_path: Path, prims: RigPrims,
                          fits: list[CapsuleFit], names: list[str], kinematic: bool) -> None:
    stage = Usd.Stage.Open(layer)
    stage.OverridePrim(prims.skel_root)
    layer.subLayerPaths = [str(rig_path)]  # the rig defines <SkelRoot>: it stays an over
    scope_path = prims.skel_root.AppendChild("Colliders")
    UsdGeom.Scope.Define(stage, scope_path)
    paths = []
    for fit, name in zip(fits, names, strict=True):
        capsule = UsdGeom.Capsule.Define(stage, scope_path.AppendChild(name))
        capsule.CreateRadiusAttr(float(fit.radius))
        capsule.CreateHeightAttr(float(fit.spine_length))
        capsule.CreateAxisAttr(UsdGeom.Tokens.z)
        capsule.CreatePurposeAttr(UsdGeom.Tokens.guide)
        half = fit.spine_length / 2 + fit.radius
        capsule.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(-fit.radius, -fit.radius, -half),
                                                Gf.Vec3f(fit.radius, fit.radius, half)]))
        placement = matrix_to_gf(fit.bind_transform)
        capsule.AddTransformOp().Set(placement)
        prim = capsule.GetPrim()
        UsdPhysics.CollisionAPI.Apply(prim)
        if kinematic:
            UsdPhysics.RigidBodyAPI.Apply(prim).CreateKinematicEnabledAttr(True)
        binding = UsdSkel.BindingAPI.Apply(prim)
        binding.CreateSkeletonRel().SetTargets([prims.skeleton])
        binding.CreateJointIndicesPrimvar(True, 1).Set(Vt.IntArray([int(fit.head)]))
        binding.CreateJointWeightsPrimvar(True, 1).Set(Vt.FloatArray([1.0]))
        binding.CreateGeomBindTransformAttr(placement)
        paths.append(prim.GetPath())
    for i, a in enumerate(fits):
        partners = [paths[j] for j, b in enumerate(fits) if j > i
                    and {a.head, a.tail} & {b.head, b.tail}]
        if partners:
            UsdPhysics.FilteredPairsAPI.Apply(stage.GetPrimAtPath(paths[i])
                                              ).CreateFilteredPairsRel().SetTargets(partners)
    layer.subLayerPaths = []


@pytest.mark.parametrize("kinematic", [True, False])
def test_collider_layers_are_what_the_schema_api_writes(tmp_path: Path, kinematic: bool) -> None:
    rig = humanoid(["Wave", "Small"])
    fits = _fitted(rig)
    layers = write_asset(tmp_path, rig, fits, "hero", kinematic=kinematic, bake=True)
    assert layers.prims is not None
    reference = Sdf.Layer.CreateAnonymous("reference.usda")
    set_layer_metadata(reference, rig, "hero")
    _schema_api_colliders(reference, layers.rig_layer, layers.prims, fits,
                          [c.path.name for c in layers.colliders], kinematic)
    # Without the custom capfit:* records (Sdf-level before as now) and the samples.
    ours = Sdf.Layer.OpenAsAnonymous(str(layers.colliders_layer))
    for collider in layers.colliders:
        spec = ours.GetPrimAtPath(collider.path)
        for prop in list(spec.properties):
            if prop.name.startswith("capfit:"):
                spec.RemoveProperty(prop)
        spec.attributes["xformOp:transform"].ClearInfo("timeSamples")
    assert ours.ExportToString() == reference.ExportToString()
    # A --bake layer: untyped overs with a custom transform attribute holding the samples.
    stored = stored_animations(rig)
    for clip, path in layers.baked_layers.items():
        index = [a.name for a in rig.animations].index(clip)
        times = clip_time_codes(stored[index], rig.animations[0].fps)
        expected = collider_world_transforms(rig.skeleton, fits, stored[index])
        baked = Sdf.Layer.OpenAsAnonymous(str(path))
        for k, collider in enumerate(layers.colliders):
            assert baked.GetPrimAtPath(collider.path).specifier == Sdf.SpecifierOver
            attr = baked.GetAttributeAtPath(collider.path.AppendProperty("xformOp:transform"))
            assert attr.custom and attr.typeName == Sdf.ValueTypeNames.Matrix4d
            assert not attr.HasInfo("default")
            samples = baked.ListTimeSamplesForPath(attr.path)
            assert samples == times.tolist()[:len(samples)] and len(samples) in (1, len(times))
            got = np.array(baked.QueryTimeSample(attr.path, samples[-1]), dtype=np.float64).T
            np.testing.assert_array_equal(got, expected[len(samples) - 1, k])
