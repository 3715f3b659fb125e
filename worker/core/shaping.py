"""Capsule shapes that follow the part's own vertices: end parts and flat parts (pure numpy).

The fitter (:mod:`worker.core.fitting`) puts every capsule on its bone segment, head joint ->
tail joint, with a radius from the members' distances to it. Two kinds of part are badly served
by that, and :func:`shape_fits` re-shapes them from their member vertices after the fit:

**End parts** (a head, hand, foot, paw, tail tip): the part is a sphere (``head == tail``), has
a virtual tip (:attr:`PartSpec.tail_point`, auto-bones), its tail is a leaf joint that heads no
part (``HeadTop_End``, ``*_end``, ``*_Nub``, a fox's head bone), or no part of the profile starts at
its tail or below it (``Foot -> ToeBase``). Such a part also takes the vertices of its tail when
no part has it (:func:`orphan_joints`: a foot's toes). On the bone an end part is a sphere
around the joint (a fox's head: the snout bare) or a segment that stops at, or runs past, an end
bone placed anywhere (a ``HeadTop_End`` 10 cm above the skull). Re-shaped, the capsule lies on
the members' principal axis (the bone's direction when they are not elongated), from the joint's
projection onto it to the :attr:`ShapeOptions.tip_percentile` extent of the members less the
radius, so the cap ends at the surface; behind the joint its other cap ends at their extent too
(a heel behind the ankle; a round head becomes a sphere in its middle), but never past the joint
where that side is the parent's (the neck below a skull base). The line is centred across the
members' cross-section (p1..p99), except that a capsule wider than them across bulges on the
parent's side (a foot's capsule touches the sole and rises into the ankle rather than sinking
into the ground). The radius is the part's own statistic (median by default) of the members'
distances to that line when they are elongated (its cross-section), else to the new segment,
iterated with the tip, and at least 40 % of the members stay inside; a part shorter than its
width is a ball no longer than it, where that keeps 40 % inside. A part much thinner than wide
(a low-poly mitten hand, whose palm alone is too thick for the flat-part rule) is no thicker
than a flat part's bound, ``flat_cover`` times its half-thickness (:func:`thickness_bound`),
even where that leaves the rim of its slab, and 40 % of its members, outside: the ball of its
width stuck out of both faces (AnimatedHuman's hands: 54-57 % of the ball outside the mesh on
a grid of 1/200 of the height, 20 % with the bound). :func:`end_tip` is the same tip for a part
still to be fitted (auto-bones' virtual tails).

**Flat parts** (wings, fins, plates): the members are thin along one principal axis (the
smallest principal spread below :attr:`ShapeOptions.flat_ratio` of the middle one), so a
radius from distances to a segment is set by the part's width, not its thickness; and the thin
axis lies across the bone, the members fill their plane and have at least 16 distinct positions
(one edge loop of a low-poly limb is thin along its bone and hollow: on the shared rigs only
such loops, Michelle's shoulders and Fox's body, fall below 0.3; other parts are 0.4 or more).
The radius
is bounded by the thickness: ``flat_cover`` (sqrt 2) times the p90 half-thickness ``h``, the
smallest radius that covers a square of side ``2 h`` across a strip of the slab. Where one
such capsule cannot cover the part's width, it becomes several (at most ``max_split``),
side by side across the middle axis, each along the long axis in the slab's mid-plane over its
own strip of the members; all stay bound to the part's head joint, so they follow it in
animation. A part already fitted within the bound is left alone. A part with fewer than
``2 * min_piece_vertices`` vertices (one open quad: its 4 corners are a ring, and a ball of
radius sqrt 2 around them) is tested and split the same way over points on its own faces
and rim (:func:`_sheet_pieces`), its extra joints at the head's bind transform counting as
the head's; the strips of a sheet with no long axis run along its longest rim edge. A
strip's *members* are the corners of the faces its samples lie on (the vertices whose
skinning moves its piece of the surface; for one quad, all 4 corners, which no strip holds),
and its coverage figures are over its samples of those faces' interiors
(:attr:`CapsuleFit.surface`, ``FIT_FLAT_SHEET_STRIPS``), which QA measures too, at bind and
in animation (:func:`worker.core.qa.coverage.surface_outside`).

**End parts beside their bone** (:func:`mesh_pieces`, :func:`piece_along_bone`): an end
part's members are grouped into the connected pieces of their own faces (split vertices
welded). Where a piece goes round the bone's line the bone is in its flesh and every member
stays (a head with its eyes and hair); where none does (OpenUSD's LBS scene: the tip joint's
vertices are the ends of two bars beside its bone) the capsule would span the gap between the
pieces, and the piece nearest the bone is the part (``FIT_END_PART`` counts what it left out).

**End parts shorter than two radii** whose members begin past the joint on the parent's side
(the last cube of a closed box) run back to the joint: the back cap ends at the joint and the
radius is the cross-section's, not a ball between the members' extents that grows to reach
their corners and overreaches the end (:func:`_near_end`).

**Middle parts with an off-centre bone** (:func:`_recentre_middle`): in a flattened limb
(cross-section spread ratio below :attr:`ShapeOptions.thin_ratio`) whose bone runs near the
surface (Stegosaurus's thighs: ~0.0047 wide, 0.014 deep, the bone ~0.002 off the middle), a
capsule on the bone sticks out sideways (45 % of its volume outside). The capsule moves,
parallel to the bone, to the middle of the members' trimmed cross-section (p10..p90 on each
of its principal axes: plates, spikes and single stray vertices do not move it) when the bone
lies inside that range and is 0.15-0.5 of the radius off it (further, the members are not
around the bone: the dorsal plates above a back's bones), with the fitter's statistic of the
distances to the moved segment bounded by ``flat_cover`` times the cross-section's
half-thickness and floored at ``min_inside`` of the members inside, and only where that is
at most 0.95 of the fitted radius. The spec is kept (no ``head_point``/``tail_point``: the
ragdoll reads a tail point as an end part's); only the capsule (its bind transform) moves. A
recentred mirrored pair both get the larger radius, so that pooling keeps each one's floor.

**Coarse parts** (:func:`cross_span`): where the part's own faces (triangles whose three
corners are members, given as ``triangles``) span :attr:`ShapeOptions.coarse_span` or more
around its capsule's line, its vertices are too few to sample its surface: a box's are all
corners, at the half-diagonal, so their median is the circumscribed circle and 36 % or more
of the capsule is outside (ufbx's transformed-skin box: 41 %). Its radius statistic, and the
end parts' ``min_inside`` floor, are then taken over points spread evenly on those faces
(:func:`surface_samples`, weighted by area times the interpolated skin-weight share on the
part's joints): a square section of half-side ``a`` gets ``sqrt(5)/2 a`` over its sides, not
``sqrt 2 a``. Only where the faces go round the line (:attr:`ShapeOptions.surround_sectors`)
and the statistic is the median, a percentile or the mean (``cover`` and ``max`` count
vertices). QA still counts vertices: the corners stay outside such a capsule.

**Members behind the head joint** (:attr:`ShapeOptions.axial_gap`): a middle part whose
members' weighted median projects outside its segment (skin weights one bone behind the
skeleton: assimp's bar, each bone's vertices before its own head) gets a radius mostly made
of that gap along the bone (there 1.5-2x the bar's half-width, union/mesh volume 2.04). Its
capsule moves along its bone, as long, to the middle of the members' p10..p90 projections,
with the statistic of the distances to the moved segment and the ``min_inside`` floor, where
that shrinks it; like a recentred part's, only the capsule moves (the spec is kept), and it
stays bound to its head joint, whose vertices these are.

A part the profile or overrides placed (``offset``, ``fixed_radius``) is the artist's and is
not re-shaped, and neither is one whose membership is the seed's; ``radius_scale`` scales the
shaped radius (the shape itself, the tip included, comes from the unscaled one).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from worker.core.fitting import (
    CapsuleFit,
    FitOptions,
    PartSpec,
    SurfaceCover,
    SurfaceWeights,
    capsule_frame,
    dominant_chain,
    dominant_joints,
    member_distances,
    orthonormal_frame,
    radius_statistic,
    rig_influences,
    rig_vertex_areas,
    weighted_quantile,
    weighted_statistic,
)
from worker.core.geometry import point_segment_distances
from worker.core.influences import keep_strongest
from worker.core.qa.sides import is_left, mirror_name
from worker.core.rig import Rig, Skeleton, triangles
from worker.issues import Issue, issue

EndReason = Literal["sphere", "virtual tip", "leaf tail", "no part after the tail"]
_Known = tuple[NDArray[np.float64],
               tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]]
"""A part's member points (m, 3) and their :func:`principal_axes`."""
_Samples = tuple[NDArray[np.float64], NDArray[np.float64]]
"""Points on a part's own faces (s, 3) and their weights (s,) (:func:`surface_samples`)."""


@dataclass(frozen=True)
class ShapeOptions:
    """Settings of :func:`shape_fits` (the defaults were measured on the shared rigs)."""

    end_parts: bool = True
    """Re-shape end parts along their vertices."""
    flat_parts: bool = True
    """Bound the radius of flat parts by their thickness (and split them across)."""
    tip_percentile: float = 99.0
    """The extent of an end part's members its cap reaches (percentile of their projections;
    95 leaves a tapering tail tip or a hair bun 5-7 % of the height bare)."""
    width_percentile: float = 99.0
    """An end part's axis is centred between this percentile of its members' spread across it
    and its complement."""
    elongated_ratio: float = 2.0
    """Members are *elongated* when the largest principal variance exceeds this times the
    middle one; then the capsule lies on their principal axis, otherwise on the bone."""
    flat_ratio: float = 0.3
    """Flat: smallest principal spread (standard deviation) below this times the middle one."""
    flat_across: float = 0.7
    """Flat only when the thin axis is this far from the bone (``|cos|`` below it): a slab
    lies along its bone; members thin along the bone are one cross-section loop."""
    flat_hollow: float = 0.6
    """Flat only when the members fill their plane (:attr:`Slab.hollow` below this)."""
    thickness_percentile: float = 90.0
    """The half-thickness ``h`` of a flat part: this percentile of the members' distances to
    their mid-plane."""
    flat_cover: float = math.sqrt(2.0)
    """A flat part's radius is at most this times ``h``: sqrt 2 covers a ``2h x 2h`` cross
    section per capsule."""
    max_split: int = 8
    """Most capsules one flat part becomes."""
    flat_rigid: float = 0.75
    """A flat part is split only when at least this share of its members are its own bones'
    (strongest influence on the head or its chain to the tail): the pieces are bound to the
    head joint, so vertices of merged bones (fingers) would animate out of them."""
    min_piece_vertices: int = 8
    """Fewest members per capsule of a split part."""
    thin_ratio: float = math.sqrt(0.5)
    """An end part's radius is bounded by its thickness (:func:`thickness_bound`) when its
    smallest principal spread is below this times the middle one: then it is wider than the
    ``flat_cover * h`` capsule (Fox's paws, 0.76, and Y Bot's head top, 0.78, are not)."""
    min_inside: float = 0.4
    """An end part keeps at least this share of its members inside, and a ball is cut to
    their length only if it does (QA's ``QA_LOW_COVERAGE`` minimum)."""
    iterations: int = 4
    """Tip / radius rounds for an end part (they agree to well under 1 % after 3)."""
    recentre: bool = True
    """Move a middle part's capsule off an off-centre bone in a flattened limb (module
    docstring)."""
    recentre_trim: float = 10.0
    """The cross-section's middle is halfway between this percentile of the members' offsets
    across the bone and its complement, on each principal axis of the cross-section: a few
    vertices of a plate, a spike or a neighbour's flesh do not move it."""
    recentre_min: float = 0.15
    """Recentred only when the bone is at least this share of the radius off the middle."""
    recentre_max: float = 0.5
    """... and at most this share: members whose middle is further from the bone are not
    around it (a back's dorsal plates above the hips and body)."""
    recentre_shrink: float = 0.95
    """... and only when the recentred capsule is at most this share of the fitted radius."""
    coarse_span: float = math.radians(80.0)
    """A part's faces are too coarse for its vertices to sample its surface when they span
    this angle (radians) or more around its capsule's line (:func:`cross_span`, area-weighted
    median): a box's 90 degrees, not a hexagonal limb's 60 (on the shared rigs: the test
    boxes 90-180, Fox's paws 88-102 and Stegosaurus's front legs 94; every other part 76 or
    less). Its radius statistic is then taken over :func:`surface_samples` of its own faces
    (module docstring)."""
    sample_spacing: float = 0.2
    """The surface samples' spacing, in fitted radii."""
    surround_sectors: int = 6
    coarse_max_members: int = 512
    """Parts with more members than this are never tested for coarse faces: a limb needs
    only 4-8 edges around to span :attr:`coarse_span`, and the test's cost grows with the
    mesh (on a 1M-vertex humanoid the fit stage took 1.2 s with it for every part, 0.3 s
    without)."""
    """... and only when the faces go round the capsule's line: at least this many of eight
    equal sectors around it hold 1 % or more of the samples' weight."""
    axial_gap: Literal["off", "line", "shift"] = "shift"
    """A middle part whose members lie mostly beyond its segment's ends (module docstring):
    ``shift`` moves its capsule along the bone over them, ``line`` keeps it and measures
    the radius from the segment's line (with the ``min_inside`` floor, which the gap along
    the bone then sets: assimp's union/mesh volume 1.96 where ``shift`` gives 1.48),
    ``off`` leaves it."""


# --------------------------------------------------------------------------------------------
# Geometry of one part's vertices
# --------------------------------------------------------------------------------------------


def principal_axes(points: NDArray[np.floating]
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Mean, principal variances (ascending) and axes (columns) of a point set.

    Parameters
    ----------
    points : (m, 3) float

    Returns
    -------
    mean : (3,) float64
    variances : (3,) float64
        Ascending.
    axes : (3, 3) float64
        Column ``i`` is the unit axis of ``variances[i]``.
    """
    pts = np.asarray(points, dtype=np.float64)
    mean = _column_means(pts)
    centred = pts - mean
    values, vectors = np.linalg.eigh(centred.T @ centred / max(len(pts), 1))
    return mean, np.maximum(values, 0.0), vectors


def _column_means(points: NDArray[np.float64]) -> NDArray[np.float64]:
    """``points.mean(axis=0)`` of an (m, k) array, the same values, ~1.6x faster.

    numpy reduces axis 0 of a C-ordered array row after row (a k-long inner loop per row);
    a running sum down each column adds in the same order, in one strided pass each.
    """
    count = len(points)
    if count == 0 or points.ndim != 2:
        return np.asarray(points.mean(axis=0), dtype=np.float64)
    running = np.zeros(count)
    sums = np.zeros(points.shape[1])
    for c in range(points.shape[1]):
        np.cumsum(points[:, c], out=running)
        sums[c] = running[-1]
    return sums / count


def _row_norms(vectors: NDArray[np.float64]) -> NDArray[np.float64]:
    """``np.linalg.norm(vectors, axis=1)`` of (m, 3) vectors, the same values: the squares
    summed column by column in numpy's order (its axis-1 reduction of a 3-wide array runs a
    3-long inner loop per row, several times slower)."""
    squares = vectors[:, 0] * vectors[:, 0]
    squares += vectors[:, 1] * vectors[:, 1]
    squares += vectors[:, 2] * vectors[:, 2]
    return np.sqrt(squares, out=squares)


def _sorted_distinct(chunks: Sequence[NDArray[np.int64]]) -> NDArray[np.int64]:
    """``np.unique(np.concatenate(chunks))`` of index arrays: a stable sort (timsort, which
    merges the chunks in linear time when each is ascending, as members are), then repeats
    dropped (numpy's hash-based unique is several times slower on these)."""
    merged = np.concatenate(chunks)
    merged.sort(kind="stable")
    if len(merged) < 2:
        return merged
    repeat = np.zeros(len(merged), dtype=bool)
    np.equal(merged[1:], merged[:-1], out=repeat[1:])
    return merged[~repeat] if repeat.any() else merged


def _unit(v: NDArray[np.float64] | None) -> NDArray[np.float64] | None:
    if v is None:
        return None
    n = float(np.linalg.norm(v))
    return v / n if n > 0 and math.isfinite(n) else None


@dataclass(frozen=True)
class EndAxis:
    """The line an end part's capsule lies on.

    Attributes
    ----------
    origin : (3,) float64
        The joint's projection onto the line (where ``along`` is 0).
    direction : (3,) float64
        Unit, pointing from the joint towards the part's far end.
    back_allowed : bool
        The side behind the joint is not the parent's: the capsule may reach back over the
        vertices there (a heel).
    elongated : bool
        The line is the members' principal axis (otherwise the bone's direction).
    cross : (2, 3) float64
        The members' principal directions across the line.
    half_widths : (2,) float64
        Half their p1..p99 spread along ``cross`` (the line runs through the middle).
    """

    origin: NDArray[np.float64]
    direction: NDArray[np.float64]
    back_allowed: bool
    elongated: bool
    cross: NDArray[np.float64]
    half_widths: NDArray[np.float64]

    def towards_parent(self, radius: float, parent_dir: NDArray[np.float64] | None) -> EndAxis:
        """The line moved across so that a capsule of ``radius`` wider than the members
        bulges on the parent's side, its other side touching their extent: a foot's capsule
        rises into the ankle instead of sinking below the sole."""
        if parent_dir is None:
            return self
        origin = self.origin.copy()
        for w, half in zip(self.cross, self.half_widths, strict=True):
            toward = float(w @ parent_dir)
            if radius > half and abs(toward) > 0.3:
                origin += math.copysign(radius - half, toward) * w
        return replace(self, origin=origin)


def end_axis(points: NDArray[np.floating], joint: NDArray[np.floating],
             bone_dir: NDArray[np.floating] | None, parent_dir: NDArray[np.floating] | None,
             up: NDArray[np.floating], elongated_ratio: float = 2.0,
             percentile: float = 99.0, width_percentile: float = 99.0,
             principal: tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]
             | None = None) -> EndAxis:
    """The axis of an end part from its member vertices.

    Parameters
    ----------
    points : (m, 3) float
        The part's member vertices, bind pose, rig space (m >= 1).
    joint : (3,) float
        The part's head joint.
    bone_dir : (3,) float or None
        Direction the part runs along the skeleton (head -> tail, or parent -> joint for a
        sphere); None when unknown.
    parent_dir : (3,) float or None
        From the joint towards its parent joint (None for a root).
    up : (3,) float
        The rig's up axis, the last resort for a direction.
    elongated_ratio : float
        See :attr:`ShapeOptions.elongated_ratio`.
    percentile : float
        Of the projections, for choosing the side the vertices reach furthest.
    width_percentile : float
        The line is centred between this percentile of the members' spread across it and
        its complement.
    principal : tuple, optional
        :func:`principal_axes` of ``points``, when the caller has it.

    Returns
    -------
    EndAxis
    """
    pts = np.asarray(points, dtype=np.float64)
    head = np.asarray(joint, dtype=np.float64)
    bone = _unit(None if bone_dir is None else np.asarray(bone_dir, dtype=np.float64))
    parent = _unit(None if parent_dir is None else np.asarray(parent_dir, dtype=np.float64))
    mean, values, vectors = principal_axes(pts) if principal is None else principal
    elongated = len(pts) >= 3 and values[2] > elongated_ratio * values[1]
    if elongated:
        direction = vectors[:, 2]
        origin = mean + float((head - mean) @ direction) * direction
        along = (pts - origin) @ direction
        ahead = float(np.percentile(along, percentile))
        behind = float(np.percentile(-along, percentile))
        # The side the vertices reach furthest is the part's far end (toes, not heel; the
        # crown, not the neck); when the two are close the skeleton decides.
        if ahead < 0.8 * behind or (abs(ahead - behind) <= 0.2 * max(ahead, behind)
                                    and _points_back(direction, bone, parent)):
            direction = -direction
    else:
        towards = _unit(mean - head)
        direction = next((d for d in (bone, towards, _unit(np.asarray(up, dtype=np.float64)))
                          if d is not None), np.array([0.0, 1.0, 0.0]))
        origin = head
    back_allowed = parent is None or float(-direction @ parent) < 0.5
    # Centred across: the line runs through the middle of the members' cross-section (a foot's
    # axis halfway between instep and sole, not at the ankle's height).
    rel = pts - origin
    across = rel - np.outer(rel @ direction, direction)
    _, _, cross_axes = principal_axes(across)
    cross = cross_axes[:, 1:].T.copy()  # [:, 0] is ~ direction (no spread across)
    halves = np.zeros(2)
    for n, w in enumerate(cross):
        lo, hi = (float(v) for v in np.percentile(across @ w, [100 - width_percentile,
                                                                width_percentile]))
        origin = origin + 0.5 * (lo + hi) * w
        halves[n] = 0.5 * (hi - lo)
    return EndAxis(origin=origin, direction=direction, back_allowed=bool(back_allowed),
                   elongated=bool(elongated), cross=cross, half_widths=halves)


def _points_back(direction: NDArray[np.float64], bone: NDArray[np.float64] | None,
                 parent: NDArray[np.float64] | None) -> bool:
    """Does ``direction`` run against the bone / towards the parent?"""
    if bone is not None and abs(float(direction @ bone)) > 0.3:
        return float(direction @ bone) < 0
    if parent is not None and abs(float(direction @ parent)) > 0.3:
        return float(direction @ parent) > 0
    return False


def end_segment(points: NDArray[np.floating], axis: EndAxis, radius: float,
                percentile: float = 99.0) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Start and end of an end part's segment: caps end at the members' extents.

    Parameters
    ----------
    points : (m, 3) float
    axis : EndAxis
    radius : float
        The capsule's radius (the cap's length beyond each segment end).
    percentile : float
        The extent reached, as a percentile of the members' projections onto the axis.

    Returns
    -------
    start, end : (3,) float64
        The caps end at the members' extents along the axis: ahead of the joint's
        projection, and behind it only where ``axis.back_allowed`` (else the cap ends at the
        joint); equal (a sphere in the middle) when the members are shorter than ``2 r``.
    """
    near, far = _extents(np.asarray(points, dtype=np.float64), axis, percentile)
    return _segment(axis, near, far, radius)


def _extents(points: NDArray[np.float64], axis: EndAxis, percentile: float
             ) -> tuple[float, float]:
    """The members' extents along the axis from the joint's projection (behind: <= 0 only
    where the back is allowed). Moving the line across does not change them."""
    along = (points - axis.origin) @ axis.direction
    low, far = (float(v) for v in np.percentile(along, [100 - percentile, percentile]))
    near = low if axis.back_allowed else max(low, 0.0)  # parent's side: the cap stops at the joint
    return near, far


def _runs_back(axis: EndAxis, near: float, far: float, radius: float) -> bool:
    """Does an end part's segment run back to its joint (:func:`_near_end`)?"""
    return (not axis.back_allowed and near > 0.0 and far - near < 2.0 * radius
            and far >= 2.0 * radius)


def _near_end(axis: EndAxis, near: float, far: float, radius: float) -> float:
    """Where the back cap of an end part ends along its axis: at the members' near extent,
    or at the joint when they begin past it on the parent's side and are shorter than two
    radii while the joint is at least that far from their far extent. The bone from the
    joint is the part's own, and a ball between the members' extents grows until it reaches
    their corners: the last cube of a closed box (0.01 x 0.01 across, its last two rings 0.01
    apart) became a 0.0087 ball reaching 0.0016 past the box's end, where the segment from
    the joint with the cross-section's 0.0071 ends at it. The radius is then the statistic of
    the distances to the line, as an elongated part's."""
    return 0.0 if _runs_back(axis, near, far, radius) else near


def _segment(axis: EndAxis, near: float, far: float, radius: float
             ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    first, last = near + radius, far - radius
    if first > last:  # shorter than its width: a sphere in the middle
        first = last = 0.5 * (near + far)
    return axis.origin + first * axis.direction, axis.origin + last * axis.direction


def end_tip(points: NDArray[np.floating], head: NDArray[np.floating],
            bone_dir: NDArray[np.floating] | None, up: NDArray[np.floating], scale: float,
            radius: float | None = None, parent_dir: NDArray[np.floating] | None = None,
            percentile: float = 99.0, elongated_ratio: float = 2.0
            ) -> tuple[float, float, float] | None:
    """The virtual tail of an end part still to be fitted (auto-bones), or None for a sphere.

    The far end of :func:`end_segment` on :func:`end_axis`, with ``radius`` (default: the
    members' median distance to the axis, what a median fit will give).

    Parameters
    ----------
    points : (m, 3) float
        The part's vertices.
    head : (3,) float
        The part's joint.
    bone_dir : (3,) float or None
    up : (3,) float
    scale : float
        The rig's size (its height): a tip closer than ``1e-6 * scale`` to the joint is None.
    radius : float, optional
    parent_dir : (3,) float or None
    percentile, elongated_ratio : float
        As in :class:`ShapeOptions`.

    Returns
    -------
    tip : (float, float, float) or None
    """
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 2:
        return None
    axis = end_axis(pts, np.asarray(head, dtype=np.float64), bone_dir, parent_dir, up,
                    elongated_ratio, percentile)
    if radius is None:
        rel = pts - axis.origin
        along = rel @ axis.direction
        radius = float(np.median(_row_norms(rel - along[:, None] * axis.direction)))
    _, end = end_segment(pts, axis, radius, percentile)
    if float(np.linalg.norm(end - np.asarray(head, dtype=np.float64))) <= 1e-6 * scale:
        return None
    return (float(end[0]), float(end[1]), float(end[2]))


@dataclass(frozen=True)
class Slab:
    """A flat point set's frame.

    Attributes
    ----------
    centre : (3,) float64
        On the mid-plane.
    thin, middle, long : (3,) float64
        Principal axes, smallest spread first.
    half_thickness : float
        The ``thickness_percentile`` of the distances to the mid-plane.
    ratio : float
        Smallest principal spread over the middle one (standard deviations).
    hollow : float
        p10 over p50 of the in-plane distances from the centre, in units of each in-plane
        axis's spread: about 0.3 for a filled rectangle, 0.45 a filled disc, 1 for a ring
        (one edge loop of a limb, which is flat but is no flat part).
    """

    centre: NDArray[np.float64]
    thin: NDArray[np.float64]
    middle: NDArray[np.float64]
    long: NDArray[np.float64]
    half_thickness: float
    ratio: float
    hollow: float


def slab_of(points: NDArray[np.floating], thickness_percentile: float = 90.0) -> Slab:
    """Principal frame and thickness of a point set (flat or not: see :attr:`Slab.ratio`).

    Parameters
    ----------
    points : (m, 3) float
    thickness_percentile : float

    Returns
    -------
    Slab
    """
    pts = np.asarray(points, dtype=np.float64)
    mean, values, vectors = principal_axes(pts)
    ratio = math.sqrt(values[0] / values[1]) if values[1] > 0 else 1.0
    thin = vectors[:, 0]
    height = (pts - mean) @ thin
    # The mid-plane halfway between the faces (a median would sit on whichever face has more
    # vertices).
    low, high = (float(v) for v in np.percentile(height, [1, 99]))
    mid = 0.5 * (low + high)
    half = float(np.percentile(np.abs(height - mid), thickness_percentile))
    spread = np.sqrt(np.maximum(values[1:], 1e-300))
    rho = np.linalg.norm(((pts - mean) @ vectors[:, 1:]) / spread, axis=1)
    p10, p50 = (float(v) for v in np.percentile(rho, [10, 50]))
    return Slab(centre=mean + mid * thin, thin=thin, middle=vectors[:, 1], long=vectors[:, 2],
                half_thickness=half, ratio=ratio, hollow=p10 / p50 if p50 > 0 else 1.0)


@dataclass(frozen=True)
class Piece:
    """One capsule of a flat part.

    Attributes
    ----------
    start, end : (3,) float64
    radius : float
    members : (k,) int
        Positions into the part's member array (not vertex ids).
    """

    start: NDArray[np.float64]
    end: NDArray[np.float64]
    radius: float
    members: NDArray[np.intp]


def flat_pieces(points: NDArray[np.floating], slab: Slab, options: ShapeOptions | None = None
                ) -> list[Piece]:
    """Capsules of radius at most ``flat_cover * h`` across a slab, each along its long axis.

    Parameters
    ----------
    points : (m, 3) float
        The part's member vertices.
    slab : Slab
        :func:`slab_of` of them.
    options : ShapeOptions, optional

    Returns
    -------
    pieces : list of Piece
        Side by side across ``slab.middle``; one piece when the part is narrow enough.
    """
    opts = options or ShapeOptions()
    pts = np.asarray(points, dtype=np.float64)
    h = max(slab.half_thickness, 1e-12)
    radius = opts.flat_cover * h
    u = (pts - slab.centre) @ slab.middle
    v = (pts - slab.centre) @ slab.long
    lo, hi = float(u.min()), float(u.max())
    # Half the strip a capsule covers at the faces (|height| = h): sqrt(r^2 - h^2).
    half_strip = math.sqrt(max(radius * radius - h * h, 0.0)) or h
    count = max(1, math.ceil((hi - lo) / (2 * half_strip) - 1e-9))
    most = max(1, min(opts.max_split, len(pts) // max(opts.min_piece_vertices, 1)))
    if count > most:  # wider strips, so a bigger radius: still bounded, fewer capsules
        count = most
        half_strip = (hi - lo) / (2 * count)
        radius = math.sqrt(h * h + half_strip * half_strip)
    edges = np.linspace(lo, hi, count + 1)
    strip = np.clip(np.searchsorted(edges, u, side="right") - 1, 0, count - 1)
    pieces = []
    for i in range(count):
        members = np.flatnonzero(strip == i)
        if len(members) == 0:
            continue
        centre = slab.centre + 0.5 * (edges[i] + edges[i + 1]) * slab.middle
        first, last = float(v[members].min()), float(v[members].max())
        a, b = first + radius, last - radius
        if a > b:
            a = b = 0.5 * (first + last)
        pieces.append(Piece(start=centre + a * slab.long, end=centre + b * slab.long,
                            radius=radius, members=members))
    return pieces


# --------------------------------------------------------------------------------------------
# Re-shaping fitted parts
# --------------------------------------------------------------------------------------------


def _rigid_share(members: NDArray[np.int64], spec: PartSpec, parents: NDArray[np.integer],
                 own_vertices: Callable[[int], NDArray[np.int64]],
                 also: Sequence[int] = ()) -> float:
    """Share of ``members`` (ascending) whose strongest bone is the part's head or a bone on
    its chain to the tail (or one of ``also``): the vertices that move with the head joint,
    not merged bones'."""
    chain = [*dominant_chain(parents, spec.head, spec.tail), *also]
    rigid = np.concatenate([own_vertices(j) for j in chain]) if chain else np.zeros(0, np.int64)
    return float(np.isin(members, rigid, assume_unique=False).mean()) if len(members) else 0.0


def _capsule(spec: PartSpec, members: NDArray[np.int64], start: NDArray[np.float64],
             end: NDArray[np.float64], radius: float | None, points: NDArray[np.float64],
             joint_rot: NDArray[np.float64], fitting: FitOptions, base: CapsuleFit,
             fitted: float | None = None, weights: NDArray[np.float64] | None = None,
             cover: SurfaceCover | None = None) -> CapsuleFit:
    """A :class:`CapsuleFit` on segment ``start -> end`` over ``members`` (distinct vertex ids).

    ``radius`` None: the spec's statistic of the distances (times ``radius_scale``), as the
    fitter computes it; the metrics are the fitter's (inside share, outside percentiles).
    ``fitted``: the statistic reported as :attr:`CapsuleFit.fitted_radius` (default: over
    the distances to the segment, ``weights`` per member weighting it). ``cover``: the
    distances, statistic and metrics are over its points instead of the members
    (:attr:`CapsuleFit.surface`)."""
    dist = (member_distances(points, [members], start, end) if cover is None
            else point_segment_distances(cover.points(points), start, end))
    if fitted is None and weights is not None:
        fitted = radius_statistic(dist, spec, fitting.median, weights=weights)
    dist.sort()
    if fitted is None:
        fitted = radius_statistic(dist, spec, fitting.median, presorted=True)
    r = fitted * float(spec.radius_scale) if radius is None else float(radius)
    axis = end - start
    length = float(np.linalg.norm(axis))
    z = axis / length if length > 0 else joint_rot[:, 2]
    transform = np.eye(4)
    transform[:3, :3] = capsule_frame(z, joint_rot)
    transform[:3, 3] = (start + end) / 2
    inside = int(np.searchsorted(dist, r * (1.0 + fitting.inside_tolerance), side="right"))

    def outside(fraction: float) -> float:
        # max(d - r, 0) is monotone in d: its linear percentiles are those of d, mapped.
        h = (len(dist) - 1) * fraction
        lo = math.floor(h)
        hi = min(lo + 1, len(dist) - 1)
        a, b = max(dist[lo] - r, 0.0), max(dist[hi] - r, 0.0)
        return float(a + (h - lo) * (b - a))

    return replace(
        base, part=spec.name, radius=r, spine_length=length, bind_transform=transform,
        vertex_count=len(members), inside_fraction=inside / len(dist),
        outside_p50=outside(0.5), outside_p90=outside(0.9),
        outside_max=outside(1.0), spec=spec, issues=list(base.issues),
        sample_count=len(dist), fitted_radius=fitted,
        member_vertices=members if fitting.keep_members else None, surface=cover)


def _tuple(p: NDArray[np.float64]) -> tuple[float, float, float]:
    return (float(p[0]), float(p[1]), float(p[2]))


def end_reason(spec: PartSpec, skeleton: Skeleton, headed: set[int],
               children: list[list[int]] | None = None) -> EndReason | None:
    """Why ``spec`` is an end part, or None (see the module docstring).

    Parameters
    ----------
    spec : PartSpec
    skeleton : Skeleton
    headed : set of int
        Joints that head a part of the profile.
    children : list of list of int, optional
        ``skeleton.children()``, when the caller has it.
    """
    if spec.tail_point is not None:
        return "virtual tip"
    if spec.head == spec.tail:
        return "sphere"
    children = skeleton.children() if children is None else children
    # A leaf tail that heads a part (a sphere or a virtual tip there) continues the chain:
    # OpenUSD's LBS chain joint1 -> joint2 -> joint3 made joint2 an end part, a ball on the
    # box's far half whose cap stuck out of its end (39 % outside), where on its bone it
    # runs inside the box (20 %).
    if not children[spec.tail] and spec.tail not in headed:
        return "leaf tail"
    stack = [spec.tail]
    while stack:  # a part starting at the tail or below it continues the chain
        j = stack.pop()
        if j in headed:
            return None
        stack.extend(children[j])
    return "no part after the tail"


def _left_alone(spec: PartSpec) -> bool:
    """Adjusted by the artist, or fitted by the seed's rule (which stays the seed's)."""
    return (spec.fixed_radius is not None or any(spec.offset)
            or spec.head_point is not None or spec.membership not in ("segment", "dominant"))


def orphan_joints(spec: PartSpec, skeleton: Skeleton, owned: set[int],
                  children: list[list[int]] | None = None) -> list[int]:
    """Joints whose vertices an end part covers beyond its own: its tail when no part has it
    (``ToeBase``'s toes past ``Foot -> ToeBase``, whose segment membership stops at the
    joint), or, for a sphere, every joint below it that no part covers. Not the bones below
    the tail: a hand's fingers spread sideways and would make ``Hand -> HandMiddle1`` a
    paddle (a profile that wants them merged lists them as the part's extra joints).

    Parameters
    ----------
    spec : PartSpec
    skeleton : Skeleton
    owned : set of int
        Every part's head, the joints between its head and tail, its extra joints, and its
        tail where that heads a part.
    children : list of list of int, optional
        ``skeleton.children()``, when the caller has it.

    Returns
    -------
    joints : list of int
        The tail, or a sphere's joints reached from its head through joints nobody owns.
    """
    children = skeleton.children() if children is None else children
    if spec.head != spec.tail:
        return [spec.tail] if spec.tail not in owned else []
    stack = [c for c in children[spec.head] if c not in owned]
    found: list[int] = []
    seen: set[int] = set()
    while stack:
        j = stack.pop()
        if j in seen:
            continue
        seen.add(j)
        found.append(j)
        stack.extend(c for c in children[j] if c not in owned)
    return found


# --------------------------------------------------------------------------------------------
# Coarse parts: the radius statistic over the part's own faces
# --------------------------------------------------------------------------------------------


def surface_samples(points: NDArray[np.floating], triangles: NDArray[np.integer],
                    spacing: float, corner_weights: NDArray[np.floating] | None = None,
                    max_split: int = 16) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Points spread evenly over triangles, each standing for an equal share of its area.

    Every triangle is cut into ``s * s`` congruent sub-triangles (``s`` its longest edge over
    ``spacing``, rounded up, 1 to ``max_split``) and sampled at their centroids: a fixed
    pattern (the same samples on every run), uniform over the area.

    Parameters
    ----------
    points : (n, 3) float
    triangles : (t, 3) int
        Corner indices into ``points``.
    spacing : float
        The longest sub-triangle edge wanted (> 0).
    corner_weights : (n,) float, optional
        A weight per point, interpolated linearly over each triangle into its samples' weights
        (a skin-weight share); default 1.
    max_split : int
        Most cuts along a triangle's edge.

    Returns
    -------
    samples : (s, 3) float64
    weights : (s,) float64
        The area each sample stands for, times its interpolated ``corner_weights``.
    """
    pts = np.asarray(points, dtype=np.float64)
    tri = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    if len(tri) == 0:
        return np.zeros((0, 3)), np.zeros(0)
    a, b, c = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    ab, ac = b - a, c - a
    longest = np.maximum(np.maximum(_row_norms(ab), _row_norms(ac)), _row_norms(c - b))
    area = 0.5 * _row_norms(np.cross(ab, ac))
    cuts = np.clip(np.ceil(longest / max(spacing, 1e-300)), 1, max_split).astype(np.int64)
    corner = (None if corner_weights is None
              else np.asarray(corner_weights, dtype=np.float64)[tri])
    out_p: list[NDArray[np.float64]] = []
    out_w: list[NDArray[np.float64]] = []
    for s in np.unique(cuts):
        pick = np.flatnonzero(cuts == s)
        i, j = np.meshgrid(np.arange(s), np.arange(s), indexing="ij")
        up, down = i + j <= s - 1, i + j <= s - 2
        # Barycentric (u along ab, v along ac) of the up and down sub-triangles' centroids.
        u = np.concatenate([i[up] + 1 / 3, i[down] + 2 / 3]) / s
        v = np.concatenate([j[up] + 1 / 3, j[down] + 2 / 3]) / s
        p = (a[pick, None, :] + u[None, :, None] * ab[pick, None, :]
             + v[None, :, None] * ac[pick, None, :])
        w = np.repeat((area[pick] / (s * s))[:, None], len(u), axis=1)
        if corner is not None:
            k = corner[pick]
            w = w * (k[:, 0, None] * (1 - u - v)[None] + k[:, 1, None] * u[None]
                     + k[:, 2, None] * v[None])
        out_p.append(p.reshape(-1, 3))
        out_w.append(w.reshape(-1))
    return np.concatenate(out_p), np.concatenate(out_w)


def cross_span(points: NDArray[np.floating], triangles: NDArray[np.integer],
               origin: NDArray[np.floating], direction: NDArray[np.floating]) -> float:
    """How coarsely triangles go round a line: the area-weighted median of the angle each
    spans around it (the largest angle between two of its corners, seen along the line).

    A limb of ``k`` edges around has faces spanning ``360 / k`` degrees (an octagon's 45);
    a box's sides span 90 and its end caps, cut along a diagonal, 180.

    Parameters
    ----------
    points : (n, 3) float
    triangles : (t, 3) int, t >= 1
    origin, direction : (3,) float
        The line (``direction`` unit).

    Returns
    -------
    span : float
        Radians, 0 to pi.
    """
    pts = np.asarray(points, dtype=np.float64)
    tri = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    z = np.asarray(direction, dtype=np.float64)
    u, w = orthonormal_frame_of(z)
    rel = pts[tri.reshape(-1)] - np.asarray(origin, dtype=np.float64)
    angle = np.arctan2(rel @ w, rel @ u).reshape(-1, 3)
    span = np.zeros(len(tri))
    for p, q in ((0, 1), (1, 2), (0, 2)):
        d = np.abs(angle[:, p] - angle[:, q])
        span = np.maximum(span, np.minimum(d, 2 * np.pi - d))
    a, b, c = (pts[tri[:, k]] for k in range(3))
    area = 0.5 * _row_norms(np.cross(b - a, c - a))
    if float(area.sum()) <= 0:
        return float(np.median(span))
    return weighted_quantile(span, area, 0.5)


def orthonormal_frame_of(direction: NDArray[np.float64]
                         ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Two unit vectors across ``direction`` (unit), orthogonal to each other."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(direction[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(direction, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(direction, u)


def _weld_ids(cells: NDArray[np.float64]) -> NDArray[np.int64]:
    """(m,) one id per distinct row of the (m, 3) integer-valued ``cells``, ``0 ..``: rows
    packed into one int64 where their ranges allow (a 1-d unique is ~20x faster than
    ``np.unique(axis=0)``), else by rows."""
    lo = cells.min(axis=0) if len(cells) else np.zeros(3)
    span = (cells.max(axis=0) - lo + 1) if len(cells) else np.ones(3)
    if float(np.prod(span)) < 2.0 ** 62:
        rel = (cells - lo).astype(np.int64)
        packed = (rel[:, 0] * int(span[1]) + rel[:, 1]) * int(span[2]) + rel[:, 2]
        _, node = np.unique(packed, return_inverse=True)
    else:
        _, node = np.unique(cells, axis=0, return_inverse=True)
    return np.asarray(node, dtype=np.int64).reshape(-1)


def mesh_pieces(points: NDArray[np.floating], faces: NDArray[np.integer], members: NDArray[np.int64],
                weld: float) -> NDArray[np.int64]:
    """Which connected piece of the mesh each member lies in, over the members' own faces.

    Corners closer than ``weld`` count as one point (exporters split vertices at every UV
    seam or face: OpenUSD's skinned box has its own four corners per quad).

    Parameters
    ----------
    points : (n, 3) float
    faces : (f, 3) int
        Triangles whose corners are all ``members``.
    members : (m,) int
        Distinct vertex ids.
    weld : float
        The distance below which two corners are one point (> 0).

    Returns
    -------
    piece : (m,) int64
        A label per member, ``0 .. pieces - 1``, in order of first appearance.
    """
    ids = np.asarray(members, dtype=np.int64)
    if len(ids) == 0:
        return np.zeros(0, dtype=np.int64)
    keys = np.floor(np.take(np.asarray(points, dtype=np.float64), ids, axis=0) / weld)
    node = _weld_ids(keys)
    where = np.full(int(ids.max()) + 1, -1, dtype=np.int64)
    where[ids] = np.arange(len(ids))
    tri = node[where[np.asarray(faces, dtype=np.int64).reshape(-1, 3)]]
    u = np.concatenate([tri[:, 0], tri[:, 1]])
    v = np.concatenate([tri[:, 1], tri[:, 2]])
    label = np.arange(int(node.max()) + 1)
    while True:  # hook every edge's larger root onto the smaller, then flatten the trees
        lu, lv = label[u], label[v]
        low, high = np.minimum(lu, lv), np.maximum(lu, lv)
        if not bool((low != high).any()):
            break
        np.minimum.at(label, high, low)
        while True:
            jumped = label[label]
            if bool((jumped == label).all()):
                break
            label = jumped
    _, piece = np.unique(label[node], return_inverse=True)
    return piece.reshape(-1).astype(np.int64)


def surrounds(points: NDArray[np.floating], origin: NDArray[np.floating],
              direction: NDArray[np.floating], max_gap: float = math.radians(120.0)) -> bool:
    """Do the points go round the line ``origin``, ``direction`` (unit): seen along it, no
    angular gap between them wider than ``max_gap``? A box's corners (gaps of 90 degrees)
    do; a bar beside the line does not."""
    u, w = orthonormal_frame_of(np.asarray(direction, dtype=np.float64))
    rel = np.asarray(points, dtype=np.float64) - np.asarray(origin, dtype=np.float64)
    x, y = rel @ u, rel @ w
    off = np.hypot(x, y) > 1e-9 * max(float(np.abs(rel).max(initial=0.0)), 1e-300)
    if int(np.count_nonzero(off)) < 3:
        return False
    angle = np.sort(np.arctan2(y[off], x[off]))
    gaps = np.diff(np.concatenate([angle, angle[:1] + 2 * np.pi]))
    return float(gaps.max()) <= max_gap


def piece_along_bone(points: NDArray[np.floating], members: NDArray[np.int64],
                     piece: NDArray[np.int64], start: NDArray[np.floating],
                     end: NDArray[np.floating]) -> NDArray[np.int64]:
    """The members on the mesh piece the part's bone runs along, where it runs along none.

    Where a piece goes round the bone's line (:func:`surrounds`), the bone is in its flesh and
    every member stays (a head with its hair and eyes, a foot with its claws: they are the
    part too). Where none does (an end bone whose vertices are the tips of two bars beside
    it), a capsule over all of them spans the gap between the pieces: the piece nearest the
    bone segment (median member distance) is the part.

    Parameters
    ----------
    points : (n, 3) float
    members : (m,) int
        Distinct vertex ids, ascending.
    piece : (m,) int
        :func:`mesh_pieces` of ``members``.
    start, end : (3,) float
        The bone (``end - start`` not zero).

    Returns
    -------
    members : (k,) int64
        Ascending; ``members`` itself when it is one piece.
    """
    count = int(piece.max()) + 1 if len(piece) else 0
    if count <= 1:
        return members
    a = np.asarray(start, dtype=np.float64)
    direction = np.asarray(end, dtype=np.float64) - a
    direction = direction / float(np.linalg.norm(direction))
    pts = np.take(np.asarray(points, dtype=np.float64), members, axis=0)
    if any(surrounds(pts[piece == k], a, direction) for k in range(count)):
        return members
    dist = point_segment_distances(pts, a, a + direction * float(np.linalg.norm(np.asarray(end) - a)))
    nearest = min(range(count), key=lambda k: (float(np.median(dist[piece == k])), k))
    return members[piece == nearest]


def shape_fits(
    points: NDArray[np.floating],
    joint_indices: NDArray[np.integer],
    joint_weights: NDArray[np.floating],
    skeleton: Skeleton,
    fits: Sequence[CapsuleFit],
    height: float,
    up_axis: str = "Y",
    fitting: FitOptions | None = None,
    options: ShapeOptions | None = None,
    vertex_areas: NDArray[np.floating] | None = None,
    triangles: NDArray[np.integer] | None = None,
) -> tuple[list[CapsuleFit], list[Issue]]:
    """End parts along their vertices, flat parts bounded by their thickness.

    Parameters
    ----------
    points : (n, 3) float
        Bind-pose points, rig space, as given to the fitter.
    joint_indices, joint_weights : (n, k)
        The influences given to the fitter (only which joints deform anything is read).
    skeleton : Skeleton
    fits : sequence of CapsuleFit
        :func:`worker.core.fitting.fit_parts` output, fitted with
        ``FitOptions.keep_members`` (a fit without members is passed through).
    height : float
        The rig's height, rig units.
    up_axis : {"X", "Y", "Z"}
    fitting : FitOptions, optional
        The fit's options (median rule, tolerance, whether to keep members in the result).
    options : ShapeOptions, optional
    vertex_areas : (n,) float, optional
        Surface area per point, as given to the fitter: an end part's radius statistic is
        area-weighted as the fit's is (``FitOptions.weighting``).
    triangles : (t, 3) int, optional
        The meshes' triangles, corners indexing ``points``: a coarse part's radius statistic
        is then taken over its own faces (with area weighting only; module docstring).

    Returns
    -------
    fits : list of CapsuleFit
        In the input order; a split part's capsules in its place, the first under the part's
        name, the others ``<part>_2`` ... (their ``spec.split_of`` is the part).
    issues : list of Issue
        ``FIT_END_PART`` / ``FIT_FLAT_PART`` / ``FIT_FLAT_PART_SPLIT`` /
        ``FIT_FLAT_SHEET_STRIPS`` / ``FIT_RECENTRED`` / ``FIT_COARSE_PART`` /
        ``FIT_AXIAL_SHIFT`` (info), one per re-shaped part and change.
    """
    opts = options or ShapeOptions()
    fit_opts = fitting or FitOptions(keep_members=True)
    pts = np.asarray(points, dtype=np.float64)
    surface = (SurfaceWeights(vertex_areas, joint_indices, joint_weights)
               if vertex_areas is not None and fit_opts.weighting == "area" else None)
    bind = np.asarray(skeleton.bind_world, dtype=np.float64)
    pos = bind[:, :3, 3]
    parents = np.asarray(skeleton.parents)
    idx = np.asarray(joint_indices)
    wts = np.asarray(joint_weights, dtype=np.float64)
    if idx.ndim == 1:
        idx, wts = idx[:, None], wts[:, None]
    strongest: list[NDArray[np.int32]] = []
    by_joint: dict[int, NDArray[np.int64]] = {}

    def own_vertices(joint: int) -> NDArray[np.int64]:
        """Vertices whose strongest kept influence is ``joint``, ascending (on demand: a few
        joints are asked for, so one comparison each beats sorting every vertex)."""
        if not strongest:
            kept_i, kept_w = keep_strongest(idx, wts, fit_opts.max_influences, renormalize=False)
            strongest.append(dominant_joints(kept_i, kept_w, pts, skeleton)[0])
        if joint not in by_joint:
            by_joint[joint] = np.flatnonzero(strongest[0] == joint)
        return by_joint[joint]
    headed = {f.spec.head for f in fits}
    children = skeleton.children()
    owned: set[int] = set()
    for f in fits:
        s = f.spec
        owned |= {s.head, *s.extra_joints, *dominant_chain(parents, s.head, s.tail)}
        if s.tail in headed:
            owned.add(s.tail)
    up = np.zeros(3)
    up[{"X": 0, "Y": 1, "Z": 2}.get(up_axis, 1)] = 1.0
    scale = max(float(height), 1e-12)
    taken = {f.part for f in fits}
    faces = (_FaceIndex(triangles, pts, surface)
             if triangles is not None and surface is not None and len(pts) else None)
    topology = (faces if faces is not None or triangles is None or not len(pts)
                else _FaceIndex(triangles, pts, None))

    out: list[CapsuleFit] = []
    issues: list[Issue] = []
    recentred: dict[str, int] = {}
    reshaped: list[tuple[int, CapsuleFit, tuple[str, ...]]] = []  # middle parts moved
    for fit in fits:
        spec = fit.spec
        if fit.member_vertices is None or len(fit.member_vertices) < 2 or _left_alone(spec):
            out.append(fit)
            continue
        members = fit.member_vertices  # one sample per vertex for the geometry
        if len(members) > 1 and not bool(np.all(members[1:] > members[:-1])):
            members = _sorted_distinct([members])
        head = pos[spec.head]
        parent = int(parents[spec.head])
        parent_dir = None
        if parent >= 0 and float(np.linalg.norm(pos[parent] - head)) > 1e-6 * scale:
            parent_dir = _unit(pos[parent] - head)
        sphere = spec.head == spec.tail and spec.tail_point is None
        tail = head if sphere else (pos[spec.tail] if spec.tail_point is None
                                    else np.asarray(spec.tail_point, dtype=np.float64))
        seg = tail - head
        seg2 = float(seg @ seg)
        if sphere or seg2 <= (1e-6 * scale) ** 2:
            bone_dir = None if parent_dir is None else -parent_dir
        else:
            bone_dir = _unit(seg)

        known: _Known | None = None  # the members' points and principal axes, once
        if opts.flat_parts and len(members) >= 2 * opts.min_piece_vertices:
            part_pts = np.take(pts, members, axis=0)  # take: ~6x faster than pts[members]
            principal = principal_axes(part_pts)
            known = (part_pts, principal)
            _, variances, axes = principal
            # A wing is thin across its bone; members thin *along* the bone are one edge loop
            # of a low-poly limb (a cross-section), not a flat part.
            thin_enough = variances[0] < opts.flat_ratio ** 2 * variances[1]
            across = bone_dir is None or abs(float(axes[:, 0] @ bone_dir)) < opts.flat_across
            slab = slab_of(part_pts, opts.thickness_percentile) if thin_enough and across else None
            if (slab is not None and slab.hollow < opts.flat_hollow
                    and fit.radius > opts.flat_cover * slab.half_thickness * (1 + 1e-9)
                    # Pieces are bound to the head joint: only a part that moves with it is
                    # split (a hand with merged fingers is flat too, but its fingers curl).
                    and _rigid_share(members, spec, parents, own_vertices) >= opts.flat_rigid
                    # Split vertices (UV seams) repeat positions: 24 members may be 4 points.
                    and len(np.unique(part_pts, axis=0)) >= 2 * opts.min_piece_vertices):
                pieces = flat_pieces(part_pts, slab, opts)
                joint_rot = orthonormal_frame(bind[spec.head])
                out.extend(_split(fit, pieces, members, pts, joint_rot, fit_opts, taken,
                                  slab, issues, height))
                continue
        elif (opts.flat_parts and faces is not None
              and len(members) < 2 * opts.min_piece_vertices
              and _rigid_share(members, spec, parents, own_vertices,
                               _coincident(spec, bind, scale)) >= opts.flat_rigid):
            sheet = _sheet_pieces(fit, members, pts, faces, bone_dir, opts)
            if sheet is not None:
                joint_rot = orthonormal_frame(bind[spec.head])
                out.extend(_split(fit, sheet[0], members, pts, joint_rot, fit_opts, taken,
                                  sheet[2], issues, height, sheet[1]))
                continue
        if not opts.end_parts:
            out.append(fit)
            continue
        reason = end_reason(spec, skeleton, headed, children)
        if reason is None:
            weights = (None if surface is None or spec.membership in ("seed", "any") else
                       surface.of(members, {*dominant_chain(parents, spec.head, spec.tail),
                                            spec.head, spec.tail, *spec.extra_joints}))
            moved = _recentre_middle(fit, members, pts, bind, fit_opts, opts, weights)
            kinds: tuple[str, ...] = ("FIT_RECENTRED",)
            if moved is None:
                joints = {*dominant_chain(parents, spec.head, spec.tail), spec.head, spec.tail,
                          *spec.extra_joints}
                surfaced = _surface_middle(fit, members, pts, bind, fit_opts, opts,
                                           np.ones(len(members)) if weights is None else weights,
                                           faces, joints)
                if surfaced is not None:
                    moved, kinds = surfaced
            if moved is not None:
                recentred[moved.part] = len(out)
                reshaped.append((len(out), fit, kinds))
            out.append(fit if moved is None else moved)
            continue
        # An end part also covers the vertices of the bones below it that no part has.
        extra = [own_vertices(j) for j in orphan_joints(spec, skeleton, owned, children)]
        extended = _sorted_distinct([members, *extra]) if extra else members
        added, left_out = len(extended) - len(members), 0
        # Only the mesh pieces the bone runs along: pieces beside it pull the capsule off
        # its flesh (OpenUSD's LBS scene: the tip joint's capsule spanned the gap between
        # the ends of two bars, 80 % of it outside the mesh). The bone is the skeleton's: a
        # virtual tip was guessed from every piece's vertices.
        bone_start = pos[spec.head] if parent < 0 or spec.tail != spec.head else pos[parent]
        bone_end = pos[spec.tail] if spec.tail != spec.head else pos[spec.head]
        if topology is not None and float(np.linalg.norm(bone_end - bone_start)) > 1e-6 * scale:
            kept = piece_along_bone(pts, extended, mesh_pieces(
                pts, topology.own(extended), extended, 1e-6 * scale), bone_start, bone_end)
            if len(kept) != len(extended):
                left_out = len(extended) - len(kept)
                extended = kept
                if spec.tail_point is not None:
                    bone_dir = _unit(bone_end - bone_start)
        if len(extended) != len(members):
            known = None
        joints = {*dominant_chain(parents, spec.head, spec.tail), spec.head, spec.tail,
                  *spec.extra_joints, *orphan_joints(spec, skeleton, owned, children)}
        weights = (None if surface is None or spec.membership in ("seed", "any") else
                   surface.of(extended, joints))
        samples = None
        if weights is not None and faces is not None:
            line = bone_dir if fit.spine_length <= 0 else fit.bind_transform[:3, 2]
            samples = (None if line is None else
                       faces.coarse_samples(extended, head, line, joints, fit.fitted_radius,
                                            fit.spec, opts))
        out.append(_reshape_end(fit, extended, pts, bind, bone_dir, parent_dir, up, fit_opts,
                                opts, reason, issues, scale, known, weights, samples,
                                (added, left_out)))
    _same_radius_for_mirrors(out, recentred, pts, bind, fit_opts)
    for i, before, kinds in reshaped:  # after the mirrors' radii agree: the final figures
        shaped = out[i]
        offset = float(np.linalg.norm(shaped.bind_transform[:3, 3] - before.bind_transform[:3, 3]))
        for code in kinds:
            issues.append(issue(code, f"part {shaped.part}", part=shaped.part,
                                offset=f"{offset / scale:.4f}",
                                before=f"{before.radius / scale:.4f}",
                                radius=f"{shaped.radius / scale:.4f}"))
    return out, issues


def _same_radius_for_mirrors(out: list[CapsuleFit], recentred: dict[str, int],
                             pts: NDArray[np.float64], bind: NDArray[np.float64],
                             fit_opts: FitOptions) -> None:
    """Both recentred parts of a mirrored pair get the larger radius (in place): each keeps
    its ``min_inside`` floor through :func:`worker.core.mirrored.pool_mirrored`, which would
    otherwise average them (Stegosaurus's thighs: 0.00484 and 0.00459 pooled to 0.0047, 37 %
    of the left one's vertices inside)."""
    for name, i in recentred.items():
        other = mirror_name(name)
        k = recentred.get(other) if other is not None and is_left(name) else None
        if k is None:
            continue
        radius = max(out[i].radius, out[k].radius)
        for j in (i, k):
            fit = out[j]
            if fit.radius < radius and fit.member_vertices is not None:
                start, end = _ends(fit)
                out[j] = _capsule(fit.spec, fit.member_vertices, start, end, radius, pts,
                                  orthonormal_frame(bind[fit.spec.head]), fit_opts, fit,
                                  fitted=radius / float(fit.spec.radius_scale or 1.0))


def _ends(fit: CapsuleFit) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    half = 0.5 * fit.spine_length * fit.bind_transform[:3, 2]
    return fit.bind_transform[:3, 3] - half, fit.bind_transform[:3, 3] + half


def _reshape_end(fit: CapsuleFit, members: NDArray[np.int64], pts: NDArray[np.float64],
                 bind: NDArray[np.float64], bone_dir: NDArray[np.float64] | None,
                 parent_dir: NDArray[np.float64] | None, up: NDArray[np.float64],
                 fit_opts: FitOptions, opts: ShapeOptions, reason: EndReason,
                 issues: list[Issue], scale: float, known: _Known | None = None,
                 weights: NDArray[np.float64] | None = None,
                 samples: _Samples | None = None,
                 changed: tuple[int, int] = (0, 0)) -> CapsuleFit:
    """An end part's capsule along its vertices, tip and radius iterated to agree
    (``known``: the members' points and :func:`principal_axes`, when already computed;
    ``weights``: per member, the radius statistic's; ``samples``: points on the part's own
    faces and their weights, which then take the members' place in the radius statistic and
    its ``min_inside`` floor; ``changed``: how many vertices of bones without a part were
    added to the fit's members, and how many on mesh pieces off the bone were left out)."""
    spec = fit.spec
    part_pts = np.take(pts, members, axis=0) if known is None else known[0]
    joint_rot = orthonormal_frame(bind[spec.head])
    axis = end_axis(part_pts, bind[spec.head, :3, 3], bone_dir, parent_dir, up,
                    opts.elongated_ratio, opts.tip_percentile, opts.width_percentile,
                    None if known is None else known[1])
    near, far = _extents(part_pts, axis, opts.tip_percentile)
    # An elongated part's radius is its statistic of the distances to the *line*, its
    # cross-section: distances to the segment count the caps' reach along it too, so a wider
    # radius shortens the segment, which lengthens them again (a paw became a ball). A round
    # part's is that of the distances to the segment (a ball's to its centre).
    # The shape comes from the unscaled radius; radius_scale then scales it (the tip stays).
    unscaled = replace(spec, radius_scale=1.0)
    bound = thickness_bound(part_pts, axis.direction, parent_dir, opts, scale)
    radius = min(fit.fitted_radius, bound)
    for _ in range(max(opts.iterations, 1)):
        line = axis.towards_parent(radius, parent_dir)
        on_line = axis.elongated or _runs_back(axis, near, far, radius)
        if samples is not None:
            dist = _sample_distances(samples[0], line, near, far, radius, on_line)
            fitted = min(bound, weighted_statistic(dist, samples[1], unscaled, fit_opts.median))
            settled = abs(fitted - radius) <= 1e-3 * max(radius, 1e-12)
            radius = fitted
            if settled:
                break
            continue
        if on_line:
            rel = part_pts - line.origin
            dist = _row_norms(rel - np.outer(rel @ line.direction, line.direction))
        else:
            dist = member_distances(pts, [members], *_segment(line, near, far, radius))
        fitted = min(bound, radius_statistic(dist, unscaled, fit_opts.median, weights=weights)
                     if weights is not None else
                     radius_statistic(np.sort(dist), unscaled, fit_opts.median, presorted=True))
        settled = abs(fitted - radius) <= 1e-3 * max(radius, 1e-12)
        radius = fitted
        if settled:
            break
    line = axis.towards_parent(radius, parent_dir)
    start, end = _segment(line, _near_end(axis, near, far, radius), far, radius)
    # At least min_inside of the members inside (QA's coverage minimum): the vertices behind
    # the joint on the parent's side, past the caps, count against the line's statistic.
    # A wider radius shortens the segment: the last round keeps the segment and only widens.
    for last in range(max(opts.iterations, 1), -1, -1):
        # The thickness bound wins: a slab's rim vertices stay outside a capsule as thin as it.
        need = min(bound, _inside_floor(pts, members, start, end, opts.min_inside, samples))
        if radius >= need:
            break
        radius = need
        if last:
            line = axis.towards_parent(radius, parent_dir)
            start, end = _segment(line, _near_end(axis, near, far, radius), far, radius)
    ball = 0.5 * (far - near)
    if np.allclose(start, end) and radius > ball > 0:
        # Shorter than its width: a ball no longer than the members (a paw's pad), unless
        # that leaves them uncovered (one edge loop of a neck: a ring around the ball).
        if samples is not None:
            if _inside_floor(pts, members, start, end, opts.min_inside, samples) <= ball:
                radius = ball
        elif _capsule(unscaled, members, start, end, ball, pts, joint_rot, fit_opts, fit,
                      weights=weights).inside_fraction >= opts.min_inside:
            radius = ball
    new_spec = replace(spec, head_point=_tuple(start), tail_point=_tuple(end))
    shaped = _capsule(new_spec, members, start, end, radius * float(spec.radius_scale), pts,
                      joint_rot, fit_opts, fit, fitted=radius)
    issues.append(issue("FIT_END_PART", f"part {spec.name}", part=spec.name, why=reason,
                        length=f"{shaped.spine_length / scale:.3f}",
                        before=f"{fit.radius / scale:.3f}", radius=f"{shaped.radius / scale:.3f}",
                        added=changed[0], left_out=changed[1]))
    return shaped


def _recentre_middle(fit: CapsuleFit, members: NDArray[np.int64], pts: NDArray[np.float64],
                     bind: NDArray[np.float64], fit_opts: FitOptions, opts: ShapeOptions,
                     weights: NDArray[np.float64] | None = None) -> CapsuleFit | None:
    """A middle part's capsule moved across its bone to the middle of a flattened
    cross-section (:attr:`ShapeOptions.recentre`), or None where the rule does not apply.

    The spec is kept (``head_point`` / ``tail_point`` stay None: the part still runs from
    joint to joint for membership and the ragdoll); only the capsule moves, parallel to the
    bone. ``weights``: per member, the radius statistic's."""
    spec = fit.spec
    length = fit.spine_length
    if not opts.recentre or length <= 0 or len(members) < 2 * opts.min_piece_vertices:
        return None
    z = fit.bind_transform[:3, 2]
    centre = fit.bind_transform[:3, 3]
    start, end = centre - 0.5 * length * z, centre + 0.5 * length * z
    part_pts = np.take(pts, members, axis=0)
    rel = part_pts - start
    across = rel - np.outer(rel @ z, z)
    _, values, axes = principal_axes(across)  # values[0]: along the bone (~0)
    if values[2] <= 0 or math.sqrt(values[1] / values[2]) >= opts.thin_ratio:
        return None  # round enough: the median radius of the bone's line fits it
    shift = np.zeros(3)
    for w in (axes[:, 1], axes[:, 2]):
        offsets = across @ w
        lo, hi = (float(v) for v in np.percentile(offsets, [opts.recentre_trim,
                                                            100 - opts.recentre_trim]))
        mid = 0.5 * (lo + hi)
        if abs(mid) >= 0.5 * (hi - lo):
            return None  # the bone is outside its members (a ring or sheet on one side)
        shift += mid * w
    offset = float(np.linalg.norm(shift))
    if not opts.recentre_min * fit.radius <= offset <= opts.recentre_max * fit.radius:
        return None
    start, end = start + shift, end + shift
    dist = member_distances(pts, [members], start, end)
    unscaled = replace(spec, radius_scale=1.0)
    fitted = (radius_statistic(dist, unscaled, fit_opts.median, weights=weights)
              if weights is not None else radius_statistic(dist, unscaled, fit_opts.median))
    thin = axes[:, 1]
    heights = (across - shift) @ thin
    bound = opts.flat_cover * float(np.percentile(np.abs(heights), opts.thickness_percentile))
    dist.sort()
    need = float(dist[max(math.ceil(opts.min_inside * len(dist) - 1e-9), 1) - 1])
    radius = max(min(fitted, bound), need)
    if radius > opts.recentre_shrink * fit.fitted_radius:
        return None  # no clearly thinner capsule: the bone's is kept
    joint_rot = orthonormal_frame(bind[spec.head])
    return _capsule(spec, members, start, end, radius * float(spec.radius_scale), pts,
                    joint_rot, fit_opts, fit, fitted=radius)


_INDEXED_MEMBERS = 512
"""Parts with more members find their faces by a pass over every triangle, not through the
sorted index (:meth:`_FaceIndex.own`)."""


class _FaceIndex:
    """The triangles by their first corner, for finding a part's own faces (all three
    corners members) without scanning every triangle per part.

    Parameters
    ----------
    triangles : (t, 3) int
    points : (n, 3) float64
    surface : SurfaceWeights
        The fit's influences (a sample's weight is its skin-weight share on the part's
        joints, :meth:`SurfaceWeights.share`).
    """

    def __init__(self, triangles: NDArray[np.integer], points: NDArray[np.float64],
                 surface: SurfaceWeights | None) -> None:
        count = len(points)
        self._points = points
        self._raw = triangles
        self._valid: NDArray[np.int64] | None = None
        self._sorted: NDArray[np.int64] | None = None
        self._starts = np.zeros(0, dtype=np.int64)
        self._count = count
        self._surface = surface

    @property
    def triangles(self) -> NDArray[np.int64]:
        """(t, 3) the valid triangles, sorted by their first corner (built on first use: most
        fits ask for no part's faces)."""
        if self._sorted is None:
            tri = self._valid_triangles()
            self._sorted = tri[np.argsort(tri[:, 0], kind="stable")]
            self._starts = np.searchsorted(self._sorted[:, 0], np.arange(self._count + 1))
        return self._sorted

    def _valid_triangles(self) -> NDArray[np.int64]:
        if self._valid is None:
            tri = np.asarray(self._raw, dtype=np.int64).reshape(-1, 3)
            # Column by column (a row-wise min of a (t, 3) array is ~8x slower), and no copy
            # when every triangle is valid (the loaders' are).
            if len(tri) and (min(int(tri[:, k].min()) for k in range(3)) < 0
                             or max(int(tri[:, k].max()) for k in range(3)) >= self._count):
                ok = np.ones(len(tri), dtype=bool)
                for k in range(3):
                    ok &= (tri[:, k] >= 0) & (tri[:, k] < self._count)
                tri = tri[ok]
            self._valid = tri
        return self._valid

    def own(self, members: NDArray[np.int64]) -> NDArray[np.int64]:
        """(f, 3) the triangles whose corners are all ``members`` (distinct vertex ids), in
        the order of :attr:`triangles` (for a large part, in the meshes' order)."""
        member = np.zeros(self._count, dtype=bool)
        member[members] = True
        if self._sorted is None and len(members) > _INDEXED_MEMBERS:
            # A large part (a head or a hand of a dense mesh) touches many faces anyway: one
            # pass over the triangles beats sorting them all for the index (600k vertices:
            # ~15 ms a part against 0.25 s for the index).
            valid = self._valid_triangles()
            return valid[member[valid[:, 0]] & member[valid[:, 1]] & member[valid[:, 2]]]
        triangles = self.triangles
        first, last = self._starts[members], self._starts[members + 1]
        lengths = last - first
        total = int(lengths.sum())
        if total == 0:
            return np.zeros((0, 3), dtype=np.int64)
        # Each triangle once, from its first corner; then its other two must be members.
        offsets = np.repeat(first - np.cumsum(lengths) + lengths, lengths)
        candidates = triangles[offsets + np.arange(total)]
        return candidates[member[candidates[:, 1]] & member[candidates[:, 2]]]

    def share(self, vertices: NDArray[np.int64], joints: set[int]) -> NDArray[np.float64]:
        """(v,) the share of each vertex's skin weight on ``joints``."""
        assert self._surface is not None, "a face index without skin weights has no shares"
        return self._surface.share(vertices, joints)

    def coarse_samples(self, members: NDArray[np.int64], origin: NDArray[np.float64],
                       direction: NDArray[np.float64], joints: set[int], radius: float,
                       spec: PartSpec, opts: ShapeOptions) -> _Samples | None:
        """Samples of the part's own faces where they are too coarse for its vertices
        (:attr:`ShapeOptions.coarse_span` around the line ``origin``, ``direction``), else
        None (also for a statistic that counts vertices, ``cover`` and ``max``)."""
        if (spec.radius_mode in ("cover", "max") or not radius > 0
                or len(members) > opts.coarse_max_members):
            return None
        own = self.own(members)
        unit = _unit(np.asarray(direction, dtype=np.float64))
        if len(own) == 0 or unit is None:
            return None
        pts = self._points
        # Every k-th face for the span of a finely meshed part: a median of 500 or more of
        # them, which only decides where it is near the threshold (fine parts are far below).
        stride = max(len(own) // 500, 1)
        if cross_span(pts, own[::stride], origin, unit) < opts.coarse_span:
            return None
        corners = np.unique(own)
        weight = np.zeros(self._count)
        weight[corners] = self.share(corners, joints)
        samples, weights = surface_samples(pts, own, opts.sample_spacing * radius, weight)
        if len(samples) == 0 or not float(weights.sum()) > 0:
            return None
        # The faces must go round the line: two end caps in a plane through it (the tips of
        # two parallel bars joined by one tip part) are no cross-section.
        u, w = orthonormal_frame_of(unit)
        rel = samples - np.asarray(origin, dtype=np.float64)
        sector = np.floor((np.arctan2(rel @ w, rel @ u) + np.pi) / (2 * np.pi) * 8).astype(int)
        held = np.bincount(np.clip(sector, 0, 7), weights=weights, minlength=8)
        if int(np.count_nonzero(held > 0.01 * float(weights.sum()))) < opts.surround_sectors:
            return None
        return samples, weights


def _sample_distances(samples: NDArray[np.float64], line: EndAxis, near: float, far: float,
                      radius: float, on_line: bool) -> NDArray[np.float64]:
    """Distances of surface samples to an end part's line or to its segment."""
    if on_line:
        rel = samples - line.origin
        return _row_norms(rel - np.outer(rel @ line.direction, line.direction))
    start, end = _segment(line, near, far, radius)
    return point_segment_distances(samples, start, end)


def _inside_floor(pts: NDArray[np.float64], members: NDArray[np.int64],
                  start: NDArray[np.float64], end: NDArray[np.float64], share: float,
                  samples: _Samples | None) -> float:
    """The smallest radius keeping ``share`` of the members (or of the samples' weight)
    within it of segment ``start -> end``."""
    if samples is not None:
        return weighted_quantile(point_segment_distances(samples[0], start, end), samples[1], share)
    dist = member_distances(pts, [members], start, end)
    dist.sort()
    return float(dist[max(math.ceil(share * len(dist) - 1e-9), 1) - 1])


def _surface_middle(fit: CapsuleFit, members: NDArray[np.int64], pts: NDArray[np.float64],
                    bind: NDArray[np.float64], fit_opts: FitOptions, opts: ShapeOptions,
                    weights: NDArray[np.float64], faces: _FaceIndex | None,
                    joints: set[int]) -> tuple[CapsuleFit, tuple[str, ...]] | None:
    """A middle part's radius from its own faces where they are coarse, and from its
    segment's line where its members lie mostly beyond the segment's ends (module
    docstring), with the info codes that say which (``FIT_COARSE_PART``,
    ``FIT_AXIAL_SHIFT``); None where neither applies or the radius would not shrink."""
    spec = fit.spec
    length = fit.spine_length
    if length <= 0 or spec.radius_mode in ("cover", "max"):
        return None
    z = fit.bind_transform[:3, 2]
    centre = fit.bind_transform[:3, 3]
    start, end = centre - 0.5 * length * z, centre + 0.5 * length * z
    samples = (None if faces is None else
               faces.coarse_samples(members, start, z, joints, fit.fitted_radius, spec, opts))
    where, weight = ((samples[0], samples[1]) if samples is not None
                     else (np.take(pts, members, axis=0), weights))
    if not float(weight.sum()) > 0:
        return None
    rel = where - start
    along = rel @ z
    middle = weighted_quantile(along, weight, 0.5)
    gap = opts.axial_gap != "off" and not 0.0 <= middle <= length
    if samples is None and not gap:
        return None
    kinds = (("FIT_COARSE_PART",) if samples is not None else ()) + (
        ("FIT_AXIAL_SHIFT",) if gap and opts.axial_gap == "shift" else ())
    if gap and opts.axial_gap == "shift":
        lo, hi = (weighted_quantile(along, weight, q) for q in (0.1, 0.9))
        delta = (0.5 * (lo + hi) - 0.5 * length) * z
        start, end = start + delta, end + delta
        gap = False
    dist = (_row_norms(rel - np.outer(along, z)) if gap
            else point_segment_distances(where, start, end))
    unscaled = replace(spec, radius_scale=1.0)
    fitted = weighted_statistic(dist, weight, unscaled, fit_opts.median)
    floor = (weighted_quantile(point_segment_distances(where, start, end), weight, opts.min_inside)
             if samples is not None else
             _inside_floor(pts, members, start, end, opts.min_inside, None))
    radius = max(fitted, floor)
    if radius >= fit.fitted_radius * (1 - 1e-6):
        return None
    joint_rot = orthonormal_frame(bind[spec.head])
    return _capsule(spec, members, start, end, radius * float(spec.radius_scale), pts,
                    joint_rot, fit_opts, fit, fitted=radius), kinds


def thickness_bound(points: NDArray[np.floating], direction: NDArray[np.floating],
                    parent_dir: NDArray[np.floating] | None, options: ShapeOptions | None = None,
                    scale: float = 1.0) -> float:
    """The largest radius an end part's capsule may have: ``flat_cover`` times the members'
    half-thickness across its line, or inf where that does not bound it.

    A capsule wider than ``sqrt 2`` times a part's half-thickness ``h`` sticks out of both its
    faces (the flat parts' bound, :func:`flat_pieces`). It applies to parts thinner than
    :attr:`ShapeOptions.thin_ratio` of their width (a low-poly mitten hand: 0.30; a round part
    keeps its own radius), but not where the thinnest principal axis runs along the
    line (the members are a cross-section loop), nor towards the parent (a foot's or a
    head's members are cut off where the shin or the neck goes on, and a capsule there sinks
    into that flesh: :meth:`EndAxis.towards_parent`), nor to members without thickness (a
    plane: no capsule fits it).

    Parameters
    ----------
    points : (m, 3) float
        The part's member vertices.
    direction : (3,) float
        Unit, the capsule's line.
    parent_dir : (3,) float or None
        Unit, from the part's joint towards its parent joint.
    options : ShapeOptions, optional
        ``thickness_percentile``, ``thin_ratio``, ``flat_cover``, ``flat_across``.
    scale : float
        The rig's height: a half-thickness below ``1e-4 * scale`` is none.

    Returns
    -------
    bound : float
        Rig units, or ``math.inf``.
    """
    opts = options or ShapeOptions()
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 4:
        return math.inf
    slab = slab_of(pts, opts.thickness_percentile)
    if slab.ratio >= opts.thin_ratio:
        return math.inf
    line = np.asarray(direction, dtype=np.float64)
    if abs(float(slab.thin @ line)) >= opts.flat_across:
        return math.inf
    if parent_dir is not None and abs(float(slab.thin @ np.asarray(parent_dir))) > 0.3:
        return math.inf
    if slab.half_thickness <= 1e-4 * scale:
        return math.inf
    return opts.flat_cover * slab.half_thickness


def _coincident(spec: PartSpec, bind: NDArray[np.float64], scale: float) -> list[int]:
    """The part's extra joints whose bind transform is its head's (same place and frame):
    the rest pose cannot tell their vertices from the head's (a sheet skinned to several
    root joints at one origin), so the sheet's pieces count them as the head's own."""
    head = bind[spec.head]
    return [j for j in spec.extra_joints
            if float(np.abs(bind[j, :3, :3] - head[:3, :3]).max()) <= 1e-6
            and float(np.linalg.norm(bind[j, :3, 3] - head[:3, 3])) <= 1e-6 * scale]


def _sheet_pieces(fit: CapsuleFit, members: NDArray[np.int64], pts: NDArray[np.float64],
                  faces: _FaceIndex, bone_dir: NDArray[np.float64] | None,
                  opts: ShapeOptions) -> tuple[list[Piece], list[SurfaceCover], Slab] | None:
    """A flat part with too few vertices for the flat-part rule (fewer than
    ``2 * min_piece_vertices``: one quad's 4 corners are a ring, not a filled plane), split
    from points spread on its own faces (:func:`surface_samples`, ``sample_spacing`` fitted
    radii apart) and along its rim by the same tests and :func:`flat_pieces`; None where those
    faces are no flat part.

    Returns
    -------
    pieces : list of Piece
        Each piece's ``members`` are positions into ``members`` (ascending, distinct): the
        corners of the faces its samples lie on, the vertices whose skinning moves its strip
        of the surface.
    covers : list of SurfaceCover
        Per piece, the samples of the faces' interiors in its strip (the rim's only where it
        has none): its coverage is measured over them, since no strip holds a corner.
    slab : Slab
        :func:`slab_of` the samples.
    """
    if len(members) >= 2 * opts.min_piece_vertices or not fit.fitted_radius > 0:
        return None
    own = faces.own(members)
    if len(own) == 0:
        return None
    # A sheet is its own faces: members off them (by position; split corners repeat one) make
    # the part a band of a bigger surface, one ring of a closed body with a face or two among
    # its vertices, which strips over those faces would leave bare.
    corners = np.unique(pts[np.unique(own)], axis=0)
    if len(np.unique(np.concatenate([corners, pts[members]]), axis=0)) > len(corners):
        return None
    # A quarter of the usual spacing: the strips are several times narrower than the one
    # capsule fitted on the corners, and their coverage is measured on these samples.
    spacing = 0.25 * opts.sample_spacing * fit.fitted_radius
    # The rim too (edges of one own face), as finely: a strip's caps then end at the sheet's
    # edge, not a sub-triangle's centroid short of it.
    edges = np.sort(own[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 3, 2), axis=2)
    pairs, count = np.unique(edges.reshape(-1, 2), axis=0, return_counts=True)
    rim = pairs[count == 1]
    # One face at a time, so that each sample knows its face and its barycentric coordinates
    # (a part this small has few faces).
    chunks, coords, inner_mask, face_ids = [], [], [], []
    for k in range(len(own)):
        a, b, c = (pts[own[k, n]] for n in range(3))
        basis = np.stack([b - a, c - a], axis=1)  # (3, 2)
        if not float(np.linalg.norm(np.cross(b - a, c - a))) > 0:
            continue  # a degenerate face has no area to cover
        inner = surface_samples(pts, own[k:k + 1], spacing)[0]
        on_rim = [e for e in edges[k] if bool(np.any(np.all(rim == e, axis=1)))]
        lines = [pts[e0] + np.outer((np.arange(n) + 0.5) / n, pts[e1] - pts[e0])
                 for e0, e1 in on_rim
                 for n in [max(math.ceil(float(np.linalg.norm(pts[e1] - pts[e0])) / spacing),
                               1)]]
        chunk = np.concatenate([inner, *lines])
        uv = np.linalg.lstsq(basis, (chunk - a).T, rcond=None)[0].T  # (s, 2)
        chunks.append(chunk)
        coords.append(np.column_stack([1.0 - uv.sum(axis=1), uv]))
        inner_mask.append(np.arange(len(chunk)) < len(inner))
        face_ids.append(np.full(len(chunk), k))
    if not chunks:
        return None
    samples = np.concatenate(chunks)
    bary = np.concatenate(coords)
    interior = np.concatenate(inner_mask)
    face_of = np.concatenate(face_ids)
    if len(np.unique(samples, axis=0)) < 2 * opts.min_piece_vertices:
        return None
    _, variances, axes = principal_axes(samples)
    if not variances[0] < opts.flat_ratio ** 2 * variances[1]:
        return None
    if bone_dir is not None and abs(float(axes[:, 0] @ bone_dir)) >= opts.flat_across:
        return None
    slab = slab_of(samples, opts.thickness_percentile)
    if (slab.hollow >= opts.flat_hollow
            or fit.radius <= opts.flat_cover * slab.half_thickness * (1 + 1e-9)):
        return None
    if variances[2] < 1.2 * variances[1] and len(rim):
        # No long axis in the plane (a square: any two axes across each other are principal):
        # the strips run along its longest rim edge, so that each spans the sheet edge to
        # edge, not a diagonal whose corner strips are short.
        direction = pts[rim[:, 1]] - pts[rim[:, 0]]
        along = direction[int(np.argmax(_row_norms(direction)))]
        along = along - (along @ slab.thin) * slab.thin
        long = _unit(along)
        if long is not None:
            slab = replace(slab, long=long, middle=np.cross(slab.thin, long))
    pieces, covers = [], []
    for piece in flat_pieces(samples, slab, opts):
        corners = np.unique(own[np.unique(face_of[piece.members])])
        pieces.append(replace(piece, members=np.searchsorted(members, corners)))
        held = piece.members[interior[piece.members]]
        held = held if len(held) else piece.members
        covers.append(SurfaceCover(corners=own[face_of[held]], barycentric=bary[held]))
    return pieces, covers, slab


def _split(fit: CapsuleFit, pieces: list[Piece], members: NDArray[np.int64],
           pts: NDArray[np.float64], joint_rot: NDArray[np.float64], fit_opts: FitOptions,
           taken: set[str], slab: Slab, issues: list[Issue], height: float,
           covers: Sequence[SurfaceCover] | None = None) -> list[CapsuleFit]:
    """The capsules of a flat part (its name on the first, ``<part>_2`` ... on the others).

    ``covers``: per piece, the points on the part's faces its coverage is measured over (a
    sheet's strips, :func:`_sheet_pieces`); the part's own fit warnings then go on its first
    capsule only, since they are about the part (its few vertices), not each strip."""
    spec = fit.spec
    names = []
    for n in range(len(pieces)):
        name = spec.name if n == 0 else f"{spec.name}_{n + 1}"
        k = n + 1
        while n > 0 and name in taken:  # a profile part already has that name
            k += 1
            name = f"{spec.name}_{k}"
        taken.add(name)
        names.append(name)
    out = []
    for n, (name, piece) in enumerate(zip(names, pieces, strict=True)):
        piece_spec = replace(spec, name=name, head_point=_tuple(piece.start),
                             tail_point=_tuple(piece.end),
                             split_of=spec.name if len(pieces) > 1 else None)
        base = fit if covers is None or n == 0 else replace(fit, issues=[])
        out.append(_capsule(piece_spec, members[piece.members], piece.start, piece.end,
                            piece.radius * float(spec.radius_scale), pts, joint_rot, fit_opts,
                            base, cover=None if covers is None else covers[n]))
    scale = max(height, 1e-12)
    args = {"part": spec.name, "thickness": f"{2 * slab.half_thickness / scale:.3f}",
            "ratio": f"{slab.ratio:.2f}", "before": f"{fit.radius / scale:.3f}",
            "radius": f"{pieces[0].radius / scale:.3f}"}
    if covers is not None:
        issues.append(issue("FIT_FLAT_SHEET_STRIPS", f"part {spec.name}", count=len(pieces),
                            parts=", ".join(names), vertices=len(members),
                            samples=sum(len(c) for c in covers), **args))
    elif len(pieces) > 1:
        issues.append(issue("FIT_FLAT_PART_SPLIT", f"part {spec.name}", count=len(pieces),
                            parts=", ".join(names), **args))
    else:
        issues.append(issue("FIT_FLAT_PART", f"part {spec.name}", **args))
    return out


def shape_rig_fits(rig: Rig, fits: Sequence[CapsuleFit], fitting: FitOptions | None = None,
                   options: ShapeOptions | None = None) -> tuple[list[CapsuleFit], list[Issue]]:
    """:func:`shape_fits` on a whole rig (every mesh's bind points and fitting influences, the
    surface areas when ``fitting`` weighs by area, as :func:`worker.core.fitting.fit_rig`,
    and its triangles, :func:`rig_triangles`)."""
    points, idx, wts = rig_influences(rig, fitting=True)
    area = (fitting or FitOptions()).weighting == "area"
    return shape_fits(points, idx, wts, rig.skeleton, fits, rig.height(), rig.up_axis, fitting,
                      options, rig_vertex_areas(rig) if area else None, rig_triangles(rig))


def rig_triangles(rig: Rig) -> NDArray[np.int64]:
    """(t, 3) every mesh's triangles (:func:`worker.core.rig.triangles`), their corners
    indexing the meshes' points concatenated as :func:`worker.core.fitting.rig_influences`
    concatenates them."""
    if len(rig.meshes) == 1:  # the mesh's own (read-only) array: no 2 copies of it
        return triangles(rig.meshes[0])
    out = [np.zeros((0, 3), dtype=np.int64)]
    base = 0
    for mesh in rig.meshes:
        out.append(np.asarray(triangles(mesh), dtype=np.int64) + base)
        base += len(mesh.points)
    return np.concatenate(out)
