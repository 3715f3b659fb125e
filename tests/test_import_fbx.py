"""FBX importer on the real rigs in ../shared/rigs, checked against ufbx's own evaluation.

The reference numbers come from ufbx itself (cluster ``bind_to_world``, ``node_to_world``,
``evaluate_scene(..., evaluate_skinning=True)``), computed in a forked child process
(:func:`worker.exchange.sandbox.run_isolated`): the bindings can crash, and evaluated scenes
must be pinned (leaked), so none of that happens in the pytest process.
"""

from __future__ import annotations

import json
import pickle
import random
import re
from dataclasses import fields, is_dataclass
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.support import SHARED_RIGS, shared_rig, shared_rigs_with_suffix
from worker.core.limits import Limits
from worker.core.rig import Rig
from worker.core.skinning import skin_points
from worker.exchange import load_rig
from worker.exchange.sandbox import run_isolated
from worker.issues import CapfitError

FBX_FILES = shared_rigs_with_suffix(".fbx")
FRAMES_PER_CLIP = 3  # first, middle, last


def _manifest() -> dict[str, dict[str, Any]]:
    path = SHARED_RIGS / "manifest.json"
    return {e["file"]: e for e in json.loads(path.read_text())} if path.exists() else {}


@cache
def _rig(name: str, path: Path | None = None) -> Rig:
    """The imported rig of a shared file, or of an edited copy at ``path``."""
    return load_rig(path or shared_rig(name))


def _clip_frames(rig: Rig) -> list[tuple[str, list[int]]]:
    """Sample indices (first, middle, last) of every clip."""
    out = []
    for anim in rig.animations:
        n = anim.frame_count
        out.append((anim.name, sorted({0, n // 2, n - 1})[:FRAMES_PER_CLIP]))
    return out


def _ufbx_reference(path: Path, clips: list[tuple[str, list[float]]]) -> dict[str, Any]:
    """Runs in a child: what ufbx itself says about the scene (plain numpy only)."""
    import ufbx

    from worker.exchange import _ufbx_safe as us

    scene = us.load_scene(path)
    nodes = [scene.nodes[i] for i in range(len(scene.nodes))]
    ref: dict[str, Any] = {"rest_world": {}, "bind": {}, "skins": {}, "frames": {}}
    for node in nodes:
        ref["rest_world"][node.name] = us.matrix(node.node_to_world)
    meshes, rigid = [], []
    for i in range(len(scene.meshes)):
        mesh = scene.meshes[i]
        node = mesh.instances[0]
        name = node.name or mesh.name or f"mesh_{i}"
        if not len(mesh.skin_deformers):
            rigid.append((i, name))
            continue
        skin = mesh.skin_deformers[0]
        clusters = [skin.clusters[k] for k in range(len(skin.clusters))]
        for cluster in clusters:
            ref["bind"].setdefault(cluster.bone_node.name, us.matrix(cluster.bind_to_world))
        ref["skins"][name] = skin.skinning_method.name
        cluster_data = [(us.array(c.vertices, np.int64), us.array(c.weights)) for c in clusters]
        meshes.append((i, name, cluster_data))
    for stack_name, times in clips:
        stack = next(scene.anim_stacks[k] for k in range(len(scene.anim_stacks))
                     if scene.anim_stacks[k].name == stack_name)
        for t in times:
            evaluated = ufbx.evaluate_scene(scene, stack.anim, float(t), evaluate_skinning=True)
            us.pin_elements(evaluated)
            frame: dict[str, Any] = {"world": {}, "skinned": {}, "lbs": {}, "rigid": {}}
            for i, name in rigid:  # an unskinned mesh moves with its node
                mesh = evaluated.meshes[i]
                g = us.matrix(mesh.instances[0].geometry_to_world)
                frame["rigid"][name] = us.array(mesh.vertices, np.float64, 3) @ g[:3, :3].T + g[:3, 3]
            for node in (evaluated.nodes[k] for k in range(len(evaluated.nodes))):
                frame["world"][node.name] = us.matrix(node.node_to_world)
            for i, name, cluster_data in meshes:
                mesh = evaluated.meshes[i]
                points = us.array(mesh.skinned_position.values, np.float64, 3)
                if mesh.skinned_is_local:
                    g = us.matrix(mesh.instances[0].geometry_to_world)
                    points = points @ g[:3, :3].T + g[:3, 3]
                frame["skinned"][name] = points
                # Linear blend from ufbx's own per-cluster skinning matrices (bone world at t
                # @ geometry_to_bone): the reference for dual-quaternion skins.
                skin = mesh.skin_deformers[0]
                rest = us.array(mesh.vertices, np.float64, 3)
                total = np.zeros((len(rest), 3))
                weight_sum = np.zeros(len(rest))
                for k, (vertices, weights) in enumerate(cluster_data):
                    m = us.matrix(skin.clusters[k].geometry_to_world)
                    total[vertices] += weights[:, None] * (rest[vertices] @ m[:3, :3].T + m[:3, 3])
                    np.add.at(weight_sum, vertices, weights)
                frame["lbs"][name] = total / np.where(weight_sum > 0, weight_sum, 1.0)[:, None]
            ref["frames"][(stack_name, float(t))] = frame
    return ref


@cache
def _reference(name: str, path: Path | None = None) -> dict[str, Any]:
    rig = _rig(name, path)
    clips = []
    for anim in rig.animations:
        frames = dict(_clip_frames(rig))[anim.name]
        clips.append((anim.name, [(anim.start_frame + i) / anim.fps for i in frames]))
    result: dict[str, Any] = run_isolated(_ufbx_reference, path or shared_rig(name), clips,
                                          timeout=120)
    return result


def _tolerance(rig: Rig, relative: float) -> float:
    return relative * rig.height()


# --------------------------------------------------------------------------------------------
# Every file imports, with the counts of the manifest
# --------------------------------------------------------------------------------------------


@pytest.mark.shared
@pytest.mark.parametrize("name", FBX_FILES)
def test_imports_with_manifest_counts(name: str) -> None:
    rig = _rig(name)
    entry = _manifest()[name]
    assert rig.source_format == "fbx" and rig.up_axis == "Y" and rig.meters_per_unit == 1.0
    assert rig.source_app, "exporter not recorded"
    assert rig.skeleton.joint_count == entry["skeleton_nodes"]
    assert sum(m.vertex_count for m in rig.meshes) == entry["vertices"]
    assert len(rig.meshes) == entry["skinned_meshes"]
    assert len(rig.animations) == len(entry["animations"])
    short = sorted(re.split(r"[|/:]", a)[-1] for a in entry["animations"])
    assert sorted(re.split(r"[|/:]", a.name)[-1] for a in rig.animations) == short
    nonzero = max(int((m.joint_weights > 0).sum(axis=1).max()) for m in rig.meshes)
    assert nonzero == entry["max_influences"]
    for anim in rig.animations:
        assert anim.frame_count >= 1 and anim.fps > 0
        assert anim.translations.shape == (anim.frame_count, rig.skeleton.joint_count, 3)
        assert np.allclose(np.linalg.norm(anim.rotations, axis=-1), 1.0)
    # A person is 1-6 m tall here; a unit mistake would be off by 100.
    assert 0.01 < rig.height() < 30.0


@pytest.mark.shared
def test_original_names_and_meshes_are_kept() -> None:
    ybot = _rig("mixamo_ybot.fbx")
    assert "mixamorig:Hips" in ybot.skeleton.names
    assert [m.name for m in ybot.meshes] == ["Alpha_Surface", "Alpha_Joints"]
    assert ybot.source_app.startswith("mixamo.com")
    anim_lab = _rig("AnimLabSimpleMale.fbx")
    assert "Model:Hips" in anim_lab.skeleton.names
    stego = _rig("quaternius_Stegosaurus.fbx")
    assert stego.meshes[0].influences_per_vertex >= 14


@pytest.mark.shared
@pytest.mark.parametrize("name", FBX_FILES)
def test_rig_is_plain_picklable_data(name: str) -> None:
    rig = _rig(name)

    def walk(value: Any) -> None:
        assert "ufbx" not in type(value).__module__, f"ufbx object {type(value)} in the rig"
        if is_dataclass(value):
            for f in fields(value):
                walk(getattr(value, f.name))
        elif isinstance(value, list | tuple):
            for item in value:
                walk(item)
        elif isinstance(value, dict):
            for item in value.values():
                walk(item)

    walk(rig)
    again = pickle.loads(pickle.dumps(rig))
    assert np.array_equal(again.skeleton.bind_world, rig.skeleton.bind_world)


# --------------------------------------------------------------------------------------------
# Bind and rest transforms against ufbx
# --------------------------------------------------------------------------------------------


@pytest.mark.shared
@pytest.mark.parametrize("name", FBX_FILES)
def test_bind_and_rest_match_ufbx(name: str) -> None:
    rig, ref = _rig(name), _reference(name)
    skel = rig.skeleton
    tol = _tolerance(rig, 1e-6)
    clustered = [skel.index(n) for n in ref["bind"]]
    assert clustered, "no skin cluster bones"
    expected = np.stack([ref["bind"][n] for n in ref["bind"]])
    assert np.abs(skel.bind_world[clustered] - expected).max() <= tol
    rest_world = skel.rest_world()
    expected_rest = np.stack([ref["rest_world"][n] for n in skel.names])
    assert np.abs(rest_world - expected_rest).max() <= tol
    # Joints without a cluster: bind = parent's bind @ rest local (roots: rest world).
    for j in sorted(set(range(skel.joint_count)) - set(clustered)):
        p = int(skel.parents[j])
        derived = skel.rest_local[j] if p < 0 else skel.bind_world[p] @ skel.rest_local[j]
        assert np.abs(skel.bind_world[j] - derived).max() <= tol, skel.names[j]


@pytest.mark.shared
@pytest.mark.parametrize("name", FBX_FILES)
def test_bind_pose_skinning_is_identity(name: str) -> None:
    rig = _rig(name)
    for mesh in rig.meshes:
        skinned = skin_points(mesh, rig.skeleton, rig.skeleton.bind_world)
        assert np.abs(skinned - mesh.bind_points()).max() <= _tolerance(rig, 1e-9)


# --------------------------------------------------------------------------------------------
# Animation and skinning against ufbx's evaluate_scene
# --------------------------------------------------------------------------------------------


def _frame_errors(name: str, path: Path | None = None) -> tuple[float, float]:
    """(max joint world error, max skinned point error) over the sampled frames, in rig units."""
    rig, ref = _rig(name, path), _reference(name, path)
    skel = rig.skeleton
    joint_error = skin_error = 0.0
    for anim in rig.animations:
        frames = dict(_clip_frames(rig))[anim.name]
        world = anim.world_matrices(skel.parents, frames)
        for row, i in enumerate(frames):
            frame = ref["frames"][(anim.name, (anim.start_frame + i) / anim.fps)]
            expected = np.stack([frame["world"][n] for n in skel.names])
            joint_error = max(joint_error, float(np.abs(world[row] - expected).max()))
            for mesh in rig.meshes:
                points = skin_points(mesh, skel, world[row])
                if mesh.rigid_joint is not None:
                    target = frame["rigid"][mesh.name]
                else:
                    linear = ref["skins"][mesh.name] in ("LINEAR", "RIGID")
                    target = frame["skinned" if linear else "lbs"][mesh.name]
                skin_error = max(skin_error, float(np.linalg.norm(points - target, axis=1).max()))
    return joint_error, skin_error


@pytest.mark.shared
@pytest.mark.parametrize("name", FBX_FILES)
def test_animation_and_skinning_match_ufbx(name: str) -> None:
    rig = _rig(name)
    if not rig.animations:
        pytest.skip(f"{name} has no animation")
    joint_error, skin_error = _frame_errors(name)
    assert joint_error <= _tolerance(rig, 1e-6), f"joint world off by {joint_error:.3g}"
    assert skin_error <= _tolerance(rig, 1e-4), f"skinned points off by {skin_error:.3g}"


@pytest.mark.shared
def test_linear_reference_agrees_with_ufbx_skinning() -> None:
    """The per-cluster LBS reference (used for DQ skins) equals ufbx's skinning where linear."""
    ref = _reference("quaternius_Stegosaurus.fbx")
    for frame in ref["frames"].values():
        for name, points in frame["skinned"].items():
            assert np.abs(points - frame["lbs"][name]).max() < 1e-6


# --------------------------------------------------------------------------------------------
# Bad input: coded errors, never a traceback or a crash of this process
# --------------------------------------------------------------------------------------------


def _code(path: Path, limits: Limits | None = None) -> CapfitError:
    with pytest.raises(CapfitError) as info:
        load_rig(path, limits)
    assert info.value.issue.file == str(path)
    return info.value


@pytest.mark.shared
@pytest.mark.parametrize("source", ["ufbx_maya_kenney_character_7700_binary.fbx",
                                    "ufbx_maya_transformed_skin_6100_binary.fbx"])
def test_truncated_binary(tmp_path: Path, source: str) -> None:
    data = shared_rig(source).read_bytes()
    for cut in (10, 26, 100, len(data) // 4, len(data) // 2, 3 * len(data) // 4):
        path = tmp_path / f"cut_{cut}.fbx"
        path.write_bytes(data[:cut])
        err = _code(path)
        assert err.code == "IMPORT_TRUNCATED", (cut, str(err))
        assert err.issue.pointer, "no place given"


@pytest.mark.shared
def test_truncated_ascii(tmp_path: Path) -> None:
    data = shared_rig("ufbx_maya_dq_weights_7500_ascii.fbx").read_bytes()
    for cut in (len(data) // 3, 2 * len(data) // 3):
        path = tmp_path / f"cut_{cut}.fbx"
        path.write_bytes(data[:cut])
        err = _code(path)
        assert err.code == "IMPORT_TRUNCATED", str(err)
        assert err.issue.pointer.startswith("line ")
    # Cut exactly between two sections: every block is closed, but the scene is incomplete.
    path = tmp_path / "no_connections.fbx"
    path.write_bytes(data[:data.index(b"\nConnections:")])
    err = _code(path)
    assert err.code == "IMPORT_PARSE_FAILED" and "Connections" in err.issue.pointer


@pytest.mark.shared
def test_corrupt_compressed_array_is_located(tmp_path: Path) -> None:
    data = bytearray(shared_rig("ufbx_maya_kenney_character_7700_binary.fbx").read_bytes())
    at = data.index(b"Vertices")
    assert data[at + 8] == ord("d") and data[at + 13] == 1  # a zlib-compressed double array
    data[at + 8 + 13 + 40] ^= 0x55
    path = tmp_path / "flipped.fbx"
    path.write_bytes(bytes(data))
    err = _code(path)
    assert err.code == "IMPORT_PARSE_FAILED"
    assert "Objects/Geometry" in err.issue.pointer and "Vertices" in err.issue.pointer


@pytest.mark.shared
def test_random_bit_flips_never_escape(tmp_path: Path) -> None:
    """Each flipped copy either imports or fails with a coded error; nothing else happens."""
    data = shared_rig("ufbx_maya_transformed_skin_6100_binary.fbx").read_bytes()
    rnd = random.Random(20240)
    codes = []
    for k in range(24):
        flipped = bytearray(data)
        offset = rnd.randrange(len(flipped))
        flipped[offset] ^= 1 << rnd.randrange(8)
        path = tmp_path / f"flip_{k}.fbx"
        path.write_bytes(bytes(flipped))
        try:
            load_rig(path)
            codes.append("ok")
        except CapfitError as err:
            assert err.code.startswith(("IMPORT_", "SKIN_")), str(err)
            assert err.issue.file == str(path)
            codes.append(err.code)
    assert "IMPORT_PARSE_FAILED" in codes  # the sample does hit the structure


@pytest.mark.parametrize(("content", "what"), [
    (b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 8, "PNG"),
    (b"glTF\x02\x00\x00\x00" + bytes(64), "glTF"),
    (b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "neither binary nor ASCII FBX"),
])
def test_not_an_fbx(tmp_path: Path, content: bytes, what: str) -> None:
    path = tmp_path / "character.fbx"
    path.write_bytes(content)
    err = _code(path)
    assert err.code == "IMPORT_FORMAT_MISMATCH" and what in str(err)


def _edited_ascii(tmp_path: Path, pattern: bytes, name: str) -> Path:
    data = shared_rig("ufbx_maya_dq_weights_7500_ascii.fbx").read_bytes()
    edited = re.sub(pattern, rb"\1", data)
    assert edited != data
    path = tmp_path / name
    path.write_bytes(edited)
    return path


@pytest.mark.shared
def test_cluster_without_bone(tmp_path: Path) -> None:
    path = _edited_ascii(tmp_path, rb'(;Model::joint3, SubDeformer::\s*\n\s*)C: "OO",\d+,\d+',
                         "missing_bone.fbx")
    err = _code(path)
    assert err.code == "IMPORT_BAD_REFERENCE"
    assert "skin cluster" in err.issue.pointer and "pCube1" in err.issue.pointer


@pytest.mark.shared
def test_file_without_skin(tmp_path: Path) -> None:
    path = _edited_ascii(tmp_path, rb'(;Deformer::, Geometry::\s*\n\s*)C: "OO",\d+,\d+',
                         "no_skin.fbx")
    assert _code(path).code == "SKIN_NO_SKINNED_MESH"


@pytest.mark.shared
def test_unskinned_mesh_under_a_joint_is_rigid(tmp_path: Path) -> None:
    """The dq_weights cube without its skin, re-parented from the scene root to joint2."""
    data = shared_rig("ufbx_maya_dq_weights_7500_ascii.fbx").read_bytes()
    joint2 = re.search(rb';Model::joint2, Model::joint1\s*\n\s*C: "OO",(\d+),', data)
    assert joint2
    edited = re.sub(rb'(;Deformer::, Geometry::\s*\n\s*)C: "OO",\d+,\d+', rb"\1", data)
    edited = re.sub(rb'(;Model::pCube1, Model::RootNode\s*\n\s*C: "OO",\d+),0',
                    rb"\1," + joint2.group(1), edited)
    path = tmp_path / "rigid.fbx"
    path.write_bytes(edited)
    rig = _rig("rigid", path)
    (mesh,) = rig.meshes
    assert mesh.rigid_joint == rig.skeleton.index("joint2") and mesh.influences_per_vertex == 1
    joint_error, point_error = _frame_errors("rigid", path)
    assert joint_error <= _tolerance(rig, 1e-6)
    assert point_error <= _tolerance(rig, 1e-6), f"rigid mesh off by {point_error:.3g}"


@pytest.mark.shared
@pytest.mark.parametrize("limits", [Limits(max_joints=10), Limits(max_vertices=500),
                                    Limits(max_animation_samples=1000)])
def test_limits_are_checked(limits: Limits) -> None:
    err = _code(shared_rig("quaternius_AnimatedHuman.fbx"), limits)
    assert err.code == "IMPORT_LIMIT_EXCEEDED"


def _hammer_safe_wrapper(path: Path) -> int:
    """Runs in a child: repeated element access and array copies, as the loader does."""
    import gc

    from worker.exchange import _ufbx_safe as us

    scene = us.load_scene(path)
    copied = 0
    for _ in range(50):
        for i in range(len(scene.meshes)):
            mesh = scene.meshes[i]
            skin = mesh.skin_deformers[0]
            for k in range(len(skin.clusters)):
                cluster = skin.clusters[k]
                copied += len(us.array(cluster.weights)) + len(us.array(cluster.vertices))
            copied += len(us.array(mesh.vertices, width=3)) + len(us.array(mesh.faces, width=2))
        gc.collect()
    return copied


def _direct_and_binding_samples(path: Path, result_pointer: bool
                                ) -> tuple[list[str], int, int, bool]:
    """Runs in a child: (why the direct C call is refused, clips whose samples are bit for bit
    the binding's, clips sampled, whether ufbx wrote the samples in place). Without
    ``result_pointer`` the call returns its struct (as on a machine that passes the result
    pointer elsewhere)."""
    from worker.exchange import _ufbx_safe as us

    if not result_pointer:
        us._evaluator_into.cache_clear()
        us._HIDDEN_RESULT_POINTER = frozenset()
    scene = us.load_scene(path)
    nodes = [scene.nodes[i] for i in range(len(scene.nodes))]
    same = 0
    for i in range(len(scene.anim_stacks)):
        stack = scene.anim_stacks[i]
        times = np.linspace(stack.time_begin, stack.time_end, 7).tolist()
        direct = us.sample_local_transforms(stack.anim, nodes, times)
        binding = us._binding_samples(stack.anim, nodes, times).reshape(direct.shape)
        same += direct.tobytes() == binding.tobytes()
    in_place = us._evaluator_into() is not None
    return sorted(us._DIRECT_REFUSED), same, len(scene.anim_stacks), in_place


@pytest.mark.shared
@pytest.mark.parametrize("result_pointer", [True, False])
def test_direct_sampling_is_the_bindings_bit_for_bit(result_pointer: bool) -> None:
    """The sampler calls ufbx's C ``ufbx_evaluate_transform`` through ctypes (with pointers read
    out of the binding's wrappers): it must be used with the pinned binding, and give what the
    binding's ``evaluate_transform`` gives, written in place (x86-64) or returned."""
    import platform

    refused, same, clips, in_place = run_isolated(
        _direct_and_binding_samples, shared_rig("quaternius_AnimatedHuman.fbx"), result_pointer)
    assert refused == []
    assert same == clips > 1
    assert in_place == (result_pointer and platform.machine() in ("x86_64", "AMD64"))


def _sample_with_layout_unknown(path: Path) -> tuple[list[str], bool]:
    """Runs in a child: the binding's own function is used when the version is not known."""
    from worker.exchange import _ufbx_safe as us

    us._direct_evaluator.cache_clear()
    us._LAYOUT_KNOWN = frozenset()
    scene = us.load_scene(path)
    nodes = [scene.nodes[i] for i in range(len(scene.nodes))]
    stack = scene.anim_stacks[0]
    samples = us.sample_local_transforms(stack.anim, nodes, [0.0, 0.5])
    binding = us._binding_samples(stack.anim, nodes, [0.0, 0.5]).reshape(samples.shape)
    return sorted(us._DIRECT_REFUSED), samples.tobytes() == binding.tobytes()


@pytest.mark.shared
def test_unknown_binding_version_falls_back_to_the_binding() -> None:
    refused, same = run_isolated(_sample_with_layout_unknown,
                                 shared_rig("quaternius_Stegosaurus.fbx"))
    assert refused and "layout" in refused[0]
    assert same


def _index_lists_read_both_ways(layout_known: bool, paths: list[Path]) -> tuple[int, int, int]:
    """Runs in a child: (non-empty Uint32Lists read, read from their C arrays, equal to the
    binding's own items) over every mesh's polygon indices and every cluster's vertices of
    the FBX rigs at ``paths``."""
    from worker.exchange import _ufbx_safe as us

    if not layout_known:
        us._uint32_layout_known.cache_clear()
        us._LAYOUT_KNOWN = frozenset()
    lists = direct = same = 0
    for path in paths:
        scene = us.load_scene(path)
        for i in range(len(scene.meshes)):
            mesh = scene.meshes[i]
            found = [mesh.vertex_indices, mesh.vertex_position.indices]
            for k in range(len(mesh.skin_deformers)):
                clusters = mesh.skin_deformers[k].clusters
                found += [clusters[c].vertices for c in range(len(clusters))]
            for lst in (f for f in found if len(f)):
                lists += 1
                direct += us._uint32_values(lst, len(lst)) is not None
                copied = us.array(lst, np.int64)
                binding = np.fromiter(lst, dtype=np.int64, count=len(lst))
                same += copied.dtype == binding.dtype and copied.tobytes() == binding.tobytes()
    return lists, direct, same


@pytest.mark.shared
@pytest.mark.parametrize("layout_known", [True, False])
def test_index_lists_are_the_bindings(layout_known: bool) -> None:
    """``Uint32List`` has no buffer: with the binding whose layout was checked its C array is
    copied directly, otherwise item by item; both give the binding's values."""
    # The rigs found here: without ../shared the test skips (in the child, the skip would be
    # the child's failure).
    paths = [shared_rig(name) for name in FBX_FILES]
    lists, direct, same = run_isolated(_index_lists_read_both_ways, layout_known, paths,
                                       timeout=120)
    assert lists > 100 and same == lists
    assert direct == (lists if layout_known else 0)


@pytest.mark.shared
def test_safe_wrapper_survives_repeated_access() -> None:
    copied = run_isolated(_hammer_safe_wrapper, shared_rig("quaternius_Stegosaurus.fbx"))
    assert copied > 0


def test_influence_table_keeps_the_lexsort_order() -> None:
    """The per-vertex influence table sorts each vertex's influences by decreasing weight,
    ties in the order the clusters list them: what np.lexsort((-weights, vertices)) gave
    (the table is built without it now), bit for bit, with ties, signed zeros, NaN and
    infinite weights, unused vertices and empty clusters."""
    from worker.exchange.fbx import _influence_table

    def by_lexsort(count: int, vertex_parts: list[Any], joint_parts: list[Any],
                   weight_parts: list[Any]) -> tuple[np.ndarray, np.ndarray]:
        vertices, joints, weights = (np.concatenate(p) for p in
                                     (vertex_parts, joint_parts, weight_parts))
        order = np.lexsort((-weights, vertices))
        vertices, joints, weights = vertices[order], joints[order], weights[order]
        per_vertex = np.bincount(vertices, minlength=count)
        width = max(int(per_vertex.max(initial=0)), 1)
        rank = np.arange(len(vertices)) - (np.cumsum(per_vertex) - per_vertex)[vertices]
        table_joints = np.zeros((count, width), dtype=np.int32)
        table_weights = np.zeros((count, width))
        table_joints[vertices, rank] = joints
        table_weights[vertices, rank] = weights
        return table_joints, table_weights

    rng = np.random.default_rng(7)
    odd = np.array([0.0, -0.0, 0.5, 1.0, np.nan, 0.25, 1e-300, -1.0, np.inf, -np.inf])
    for trial in range(400):
        count = int(rng.integers(1, 300))
        vertex_parts, joint_parts, weight_parts = [], [], []
        for _ in range(int(rng.integers(1, 8))):
            vertices = rng.integers(0, count, int(rng.integers(0, 200)))
            if trial % 3 == 0:  # each cluster names a vertex once, as FBX clusters do
                vertices = np.unique(vertices)
            vertex_parts.append(vertices.astype(np.int64))
            joint_parts.append(np.full(len(vertices), int(rng.integers(0, 70))))
            weight_parts.append(rng.choice(odd, len(vertices)) if trial % 2 else
                                rng.random(len(vertices)).round(int(rng.integers(1, 4))))
        got = _influence_table(count, vertex_parts, joint_parts, weight_parts)
        want = by_lexsort(count, vertex_parts, joint_parts, weight_parts)
        pairs: list[tuple[np.ndarray, np.ndarray]] = [(got[0], want[0]), (got[1], want[1])]
        for a, b in pairs:
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
