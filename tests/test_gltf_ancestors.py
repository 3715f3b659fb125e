"""glTF skeletons and skinned meshes under transformed non-joint ancestors.

Exporters put the skeleton under nodes that carry the file's axis and unit conversion: a Z-up
-> Y-up ``matrix`` node (COLLADA2GLTF), an ``Armature`` / ``Character`` node at -90 degrees
about X with scale 0.01 or 100 (Blender, Mixamo -> three.js, Sketchfab). Some write inverse
bind matrices relative to the skeleton's parent (the ancestors excluded: CesiumMan, the assimp
quad), others relative to the scene (the ancestors included: Blender's exporter). Either way the
glTF spec's skinned vertex is ``sum_j w_j * world(joint_j) @ IBM_j @ v`` with ``world`` over
every ancestor, and the skinned mesh node's own transform and ancestors play no part.

Each case here is one standing character (a 1.8 m elliptic column, 0.30 m wide along X and
0.20 m deep along Z, on a 4-joint chain, plus a rigid hat under the head joint) authored in
the space of its ancestors, so that the spec puts it upright in glTF's Y-up metres. The
expected points are evaluated in the test straight from the file's JSON and arrays (node tree,
inverse bind matrices, weights; no capfit code), and compared with capfit's bind points, the
bind points of the stage ``capfit convert`` writes and UsdSkel's skinned points of that stage
at the clip's key times.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pxr import Usd, UsdGeom, UsdSkel

from tests.conftest import shared_rig
from worker.exchange import load_rig
from worker.exchange.glb_export import pack_glb
from worker.pipeline.convert import convert_file

HEIGHT, WIDTH, DEPTH = 1.8, 0.30, 0.20
JOINT_HEIGHTS = [0.0, 0.9, 1.2, 1.5]  # root, hips, spine, head (a chain)
JOINT_NAMES = ["root", "hips", "spine", "head"]
KEY_TIMES = [0.0, 0.5, 1.0]
TOL = 2e-5  # metres: float32 storage of content scaled by 100 or 0.01


def quat(axis: str, degrees: float) -> list[float]:
    """(x, y, z, w) rotation about a principal axis."""
    half = math.radians(degrees) / 2
    q = [0.0, 0.0, 0.0, math.cos(half)]
    q["xyz".index(axis)] = math.sin(half)
    return q


# Z-up -> Y-up as COLLADA2GLTF writes it (column-major): Z becomes Y, Y becomes -Z.
Z_UP_MATRIX = [1.0, 0, 0, 0, 0, 0, -1, 0, 0, 1, 0, 0, 0, 0, 0, 1]


# --------------------------------------------------------------------------------------------
# The reference: the glTF spec evaluated from the JSON and the binary chunk
# --------------------------------------------------------------------------------------------


def quat_matrix(q: list[float] | np.ndarray) -> np.ndarray:
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def node_local(node: dict[str, Any], pose: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """The node's local matrix (spec 3.5.3: ``matrix``, or T @ R @ S), ``pose`` overriding TRS."""
    if "matrix" in node:
        return np.array(node["matrix"], dtype=np.float64).reshape(4, 4).T
    pose = pose or {}
    m = np.eye(4)
    m[:3, :3] = quat_matrix(pose.get("rotation", node.get("rotation", [0, 0, 0, 1]))) * \
        np.asarray(pose.get("scale", node.get("scale", [1, 1, 1])), dtype=np.float64)
    m[:3, 3] = pose.get("translation", node.get("translation", [0, 0, 0]))
    return m


def node_worlds(doc: dict[str, Any], pose: dict[int, dict[str, np.ndarray]]) -> list[np.ndarray]:
    parent = {c: i for i, n in enumerate(doc["nodes"]) for c in n.get("children", [])}
    local = [node_local(n, pose.get(i)) for i, n in enumerate(doc["nodes"])]
    world: dict[int, np.ndarray] = {}

    def get(i: int) -> np.ndarray:
        if i not in world:
            world[i] = local[i] if i not in parent else get(parent[i]) @ local[i]
        return world[i]

    return [get(i) for i in range(len(doc["nodes"]))]


def read_accessor(doc: dict[str, Any], blob: bytes, index: int) -> np.ndarray:
    """Tightly packed float32 / uint8 / uint16 accessors (what :func:`build_case` writes)."""
    acc = doc["accessors"][index]
    view = doc["bufferViews"][acc["bufferView"]]
    dtype = {5126: "<f4", 5121: "<u1", 5123: "<u2"}[acc["componentType"]]
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc["type"]]
    raw = np.frombuffer(blob, dtype=dtype, count=acc["count"] * width,
                        offset=view.get("byteOffset", 0) + acc.get("byteOffset", 0))
    return raw.reshape(acc["count"], width).astype(np.float64)


def pose_at(doc: dict[str, Any], blob: bytes, time: float) -> dict[int, dict[str, np.ndarray]]:
    """Channel values at one of the key times (no interpolation needed there)."""
    pose: dict[int, dict[str, np.ndarray]] = {}
    for anim in doc.get("animations", []):
        for channel in anim["channels"]:
            sampler = anim["samplers"][channel["sampler"]]
            times = read_accessor(doc, blob, sampler["input"])[:, 0]
            (key,) = np.nonzero(np.abs(times - time) < 1e-6)[0]
            values = read_accessor(doc, blob, sampler["output"])
            target = channel["target"]
            pose.setdefault(target["node"], {})[target["path"]] = values[key]
    return pose


def spec_points(doc: dict[str, Any], blob: bytes, time: float | None) -> dict[str, np.ndarray]:
    """World-space points of every mesh node (by node name): skinned per the spec, unskinned
    by their node's world transform. ``time`` None: the rest pose (node TRS as written)."""
    world = node_worlds(doc, pose_at(doc, blob, time) if time is not None else {})
    out = {}
    for i, node in enumerate(doc["nodes"]):
        if "mesh" not in node:
            continue
        attrs = doc["meshes"][node["mesh"]]["primitives"][0]["attributes"]
        pts = read_accessor(doc, blob, attrs["POSITION"])
        homog = np.concatenate([pts, np.ones((len(pts), 1))], axis=1)
        if "skin" not in node:
            out[node["name"]] = (homog @ world[i].T)[:, :3]
            continue
        skin = doc["skins"][node["skin"]]
        ibms = read_accessor(doc, blob, skin["inverseBindMatrices"]).reshape(-1, 4, 4)
        ibms = ibms.transpose(0, 2, 1)  # column-major in the file
        mats = np.array([world[j] @ ibm for j, ibm in zip(skin["joints"], ibms, strict=True)])
        joints = read_accessor(doc, blob, attrs["JOINTS_0"]).astype(np.int64)
        weights = read_accessor(doc, blob, attrs["WEIGHTS_0"])
        skinned = np.zeros((len(pts), 3))
        for c in range(4):
            moved = np.einsum("nij,nj->ni", mats[joints[:, c]], homog)[:, :3]
            skinned += weights[:, c:c + 1] * moved
        out[node["name"]] = skinned
    return out


# --------------------------------------------------------------------------------------------
# The files
# --------------------------------------------------------------------------------------------


@dataclass
class Case:
    """Where the skeleton and the skinned mesh node sit, and which IBM convention is used.

    ``skeleton_above``: non-joint ancestors of the root joint, outermost first. ``mesh_above``:
    an int puts the mesh node under that ``skeleton_above`` node, a list gives it its own branch
    of ancestors at the scene root. ``ibms``: ``"parent"`` (relative to the skeleton's parent:
    the ancestors excluded) or ``"world"`` (the ancestors included). ``animate``: index into
    ``skeleton_above`` of an ancestor whose translation the clip animates. ``skeleton_hint``:
    write ``skin.skeleton`` (default: with ``"parent"`` IBMs, as COLLADA2GLTF does).
    ``on_root``: put the one TRS ``skeleton_above`` node's transform on the root joint itself
    instead of on an ancestor.
    """

    name: str
    skeleton_above: list[dict[str, Any]]
    mesh_above: int | list[dict[str, Any]]
    mesh_node: dict[str, Any] = field(default_factory=dict)
    ibms: str = "parent"
    animate: int | None = None
    meters_per_unit: float = 1.0
    """What capfit's stage should say (a uniform ancestor scale goes there)."""
    skeleton_hint: bool | None = None
    on_root: bool = False


CASES = [
    # (a) COLLADA2GLTF / CesiumMan: Z-up -> Y-up matrix, a plain node, the mesh node beside.
    Case("matrix_z_up", [{"name": "Z_UP", "matrix": Z_UP_MATRIX}, {"name": "Skeleton"}], 0),
    # (b) Blender / Mixamo: Armature at -90 degrees X, scale 0.01, the mesh node its child.
    Case("armature_cm", [{"name": "Armature", "translation": [0.5, 0.0, -0.25],
                          "rotation": quat("x", -90), "scale": [0.01] * 3}], 0,
         animate=0, meters_per_unit=0.01),
    # (c) the same at scale 100 (the assimp quad's Armature matrix).
    Case("armature_x100", [{"name": "Armature", "rotation": quat("x", -90),
                            "scale": [100.0] * 3}], 0, animate=0, meters_per_unit=100.0),
    # (d) only the mesh node is under transformed nodes: the spec ignores them all.
    Case("mesh_branch_only", [], [{"name": "Props", "translation": [3.0, 0.0, 1.0],
                                   "rotation": quat("z", 90), "scale": [2.0] * 3}],
         mesh_node={"translation": [0.0, 5.0, 0.0], "scale": [10.0] * 3}),
    # (e) both: a matrix and a scaled, moved Armature above the skeleton; the mesh node in a
    # rotated, scaled branch of its own, with its own transform.
    Case("both", [{"name": "Z_UP", "matrix": Z_UP_MATRIX},
                  {"name": "Armature", "translation": [1.0, 2.0, 3.0], "scale": [0.01] * 3}],
         [{"name": "Group", "rotation": quat("y", 45), "scale": [3.0] * 3}],
         mesh_node={"translation": [0.0, 0.0, 7.0], "rotation": quat("x", 30)},
         animate=1, meters_per_unit=0.01),
]
ALL = [Case(c.name + "_" + ibms, c.skeleton_above, c.mesh_above, c.mesh_node, ibms, c.animate,
            c.meters_per_unit) for c in CASES for ibms in ("parent", "world")] + [
    # Two layouts where Blender's importer departs from the spec (measured with bpy 5.0.1):
    # world IBMs plus skin.skeleton make it take the IBMs as relative to the Armature and lay
    # the character down; a root joint's own scale is dropped from Blender's bind pose (1.8 cm).
    Case("armature_cm_world_skeleton_hint", CASES[1].skeleton_above, 0, ibms="world",
         animate=0, meters_per_unit=0.01, skeleton_hint=True),
    Case("root_joint_x100", CASES[2].skeleton_above, [], ibms="world", meters_per_unit=100.0,
         on_root=True),
]


def column() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The standing character in glTF world space (Y up, metres).

    Returns points (n, 3), triangles (f, 3), joint indices (n, 4) and weights (n, 4): each
    ring blends linearly between the two chain joints around its height.
    """
    segments = 8
    heights = np.linspace(0.0, HEIGHT, 19)
    angles = np.arange(segments) * 2 * math.pi / segments
    ring = np.stack([WIDTH / 2 * np.cos(angles), np.zeros(segments),
                     DEPTH / 2 * np.sin(angles)], axis=1)
    points = np.concatenate([ring + np.array([0.0, h, 0.0]) for h in heights])
    tris = []
    for r in range(len(heights) - 1):
        for s in range(segments):
            a, b = r * segments + s, r * segments + (s + 1) % segments
            tris += [[a, b, b + segments], [a, b + segments, a + segments]]
    joints = np.zeros((len(points), 4), dtype=np.int64)
    weights = np.zeros((len(points), 4))
    for v, y in enumerate(points[:, 1]):
        k = int(np.searchsorted(JOINT_HEIGHTS, y, side="right")) - 1
        if k >= len(JOINT_HEIGHTS) - 1:
            joints[v, 0], weights[v, 0] = len(JOINT_HEIGHTS) - 1, 1.0
            continue
        s = (y - JOINT_HEIGHTS[k]) / (JOINT_HEIGHTS[k + 1] - JOINT_HEIGHTS[k])
        joints[v, :2] = k, k + 1
        weights[v, :2] = 1.0 - s, s
    return points, np.array(tris), joints, weights


def hat_world() -> np.ndarray:
    """(3, 3) the hat triangle in world space, 0.25 m above the head joint."""
    return np.array([[-0.05, 1.75, 0.0], [0.05, 1.75, 0.0], [0.0, 1.80, 0.0]])


def build_case(case: Case) -> tuple[dict[str, Any], bytes]:
    """The GLB document and binary chunk of one case, authored in its ancestors' space."""
    blob = bytearray()
    accessors: list[dict[str, Any]] = []
    views: list[dict[str, Any]] = []

    def accessor(arr: np.ndarray, ctype: int, kind: str) -> int:
        raw = np.ascontiguousarray(arr, dtype={5126: "<f4", 5121: "<u1", 5123: "<u2"}[ctype])
        while len(blob) % 4:
            blob.append(0)
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": raw.nbytes})
        blob.extend(raw.tobytes())
        acc: dict[str, Any] = {"bufferView": len(views) - 1, "componentType": ctype,
                               "count": len(arr), "type": kind}
        if kind == "VEC3":
            acc["min"] = np.min(arr, axis=0).tolist()
            acc["max"] = np.max(arr, axis=0).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    nodes: list[dict[str, Any]] = []
    scene: list[int] = []

    def add(node: dict[str, Any], parent: int | None) -> int:
        nodes.append(dict(node, children=[]))
        index = len(nodes) - 1
        (scene if parent is None else nodes[parent]["children"]).append(index)
        return index

    # Ancestors of the skeleton; A is their combined transform (content space -> world).
    parent = None
    above = np.eye(4)
    above_nodes = []
    for node in case.skeleton_above:
        if not case.on_root:
            parent = add(node, parent)
            above_nodes.append(parent)
        above = above @ node_local(node)
    inv_above = np.linalg.inv(above)
    # Joints are plain translations in content space (as exporters write them), at the
    # content-space images of their world positions.
    world_joints = np.array([[0.0, h, 0.0, 1.0] for h in JOINT_HEIGHTS])
    content_joints = (world_joints @ inv_above.T)[:, :3]
    joint_nodes = []
    for k, name in enumerate(JOINT_NAMES):
        offset = content_joints[k] - (content_joints[k - 1] if k else 0.0)
        joint: dict[str, Any] = {"name": name, "translation": offset.tolist()}
        if k == 0 and case.on_root:  # A @ T(c) = T(A c) R S for one TRS node with uniform S
            (only,) = case.skeleton_above
            joint = dict(only, name=name, translation=(above @ [*offset, 1.0])[:3].tolist())
        parent = add(joint, parent)
        joint_nodes.append(parent)
    # The rigid hat under the head joint: its node carries the offset, its points the shape.
    lin_inv = inv_above[:3, :3]
    hat = hat_world() - [0.0, JOINT_HEIGHTS[-1], 0.0]
    hat_offset = lin_inv @ [0.0, 0.25, 0.0]
    hat_points = (hat - [0.0, 0.25, 0.0]) @ lin_inv.T
    hat_mesh = {"name": "hat", "primitives": [{"attributes": {
        "POSITION": accessor(hat_points, 5126, "VEC3")}}]}
    add({"name": "hat", "translation": hat_offset.tolist(), "mesh": 1}, joint_nodes[-1])

    points, tris, joints, weights = column()
    homog = np.concatenate([points, np.ones((len(points), 1))], axis=1)
    joint_world = [above @ node_local({"translation": c}) for c in content_joints]
    if case.ibms == "parent":  # mesh space = content space, IBM = inverse(joint in content)
        mesh_points = (homog @ inv_above.T)[:, :3]
        ibms = np.array([np.linalg.inv(inv_above @ w) for w in joint_world])
    else:  # mesh space = world, IBM = inverse(joint world)
        mesh_points = points
        ibms = np.array([np.linalg.inv(w) for w in joint_world])
    body = {"name": "body", "primitives": [{
        "attributes": {"POSITION": accessor(mesh_points, 5126, "VEC3"),
                       "JOINTS_0": accessor(joints, 5121, "VEC4"),
                       "WEIGHTS_0": accessor(weights, 5126, "VEC4")},
        "indices": accessor(tris.reshape(-1), 5123, "SCALAR")}]}
    skin: dict[str, Any] = {"joints": joint_nodes,
                            "inverseBindMatrices": accessor(
                                ibms.transpose(0, 2, 1).reshape(-1, 16), 5126, "MAT4")}
    if case.skeleton_hint if case.skeleton_hint is not None else case.ibms == "parent":
        skin["skeleton"] = joint_nodes[0]  # COLLADA2GLTF writes it; Blender's exporter not
    mesh_parent: int | None
    if isinstance(case.mesh_above, int):
        mesh_parent = above_nodes[case.mesh_above]
    else:
        mesh_parent = None
        for node in case.mesh_above:
            mesh_parent = add(node, mesh_parent)
    add({"name": "body", "mesh": 0, "skin": 0, **case.mesh_node}, mesh_parent)

    # A clip: the hips move, the spine bends, an ancestor may move (all keys at KEY_TIMES;
    # the first key is the rest pose).
    times = accessor(np.array(KEY_TIMES), 5126, "SCALAR")
    hips = nodes[joint_nodes[1]]["translation"]
    step = lin_inv @ [0.05, 0.02, 0.0]
    samplers = [
        {"input": times, "output": accessor(np.array([hips + k * step for k in range(3)]),
                                            5126, "VEC3")},
        {"input": times, "output": accessor(np.array(
            [quat_about(lin_inv @ [1.0, 0.0, 0.0], deg) for deg in (0, 30, 60)]), 5126, "VEC4")},
    ]
    channels = [{"sampler": 0, "target": {"node": joint_nodes[1], "path": "translation"}},
                {"sampler": 1, "target": {"node": joint_nodes[2], "path": "rotation"}}]
    if case.animate is not None:
        node = nodes[above_nodes[case.animate]]
        base = np.array(node.get("translation", [0.0, 0.0, 0.0]))
        samplers.append({"input": times, "output": accessor(
            np.array([base + np.array([0.0, 0.0, 0.1 * k]) for k in range(3)]), 5126, "VEC3")})
        channels.append({"sampler": 2, "target": {"node": above_nodes[case.animate],
                                                  "path": "translation"}})
    for node in nodes:
        if not node["children"]:
            del node["children"]
    doc = {"asset": {"version": "2.0", "generator": "capfit ancestor test"},
           "scene": 0, "scenes": [{"nodes": scene}], "nodes": nodes,
           "meshes": [body, hat_mesh], "skins": [skin],
           "animations": [{"name": "bend", "samplers": samplers, "channels": channels}],
           "accessors": accessors, "bufferViews": views,
           "buffers": [{"byteLength": len(blob)}]}
    return doc, bytes(blob)


def quat_about(axis: np.ndarray, degrees: float) -> list[float]:
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    half = math.radians(degrees) / 2
    return [*(axis * math.sin(half)).tolist(), math.cos(half)]


def write_case(case: Case, folder: Path) -> Path:
    path = folder / f"{case.name}.glb"
    path.write_bytes(pack_glb(*build_case(case)))
    return path


# --------------------------------------------------------------------------------------------
# Reading capfit's stage with usd-core
# --------------------------------------------------------------------------------------------


def _matrix(gf: Any) -> np.ndarray:
    return np.array(gf, dtype=np.float64).T  # Gf is row-vector: transpose to column-vector


def _apply(m: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ m[:3, :3].T + m[:3, 3]


def stage_bind_points(stage: Usd.Stage) -> dict[str, np.ndarray]:
    """points x geomBindTransform x SkelRoot world, in metres, per skinned mesh prim name."""
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    out = {}
    for prim in stage.Traverse():
        if prim.IsA(UsdGeom.Mesh) and prim.HasAPI(UsdSkel.BindingAPI):
            root = UsdSkel.Root.Find(prim)
            root_world = _matrix(UsdGeom.Xformable(root.GetPrim())
                                 .ComputeLocalToWorldTransform(Usd.TimeCode.Default()))
            geom = _matrix(UsdSkel.BindingAPI(prim).GetGeomBindTransformAttr().Get())
            pts = np.array(UsdGeom.Mesh(prim).GetPointsAttr().Get(), dtype=np.float64)
            out[prim.GetName()] = _apply(root_world @ geom, pts) * mpu
    return out


def stage_skinned_points(stage: Usd.Stage, seconds: float) -> dict[str, np.ndarray]:
    """UsdSkel's skinned points at ``seconds``, skeleton space -> world, in metres."""
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    time = Usd.TimeCode(seconds * stage.GetTimeCodesPerSecond())
    cache = UsdSkel.Cache()
    out = {}
    for root_prim in stage.Traverse():
        if not root_prim.IsA(UsdSkel.Root):
            continue
        root = UsdSkel.Root(root_prim)
        cache.Populate(root, Usd.PrimDefaultPredicate)
        for binding in cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate):
            skel_query = cache.GetSkelQuery(binding.GetSkeleton())
            skel_world = _matrix(UsdGeom.Xformable(binding.GetSkeleton().GetPrim())
                                 .ComputeLocalToWorldTransform(time))
            xforms = skel_query.ComputeSkinningTransforms(time)
            for query in binding.GetSkinningTargets():
                prim = query.GetPrim()
                points = prim.GetAttribute("points").Get(time)
                assert query.ComputeSkinnedPoints(xforms, points, time)
                out[prim.GetName()] = _apply(skel_world, np.array(points, np.float64)) * mpu
    return out


# --------------------------------------------------------------------------------------------
# The tests
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", ALL, ids=[c.name for c in ALL])
def test_reference_stands_upright(case: Case) -> None:
    """The file is what it claims: the spec puts the character upright, 1.8 m, at rest."""
    doc, blob = build_case(case)
    rest = spec_points(doc, blob, None)
    np.testing.assert_allclose(rest["body"], column()[0], atol=TOL)
    np.testing.assert_allclose(rest["hat"], hat_world(), atol=TOL)


@pytest.mark.parametrize("case", ALL, ids=[c.name for c in ALL])
def test_bind_pose_and_stage_follow_the_spec(case: Case, tmp_path: Path) -> None:
    path = write_case(case, tmp_path)
    doc, blob = build_case(case)
    rest = spec_points(doc, blob, None)

    # (1) capfit's bind points, in glTF's Y-up metres.
    rig = load_rig(path)
    assert rig.up_axis == "Y" and rig.meters_per_unit == 1.0
    got = {m.name: m.bind_points() for m in rig.meshes}
    assert sorted(got) == ["body", "hat"]
    for name, expected in rest.items():
        np.testing.assert_allclose(got[name], expected, atol=TOL, err_msg=name)

    # (2) the stage capfit writes: bind placement, units, up axis, standing height.
    stage_path = tmp_path / f"{case.name}.usda"
    convert_file(path, stage_path)
    stage = Usd.Stage.Open(str(stage_path))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(case.meters_per_unit, rel=1e-6)
    bind = stage_bind_points(stage)
    for name, expected in rest.items():
        np.testing.assert_allclose(bind[name], expected, atol=TOL, err_msg=name)
    extent = np.ptp(bind["body"], axis=0)
    np.testing.assert_allclose(extent, [WIDTH, HEIGHT, DEPTH], atol=TOL)

    # (3) UsdSkel's skinning of the stage at the clip's keys = the spec's skinning.
    for seconds in KEY_TIMES:
        expected_at = spec_points(doc, blob, seconds)
        skinned = stage_skinned_points(stage, seconds)
        for name, expected in expected_at.items():
            np.testing.assert_allclose(skinned[name], expected, atol=TOL,
                                       err_msg=f"{name} at {seconds} s")
    # The clip moves things: the last key is not the rest pose.
    assert np.abs(spec_points(doc, blob, 1.0)["body"] - rest["body"]).max() > 0.05


def test_root_joints_disagreeing_are_noted(tmp_path: Path) -> None:
    """Two root joints whose rest pose puts them in different places relative to their bind:
    the bind pose follows the root with more joints, and a note says so."""
    case = ALL[0]
    doc, blob = build_case(case)
    # A second root: one extra joint beside the chain, bound 1 unit away from its rest.
    doc["nodes"].append({"name": "prop_joint", "translation": [0.0, 0.0, 0.0]})
    skeleton_node = next(i for i, n in enumerate(doc["nodes"]) if n.get("name") == "Skeleton")
    doc["nodes"][skeleton_node]["children"].append(len(doc["nodes"]) - 1)
    ibm = np.eye(4)
    ibm[:3, 3] = [0.0, 0.0, -1.0]
    ibm_acc = doc["skins"][0]["inverseBindMatrices"]
    old = read_accessor(doc, blob, ibm_acc).reshape(-1, 4, 4)
    flat = np.concatenate([old, ibm.T[None]]).reshape(-1, 16).astype("<f4").tobytes()
    blob = blob + flat
    doc["bufferViews"].append({"buffer": 0, "byteOffset": len(blob) - len(flat),
                               "byteLength": len(flat)})
    doc["accessors"][ibm_acc] = dict(doc["accessors"][ibm_acc], count=5,
                                     bufferView=len(doc["bufferViews"]) - 1)
    doc["skins"][0]["joints"].append(len(doc["nodes"]) - 1)
    doc["buffers"][0]["byteLength"] = len(blob)
    path = tmp_path / "two_roots.glb"
    path.write_bytes(pack_glb(doc, blob))
    rig = load_rig(path)
    body = next(m for m in rig.meshes if m.name == "body")
    np.testing.assert_allclose(body.bind_points(), column()[0], atol=TOL)
    notes = [n for n in rig.notes if n.pointer == "/skins/0/inverseBindMatrices"]
    assert len(notes) == 1 and "placed by root node" in notes[0].message


# --------------------------------------------------------------------------------------------
# CesiumMan: Blender reads it 0.312 x 1.138 x 1.507 m (x, y, z; Z up) -- standing, 1.51 m
# --------------------------------------------------------------------------------------------


@pytest.mark.shared
def test_cesium_man_stands(tmp_path: Path) -> None:
    out = tmp_path / "CesiumMan.usda"
    convert_file(shared_rig("CesiumMan.glb"), out)
    stage = Usd.Stage.Open(str(out))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    pts = np.concatenate(list(stage_bind_points(stage).values()))
    x, y, z = np.ptp(pts, axis=0)  # Y up: height is y, depth is z
    # Blender's extents (bpy 5.0.1, Z up, so its y is our z): 0.3120 x 1.1383 x 1.5066.
    np.testing.assert_allclose([x, z, y], [0.3120, 1.1383, 1.5066], rtol=0.01)
    assert abs(float(pts[:, 1].min())) < 0.01  # feet on the ground

