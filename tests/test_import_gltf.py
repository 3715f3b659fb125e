"""glTF / GLB importer: real files, pygltflib cross-checks, independent skinning, bad input.

The references here are built independently of ``worker.exchange.gltf``: accessors are decoded
from pygltflib's parsed accessors/bufferViews with a few lines of numpy, node transforms and
animation samples are evaluated per node with plain scalar code, and skinning is done
directly in glTF terms (``world(joint) @ IBM @ p``, the skinned node's transform ignored).
"""

from __future__ import annotations

import base64
import copy
import json
import math
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pygltflib
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.conftest import SHARED_RIGS, shared_rig, shared_rigs_with_suffix
from worker.core import transforms as tf
from worker.core.limits import Limits
from worker.core.rig import Rig, validate_rig
from worker.core.skinning import skin_points
from worker.exchange import load_rig
from worker.exchange.glb_export import pack_glb
from worker.exchange.gltf.reader import read_glb, read_gltf, read_rig_bytes
from worker.exchange.gltf.sampling import choose_fps, sample_channel
from worker.issues import CapfitError

GLB_RIGS = shared_rigs_with_suffix(".glb", ".gltf")


# --------------------------------------------------------------------------------------------
# Independent reference: pygltflib parse + minimal numpy decode + scalar scene evaluation
# --------------------------------------------------------------------------------------------

DTYPES = {5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
SIZES = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}
DIVISOR = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}


class Reference:
    """One GLB as pygltflib parses it, evaluated with straightforward per-node code."""

    def __init__(self, path: Path) -> None:
        self.g = pygltflib.GLTF2().load(str(path))
        if self.g.binary_blob() is None:  # .gltf: external / data-URI buffers into one blob
            self.g.convert_buffers(pygltflib.BufferFormat.BINARYBLOB)
        self.blob = self.g.binary_blob()
        self.parent = {c: i for i, n in enumerate(self.g.nodes) for c in (n.children or [])}

    def accessor(self, index: int) -> np.ndarray:
        """float64 (normalized applied) or int64, shape (count, components)."""
        acc = self.g.accessors[index]
        assert acc.sparse is None, "reference decode does not do sparse"
        view = self.g.bufferViews[acc.bufferView]
        dtype = np.dtype(DTYPES[acc.componentType])
        n = SIZES[acc.type]
        stride = view.byteStride or n * dtype.itemsize
        start = (view.byteOffset or 0) + (acc.byteOffset or 0)
        raw = np.ndarray((acc.count, n), dtype=dtype, buffer=self.blob, offset=start,
                         strides=(stride, dtype.itemsize))
        if acc.normalized:
            return raw.astype(np.float64) / DIVISOR[acc.componentType]
        return raw.astype(np.float64 if acc.componentType == 5126 else np.int64)

    def ibms(self, skin: int) -> np.ndarray:
        flat = self.accessor(self.g.skins[skin].inverseBindMatrices)
        return np.array([m.reshape(4, 4).T for m in flat])  # column-major in the file

    def joint_name(self, node: int) -> str:
        return self.g.nodes[node].name or f"joint_{node}"

    def node_trs(self, node: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | np.ndarray:
        n = self.g.nodes[node]
        if n.matrix is not None:
            return np.array(n.matrix, dtype=np.float64).reshape(4, 4).T
        return (np.array(n.translation or [0, 0, 0], dtype=np.float64),
                np.array(n.rotation or [0, 0, 0, 1], dtype=np.float64),
                np.array(n.scale or [1, 1, 1], dtype=np.float64))

    def world(self, pose: dict[int, dict[str, np.ndarray]] | None = None) -> dict[int, np.ndarray]:
        """World matrix of every node; ``pose[node][path]`` overrides the node's TRS."""
        pose = pose or {}
        local = {}
        for i in range(len(self.g.nodes)):
            base = self.node_trs(i)
            if isinstance(base, np.ndarray) and i not in pose:
                local[i] = base
                continue
            if isinstance(base, np.ndarray):
                base = tf.decompose_trs(base)
            t, r, s = base
            over = pose.get(i, {})
            local[i] = trs_matrix(over.get("translation", t), over.get("rotation", r),
                                  over.get("scale", s))
        world: dict[int, np.ndarray] = {}

        def get(i: int) -> np.ndarray:
            if i not in world:
                p = self.parent.get(i)
                world[i] = local[i] if p is None else get(p) @ local[i]
            return world[i]

        for i in range(len(self.g.nodes)):
            get(i)
        return world

    def pose_at(self, anim_index: int, t: float) -> dict[int, dict[str, np.ndarray]]:
        anim = self.g.animations[anim_index]
        pose: dict[int, dict[str, np.ndarray]] = {}
        for ch in anim.channels:
            if ch.target.path not in ("translation", "rotation", "scale"):
                continue
            sampler = anim.samplers[ch.sampler]
            times = self.accessor(sampler.input)[:, 0]
            values = self.accessor(sampler.output)
            pose.setdefault(ch.target.node, {})[ch.target.path] = scalar_sample(
                times, values, sampler.interpolation or "LINEAR", ch.target.path, t)
        return pose

    def skinned_primitives(self) -> list[tuple[int, dict[str, int]]]:
        out = []
        for i, n in enumerate(self.g.nodes):
            if n.mesh is not None and n.skin is not None:
                for prim in self.g.meshes[n.mesh].primitives:
                    out.append((i, json.loads(prim.attributes.to_json())))
        return out

    def influences(self, attrs: dict[str, int]) -> tuple[np.ndarray, np.ndarray]:
        sets = sorted(int(k.split("_")[1]) for k, v in attrs.items()
                      if k.startswith("JOINTS_") and v is not None)
        joints = np.concatenate([self.accessor(attrs[f"JOINTS_{k}"]) for k in sets], axis=1)
        weights = np.concatenate([self.accessor(attrs[f"WEIGHTS_{k}"]) for k in sets], axis=1)
        return joints, weights

    def skin(self, node: int, attrs: dict[str, int], world: dict[int, np.ndarray]) -> np.ndarray:
        """glTF skinning of one primitive: sum_i w_i world(joint_i) IBM_i p (weights renormalized,
        as the importer does)."""
        skin_index = self.g.nodes[node].skin
        skin = self.g.skins[skin_index]
        mats = np.array([world[j] @ ibm for j, ibm in zip(skin.joints, self.ibms(skin_index),
                                                           strict=True)])
        pts = self.accessor(attrs["POSITION"])
        joints, weights = self.influences(attrs)
        weights = weights / weights.sum(axis=1, keepdims=True)
        homog = np.concatenate([pts, np.ones((len(pts), 1))], axis=1)
        out = np.zeros((len(pts), 3))
        for c in range(joints.shape[1]):
            out += weights[:, c:c + 1] * np.einsum("nij,nj->ni", mats[joints[:, c]], homog)[:, :3]
        return out


def ancestors(ref: Reference, node: int) -> list[int]:
    chain = []
    while node in ref.parent:
        node = ref.parent[node]
        chain.append(node)
    return chain


def trs_matrix(t: np.ndarray, r: np.ndarray, s: np.ndarray) -> np.ndarray:
    """T @ R @ S written out (not tf.compose_trs), quaternion (x, y, z, w)."""
    x, y, z, w = np.asarray(r, dtype=np.float64) / np.linalg.norm(r)
    rot = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = np.eye(4)
    m[:3, :3] = rot * np.asarray(s, dtype=np.float64)[None, :]
    m[:3, 3] = t
    return m


def scalar_sample(times: np.ndarray, values: np.ndarray, interp: str, path: str,
                  t: float) -> np.ndarray:
    """The glTF 2.0 sampler definitions (Appendix C), one time at a time."""
    if interp == "CUBICSPLINE":
        a, v, b = values[0::3], values[1::3], values[2::3]
    else:
        v = values

    def unit(q: np.ndarray) -> np.ndarray:
        return q / np.linalg.norm(q) if path == "rotation" else q

    if t <= times[0] or len(times) == 1:
        return unit(v[0])
    if t >= times[-1]:
        return unit(v[-1])
    k = max(i for i in range(len(times) - 1) if times[i] <= t)
    td = times[k + 1] - times[k]
    s = (t - times[k]) / td
    if interp == "STEP":
        return unit(v[k])
    if interp == "CUBICSPLINE":
        p = ((2 * s**3 - 3 * s**2 + 1) * v[k] + td * (s**3 - 2 * s**2 + s) * b[k]
             + (-2 * s**3 + 3 * s**2) * v[k + 1] + td * (s**3 - s**2) * a[k + 1])
        return unit(p)
    if path != "rotation":
        return v[k] + s * (v[k + 1] - v[k])
    q0, q1 = unit(v[k]), unit(v[k + 1])
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 1 - 1e-12:
        return unit(q0 + s * (q1 - q0))
    ang = math.acos(min(d, 1.0))
    return unit((math.sin((1 - s) * ang) * q0 + math.sin(s * ang) * q1) / math.sin(ang))


def manifest_entry(name: str) -> dict[str, Any]:
    entries = json.loads((SHARED_RIGS / "manifest.json").read_text())
    return next(e for e in entries if e["file"] == name)


def match_meshes(rig: Rig, ref: Reference) -> list[tuple[int, int, dict[str, int]]]:
    """(rig mesh index, node, attributes) by identical POSITION data."""
    pairs = []
    prims = ref.skinned_primitives()
    for m, mesh in enumerate(rig.meshes):
        hits = [(n, a) for n, a in prims if np.array_equal(ref.accessor(a["POSITION"]), mesh.points)]
        assert hits, f"mesh {mesh.name} matches no skinned primitive"
        pairs.append((m, *hits[0]))
    return pairs


# --------------------------------------------------------------------------------------------
# The shared rigs
# --------------------------------------------------------------------------------------------


@pytest.mark.shared
@pytest.mark.parametrize("name", GLB_RIGS)
def test_shared_rig_imports_with_manifest_counts(name: str) -> None:
    path = shared_rig(name)
    rig = load_rig(path)
    entry = manifest_entry(name)
    assert rig.source_format == path.suffix[1:]
    assert rig.up_axis == "Y" and rig.meters_per_unit == 1.0
    if entry.get("creator"):
        assert rig.source_app == entry["creator"]
    assert rig.skeleton.joint_count == int(entry["joints_skinned"])
    assert sum(m.vertex_count for m in rig.meshes) == entry["skinned_vertices"]
    assert len(rig.meshes) >= entry["skinned_meshes"]
    nonzero = max(int((m.joint_weights > 0).sum(axis=1).max()) for m in rig.meshes)
    assert nonzero == entry["max_influences"]
    # All influences are kept: k is the largest influence count, nothing pruned.
    assert max(m.influences_per_vertex for m in rig.meshes) == entry["max_influences"]
    names = entry["animations"] if isinstance(entry["animations"], list) else []
    assert [a.name for a in rig.animations] == [n or f"animation_{i}" for i, n in enumerate(names)]
    for anim in rig.animations:
        assert anim.translations.shape == (anim.frame_count, rig.skeleton.joint_count, 3)
        assert 24 <= anim.fps <= 120 and anim.frame_count >= 2
    assert all(m.face_vertex_counts.size > 0 for m in rig.meshes)
    assert len(set(rig.skeleton.names)) == rig.skeleton.joint_count
    # The assimp quad is 200 m across: its Armature matrix scales by 100 (Blender agrees).
    assert 0.5 < rig.height() < 300


@pytest.mark.shared
def test_unnamed_joints_get_node_index_names() -> None:
    rig = load_rig(shared_rig("CesiumMan.glb"))
    ref = Reference(shared_rig("CesiumMan.glb"))
    expected = {f"joint_{j}" for j in ref.g.skins[0].joints}
    assert all(ref.g.nodes[j].name is None for j in ref.g.skins[0].joints)
    assert set(rig.skeleton.names) == expected


@pytest.mark.shared
@pytest.mark.parametrize("name", GLB_RIGS)
def test_accessors_match_pygltflib(name: str) -> None:
    """Every array the importer reads equals pygltflib's accessor/bufferView decoding."""
    path = shared_rig(name)
    ref = Reference(path)
    read = read_glb if path.suffix.lower() == ".glb" else read_gltf
    reader = read(path.read_bytes(), path.parent)
    checked = 0
    for _node, attrs in ref.skinned_primitives():
        for key, index in attrs.items():
            if index is None or not (key == "POSITION" or key.startswith(("JOINTS_", "WEIGHTS_"))):
                continue
            expected = ref.accessor(index)
            if key.startswith("JOINTS_"):
                got = reader.ints(index, key, ("VEC4",), (5121, 5123))
            else:
                got = reader.floats(index, key, (ref.g.accessors[index].type,))
            np.testing.assert_array_equal(got, expected, err_msg=f"{name} {key}")
            checked += 1
    for skin in ref.g.skins:
        np.testing.assert_array_equal(reader.floats(skin.inverseBindMatrices, "ibm", ("MAT4",)),
                                      ref.accessor(skin.inverseBindMatrices))
        checked += 1
    for anim in ref.g.animations:
        for sampler in anim.samplers:
            for index in (sampler.input, sampler.output):
                kind = ref.g.accessors[index].type
                np.testing.assert_array_equal(reader.floats(index, "anim", (kind,)),
                                              ref.accessor(index))
                checked += 1
    assert checked >= 4


@pytest.mark.shared
@pytest.mark.parametrize("name", GLB_RIGS)
def test_rig_matches_pygltflib_skin_data(name: str) -> None:
    """Names, bind transforms (inverse IBMs placed where the rest pose puts the skin's root),
    points and per-vertex influences vs pygltflib."""
    path = shared_rig(name)
    rig = load_rig(path)
    ref = Reference(path)
    skel = rig.skeleton
    world = ref.world()
    anchors = {}
    for s, skin in enumerate(ref.g.skins):
        ibms = ref.ibms(s)
        # The spec's skinning matrix world(root) @ IBM(root) of the root joints at rest (they
        # agree in these files): the ancestors the IBMs leave out (CesiumMan's Z-up matrix, the
        # quad's Armature at scale 100), identity where the IBMs include them.
        roots = [k for k, n in enumerate(skin.joints)
                 if not set(ancestors(ref, n)) & set(skin.joints)]
        at_rest = [world[skin.joints[k]] @ ibms[k] for k in roots]
        anchor = at_rest[0] if np.abs(at_rest[0] - np.eye(4)).max() > 1e-5 else np.eye(4)
        size = max(1.0, float(np.abs(anchor).max()))
        for m in at_rest:
            np.testing.assert_allclose(m, anchor, atol=2e-5 * size)
        anchors[s] = anchor
        for node, ibm in zip(skin.joints, ibms, strict=True):
            j = skel.index(ref.joint_name(node))
            np.testing.assert_allclose(skel.bind_world[j] @ ibm, anchor, atol=1e-9 * size)
    for m, node, attrs in match_meshes(rig, ref):
        mesh = rig.meshes[m]
        joints, weights = ref.influences(attrs)
        weights = weights / weights.sum(axis=1, keepdims=True)
        skin_joints = ref.g.skins[ref.g.nodes[node].skin].joints
        to_skel = np.array([skel.index(ref.joint_name(n)) for n in skin_joints])
        dense_ref = np.zeros((mesh.vertex_count, skel.joint_count))
        dense_rig = np.zeros_like(dense_ref)
        rows = np.arange(mesh.vertex_count)
        for c in range(joints.shape[1]):
            np.add.at(dense_ref, (rows, to_skel[joints[:, c]]), weights[:, c])
        for c in range(mesh.influences_per_vertex):
            np.add.at(dense_rig, (rows, mesh.joint_indices[:, c]), mesh.joint_weights[:, c])
        np.testing.assert_allclose(dense_rig, dense_ref, atol=1e-12)
        np.testing.assert_allclose(mesh.geom_bind, anchors[ref.g.nodes[node].skin], atol=1e-12)


@pytest.mark.shared
def test_bind_pose_stands_under_the_ancestors_the_ibms_leave_out() -> None:
    """quad_skin's IBMs are relative to its Armature node (matrix: scale 100, Z up -> Y up), so
    ``inverse(IBM)`` alone is 100x off its rest pose; placed under the Armature, as the spec's
    rest pose and Blender put it, bind and rest agree. (The synthetic file's skin 1 checks that
    the bind follows the IBMs where they do differ from the rest pose.)"""
    path = shared_rig("quad_skin.glb")
    rig = load_rig(path)
    ref = Reference(path)
    skel = rig.skeleton
    unplaced = np.array([np.linalg.inv(ibm) for ibm in ref.ibms(0)])
    order = [skel.index(ref.joint_name(n)) for n in ref.g.skins[0].joints]
    assert np.abs(skel.bind_world[order] - unplaced).max() > 50.0
    assert np.abs(skel.bind_world - skel.rest_world()).max() < 1e-9 * 100


def frames_to_check(count: int) -> list[int]:
    return sorted({0, count // 3, (2 * count) // 3, count - 1})


@pytest.mark.shared
@pytest.mark.parametrize("name", GLB_RIGS)
def test_skinning_matches_direct_gltf_skinning(name: str) -> None:
    """The rig, skinned by worker.core.skinning, equals glTF skinning done from the file."""
    path = shared_rig(name)
    rig = load_rig(path)
    ref = Reference(path)
    tol = 1e-4 * rig.height()
    skel = rig.skeleton
    pairs = match_meshes(rig, ref)
    worst = 0.0
    # Bind pose: skinning with the bind transforms gives the bind points.
    for m, _node, _attrs in pairs:
        mesh = rig.meshes[m]
        np.testing.assert_allclose(skin_points(mesh, skel, skel.bind_world), mesh.bind_points(),
                                   atol=1e-9 * rig.height())
    # Rest pose (node TRS, no animation), non-joint ancestors included.
    world = ref.world()
    for m, node, attrs in pairs:
        got = skin_points(rig.meshes[m], skel, skel.rest_world())
        worst = max(worst, float(np.abs(got - ref.skin(node, attrs, world)).max()))
    # Every clip at several frames.
    gltf_names = [a.name or f"animation_{i}" for i, a in enumerate(ref.g.animations)]
    for anim in rig.animations:
        a = gltf_names.index(anim.name)
        frames = frames_to_check(anim.frame_count)
        worlds = anim.world_matrices(skel.parents, frames)
        for f, joint_world in zip(frames, worlds, strict=True):
            t = (anim.start_frame + f) / anim.fps
            world = ref.world(ref.pose_at(a, t))
            for m, node, attrs in pairs:
                got = skin_points(rig.meshes[m], skel, joint_world)
                worst = max(worst, float(np.abs(got - ref.skin(node, attrs, world)).max()))
    assert worst <= tol, f"{name}: max skinning error {worst:.3g} > {tol:.3g}"


# --------------------------------------------------------------------------------------------
# A synthetic glTF with exact expectations
# --------------------------------------------------------------------------------------------


class Bin:
    """Builds one buffer plus bufferViews / accessors."""

    def __init__(self) -> None:
        self.data = bytearray()
        self.views: list[dict[str, Any]] = []
        self.accessors: list[dict[str, Any]] = []

    def view(self, raw: bytes, stride: int | None = None) -> int:
        while len(self.data) % 4:
            self.data.append(0)
        self.views.append({"buffer": 0, "byteOffset": len(self.data), "byteLength": len(raw)})
        if stride:
            self.views[-1]["byteStride"] = stride
        self.data += raw
        return len(self.views) - 1

    def accessor(self, arr: np.ndarray, ctype: int, kind: str, normalized: bool = False,
                 view: int | None = None, offset: int = 0, count: int | None = None) -> int:
        acc: dict[str, Any] = {"componentType": ctype, "type": kind,
                               "count": count if count is not None else len(arr)}
        if view is None:
            view = self.view(np.ascontiguousarray(arr, dtype=DTYPES[ctype]).tobytes())
        acc["bufferView"] = view
        if offset:
            acc["byteOffset"] = offset
        if normalized:
            acc["normalized"] = True
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def sparse(self, count: int, ctype: int, kind: str, indices: list[int], values: np.ndarray,
               base: int | None = None) -> int:
        """A sparse accessor; ``base`` is an existing accessor whose data it starts from."""
        sp = {"count": len(indices),
              "indices": {"bufferView": self.view(np.array(indices, "<u1").tobytes()),
                          "componentType": 5121},
              "values": {"bufferView": self.view(np.asarray(values, DTYPES[ctype]).tobytes())}}
        acc: dict[str, Any] = {"componentType": ctype, "type": kind, "count": count, "sparse": sp}
        if base is not None:
            acc["bufferView"] = self.accessors[base]["bufferView"]
            acc["byteOffset"] = self.accessors[base].get("byteOffset", 0)
        self.accessors.append(acc)
        return len(self.accessors) - 1


def translate(x: float, y: float, z: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = x, y, z
    return m


S2 = np.diag([2.0, 2.0, 2.0, 1.0])
R90Z = [0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)]
# Rest world transforms of the joint nodes (Armature at T(0,0,1) scale 2 above the hips).
W_HIPS, W_J2, W_HEAD, W_HAND = (translate(0, 2, 1) @ S2, translate(0, 4, 1) @ S2,
                                translate(0, 5, 1) @ S2, translate(4, 2, 1) @ S2)
B_HEAD = translate(0, 6, 1) @ S2  # skin 1 binds the head away from its rest pose
C_ARM = translate(0, 0, -1)        # skin 1's matrices differ from skin 0's by this transform
EXPECTED_NAMES = ["hips", "joint_2", "head", "between", "hand"]
EXPECTED_PARENTS = [-1, 0, 1, 0, 3]
EXPECTED_BIND = np.array([W_HIPS, W_J2, B_HEAD, translate(2, 2, 1) @ S2, W_HAND])


def synthetic(joints0: np.ndarray | None = None, weights1: np.ndarray | None = None,
              positions0: np.ndarray | None = None, skin1_joint2_bind: np.ndarray | None = None
              ) -> tuple[dict[str, Any], bytes]:
    """JSON document and buffer of a small rig exercising the tricky parts of glTF skins."""
    b = Bin()
    # body: POSITION interleaved with NORMAL (byteStride 24), one point replaced by sparse.
    pos = positions0 if positions0 is not None else np.array(
        [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=np.float32)
    inter = np.concatenate([pos.astype("<f4"), np.tile([0, 0, 1], (4, 1)).astype("<f4")], axis=1)
    pv = b.view(inter.tobytes(), stride=24)
    b.accessor(pos, 5126, "VEC3", view=pv)  # dense base (accessor 0, unused by the mesh)
    body_pos = b.sparse(4, 5126, "VEC3", [2], np.array([[7, 7, 7]]), base=0)
    j0 = joints0 if joints0 is not None else np.array(
        [[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0], [0, 1, 0, 0]])
    body_j0 = b.accessor(j0, 5121, "VEC4")
    body_w0 = b.accessor(np.array([[204, 51, 0, 0], [255, 0, 0, 0], [0, 0, 0, 0], [51, 51, 0, 0]]),
                         5121, "VEC4", normalized=True)
    body_j1 = b.accessor(np.array([[0, 0, 0, 0], [0, 0, 0, 0], [1, 0, 0, 0], [0, 1, 0, 0]]),
                         5123, "VEC4")
    w1 = weights1 if weights1 is not None else np.array(
        [[0, 0, 0, 0], [0, 0, 0, 0], [1, 0, 0, 0], [0.3, 0.3, 0, 0]])
    body_w1 = b.accessor(w1, 5126, "VEC4")
    body_idx = b.accessor(np.array([0, 1, 2, 0, 2, 3]), 5123, "SCALAR")
    # arm: a triangle strip; weights are a sparse accessor with no bufferView at all.
    arm_pos = b.accessor(np.array([[0, 0, 0], [0, 1, 0], [1, 0, 0], [1, 1, 0]]), 5126, "VEC3")
    arm_j0 = b.accessor(np.tile([0, 1, 2, 0], (4, 1)), 5123, "VEC4")
    arm_w0 = b.sparse(4, 5126, "VEC4", [0, 1, 2, 3],
                      np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0.5, 0.5, 0, 0]]))
    hat_pos = b.accessor(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]]), 5126, "VEC3")
    # Skins: 0 binds at rest; 1 lists joints in another order, binds the head elsewhere and
    # is offset by C_ARM (its inverse bind matrices are inv(bind) @ C_ARM).
    ibm0 = np.array([np.linalg.inv(W_HIPS), np.linalg.inv(W_J2)])
    skin1_binds = [W_HAND, W_HIPS, B_HEAD]
    if skin1_joint2_bind is not None:  # skin 1 also lists node 2, with this bind
        skin1_binds.append(skin1_joint2_bind)
    ibm1 = np.array([np.linalg.inv(m) @ C_ARM for m in skin1_binds])
    ibm0_acc = b.accessor(ibm0.transpose(0, 2, 1).reshape(-1, 16), 5126, "MAT4")
    ibm1_acc = b.accessor(ibm1.transpose(0, 2, 1).reshape(-1, 16), 5126, "MAT4")
    # Animation: keys at 0, 0.5, 1 s -> 24 fps on the time-0 grid.
    t01 = b.accessor(np.array([0.0, 1.0]), 5126, "SCALAR")
    t05 = b.accessor(np.array([0.0, 0.5]), 5126, "SCALAR")
    hips_t = b.accessor(np.array([[0, 1, 0], [0, 3, 0]]), 5126, "VEC3")
    j2_r = b.accessor(np.array([[0, 0, 0, 1], R90Z]), 5126, "VEC4")
    head_s = b.accessor(np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2],     # in, value, out (key 0)
                                  [0, 0, 0], [2, 2, 2], [0, 0, 0]]),   # key 1
                        5126, "VEC3")
    arm_t = b.accessor(np.array([[0, 0, 1], [0, 0, 3]]), 5126, "VEC3")
    morph_w = b.accessor(np.array([0.0, 1.0]), 5126, "SCALAR")
    doc: dict[str, Any] = {
        "asset": {"version": "2.0", "generator": "capfit test"},
        "scene": 0,
        "scenes": [{"nodes": [0, 7, 8, 9]}],
        "nodes": [
            {"name": "Armature", "translation": [0, 0, 1], "scale": [2, 2, 2], "children": [1]},
            {"name": "hips", "translation": [0, 1, 0], "children": [2, 4]},
            {"translation": [0, 1, 0], "children": [3]},
            {"name": "head", "translation": [0, 0.5, 0], "children": [6]},
            {"name": "between", "translation": [1, 0, 0], "children": [5]},
            {"name": "hand", "translation": [1, 0, 0]},
            {"name": "hat", "translation": [0, 0.2, 0], "mesh": 2},
            {"name": "body", "translation": [5, 5, 5], "mesh": 0, "skin": 0},
            {"name": "arm", "mesh": 1, "skin": 1},
            {"name": "prop", "mesh": 2},
        ],
        "meshes": [
            {"name": "body", "primitives": [{
                "attributes": {"POSITION": body_pos, "JOINTS_0": body_j0, "WEIGHTS_0": body_w0,
                               "JOINTS_1": body_j1, "WEIGHTS_1": body_w1},
                "indices": body_idx, "targets": [{"POSITION": arm_pos}]}],
             "weights": [0.0]},
            {"name": "arm", "primitives": [{
                "attributes": {"POSITION": arm_pos, "JOINTS_0": arm_j0, "WEIGHTS_0": arm_w0},
                "mode": 5}]},
            {"name": "hat", "primitives": [{"attributes": {"POSITION": hat_pos}}]},
        ],
        "skins": [{"joints": [1, 2], "inverseBindMatrices": ibm0_acc},
                  {"joints": [5, 1, 3] + ([2] if skin1_joint2_bind is not None else []),
                   "inverseBindMatrices": ibm1_acc, "skeleton": 1}],
        "animations": [{"name": "clip", "samplers": [
            {"input": t01, "output": hips_t},
            {"input": t05, "output": j2_r, "interpolation": "STEP"},
            {"input": t01, "output": head_s, "interpolation": "CUBICSPLINE"},
            {"input": t01, "output": arm_t},
            {"input": t01, "output": morph_w},
        ], "channels": [
            {"sampler": 0, "target": {"node": 1, "path": "translation"}},
            {"sampler": 1, "target": {"node": 2, "path": "rotation"}},
            {"sampler": 2, "target": {"node": 3, "path": "scale"}},
            {"sampler": 3, "target": {"node": 0, "path": "translation"}},
            {"sampler": 4, "target": {"node": 7, "path": "weights"}},
        ]}],
        "accessors": b.accessors,
        "bufferViews": b.views,
        "buffers": [{"byteLength": len(b.data)}],
    }
    return doc, bytes(b.data)




def write_variants(tmp_path: Path) -> dict[str, Path]:
    doc, binary = synthetic()
    paths = {"glb": tmp_path / "synth.glb", "external": tmp_path / "synth.gltf",
             "data_uri": tmp_path / "inline.gltf"}
    paths["glb"].write_bytes(pack_glb(doc, binary))
    ext = copy.deepcopy(doc)
    ext["buffers"][0]["uri"] = "bin%20files/synth.bin"  # percent-encoded, in a subfolder
    (tmp_path / "bin files").mkdir()
    (tmp_path / "bin files" / "synth.bin").write_bytes(binary)
    paths["external"].write_text(json.dumps(ext))
    inline = copy.deepcopy(doc)
    inline["buffers"][0]["uri"] = ("data:application/octet-stream;base64,"
                                   + base64.b64encode(binary).decode())
    paths["data_uri"].write_text(json.dumps(inline))
    return paths


def test_synthetic_rig_exact(tmp_path: Path) -> None:
    rigs = {k: load_rig(p) for k, p in write_variants(tmp_path).items()}
    rig = rigs["glb"]
    skel = rig.skeleton
    assert skel.names == EXPECTED_NAMES
    assert skel.parents.tolist() == EXPECTED_PARENTS
    assert rig.source_app == "capfit test"
    np.testing.assert_allclose(skel.bind_world, EXPECTED_BIND, atol=1e-12)
    # Root rest includes the Armature (translation + scale 2); others are node locals.
    np.testing.assert_allclose(skel.rest_local[0], W_HIPS, atol=1e-12)
    np.testing.assert_allclose(skel.rest_local[2], translate(0, 0.5, 0), atol=1e-12)
    np.testing.assert_allclose(skel.rest_world()[[0, 1, 2, 4]], [W_HIPS, W_J2, W_HEAD, W_HAND],
                               atol=1e-12)

    hat, body, arm = rig.meshes  # scene order: the hat sits under the Armature (node 0)
    assert [m.name for m in rig.meshes] == ["hat", "body", "arm"]
    np.testing.assert_array_equal(body.points, [[0, 0, 0], [1, 0, 0], [7, 7, 7], [0, 1, 0]])
    assert body.face_vertex_indices.tolist() == [0, 1, 2, 0, 2, 3]
    np.testing.assert_array_equal(body.joint_indices, [[0, 1, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0],
                                                       [0, 1, 0, 1]])
    np.testing.assert_allclose(body.joint_weights, [[0.8, 0.2, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0],
                                                    [0.2, 0.2, 0.3, 0.3]], atol=1e-12)
    np.testing.assert_array_equal(body.geom_bind, np.eye(4))  # the node's own T(5,5,5) ignored
    # The strip (0,1,2),(1,3,2); skin 1 order [hand, hips, head] -> skeleton [4, 0, 2].
    assert arm.face_vertex_indices.tolist() == [0, 1, 2, 1, 3, 2]
    np.testing.assert_array_equal(arm.joint_indices, [[4, 0], [0, 0], [2, 0], [4, 0]])
    np.testing.assert_allclose(arm.joint_weights, [[1, 0], [1, 0], [1, 0], [0.5, 0.5]])
    np.testing.assert_allclose(arm.geom_bind, C_ARM, atol=1e-12)
    # Rigid hat under the head: follows the head's bind, not its rest.
    assert hat.rigid_joint == 2 and hat.influences_per_vertex == 1
    np.testing.assert_allclose(hat.geom_bind, B_HEAD @ translate(0, 0.2, 0), atol=1e-12)
    for mesh in rig.meshes:
        np.testing.assert_allclose(skin_points(mesh, skel, skel.bind_world), mesh.bind_points(),
                                   atol=1e-12)
    codes = [(n.code, n.pointer) for n in rig.notes]
    assert ("SKIN_UNUSED_MESH", "/nodes/9") in codes
    details = " ".join(n.message for n in rig.notes)
    assert "morph target weight channels are ignored" in details
    assert "morph targets are ignored" in details
    assert "skin 1's bind matrices differ" in details

    (anim,) = rig.animations
    assert (anim.name, anim.fps, anim.start_frame, anim.frame_count) == ("clip", 24.0, 0.0, 25)
    # Frame 12 = 0.5 s: Armature at (0,0,2) scale 2 folded into the hips at (0,2,0).
    np.testing.assert_allclose(anim.translations[12, 0], [0, 4, 2], atol=1e-12)
    np.testing.assert_allclose(anim.scales[12, 0], [2, 2, 2], atol=1e-12)
    np.testing.assert_allclose(anim.translations[24, 0], [0, 6, 3], atol=1e-12)
    # STEP: the second key holds from 0.5 s on, not before.
    np.testing.assert_allclose(anim.rotations[11, 1], [0, 0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(anim.rotations[12, 1], R90Z, atol=1e-12)
    # CUBICSPLINE Hermite values at 0.25 s and 0.5 s (worked out by hand).
    np.testing.assert_allclose(anim.scales[6, 2], [1.4375] * 3, atol=1e-12)
    np.testing.assert_allclose(anim.scales[12, 2], [1.75] * 3, atol=1e-12)
    # Joints without channels hold their rest transform.
    np.testing.assert_allclose(anim.translations[:, 3], np.tile([1, 0, 0], (25, 1)), atol=1e-12)

    for other in ("external", "data_uri"):
        o = rigs[other]
        assert o.source_format == "gltf"
        np.testing.assert_array_equal(o.skeleton.bind_world, skel.bind_world)
        for a, b in zip(o.meshes, rig.meshes, strict=True):
            np.testing.assert_array_equal(a.points, b.points)
            np.testing.assert_array_equal(a.joint_indices, b.joint_indices)
        np.testing.assert_array_equal(o.animations[0].rotations, anim.rotations)


def test_skins_disagreeing_on_a_shared_joint(tmp_path: Path) -> None:
    """Node 2 in both skins: skin 1's matrices match skin 0's up to C_ARM for the hips but
    not for node 2. The first skin's bind is kept, with a warning."""
    doc, binary = synthetic(skin1_joint2_bind=translate(0, 9, 1) @ S2)
    rig = load_rig(write_glb(tmp_path, doc, binary, "skins.glb"))
    np.testing.assert_allclose(rig.skeleton.bind_world, EXPECTED_BIND, atol=1e-12)
    warnings = [n for n in rig.notes if n.code == "IMPORT_GLTF_SKIN_BIND_MISMATCH"]
    assert [n.pointer for n in warnings] == ["/skins/1/inverseBindMatrices"]
    # bind_kept(node 2) @ IBM_1(node 2) = T(0, 4 - 9, 0) @ C_ARM, vs C_ARM from the hips.
    assert "mismatch 5" in warnings[0].message
    # Consistent sharing (the plain synthetic file) gives no warning.
    plain = load_rig(write_glb(tmp_path, *synthetic(), "plain.glb"))
    assert not [n for n in plain.notes if n.severity == "warning"]


def test_primitive_grouping_and_modes(tmp_path: Path) -> None:
    doc, binary = synthetic()
    body = doc["meshes"][0]["primitives"][0]
    second = copy.deepcopy(body)  # same vertex data, other faces: merged into one mesh
    second["mode"] = 6
    del second["indices"]  # a fan over vertices 0..3: (1,2,0), (2,3,0)
    lines = copy.deepcopy(body)
    lines["mode"] = 1
    doc["meshes"][0]["primitives"] += [second, lines]
    rig = load_rig(write_glb(tmp_path, doc, binary))
    body_mesh = next(m for m in rig.meshes if m.name == "body")
    assert body_mesh.face_vertex_indices.tolist() == [0, 1, 2, 0, 2, 3, 1, 2, 0, 2, 3, 0]
    assert any(n.pointer == "/meshes/0/primitives/2" and "LINES" in n.message for n in rig.notes)
    # A primitive with its own vertex data becomes its own mesh, named by primitive index.
    doc["meshes"][0]["primitives"][1]["attributes"]["POSITION"] = 0  # the dense base accessor
    rig = load_rig(write_glb(tmp_path, doc, binary))
    assert [m.name for m in rig.meshes] == ["hat", "body_0", "body_1", "arm"]
    np.testing.assert_array_equal(rig.meshes[2].points[2], [1, 1, 0])  # not the sparse 7s


def test_sampler_matches_scalar_definition() -> None:
    rng = np.random.default_rng(3)
    times = np.cumsum(rng.uniform(0.05, 0.3, 8))
    at = np.linspace(times[0] - 0.2, times[-1] + 0.2, 57)
    for interp in ("LINEAR", "STEP", "CUBICSPLINE"):
        for path, width in (("translation", 3), ("rotation", 4)):
            values = rng.normal(size=(len(times) * (3 if interp == "CUBICSPLINE" else 1), width))
            got = sample_channel(times, values, interp, path, at)
            want = np.array([scalar_sample(times, values, interp, path, t) for t in at])
            np.testing.assert_allclose(got, want, atol=1e-12, err_msg=f"{interp} {path}")


def test_choose_fps() -> None:
    assert choose_fps(np.array([0, 0.5, 1.0])) == (24.0, 0.0)
    assert choose_fps(np.array([1 / 30, 2 / 30, 10 / 30], dtype=np.float32)) == (30.0, 1.0)
    # Blender offset: first key at 1/30 s, spacing 1/24 s -> 24 fps anchored at the first key.
    assert choose_fps(np.float32(1 / 30) + np.arange(5) / 24) == (24.0, 0.8)
    # Irregular keys: finest spacing 1/37 s -> 37 fps; clamped to 120 for very fine spacing.
    assert choose_fps(np.array([0.0, 1 / 37, 0.3, 0.71]))[0] == 37.0
    assert choose_fps(np.array([0.0, 0.0013, 0.3]))[0] == 120.0


# --------------------------------------------------------------------------------------------
# Bad input -> coded errors
# --------------------------------------------------------------------------------------------


def expect(path: Path, code: str, pointer: str | None = None, **limits: int) -> CapfitError:
    with pytest.raises(CapfitError) as info:
        load_rig(path, Limits(**limits) if limits else None)
    assert info.value.code == code, info.value
    if pointer is not None:
        assert info.value.issue.pointer == pointer, info.value
    assert info.value.issue.file == str(path)
    return info.value


def write_glb(tmp_path: Path, doc: dict[str, Any], binary: bytes, name: str = "bad.glb") -> Path:
    path = tmp_path / name
    path.write_bytes(pack_glb(doc, binary))
    return path


def test_truncated_and_bad_chunks(tmp_path: Path) -> None:
    data = pack_glb(*synthetic())
    cut = tmp_path / "cut.glb"
    cut.write_bytes(data[: len(data) // 2])
    expect(cut, "IMPORT_TRUNCATED")
    tiny = tmp_path / "tiny.glb"
    tiny.write_bytes(b"glTF\x02\x00")
    expect(tiny, "IMPORT_TRUNCATED")
    bad_chunk = bytearray(data)
    bad_chunk[12:16] = struct.pack("<I", len(data))  # JSON chunk longer than the file
    (tmp_path / "chunk.glb").write_bytes(bad_chunk)
    expect(tmp_path / "chunk.glb", "IMPORT_PARSE_FAILED", "GLB chunk 0")
    doc, binary = synthetic()
    doc["buffers"][0]["byteLength"] += 64  # says more than the BIN chunk holds
    expect(write_glb(tmp_path, doc, binary), "IMPORT_TRUNCATED", "/buffers/0")


def test_wrong_content(tmp_path: Path) -> None:
    png = tmp_path / "image.glb"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(64))
    err = expect(png, "IMPORT_FORMAT_MISMATCH")
    assert "PNG" in str(err)
    as_gltf = tmp_path / "binary.gltf"
    as_gltf.write_bytes(pack_glb(*synthetic()))
    assert "GLB" in str(expect(as_gltf, "IMPORT_FORMAT_MISMATCH"))
    broken = tmp_path / "broken.gltf"
    broken.write_text('{"asset": {"version": "2.0"}, "nodes": [')
    expect(broken, "IMPORT_PARSE_FAILED")
    old = tmp_path / "old.gltf"
    old.write_text('{"asset": {"version": "1.0"}}')
    expect(old, "IMPORT_UNSUPPORTED_FEATURE", "/asset/version")
    deep = tmp_path / "deep.gltf"
    deep.write_text('{"asset": ' + "[" * 100_000 + "]" * 100_000 + "}")
    expect(deep, "IMPORT_PARSE_FAILED")
    doc, binary = synthetic()
    doc["extensionsRequired"] = ["KHR_draco_mesh_compression"]
    expect(write_glb(tmp_path, doc, binary), "IMPORT_UNSUPPORTED_FEATURE", "/extensionsRequired/0")
    doc, binary = synthetic()
    doc["nodes"] = 5
    expect(write_glb(tmp_path, doc, binary), "IMPORT_PARSE_FAILED", "/nodes")


def test_joint_index_out_of_range(tmp_path: Path) -> None:
    doc, binary = synthetic(joints0=np.array([[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0],
                                              [0, 7, 0, 0]]))
    err = expect(write_glb(tmp_path, doc, binary), "SKIN_JOINT_INDEX_OUT_OF_RANGE",
                 "/meshes/0/primitives/0/attributes/JOINTS_0")
    assert err.issue.args["index"] == 7 and err.issue.args["vertex"] == 3
    # An out-of-range index with weight 0 is padding, not an error.
    doc, binary = synthetic(joints0=np.array([[0, 1, 9, 0], [1, 0, 0, 0], [0, 0, 0, 0],
                                              [0, 1, 0, 0]]))
    load_rig(write_glb(tmp_path, doc, binary))


def test_accessor_out_of_bounds(tmp_path: Path) -> None:
    doc, binary = synthetic()
    pos = doc["meshes"][1]["primitives"][0]["attributes"]["POSITION"]
    doc["accessors"][pos]["byteOffset"] = 8  # 4 x 12 bytes from offset 8 > 48-byte view
    expect(write_glb(tmp_path, doc, binary), "IMPORT_BAD_REFERENCE", f"/accessors/{pos}")
    doc, binary = synthetic()
    doc["bufferViews"][0]["byteLength"] = len(binary) * 2
    expect(write_glb(tmp_path, doc, binary), "IMPORT_BAD_REFERENCE", "/bufferViews/0")
    doc, binary = synthetic()
    doc["meshes"][0]["primitives"][0]["indices"] = 999
    expect(write_glb(tmp_path, doc, binary), "IMPORT_BAD_REFERENCE",
           "/meshes/0/primitives/0/indices")
    doc, binary = synthetic()
    idx = doc["meshes"][0]["primitives"][0]["indices"]
    doc["accessors"][idx]["componentType"] = 5126  # float indices
    expect(write_glb(tmp_path, doc, binary), "IMPORT_PARSE_FAILED",
           "/meshes/0/primitives/0/indices")


def test_node_hierarchy_errors(tmp_path: Path) -> None:
    doc, binary = synthetic()
    doc["nodes"][5]["children"] = [0]  # hand -> Armature -> hips -> between -> hand
    assert "cycle" in str(expect(write_glb(tmp_path, doc, binary), "IMPORT_BAD_REFERENCE"))
    doc, binary = synthetic()
    doc["nodes"][5]["children"] = [2]  # node 2 would have two parents
    expect(write_glb(tmp_path, doc, binary), "IMPORT_BAD_REFERENCE", "/nodes/5/children/0")
    doc, binary = synthetic()
    doc["skins"][0]["joints"] = [1, 42]
    expect(write_glb(tmp_path, doc, binary), "IMPORT_BAD_REFERENCE", "/skins/0/joints/1")
    doc, binary = synthetic()
    doc["nodes"][3]["rotation"] = [0, 0, 0, float("nan")]
    path = tmp_path / "nan.gltf"
    doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(
        binary).decode()
    path.write_text(json.dumps(doc))  # json writes NaN, which Python's reader accepts
    expect(path, "IMPORT_NON_FINITE", "/nodes/3/rotation")


def test_huge_declared_counts(tmp_path: Path) -> None:
    doc, binary = synthetic()
    pos = doc["meshes"][1]["primitives"][0]["attributes"]["POSITION"]
    doc["accessors"][pos]["count"] = 10**9
    expect(write_glb(tmp_path, doc, binary), "IMPORT_LIMIT_EXCEEDED",
           "/meshes/1/primitives/0/attributes/POSITION")
    doc["accessors"][pos]["count"] = 2_000_000  # under the vertex limit, over the data
    for attr in ("JOINTS_0", "WEIGHTS_0"):
        doc["accessors"][doc["meshes"][1]["primitives"][0]["attributes"][attr]]["count"] = 2_000_000
    expect(write_glb(tmp_path, doc, binary), "IMPORT_BAD_REFERENCE", f"/accessors/{pos}")
    doc, binary = synthetic()
    expect(write_glb(tmp_path, doc, binary), "IMPORT_LIMIT_EXCEEDED", max_vertices=5)
    expect(write_glb(tmp_path, doc, binary), "IMPORT_LIMIT_EXCEEDED", "/animations/0",
           max_animation_samples=100)
    for count in (10**12, 10**7):  # over the decoded-data budget; over the file-size limit
        doc, binary = synthetic()
        # An accessor with neither bufferView nor sparse is all zeros: nothing bounds it but
        # the limits.
        doc["accessors"].append({"componentType": 5126, "type": "MAT4", "count": count})
        doc["skins"][1]["inverseBindMatrices"] = len(doc["accessors"]) - 1
        expect(write_glb(tmp_path, doc, binary), "IMPORT_LIMIT_EXCEEDED",
               f"/accessors/{len(doc['accessors']) - 1}")


def test_bad_values(tmp_path: Path) -> None:
    nan = np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0], [0, 1, 0]], dtype=np.float32)
    doc, binary = synthetic(positions0=nan)
    # The sparse substitution replaces vertex 2; the dense base accessor 0 is unused, so put
    # the NaN where the mesh reads it: vertex 0.
    doc, binary = synthetic(positions0=nan[[2, 1, 0, 3]])
    expect(write_glb(tmp_path, doc, binary), "IMPORT_NON_FINITE", "/accessors/1")
    doc, binary = synthetic(weights1=np.array([[0, 0, 0, 0], [0, 0, 0, 0], [1, 0, 0, 0],
                                               [0.3, -0.5, 0, 0]]))
    err = expect(write_glb(tmp_path, doc, binary), "SKIN_NEGATIVE_WEIGHT",
                 "/meshes/0/primitives/0/attributes/WEIGHTS_1")
    assert err.issue.args["value"] == -0.5
    doc, binary = synthetic()
    doc["skins"][0]["inverseBindMatrices"] = doc["meshes"][0]["primitives"][0]["indices"]
    expect(write_glb(tmp_path, doc, binary), "IMPORT_PARSE_FAILED",
           "/skins/0/inverseBindMatrices")


def test_external_uris_stay_in_the_folder(tmp_path: Path) -> None:
    doc, binary = synthetic()
    (tmp_path / "outside.bin").write_bytes(binary)
    inner = tmp_path / "assets"
    inner.mkdir()
    for uri, code in (("../outside.bin", "IMPORT_BAD_REFERENCE"),
                      ("sub/../../outside.bin", "IMPORT_BAD_REFERENCE"),
                      (str(tmp_path / "outside.bin"), "IMPORT_BAD_REFERENCE"),
                      ("file:///etc/passwd", "IMPORT_UNSUPPORTED_FEATURE"),
                      ("https://example.com/a.bin", "IMPORT_UNSUPPORTED_FEATURE"),
                      ("missing.bin", "IMPORT_FILE_NOT_FOUND"),
                      ("data:application/octet-stream;base64,@@@", "IMPORT_PARSE_FAILED")):
        doc["buffers"][0]["uri"] = uri
        path = inner / "model.gltf"
        path.write_text(json.dumps(doc))
        expect(path, code, "/buffers/0/uri")
    (inner / "link.bin").symlink_to(tmp_path / "outside.bin")
    doc["buffers"][0]["uri"] = "link.bin"
    path.write_text(json.dumps(doc))
    expect(path, "IMPORT_BAD_REFERENCE", "/buffers/0/uri")


# --------------------------------------------------------------------------------------------
# Fuzzing: any input yields a Rig or a CapfitError, nothing else
# --------------------------------------------------------------------------------------------

_DOC, _BIN = synthetic()
_GLB = pack_glb(_DOC, _BIN)


def _json_paths(value: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    paths = [prefix]
    if isinstance(value, dict):
        for k, v in value.items():
            paths += _json_paths(v, (*prefix, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            paths += _json_paths(v, (*prefix, i))
    return paths


_PATHS = [p for p in _json_paths(_DOC) if p]
_ODD_VALUES = [-1, 0, 1, 2, 3, 255, 2**31, 2**64, 10**400, 0.5, -0.0, 1e308, float("nan"),
               float("inf"), True, None, "", "x", "LINEAR", "CUBICSPLINE", "rotation", [], [0],
               [1, 2, 3], {}, {"bufferView": 0}, "data:,", "../x.bin"]


def _only_capfit_errors(data: bytes, binary: bool) -> None:
    try:
        validate_rig(read_rig_bytes(data, binary, None, Limits(max_vertices=10_000)))
    except CapfitError:
        pass


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(edits=st.lists(st.tuples(st.sampled_from(_PATHS), st.sampled_from(_ODD_VALUES)),
                      min_size=1, max_size=3))
def test_fuzz_json_edits(edits: list[tuple[tuple[Any, ...], Any]]) -> None:
    doc = copy.deepcopy(_DOC)
    for path, value in edits:
        target = doc
        try:
            for key in path[:-1]:
                target = target[key]
            target[path[-1]] = copy.deepcopy(value)
        except (KeyError, IndexError, TypeError):
            continue
    _only_capfit_errors(pack_glb(doc, _BIN), binary=True)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cut=st.integers(0, len(_GLB)),
       flips=st.lists(st.tuples(st.integers(0, len(_GLB) - 1), st.integers(0, 255)), max_size=6))
def test_fuzz_glb_bytes(cut: int, flips: list[tuple[int, int]]) -> None:
    data = bytearray(_GLB)
    for pos, value in flips:
        data[pos] = value
    _only_capfit_errors(bytes(data[:cut] if cut < 20 else data), binary=True)
    _only_capfit_errors(bytes(data[:cut]), binary=True)
    _only_capfit_errors(bytes(data[20:cut]), binary=False)
