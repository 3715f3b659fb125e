"""Capsule fitting core: pruning, membership, radius statistics, capsule placement, metrics.

Exactness on the synthetic humanoid (cylinders of known radius), invariance properties,
a cross-check against a faithful port of the seed's loops, and the coded edge cases.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import load_seed_port, shared_rig
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from worker.core import transforms as tf
from worker.core.fitting import (
    FitOptions,
    PartSpec,
    dominant_chain,
    fit_parts,
    fit_rig,
    radius_statistic,
    rig_influences,
)
from worker.core.geometry import point_segment_distances
from worker.core.influences import concatenate_influences, prune_influences
from worker.core.rig import Mesh, Rig, Skeleton, build_skeleton
from worker.core.synthetic import _SEGMENTS, make_humanoid
from worker.issues import CapfitError

ROOT = Path(__file__).resolve().parents[1]
P = "mixamorig:"


seed_port = load_seed_port()

# The Mixamo humanoid profile of the seed's spreadsheet (with its LeftHips typo fixed).
MIXAMO_PARTS = [
    ("Head", "Neck", "Head"), ("Neck", "Spine2", "Neck"), ("Spine", "Spine", "Spine2"),
    *[(f"{s}{part}", f"{s}{head}", f"{s}{tail}") for s in ("Left", "Right") for part, head, tail in (
        ("Shoulder", "Shoulder", "Arm"), ("Arm", "Arm", "ForeArm"), ("Elbow", "ForeArm", "Hand"),
        ("Hips", "UpLeg", "Leg"), ("Knee", "Leg", "Foot"), ("Foot", "Foot", "ToeBase"))],
]


def mixamo_parts(skeleton: Skeleton, **kw: object) -> list[PartSpec]:
    return [PartSpec(name, skeleton.index(P + h), skeleton.index(P + t), **kw)
            for name, h, t in MIXAMO_PARTS]


def segment_parts(skeleton: Skeleton, **kw: object) -> list[PartSpec]:
    """One part per synthetic segment: bone -> the joint its cylinder ends at."""
    return [PartSpec(bone, skeleton.index(P + bone), skeleton.index(P + end), **kw)
            for bone, (end, _, _) in _SEGMENTS.items()]


def line_skeleton(positions: list[tuple[float, float, float]]) -> Skeleton:
    """A chain of joints at the given rig-space positions (identity rotations)."""
    pos = np.asarray(positions, dtype=np.float64)
    rest = np.tile(np.eye(4), (len(pos), 1, 1))
    rest[0, :3, 3] = pos[0]
    rest[1:, :3, 3] = pos[1:] - pos[:-1]
    skeleton, _, _ = build_skeleton([f"j{i}" for i in range(len(pos))],
                                    [-1, *range(len(pos) - 1)], rest)
    return skeleton


def points_at_distances(distances: list[float], z: float = 5.0) -> np.ndarray:
    """Points at the given distances from the Z axis, at height ``z``, around the circle."""
    angles = np.linspace(0, 2 * np.pi, len(distances), endpoint=False)
    d = np.asarray(distances, dtype=np.float64)
    return np.stack([d * np.cos(angles), d * np.sin(angles), np.full(len(d), z)], axis=1)


def one_joint_influences(n: int, joint: int = 0) -> tuple[np.ndarray, np.ndarray]:
    return np.full((n, 1), joint, dtype=np.int32), np.ones((n, 1))


SEED_EXAMPLE = [1, 2, 2, 3, 2, 3, 2, 3, 1000]


# --------------------------------------------------------------------------------------------
# The seed's worked example
# --------------------------------------------------------------------------------------------


def test_seed_example_median_2_mean_113_1() -> None:
    skeleton = line_skeleton([(0, 0, 0), (0, 0, 10)])
    pts = points_at_distances([float(d) for d in SEED_EXAMPLE])
    idx, wts = one_joint_influences(len(pts))
    fits = {}
    for mode in ("median", "mean", "max"):
        for median in ("interpolate", "upper"):
            found, issues = fit_parts(pts, idx, wts, skeleton,
                                      [PartSpec("p", 0, 1, radius_mode=mode)],
                                      FitOptions(median=median, min_vertices=1))
            assert issues == [] and found[0].issues == []
            fits[mode, median] = found[0].radius
    assert fits["median", "interpolate"] == pytest.approx(2.0, abs=1e-12)
    assert fits["median", "upper"] == pytest.approx(2.0, abs=1e-12)
    assert round(fits["mean", "interpolate"], 1) == 113.1
    assert fits["mean", "interpolate"] == pytest.approx(1018 / 9, rel=1e-12)
    assert fits["max", "interpolate"] == pytest.approx(1000.0)
    # The statistic alone and the seed's nth_element agree.
    spec = PartSpec("p", 0, 1)
    assert radius_statistic(np.array(SEED_EXAMPLE, float), spec) == 2.0
    assert seed_port.nth_element_median([float(d) for d in SEED_EXAMPLE]) == 2.0


def test_median_conventions_differ_only_for_even_counts() -> None:
    spec = PartSpec("p", 0, 1)
    even = np.array([1.0, 2.0, 4.0, 8.0])
    assert radius_statistic(even, spec, "interpolate") == 3.0 == np.median(even)
    assert radius_statistic(even, spec, "upper") == 4.0 == seed_port.nth_element_median(list(even))
    odd = np.array([5.0, 1.0, 3.0])
    assert radius_statistic(odd, spec, "interpolate") == radius_statistic(odd, spec, "upper") == 3.0


def test_radius_modes_match_their_definitions() -> None:
    rng = np.random.default_rng(7)
    d = rng.gamma(3.0, size=101)
    assert radius_statistic(d, PartSpec("p", 0, 1, radius_mode="percentile", percentile=73.0)) \
        == pytest.approx(np.percentile(d, 73.0), rel=1e-12)
    assert radius_statistic(d, PartSpec("p", 0, 1, radius_mode="mean")) == pytest.approx(d.mean())
    assert radius_statistic(d, PartSpec("p", 0, 1, radius_mode="max")) == d.max()
    for fraction in (0.01, 0.5, 0.9, 0.95, 1.0):
        r = radius_statistic(d, PartSpec("p", 0, 1, radius_mode="cover", cover_fraction=fraction))
        inside = np.count_nonzero(d <= r)
        # The smallest radius with at least ceil(f n) samples inside.
        assert inside >= math.ceil(fraction * len(d) - 1e-9)
        assert np.count_nonzero(d < r) < math.ceil(fraction * len(d) - 1e-9)
    # 0.95 of 20 is 19 samples, not 20 (0.95 * 20 == 19.000000000000004 in floats).
    twenty = np.arange(1.0, 21.0)
    assert radius_statistic(twenty, PartSpec("p", 0, 1, radius_mode="cover",
                                             cover_fraction=0.95)) == 19.0


def test_segment_distances_full_precision_near_the_axis() -> None:
    """Against an extended-precision reference: no cancellation loss, even on the axis."""
    rng = np.random.default_rng(3)
    a, b = np.array([-0.3, 0.2, 0.1]), np.array([0.7, -0.1, 0.4])
    for spread in (1e-9, 1e-4, 1e-1, 10.0):
        pts = a + rng.uniform(-0.5, 1.5, size=(5000, 1)) * (b - a) + rng.normal(size=(5000, 3)) * spread
        got = point_segment_distances(pts, a, b)
        rel = pts.astype(np.longdouble) - a.astype(np.longdouble)
        axis = (b - a).astype(np.longdouble)
        t = np.clip(rel @ axis / (axis @ axis), 0, 1)
        ref = np.sqrt(((rel - t[:, None] * axis) ** 2).sum(axis=1))
        # Rounding the inputs' differences alone costs ~eps * |p - a| absolute.
        bound = 1e-12 * ref + 4 * np.finfo(np.float64).eps * np.linalg.norm(pts - a, axis=1)
        assert (np.abs(got - ref) <= bound).all(), spread
    # A zero-length segment: distance to the point.
    assert point_segment_distances(np.array([[3.0, 4.0, 0.0]]), a * 0, a * 0)[0] == 5.0


# --------------------------------------------------------------------------------------------
# Pruning
# --------------------------------------------------------------------------------------------


def test_prune_keeps_k_strongest_renormalized_and_sorted() -> None:
    idx = np.array([[5, 1, 2, 3, 4, 0], [7, 0, 0, 0, 0, 0]])
    wts = np.array([[0.05, 0.3, 0.2, 0.25, 0.1, 0.1], [1.0, 0, 0, 0, 0, 0]])
    out_i, out_w = prune_influences(idx, wts, k=4)
    assert out_i.shape == out_w.shape == (2, 4)
    # Row 0: 0.3 (j1), 0.25 (j3), 0.2 (j2), then 0.1 tie between j4 and j0 -> j0 (lower index).
    assert out_i[0].tolist() == [1, 3, 2, 0]
    assert out_w[0] == pytest.approx(np.array([0.3, 0.25, 0.2, 0.1]) / 0.85)
    # Row 1: padded with (0, 0.0).
    assert out_i[1].tolist() == [7, 0, 0, 0] and out_w[1].tolist() == [1.0, 0, 0, 0]
    # K is a parameter; wider than the input pads.
    i2, w2 = prune_influences(idx, wts, k=2)
    assert i2[0].tolist() == [1, 3] and w2[0].sum() == pytest.approx(1.0)
    i8, w8 = prune_influences(idx, wts, k=8)
    assert i8.shape == (2, 8) and w8[0].sum() == pytest.approx(1.0)
    assert sorted(i8[0, :6].tolist()) == [0, 1, 2, 3, 4, 5]


def test_prune_is_independent_of_column_order_and_merges_duplicates() -> None:
    rng = np.random.default_rng(11)
    idx = rng.integers(0, 30, size=(300, 7)).astype(np.int32)
    wts = rng.choice([0.1, 0.2, 0.3, 0.05, 0.0], size=(300, 7))  # many exact ties
    wts[:, 0] += 0.01  # no all-zero rows
    base_i, base_w = prune_influences(idx, wts)
    perm = np.argsort(rng.random((300, 7)), axis=1)
    perm_i, perm_w = prune_influences(np.take_along_axis(idx, perm, 1),
                                      np.take_along_axis(wts, perm, 1))
    assert np.array_equal(base_i, perm_i) and np.allclose(base_w, perm_w, rtol=0, atol=1e-15)
    # A joint listed twice in a row is one influence with the summed weight.
    dup_i, dup_w = prune_influences(np.array([[3, 3, 1, 2, 4]]), np.array([[0.2, 0.2, 0.3, 0.2, 0.1]]))
    assert dup_i[0].tolist() == [3, 1, 2, 4]
    assert dup_w[0] == pytest.approx([0.4, 0.3, 0.2, 0.1])


def _seed_kept_sets(idx: np.ndarray, wts: np.ndarray) -> list[set[int]]:
    mesh = Mesh("m", np.zeros((len(idx), 3)), np.zeros(0, np.int32), np.zeros(0, np.int32), idx, wts)
    joints = int(idx.max()) + 1
    rig = Rig(skeleton=line_skeleton([(0, 0, float(i)) for i in range(joints)]), meshes=[mesh])
    data = seed_port.prepare(rig)
    deform = seed_port.prune(data)[0]
    index = {n: j for j, n in enumerate(rig.skeleton.names)}
    return [{index[n] for n in dv.bone_name[:dv.bone_num]} for dv in deform]


def test_prune_agrees_with_the_seed_without_boundary_ties() -> None:
    rng = np.random.default_rng(5)
    n, k_in = 400, 9
    idx = np.stack([rng.permutation(12)[:k_in] for _ in range(n)]).astype(np.int32)
    wts = rng.random((n, k_in))  # continuous: no ties
    ours = prune_influences(idx, wts, k=4)[0]
    assert [set(row.tolist()) for row in ours] == _seed_kept_sets(idx, wts)


def test_prune_differs_from_the_seed_only_at_a_boundary_tie() -> None:
    # Bones arrive j0..j5. The seed fills slots [j0, j1, j2, j3]; j4 (0.2) evicts the minimum
    # in the lowest slot, j0, though j0 and j1 tie at 0.1; j5 (0.1) is not strictly greater.
    idx = np.array([[0, 1, 2, 3, 4, 5]], dtype=np.int32)
    wts = np.array([[0.1, 0.1, 0.3, 0.3, 0.2, 0.1]])
    assert _seed_kept_sets(idx, wts) == [{1, 2, 3, 4}]
    # Ours: 0.3, 0.3, 0.2, then the 0.1 tie goes to the lowest joint index, j0.
    assert set(prune_influences(idx, wts)[0][0].tolist()) == {0, 2, 3, 4}


# --------------------------------------------------------------------------------------------
# Membership and counting
# --------------------------------------------------------------------------------------------


def test_vertex_on_head_and_tail_counts_once_seed_counts_twice() -> None:
    skeleton = line_skeleton([(0, 0, 0), (0, 0, 10), (0, 0, 20)])
    # v0: head only at 2; v1: head + tail at 1; v2: tail only at 3.
    pts = np.array([[2.0, 0, 5], [0, 1.0, 5], [-3.0, 0, 5]])
    idx = np.array([[0, 0], [0, 1], [1, 0]], dtype=np.int32)
    wts = np.array([[1.0, 0.0], [0.5, 0.5], [1.0, 0.0]])
    part = [PartSpec("p", 0, 1, membership="any")]
    once, _ = fit_parts(pts, idx, wts, skeleton, part, FitOptions(min_vertices=1))
    twice, _ = fit_parts(pts, idx, wts, skeleton, part, FitOptions(min_vertices=1, count="influence"))
    seed_twice, _ = fit_parts(pts, idx, wts, skeleton, part,
                              FitOptions(min_vertices=1, count="influence", median="upper"))
    assert (once[0].vertex_count, once[0].sample_count) == (3, 3)
    assert once[0].radius == pytest.approx(2.0)          # median of [2, 1, 3]
    assert (twice[0].vertex_count, twice[0].sample_count) == (3, 4)
    assert twice[0].radius == pytest.approx(1.5)         # median of [2, 1, 1, 3]
    assert seed_twice[0].radius == pytest.approx(2.0)    # upper median of [1, 1, 2, 3]
    # The faithful port of the seed's loop appends v1's distance twice.
    mesh = Mesh("m", pts, np.zeros(0, np.int32), np.zeros(0, np.int32), idx, wts)
    port = seed_port.fit(seed_port.prepare(Rig(skeleton=skeleton, meshes=[mesh])), [("p", "j0", "j1")])
    assert port["p"] == (pytest.approx(2.0), 4)
    # Keeping the member list shows the duplicate.
    kept, _ = fit_parts(pts, idx, wts, skeleton, part,
                        FitOptions(min_vertices=1, count="influence", keep_members=True))
    assert sorted(kept[0].member_vertices.tolist()) == [0, 1, 1, 2]


def test_min_weight_and_dominant_membership() -> None:
    skeleton = line_skeleton([(0, 0, 0), (0, 0, 10), (0, 0, 20)])
    pts = np.array([[1.0, 0, 5], [2.0, 0, 5], [4.0, 0, 5], [8.0, 0, 5]])
    idx = np.array([[0, 1], [0, 1], [1, 0], [2, 0]], dtype=np.int32)
    wts = np.array([[0.9, 0.1], [0.5, 0.5], [0.7, 0.3], [0.95, 0.05]])

    def members(**kw: object) -> list[int]:
        spec = PartSpec("p", 0, 1, **{"membership": "any", **kw})  # type: ignore[arg-type]
        fits, _ = fit_parts(pts, idx, wts, skeleton, [spec],
                            FitOptions(min_vertices=1, keep_members=True))
        return sorted(fits[0].member_vertices.tolist())

    assert members() == [0, 1, 2, 3]
    assert members(min_weight=0.3) == [0, 1, 2]          # v3 has head at 0.05 only
    assert members(min_weight=0.6) == [0, 2]             # v0 via head 0.9, v2 via tail 0.7
    # Dominant: strongest joint is the head; v1's 0.5/0.5 tie goes to the lower index (head).
    assert members(membership="dominant") == [0, 1]
    assert members(membership="dominant", min_weight=0.6) == [0]


def test_dominant_chain_includes_joints_between_not_the_tail() -> None:
    parents = np.array([-1, 0, 1, 2, 1])
    assert dominant_chain(parents, 1, 3) == [1, 2]
    assert dominant_chain(parents, 3, 1) == [3, 2]       # tail above head
    assert dominant_chain(parents, 2, 2) == [2]
    assert dominant_chain(parents, 3, 4) == [3]          # not one chain: head only


# --------------------------------------------------------------------------------------------
# Exactness on the synthetic humanoid
# --------------------------------------------------------------------------------------------


def _ring_count(bone: str) -> int:
    return _SEGMENTS[bone][2] if bone in _SEGMENTS else 0


# Parts whose head bone has more rings (vertices) than its tail bone.
LIMB_WORDS = ("Shoulder", "Arm", "Hand", "Leg", "Foot", "Toe")
HEAD_MAJORITY = [b for b, (end, _, rings) in _SEGMENTS.items() if rings > _ring_count(end)]


def test_synthetic_head_bone_is_the_majority_on_the_limbs() -> None:
    """Checks synthetic.py's claim down every limb (and wherever the ring table says so)."""
    limbs = [b for b in _SEGMENTS if any(k in b for k in LIMB_WORDS)]
    assert len(limbs) == 16 and set(limbs) <= set(HEAD_MAJORITY)
    # Counted from the real mesh, not the table.
    rig = make_humanoid(frames=0).rig
    mesh = rig.meshes[0]
    for bone in HEAD_MAJORITY:
        end = _SEGMENTS[bone][0]
        on = np.bincount(mesh.joint_indices[mesh.joint_weights > 0],
                         minlength=rig.skeleton.joint_count)
        assert on[rig.skeleton.index(P + bone)] > on[rig.skeleton.index(P + end)]


@pytest.mark.parametrize("blend", [0.0, 0.2])
def test_synthetic_any_membership_exact_where_the_head_dominates(blend: float) -> None:
    synth = make_humanoid(blend=blend, frames=0)
    fits, issues = fit_rig(synth.rig, segment_parts(synth.rig.skeleton))
    assert issues == []
    by_part = {f.part: f for f in fits}
    for bone in HEAD_MAJORITY:
        r = synth.radii[P + bone]
        tolerance = 1e-9 if blend == 0 else 0.01
        assert by_part[bone].radius == pytest.approx(r, rel=tolerance), bone
    if "Spine2" not in HEAD_MAJORITY:
        # Where the tail bone has more vertices, the seed's head-or-tail rule fits the next
        # bone's cylinder instead (dominant membership does not; see the next test).
        assert abs(by_part["Spine2"].radius / synth.radii[P + "Spine2"] - 1) > 0.1


@pytest.mark.parametrize("blend", [0.0, 0.2, 0.5])
def test_synthetic_dominant_membership_exact_for_every_segment(blend: float) -> None:
    synth = make_humanoid(blend=blend, frames=0)
    for mode in ("median", "cover", "max", "mean"):
        fits, issues = fit_rig(synth.rig, segment_parts(synth.rig.skeleton, membership="dominant",
                                                        radius_mode=mode))
        assert issues == [] and len(fits) == len(_SEGMENTS)
        for fit in fits:
            r = synth.radii[P + fit.part]
            assert fit.radius == pytest.approx(r, rel=1e-9), (fit.part, mode)
            assert fit.inside_fraction == 1.0 and fit.outside_max < 1e-12
            assert fit.vertex_count == 16 * _SEGMENTS[fit.part][2]


def test_synthetic_cover_mode_with_any_membership_covers() -> None:
    synth = make_humanoid(blend=0.2, frames=0)
    fits, _ = fit_rig(synth.rig, segment_parts(synth.rig.skeleton, radius_mode="cover",
                                               cover_fraction=0.9))
    for fit in fits:
        assert fit.inside_fraction >= 0.9
        assert fit.radius >= synth.radii[P + fit.part] * (1 - 1e-9)


def test_synthetic_capsule_placement_and_units() -> None:
    for scale, mpu in ((1.0, 1.0), (1.0, 0.01)):
        synth = make_humanoid(scale=scale, meters_per_unit=mpu, frames=0)
        skel = synth.rig.skeleton
        fits, _ = fit_rig(synth.rig, mixamo_parts(skel, membership="dominant"))
        pos = skel.bind_positions()
        for fit in fits:
            a, b = pos[fit.head], pos[fit.tail]
            assert fit.spine_length == pytest.approx(np.linalg.norm(b - a))
            m = fit.bind_transform
            assert np.allclose(m[:3, 3], (a + b) / 2)
            assert np.allclose(m[:3, 2], (b - a) / np.linalg.norm(b - a))
            assert np.allclose(m[:3, :3].T @ m[:3, :3], np.eye(3), atol=1e-12)
            assert np.linalg.det(m[:3, :3]) == pytest.approx(1.0)
            assert np.array_equal(m[3], [0, 0, 0, 1])
        arm = next(f for f in fits if f.part == "LeftArm")
        assert arm.radius == pytest.approx(0.05 / mpu)


# --------------------------------------------------------------------------------------------
# Adjustments and metrics
# --------------------------------------------------------------------------------------------


def test_offset_is_in_the_head_joint_frame_without_its_scale() -> None:
    synth = make_humanoid(frames=0)
    rig = synth.rig
    skel = rig.skeleton
    head = skel.index(P + "LeftArm")
    # Rotate (90 deg about Z) and scale (x3) the head joint's bind frame; position unchanged.
    bind = skel.bind_world.copy()
    rot = tf.quat_to_matrix3(np.array([0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)]))
    bind[head, :3, :3] = rot * 3.0
    rig = replace(rig, skeleton=replace(skel, bind_world=bind))
    base = PartSpec("LeftArm", head, skel.index(P + "LeftForeArm"), membership="dominant")
    moved = replace(base, offset=(0.01, 0.0, 0.02))
    (f0, f1), _ = fit_rig(rig, [base, moved])
    assert np.allclose(f1.bind_transform[:3, 3] - f0.bind_transform[:3, 3], rot @ [0.01, 0.0, 0.02])
    assert f1.radius == f0.radius and f1.fitted_radius == f0.fitted_radius
    # Metrics are measured against the moved capsule, by brute force here.
    pts = rig.bind_points()
    members = rig.meshes[0].joint_indices[:, 0] == head
    shift = rot @ [0.01, 0.0, 0.02]
    d = point_segment_distances(pts[members], bind[head, :3, 3] + shift,
                          bind[skel.index(P + "LeftForeArm"), :3, 3] + shift)
    out = np.maximum(d - f1.radius, 0)
    assert f1.inside_fraction == pytest.approx(np.mean(d <= f1.radius * (1 + 1e-9)))
    assert f1.outside_p50 == pytest.approx(np.percentile(out, 50), abs=1e-15)
    assert f1.outside_p90 == pytest.approx(np.percentile(out, 90), abs=1e-15)
    assert f1.outside_max == pytest.approx(out.max(), abs=1e-15)
    assert f0.inside_fraction == 1.0 and f1.inside_fraction < 1.0


def test_fixed_radius_and_radius_scale() -> None:
    synth = make_humanoid(frames=0)
    skel = synth.rig.skeleton
    arm = PartSpec("LeftArm", skel.index(P + "LeftArm"), skel.index(P + "LeftForeArm"),
                   membership="dominant")
    cases = {(None, 0.5): 0.025, (0.08, 1.0): 0.08, (0.08, 0.5): 0.04}
    for (fixed, scale), expected in cases.items():
        (fit,), _ = fit_rig(synth.rig, [replace(arm, fixed_radius=fixed, radius_scale=scale)])
        assert fit.radius == pytest.approx(expected)
        assert fit.fitted_radius == pytest.approx(0.05)
        out = max(0.05 - expected, 0.0)
        assert fit.outside_p50 == pytest.approx(out) and fit.outside_max == pytest.approx(out)
        assert fit.inside_fraction == (1.0 if expected >= 0.05 else 0.0)


def test_metrics_match_numpy_on_random_data() -> None:
    rng = np.random.default_rng(9)
    skeleton = line_skeleton([(0, 0, 0), (0.3, 0.1, 1.0)])
    pts = rng.normal(size=(997, 3)) * 0.3 + [0.15, 0.05, 0.5]
    idx, wts = one_joint_influences(len(pts))
    d = point_segment_distances(pts, *skeleton.bind_positions())
    for mode, extra in (("median", {}), ("percentile", {"percentile": 80.0}),
                        ("cover", {"cover_fraction": 0.75}), ("mean", {}), ("max", {})):
        (fit,), _ = fit_parts(pts, idx, wts, skeleton, [PartSpec("p", 0, 1, radius_mode=mode, **extra)])
        out = np.maximum(d - fit.radius, 0)
        assert fit.inside_fraction == pytest.approx(np.mean(d <= fit.radius * (1 + 1e-9)))
        assert fit.outside_p50 == pytest.approx(np.percentile(out, 50), abs=1e-14)
        assert fit.outside_p90 == pytest.approx(np.percentile(out, 90), abs=1e-14)
        assert fit.outside_max == pytest.approx(out.max(), abs=1e-14)
    (median_fit,), _ = fit_parts(pts, idx, wts, skeleton, [PartSpec("p", 0, 1)])
    assert median_fit.radius == pytest.approx(np.median(d), rel=1e-12)
    assert median_fit.inside_fraction == pytest.approx(0.5, abs=1 / 997)


# --------------------------------------------------------------------------------------------
# Edge cases with coded issues
# --------------------------------------------------------------------------------------------


def test_part_without_vertices_is_skipped_with_an_issue_others_fitted() -> None:
    synth = make_humanoid(frames=0)
    skel = synth.rig.skeleton
    end = skel.index(P + "HeadTop_End")
    parts = [PartSpec("Empty", end, end), *mixamo_parts(skel)]
    fits, issues = fit_rig(synth.rig, parts)
    assert [i.code for i in issues] == ["FIT_NO_VERTICES"]
    assert issues[0].pointer == "part Empty" and issues[0].args["part"] == "Empty"
    assert len(fits) == len(MIXAMO_PARTS)


def test_end_bone_tail_uses_the_head_vertices() -> None:
    synth = make_humanoid(frames=0)
    skel = synth.rig.skeleton
    part = PartSpec("Head", skel.index(P + "Head"), skel.index(P + "HeadTop_End"))
    (fit,), issues = fit_rig(synth.rig, [part])
    assert issues == [] and fit.issues == []
    assert fit.vertex_count == 16 * _SEGMENTS["Head"][2]
    assert fit.radius == pytest.approx(synth.radii[P + "Head"])
    assert fit.spine_length == pytest.approx(0.22)


def test_zero_length_segment_fits_a_sphere_with_a_warning() -> None:
    skeleton = line_skeleton([(0, 0, 5), (0, 0, 5)])  # tail on top of the head
    pts = points_at_distances([1.0] * 12, z=5.0)
    pts[:, 2] += np.linspace(-0.5, 0.5, 12)
    idx, wts = one_joint_influences(len(pts))
    (fit,), issues = fit_parts(pts, idx, wts, skeleton, [PartSpec("p", 0, 1)])
    assert issues == [] and [i.code for i in fit.issues] == ["FIT_DEGENERATE_SEGMENT"]
    assert fit.spine_length == 0.0
    expected = np.median(np.linalg.norm(pts - [0, 0, 5], axis=1))
    assert fit.radius == pytest.approx(expected)
    assert np.allclose(fit.bind_transform[:3, 3], [0, 0, 5])
    # head == tail is a requested sphere: no warning.
    (sphere,), _ = fit_parts(pts, idx, wts, skeleton, [PartSpec("p", 0, 0)])
    assert sphere.issues == [] and sphere.radius == pytest.approx(expected)


def test_too_few_vertices_warns_but_fits() -> None:
    skeleton = line_skeleton([(0, 0, 0), (0, 0, 10)])
    pts = points_at_distances([1.0, 2.0, 3.0])
    idx, wts = one_joint_influences(3)
    (fit,), issues = fit_parts(pts, idx, wts, skeleton, [PartSpec("p", 0, 1)], FitOptions(min_vertices=4))
    assert issues == []
    assert [(i.code, i.args["count"], i.args["minimum"]) for i in fit.issues] == [
        ("FIT_TOO_FEW_VERTICES", 3, 4)]
    assert fit.radius == 2.0


def test_non_positive_radius_and_bad_parts() -> None:
    skeleton = line_skeleton([(0, 0, 0), (0, 0, 10)])
    on_axis = np.array([[0, 0, 1.0], [0, 0, 2.0], [0, 0, 3.0], [1, 0, 4.0]])
    idx, wts = one_joint_influences(4)
    parts = [PartSpec("axis", 0, 1), PartSpec("zero", 0, 1, fixed_radius=0.0),
             PartSpec("negative", 0, 1, radius_scale=-1.0), PartSpec("ok", 0, 1, radius_mode="max"),
             PartSpec("range", 0, 7), PartSpec("pct", 0, 1, percentile=150.0),
             PartSpec("cover", 0, 1, cover_fraction=0.0)]
    fits, issues = fit_parts(on_axis, idx, wts, skeleton, parts, FitOptions(min_vertices=1))
    assert [f.part for f in fits] == ["ok"]
    codes = {i.pointer: i.code for i in issues}
    assert codes == {"part axis": "FIT_RADIUS_NOT_POSITIVE", "part zero": "FIT_RADIUS_NOT_POSITIVE",
                     "part negative": "FIT_RADIUS_NOT_POSITIVE", "part range": "FIT_BAD_PART",
                     "part pct": "FIT_BAD_PART", "part cover": "FIT_BAD_PART"}


def test_no_points_at_all() -> None:
    skeleton = line_skeleton([(0, 0, 0), (0, 0, 10)])
    fits, issues = fit_parts(np.zeros((0, 3)), np.zeros((0, 4), np.int32), np.zeros((0, 4)),
                             skeleton, [PartSpec("p", 0, 1)])
    assert fits == [] and [i.code for i in issues] == ["FIT_NO_VERTICES"]


def test_fit_rig_pads_meshes_with_different_k() -> None:
    synth = make_humanoid(frames=0)
    rig = synth.rig
    body = rig.meshes[0]
    n = body.vertex_count
    half = n // 2
    # Split the body into two meshes; the second one gets k = 5 (extra zero columns) and a
    # non-identity geom_bind with pre-transformed points.
    shift = np.eye(4)
    shift[:3, 3] = [0.5, -0.2, 0.1]
    second = Mesh("B", body.points[half:] - shift[:3, 3], body.face_vertex_counts[:0],
                  body.face_vertex_indices[:0],
                  np.concatenate([body.joint_indices[half:], np.zeros((n - half, 3), np.int32)], 1),
                  np.concatenate([body.joint_weights[half:], np.zeros((n - half, 3))], 1),
                  geom_bind=shift)
    first = replace(body, points=body.points[:half], joint_indices=body.joint_indices[:half],
                    joint_weights=body.joint_weights[:half])
    split = replace(rig, meshes=[first, second])
    pts, idx, _ = rig_influences(split)
    assert idx.shape == (n, 5) and np.allclose(pts, rig.bind_points())
    # Counted per vertex: the second mesh has no faces here, so it has no surface areas.
    per_vertex = FitOptions(weighting="vertex")
    whole, _ = fit_rig(rig, mixamo_parts(rig.skeleton), per_vertex)
    parts, _ = fit_rig(split, mixamo_parts(rig.skeleton), per_vertex)
    for a, b in zip(whole, parts, strict=True):
        assert a.radius == pytest.approx(b.radius, rel=1e-12) and a.vertex_count == b.vertex_count
    assert concatenate_influences([])[0].shape == (0, 1)


# --------------------------------------------------------------------------------------------
# Properties
# --------------------------------------------------------------------------------------------

_SMALL = make_humanoid(sides=8, blend=0.3, frames=0)
_SMALL_POINTS, _SMALL_IDX, _SMALL_WTS = rig_influences(_SMALL.rig)
_PROPERTY_PARTS = [
    *mixamo_parts(_SMALL.rig.skeleton),
    *[replace(p, membership="dominant", radius_mode="percentile", percentile=70.0)
      for p in mixamo_parts(_SMALL.rig.skeleton)[:5]],
    *[replace(p, radius_mode="cover", cover_fraction=0.9, name=p.name + "C")
      for p in mixamo_parts(_SMALL.rig.skeleton)[5:9]],
    replace(mixamo_parts(_SMALL.rig.skeleton)[3], offset=(0.01, -0.02, 0.005), name="Off"),
]


def _fit_small(points: np.ndarray, idx: np.ndarray, wts: np.ndarray, skeleton: Skeleton,
               parts: list[PartSpec] | None = None):
    fits, issues = fit_parts(points, idx, wts, skeleton, parts or _PROPERTY_PARTS)
    assert issues == []
    return fits


_BASE_FITS = _fit_small(_SMALL_POINTS, _SMALL_IDX, _SMALL_WTS, _SMALL.rig.skeleton)

quaternions = st.tuples(*[st.floats(-1, 1) for _ in range(4)]).filter(
    lambda q: 0.1 < sum(c * c for c in q))


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(q=quaternions, t=st.tuples(*[st.floats(-100, 100) for _ in range(3)]),
       scale=st.floats(0.01, 100.0))
def test_fit_follows_a_rigid_motion_and_uniform_scale(q: tuple, t: tuple, scale: float) -> None:
    m = np.eye(4)
    rot = tf.quat_to_matrix3(np.array(q))
    m[:3, :3] = scale * rot
    m[:3, 3] = t
    skel = _SMALL.rig.skeleton
    moved_skel = replace(skel, bind_world=m @ skel.bind_world)
    parts = [replace(p, offset=tuple(scale * np.array(p.offset))) for p in _PROPERTY_PARTS]
    moved = _fit_small(tf.transform_points(m, _SMALL_POINTS), _SMALL_IDX, _SMALL_WTS,
                       moved_skel, parts)
    size = 2.0 * scale  # the rig is about 2 units tall
    for a, b in zip(_BASE_FITS, moved, strict=True):
        assert b.radius == pytest.approx(scale * a.radius, rel=1e-9), a.part
        assert b.spine_length == pytest.approx(scale * a.spine_length, rel=1e-9)
        expected = m @ a.bind_transform
        expected[:3, :3] /= scale
        assert np.allclose(b.bind_transform[:3, :3], expected[:3, :3], atol=1e-9), a.part
        assert np.allclose(b.bind_transform[:3, 3], expected[:3, 3], atol=1e-9 * (size + 100))
        assert b.vertex_count == a.vertex_count
        assert abs(b.inside_fraction - a.inside_fraction) <= 1.0 / a.vertex_count + 1e-12
        assert b.outside_p90 == pytest.approx(scale * a.outside_p90, rel=1e-6, abs=1e-9 * size)


def test_blocked_distances_equal_one_block(monkeypatch: pytest.MonkeyPatch) -> None:
    """Big parts are measured in blocks of _CHUNK members; the result must not depend on it."""
    import worker.core.fitting as fitting

    monkeypatch.setattr(fitting, "_CHUNK", 37)
    blocked = _fit_small(_SMALL_POINTS, _SMALL_IDX, _SMALL_WTS, _SMALL.rig.skeleton)
    for a, b in zip(_BASE_FITS, blocked, strict=True):
        assert (b.radius, b.inside_fraction, b.outside_p90) == (a.radius, a.inside_fraction,
                                                                a.outside_p90)


def test_mirrored_rig_gives_mirrored_capsules() -> None:
    mirror = np.diag([-1.0, 1.0, 1.0, 1.0])
    skel = _SMALL.rig.skeleton
    mirrored = _fit_small(tf.transform_points(mirror, _SMALL_POINTS), _SMALL_IDX, _SMALL_WTS,
                          replace(skel, bind_world=mirror @ skel.bind_world))
    for a, b in zip(_BASE_FITS, mirrored, strict=True):
        assert b.radius == pytest.approx(a.radius, rel=1e-12) and b.vertex_count == a.vertex_count
        # Centre (offset included: it is given in the mirrored joint frame) and axis mirror;
        # the capsule frame itself stays a proper rotation.
        assert np.allclose(b.bind_transform[:3, 3], mirror[:3, :3] @ a.bind_transform[:3, 3])
        assert np.allclose(b.bind_transform[:3, 2], mirror[:3, :3] @ a.bind_transform[:3, 2])
        assert np.linalg.det(b.bind_transform[:3, :3]) == pytest.approx(1.0)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_fit_ignores_vertex_and_column_order(seed: int) -> None:
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(_SMALL_POINTS))
    cols = np.argsort(rng.random(_SMALL_IDX.shape), axis=1)
    idx = np.take_along_axis(_SMALL_IDX[perm], cols, 1)
    wts = np.take_along_axis(_SMALL_WTS[perm], cols, 1)
    shuffled = _fit_small(_SMALL_POINTS[perm], idx, wts, _SMALL.rig.skeleton)
    for a, b in zip(_BASE_FITS, shuffled, strict=True):
        assert b.radius == pytest.approx(a.radius, rel=1e-12)
        assert (b.vertex_count, b.sample_count) == (a.vertex_count, a.sample_count)
        assert b.inside_fraction == a.inside_fraction
        assert b.outside_p90 == pytest.approx(a.outside_p90, rel=1e-12, abs=1e-15)
        assert np.array_equal(b.bind_transform, a.bind_transform)


# --------------------------------------------------------------------------------------------
# Cross-check against the faithful port of the seed
# --------------------------------------------------------------------------------------------

SEED_OPTIONS = FitOptions(count="influence", median="upper")


def _compare_with_port(rig: Rig, parts: list[PartSpec]) -> dict[str, tuple[float, float]]:
    """part -> (seed-convention relative difference, default-convention relative difference)."""
    names = rig.skeleton.names
    port = seed_port.fit(seed_port.prepare(rig), [(p.name, names[p.head], names[p.tail]) for p in parts])
    same, _ = fit_rig(rig, parts, SEED_OPTIONS)
    ours, _ = fit_rig(rig, parts)
    out = {}
    for a, b in zip(same, ours, strict=True):
        radius, samples = port[a.part]
        assert radius is not None and a.sample_count == samples, a.part
        out[a.part] = (abs(a.radius / radius - 1), abs(b.radius / radius - 1))
    return out


@pytest.mark.parametrize("blend", [0.0, 0.3])
def test_matches_the_seed_port_on_the_synthetic_rig(blend: float) -> None:
    rig = make_humanoid(blend=blend, frames=0).rig
    diffs = _compare_with_port(rig, segment_parts(rig.skeleton, membership="any"))
    for part, (seed_convention, default) in diffs.items():
        assert seed_convention < 1e-12, part
        if part in HEAD_MAJORITY and any(k in part for k in LIMB_WORDS):
            # On the limbs, counting a blended vertex once instead of twice moves the median by
            # < 1 %. Up the spine the parent's blended rings are many (the ring counts fall fast
            # there), so the two conventions may differ by several percent; only the seed
            # convention is checked there.
            assert default < 0.01, part


def _load_real(name: str) -> Rig:
    path = shared_rig(name)
    exchange = pytest.importorskip("worker.exchange")
    try:
        return exchange.load_rig(path)
    except CapfitError as err:
        if err.code in ("IMPORT_LOADER_UNAVAILABLE", "IMPORT_UNSUPPORTED_FORMAT"):
            pytest.skip(f"{name}: importer not available yet ({err})")
        raise


@pytest.mark.shared
@pytest.mark.parametrize("name", ["mixamo_ybot.fbx", "mixamo_Michelle.glb"])
def test_matches_the_seed_port_on_real_rigs(name: str) -> None:
    rig = _load_real(name)
    diffs = _compare_with_port(rig, mixamo_parts(rig.skeleton, membership="any"))
    for part, (seed_convention, _) in diffs.items():
        assert seed_convention < 1e-9, part
