"""The node tree, the skins and the skeleton built from them: the first phases of the import.

:func:`read_node_tree` validates the hierarchy and every node's rest transform,
:func:`read_skins` the skins' joints and inverse bind matrices, and :func:`build_joints` makes
the :class:`~worker.core.rig.Skeleton` (skin joints plus the nodes between them) and places the
bind pose (see :mod:`worker.exchange.gltf`). Each returns an immutable value the next phase
takes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from worker.core import transforms as tf
from worker.core.rig import Skeleton, build_skeleton
from worker.exchange.gltf.document import (
    FLOAT,
    GltfDocument,
    NoteLog,
    array_of,
    as_object,
    bad_reference,
    numbers_of,
    parse_error,
    pointer,
    pointer_join,
    ref_of,
    str_of,
)
from worker.issues import CapfitError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class NodeTree:
    """Every node of the file: hierarchy and rest transforms (``n`` nodes)."""

    count: int
    parent: NDArray[np.int64]
    """(n,) parent node, -1 for roots."""
    children: list[list[int]]
    local: FloatArray
    """(n, 4, 4) rest transform relative to the parent."""
    world: FloatArray
    """(n, 4, 4) rest transform in the scene."""
    base_t: FloatArray
    """(n, 3) rest translation (what an animation leaves unanimated)."""
    base_r: FloatArray
    """(n, 4) rest rotation ``(x, y, z, w)``."""
    base_s: FloatArray
    """(n, 3) rest scale."""
    has_matrix: NDArray[np.bool_]
    """(n,) the node gives a ``matrix`` (which may hold shear) instead of TRS."""
    order: list[int]
    """Every node, parents first."""

    def ancestors(self, node: int) -> list[int]:
        """From ``node``'s parent up to its root (:func:`read_node_tree` excludes cycles)."""
        chain = []
        p = int(self.parent[node])
        while p >= 0:
            chain.append(p)
            p = int(self.parent[p])
        return chain


@dataclass(frozen=True)
class Skin:
    index: int
    joints: list[int]
    """Node index of each skin joint."""
    inverse_binds: FloatArray
    """(len(joints), 4, 4)."""


@dataclass(frozen=True)
class JointMap:
    """The skeleton and how its joints relate to the file's nodes and skins."""

    skeleton: Skeleton
    nodes: list[int]
    """The joint nodes in file hierarchy order."""
    of_node: dict[int, int]
    """Node index -> skeleton joint index."""
    by_index: list[int]
    """Skeleton joint index -> node index."""
    geom_binds: list[FloatArray]
    """(4, 4) mesh-space to rig-space transform of each skin's meshes, by skin index."""

    def nearest_joint(self, chain: list[int]) -> int | None:
        """The skeleton joint of the first node of ``chain`` (a node and its ancestors) that
        is a joint, or None."""
        return next((self.of_node[a] for a in chain if a in self.of_node), None)


# --------------------------------------------------------------------------------------------
# Node tree
# --------------------------------------------------------------------------------------------


def read_node_tree(document: GltfDocument) -> NodeTree:
    """Validate ``nodes``: children, a hierarchy without cycles, and every rest transform."""
    nodes = document.items("nodes")
    count = len(nodes)
    parent = np.full(count, -1, dtype=np.int64)
    children: list[list[int]] = [[] for _ in range(count)]
    local = np.zeros((count, 4, 4))
    base_t = np.zeros((count, 3))
    base_r = np.zeros((count, 4))
    base_s = np.ones((count, 3))
    has_matrix = np.zeros(count, dtype=bool)
    for i in range(count):
        ptr = pointer("nodes", i)
        node = as_object(nodes[i], ptr)
        for c, child in enumerate(array_of(node, "children", ptr)):
            where = pointer_join(ptr, "children", c)
            if isinstance(child, bool) or not isinstance(child, int):
                raise parse_error(where, "child index must be an integer")
            if not 0 <= child < count:
                raise bad_reference(where, f"child {child} is not a node (the file has {count})")
            if child == i:
                raise bad_reference(where, f"node {i} lists itself as a child")
            if parent[child] >= 0:
                raise bad_reference(where, f"node {child} has two parents "
                                           f"({int(parent[child])} and {i})")
            parent[child] = i
            children[i].append(child)
        has_matrix[i] = _read_transform(node, ptr, local[i], base_t[i], base_r[i], base_s[i])
    # Parents-first order of every node; nodes never reached sit on a cycle.
    order: list[int] = []
    stack = [i for i in range(count - 1, -1, -1) if parent[i] < 0]
    while stack:
        i = stack.pop()
        order.append(i)
        stack.extend(reversed(children[i]))
    if len(order) != count:
        seen = np.zeros(count, dtype=bool)
        seen[order] = True
        first = int(np.nonzero(~seen)[0][0])
        raise bad_reference(pointer("nodes", first, "children"),
                            f"the node hierarchy has a cycle through node {first}")
    world = local.copy()
    for i in order:
        p = parent[i]
        if p >= 0:
            world[i] = world[p] @ local[i]
    return NodeTree(count, parent, children, local, world, base_t, base_r, base_s, has_matrix,
                    order)


def _read_transform(node: dict[str, Any], ptr: str, local: FloatArray, base_t: FloatArray,
                    base_r: FloatArray, base_s: FloatArray) -> bool:
    """Fill one node's ``(4, 4)`` local matrix and its ``(3,)``, ``(4,)``, ``(3,)`` rest TRS
    in place; True when the node gives a ``matrix``."""
    matrix = numbers_of(node, "matrix", ptr, 16)
    t = numbers_of(node, "translation", ptr, 3)
    r = numbers_of(node, "rotation", ptr, 4)
    s = numbers_of(node, "scale", ptr, 3)
    if matrix is not None:
        m = matrix.reshape(4, 4).T  # glTF stores column-major
        if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
            raise parse_error(pointer_join(ptr, "matrix"), "node matrix is not affine")
        m[3] = [0, 0, 0, 1]
        local[:] = m
        bt, br, bs = tf.decompose_trs(m)
        base_t[:], base_r[:], base_s[:] = bt, br, bs
        return True
    if r is not None:
        norm = float(np.linalg.norm(r))
        if norm < 1e-6:
            raise parse_error(pointer_join(ptr, "rotation"), "rotation quaternion is zero")
        r = r / norm
    base_t[:] = t if t is not None else 0.0
    base_r[:] = r if r is not None else (0.0, 0.0, 0.0, 1.0)
    base_s[:] = s if s is not None else 1.0
    local[:] = tf.compose_trs(base_t, base_r, base_s)
    return False


# --------------------------------------------------------------------------------------------
# Skins
# --------------------------------------------------------------------------------------------


def read_skins(document: GltfDocument, tree: NodeTree) -> list[Skin]:
    """Validate every skin: its joints (distinct nodes) and inverse bind matrices."""
    skins = document.items("skins")
    out: list[Skin] = []
    for s in range(len(skins)):
        ptr = pointer("skins", s)
        skin = as_object(skins[s], ptr)
        joints = []
        for k, node in enumerate(array_of(skin, "joints", ptr, required=True)):
            where = pointer_join(ptr, "joints", k)
            if isinstance(node, bool) or not isinstance(node, int):
                raise parse_error(where, "joint must be a node index")
            if not 0 <= node < tree.count:
                raise bad_reference(where, f"joint {node} is not a node (the file has "
                                           f"{tree.count})")
            joints.append(node)
        if not joints:
            raise parse_error(pointer_join(ptr, "joints"), "skin has no joints")
        if len(set(joints)) != len(joints):
            raise bad_reference(pointer_join(ptr, "joints"), "skin lists a joint twice")
        ref_of(skin, "skeleton", ptr, tree.count, "node", required=False)
        ibm_index = ref_of(skin, "inverseBindMatrices", ptr, len(document.items("accessors")),
                           "accessor", required=False)
        if ibm_index is None:
            ibms = np.tile(np.eye(4), (len(joints), 1, 1))  # the spec's default
        else:
            use = pointer_join(ptr, "inverseBindMatrices")
            flat = document.floats(ibm_index, use, ("MAT4",), (FLOAT,))
            if len(flat) < len(joints):
                raise bad_reference(use, f"accessor {ibm_index} has {len(flat)} matrices for "
                                         f"{len(joints)} joints")
            # Column-major 16 floats -> (4, 4) column-vector matrices.
            ibms = flat[:len(joints)].reshape(-1, 4, 4).transpose(0, 2, 1).copy()
            if not np.allclose(ibms[:, 3], [0, 0, 0, 1], atol=1e-5):
                raise CapfitError("SKIN_BAD_BIND_TRANSFORM", use)
            ibms[:, 3] = [0, 0, 0, 1]
            det = np.linalg.det(ibms[:, :3, :3])
            if (np.abs(det) < 1e-18).any():
                bad = int(np.nonzero(np.abs(det) < 1e-18)[0][0])
                raise CapfitError("SKIN_BAD_BIND_TRANSFORM", pointer_join(use, bad))
        out.append(Skin(s, joints, ibms))
    return out


# --------------------------------------------------------------------------------------------
# The skeleton
# --------------------------------------------------------------------------------------------


def build_joints(document: GltfDocument, tree: NodeTree, skins: list[Skin],
                 notes: NoteLog) -> JointMap:
    """The skeleton of every skin's joints plus the nodes between them, with bind transforms."""
    limits = document.limits
    skin_joints: set[int] = set()
    for skin in skins:
        skin_joints.update(skin.joints)
    # Nodes between two skin joints join the skeleton (derived bind).
    in_skeleton = set(skin_joints)
    for j in skin_joints:
        path: list[int] = []
        for p in tree.ancestors(j):
            if p in skin_joints:
                in_skeleton.update(path)
                break
            path.append(p)
    limits.check("joint count", len(in_skeleton), limits.max_joints, pointer="/skins")
    joint_nodes = [n for n in tree.order if n in in_skeleton]  # file hierarchy order
    slot = {n: k for k, n in enumerate(joint_nodes)}
    parents = [slot[int(tree.parent[n])] if tree.parent[n] >= 0
               and int(tree.parent[n]) in slot else -1 for n in joint_nodes]
    nodes_json = document.items("nodes")
    names = []
    for n in joint_nodes:
        name = str_of(nodes_json[n], "name")
        names.append(name if name else f"joint_{n}")
    # Roots carry their non-joint ancestors' transform: rest_local = world.
    rest = np.stack([tree.world[n] if parents[k] < 0 else tree.local[n]
                     for k, n in enumerate(joint_nodes)])
    bind, has_bind, geom_binds = _binds(tree, skins, joint_nodes, slot, notes)
    skeleton, new_index, found = build_skeleton(names, parents, rest, bind, has_bind)
    if any(n.code == "SKIN_MISSING_BIND_TRANSFORM" for n in found):
        # Expected for in-between nodes; say which kind of joints they are.
        notes.note("IMPORT_GLTF_DERIVED_BINDS", "/skins", count=int((~has_bind).sum()))
    else:
        notes.extend(found)
    of_node = {n: int(new_index[slot[n]]) for n in joint_nodes}
    by_index = [0] * skeleton.joint_count
    for node, k in of_node.items():
        by_index[k] = node
    dupes = len(names) - len(set(skeleton.names))
    if dupes:
        notes.note("IMPORT_GLTF_DUPLICATE_JOINT_NAMES", "/nodes", count=dupes)
    return JointMap(skeleton, joint_nodes, of_node, by_index, geom_binds)


def _binds(tree: NodeTree, skins: list[Skin], joint_nodes: list[int], slot: dict[int, int],
           notes: NoteLog) -> tuple[FloatArray, NDArray[np.bool_], list[FloatArray]]:
    """``(j, 4, 4)`` bind transforms, ``(j,)`` which joints a skin gives one, and each skin's
    ``(4, 4)`` mesh bind transform."""
    bind = np.tile(np.eye(4), (len(joint_nodes), 1, 1))
    has_bind = np.zeros(len(joint_nodes), dtype=bool)
    geom_binds: list[FloatArray] = []
    for skin in skins:
        binds = tf.invert_affine(skin.inverse_binds)
        shared = [k for k, n in enumerate(skin.joints) if has_bind[slot[n]]]
        if shared:
            # bind_kept(j) @ IBM_s(j) is the mesh transform this skin needs; exact when it
            # is the same for every shared joint.
            first = shared[0]
            geom = bind[slot[skin.joints[first]]] @ skin.inverse_binds[first]
            scale = max(1.0, float(np.abs(geom).max()))
            worst = max(float(np.abs(bind[slot[skin.joints[k]]] @ skin.inverse_binds[k]
                                     - geom).max()) for k in shared)
            ptr = pointer("skins", skin.index, "inverseBindMatrices")
            if worst > 1e-5 * scale:
                notes.note("IMPORT_GLTF_SKIN_BIND_MISMATCH", ptr, skin=skin.index,
                           mismatch=f"{worst:.3g}")
            elif not np.allclose(geom, np.eye(4), atol=1e-6 * scale):
                notes.note("IMPORT_GLTF_SKIN_BIND_OFFSET", ptr, skin=skin.index)
            geom_binds.append(geom)
            binds = geom @ binds
        else:
            # Where the bind pose stands: the IBMs map mesh space to joint space, but
            # say nothing of the nodes above the skeleton (a Z-up -> Y-up matrix, an
            # Armature at -90 degrees X and scale 0.01), which the file's rest pose
            # includes. Anchored at a root joint, as Blender's importer does.
            anchor = _bind_anchor(tree, skin, notes)
            geom_binds.append(anchor)
            binds = anchor @ binds
        for k, node in enumerate(skin.joints):
            if not has_bind[slot[node]]:
                bind[slot[node]] = binds[k]
                has_bind[slot[node]] = True
    return bind, has_bind, geom_binds


def _bind_anchor(tree: NodeTree, skin: Skin, notes: NoteLog) -> FloatArray:
    """(4, 4) mesh space -> scene at bind: ``world_rest(r) @ IBM(r)`` for a root joint ``r``.

    This is the spec's skinning matrix of ``r`` in the file's rest pose (node TRS, every
    ancestor included): where the skinned mesh stands when nothing is animated, and, for
    every joint, when the rest pose is the bind pose. Blender's importer does the same
    (``vnode.py``: the armature object at the world transform of the joints' common parent
    node, the root bone at its rest translation and rotation -- Blender drops a root joint's
    own scale --, the mesh skinned into that bind pose). With several roots, the one
    with the most skin joints below it decides (a rest pose that strays from the bind pose
    at one root then moves only that root's part, not the whole character).
    """
    position = {node: k for k, node in enumerate(skin.joints)}
    size: dict[int, int] = {}  # skin index of each root -> skin joints at or below it
    for node in skin.joints:
        top = [a for a in (node, *tree.ancestors(node)) if a in position][-1]
        size[position[top]] = size.get(position[top], 0) + 1
    # Most joints first; dict order (the skin's order of first appearance) breaks ties.
    roots = sorted(size, key=lambda k: -size[k])
    anchors = [(k, tree.world[skin.joints[k]] @ skin.inverse_binds[k]) for k in roots]
    usable = [(k, m) for k, m in anchors if abs(float(np.linalg.det(m[:3, :3]))) > 1e-12]
    if not usable:  # roots hidden by zero scale in the rest pose: no placement to take
        return np.eye(4)
    chosen, anchor = usable[0]
    anchor[3] = [0.0, 0.0, 0.0, 1.0]
    scale = max(1.0, float(np.abs(anchor).max()))
    if any(float(np.abs(m - anchor).max()) > 1e-4 * scale for _k, m in usable[1:]):
        notes.note("IMPORT_GLTF_ROOTS_OFF_BIND_POSE",
                   pointer("skins", skin.index, "inverseBindMatrices"), skin=skin.index,
                   node=skin.joints[chosen])
    if float(np.abs(anchor - np.eye(4)).max()) <= 1e-5:
        # IBMs made from world transforms (Blender's exporter): float32 noise only.
        return np.eye(4)
    return anchor
