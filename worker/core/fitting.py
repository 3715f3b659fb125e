"""Capsule fitting from skin weights (pure numpy).

Data contract shared by the profile resolver (which produces :class:`PartSpec`), the fitter
(:func:`fit_parts`, which produces :class:`CapsuleFit`) and the USD writer (which reads
:class:`CapsuleFit`). Capsules are described in UsdGeom terms: the axis is local ``Z`` of
``bind_transform``; ``spine_length`` is UsdGeom ``height`` (the shaft, caps excluded).

The algorithm is the seed tool's, made exact, vectorized and configurable:

1. **Pruning.** Each vertex keeps its K strongest influences (ties: lower joint index),
   renormalized -- :mod:`worker.core.influences`.
2. **Membership** (:data:`Membership`). ``segment`` (the default): the part's own flesh -- a
   vertex whose strongest kept influence is the head, a joint strictly between head and tail on
   their ancestor chain or an extra joint, plus the vertices whose strongest influence is the
   tail *and* that project inside the segment (``0 <= t <= 1`` along head -> tail: the blend
   zone before the joint, not the next bone). Influences within :data:`SEGMENT_TIE_TOLERANCE`
   of the strongest count as strongest too, so a vertex on the mirror plane tied between a left
   and a right bone belongs to both (the lower-index rule would give every such vertex to one
   side). A part left with fewer than ``FitOptions.min_vertices`` members widens to the
   vertices whose *kept* influences include those joints (tail vertices still only inside the
   segment), and a part still empty takes the seed's members; either is reported
   (``FIT_MEMBERSHIP_FALLBACK``, info). ``seed`` (the seed tool's rule, whole): a vertex is a
   member if one of its kept influences is the head or the tail joint -- on a limb that takes
   the whole next bone (a thigh part takes the shin) -- counted once per such influence, the
   median being the seed's upper one (whatever ``FitOptions.count`` / ``median`` say). ``any``:
   the same members, counted as ``FitOptions`` says (capfit's earlier default). ``dominant``:
   its strongest kept influence is the head or a joint strictly between head and tail (never
   the tail: the tail's own vertices belong to the *next* bone), exact ties to the bone the
   vertex lies on (:func:`tied_by_position`: a joint's ring weighted 0.5 / 0.5 starts the bone
   after it);
   a bone that dominates no vertex (a shoulder, a neck) leaves its part empty. All honour
   ``min_weight``.
3. **Counting.** A vertex that is influenced by both head and tail is one sample of the
   surface, so by default (``FitOptions.count == "vertex"``) it counts **once**. The seed's
   loop appends a distance per matching kept bone, i.e. twice for such a vertex; that is
   ``count == "influence"`` (it applies to ``any`` membership; ``seed`` always counts the
   seed's way, the other rules count each member vertex once). The seed's rule over-weights the
   blend zone at the joints, which is exactly where the surface is furthest from a straight
   segment.
4. **Radius.** Distances from the member vertices (bind pose, rig space) to the segment
   head -> tail; the radius is a statistic of them (:data:`RadiusMode`).
5. **Capsule** along head -> tail, centred at the midpoint, then the part's adjustments
   (offset in the head joint's bind frame, ``fixed_radius``, ``radius_scale``); metrics are
   measured against the adjusted capsule.

Statistics
----------
``median`` with ``FitOptions.median == "interpolate"`` (the default) is numpy's median: the
mean of the two middle distances for an even count, the same value as percentile 50.
``"upper"`` is the seed's ``nth_element(size / 2)``: the upper of the two middle values.
``percentile`` is numpy's linear-interpolation percentile. ``cover`` is the smallest radius
with at least ``ceil(cover_fraction * n)`` member samples inside. ``mean`` and ``max`` are
plain. The outside percentiles (p50/p90) use numpy's linear interpolation.

Performance
-----------
No loop over all vertices per part: the live (vertex, kept influence) pairs are sorted by
joint once (a one-byte radix sort), and each part takes the slices of its head and tail
joints; a vertex on both is found by binary search between the two (ascending) slices.
Distances are computed per part over its members only, in cache-sized blocks, with a
cancellation-safe closed form (:func:`~worker.core.geometry.point_segment_distances`); the
statistics come from one
in-place sort of them per part. The loop is over parts, never over vertices: a batched pass
over all members of all parts at once (per-sample segment arrays via ``np.repeat``) was
measured and is no faster -- on a 28k-vertex rig it saves the per-part call overhead but
pays it back in the repeated segment arrays, and on big rigs it only adds memory traffic.
Per-row maxima and minima over the k influences (the dominant joint, ``segment``'s tie mask)
are k passes over strided columns: numpy's ``max(axis=1)`` of an (n, k) array runs a k-long
inner loop per row and cost 40 ms at 1M vertices, the column passes 5 ms, with the same
values. A ``segment`` part's members are merged from its joints' ascending slices by a stable
sort (timsort merges sorted runs in linear time; numpy's default sort does not see them).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from worker.core.geometry import point_segment_distances
from worker.core.influences import concatenate_influences, keep_strongest
from worker.core.rig import Rig, Skeleton, vertex_areas
from worker.issues import Issue, issue

Membership = Literal["segment", "seed", "any", "dominant"]
"""``segment`` (default), ``seed`` (the seed tool's rule and counting), ``any`` (the seed's
members, ``FitOptions`` counting), ``dominant``; see the module docstring."""
RadiusMode = Literal["median", "percentile", "cover", "mean", "max"]
CountMode = Literal["vertex", "influence"]
MedianMode = Literal["interpolate", "upper"]
Weighting = Literal["area", "vertex"]
"""How member samples are weighted in the radius statistic; see :attr:`FitOptions.weighting`."""
JointKind = Literal["auto", "spherical", "revolute", "fixed", "none"]

_MEMBERSHIPS = ("segment", "seed", "any", "dominant")
_SEED_RULES = ("seed", "any")
SEGMENT_TIE_TOLERANCE = 1e-4
"""``segment`` membership: a kept influence within this fraction of a vertex's strongest one
counts as strongest too (exporters write mirror-plane ties with float noise)."""
_RADIUS_MODES = ("median", "percentile", "cover", "mean", "max")
_WEIGHTINGS = ("area", "vertex")
_JOINT_KINDS = ("auto", "spherical", "revolute", "fixed", "none")


@dataclass(frozen=True)
class PartSpec:
    """One body part, resolved against a skeleton: what to fit and how.

    Attributes
    ----------
    name : str
        Part name from the profile (``LeftArm``).
    head, tail : int
        Skeleton joint indices; the segment runs from ``head``'s bind position to ``tail``'s.
        ``head == tail`` is allowed (a sphere around one joint).
    membership : {"segment", "seed", "any", "dominant"}
        ``segment`` (default): vertices whose strongest kept influence (or one within
        :data:`SEGMENT_TIE_TOLERANCE` of it) is the head, a joint strictly between head and
        tail on their ancestor chain or an extra joint, plus the tail's such vertices that
        project inside the segment; fewer than ``FitOptions.min_vertices`` widens to kept
        influences, none at all falls back to ``seed`` (``FIT_MEMBERSHIP_FALLBACK``).
        ``seed`` (the seed's rule): vertices whose kept influences include head or tail, one
        sample per such influence, the upper median. ``any``: the same vertices, counted as
        ``FitOptions.count`` / ``median`` say. ``dominant``: vertices whose strongest kept
        influence is the head, or a joint strictly between head and tail on their ancestor
        chain (not the tail itself: its vertices are the next bone's); ties go to the lower
        joint index.
    min_weight : float
        A kept influence counts for membership only if its (renormalized) weight is at least
        this. Zero weights never count.
    radius_mode : {"median", "percentile", "cover", "mean", "max"}
    percentile : float
        0..100, for ``radius_mode == "percentile"``.
    cover_fraction : float
        0..1, for ``cover``: the radius puts this fraction of member vertices inside.
    radius_scale : float
        Multiplies the fitted radius.
    fixed_radius : float or None
        Rig units; replaces the fitted radius (then ``radius_scale`` still applies).
    offset : (3,) float
        Translation of the capsule in the head joint's bind frame (rig units; the frame's
        scale is removed, so the offset is not scaled by the joint).
    extra_joints : tuple of int
        More member joints, for a part that covers several bones (bones merged into it,
        fingers into the hand): with ``any``, a vertex whose kept influences include one of
        them is a member too; with ``dominant`` and ``segment``, a vertex whose strongest kept
        influence is one of them. A vertex is counted once however many of the part's joints it has.
    tail_point : (3,) float or None
        Rig-space bind position of the segment's end, replacing ``tail``'s (a virtual tip for
        an end bone, estimated from its vertices). ``tail`` still names a joint (the head, for
        an end bone) for membership and reports.
    head_point : (3,) float or None
        Rig-space bind position of the segment's start, replacing ``head``'s (an end part or
        a piece of a flat part placed on its vertices, :mod:`worker.core.shaping`). The
        collider stays bound to ``head``.
    split_of : str or None
        The part this capsule is one of several of (a flat part split across its width by
        :mod:`worker.core.shaping`); None for a whole part.
    joint : {"auto", "spherical", "revolute", "fixed", "none"}
        Ragdoll joint to the parent part (``--physics ragdoll``); ``auto``: revolute for hinge
        parts (knees, elbows), spherical otherwise. Not used by the fit.
    cone_limit : float or None
        Degrees; swing limit of a spherical ragdoll joint (``None``: the default).
    hinge_lower, hinge_upper : float or None
        Degrees; limits of a revolute ragdoll joint (``None``: the defaults).
    """

    name: str
    head: int
    tail: int
    membership: Membership = "segment"
    min_weight: float = 0.0
    radius_mode: RadiusMode = "median"
    percentile: float = 50.0
    cover_fraction: float = 0.95
    radius_scale: float = 1.0
    fixed_radius: float | None = None
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    extra_joints: tuple[int, ...] = ()
    tail_point: tuple[float, float, float] | None = None
    head_point: tuple[float, float, float] | None = None
    split_of: str | None = None
    joint: JointKind = "auto"
    cone_limit: float | None = None
    hinge_lower: float | None = None
    hinge_upper: float | None = None

    @property
    def member_joints(self) -> tuple[int, ...]:
        """``head``, ``tail`` (when different) and ``extra_joints``, without repeats."""
        return tuple(dict.fromkeys((self.head, self.tail, *self.extra_joints)))


@dataclass(frozen=True)
class FitOptions:
    max_influences: int = 4
    """K: each vertex keeps its K strongest influences (the seed keeps 4)."""
    min_vertices: int = 8
    """Fewer member vertices than this gives ``FIT_TOO_FEW_VERTICES`` (a warning); a
    ``segment`` part with fewer widens first (``FIT_MEMBERSHIP_FALLBACK``)."""
    count: CountMode = "vertex"
    """``vertex``: a member vertex is one distance sample, even when both head and tail
    influence it. ``influence``: one sample per matching kept influence (the seed's loop).
    Read by ``any`` parts only: ``seed`` always counts per influence, ``segment`` and
    ``dominant`` per vertex."""
    median: MedianMode = "interpolate"
    """``interpolate``: numpy's median. ``upper``: the seed's ``nth_element(size / 2)`` (what
    ``seed`` parts always use)."""
    inside_tolerance: float = 1e-9
    """A sample counts as inside when its distance is at most ``radius * (1 + tolerance)``,
    so vertices exactly on the surface are not lost to rounding."""
    keep_members: bool = False
    """Fill :attr:`CapsuleFit.member_vertices` (costs memory on big meshes)."""
    weighting: Weighting = "area"
    """``area``: when the fit is given each point's surface area (``vertex_areas``), a member
    weighs the square root of the surface around it times its skin weight on the part's
    joints in the radius statistic (:class:`SurfaceWeights`). ``vertex``: each member counts
    once (the seed's). ``seed`` and ``any`` parts (the seed's members) always count per
    vertex. Why: exporters place vertices densely where the mesh bends (joint loops, an
    ankle, a wrist) and sparsely over the broad flesh between, so a per-vertex median is
    pulled towards the narrow ends: Michelle's shin had 181 of its 256 members at the ankle,
    and the capsules' union was 0.69 of the mesh volume (0.98 weighted)."""


@dataclass(frozen=True)
class SurfaceCover:
    """Points on a part's own faces that its coverage is measured over, instead of its member
    vertices: a strip of a flat sheet split into strips (:mod:`worker.core.shaping`), whose
    vertices are the sheet's corners, outside every strip.

    Each point lies on one triangle, at fixed barycentric coordinates: in a pose it is the
    same combination of the skinned corners (the surface the renderer draws between them).

    Attributes
    ----------
    corners : (s, 3) int64
        The corners of each point's triangle, indices into the concatenated points.
    barycentric : (s, 3) float64
        Each point's weights on its corners (rows sum to 1).
    """

    corners: NDArray[np.int64]
    barycentric: NDArray[np.float64]

    def __len__(self) -> int:
        return len(self.corners)

    def points(self, corner_points: NDArray[np.floating]) -> NDArray[np.float64]:
        """(s, 3) the points, from ``corner_points`` (n, 3) (bind or one pose's, indexed as
        :attr:`corners`)."""
        pts = np.asarray(corner_points, dtype=np.float64)
        return np.einsum("sk,skc->sc", self.barycentric, pts[self.corners])


@dataclass
class CapsuleFit:
    """A fitted capsule at bind pose, in rig space.

    Attributes
    ----------
    part : str
    head, tail : int
        Joint indices. The collider is bound rigidly to ``head``.
    radius : float
    spine_length : float
        Distance between the two cap centres (UsdGeom Capsule ``height``).
    bind_transform : (4, 4) float64
        Capsule-local to rig space at bind pose; local Z is the capsule axis, the origin is the
        capsule centre.
    vertex_count : int
        Member vertices.
    inside_fraction : float
        Share of member vertices within ``radius`` of the segment (of the distance samples,
        with ``FitOptions.count == "influence"``).
    outside_p50, outside_p90, outside_max : float
        How far member vertices stick out of the capsule (0 for those inside), rig units;
        numpy's linear-interpolation percentiles.
    spec : PartSpec
    issues : list of Issue
        Warnings about this part (not repeated in the list :func:`fit_parts` returns).
    sample_count : int
        Distance samples behind the statistics: ``vertex_count`` with
        ``FitOptions.count == "vertex"``; with ``"influence"`` a vertex influenced by both head
        and tail is counted twice.
    fitted_radius : float
        The statistic of the distances before ``fixed_radius`` / ``radius_scale``.
    member_vertices : (sample_count,) int64 or None
        Indices into the concatenated points, when ``FitOptions.keep_members`` (with
        ``surface``: its points' corners, ``(vertex_count,)``).
    surface : SurfaceCover or None
        Points on the part's own faces: when set, ``inside_fraction``, the outside
        percentiles and ``sample_count`` are over them, not over the member vertices (which
        are the corners of their faces), and QA measures them too.
    """

    part: str
    head: int
    tail: int
    radius: float
    spine_length: float
    bind_transform: NDArray[np.float64]
    vertex_count: int
    inside_fraction: float
    outside_p50: float
    outside_p90: float
    outside_max: float
    spec: PartSpec
    issues: list[Issue] = field(default_factory=list)
    sample_count: int = 0
    fitted_radius: float = 0.0
    member_vertices: NDArray[np.int64] | None = None
    surface: SurfaceCover | None = None


# --------------------------------------------------------------------------------------------
# Geometry helpers
# --------------------------------------------------------------------------------------------


_CHUNK = 1 << 15
"""Members per block in :func:`member_distances`: the temporaries stay in cache, and no
allocation is big enough for the allocator to map (and page-fault in) fresh memory."""


def member_distances(points: NDArray[np.float64], members: Sequence[NDArray[np.integer]],
                     start: NDArray[np.floating], end: NDArray[np.floating]) -> NDArray[np.float64]:
    """:func:`~worker.core.geometry.point_segment_distances` of ``points[concatenate(members)]``,
    block by block.

    Parameters
    ----------
    points : (n, 3) float64
    members : sequence of (m_i,) int
        Index arrays, taken in order (not concatenated: that would be one more copy).
    start, end : (3,) float

    Returns
    -------
    distances : (sum m_i,) float64
    """
    total = sum(len(m) for m in members)
    out = np.zeros(total)
    if total <= _CHUNK:  # small part: one call beats one call per index array
        block = np.concatenate(members) if len(members) > 1 else members[0]
        return np.asarray(point_segment_distances(np.take(points, block, axis=0), start, end,
                                                  overwrite_points=True, out=out))
    row = 0
    for chunk in members:
        for lo in range(0, len(chunk), _CHUNK):
            block = chunk[lo:lo + _CHUNK]
            point_segment_distances(np.take(points, block, axis=0), start, end,
                                    overwrite_points=True, out=out[row:row + len(block)])
            row += len(block)
    return out


def orthonormal_frame(matrix: NDArray[np.floating]) -> NDArray[np.float64]:
    """The orthogonal polar factor of ``(..., 3+, 3+)`` matrices: rotation without scale/shear.

    A mirrored frame (negative determinant) stays mirrored, so an offset given in a mirrored
    joint's frame is mirrored too, as the artist sees it.

    Returns
    -------
    rotation : (..., 3, 3) float64
    """
    u, _, vt = np.linalg.svd(np.asarray(matrix, dtype=np.float64)[..., :3, :3])
    return np.asarray(u @ vt, dtype=np.float64)


def capsule_frame(axis: NDArray[np.floating], joint_rotation: NDArray[np.floating]
                  ) -> NDArray[np.float64]:
    """(3, 3) right-handed rotation whose columns are the capsule's X, Y, Z axes.

    Z is ``axis`` (unit). X is the first of the joint's own axes (X, then Y, then Z) that is
    not nearly parallel to Z (``|cos| <= 0.9``), made perpendicular to it. Deriving X from the
    joint frame rather than from a world axis makes the result follow a rigid motion of the
    whole rig exactly (the capsule is round, so X only fixes the roll of the prim).
    """
    # Plain floats: on 3-vectors numpy's per-call overhead is most of the cost.
    zx, zy, zz = (float(c) for c in np.asarray(axis, dtype=np.float64))
    cols = np.asarray(joint_rotation, dtype=np.float64).T.tolist()
    for cx, cy, cz in cols:
        dot = cx * zx + cy * zy + cz * zz
        if abs(dot) <= 0.9:
            break
    x = [cx - dot * zx, cy - dot * zy, cz - dot * zz]
    norm = math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
    xx, xy, xz = x[0] / norm, x[1] / norm, x[2] / norm
    # y = z cross x
    yx, yy, yz = zy * xz - zz * xy, zz * xx - zx * xz, zx * xy - zy * xx
    return np.array([[xx, yx, zx], [xy, yy, zy], [xz, yz, zz]])


# --------------------------------------------------------------------------------------------
# Membership
# --------------------------------------------------------------------------------------------


@dataclass
class _Grouped:
    """Items sorted by joint: per joint, ascending vertex ids (weights looked up on demand)."""

    vertex: NDArray[np.int64]
    item: NDArray[np.intp] | None
    """Flat item index of each entry, into ``flat_weights`` (None: not kept)."""
    flat_weights: NDArray[np.float64]
    offsets: NDArray[np.int64]
    compact: dict[int, int]

    def _bounds(self, joint: int) -> tuple[int, int]:
        c = self.compact.get(joint)
        if c is None:
            return 0, 0
        return int(self.offsets[c]), int(self.offsets[c + 1])

    def vertices(self, joint: int, min_weight: float = 0.0) -> NDArray[np.int64]:
        """Vertices of ``joint``'s items (weight > 0, and >= ``min_weight`` if positive)."""
        lo, hi = self._bounds(joint)
        v = self.vertex[lo:hi]
        if min_weight > 0:
            assert self.item is not None, "grouped without keep_items"
            v = v[self.flat_weights[self.item[lo:hi]] >= min_weight]
        return v


def _group_by_joint(keys: NDArray[np.integer], weights: NDArray[np.float64], joints: set[int],
                    joint_count: int, items_per_vertex: int, keep_items: bool = True,
                    live: NDArray[np.bool_] | None = None) -> _Grouped:
    """Group the items whose key is one of ``joints`` (and weight > 0) by key.

    ``keys`` / ``weights`` are flat ``(n * items_per_vertex,)``; item ``i`` belongs to vertex
    ``i // items_per_vertex``. One stable sort over the selected items, so vertices stay in
    ascending order inside every group (:func:`_members_any` relies on it). Without
    ``keep_items`` the weights cannot be looked up later (no ``min_weight``), which saves an
    array as big as the selection (on big meshes fresh memory costs page faults). ``live``
    (flat, like ``keys``): the items that count, instead of ``weights > 0`` (it must imply
    it).
    """
    wanted = sorted(joints)
    compact = {j: c for c, j in enumerate(wanted)}
    in_range = len(keys) == 0 or (int(keys.min()) >= 0 and int(keys.max()) < joint_count)
    if joint_count <= 255 and in_range:
        # Few joints: sort every live item by its joint id directly (a one-byte radix pass
        # is cheaper than first filtering by a lookup table); unwanted groups are never read.
        compact = {j: j for j in wanted}
        groups = joint_count
        sel = np.flatnonzero(weights > 0 if live is None else live)
        code: NDArray[np.integer] = keys.astype(np.uint8)[sel]
    else:
        lut = np.full(joint_count + 1, len(wanted), dtype=np.int32)
        lut[wanted] = np.arange(len(wanted), dtype=np.int32)
        safe = keys if in_range else np.where((keys >= 0) & (keys < joint_count), keys,
                                              joint_count)
        code_all = np.take(lut, safe)
        groups = len(wanted)
        sel = np.flatnonzero((code_all < groups) & (weights > 0 if live is None else live))
        code = code_all[sel].astype(np.uint8 if groups <= 255 else np.int32)
    order = np.argsort(code, kind="stable")
    sel = sel[order]
    offsets = np.searchsorted(code[order], np.arange(groups + 1)).astype(np.int64)
    vertex = sel.copy() if keep_items else sel  # shifted in place below
    if items_per_vertex & (items_per_vertex - 1) == 0:  # a power of two: shift, not divide
        np.right_shift(vertex, items_per_vertex.bit_length() - 1, out=vertex)
    else:
        np.floor_divide(vertex, items_per_vertex, out=vertex)
    return _Grouped(vertex=vertex.astype(np.int64, copy=False), item=sel if keep_items else None,
                    flat_weights=weights, offsets=offsets, compact=compact)


_TIE_PLANE_TOLERANCE = 1e-4
"""How near a joint's plane, in units of the bone ending there, a tied vertex counts as on it
(float32 corners on a joint's plane, composed joint transforms)."""


def dominant_joints(indices: NDArray[np.integer], weights: NDArray[np.floating],
                    points: NDArray[np.floating] | None = None,
                    skeleton: Skeleton | None = None
                    ) -> tuple[NDArray[np.int32], NDArray[np.float64]]:
    """Each vertex's strongest joint and its weight.

    Exact ties go to the lower joint index, or, given ``points`` and ``skeleton``, to the
    joint whose bone the vertex lies on (:func:`tied_by_position`): a vertex on a joint's
    plane weighted 0.5 / 0.5 between the bone before it and the bone after it is the start
    of the bone after it, not the end of the one before (by index every such ring of a
    chain went to the parent, and the child part kept only its far end: a ball there).

    Parameters
    ----------
    indices, weights : (n, k)
    points : (n, 3) float, optional
        Bind-pose vertex positions, rig space.
    skeleton : Skeleton, optional
        ``bind_world`` and ``parents`` are read.

    Returns
    -------
    joint : (n,) int32
        ``-1`` for a vertex without any positive weight.
    weight : (n,) float64
    """
    idx = np.asarray(indices)
    wts = np.asarray(weights, dtype=np.float64)
    if idx.shape[1] == 0:
        return np.full(len(idx), -1, dtype=np.int32), np.zeros(len(idx))
    best = _row_max(wts)
    # Column by column: numpy's min/max over axis 1 of an (n, k) array runs a k-long inner
    # loop per row, ~8x slower than k passes over strided columns (same values).
    joint = np.full(len(idx), np.iinfo(np.int32).max, dtype=np.int64)
    tied_count = np.zeros(len(idx), dtype=np.int32) if points is not None else None
    for c in range(idx.shape[1]):
        strongest = wts[:, c] == best
        np.minimum(joint, idx[:, c], out=joint, where=strongest)
        if tied_count is not None:
            tied_count += strongest
    joint[~(best > 0)] = -1
    if tied_count is not None and skeleton is not None and idx.shape[1] > 1:
        rows = np.flatnonzero((tied_count > 1) & (best > 0))
        if len(rows):
            pts = np.asarray(points, dtype=np.float64)
            joint[rows] = tied_by_position(idx[rows], wts[rows] == best[rows, None],
                                           pts[rows], skeleton)
    return joint.astype(np.int32), best


def tied_by_position(indices: NDArray[np.integer], tied: NDArray[np.bool_],
                     points: NDArray[np.floating], skeleton: Skeleton) -> NDArray[np.int64]:
    """Of each vertex's tied joints, the one whose bone the vertex lies on.

    A joint's plane (normal to the bone from its parent, through it) divides the parent's
    bone from its own: a vertex tied between a joint and its parent goes to the joint when it
    lies on that plane or beyond it (its projection on the parent's bone at least
    ``1 - 1e-4`` of the bone's length), to the parent before it. Other ties (a left and a
    right bone, two joints not parent and child) go to the lower joint index. The rule reads
    projection parameters only, so a rigid motion or a uniform scale of the rig does not
    change it.

    Parameters
    ----------
    indices : (m, k) int
        The vertices' joint indices.
    tied : (m, k) bool
        The items tied for the strongest weight (two or more per row).
    points : (m, 3) float
    skeleton : Skeleton

    Returns
    -------
    joint : (m,) int64
    """
    pos = np.asarray(skeleton.bind_world, dtype=np.float64)[:, :3, 3]
    parents = np.asarray(skeleton.parents, dtype=np.int64)
    count = len(pos)
    pts = np.asarray(points, dtype=np.float64)
    idx = np.asarray(indices, dtype=np.int64)
    live = np.asarray(tied, dtype=bool) & (idx >= 0) & (idx < count)
    safe = np.where(live, idx, 0)
    parent = np.where(live, parents[safe], -1)
    # A joint is passed over when its child is tied too and the vertex is on the child's side
    # of the child's plane.
    passed = np.zeros(idx.shape, dtype=bool)
    for c in range(idx.shape[1]):
        for p in range(idx.shape[1]):
            rows = np.flatnonzero(live[:, c] & live[:, p] & (parent[:, c] == idx[:, p])
                                  & (parent[:, c] >= 0))
            if not len(rows):
                continue
            head, tail = pos[idx[rows, p]], pos[idx[rows, c]]
            axis = tail - head
            length2 = np.einsum("ij,ij->i", axis, axis)
            t = np.einsum("ij,ij->i", pts[rows] - head, axis) / np.where(length2 > 0, length2, 1.0)
            beyond = (length2 > 0) & (t >= 1.0 - _TIE_PLANE_TOLERANCE)
            passed[rows[beyond], p] = True
    keep = live & ~passed
    return np.where(keep, idx, np.iinfo(np.int64).max).min(axis=1)


def _row_max(values: NDArray[np.float64], initial: float | None = None) -> NDArray[np.float64]:
    """``values.max(axis=1)`` (with ``initial``) of an (n, k) array, by k column passes."""
    if initial is None:  # numpy raises for an empty row here too
        best, first = values[:, 0].copy(), 1
    else:  # k = 0 gives ``initial``
        best, first = np.full(len(values), initial, dtype=np.float64), 0
    for c in range(first, values.shape[1]):
        np.maximum(best, values[:, c], out=best)
    return best


def dominant_chain(parents: NDArray[np.integer], head: int, tail: int) -> list[int]:
    """Joints whose dominant vertices belong to part ``head -> tail`` (``dominant`` mode).

    The head plus the joints strictly between head and tail on their ancestor chain (either
    direction). The tail is excluded. If the two are not on one chain, just the head.
    """
    if head == tail:
        return [head]
    for low, high in ((tail, head), (head, tail)):
        path = []
        j = int(parents[low])
        while j >= 0 and j != high:
            path.append(j)
            j = int(parents[j])
        if j == high:
            return [head, *path]
    return [head]


# --------------------------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------------------------


def _linear_positions(count: int, fraction: float) -> tuple[int, int, float]:
    """numpy's linear-percentile positions: (lower index, upper index, weight of upper)."""
    h = (count - 1) * fraction
    lo = math.floor(h)
    hi = min(lo + 1, count - 1)
    return lo, hi, h - lo


def _radius_positions(spec: PartSpec, count: int, median: MedianMode) -> tuple[int, int, float]:
    if spec.radius_mode == "median":
        if median == "upper":
            return count // 2, count // 2, 0.0
        return _linear_positions(count, 0.5)
    if spec.radius_mode == "percentile":
        return _linear_positions(count, spec.percentile / 100.0)
    if spec.radius_mode == "cover":
        # The tiny slack keeps 0.95 * 20 (= 19.000000000000004 in floats) at 19.
        k = max(math.ceil(spec.cover_fraction * count - 1e-9), 1)
        return k - 1, k - 1, 0.0
    return count - 1, count - 1, 0.0  # max


def radius_statistic(distances: NDArray[np.floating], spec: PartSpec,
                     median: MedianMode = "interpolate", presorted: bool = False,
                     weights: NDArray[np.floating] | None = None) -> float:
    """The fitted radius of ``spec.radius_mode`` over ``distances`` (see the module docstring);
    ``presorted``: they are float64 and ascending already (not sorted again). ``weights``
    (aligned with ``distances``): a weighted statistic (:func:`weighted_statistic`)."""
    if weights is not None:
        return weighted_statistic(distances, weights, spec, median)
    d = (np.asarray(distances, dtype=np.float64) if presorted
         else np.sort(np.asarray(distances, dtype=np.float64)))
    return _statistic_of_sorted(d, spec, median)


def weighted_statistic(distances: NDArray[np.floating], weights: NDArray[np.floating],
                       spec: PartSpec, median: MedianMode = "interpolate",
                       nonnegative: bool = False) -> float:
    """``spec.radius_mode`` over ``distances`` with each sample weighted.

    The median is the smallest distance within which half the weight lies, ``percentile``
    the same at ``percentile / 100`` (:func:`weighted_quantile`: a sample's distance, ties
    counted together); ``mean`` is the weighted mean. ``cover`` and ``max`` stay counts of
    member vertices (``cover_fraction`` promises a share of the vertices inside, which QA's
    coverage checks). Equal weights give exactly the unweighted statistic (numpy's median),
    and zero or non-finite weights in total fall back to it (nothing to weight by).

    Parameters
    ----------
    distances : (m,) float
    weights : (m,) float
        Non-negative (surface area per sample).
    nonnegative : bool
        The distances are known to be >= 0 (saves a pass).
    """
    d = np.asarray(distances, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    if _unweighted(spec, w):
        return _statistic_of_sorted(np.sort(d), spec, median)
    if spec.radius_mode == "mean":
        return float(d @ w / float(w.sum()))
    q = 0.5 if spec.radius_mode == "median" else spec.percentile / 100.0
    return weighted_quantile(d, w, q, low_bound=0.0 if nonnegative else None)


def _unweighted(spec: PartSpec, weights: NDArray[np.float64]) -> bool:
    """True when the weights change nothing (or cannot weigh): the plain statistic applies."""
    if spec.radius_mode in ("max", "cover") or len(weights) == 0:
        return True
    total = float(weights.sum())
    return not math.isfinite(total) or total <= 0 or float(weights.min()) == float(weights.max())


WEIGHTED_BINS = 4096
""":func:`weighted_quantile` buckets the samples into this many bins first."""
_SORTED_BIN = 2048
"""A bin with more samples than this is bucketed again instead of sorted."""


def weighted_quantile(values: NDArray[np.float64], weights: NDArray[np.float64],
                      q: float, low_bound: float | None = None) -> float:
    """The smallest of ``values`` at which the weight of the values at or below it reaches
    ``q`` of the total weight (the lower weighted quantile: a sample's value, as the seed's
    ``nth_element`` median is; equal values count together, so the order of ties does not
    matter).

    Without sorting every sample: a weighted histogram (:data:`WEIGHTED_BINS` bins over the
    value range) finds the bin where the cumulative weight reaches ``q``, and only that bin's
    samples are sorted. The same sample as sorting everything, up to the rounding of the
    weights' sums (summed per bin here); a full argsort was 40 % of a weighted fit.

    Parameters
    ----------
    values : (m,) float64, finite, m >= 1
    weights : (m,) float64, >= 0, with a positive sum
    q : float
        0..1.
    low_bound : float, optional
        A known lower bound of ``values`` (0 for distances): the histogram starts there
        instead of at their minimum (one pass less).
    """
    target = q * float(weights.sum())
    low = float(values.min()) if low_bound is None else low_bound
    high = float(values.max())
    offset = 0.0  # weight of the samples below the current range
    while True:
        if high <= low:
            return low
        scaled = np.subtract(values, low) if low else values.copy()
        # Just under WEIGHTED_BINS per range, so the largest value floors into the last bin
        # without a clamping pass.
        scaled *= WEIGHTED_BINS * (1.0 - 1e-9) / (high - low)
        bins = scaled.astype(np.intp)
        before = offset + np.cumsum(np.bincount(bins, weights=weights,
                                                minlength=WEIGHTED_BINS))
        crossing = min(int(np.searchsorted(before, target, side="left")), WEIGHTED_BINS - 1)
        in_bin = bins == crossing
        chosen, chosen_w = values[in_bin], weights[in_bin]
        if len(chosen) == 0:  # rounding left the target past the last bin's sum
            return high
        offset = float(before[crossing - 1]) if crossing > 0 else offset
        if len(chosen) <= _SORTED_BIN:
            break
        # A crowded bin (a ring of vertices at one distance): the bin's own histogram next,
        # not a sort of most of the part.
        values, weights = chosen, chosen_w
        low, high = float(chosen.min()), float(chosen.max())
    order = np.argsort(chosen)
    reached = offset + np.cumsum(chosen_w[order])
    k = min(int(np.searchsorted(reached, target, side="left")), len(chosen) - 1)
    return float(chosen[order][k])


def _statistic_of_sorted(ordered: NDArray[np.float64], spec: PartSpec, median: MedianMode
                         ) -> float:
    if spec.radius_mode == "mean":
        return float(ordered.mean())
    lo, hi, frac = _radius_positions(spec, len(ordered), median)
    return float(ordered[lo] + frac * (ordered[hi] - ordered[lo]))


@dataclass
class _Metrics:
    inside_fraction: float
    p50: float
    p90: float
    max: float


def _outside_metrics(ordered: NDArray[np.float64], radius: float, tolerance: float) -> _Metrics:
    """Coverage metrics of one capsule from its members' distances, sorted ascending."""
    count = len(ordered)
    inside = int(np.searchsorted(ordered, radius * (1.0 + tolerance), side="right"))

    def pct(fraction: float) -> float:
        # max(d - r, 0) is monotone in d, so its order statistics are those of d mapped.
        lo, hi, frac = _linear_positions(count, fraction)
        a, b = max(ordered[lo] - radius, 0.0), max(ordered[hi] - radius, 0.0)
        return float(a + frac * (b - a))

    return _Metrics(inside_fraction=inside / count, p50=pct(0.5), p90=pct(0.9),
                    max=float(max(ordered[-1] - radius, 0.0)))


# --------------------------------------------------------------------------------------------
# Fitting
# --------------------------------------------------------------------------------------------


def _check_spec(spec: PartSpec, joint_count: int) -> str:
    """Why ``spec`` cannot be fitted, or ``""``."""
    for what, j in (("head", spec.head), ("tail", spec.tail)):
        if not 0 <= j < joint_count:
            return f"{what} joint index {j} out of range (skeleton has {joint_count} joints)"
    if spec.membership not in _MEMBERSHIPS:
        return f"unknown membership '{spec.membership}'"
    if spec.radius_mode not in _RADIUS_MODES:
        return f"unknown radius_mode '{spec.radius_mode}'"
    if not 0.0 <= spec.percentile <= 100.0:
        return f"percentile {spec.percentile} is not in 0..100"
    if not 0.0 < spec.cover_fraction <= 1.0:
        return f"cover_fraction {spec.cover_fraction} is not in (0, 1]"
    if not 0.0 <= spec.min_weight <= 1.0:
        return f"min_weight {spec.min_weight} is not in 0..1"
    if not math.isfinite(spec.radius_scale):
        return f"radius_scale {spec.radius_scale} is not finite"
    if spec.fixed_radius is not None and not math.isfinite(spec.fixed_radius):
        return f"fixed_radius {spec.fixed_radius} is not finite"
    if len(spec.offset) != 3 or not all(math.isfinite(v) for v in spec.offset):
        return f"offset {spec.offset} is not three finite numbers"
    for j in spec.extra_joints:
        if not 0 <= j < joint_count:
            return f"extra joint index {j} out of range (skeleton has {joint_count} joints)"
    if spec.tail_point is not None and (
            len(spec.tail_point) != 3 or not all(math.isfinite(v) for v in spec.tail_point)):
        return f"tail_point {spec.tail_point} is not three finite numbers"
    if spec.head_point is not None and (
            len(spec.head_point) != 3 or not all(math.isfinite(v) for v in spec.head_point)):
        return f"head_point {spec.head_point} is not three finite numbers"
    if spec.joint not in _JOINT_KINDS:
        return f"unknown joint '{spec.joint}'"
    return ""


def _members_any(spec: PartSpec, pairs: _Grouped, count: CountMode
                 ) -> tuple[list[NDArray[np.int64]], int]:
    """Sample vertices of a ``seed`` part (as chunks) and the number of distinct vertices."""
    if spec.extra_joints:
        chunks = [pairs.vertices(j, spec.min_weight) for j in spec.member_joints]
        union = np.unique(np.concatenate(chunks))
        return (chunks if count == "influence" else [union]), len(union)
    hv = pairs.vertices(spec.head, spec.min_weight)
    if spec.tail == spec.head:
        return [hv], len(hv)
    tv = pairs.vertices(spec.tail, spec.min_weight)
    # Both slices are ascending vertex ids: a tail vertex also counted through the head is
    # found by binary search, O(members log members), no global scan.
    if len(hv) and len(tv):
        pos = np.searchsorted(hv, tv)
        np.minimum(pos, len(hv) - 1, out=pos)
        tail_only = tv[hv[pos] != tv]
    else:
        tail_only = tv
    distinct = len(hv) + len(tail_only)
    return [hv, tv if count == "influence" else tail_only], distinct


def _members_segment(spec: PartSpec, grouped: _Grouped, parents: NDArray[np.integer],
                     points: NDArray[np.float64], start: NDArray[np.float64],
                     end: NDArray[np.float64]) -> NDArray[np.int64]:
    """Member vertices of a ``segment`` part, ascending and distinct.

    ``grouped`` holds, per joint, the vertices on which it is (within the tie tolerance) the
    strongest kept influence -- or, for the widened fallback, any kept influence. The head,
    the joints between head and tail and the extra joints contribute all their vertices; the
    tail only those that project inside the segment ``start -> end``.
    """
    chunks = [grouped.vertices(j, spec.min_weight) for j in _dominant_joints_of(spec, parents)]
    axis = end - start
    length2 = float(axis @ axis)
    if spec.tail != spec.head and spec.tail not in spec.extra_joints and length2 > 0:
        tail = grouped.vertices(spec.tail, spec.min_weight)
        if len(tail):
            # t = (p - start) . axis / |axis|^2; inside when 0 <= t <= 1 (scaled by |axis|^2).
            rel = np.take(points, tail, axis=0)
            rel -= start  # in place: a fresh (m, 3) array costs more than the product
            s = rel @ axis
            chunks.append(tail[(s >= 0.0) & (s <= length2)])
    chunks = [c for c in chunks if len(c)]
    if not chunks:
        return np.zeros(0, dtype=np.int64)
    if len(chunks) == 1:
        return chunks[0]
    # A tied vertex is in the slices of several of the part's joints: count it once. (Sort
    # and drop repeats: numpy's hash-based np.unique is several times slower on these.)
    merged = np.concatenate(chunks)
    merged.sort(kind="stable")  # timsort merges the sorted runs
    repeat = np.zeros(len(merged), dtype=bool)
    np.equal(merged[1:], merged[:-1], out=repeat[1:])
    return merged[~repeat] if repeat.any() else merged


def _segment_joints_of(spec: PartSpec, parents: NDArray[np.integer]) -> set[int]:
    return {*_dominant_joints_of(spec, parents), spec.tail}


def _strongest_within_tolerance(kept_w: NDArray[np.float64]) -> NDArray[np.bool_]:
    """(n, k) mask of the items ``segment`` membership counts as a vertex's strongest: a
    positive weight within the relative tie tolerance of the row's strongest."""
    threshold = _row_max(kept_w, initial=0.0)
    threshold *= 1.0 - SEGMENT_TIE_TOLERANCE
    live = np.zeros(kept_w.shape, dtype=bool)
    for c in range(kept_w.shape[1]):  # column passes (see dominant_joints)
        np.greater_equal(kept_w[:, c], threshold, out=live[:, c])
    live &= kept_w > 0
    return live


def _members_dominant(spec: PartSpec, dominant: _Grouped, parents: NDArray[np.integer]
                      ) -> list[NDArray[np.int64]]:
    # A vertex has one dominant joint: the joints' slices are disjoint.
    return [dominant.vertices(j, spec.min_weight) for j in _dominant_joints_of(spec, parents)]


def _dominant_joints_of(spec: PartSpec, parents: NDArray[np.integer]) -> list[int]:
    chain = dominant_chain(parents, spec.head, spec.tail)
    return list(dict.fromkeys((*chain, *spec.extra_joints)))


def fit_parts(
    points: NDArray[np.floating],
    joint_indices: NDArray[np.integer],
    joint_weights: NDArray[np.floating],
    skeleton: Skeleton,
    parts: Sequence[PartSpec],
    options: FitOptions | None = None,
    vertex_areas: NDArray[np.floating] | None = None,
) -> tuple[list[CapsuleFit], list[Issue]]:
    """Fit one capsule per part from bind-pose points and skin weights.

    Parameters
    ----------
    points : (n, 3) float
        Bind-pose vertex positions in rig space (all meshes concatenated).
    joint_indices : (n, k) int
        Skeleton joint index per influence (weight-0 entries are padding).
    joint_weights : (n, k) float
    skeleton : Skeleton
        Only ``bind_world`` and ``parents`` are used.
    parts : sequence of PartSpec
    options : FitOptions, optional
    vertex_areas : (n,) float, optional
        Surface area each point stands for (:func:`vertex_areas`): the radius statistic's
        weights with ``FitOptions.weighting == "area"``; None counts each member once.

    Returns
    -------
    fits : list of CapsuleFit
        One per part that could be fitted, in ``parts`` order.
    issues : list of Issue
        The errors of the parts that got no capsule (``FIT_NO_VERTICES``,
        ``FIT_RADIUS_NOT_POSITIVE``, ``FIT_BAD_PART``), pointer ``part <name>``. Warnings about
        a fitted part (``FIT_TOO_FEW_VERTICES``, ``FIT_DEGENERATE_SEGMENT``, and the info
        ``FIT_MEMBERSHIP_FALLBACK``) are only in its
        :attr:`CapsuleFit.issues`, so ``issues + [i for f in fits for i in f.issues]`` lists
        every finding exactly once.
    """
    opts = options or FitOptions()
    if opts.count not in ("vertex", "influence"):
        raise ValueError(f"FitOptions.count must be 'vertex' or 'influence', not {opts.count!r}")
    if opts.median not in ("interpolate", "upper"):
        raise ValueError(f"FitOptions.median must be 'interpolate' or 'upper', not {opts.median!r}")
    if opts.weighting not in _WEIGHTINGS:
        raise ValueError(f"FitOptions.weighting must be 'area' or 'vertex', not {opts.weighting!r}")
    pts = np.asarray(points, dtype=np.float64)
    areas = (np.asarray(vertex_areas, dtype=np.float64)
             if vertex_areas is not None and opts.weighting == "area" else None)
    if areas is not None and areas.shape != (len(pts),):
        raise ValueError(f"vertex_areas {areas.shape} does not match points {pts.shape}")
    idx_in = np.asarray(joint_indices)
    wts_in = np.asarray(joint_weights, dtype=np.float64)
    if idx_in.ndim == 1:
        idx_in, wts_in = idx_in[:, None], wts_in[:, None]
    if pts.ndim != 2 or pts.shape[1] != 3 or idx_in.shape != wts_in.shape or len(idx_in) != len(pts):
        raise ValueError(f"points {pts.shape}, joint_indices {idx_in.shape} and joint_weights "
                         f"{wts_in.shape} do not match: expected (n, 3), (n, k), (n, k)")
    bind = np.asarray(skeleton.bind_world, dtype=np.float64)
    parents = np.asarray(skeleton.parents)
    joint_count = len(bind)
    positions = bind[:, :3, 3]
    # Zero-length test relative to the skeleton's size, so it does not depend on units.
    extent = float(np.linalg.norm(np.ptp(positions, axis=0))) if joint_count else 0.0

    issues: list[Issue] = []
    valid: list[PartSpec] = []
    for spec in parts:
        why = _check_spec(spec, joint_count)
        if why:
            issues.append(issue("FIT_BAD_PART", f"part {spec.name}", part=spec.name, detail=why))
        else:
            valid.append(spec)

    # Weights are only compared within a row unless a part has a min_weight threshold, so
    # renormalizing (a full pass over a big mesh) is skipped when nothing reads it.
    renormalize = any(s.min_weight > 0 for s in valid)
    kept_i, kept_w = keep_strongest(idx_in, wts_in, opts.max_influences, renormalize)
    k_eff = kept_i.shape[1]
    any_joints = {j for s in valid if s.membership in _SEED_RULES for j in s.member_joints}
    dom_joints = {j for s in valid if s.membership == "dominant"
                  for j in _dominant_joints_of(s, parents)}
    seg_joints = {j for s in valid if s.membership == "segment"
                  for j in _segment_joints_of(s, parents)}
    dominant = None
    if dom_joints:
        dj, dw = dominant_joints(kept_i, kept_w, pts, skeleton)
        dominant = _group_by_joint(dj, dw, dom_joints, joint_count, 1, keep_items=renormalize)
    strongest = None
    if seg_joints:
        strongest = _group_by_joint(kept_i.reshape(-1), kept_w.reshape(-1), seg_joints,
                                    joint_count, k_eff, keep_items=renormalize,
                                    live=_strongest_within_tolerance(kept_w).reshape(-1))

    # Segment members first: the parts that must widen to kept influences decide which
    # joints the kept-influence grouping needs (usually only the seed parts').
    own: dict[int, NDArray[np.int64]] = {}
    short: list[int] = []
    for n, spec in enumerate(valid):
        if spec.membership == "segment":
            assert strongest is not None
            start, end = _segment_ends(spec, bind)
            own[n] = _members_segment(spec, strongest, parents, pts, start, end)
            if len(own[n]) < max(opts.min_vertices, 1):
                short.append(n)
    kept_joints = any_joints | {j for n in short for j in _segment_joints_of(valid[n], parents)}
    pairs = (_group_by_joint(kept_i.reshape(-1), kept_w.reshape(-1), kept_joints, joint_count,
                             k_eff, keep_items=renormalize) if kept_joints else None)
    fallbacks: dict[int, Issue] = {}
    for n in short:
        assert pairs is not None
        spec, found = valid[n], len(own[n])
        start, end = _segment_ends(spec, bind)
        wide, rule = _members_segment(spec, pairs, parents, pts, start, end), "kept-influence"
        if len(wide) == 0:
            seed_members, _ = _members_any(spec, pairs, "vertex")  # disjoint chunks
            wide, rule = np.concatenate(seed_members), "seed"
        if len(wide) > found:
            own[n] = wide
            fallbacks[n] = issue("FIT_MEMBERSHIP_FALLBACK", f"part {spec.name}", part=spec.name,
                                 count=found, minimum=opts.min_vertices, rule=rule,
                                 members=len(wide))

    seed_options = replace(opts, count="influence", median="upper")
    surface = (SurfaceWeights(areas, kept_i, kept_w)
               if areas is not None and any(s.membership not in _SEED_RULES for s in valid)
               else None)
    heads = sorted({s.head for s in valid})
    rotations = dict(zip(heads, orthonormal_frame(bind[heads]), strict=True)) if heads else {}

    plans: list[_Plan] = []
    for n, spec in enumerate(valid):
        pointer = f"part {spec.name}"
        if spec.membership == "segment":
            members, distinct = [own[n]], len(own[n])
        elif spec.membership in _SEED_RULES:
            assert pairs is not None
            # ``seed`` is the seed tool's whole rule: one distance per matching kept
            # influence; ``any`` keeps the fit's counting option.
            members, distinct = _members_any(
                spec, pairs, "influence" if spec.membership == "seed" else opts.count)
        else:
            assert dominant is not None
            members = _members_dominant(spec, dominant, parents)
            distinct = sum(len(m) for m in members)
        if sum(len(m) for m in members) == 0:
            issues.append(issue("FIT_NO_VERTICES", pointer, part=spec.name))
            continue
        plan = _plan(spec, members, distinct, bind, extent)
        if n in fallbacks:
            plan.issues.append(fallbacks[n])
        plans.append(plan)

    fits: list[CapsuleFit] = []
    for plan in plans:
        spec = plan.spec
        pointer = f"part {spec.name}"
        dist = member_distances(pts, plan.members, plan.start, plan.end)
        weights = (None if surface is None or spec.membership in _SEED_RULES else
                   surface.of(np.concatenate(plan.members), _segment_joints_of(spec, parents)))
        fit = _finish(plan, dist, pts, rotations[spec.head],
                      seed_options if spec.membership == "seed" else opts, weights)
        if fit.radius <= 0 or not math.isfinite(fit.radius):
            issues.append(issue("FIT_RADIUS_NOT_POSITIVE", pointer, part=spec.name,
                                radius=f"{fit.radius:.6g}"))
            continue
        if plan.distinct < opts.min_vertices:
            fit.issues.append(issue("FIT_TOO_FEW_VERTICES", pointer, part=spec.name,
                                    count=plan.distinct, minimum=opts.min_vertices))
        fits.append(fit)
    return fits, issues


@dataclass
class _Plan:
    """One part between membership and statistics."""

    spec: PartSpec
    members: list[NDArray[np.int64]]
    distinct: int
    start: NDArray[np.float64]
    end: NDArray[np.float64]
    """Equal to ``start`` for a sphere."""
    length: float
    issues: list[Issue]

    @property
    def samples(self) -> int:
        return sum(len(m) for m in self.members)


def _segment_ends(spec: PartSpec, bind: NDArray[np.float64]
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Bind positions of the segment's start (head or head_point) and end (tail or tail_point)."""
    start = (bind[spec.head, :3, 3] if spec.head_point is None
             else np.asarray(spec.head_point, dtype=np.float64))
    end = (bind[spec.tail, :3, 3] if spec.tail_point is None
           else np.asarray(spec.tail_point, dtype=np.float64))
    return start, end


def _plan(spec: PartSpec, members: list[NDArray[np.int64]], distinct: int,
          bind: NDArray[np.float64], extent: float) -> _Plan:
    start, end = _segment_ends(spec, bind)
    length = float(np.linalg.norm(end - start))
    part_issues: list[Issue] = []
    sphere = spec.head == spec.tail and spec.tail_point is None and spec.head_point is None
    if sphere or length <= 1e-9 * extent:
        if not sphere:  # head == tail asks for a sphere: nothing to warn about
            part_issues.append(issue("FIT_DEGENERATE_SEGMENT", f"part {spec.name}",
                                     part=spec.name))
        end, length = start, 0.0
    return _Plan(spec, members, distinct, start, end, length, part_issues)


def _finish(plan: _Plan, dist: NDArray[np.float64], pts: NDArray[np.float64],
            joint_rot: NDArray[np.float64], opts: FitOptions,
            weights: NDArray[np.float64] | None = None) -> CapsuleFit:
    """Statistics, placement and metrics of one part (``dist`` is sorted in place;
    ``weights``, aligned with it before, weight the radius statistic)."""
    spec = plan.spec
    # Sorted in place (numpy's SIMD sort): every statistic and metric is then an index or a
    # binary search, and unlike a multi-kth partition it does not slow down on ties. With
    # weights, one argsort orders both (and replaces the sort).
    weighted = (weighted_statistic(dist, weights, spec, opts.median, nonnegative=True)
                if weights is not None and not _unweighted(spec, weights) else None)
    dist.sort()
    fitted = _statistic_of_sorted(dist, spec, opts.median) if weighted is None else weighted
    base = fitted if spec.fixed_radius is None else float(spec.fixed_radius)
    radius = base * float(spec.radius_scale)
    offset = np.asarray(spec.offset, dtype=np.float64)

    start, end, length = plan.start, plan.end, plan.length
    z = (end - start) / length if length > 0 else joint_rot[:, 2]
    shift = joint_rot @ offset
    transform = np.zeros((4, 4))
    transform[:3, :3] = capsule_frame(z, joint_rot)
    transform[:3, 3] = (start + end) / 2 + shift
    transform[3, 3] = 1.0

    if offset.any():  # metrics are measured against the moved capsule
        moved = member_distances(pts, plan.members, start + shift, end + shift)
        moved.sort()
        metrics = _outside_metrics(moved, radius, opts.inside_tolerance)
    else:
        metrics = _outside_metrics(dist, radius, opts.inside_tolerance)
    return CapsuleFit(
        part=spec.name, head=spec.head, tail=spec.tail, radius=radius, spine_length=length,
        bind_transform=transform, vertex_count=plan.distinct,
        inside_fraction=metrics.inside_fraction, outside_p50=metrics.p50,
        outside_p90=metrics.p90, outside_max=metrics.max, spec=spec, issues=plan.issues,
        sample_count=len(dist), fitted_radius=fitted,
        member_vertices=np.concatenate(plan.members) if opts.keep_members else None,
    )


def rig_influences(rig: Rig, fitting: bool = False
                   ) -> tuple[NDArray[np.float64], NDArray[np.int32], NDArray[np.float64]]:
    """All meshes' bind points and influences, concatenated (influences padded to one k).

    Parameters
    ----------
    rig : Rig
    fitting : bool
        Zero the weights of the vertices the source left unweighted (:attr:`Mesh.unweighted`,
        bound rigidly by ``validate_rig``), so that they are no member of any part. Without
        it the weights are the skinning ones (previews, posed vertices).

    Returns
    -------
    points : (n, 3) float64
    joint_indices : (n, k) int32
    joint_weights : (n, k) float64
    """
    idx, wts = concatenate_influences(
        [(m.joint_indices, m.fitting_weights() if fitting else m.joint_weights)
         for m in rig.meshes])
    return rig.bind_points(), idx, wts


class SurfaceWeights:
    """Each point's weight in a part's radius statistic: the square root of the surface area
    around it, times the share of its skin weight on the part's joints (:meth:`of`),
    prepared once for many parts.

    Why the square root of the area: the area a vertex stands for varies most *along* the
    bone (edge loops bunch up at the joints), and the largest areas of a low-poly mesh are
    often triangles that reach into the neighbouring part (Fox's thigh: 6 of its 24 vertices
    held 53 % of its members' area through the body's triangles, and the full-area median
    put 0-25 % of the thigh's vertices inside). Measured on nine characters of the shared
    rigs (bench/bench_fit_quality.py): per vertex, Michelle's and mannequiny's capsules hold
    0.69 and 0.68 of their volume and QA warns of low coverage 19 times; weighted by area,
    1.04 and 1.00 but 32 warnings; by the square root of the area, 0.98 and 0.84 with 18.

    Why the weight share: a blend ring shared with a neighbour is half the neighbour's
    surface. A thin neck whose influence reaches onto a broad chest's rings would otherwise
    be outvoted by them (on the synthetic humanoid blended over half of each segment, by
    area: the neck's median 0.16 against its true 0.05; 0.05 with the share).

    Parameters
    ----------
    areas : (n,) float
    joint_indices, joint_weights : (n, k)
    """

    def __init__(self, areas: NDArray[np.floating], joint_indices: NDArray[np.integer],
                 joint_weights: NDArray[np.floating]) -> None:
        idx = np.asarray(joint_indices)
        wts = np.asarray(joint_weights, dtype=np.float64)
        if idx.ndim == 1:
            idx, wts = idx[:, None], wts[:, None]
        # Contiguous columns, once: a take from a strided column copies the whole column, and
        # a row reduction of an (n, k) array runs a k-long inner loop per row.
        self._joints = [np.ascontiguousarray(idx[:, c]) for c in range(idx.shape[1])]
        self._joint_count = int(idx.max(initial=-1)) + 1
        self._weights = [np.maximum(wts[:, c], 0.0) for c in range(wts.shape[1])]
        total = np.zeros(len(idx))
        for column in self._weights:
            total += column
        root = np.sqrt(np.maximum(np.asarray(areas, dtype=np.float64), 0.0))
        self._inverse_total = np.divide(1.0, total, out=np.zeros(len(idx)), where=total > 0)
        self._per_weight = root * self._inverse_total

    def of(self, members: NDArray[np.integer], joints: Sequence[int] | set[int]
           ) -> NDArray[np.float64]:
        """(m,) weights of ``members`` for a part whose joints are ``joints``."""
        own = self._on_joints(members, joints)
        own *= np.take(self._per_weight, members)
        return own

    def share(self, members: NDArray[np.integer], joints: Sequence[int] | set[int]
              ) -> NDArray[np.float64]:
        """(m,) the share of each member's skin weight on ``joints`` (no area)."""
        own = self._on_joints(members, joints)
        own *= np.take(self._inverse_total, members)
        return own

    def _on_joints(self, members: NDArray[np.integer], joints: Sequence[int] | set[int]
                   ) -> NDArray[np.float64]:
        # The part's joints as a 0/1 table over joint ids: one gather per column instead of
        # one comparison per joint.
        table = np.zeros(self._joint_count, dtype=np.float64)
        table[[j for j in joints if 0 <= j < self._joint_count]] = 1.0
        own = np.zeros(len(members))
        for joint_column, weight_column in zip(self._joints, self._weights, strict=True):
            on = np.take(table, np.take(joint_column, members), mode="clip")
            on *= np.take(weight_column, members)
            own += on
        return own


def surface_weights(areas: NDArray[np.floating], joint_indices: NDArray[np.integer],
                    joint_weights: NDArray[np.floating], members: NDArray[np.integer],
                    joints: Sequence[int] | set[int]) -> NDArray[np.float64]:
    """:meth:`SurfaceWeights.of` for one part.

    Parameters
    ----------
    areas : (n,) float
    joint_indices, joint_weights : (n, k)
    members : (m,) int
    joints : the part's joints

    Returns
    -------
    weights : (m,) float64
    """
    return SurfaceWeights(areas, joint_indices, joint_weights).of(members, joints)


def rig_vertex_areas(rig: Rig) -> NDArray[np.float64]:
    """(n,) surface area around each bind point of all meshes, concatenated as
    :func:`rig_influences` concatenates them (:func:`worker.core.rig.vertex_areas`)."""
    if not rig.meshes:
        return np.zeros(0)
    return np.concatenate([vertex_areas(m) for m in rig.meshes])


def fit_rig(rig: Rig, parts: Sequence[PartSpec], options: FitOptions | None = None
            ) -> tuple[list[CapsuleFit], list[Issue]]:
    """:func:`fit_parts` on a whole rig: every mesh's bind points and influences (vertices
    without a source weight left out), each weighted by its surface area."""
    points, idx, wts = rig_influences(rig, fitting=True)
    area = (options or FitOptions()).weighting == "area"
    return fit_parts(points, idx, wts, rig.skeleton, parts, options,
                     rig_vertex_areas(rig) if area else None)

