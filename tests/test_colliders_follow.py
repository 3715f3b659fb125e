"""Colliders follow the default clip in every reader (issue 11, part B), checked with usd-core.

Blender 5.0 and physics engines driving kinematic bodies ignore UsdSkel rigid bindings of
gprims; they read the capsules' authored transforms. So ``colliders.usda`` time-samples every
capsule's ``xformOp:transform`` over the default clip, and keeps the rigid binding for
UsdSkel-aware readers, which replace the authored transform with the skinned one: both kinds of
readers must put each capsule at :func:`collider_world_transforms`. (Blender itself is checked
by the peer tests; the numbers measured by hand are in the helper's report.)
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel
from test_default_clip import humanoid

from worker.core.precision import stored_animations
from worker.exchange.glb_export import build_glb
from worker.pipeline.fit import FitRequest, FitResult, fit_asset
from worker.usd.colliders import collider_world_transforms
from worker.usd.skel import clip_time_codes


def rows(matrix: Any) -> np.ndarray:
    """A Gf.Matrix4d as a column-vector (4, 4) array."""
    return np.array(matrix, dtype=np.float64).T


@pytest.fixture(scope="module")
def fitted(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A GLB with clips Small (first, less motion) and Wave (the default: most motion), fitted
    with --bake; the expected transforms of both clips."""
    folder = tmp_path_factory.mktemp("follow")
    source = folder / "two_clips.glb"
    source.write_bytes(build_glb(humanoid(["Small", "Wave"]), asset_name="two_clips")[0])
    result: FitResult = fit_asset(FitRequest(input_path=source, output_dir=folder / "out",
                                             bake=True, previews=False))
    assert result.ok
    rig = result.rig
    assert [a.name for a in rig.animations] == ["Wave", "Small"]
    stored = stored_animations(rig)
    tcps = float(Usd.Stage.Open(result.report.outputs.root_layer).GetTimeCodesPerSecond())
    expected = {a.name: (clip_time_codes(a, tcps),
                         collider_world_transforms(rig.skeleton, result.fits, a))
                for a in stored}
    paths = {c.part: Sdf.Path(c.prim_path) for c in result.report.colliders}
    return {"result": result, "folder": folder / "out", "expected": expected, "paths": paths,
            "height": rig.height()}


def test_default_layers_time_sample_the_default_clip(fitted: dict[str, Any]) -> None:
    result, folder = fitted["result"], fitted["folder"]
    times, world = fitted["expected"]["Wave"]
    layer = Sdf.Layer.FindOrOpen(str(folder / "colliders.usda"))
    assert len(result.fits) == 19
    for k, fit in enumerate(result.fits):
        attr = layer.GetAttributeAtPath(fitted["paths"][fit.part].AppendProperty(
            "xformOp:transform"))
        samples = layer.ListTimeSamplesForPath(attr.path)
        np.testing.assert_array_equal(samples, times)
        got = np.stack([rows(layer.QueryTimeSample(attr.path, t)) for t in samples])
        np.testing.assert_allclose(got, world[:, k], atol=1e-9 * fitted["height"])
        # The default value stays the bind placement (what a reader asking for the default
        # time gets: the physics parser), as does the rigid binding's geomBindTransform.
        np.testing.assert_allclose(rows(attr.default), fit.bind_transform, atol=1e-12)
    # The capsules really move over the clip (the check above would not notice still ones).
    centres = world[..., :3, 3]
    assert np.linalg.norm(np.ptp(centres, axis=0), axis=-1).max() > 0.05 * fitted["height"]


def test_stage_time_range_is_the_default_clip(fitted: dict[str, Any]) -> None:
    folder = fitted["folder"]
    times, _ = fitted["expected"]["Wave"]
    small, _ = fitted["expected"]["Small"]
    assert (times[0], times[-1]) != (small[0], small[-1])
    for name in ("two_clips.usda", "colliders.usda", "rig.usdc"):
        stage = Usd.Stage.Open(str(folder / name))
        assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (times[0], times[-1]), name


def test_both_kinds_of_readers_put_the_capsules_at_the_same_place(fitted: dict[str, Any]
                                                                   ) -> None:
    """A reader of authored transforms (XformCache) and a UsdSkel-aware one (SkinningQuery)
    on the composed root layer without --bake's layer: the same place, every frame."""
    result, folder = fitted["result"], fitted["folder"]
    times, world = fitted["expected"]["Wave"]
    layer = Sdf.Layer.FindOrOpen(str(folder / "two_clips.usda"))
    assert layer.subLayerPaths[0].startswith("./baked/")
    plain = Sdf.Layer.CreateAnonymous("plain.usda")
    plain.TransferContent(layer)  # metadata too: the same timeCodesPerSecond
    plain.subLayerPaths = [str(folder / "colliders.usda"), str(folder / "rig.usdc")]
    stage = Usd.Stage.Open(plain)
    cache = UsdSkel.Cache()
    root = UsdSkel.Root(stage.GetDefaultPrim())
    cache.Populate(root, Usd.PrimDefaultPredicate)
    bindings = cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate)
    assert len(bindings) == 1
    skel_query = cache.GetSkelQuery(bindings[0].GetSkeleton())
    queries = {str(q.GetPrim().GetPath()): q for q in bindings[0].GetSkinningTargets()}
    tolerance = 1e-6 * fitted["height"]
    for f in range(0, len(times), 7):
        code = Usd.TimeCode(float(times[f]))
        skinning = skel_query.ComputeSkinningTransforms(code)
        for k, fit in enumerate(result.fits):
            path = str(fitted["paths"][fit.part])
            query = queries[path]
            assert query.IsRigidlyDeformed()
            skinned = rows(query.ComputeSkinnedTransform(skinning, code))
            authored = rows(UsdGeom.Xformable(stage.GetPrimAtPath(path))
                            .ComputeLocalToWorldTransform(code))
            np.testing.assert_allclose(skinned, world[f, k], atol=tolerance)
            np.testing.assert_allclose(authored, world[f, k], atol=tolerance)


def test_usdskel_replaces_the_authored_transform_no_double_transform(
        fitted: dict[str, Any]) -> None:
    """``UsdSkel.BakeSkinning`` (what a UsdSkel-aware consumer computes) gives the capsules
    the skinned transform whatever their authored samples say: the samples are not applied on
    top of the skinning."""
    result, folder = fitted["result"], fitted["folder"]
    times, world = fitted["expected"]["Wave"]
    source = Usd.Stage.Open(str(folder / "colliders.usda"))
    source.GetRootLayer().subLayerPaths = [str(folder / "rig.usdc")]
    centres = {}
    for sabotage in (False, True):
        stage = Usd.Stage.Open(source.Flatten())
        if sabotage:
            for fit in result.fits:
                attr = stage.GetPrimAtPath(fitted["paths"][fit.part]).GetAttribute(
                    "xformOp:transform")
                for t in attr.GetTimeSamples():
                    value = attr.Get(t)
                    value.SetTranslateOnly(value.ExtractTranslation() + Gf.Vec3d(3, 3, 3))
                    attr.Set(value, t)
        assert UsdSkel.BakeSkinning(stage.Traverse())
        centres[sabotage] = np.array([
            [rows(UsdGeom.Xformable(stage.GetPrimAtPath(fitted["paths"][fit.part]))
                  .ComputeLocalToWorldTransform(Usd.TimeCode(float(t))))[:3, 3]
             for fit in result.fits] for t in times[::9]])
    np.testing.assert_allclose(centres[False], world[::9, :, :3, 3],
                               atol=1e-6 * fitted["height"])
    np.testing.assert_allclose(centres[True], centres[False], atol=1e-9 * fitted["height"])


def test_bake_keeps_a_layer_per_clip_and_another_clip_follows_through_its_layer(
        fitted: dict[str, Any]) -> None:
    result, folder = fitted["result"], fitted["folder"]
    report = result.report
    assert sorted(report.outputs.baked_layers) == ["Small", "Wave"]
    small_times, small_world = fitted["expected"]["Small"]
    root = Sdf.Layer.FindOrOpen(str(folder / "two_clips.usda"))
    assert root.subLayerPaths[0] == "./baked/Wave.usda"
    # Another clip: its variant plus its baked layer on top (stronger than colliders.usda).
    session = Sdf.Layer.CreateAnonymous("pick_small.usda")
    session.subLayerPaths = [str(folder / "baked" / "Small.usda"), str(folder / "two_clips.usda")]
    session.defaultPrim = root.defaultPrim
    session.timeCodesPerSecond = root.timeCodesPerSecond  # else the sublayers are retimed
    stage = Usd.Stage.Open(session)
    stage.GetDefaultPrim().GetVariantSets().GetVariantSet("animationClip").SetVariantSelection(
        "Small")
    for f in (0, len(small_times) // 2, len(small_times) - 1):
        code = Usd.TimeCode(float(small_times[f]))
        for k, fit in enumerate(result.fits):
            got = rows(UsdGeom.Xformable(stage.GetPrimAtPath(fitted["paths"][fit.part]))
                       .ComputeLocalToWorldTransform(code))
            np.testing.assert_allclose(got, small_world[f, k], atol=1e-6 * fitted["height"])


def test_time_samples_leave_the_asset_valid(fitted: dict[str, Any]) -> None:
    result = fitted["result"]
    assert not [i.line() for i in result.issues if i.code.startswith("USD_VALIDATION")]


def test_a_rig_without_clips_gets_no_samples(tmp_path: Path) -> None:
    rig = humanoid(["Wave"])
    source = tmp_path / "still.glb"
    source.write_bytes(build_glb(replace(rig, animations=[]), asset_name="still")[0])
    result = fit_asset(FitRequest(input_path=source, output_dir=tmp_path / "out",
                                  previews=False))
    assert result.ok and result.report.stage.default_clip is None
    layer = Sdf.Layer.FindOrOpen(str(tmp_path / "out" / "colliders.usda"))
    capsule = Sdf.Path(result.report.colliders[0].prim_path).AppendProperty("xformOp:transform")
    assert layer.ListTimeSamplesForPath(capsule) == []
