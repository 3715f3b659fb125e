"""Binary glTF (``.glb``) of a fitted asset: the skinned mesh plus the capsule colliders.

What the file holds, and why:

- **Space**: glTF is metres and +Y up. Rig space is converted by one matrix ``W`` (scale by
  ``meters_per_unit``; for a Z-up rig, -90 degrees about X, so +Z becomes +Y and -Y, the way a
  Z-up character faces, becomes +Z, the way a glTF character faces). ``W`` is baked into the
  data (positions, inverse bind matrices, root joints) rather than put on a wrapper node, so
  every inverse bind matrix is the inverse of its joint's node world transform at bind pose
  and viewers frame the positions as they are.
- **Skeleton**: one node per joint, original names, parents-first. The nodes' own TRS is the
  **bind pose** (``inverse(bind(parent)) @ bind(joint)``), so the file opened without playing a
  clip shows the mesh exactly as it was bound, and the capsules where they were fitted.
- **Meshes**: one glTF mesh per rig mesh, skinned by the one skin: bind-pose positions,
  area-weighted normals, ``JOINTS_0`` / ``WEIGHTS_0`` with the **4 largest influences**
  renormalized (what real-time viewers read; three.js ignores ``JOINTS_1``), triangles from a
  fan triangulation. Skinned mesh nodes sit at the scene root with no transform (the glTF
  rule; three.js binds with the node's world matrix).
- **Capsules**: one node per collider, a child of its head joint's node with the transform
  ``inverse(bind(head)) @ placement`` -- so any glTF player moves it rigidly with the joint,
  which is what UsdSkel does with the collider's rigid binding. Its mesh is a capsule along
  local Z (``height`` = shaft, caps excluded, as UsdGeom.Capsule), in a translucent material of
  its QA severity (ok green, warning amber, error red; the preview PNGs' colours).
  ``node.extras.capfit`` names the part, joint, radius, height and severity (three.js puts it in
  ``userData``).
- **Animations**: one glTF animation per clip, LINEAR samplers, key ``i`` at ``i / fps``
  seconds (``extras.capfit`` keeps the clip's ``start_frame`` and ``fps``, so a player can show
  the clip's own frame numbers, which QA issues use). Channels that never leave the node's
  bind TRS are left out. ``max_frames_per_clip`` keeps evenly spaced frames of a long clip.

Pure numpy; no pxr (except :func:`export_asset_folder`, which reads an asset folder).
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from worker.core import transforms as tf
from worker.core.rig import Mesh, Rig, triangles
from worker.exchange import load_rig
from worker.files import atomic_write

if TYPE_CHECKING:
    from worker.core.fitting import CapsuleFit

FloatArray = NDArray[np.float64]

GLB_MAGIC = 0x46546C67  # "glTF"
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942
FLOAT, UNSIGNED_BYTE, UNSIGNED_SHORT, UNSIGNED_INT = 5126, 5121, 5123, 5125
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
INFLUENCES = 4
"""Influences per vertex written (the largest, renormalized)."""

SEVERITY_COLOURS: dict[str, tuple[int, int, int]] = {
    "ok": (34, 160, 64),
    "warning": (255, 170, 0),
    "error": (222, 30, 30),
}
"""sRGB colours of the QA severities (the same as :data:`worker.pipeline.preview.COLOURS`)."""
CAPSULE_ALPHA = 0.45
MESH_SRGB = (196, 200, 208)


@dataclass(frozen=True)
class CapsuleShape:
    """One collider to draw: a capsule along local Z, bound rigidly to joint ``head``.

    Attributes
    ----------
    part : str
    head : int
        Skeleton joint index the capsule follows.
    radius, height : float
        Rig units; ``height`` is the shaft (UsdGeom.Capsule), caps excluded.
    placement : (4, 4) float64
        Capsule-local to rig space at bind pose (column vectors).
    severity : str
        ``ok``, ``warning`` or ``error``: picks the material.
    extras : dict
        More facts for ``node.extras.capfit`` (issue codes, the prim path).
    """

    part: str
    head: int
    radius: float
    height: float
    placement: FloatArray
    severity: str = "ok"
    extras: Mapping[str, Any] = field(default_factory=dict)

    @classmethod
    def from_fit(cls, fit: CapsuleFit, severity: str = "ok") -> CapsuleShape:
        return cls(fit.part, int(fit.head), float(fit.radius), float(fit.spine_length),
                   np.asarray(fit.bind_transform, dtype=np.float64), severity)


@dataclass
class GlbStats:
    """What :func:`build_glb` wrote (for logs and tests)."""

    byte_size: int = 0
    vertices: int = 0
    triangles: int = 0
    joints: int = 0
    capsules: int = 0
    clips: int = 0
    keyframes: int = 0
    """Keys written, summed over clips (per clip: one per kept frame)."""
    channels: int = 0


def gltf_from_rig(up_axis: str, meters_per_unit: float) -> FloatArray:
    """(4, 4) ``W``: rig space -> glTF space (metres, +Y up)."""
    w = np.eye(4) * meters_per_unit
    w[3, 3] = 1.0
    if up_axis == "Z":
        # -90 degrees about X: (x, y, z) -> (x, z, -y).
        rot = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])
        w = rot @ w
    return w


def _srgb_to_linear(rgb: Sequence[int]) -> list[float]:
    out = []
    for c in rgb:
        v = c / 255.0
        out.append(round(v / 12.92 if v <= 0.04045 else ((v + 0.055) / 1.055) ** 2.4, 6))
    return out


# --------------------------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------------------------


def capsule_mesh(radius: float, height: float, segments: int = 24, rings: int = 8
                 ) -> tuple[FloatArray, FloatArray, NDArray[np.int64]]:
    """A closed capsule along Z centred at the origin.

    Parameters
    ----------
    radius, height : float
        ``height`` is the shaft length (0 gives a sphere).
    segments : int
        Vertices around the axis.
    rings : int
        Latitude steps per hemisphere (pole excluded).

    Returns
    -------
    points : (n, 3) float64
    normals : (n, 3) float64, unit length
    tris : (t, 3) int64, counter-clockwise seen from outside
    """
    half = max(float(height), 0.0) / 2
    r = float(radius)
    # Latitude rows from the bottom pole up to the top pole; the two equators split the shaft.
    lats = [(-half, -math.pi / 2 + math.pi / 2 * i / rings) for i in range(1, rings + 1)]
    if half > 0:
        lats += [(half, 0.0)]
    lats += [(half, math.pi / 2 * i / rings) for i in range(1, rings)]
    phi = np.linspace(0.0, 2 * math.pi, segments, endpoint=False)
    cos_p, sin_p = np.cos(phi), np.sin(phi)
    pts, nrm = [], []
    for centre, lat in lats:
        n = np.stack([math.cos(lat) * cos_p, math.cos(lat) * sin_p,
                      np.full(segments, math.sin(lat))], axis=1)
        pts.append(n * r + np.array([0.0, 0.0, centre]))
        nrm.append(n)
    rows = len(lats)
    bottom, top = rows * segments, rows * segments + 1
    points = np.concatenate([*pts, [[0.0, 0.0, -half - r], [0.0, 0.0, half + r]]])
    normals = np.concatenate([*nrm, [[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]])
    tris: list[list[int]] = []
    for row in range(rows - 1):
        for s in range(segments):
            a = row * segments + s
            b = row * segments + (s + 1) % segments
            c, d = a + segments, b + segments
            tris += [[a, b, d], [a, d, c]]
    last = (rows - 1) * segments
    for s in range(segments):
        tris.append([bottom, (s + 1) % segments, s])
        tris.append([top, last + s, last + (s + 1) % segments])
    return points, normals, np.asarray(tris, dtype=np.int64)


def vertex_normals(points: FloatArray, tris: NDArray[np.integer]) -> FloatArray:
    """(n, 3) area-weighted unit vertex normals; (0, 1, 0) for vertices of no triangle."""
    normals = np.zeros_like(points)
    if len(tris):
        a, b, c = points[tris[:, 0]], points[tris[:, 1]], points[tris[:, 2]]
        face = np.cross(b - a, c - a)
        for k in range(3):
            np.add.at(normals, tris[:, k], face)
    length = np.linalg.norm(normals, axis=1)
    bad = ~(length > 1e-30)
    normals[bad] = (0.0, 1.0, 0.0)
    length[bad] = 1.0
    return np.asarray(normals / length[:, None], dtype=np.float64)


def top_influences(mesh: Mesh, count: int = INFLUENCES
                   ) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
    """The ``count`` largest influences per vertex, weights renormalized in float32.

    Returns
    -------
    joints : (n, count) int64
        Unused slots hold joint 0 with weight 0.
    weights : (n, count) float32
        Rows sum to 1 in float32 (the largest weight absorbs the rounding).
    """
    idx = np.asarray(mesh.joint_indices, dtype=np.int64)
    wts = np.asarray(mesh.joint_weights, dtype=np.float64)
    n, k = idx.shape
    if k < count:
        idx = np.concatenate([idx, np.zeros((n, count - k), dtype=np.int64)], axis=1)
        wts = np.concatenate([wts, np.zeros((n, count - k))], axis=1)
    order = np.argsort(-wts, axis=1, kind="stable")[:, :count]
    joints = np.take_along_axis(idx, order, axis=1)
    weights = np.take_along_axis(wts, order, axis=1)
    weights = weights / np.maximum(weights.sum(axis=1, keepdims=True), 1e-300)
    joints = np.where(weights > 0, joints, 0)
    out = weights.astype(np.float32)
    # Exact unit sums in float32: the first (largest) weight takes what rounding left over.
    out[:, 0] = np.float32(1.0) - out[:, 1:].sum(axis=1, dtype=np.float32)
    return joints, out


# --------------------------------------------------------------------------------------------
# The binary buffer
# --------------------------------------------------------------------------------------------


class _Builder:
    def __init__(self) -> None:
        self.blob = bytearray()
        self.views: list[dict[str, Any]] = []
        self.accessors: list[dict[str, Any]] = []

    def _view(self, data: bytes, target: int | None) -> int:
        while len(self.blob) % 4:
            self.blob.append(0)
        view: dict[str, Any] = {"buffer": 0, "byteOffset": len(self.blob), "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        self.blob += data
        self.views.append(view)
        return len(self.views) - 1

    def accessor(self, array: NDArray[Any], component: int, kind: str,
                 target: int | None = None, bounds: bool = False) -> int:
        dtype = {FLOAT: "<f4", UNSIGNED_BYTE: "<u1", UNSIGNED_SHORT: "<u2",
                 UNSIGNED_INT: "<u4"}[component]
        arr = np.ascontiguousarray(np.asarray(array).astype(dtype))
        width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}[kind]
        rows = arr.reshape(-1, width)
        data = rows.tobytes()
        if component in (UNSIGNED_BYTE, UNSIGNED_SHORT) and target == ARRAY_BUFFER and \
                (rows.shape[1] * arr.itemsize) % 4:
            raise ValueError("vertex attribute rows must be 4-byte aligned")
        doc: dict[str, Any] = {"bufferView": self._view(data, target), "componentType": component,
                               "count": int(rows.shape[0]), "type": kind}
        if bounds and len(rows):
            doc["min"] = [float(v) if component == FLOAT else int(v) for v in rows.min(axis=0)]
            doc["max"] = [float(v) if component == FLOAT else int(v) for v in rows.max(axis=0)]
        self.accessors.append(doc)
        return len(self.accessors) - 1


def _trs(matrix: FloatArray) -> dict[str, list[float]]:
    t, r, s = tf.decompose_trs(matrix)
    out: dict[str, list[float]] = {}
    if np.abs(t).max() > 0:
        out["translation"] = [float(v) for v in t]
    if not np.allclose(r, (0, 0, 0, 1), atol=1e-12):
        out["rotation"] = [float(v) for v in r / np.linalg.norm(r)]
    if not np.allclose(s, 1.0, atol=1e-12):
        out["scale"] = [float(v) for v in s]
    return out


def _frame_indices(count: int, limit: int | None) -> NDArray[np.int64]:
    if limit is None or count <= limit:
        return np.arange(count, dtype=np.int64)
    return np.unique(np.round(np.linspace(0, count - 1, max(limit, 2))).astype(np.int64))


# --------------------------------------------------------------------------------------------
# The document
# --------------------------------------------------------------------------------------------


def build_glb(rig: Rig, capsules: Sequence[CapsuleShape] = (), asset_name: str = "asset",
              max_frames_per_clip: int | None = None, generator: str = "capfit",
              extras: Mapping[str, Any] | None = None) -> tuple[bytes, GlbStats]:
    """The GLB bytes of ``rig`` and ``capsules`` (see the module docstring).

    Parameters
    ----------
    rig : Rig
    capsules : sequence of CapsuleShape
    asset_name : str
        The scene's name.
    max_frames_per_clip : int, optional
        Keep at most this many evenly spaced frames per clip (first and last included).
    generator : str
        ``asset.generator``.
    extras : mapping, optional
        Merged into the scene's ``extras.capfit``.

    Returns
    -------
    glb : bytes
    stats : GlbStats
    """
    skel = rig.skeleton
    w = gltf_from_rig(rig.up_axis, rig.meters_per_unit)
    world_bind = w @ skel.bind_world  # (j, 4, 4) joint -> glTF space at bind
    parents = skel.parents
    stats = GlbStats(joints=skel.joint_count, capsules=len(capsules), clips=len(rig.animations))
    b = _Builder()

    # Joint nodes at bind pose.
    local_bind = world_bind.copy()
    has_parent = parents >= 0
    local_bind[has_parent] = tf.invert_affine(world_bind[parents[has_parent]]) @ \
        world_bind[has_parent]
    nodes: list[dict[str, Any]] = []
    for j, name in enumerate(skel.names):
        nodes.append({"name": name, **_trs(local_bind[j])})
    children: list[list[int]] = [[] for _ in range(skel.joint_count)]
    for j, p in enumerate(parents):
        if p >= 0:
            children[int(p)].append(j)
    scene_nodes = [j for j in range(skel.joint_count) if parents[j] < 0]

    # Materials: 0 the body, then one per severity.
    materials: list[dict[str, Any]] = [{
        "name": "capfit_mesh", "doubleSided": True,
        "pbrMetallicRoughness": {"baseColorFactor": [*_srgb_to_linear(MESH_SRGB), 1.0],
                                 "metallicFactor": 0.0, "roughnessFactor": 0.85}}]
    severity_material: dict[str, int] = {}

    def capsule_material(severity: str) -> int:
        name = severity if severity in SEVERITY_COLOURS else "ok"
        if name not in severity_material:  # only the severities in use (no unused objects)
            severity_material[name] = len(materials)
            materials.append({
                "name": f"capfit_capsule_{name}", "alphaMode": "BLEND", "doubleSided": False,
                "pbrMetallicRoughness": {
                    "baseColorFactor": [*_srgb_to_linear(SEVERITY_COLOURS[name]), CAPSULE_ALPHA],
                    "metallicFactor": 0.0, "roughnessFactor": 0.6}})
        return severity_material[name]

    # The skin.
    ibm = tf.invert_affine(world_bind)
    ibm_accessor = b.accessor(np.swapaxes(ibm, 1, 2), FLOAT, "MAT4")  # column-major
    skin = {"name": "capfit_skin", "joints": list(range(skel.joint_count)),
            "inverseBindMatrices": ibm_accessor}
    if len(scene_nodes) == 1:
        skin["skeleton"] = scene_nodes[0]

    meshes: list[dict[str, Any]] = []
    joint_type = UNSIGNED_BYTE if skel.joint_count <= 256 else UNSIGNED_SHORT
    for mesh in rig.meshes:
        points = tf.transform_points(w @ mesh.geom_bind, mesh.points)
        tris = triangles(mesh)
        joints, weights = top_influences(mesh)
        index_type = UNSIGNED_SHORT if len(points) <= 65535 else UNSIGNED_INT
        attributes = {
            "POSITION": b.accessor(points, FLOAT, "VEC3", ARRAY_BUFFER, bounds=True),
            "NORMAL": b.accessor(vertex_normals(points, tris), FLOAT, "VEC3", ARRAY_BUFFER),
            "JOINTS_0": b.accessor(joints, joint_type, "VEC4", ARRAY_BUFFER),
            "WEIGHTS_0": b.accessor(weights, FLOAT, "VEC4", ARRAY_BUFFER),
        }
        primitive = {"attributes": attributes, "material": 0, "mode": 4,
                     "indices": b.accessor(tris.reshape(-1), index_type, "SCALAR",
                                           ELEMENT_ARRAY_BUFFER)}
        meshes.append({"name": mesh.name, "primitives": [primitive]})
        scene_nodes.append(len(nodes))
        nodes.append({"name": mesh.name, "mesh": len(meshes) - 1, "skin": 0})
        stats.vertices += len(points)
        stats.triangles += len(tris)

    # Capsules: children of their head joints.
    inv_bind = tf.invert_affine(skel.bind_world)
    for cap in capsules:
        pts, nrm, tris = capsule_mesh(cap.radius, cap.height)
        attributes = {"POSITION": b.accessor(pts, FLOAT, "VEC3", ARRAY_BUFFER, bounds=True),
                      "NORMAL": b.accessor(nrm, FLOAT, "VEC3", ARRAY_BUFFER)}
        material = capsule_material(cap.severity)
        primitive = {"attributes": attributes, "material": material, "mode": 4,
                     "indices": b.accessor(tris.reshape(-1), UNSIGNED_SHORT, "SCALAR",
                                           ELEMENT_ARRAY_BUFFER)}
        meshes.append({"name": f"capsule_{cap.part}", "primitives": [primitive]})
        local = inv_bind[cap.head] @ cap.placement
        info = {"part": cap.part, "head_joint": skel.names[cap.head], "radius": cap.radius,
                "height": cap.height, "severity": cap.severity, **dict(cap.extras)}
        children[cap.head].append(len(nodes))
        nodes.append({"name": f"collider_{cap.part}", "mesh": len(meshes) - 1, **_trs(local),
                      "extras": {"capfit": info}})
    for j, kids in enumerate(children):
        if kids:
            nodes[j]["children"] = kids

    animations, clip_info = _animations(rig, w, local_bind, b, max_frames_per_clip, stats)

    scene_extras = {"asset": asset_name, "up_axis": rig.up_axis,
                    "meters_per_unit": rig.meters_per_unit, "clips": clip_info,
                    "influences": INFLUENCES, **dict(extras or {})}
    doc: dict[str, Any] = {
        "asset": {"version": "2.0", "generator": generator},
        "scene": 0,
        "scenes": [{"name": asset_name, "nodes": scene_nodes, "extras": {"capfit": scene_extras}}],
        "nodes": nodes,
        "meshes": meshes,
        "materials": materials,
        "skins": [skin],
        "accessors": b.accessors,
        "bufferViews": b.views,
        "buffers": [{"byteLength": len(b.blob)}],
    }
    if animations:
        doc["animations"] = animations
    glb = pack_glb(doc, bytes(b.blob))
    stats.byte_size = len(glb)
    return glb, stats


def _animations(rig: Rig, w: FloatArray, local_bind: FloatArray, b: _Builder,
                max_frames: int | None, stats: GlbStats
                ) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    skel = rig.skeleton
    roots = np.nonzero(skel.parents < 0)[0]
    bind_t, bind_r, bind_s = tf.decompose_trs(local_bind)
    animations, info = [], []
    for anim in rig.animations:
        keep = _frame_indices(anim.frame_count, max_frames)
        if len(keep) == 0:
            continue
        t = anim.translations[keep].copy()
        r = anim.rotations[keep].copy()
        s = anim.scales[keep].copy()
        if len(roots):
            # Root joints move in glTF space: decompose(W @ L(t)).
            local = tf.compose_trs(t[:, roots], r[:, roots], s[:, roots])
            t[:, roots], r[:, roots], s[:, roots] = tf.decompose_trs(w @ local)
        # Unit quaternions on one hemisphere frame to frame: LINEAR then takes the short way.
        r = tf.continuous_quaternions(r / np.linalg.norm(r, axis=-1, keepdims=True))
        times = b.accessor(keep / anim.fps, FLOAT, "SCALAR", bounds=True)
        samplers: list[dict[str, Any]] = []
        channels: list[dict[str, Any]] = []
        for j in range(skel.joint_count):
            for path, values, rest, kind in (("translation", t[:, j], bind_t[j], "VEC3"),
                                             ("rotation", r[:, j], bind_r[j], "VEC4"),
                                             ("scale", s[:, j], bind_s[j], "VEC3")):
                if path == "rotation":
                    same = np.abs(np.abs(values @ rest) - 1.0).max() < 1e-9
                else:
                    same = np.abs(values - rest).max() <= 1e-9 * max(1.0, np.abs(rest).max())
                if same:
                    continue
                out = np.asarray(values, dtype=np.float32)
                if path == "rotation":
                    out /= np.linalg.norm(out, axis=1, keepdims=True)
                samplers.append({"input": times, "interpolation": "LINEAR",
                                 "output": b.accessor(out, FLOAT, kind)})
                channels.append({"sampler": len(samplers) - 1,
                                 "target": {"node": j, "path": path}})
        if not channels:  # a clip that holds the bind pose: one channel keeps it a valid clip
            samplers.append({"input": times, "interpolation": "LINEAR",
                             "output": b.accessor(np.repeat(bind_r[:1], len(keep), axis=0),
                                                  FLOAT, "VEC4")})
            channels.append({"sampler": 0, "target": {"node": 0, "path": "rotation"}})
        clip = {"name": anim.name, "fps": anim.fps, "start_frame": anim.start_frame,
                "frames": anim.frame_count, "keys": len(keep)}
        animations.append({"name": anim.name, "samplers": samplers, "channels": channels,
                           "extras": {"capfit": clip}})
        info.append(clip)
        stats.keyframes += len(keep)
        stats.channels += len(channels)
    return animations, info


def pack_glb(doc: dict[str, Any], blob: bytes) -> bytes:
    """A binary glTF container: 12-byte header, the JSON chunk, the BIN chunk (4-aligned)."""
    text = json.dumps(doc, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    text += b" " * (-len(text) % 4)
    blob += b"\0" * (-len(blob) % 4)
    total = 12 + 8 + len(text) + 8 + len(blob)
    return b"".join([struct.pack("<III", GLB_MAGIC, 2, total),
                     struct.pack("<II", len(text), CHUNK_JSON), text,
                     struct.pack("<II", len(blob), CHUNK_BIN), blob])


def write_glb(path: Path, glb: bytes) -> None:
    """Write ``glb`` to ``path`` whole or not at all, with an ordinary file's permissions
    (:func:`worker.files.atomic_write`)."""
    atomic_write(path, glb)


# --------------------------------------------------------------------------------------------
# From an asset folder (rig.usdc + colliders.usda + report.json)
# --------------------------------------------------------------------------------------------


def capsules_from_layer(colliders_layer: Path, joint_names: Sequence[str],
                        severities: Mapping[str, str] | None = None) -> list[CapsuleShape]:
    """The capsules authored in an asset's ``colliders.usda`` (:mod:`worker.usd.colliders`).

    Each ``UsdGeom.Capsule`` under the layer's ``Colliders`` scope gives its radius, height,
    ``xformOp:transform`` (the bind placement), ``capfit:part`` and ``capfit:headJoint``
    (matched to ``joint_names``). A capsule whose joint is not in ``joint_names`` is left out.
    """
    from pxr import Sdf  # usd-core: optional and heavy, only for reading an asset folder

    layer = Sdf.Layer.OpenAsAnonymous(str(colliders_layer))
    if layer is None:
        raise OSError(f"cannot read {colliders_layer}")
    index = {name: j for j, name in enumerate(joint_names)}
    severities = severities or {}
    found: list[CapsuleShape] = []

    def value(spec: Any, name: str) -> Any:
        attr = spec.attributes.get(name) if spec is not None else None
        return attr.default if attr is not None else None

    def visit(path: Sdf.Path) -> None:
        spec = layer.GetPrimAtPath(path)
        if spec is None:
            return
        if spec.typeName == "Capsule":
            part = value(spec, "capfit:part") or spec.name
            head = index.get(str(value(spec, "capfit:headJoint") or ""))
            matrix = value(spec, "xformOp:transform")
            if head is not None and matrix is not None:
                placement = np.array(matrix, dtype=np.float64).T  # Gf rows -> column vectors
                found.append(CapsuleShape(
                    str(part), head, float(value(spec, "radius") or 0.0),
                    float(value(spec, "height") or 0.0), placement,
                    severities.get(str(part), "ok"), {"prim_path": str(path)}))
        for child in spec.nameChildren:
            visit(child.path)

    for root in layer.rootPrims:
        visit(root.path)
    return found


def export_asset_folder(folder: Path, out: Path, max_frames_per_clip: int | None = None
                        ) -> GlbStats:
    """Write ``out`` (GLB) from a fitted asset folder: the rig as written to ``rig.usdc``
    (the clips as USD stores them), the colliders of ``colliders.usda``, the QA severities
    and the asset name of ``report.json``."""
    from worker.contracts.report import FitReport  # pydantic models: only this entry point needs them

    report = FitReport.model_validate_json((folder / "report.json").read_bytes())
    rig = load_rig(folder / Path(report.outputs.rig_layer).name)
    severities = dict(report.qa.severities) if report.qa is not None else {}
    for collider in report.colliders:
        if collider.qa is not None:
            severities.setdefault(collider.part, collider.qa.severity)
    capsules = capsules_from_layer(folder / Path(report.outputs.colliders_layer).name,
                                   rig.skeleton.names, severities)
    glb, stats = build_glb(rig, capsules, report.asset, max_frames_per_clip,
                           generator=f"capfit {report.capfit_version}",
                           extras={"input_sha256": report.input.sha256})
    write_glb(out, glb)
    return stats
