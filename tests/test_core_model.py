"""The rig model, transforms and validation (pure core)."""

from __future__ import annotations

import ast
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from worker.core import transforms as tf
from worker.core.rig import (
    build_skeleton,
    joint_paths,
    normalize_unit_scale,
    parents_first_order,
    valid_identifier,
    validate_rig,
)
from worker.core.skinning import skin_points
from worker.core.synthetic import make_humanoid
from worker.issues import CapfitError

ROOT = Path(__file__).resolve().parents[1]


def random_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_core_imports_no_edge_libraries() -> None:
    banned = {"pxr", "celery", "fastapi", "redis", "ufbx", "uvicorn", "trimesh"}
    for path in (ROOT / "worker" / "core").glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            for name in names:
                assert name.split(".")[0] not in banned, f"{path.name} imports {name}"


def test_quaternion_matrix_round_trip() -> None:
    rng = np.random.default_rng(1)
    q = random_quats(rng, 500)
    q = np.where(q[:, 3:4] < 0, -q, q)
    back = tf.matrix3_to_quat(tf.quat_to_matrix3(q))
    assert np.abs(back - q).max() < 1e-12


def test_decompose_inverts_compose_including_mirror() -> None:
    rng = np.random.default_rng(2)
    t = rng.normal(size=(200, 3))
    q = random_quats(rng, 200)
    s = rng.uniform(0.1, 3, size=(200, 3))
    s[::3, 0] *= -1
    m = tf.compose_trs(t, q, s)
    m2 = tf.compose_trs(*tf.decompose_trs(m))
    assert np.abs(m - m2).max() < 1e-12


def test_affine_from_parts_is_compose_bit_for_bit() -> None:
    rng = np.random.default_rng(12)
    t, q = rng.normal(size=(40, 5, 3)), random_quats(rng, 200).reshape(40, 5, 4)
    s = rng.uniform(-2, 2, size=(40, 5, 3))
    assert np.array_equal(tf.affine_from_parts(t, tf.quat_to_matrix3(q), s),
                          tf.compose_trs(t, q, s))


def test_mirror_sign_is_lapacks_for_near_singular_and_zero_scales() -> None:
    rng = np.random.default_rng(13)
    m = tf.compose_trs(rng.normal(size=(60, 3)), random_quats(rng, 60),
                       rng.uniform(0.5, 2, size=(60, 3)) * rng.choice([-1, 1], size=(60, 3)))
    m[:10, :3, 1] = m[:10, :3, 0] * (1 + 1e-13)  # nearly dependent columns: LAPACK decides
    m[10:20, :3, 2] = 0.0  # a zero scale
    m[20:25, :3, 2] *= 1e-200  # tiny but not zero
    _, _, scales = tf.decompose_trs(m)
    assert np.array_equal(scales[:, 0] < 0, np.linalg.det(m[:, :3, :3]) < 0)


def test_matrix3_to_quat_with_tied_diagonals() -> None:
    # Signed permutation matrices (every quarter turn): ties between the Shepperd candidates.
    rotations = []
    for perm in ([0, 1, 2], [1, 2, 0], [2, 0, 1], [1, 0, 2], [0, 2, 1], [2, 1, 0]):
        for signs in np.ndindex(2, 2, 2):
            r = np.zeros((3, 3))
            r[[0, 1, 2], perm] = np.where(np.array(signs) == 1, -1.0, 1.0)
            if np.linalg.det(r) > 0:
                rotations.append(r)
    rot = np.array(rotations)
    q = tf.matrix3_to_quat(rot)
    assert len(rot) == 24 and (q[:, 3] >= 0).all()
    assert np.abs(tf.quat_to_matrix3(q) - rot).max() < 1e-15


def test_invert_affine() -> None:
    rng = np.random.default_rng(3)
    m = tf.compose_trs(rng.normal(size=(50, 3)), random_quats(rng, 50), rng.uniform(0.5, 2, (50, 3)))
    assert np.abs(tf.invert_affine(m) @ m - np.eye(4)).max() < 1e-12


def test_world_from_local_matches_naive_product() -> None:
    rng = np.random.default_rng(4)
    parents = np.array([-1, 0, 1, 1, 0, 4, -1, 6])
    local = tf.compose_trs(rng.normal(size=(3, 8, 3)), random_quats(rng, 24).reshape(3, 8, 4),
                           np.ones((3, 8, 3)))
    world = tf.world_from_local(local, parents)
    for j in range(8):
        chain = [j]
        while parents[chain[-1]] >= 0:
            chain.append(int(parents[chain[-1]]))
        expected = np.eye(4)
        for k in reversed(chain):
            expected = expected @ local[:, k]
        assert np.abs(world[:, j] - expected).max() < 1e-12


def test_parents_first_order_and_cycle() -> None:
    # 0's parent is 2, 2's parent is 1 (root).
    order = parents_first_order([2, -1, 1, 0])
    assert order == [1, 2, 0, 3]
    with pytest.raises(CapfitError) as err:
        parents_first_order([1, 0])
    assert err.value.code == "SKIN_SKELETON_CYCLE"


@pytest.mark.parametrize("name", ["1abc", "mixamorig:Hips", "a b", "", "é", "_x", "Bone.001",
                                  "thigh.l", "b_Root_00", "名前"])
def test_valid_identifier_matches_tf(name: str) -> None:
    from pxr import Tf

    assert valid_identifier(name) == Tf.MakeValidIdentifier(name)


def test_joint_paths_unique_among_siblings() -> None:
    paths = joint_paths(["Root", "a:b", "a_b", "a.b", ""], [-1, 0, 0, 0, 1])
    assert paths == ["Root", "Root/a_b", "Root/a_b_1", "Root/a_b_2", "Root/a_b/joint_4"]


def test_build_skeleton_reorders_and_derives_missing_bind() -> None:
    names = ["Hand", "Root", "Arm"]
    parents = [2, -1, 1]
    rest = np.tile(np.eye(4), (3, 1, 1))
    rest[:, 0, 3] = [1.0, 5.0, 2.0]
    bind = np.tile(np.eye(4), (3, 1, 1))
    bind[1, 0, 3] = 5.0
    bind[2, 0, 3] = 7.5  # differs from rest (7.0): must be kept
    skel, new_index, notes = build_skeleton(names, parents, rest, bind, np.array([False, True, True]))
    assert skel.names == ["Root", "Arm", "Hand"]
    assert list(skel.parents) == [-1, 0, 1]
    assert list(new_index) == [2, 0, 1]
    assert skel.paths == ["Root", "Root/Arm", "Root/Arm/Hand"]
    assert skel.bind_world[:, 0, 3].tolist() == [5.0, 7.5, 8.5]
    assert [n.code for n in notes] == ["SKIN_MISSING_BIND_TRANSFORM"]


def _bad(rig, **mesh_changes):
    mesh = replace(rig.meshes[0], **mesh_changes)
    return replace(rig, meshes=[mesh])


def test_validate_rig_codes() -> None:
    rig = make_humanoid().rig
    mesh = rig.meshes[0]
    pts = mesh.points.copy()
    pts[5, 1] = np.nan
    cases = {
        "IMPORT_NON_FINITE": _bad(rig, points=pts),
        "SKIN_JOINT_INDEX_OUT_OF_RANGE": _bad(
            rig, joint_indices=np.where(np.arange(mesh.vertex_count)[:, None] == 3, 999,
                                        mesh.joint_indices).astype(np.int32)),
        "SKIN_NEGATIVE_WEIGHT": _bad(rig, joint_weights=mesh.joint_weights - 0.5),
        "SKIN_ZERO_WEIGHTS": _bad(rig, joint_weights=mesh.joint_weights * 0),
        "SKIN_INFLUENCE_SHAPE": _bad(rig, joint_weights=mesh.joint_weights[:10]),
        "SKIN_NO_SKINNED_MESH": replace(rig, meshes=[]),
    }
    for code, bad in cases.items():
        with pytest.raises(CapfitError) as err:
            validate_rig(bad)
        assert err.value.code == code
        assert err.value.issue.pointer or code == "SKIN_NO_SKINNED_MESH"


def test_validate_rig_renormalizes_and_notes() -> None:
    rig = make_humanoid().rig
    mesh = rig.meshes[0]
    out = validate_rig(_bad(rig, joint_weights=mesh.joint_weights * 2))
    assert np.allclose(out.meshes[0].joint_weights.sum(axis=1), 1)
    assert [n.code for n in out.notes] == ["SKIN_WEIGHTS_NOT_NORMALIZED"]


@settings(max_examples=20, deadline=None)
@given(st.sampled_from([0.01, 0.1, 2.54, 100.0]))
def test_normalize_unit_scale_moves_scale_to_units(scale: float) -> None:
    """A rig whose joints all carry scale s (an Armature at 0.01) skins identically after."""
    base = make_humanoid(frames=5).rig
    s_mat = np.diag([scale, scale, scale, 1.0])
    skel = base.skeleton
    rest = skel.rest_local.copy()
    roots = skel.parents < 0
    rest[roots] = s_mat @ rest[roots]
    anim = base.animations[0]
    t, sc = anim.translations.copy(), anim.scales.copy()
    t[:, roots] *= scale
    sc[:, roots] *= scale
    scaled = replace(
        base,
        skeleton=replace(skel, bind_world=s_mat @ skel.bind_world, rest_local=rest),
        meshes=[replace(m, geom_bind=s_mat @ m.geom_bind) for m in base.meshes],
        animations=[replace(anim, translations=t, scales=sc)],
    )
    out = normalize_unit_scale(scaled)
    assert out.meters_per_unit == pytest.approx(scale)
    assert np.allclose(tf.uniform_scale_of(out.skeleton.bind_world), 1.0)
    assert np.allclose(out.animations[0].scales, 1.0)
    for frame in (0, 3):
        w_scaled = scaled.animations[0].world_matrices(skel.parents)[frame]
        w_out = out.animations[0].world_matrices(skel.parents)[frame]
        before = skin_points(scaled.meshes[0], scaled.skeleton, w_scaled)
        after = skin_points(out.meshes[0], out.skeleton, w_out) * scale
        assert np.abs(before - after).max() < 1e-9


@pytest.mark.parametrize(("jitter", "folded"), [(2.2e-5, True), (1e-3, False)])
def test_normalize_unit_scale_takes_float32_noise_as_one_scale(jitter: float, folded: bool
                                                                ) -> None:
    """quaternius_AnimatedHuman.fbx's joints carry its armature's 69.18 with 4.4e-5 of noise;
    left in the root joint, Blender's USD importer plays the rig 53 % of its height off."""
    base = make_humanoid(frames=3).rig
    skel = base.skeleton
    scale = 69.18
    noise = 1 + jitter * np.linspace(-1, 1, skel.joint_count)
    bind = skel.bind_world.copy()
    bind[:, :3, :3] *= (scale * noise)[:, None, None]
    bind[:, :3, 3] *= scale
    rest = skel.rest_local.copy()
    roots = skel.parents < 0
    rest[roots] = np.diag([scale, scale, scale, 1.0]) @ rest[roots]
    anim = base.animations[0]
    t, sc = anim.translations.copy(), anim.scales.copy()
    t[:, roots] *= scale
    sc[:, roots] *= scale
    scaled = replace(base, skeleton=replace(skel, bind_world=bind, rest_local=rest),
                     meshes=[replace(m, geom_bind=np.diag([scale] * 3 + [1.0]) @ m.geom_bind)
                             for m in base.meshes],
                     animations=[replace(anim, translations=t, scales=sc)])
    out = normalize_unit_scale(scaled)
    assert (out is not scaled) is folded
    if folded:
        assert out.meters_per_unit == pytest.approx(scale, rel=1e-4)
        assert np.allclose(out.animations[0].scales, 1.0, rtol=1e-4)


def test_normalize_unit_scale_leaves_unit_rig_alone() -> None:
    rig = make_humanoid().rig
    assert normalize_unit_scale(rig) is rig


def test_synthetic_rig_skins_to_bind_at_rest() -> None:
    rig = validate_rig(make_humanoid().rig)
    world = rig.animations[0].world_matrices(rig.skeleton.parents)
    assert np.abs(skin_points(rig.meshes[0], rig.skeleton, world[0])
                  - rig.meshes[0].bind_points()).max() < 1e-12
    assert rig.height() == pytest.approx(1.82, abs=0.02)


def test_distinct_poses_are_bit_for_bit_and_keep_the_first_frame() -> None:
    pose = np.tile(np.eye(4), (3, 1, 1))
    other = pose.copy()
    other[1, 0, 3] = 1.0
    nudged = pose.copy()
    nudged[2, 1, 3] = np.nextafter(0.0, 1.0)  # one ulp away is another pose
    world = np.stack([pose, other, pose, nudged, other, pose])
    poses, pose_of = tf.distinct_poses(world)
    assert poses.tolist() == [0, 1, 3]
    assert pose_of.tolist() == [0, 1, 0, 2, 1, 0]
    assert (world[poses[pose_of]] == world).all()
    empty, none = tf.distinct_poses(np.zeros((0, 3, 4, 4)))
    assert len(empty) == 0 and len(none) == 0
