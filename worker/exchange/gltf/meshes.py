"""The mesh phase of the import: skinned and rigidly bound primitives as :class:`Mesh`.

Runs after :func:`~worker.exchange.gltf.skeleton.build_joints`: it needs the node tree, the
skins, and the skeleton's joints (for the influences and the rigid binds).
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np
from numpy.typing import NDArray

from worker.core.rig import Mesh, check_negative_weights
from worker.exchange.gltf.document import (
    FLOAT,
    JOINT_INDEX_TYPES,
    UNSIGNED_INDEX_TYPES,
    GltfDocument,
    NoteLog,
    array_of,
    as_object,
    bad_reference,
    int_of,
    parse_error,
    pointer,
    pointer_join,
    ref_of,
    str_of,
)
from worker.exchange.gltf.skeleton import JointMap, NodeTree, Skin
from worker.issues import CapfitError

FloatArray = NDArray[np.float64]

MODE_NAMES = {0: "POINTS", 1: "LINES", 2: "LINE_LOOP", 3: "LINE_STRIP", 4: "TRIANGLES",
              5: "TRIANGLE_STRIP", 6: "TRIANGLE_FAN"}
_SET_ATTRIBUTE = re.compile(r"^(JOINTS|WEIGHTS)_(\d+)$")


class MeshReader:
    """Reads the meshes of the default scene's mesh nodes (:meth:`read`, once).

    Parameters
    ----------
    document : GltfDocument
    tree : NodeTree
    skins : list of Skin
    joints : JointMap
    notes : NoteLog
        Where survivable findings go.
    """

    def __init__(self, document: GltfDocument, tree: NodeTree, skins: list[Skin],
                 joints: JointMap, notes: NoteLog) -> None:
        self.doc = document
        self.tree = tree
        self.skins = skins
        self.joints = joints
        self.notes = notes
        self.limits = document.limits
        self.vertex_total = 0
        """Vertices read so far (bounded by ``limits.max_vertices``)."""
        self.mesh_names: set[str] = set()
        """Names given so far (each mesh's is unique)."""

    def mesh_nodes(self) -> list[int]:
        """Nodes with a mesh, in the default scene (all nodes when the file has no scene)."""
        scenes = self.doc.items("scenes")
        if not scenes:
            reachable = list(self.tree.order)
        else:
            scene_index = ref_of(self.doc.json, "scene", "", len(scenes), "scene", required=False)
            ptr = pointer("scenes", scene_index or 0)
            scene = as_object(scenes[scene_index or 0], ptr)
            reachable = []
            stack = []
            for k, root in enumerate(array_of(scene, "nodes", ptr)):
                where = pointer_join(ptr, "nodes", k)
                if isinstance(root, bool) or not isinstance(root, int) or \
                        not 0 <= root < self.tree.count:
                    raise bad_reference(where, f"scene root {root!r:.20} is not a node")
                stack.append(root)
            stack.reverse()  # visit the scene roots in their order
            seen: set[int] = set()
            while stack:
                n = stack.pop()
                if n in seen:
                    continue
                seen.add(n)
                reachable.append(n)
                stack.extend(reversed(self.tree.children[n]))
        nodes = self.doc.items("nodes")
        return [n for n in reachable if "mesh" in nodes[n]]

    def read(self) -> list[Mesh]:
        meshes: list[Mesh] = []
        nodes = self.doc.items("nodes")
        mesh_count = len(self.doc.items("meshes"))
        for n in self.mesh_nodes():
            node_ptr = pointer("nodes", n)
            node = nodes[n]
            mesh_index = ref_of(node, "mesh", node_ptr, mesh_count, "mesh")
            assert mesh_index is not None
            skin_index = ref_of(node, "skin", node_ptr, len(self.skins), "skin", required=False)
            skin = self.skins[skin_index] if skin_index is not None else None
            meshes.extend(self._node_meshes(n, mesh_index, skin))
        return meshes

    def _node_meshes(self, n: int, mesh_index: int, skin: Skin | None) -> list[Mesh]:
        mptr = pointer("meshes", mesh_index)
        mesh = self.doc.item("meshes", mesh_index)
        primitives = array_of(mesh, "primitives", mptr, required=True)
        groups: dict[tuple[Any, ...], list[int]] = {}
        prims: list[dict[str, Any]] = []
        for p, prim_value in enumerate(primitives):
            pptr = pointer_join(mptr, "primitives", p)
            prim = as_object(prim_value, pptr)
            prims.append(prim)
            attrs = as_object(prim.get("attributes"), pointer_join(pptr, "attributes"))
            mode = int_of(prim, "mode", pptr, default=4, maximum=6)
            if mode < 4:
                self.notes.note("IMPORT_GLTF_PRIMITIVE_NOT_TRIANGLES", pptr, mode=MODE_NAMES[mode])
                continue
            if "POSITION" not in attrs:
                self.notes.note("IMPORT_GLTF_PRIMITIVE_NO_POSITION", pptr)
                continue
            pos_use = pointer_join(pptr, "attributes", "POSITION")
            self.doc.check_use(attrs["POSITION"], pos_use, ("VEC3",), None)
            extensions = as_object(prim.get("extensions", {}), pointer_join(pptr, "extensions"))
            if "KHR_draco_mesh_compression" in extensions and \
                    "bufferView" not in self.doc.item("accessors", attrs["POSITION"]):
                # Without the (optional) uncompressed fallback the accessors hold no data.
                raise CapfitError("IMPORT_UNSUPPORTED_FEATURE", pptr,
                                  detail="Draco-compressed primitive without uncompressed data")
            if array_of(prim, "targets", pptr):
                self.notes.note("IMPORT_GLTF_MORPH_TARGETS_IGNORED", "/meshes")
            sets = self._influence_sets(attrs, pointer_join(pptr, "attributes"))
            skinned = skin is not None and bool(sets)
            key = (attrs["POSITION"], tuple(sets) if skinned else ())
            groups.setdefault(key, []).append(p)
        out = []
        for (_pos, sets), members in groups.items():
            mesh_obj = self._group_mesh(n, mesh_index, mesh, prims, members, skin if sets else None,
                                        list(sets), multi=len(groups) > 1)
            if mesh_obj is not None:
                out.append(mesh_obj)
        return out

    def _influence_sets(self, attrs: dict[str, Any], ptr: str) -> list[tuple[int, int, int]]:
        """``(set number, JOINTS accessor, WEIGHTS accessor)`` for every influence set."""
        found: dict[str, dict[int, int]] = {"JOINTS": {}, "WEIGHTS": {}}
        for name, value in attrs.items():
            m = _SET_ATTRIBUTE.match(name)
            if m:
                if isinstance(value, bool) or not isinstance(value, int):
                    raise parse_error(pointer_join(ptr, name), "attribute must be an accessor index")
                found[m.group(1)][int(m.group(2))] = value
        if found["JOINTS"].keys() != found["WEIGHTS"].keys():
            odd = sorted(found["JOINTS"].keys() ^ found["WEIGHTS"].keys())[0]
            raise parse_error(ptr, f"JOINTS_{odd} and WEIGHTS_{odd} must come in pairs")
        return [(k, found["JOINTS"][k], found["WEIGHTS"][k]) for k in sorted(found["JOINTS"])]

    def _group_mesh(self, n: int, mesh_index: int, mesh: dict[str, Any],
                    prims: list[dict[str, Any]], members: list[int], skin: Skin | None,
                    sets: list[tuple[int, int, int]], multi: bool) -> Mesh | None:
        first_ptr = pointer("meshes", mesh_index, "primitives", members[0])
        attr_ptr = pointer_join(first_ptr, "attributes")
        pos_index = prims[members[0]]["attributes"]["POSITION"]
        pos_use = pointer_join(attr_ptr, "POSITION")
        self.doc.check_use(pos_index, pos_use, ("VEC3",), None)
        vcount = self.doc.accessor_info(pos_index).count
        rigid_joint = None
        if skin is None:
            rigid_joint = self.joints.nearest_joint([n, *self.tree.ancestors(n)])
            if rigid_joint is None:
                self.notes.note("SKIN_UNUSED_MESH", pointer("nodes", n))
                return None
        self.vertex_total += vcount
        self.limits.check("vertex count", self.vertex_total, self.limits.max_vertices,
                          pointer=pos_use)
        points = self.doc.floats(pos_index, pos_use, ("VEC3",))
        faces = [self._triangles(prims[p], pointer("meshes", mesh_index, "primitives", p), vcount)
                 for p in members]
        tri = (faces[0] if len(faces) == 1 else np.concatenate(faces) if faces
               else np.zeros((0, 3), dtype=np.int32))
        if skin is not None:
            indices, weights = self._influences(skin, sets, attr_ptr, vcount)
            geom_bind = self.joints.geom_binds[skin.index].copy()
        else:
            assert rigid_joint is not None
            indices = np.full((vcount, 1), rigid_joint, dtype=np.int32)
            weights = np.ones((vcount, 1))
            geom_bind = self._rigid_bind(n, rigid_joint)
        base = (str_of(self.doc.items("nodes")[n], "name") or str_of(mesh, "name")
                or f"mesh_{mesh_index}")
        name = f"{base}_{members[0]}" if multi else base
        unique, k = name, 1
        while unique in self.mesh_names:
            unique = f"{name}_{k}"
            k += 1
        self.mesh_names.add(unique)
        # Vertices a skin leaves without weight follow the joint the mesh node hangs under.
        parent_joint = (rigid_joint if skin is None
                        else self.joints.nearest_joint([n, *self.tree.ancestors(n)]))
        return Mesh(
            name=unique,
            points=points,
            face_vertex_counts=np.full(len(tri), 3, dtype=np.int32),
            face_vertex_indices=tri.reshape(-1).astype(np.int32, copy=False),
            joint_indices=indices,
            joint_weights=weights,
            geom_bind=geom_bind,
            rigid_joint=rigid_joint,
            parent_joint=parent_joint,
        )

    def _rigid_bind(self, n: int, joint: int) -> FloatArray:
        """Mesh-to-rig transform at bind for a mesh rigidly following ``joint``.

        ``bind(joint) @ (joint -> mesh node in the rest pose)``: equal to the node's world
        transform when bind and rest agree, and keeps the mesh on the joint when they do not.
        """
        joint_node = self.joints.by_index[joint]
        rel = np.eye(4)
        a = n
        while a != joint_node:
            rel = self.tree.local[a] @ rel
            a = int(self.tree.parent[a])
        return self.joints.skeleton.bind_world[joint] @ rel

    def _triangles(self, prim: dict[str, Any], pptr: str, vcount: int) -> NDArray[np.integer]:
        """(f, 3) triangle vertex indices of one primitive (strips and fans converted), int32
        or int64."""
        mode = int_of(prim, "mode", pptr, default=4, maximum=6)
        if "indices" in prim:
            index = ref_of(prim, "indices", pptr, len(self.doc.items("accessors")), "accessor")
            assert index is not None
            use = pointer_join(pptr, "indices")
            # Checked as stored (unsigned) and then narrowed: every index is below the vertex
            # count, so int32 holds it, and no int64 copy of a large index array is made.
            stored = self.doc.ints(index, use, ("SCALAR",), UNSIGNED_INDEX_TYPES, stored=True)[:, 0]
            if len(stored) and int(stored.max()) >= vcount:
                raise bad_reference(use, f"vertex index {int(stored.max())} >= vertex count {vcount}")
            idx = stored.astype(np.int32)
        else:
            idx = np.arange(vcount, dtype=np.int32)
        if mode == 4:
            if len(idx) % 3:
                raise parse_error(pptr, f"{len(idx)} triangle indices is not a multiple of 3")
            return idx.reshape(-1, 3)
        if len(idx) < 3:
            return np.zeros((0, 3), dtype=np.int64)
        i = np.arange(len(idx) - 2)
        if mode == 5:  # strip: every other triangle flips to keep the winding
            odd = (i % 2).astype(bool)
            tri = np.stack([idx[i], idx[i + 1 + odd], idx[i + 2 - odd]], axis=1)
            degenerate = ((tri[:, 0] == tri[:, 1]) | (tri[:, 1] == tri[:, 2])
                          | (tri[:, 0] == tri[:, 2]))
            return tri[~degenerate]  # strip restarts are encoded as degenerate triangles
        return np.stack([idx[i + 1], idx[i + 2], np.full_like(i, idx[0])], axis=1)  # fan

    def _influences(self, skin: Skin, sets: list[tuple[int, int, int]], attr_ptr: str,
                    vcount: int) -> tuple[NDArray[np.int32], FloatArray]:
        joint_cols, weight_cols = [], []
        for k, j_acc, w_acc in sets:
            j_use = pointer_join(attr_ptr, f"JOINTS_{k}")
            w_use = pointer_join(attr_ptr, f"WEIGHTS_{k}")
            for use, acc in ((j_use, j_acc), (w_use, w_acc)):
                self.doc.check_use(acc, use, ("VEC4",), None)
                if self.doc.accessor_info(acc).count != vcount:
                    raise bad_reference(use, f"has {self.doc.accessor_info(acc).count} elements, "
                                             f"POSITION has {vcount}")
            joints = self.doc.ints(j_acc, j_use, ("VEC4",), JOINT_INDEX_TYPES)
            weights = self.doc.floats(w_acc, w_use, ("VEC4",), (FLOAT, 5121, 5123),
                                      require_normalized=True)
            # The shared rule: float noise down to -1e-3 is clamped by validate_rig.
            check_negative_weights(weights, w_use)
            used = weights != 0
            bad = used & (joints >= len(skin.joints))
            if bad.any():
                v, c = (int(a[0]) for a in np.nonzero(bad))
                raise CapfitError("SKIN_JOINT_INDEX_OUT_OF_RANGE", j_use, index=int(joints[v, c]),
                                  count=len(skin.joints), vertex=v)
            joints[~used] = 0  # a fresh array; unused slots may hold any index
            joint_cols.append(joints)
            weight_cols.append(weights)
        joints = joint_cols[0] if len(joint_cols) == 1 else np.concatenate(joint_cols, axis=1)
        weights = (weight_cols[0] if len(weight_cols) == 1
                   else np.concatenate(weight_cols, axis=1))
        to_skeleton = np.array([self.joints.of_node[node] for node in skin.joints], dtype=np.int32)
        # Compact: non-zero influences first (stable), drop columns that are zero everywhere.
        # Exporters mostly write rows that are compact already: then the stable order is the
        # identity and the reordering is skipped (the same arrays either way).
        zero = weights == 0
        if (zero[:, :-1] & ~zero[:, 1:]).any():
            order = np.argsort(zero, axis=1, kind="stable")
            weights = np.take_along_axis(weights, order, axis=1)
            joints = np.take_along_axis(joints, order, axis=1)
            zero = np.take_along_axis(zero, order, axis=1)
        # Compact rows: the columns with any non-zero weight are a prefix.
        width = max(1, int((~zero).any(axis=0).sum()))
        mapped = to_skeleton[joints[:, :width]]
        mapped[zero[:, :width]] = 0
        weights = weights if width == weights.shape[1] else weights[:, :width].copy()
        return mapped, weights
