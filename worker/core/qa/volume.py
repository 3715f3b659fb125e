"""The mesh solid at bind pose: exact volume of a closed mesh, voxel solids of open ones,
and the capsules against it (see :mod:`worker.core.qa`, *Volume*)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from worker.core.geometry import column_range
from worker.core.rig import Rig, triangles

ENCLOSED_MIN = 0.01
"""An open mesh encloses a volume when at least this share of its voxel solid lies more than a
voxel beyond its surface voxels (measured: the shared characters without a closed mesh 13 % to
40 %, single-sided sheets 0: a sheet on a voxel boundary leaves two surface layers, whose
gap the solid fills, hence the one-voxel margin)."""


VOXELS_ALONG_HEIGHT = 96
"""Voxel grid resolution of the volume figures: the longest side of the box around the
meshes and capsules is this many voxels (the rig height, for a standing character)."""


MAX_VOXELS = 1 << 22
"""A grid never has more cells than this (the pitch grows instead)."""


def _dilated(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """``mask`` grown by one voxel into its 26 neighbours (one axis at a time)."""
    near = mask.copy()
    for axis in range(3):
        grown = near.copy()
        ahead, behind = [slice(None)] * 3, [slice(None)] * 3
        ahead[axis], behind[axis] = slice(1, None), slice(None, -1)
        grown[tuple(ahead)] |= near[tuple(behind)]
        grown[tuple(behind)] |= near[tuple(ahead)]
        near = grown
    return near


def _beyond_surface(grid: VoxelGrid) -> float:
    """Share of ``grid``'s solid with no surface voxel among its 26 neighbours."""
    solid = int(np.count_nonzero(grid.solid))
    return (int(np.count_nonzero(grid.solid & ~_dilated(grid.surface))) / solid
            if solid else 0.0)


@dataclass
class MeshVolume:
    """The volume of the mesh solid at bind pose, and how it was measured: ``exact`` for a
    single closed mesh, else estimated on a voxel grid."""

    volume: float
    """Rig units cubed."""
    method: Literal["exact", "voxel"]
    pitch: float = 0.0
    """Voxel edge (rig units) for ``voxel``."""
    open_meshes: list[str] = field(default_factory=list)
    """The single mesh, when it is not closed (several meshes are not checked)."""
    beyond_surface: float | None = None
    """``voxel``: share of the voxel solid more than a voxel beyond the surface voxels (see
    :data:`ENCLOSED_MIN`)."""

    @property
    def encloses(self) -> bool:
        """Whether the mesh has an inside: a capsule's share outside it and the union / mesh
        volume mean nothing for an open single-sided sheet."""
        return self.method == "exact" or (self.beyond_surface is not None
                                          and self.beyond_surface >= ENCLOSED_MIN)


def _mix(x: NDArray[np.uint64]) -> NDArray[np.uint64]:
    """splitmix64's finalizer: a well-mixed 64-bit hash of each value (wrapping)."""
    with np.errstate(over="ignore"):
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return np.asarray(x ^ (x >> np.uint64(31)), dtype=np.uint64)


def closed_volume(points: NDArray[np.floating], tris: NDArray[np.integer]) -> float | None:
    """Volume of a closed, consistently wound triangle mesh, or ``None`` if it is not one.

    Vertices at the same position are welded first (exporters split them along UV seams and
    normal creases). Closed and consistently wound means: every directed edge occurs exactly
    once and so does its reverse. The volume is the divergence-theorem sum of signed
    tetrahedra, ``|sum p0 . (p1 x p2)| / 6`` (what trimesh computes; checked in the tests).
    """
    pts = np.asarray(points, dtype=np.float64)
    tri = np.asarray(tris, dtype=np.int64)
    if len(tri) == 0 or len(pts) == 0:
        return None
    box_lo, box_hi = column_range(pts)
    extent = float(np.linalg.norm(box_hi - box_lo))
    quantum = max(extent, 1e-300) * 1e-9
    # Weld: sort the quantized positions and number the runs of equal ones (the grouping of
    # ``np.unique(axis=0)``, without its slow row comparison).
    cells = np.round(pts / quantum).astype(np.int64)
    with np.errstate(over="ignore"):
        hashed = _mix(_mix(_mix(cells[:, 0].astype(np.uint64)) + cells[:, 1].astype(np.uint64))
                      + cells[:, 2].astype(np.uint64))
        # Closed under reversal => the sum of any function of (head, tail) over the directed
        # edges equals its sum over (tail, head). With the position hash as the vertex (the
        # weld without its sort) a wrapping sum of ``A(head) B(tail)`` (two hashes of the
        # vertex) tells open meshes apart in linear time; only a mesh that passes pays for
        # the exact test below. A degenerate triangle's edges are their own reversal, so
        # they need no filtering; a pass proves nothing (the exact test decides), a failure
        # is certain but for two positions sharing a 64-bit hash (odds ~n^2 / 2^64).
        other = _mix(hashed ^ np.uint64(0x9E3779B97F4A7C15))
        ha, hb = hashed[tri], other[tri]
        forward = backward = np.uint64(0)
        for k in range(3):
            nxt = (k + 1) % 3
            forward += (ha[:, k] * hb[:, nxt]).sum(dtype=np.uint64)
            backward += (ha[:, nxt] * hb[:, k]).sum(dtype=np.uint64)
        if int(forward) != int(backward):
            return None
    # Weld: sort the quantized positions and number the runs of equal ones (the grouping of
    # ``np.unique(axis=0)`` without its slow row comparison): one sort of the 64-bit hash
    # (any order within a run: numbering and representatives do not depend on it); equal
    # hashes of unequal cells (a collision) fall back to the lexicographic sort.
    order = np.argsort(hashed)
    ordered = cells[order]
    same_hash = hashed[order][1:] == hashed[order][:-1]
    same_cell = (ordered[1:] == ordered[:-1]).all(axis=1)
    if (same_hash & ~same_cell).any():
        order = np.lexsort((cells[:, 2], cells[:, 1], cells[:, 0]))
        ordered = cells[order]
        same_cell = (ordered[1:] == ordered[:-1]).all(axis=1)
    starts = np.ones(len(ordered), dtype=bool)
    starts[1:] = ~same_cell
    weld = np.zeros(len(pts), dtype=np.int64)
    weld[order] = np.cumsum(starts) - 1
    t = weld[tri]
    t = t[(t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 2] != t[:, 0])]
    if len(t) == 0:
        return None
    count = int(t.max()) + 1
    heads = t.reshape(-1)
    tails = t[:, [1, 2, 0]].reshape(-1)
    # Every directed edge once and its reverse once <=> every undirected edge exactly twice,
    # once in each direction: one sort of (edge, direction) keys.
    low, high = np.minimum(heads, tails), np.maximum(heads, tails)
    keys = np.sort((low * count + high) * 2 + (heads > tails))
    if len(keys) % 2:
        return None
    first, second = keys[0::2], keys[1::2]
    if not (np.array_equal(first >> 1, second >> 1) and not (first & 1).any()
            and (second & 1).all() and (np.diff(first >> 1) > 0).all()):
        return None
    welded = np.zeros((count, 3))
    welded[weld] = pts  # one representative position per welded vertex
    p0, p1, p2 = welded[t[:, 0]], welded[t[:, 1]], welded[t[:, 2]]
    return abs(float(np.einsum("ij,ij->", p0, np.cross(p1, p2)))) / 6.0


def _triangle_samples(corners: NDArray[np.float64], spacing: float) -> NDArray[np.float64]:
    """Points (n, 3) on triangles (t, 3, 3) no farther than ``spacing`` apart (barycentric
    lattice): the corners, then :func:`_lattice_columns`."""
    tri = np.asarray(corners, dtype=np.float64)
    return np.concatenate([tri.reshape(-1, 3), *(c.T for c in _lattice_columns(tri, spacing))])


def _lattice_columns(corners: NDArray[np.float64], spacing: float) -> list[NDArray[np.float64]]:
    """The lattice points of triangles (t, 3, 3) with an edge longer than ``spacing`` other
    than their corners, coordinate-major: one (3, n) chunk per number of steps.

    Lattice point ``(i, j)`` of a triangle of ``k`` steps is ``w p0 + u p1 + v p2`` with
    ``u = i / k``, ``v = j / k``, ``w = 1 - u - v``, evaluated in that order (the corners
    come out exactly as ``p0``, ``p1``, ``p2``, hence are left to the caller's vertices).
    Each coordinate is one (points, triangles) plane: numpy's loops then run along the
    triangles, not along a trailing axis of 3.
    """
    tri = np.asarray(corners, dtype=np.float64)
    if len(tri) == 0:
        return []
    # Longest edge: np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1), its
    # sums of squares written out (the same operations in the same order, the same bits).
    edges = np.zeros(len(tri))
    for k in range(3):
        d = tri[:, k] - tri[:, k - 1]
        np.maximum(edges, np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]),
                   out=edges)
    steps = np.maximum(np.ceil(edges / spacing), 1).astype(np.int64)
    out = []
    for k in np.unique(steps[steps > 1]).tolist():
        group = tri[steps == k]
        i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1), indexing="ij")
        corner = ((i == 0) & ((j == 0) | (j == k))) | ((i == k) & (j == 0))
        keep = ((i + j) <= k) & ~corner
        u, v = i[keep] / k, j[keep] / k
        w = 1.0 - u - v
        pts = np.zeros((3, len(u), len(group)))
        for c in range(3):
            plane = pts[c]
            np.multiply(w[:, None], group[None, :, 0, c], out=plane)
            plane += u[:, None] * group[None, :, 1, c]
            plane += v[:, None] * group[None, :, 2, c]
        out.append(pts.reshape(3, -1))
    return out


def _surface_samples(points: NDArray[np.floating], tris: NDArray[np.integer], spacing: float
                     ) -> NDArray[np.float64]:
    """The points (n, 3) of :func:`_triangle_samples` of ``points[tris]``, as a set
    (:func:`_surface_columns`)."""
    return np.concatenate([c.T for c in _surface_columns(points, tris, spacing)])


def _surface_columns(points: NDArray[np.floating], tris: NDArray[np.integer], spacing: float
                     ) -> list[NDArray[np.float64]]:
    """The points of :func:`_triangle_samples` of ``points[tris]``, as a set, in (3, n)
    coordinate-major chunks: the vertices the triangles use (once each, not once per corner)
    and the lattices of the triangles with an edge longer than ``spacing`` without their
    corners (at a pixel of voxel most triangles of a dense mesh are shorter: their samples
    are their corners). Voxelized, the same cells."""
    pts = np.asarray(points, dtype=np.float64)
    tri = np.asarray(tris, dtype=np.int64)
    used = np.zeros(len(pts), dtype=bool)
    used[tri.reshape(-1)] = True
    p0, p1, p2 = (np.take(pts, tri[:, k], axis=0) for k in range(3))
    longest2 = np.maximum(np.maximum(np.einsum("ij,ij->i", p1 - p0, p1 - p0),
                                     np.einsum("ij,ij->i", p2 - p1, p2 - p1)),
                          np.einsum("ij,ij->i", p0 - p2, p0 - p2))
    # A margin below the spacing: which triangles are long is decided exactly as
    # _triangle_samples decides it (norms), on these candidates only.
    long = np.flatnonzero(longest2 > (spacing * (1 - 1e-6)) ** 2)
    return [np.ascontiguousarray(pts[used].T),
            *(_lattice_columns(pts[tri[long]], spacing) if len(long) else [])]


@dataclass
class VoxelGrid:
    """A mesh solid on a voxel grid (:func:`voxelize`)."""

    origin: NDArray[np.float64]
    """(3,) corner of voxel (0, 0, 0), rig space."""
    pitch: float
    surface: NDArray[np.bool_]
    """Voxels the surface passes through."""
    solid: NDArray[np.bool_]
    """Surface voxels and the voxels judged inside."""

    @property
    def volume(self) -> float:
        """Solid volume, surface voxels counted half (the surface passes through them)."""
        shell = int(np.count_nonzero(self.surface))
        return (int(np.count_nonzero(self.solid)) - 0.5 * shell) * self.pitch ** 3

    def capsule_cells(self, start: NDArray[np.floating], end: NDArray[np.floating],
                      radius: float) -> tuple[tuple[slice, slice, slice], NDArray[np.bool_]]:
        """The grid cells whose centres lie in a capsule: (slices of its box, mask in it)."""
        a, b = np.asarray(start, dtype=np.float64), np.asarray(end, dtype=np.float64)
        dims = np.array(self.solid.shape)
        c0 = np.clip(np.floor((np.minimum(a, b) - radius - self.origin) / self.pitch), 0, dims)
        c1 = np.clip(np.ceil((np.maximum(a, b) + radius - self.origin) / self.pitch) + 1, 0, dims)
        lo, hi = c0.astype(np.int64), c1.astype(np.int64)
        axes = [self.origin[k] + (np.arange(lo[k], hi[k]) + 0.5) * self.pitch for k in range(3)]
        # point_segment_distances (float32) on the grid of cell centres, its sums of three
        # products formed by broadcasting the grid's three axes (the same float32 operations
        # in the same order, so the same cells: no (cells, 3) grid is built).
        a32 = a.astype(np.float32)
        axis64 = b - a
        length2 = float(axis64 @ axis64)
        twice = 2 * axis64.astype(np.float32)
        rel = [(axes[k].astype(np.float32) - a32[k]).reshape([-1 if j == k else 1 for j in range(3)])
               for k in range(3)]
        s2 = rel[0] * twice[0] + rel[1] * twice[1] + rel[2] * twice[2]
        d2 = rel[0] * rel[0] + rel[1] * rel[1] + rel[2] * rel[2]
        inv = np.float32(1.0 / (length2 if length2 > 0 else 1.0))
        t = s2 * (0.5 * inv)
        np.clip(t, 0.0, 1.0, out=t)
        s2 -= t * np.float32(length2)
        s2 *= t
        d2 -= s2
        np.maximum(d2, 0, out=d2)
        inside = np.sqrt(d2, out=d2) <= radius
        box = (slice(lo[0], hi[0]), slice(lo[1], hi[1]), slice(lo[2], hi[2]))
        return box, np.asarray(inside)


def voxelize(corners: NDArray[np.floating], pitch: float,
             bounds: tuple[NDArray[np.floating], NDArray[np.floating]] | None = None) -> VoxelGrid:
    """The solid of a (possibly open) triangle soup on a voxel grid.

    The surface is voxelized (triangles sampled at half the pitch). A voxel is solid when,
    along at least two of the three grid axes, it lies between the first and the last surface
    voxel of its grid line. Holes in the surface do not leak (unlike a flood fill or ray
    parity), and an open tube (a sleeve without a cap) is still solid across its two other
    axes; the price is that cavities seen along one axis only are filled in (within 1-6 % of
    the exact volume on the closed shared rigs).

    Parameters
    ----------
    corners : (t, 3, 3) float
        Triangle corners, rig space.
    pitch : float
        Voxel edge, rig units.
    bounds : ((3,), (3,)), optional
        A box the grid must cover too (e.g. the capsules).
    """
    tri = np.asarray(corners, dtype=np.float64)
    samples = _triangle_samples(tri, pitch / 2) if len(tri) else np.zeros((0, 3))
    return _voxelize_samples(samples, pitch, bounds)


def cluster_vertices(points: NDArray[np.floating], tris: NDArray[np.integer], cell: float
                     ) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.int64]]:
    """Vertex clustering (Rossignac-Borrel) of a triangle mesh on a grid of cubes ``cell``.

    The vertices the triangles use are grouped by the cube they fall in; each group becomes
    one vertex at the cube's centre, triangles are re-pointed to the groups and those that
    collapse are dropped. The surface moves by at most half a cube's diagonal; two pieces
    ending within a cube of each other meet at the same grid points (gaps close, not open).

    Returns
    -------
    centres : (g, 3) float64
        One point per group.
    tris : (t', 3) int64
        Into ``centres``.
    first : (g,) int64
        Per group, its lowest vertex index (whose skin weights a drawing of it may take).
    """
    pts = np.asarray(points, dtype=np.float64)
    tri = np.asarray(tris, dtype=np.int64)
    used = np.zeros(len(pts), dtype=bool)
    used[tri.reshape(-1)] = True
    ids = np.flatnonzero(used)
    if len(ids) == 0 or not cell > 0:
        return pts[ids], np.zeros((0, 3), dtype=np.int64), ids
    chosen = pts if len(ids) == len(pts) else pts[ids]  # (a gather of every point: skipped)
    lo = column_range(chosen)[0]
    scaled = chosen - lo
    scaled /= cell
    cells = np.floor(scaled, out=scaled).astype(np.int64)
    dims = column_range(cells)[1].astype(np.int64) + 1
    if float(np.prod(dims.astype(np.float64))) >= 2.0 ** 62:
        raise ValueError(f"cluster_vertices: cell {cell:g} is too small for the mesh")
    key = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    first, inverse = _group_by_key(key)
    remap = np.zeros(len(pts), dtype=np.int64)
    remap[ids] = inverse
    out = remap[tri]
    keep = (out[:, 0] != out[:, 1]) & (out[:, 1] != out[:, 2]) & (out[:, 2] != out[:, 0])
    centres = lo + (cells[first] + 0.5) * cell
    return centres, out[keep], ids[first]


def _group_by_key(key: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """``np.unique(key, return_index=True, return_inverse=True)[1:]`` for non-negative keys:
    groups in increasing key order, each group's lowest position, each position's group.

    Key and position packed into one int64 when they fit (one plain sort, several times
    faster than the stable argsort ``np.unique`` needs for its first indices; equal keys
    come out in position order, so the first of a run is its lowest position).
    """
    n = len(key)
    bits = max(int(n - 1).bit_length(), 1)
    top = int(key.max(initial=0))
    if n == 0 or int(key.min(initial=0)) < 0 or top >= 1 << (62 - bits):
        _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
        return np.asarray(first, dtype=np.int64), np.asarray(inverse, dtype=np.int64).reshape(-1)
    packed = np.sort((key << bits) | np.arange(n, dtype=np.int64))
    position = packed & ((1 << bits) - 1)
    sorted_key = packed >> bits
    starts = np.ones(n, dtype=bool)
    starts[1:] = sorted_key[1:] != sorted_key[:-1]
    inverse = np.zeros(n, dtype=np.int64)
    inverse[position] = np.cumsum(starts) - 1
    return position[starts], inverse


def _voxelize_samples(samples: NDArray[np.float64], pitch: float,
                      bounds: tuple[NDArray[np.floating], NDArray[np.floating]] | None = None
                      ) -> VoxelGrid:
    """:func:`voxelize` from the surface samples (n, 3) on."""
    return _voxelize_columns([np.asarray(samples, dtype=np.float64).reshape(-1, 3).T], pitch,
                             bounds)


def _voxelize_columns(columns: Sequence[NDArray[np.float64]], pitch: float,
                      bounds: tuple[NDArray[np.floating], NDArray[np.floating]] | None = None,
                      surface_lattice: bool = False) -> VoxelGrid:
    """:func:`voxelize` from the surface samples on, given as (3, n) coordinate-major
    chunks; ``surface_lattice``: the cells lie on the surface's own lattice (a voxel below
    its samples), grown by whole cells to take ``bounds`` in, instead of starting a voxel
    below everything (a caller's bounds then place the lattice: the mass split's centred
    box)."""
    chunks = [c for c in columns if c.shape[1]]
    boxes = [np.stack([np.array([c[k].min() for k in range(3)]),
                       np.array([c[k].max() for k in range(3)])]) for c in chunks]
    surface_box = column_range(np.concatenate(boxes)) if boxes else None
    if bounds is not None:
        boxes.append(np.stack([np.asarray(bounds[0], dtype=np.float64),
                               np.asarray(bounds[1], dtype=np.float64)]))
    everything = np.concatenate(boxes) if boxes else np.zeros((1, 3))
    box_lo, box_hi = column_range(everything)
    if surface_box is None or not surface_lattice:
        base, shift = box_lo - pitch, np.zeros(3, dtype=np.int64)
    else:
        # The lattice is the surface's: cells start a voxel below its samples and the grid
        # grows by whole cells to take the bounds in, so the mesh's voxels do not move when
        # the capsules do (a refit with one radius changed leaves the others' figures alone).
        # Samples are binned against the surface's own origin, then shifted by whole cells.
        base = surface_box[0] - pitch
        shift = np.ceil(np.maximum(base - box_lo, 0.0) / pitch).astype(np.int64)
    lo = base - shift * pitch
    dims = np.floor((box_hi - base) / pitch).astype(np.int64) + 2 + shift
    surface = np.zeros(tuple(int(d) for d in dims), dtype=bool)
    flat = surface.reshape(-1)
    for chunk in chunks:
        # floor((p - lo) / pitch) per coordinate, then one flat index per sample (a third of
        # the gathers of indexing by three arrays).
        index = np.zeros(chunk.shape[1], dtype=np.int64)
        for k in range(3):
            cell = chunk[k] - base[k]
            cell /= pitch
            index *= dims[k]
            index += np.floor(cell, out=cell).astype(np.int64) + shift[k]
        flat[index] = True
    votes = np.zeros(surface.shape, dtype=np.int8)
    for axis in range(3):
        first = np.expand_dims(np.argmax(surface, axis=axis), axis)
        last = surface.shape[axis] - 1 - np.expand_dims(
            np.argmax(np.flip(surface, axis=axis), axis=axis), axis)
        # A line without surface has first = 0 and last = n - 1 but no surface at first.
        hit = np.take_along_axis(surface, first, axis=axis)
        shape = [1, 1, 1]
        shape[axis] = surface.shape[axis]
        ramp = np.arange(surface.shape[axis]).reshape(shape)
        votes += hit & (ramp >= first) & (ramp <= last)
    return VoxelGrid(lo, pitch, surface, (votes >= 2) | surface)


def voxel_volume(corners: NDArray[np.floating], pitch: float) -> float:
    """Solid volume of a (possibly open) triangle soup (:func:`voxelize`), rig units cubed."""
    if len(corners) == 0 or pitch <= 0:
        return 0.0
    return voxelize(corners, pitch).volume


def grid_pitch(points: NDArray[np.floating],
               bounds: tuple[NDArray[np.floating], NDArray[np.floating]] | None = None) -> float:
    """Voxel edge for the box around ``points`` (n, 3) and ``bounds`` (lo (3,), hi (3,)): the
    longest side in :data:`VOXELS_ALONG_HEIGHT` cells, coarser when that would make more than
    :data:`MAX_VOXELS` cells; 1.0 for nothing at all."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    boxes = [points] if len(points) else []
    if bounds is not None:
        boxes.append(np.stack([np.asarray(b, dtype=np.float64) for b in bounds]))
    if not boxes:
        return 1.0
    everything = np.concatenate(boxes)
    extent = np.maximum(np.ptp(everything, axis=0), 1e-12)
    pitch = float(extent.max()) / VOXELS_ALONG_HEIGHT
    cells = float(np.prod(extent / pitch + 3))
    if cells > MAX_VOXELS:
        pitch *= (cells / MAX_VOXELS) ** (1 / 3)
    return pitch


@dataclass
class Solids:
    """What :func:`bind_solids` measured: the mesh's volume, the capsules' union volume and
    each capsule's share of voxels outside the mesh solid (None: the capsule covers fewer than
    27 voxels, too few for a share)."""

    mesh: MeshVolume
    union: float
    outside: list[float | None]


def bind_solids(rig: Rig, start: NDArray[np.float64], end: NDArray[np.float64],
            radii: NDArray[np.float64], surface_triangles: int = 0,
            bind_points: Sequence[NDArray[np.float64]] | None = None) -> Solids:
    """Mesh volume, the capsules' union volume and each capsule's share outside the mesh
    (``bind_points``: each mesh's, when already at hand)."""
    points = list(bind_points) if bind_points is not None else [m.bind_points() for m in rig.meshes]
    bind = [(m, pts, triangles(m)) for m, pts in zip(rig.meshes, points, strict=True)]
    bounds = (np.minimum(start, end).min(axis=0) - radii.max(initial=0.0),
              np.maximum(start, end).max(axis=0) + radii.max(initial=0.0)) if len(radii) else None
    corner_boxes = []
    extremes: list[NDArray[np.float64]] = []
    for _, pts, tris in bind:
        if len(tris):
            used = np.zeros(len(pts), dtype=bool)
            used[tris.reshape(-1)] = True
            corners = pts if used.all() else pts[used]
            corner_boxes.append(np.stack(column_range(corners)))
            extremes.append(corners[np.concatenate([corners.argmin(axis=0),
                                                    corners.argmax(axis=0)])])
        else:
            extremes.append(np.zeros((0, 3)))
    mesh_box = np.concatenate(corner_boxes) if corner_boxes else np.zeros((0, 3))
    # The pitch is the mesh's alone (capsules change from fit to fit; the mesh does not),
    # unless capsules reaching far beyond it would make that grid too large.
    pitch = grid_pitch(mesh_box, None if len(mesh_box) else bounds)
    if bounds is not None and len(mesh_box):
        reach = np.ptp(np.concatenate([mesh_box, np.stack(bounds)]), axis=0) / pitch + 3
        if float(np.prod(reach)) > 2 * MAX_VOXELS:
            pitch = grid_pitch(mesh_box, bounds)
    samples: list[NDArray[np.float64]] = []
    for (_, pts, tris), extreme in zip(bind, extremes, strict=True):
        if len(tris) == 0:
            continue
        if 0 < surface_triangles < len(tris):
            centres, coarse, _ = cluster_vertices(pts, tris, pitch / 16)
            samples += _surface_columns(centres, coarse, pitch / 2)
            # With the mesh's own extreme vertices the grid lies where the full surface's
            # does (it starts a voxel below the lowest sample; cluster centres sit up to half
            # a cluster cell inside the mesh's box): every capsule covers the same voxels as
            # in the full computation, only surface voxels the clustering moved can differ.
            samples.append(np.ascontiguousarray(extreme.T))
        else:
            samples += _surface_columns(pts, tris, pitch / 2)
    grid = _voxelize_columns(samples, pitch, bounds, surface_lattice=True)
    union = np.zeros_like(grid.solid)
    outside: list[float | None] = []
    for i in range(len(radii)):
        box, cells = grid.capsule_cells(start[i], end[i], float(radii[i]))
        union[box] |= cells
        count = int(np.count_nonzero(cells))
        # Too few voxels for a meaningful share (a capsule only ~3 voxels across).
        outside.append(float(np.count_nonzero(cells & ~grid.solid[box])) / count
                       if count >= 27 else None)
    mesh: MeshVolume
    closed = closed_volume(bind[0][1], bind[0][2]) if len(bind) == 1 else None
    if closed is not None:
        mesh = MeshVolume(closed, "exact")
    else:
        mesh = MeshVolume(grid.volume, "voxel", pitch, [bind[0][0].name] if len(bind) == 1 else [],
                          _beyond_surface(grid))
    return Solids(mesh, float(np.count_nonzero(union)) * pitch ** 3, outside)


def mesh_volume(rig: Rig) -> MeshVolume:
    """Volume of the rig's mesh solid at bind pose.

    Exact (:func:`closed_volume`) for a single closed, consistently wound mesh. Otherwise -- an open mesh,
    or several meshes, which may overlap (a body inside clothes, joint pieces inside a
    shell: their volumes do not add up) -- the union of all meshes on a voxel grid
    (:data:`VOXELS_ALONG_HEIGHT` cells along the longest side, :func:`voxelize`).
    """
    return bind_solids(rig, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)).mesh
