"""A faithful, per-part port of the seed tool's radius loop (for the benchmark and a cross-check).

The seed (``collision-tool-portfolio.ja.txt``, ``System/Renderer/animationModel``):

- line 256: for every bone of a mesh, in the file's bone order, for every (vertex, weight) of
  that bone: fill the vertex's 4 slots; once full, find the minimum slot (first one on ties)
  and replace it only if the new weight is *strictly* greater. No renormalization.
- line 611: per part, scan every vertex of every mesh and every kept bone of that vertex; for
  each kept bone whose *name* equals the head or the tail name, append the distance from the
  bind-pose vertex to the segment head -> tail (so a vertex kept by both counts twice).
- line 672: ``nth_element(begin, begin + size / 2, end)``; the radius is element ``size / 2``
  (the upper median).

Kept as Python loops on purpose: this is the seed's algorithm, not an optimized one. Known,
deliberate differences from the C++:

- the Rig has no FBX cluster order, so "file order over bones" is ascending joint index
  (``bone_order`` can override it); within a bone, vertices come in ascending order;
- points and joints are in rig space (``Mesh.bind_points()``, ``Skeleton.bind_positions()``);
  the seed used assimp's mesh-space ``mVertices`` (the same whenever ``geom_bind`` is the
  identity), and double precision here vs ``XMVECTOR`` floats there;
- an empty distance list is undefined behaviour in the C++ (``radiusList[0]`` of an empty
  vector); here the part gets ``None``;
- a zero-length segment gives the distance to the point (the seed's helper is not shown).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from worker.core.rig import Rig

SLOTS = 4


@dataclass
class DeformVertex:
    """The seed's ``DEFORM_VERTEX``: up to 4 kept bones of one vertex."""

    bone_num: int
    bone_name: list[str]
    bone_weight: list[float]


@dataclass
class SeedInput:
    """Rig data laid out as assimp gives it to the seed: per mesh, bone-major weight lists."""

    mesh_points: list[list[tuple[float, float, float]]]
    """Per mesh, bind-pose points (rig space)."""
    mesh_bones: list[list[tuple[str, list[tuple[int, float]]]]]
    """Per mesh, ``(bone name, [(vertex id, weight), ...])`` in bone order."""
    joint_positions: dict[str, tuple[float, float, float]]
    """Bone name -> bind position (rig space)."""


def prepare(rig: Rig, bone_order: list[int] | None = None) -> SeedInput:
    """Convert a :class:`worker.core.rig.Rig` to the seed's data layout (not timed).

    ``bone_order`` lists joint indices in the order the "file" lists its bones (default:
    ascending joint index). Weight-0 entries are padding in the Rig and are not listed, as
    assimp lists only real weights.
    """
    names = rig.skeleton.names
    order = list(range(len(names))) if bone_order is None else list(bone_order)
    rank = {j: r for r, j in enumerate(order)}
    mesh_points, mesh_bones = [], []
    for mesh in rig.meshes:
        pts = [tuple(p) for p in mesh.bind_points().tolist()]
        per_bone: dict[int, list[tuple[int, float]]] = {}
        for v, (row_i, row_w) in enumerate(zip(mesh.joint_indices.tolist(),
                                               mesh.joint_weights.tolist(), strict=True)):
            for j, w in zip(row_i, row_w, strict=True):
                if w != 0.0:
                    per_bone.setdefault(j, []).append((v, w))
        bones = [(names[j], per_bone[j]) for j in sorted(per_bone, key=lambda j: rank.get(j, j))]
        mesh_points.append(pts)
        mesh_bones.append(bones)
    positions = rig.skeleton.bind_positions().tolist()
    return SeedInput(mesh_points, mesh_bones,
                     {n: tuple(p) for n, p in zip(names, positions, strict=True)})


def prune(data: SeedInput) -> list[list[DeformVertex]]:
    """The seed's line-256 loop: 4 slots per vertex, strict-greater replacement."""
    deform = []
    for pts, bones in zip(data.mesh_points, data.mesh_bones, strict=True):
        dvs = [DeformVertex(0, ["", "", "", ""], [0.0, 0.0, 0.0, 0.0]) for _ in pts]
        for bone_name, weights in bones:
            for v_id, wgt in weights:
                dv = dvs[v_id]
                if dv.bone_num < SLOTS:
                    dv.bone_name[dv.bone_num] = bone_name
                    dv.bone_weight[dv.bone_num] = wgt
                    dv.bone_num += 1
                else:
                    min_index = 0
                    min_weight = dv.bone_weight[0]
                    for i in range(1, SLOTS):
                        if dv.bone_weight[i] < min_weight:
                            min_weight = dv.bone_weight[i]
                            min_index = i
                    if wgt > min_weight:
                        dv.bone_name[min_index] = bone_name
                        dv.bone_weight[min_index] = wgt
        deform.append(dvs)
    return deform


def distance_point_segment(p: tuple[float, float, float], s: tuple[float, float, float],
                           e: tuple[float, float, float]) -> float:
    """Shortest distance from ``p`` to segment ``s -> e``."""
    dx, dy, dz = e[0] - s[0], e[1] - s[1], e[2] - s[2]
    px, py, pz = p[0] - s[0], p[1] - s[1], p[2] - s[2]
    length2 = dx * dx + dy * dy + dz * dz
    t = 0.0
    if length2 > 0.0:
        t = (px * dx + py * dy + pz * dz) / length2
        t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
    rx, ry, rz = px - t * dx, py - t * dy, pz - t * dz
    return math.sqrt(rx * rx + ry * ry + rz * rz)


def part_distances(data: SeedInput, deform: list[list[DeformVertex]], head_name: str,
                   tail_name: str) -> list[float]:
    """The seed's line-611 loop for one part."""
    s = data.joint_positions[head_name]
    e = data.joint_positions[tail_name]
    radius_list: list[float] = []
    for pts, dvs in zip(data.mesh_points, deform, strict=True):
        for v in range(len(pts)):
            deform_vertex = dvs[v]
            for i in range(deform_vertex.bone_num):
                bone_name = deform_vertex.bone_name[i]
                if bone_name != head_name and bone_name != tail_name:
                    continue
                radius_list.append(distance_point_segment(pts[v], s, e))
    return radius_list


def nth_element_median(values: list[float]) -> float | None:
    """``nth_element(size / 2)``: the element a full sort would put at index ``size // 2``."""
    if not values:
        return None
    return sorted(values)[len(values) // 2]


def fit(data: SeedInput, parts: list[tuple[str, str, str]]) -> dict[str, tuple[float | None, int]]:
    """Prune once, then per part ``(name, head bone, tail bone)``: (median radius, sample count)."""
    deform = prune(data)
    out = {}
    for name, head, tail in parts:
        dists = part_distances(data, deform, head, tail)
        out[name] = (nth_element_median(dists), len(dists))
    return out
