"""Half-precision SkelAnimation scales: rounding with error feedback."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from worker.core.precision import fit_to_half_scales, half_exact, scale_pivots, stored_animations
from worker.core.rig import validate_rig
from worker.core.skinning import skin_points
from worker.core.synthetic import make_humanoid


def squash_and_stretch_rig():
    rig = validate_rig(make_humanoid(frames=20).rig)
    anim = rig.animations[0]
    scales = anim.scales.copy()
    phase = np.linspace(0, 2 * np.pi, anim.frame_count)[:, None]
    # Non-representable scales on every joint of the leg chains, varying over time.
    scales[:, :, 1] = 1.0 + 0.031 * np.sin(phase + np.arange(rig.skeleton.joint_count)[None])
    return replace(rig, animations=[replace(anim, scales=scales)])


def max_error(rig, anim) -> float:
    world_exact = rig.animations[0].world_matrices(rig.skeleton.parents)
    world = anim.world_matrices(rig.skeleton.parents)
    mesh = rig.meshes[0]
    return max(float(np.abs(skin_points(mesh, rig.skeleton, world[f])
                            - skin_points(mesh, rig.skeleton, world_exact[f])).max())
               for f in range(anim.frame_count))


def test_exact_scales_are_left_alone() -> None:
    rig = make_humanoid(frames=5).rig
    assert half_exact(rig.animations[0].scales)
    assert fit_to_half_scales(rig.animations[0], rig.skeleton.parents) is rig.animations[0]


def test_feedback_beats_independent_rounding() -> None:
    rig = squash_and_stretch_rig()
    anim = rig.animations[0]
    naive = replace(anim, scales=anim.scales.astype(np.float16).astype(np.float64))
    fed_back = fit_to_half_scales(anim, rig.skeleton.parents)
    pivoted = fit_to_half_scales(anim, rig.skeleton.parents, scale_pivots(rig))
    assert half_exact(fed_back.scales) and half_exact(pivoted.scales)
    e_naive, e_fed, e_pivot = max_error(rig, naive), max_error(rig, fed_back), max_error(rig, pivoted)
    assert e_fed < 0.6 * e_naive
    assert e_pivot < 0.75 * e_fed
    assert e_pivot < 1e-4 * rig.height()


def test_joint_origins_stay_exact_with_feedback() -> None:
    rig = squash_and_stretch_rig()
    exact = rig.animations[0].world_matrices(rig.skeleton.parents)
    fitted = fit_to_half_scales(rig.animations[0], rig.skeleton.parents).world_matrices(
        rig.skeleton.parents)
    assert np.abs(fitted[..., :3, 3] - exact[..., :3, 3]).max() < 1e-12


def test_stored_animations_are_float32_and_half_exact() -> None:
    rig = squash_and_stretch_rig()
    (stored,) = stored_animations(rig)
    assert np.array_equal(stored.translations.astype(np.float32), stored.translations)
    assert np.array_equal(stored.rotations.astype(np.float32), stored.rotations)
    assert half_exact(stored.scales)


def test_joint_order_does_not_change_the_fit() -> None:
    # Another parents-first order of the same skeleton (each level backwards) gives every joint
    # the same fitted values, bit for bit: the fit works level by level, whatever the order.
    rig = squash_and_stretch_rig()
    anim, parents = rig.animations[0], rig.skeleton.parents
    pivots = scale_pivots(rig)
    depth = np.zeros(len(parents), dtype=int)
    for j, p in enumerate(parents):
        depth[j] = depth[p] + 1 if p >= 0 else 0
    order = np.lexsort((-np.arange(len(parents)), depth))
    position = np.argsort(order)
    reordered = np.where(parents[order] >= 0, position[parents[order]], -1)
    moved = replace(anim, translations=anim.translations[:, order],
                    rotations=anim.rotations[:, order], scales=anim.scales[:, order])
    fitted = fit_to_half_scales(anim, parents, pivots)
    fitted_moved = fit_to_half_scales(moved, reordered, pivots[order])
    for key in ("translations", "rotations", "scales"):
        assert np.array_equal(getattr(fitted_moved, key), getattr(fitted, key)[:, order])


def test_extremes_by_joint_are_ufunc_at_bit_for_bit() -> None:
    from worker.core.precision import _extremes_by_joint

    rng = np.random.default_rng(5)
    for _ in range(50):
        joints = rng.integers(0, 6, size=int(rng.integers(0, 80)))
        points = rng.choice([0.0, -0.0, 1.0, -1.0, 2.5], size=(len(joints), 3))
        lo, hi = np.full((6, 3), np.inf), np.full((6, 3), -np.inf)
        lo_at, hi_at = lo.copy(), hi.copy()
        for part in (slice(0, len(joints) // 2), slice(len(joints) // 2, None)):  # two meshes
            _extremes_by_joint(lo, hi, joints[part], points[part])
            np.minimum.at(lo_at, joints[part], points[part])
            np.maximum.at(hi_at, joints[part], points[part])
        assert lo.tobytes() == lo_at.tobytes() and hi.tobytes() == hi_at.tobytes()
