"""The writer's cheaper paths keep the asset's meaning, checked with usd-core's own readers.

- A capsule that holds still over the default clip gets one time sample (USD holds it for all
  time): every frame still reads the placement UsdSkel computes, moving ones keep a sample
  per frame.
- The text layers just exported stay open under their paths while the ``AssetLayers`` lives:
  the validation's stage composes them instead of parsing the files again, and finds what a
  stage parsing the files finds.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdSkel
from test_default_clip import humanoid

from worker.core.fitting import CapsuleFit
from worker.core.precision import stored_animations
from worker.core.rig import Animation, Rig
from worker.pipeline import FitRequest, fit_parts_of, resolve_parts, validate_asset
from worker.usd.asset import write_asset
from worker.usd.colliders import collider_world_transforms
from worker.usd.skel import clip_time_codes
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
