"""Fit quality on every shared rig capfit reads: the measured targets of the fit-quality work.

Run from the project root::

    python bench/bench_fit_quality.py                 # all rigs; writes the fit_quality section
    python bench/bench_fit_quality.py --rigs Fox.glb mixamo_ybot.fbx --no-write
    python bench/bench_fit_quality.py --json          # one JSON row per rig on stdout
    python bench/bench_fit_quality.py --commit 60f3799 --markdown docs/fit_quality_baseline.md

Each rig goes through :func:`worker.pipeline.fit.fit_asset` in-process, exactly as ``capfit fit``
runs it: the default profile choice (``auto``), default options, no previews, into a
temporary folder. The figures come from the fit's own QA (:func:`worker.core.qa.evaluate.evaluate`,
the ``qa`` block of report.json) where it has them; the rest is measured here on the same
bind-pose rig, with the QA module's geometry helpers.

Figures per character (targets in brackets; ``height`` is the bind-pose mesh's extent along
the rig's up axis, its largest extent for a flat rig lying in the ground plane):

- **outside**: per capsule, the share of its volume outside the mesh solid (QA's voxel
  estimate, ``PartQA.outside_mesh``); the count and share of measured capsules with at most
  35 % outside [>= 90 % of them]. QA leaves a capsule unmeasured when it covers fewer than 27
  voxels of its grid; such capsules (and their mirrored twins, so that a pair is measured
  alike) are measured here on a finer grid of the same kind (:func:`worker.core.qa.volume.voxelize`,
  pitch a sixth of the smallest such radius). Surface voxels count as solid (QA's rule), so
  a capsule on a part only a few voxels thick reads as more inside than it is.
- **volume**: union of the capsules / mesh volume (``VolumeResult.ratio``) [0.8 - 1.6].
- **symmetry**: per mirrored pair of parts (QA's ``Symmetry``: ``Left``/``Right`` names), the
  radius asymmetry ``max / min - 1``; the worst pair [<= 2 % where the mesh is
  mirror-symmetric]. Next to it the mesh's own asymmetry: the bind-pose vertices mirrored
  across the sagittal plane, their distance to the nearest point of the mesh surface (its
  triangles sampled every 1 % of the height, and its vertices), p95 over the vertices, in % of the height;
  per pair the same over the two parts' member vertices, and how much their member counts
  differ (``max / min - 1``). The plane is the one fitted to the
  skeleton's left/right joint pairs (names that differ only in the side word or token, a
  trailing number ignored: Fox's ``b_LeftUpperArm_09`` / ``b_RightUpperArm_06``), or a
  plane normal to a horizontal rig axis where the mesh is more symmetric about that
  (:func:`sagittal_plane`). A mesh
  counts as mirror-symmetric when that p95 is at most :data:`SYMMETRIC_MESH_P95` of the
  height.
- **largest radius** / the body's largest extent (QA's plausibility size) [<= 0.25].
- **end parts**: parts whose head is their tail (a sphere), whose tail is a virtual tip
  (``tail_point``), or after whose tail no other part of the profile starts: the last part
  of a chain (``HeadTop -> HeadTop_End``, ``LeftFoot -> LeftToeBase``; a leaf tail where
  another part starts, Fox's ``Neck -> b_Head_05`` before the ``Head`` sphere, is not,
  unless the fit gives it a virtual tip).
  Along the part's tip direction (head -> tail; for a sphere, from its centre to its member
  vertices' centroid): how far its member vertices reach beyond the capsule's tip
  (**uncovered**), and how far the capsule reaches beyond its member vertices
  (**overreach**), in % of the character's height [<= 3 % each: the issue's "3 % of the
  height", the unit of its other figures, with a tip at the p95 extent] and, stricter, in %
  of the members' own extent along that direction (shown beside it, no target);
  also the lowest capsule point below the mesh's lowest point (feet sinking into the
  ground), in % of the height, without a target.
- **seed compatibility**: ``bench/bench_membership.py``'s check (a seed-format profile on
  mixamo_ybot with ``--membership seed`` against ``bench/seed_port.py``, the literal port of
  the seed's loop) [radius and length within 3 %], when the measured worker has it.

A rig capfit cannot read (or that has no skinned mesh) is listed with the reason.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

ROOT = Path(__file__).resolve().parents[1]
BENCH = Path(__file__).resolve().parent

if TYPE_CHECKING:
    from worker.core.fitting import CapsuleFit
    from worker.core.qa.results import QAResult
    from worker.core.rig import Rig

OUTSIDE_MAX = 0.35
"""A capsule passes when at most this share of its volume is outside the mesh."""
OUTSIDE_PASS_SHARE = 0.90
"""... and a character passes when at least this share of its capsules do."""
VOLUME_RANGE = (0.8, 1.6)
"""Capsule union / mesh volume."""
ASYMMETRY_MAX = 0.02
"""Worst mirrored pair's radius asymmetry (max / min - 1), on mirror-symmetric meshes."""
SYMMETRIC_MESH_P95 = 0.01
"""A mesh is mirror-symmetric when 95 % of its mirrored vertices lie within this share of the
height of its surface."""
RADIUS_FRACTION_MAX = 0.25
"""Largest capsule radius / the body's largest extent."""
END_MAX = 0.03
"""End parts: uncovered and overreach beyond the tip, share of the height."""
SURFACE_SPACING = 0.01
"""Mesh surface samples for the asymmetry figure: this share of the height apart."""
MAX_QUERIES = 3000
"""Mirrored vertices measured per character (an evenly spaced subset of larger meshes; a
pair's figure uses its members in that subset, or all its members when fewer than
:data:`MIN_PAIR_QUERIES` are in it)."""
MIN_PAIR_QUERIES = 50
ENCLOSED_MIN = 0.01
"""A mesh without a closed piece encloses a volume when at least this share of its voxel solid
lies more than a voxel beyond its surface voxels (:class:`Enclosure`; the shared characters
without a closed mesh: 13 % to 40 %, a flat sheet 0)."""
ASYMMETRY_CAP = 0.03
"""Mirrored distances are measured up to this share of the height (larger ones are ``inf``:
an asymmetry figure above it prints as such)."""


# --------------------------------------------------------------------------------------------
# Measurements (pure functions of a rig and its fits; tests check them on synthetic rigs)
# --------------------------------------------------------------------------------------------


def up_vector(rig: Rig) -> NDArray[np.float64]:
    """(3,) unit vector of the rig's up axis."""
    return np.eye(3)[{"X": 0, "Y": 1, "Z": 2}[rig.up_axis]]


def height_of(rig: Rig) -> float:
    """The length figures are relative to: the bind-pose mesh's extent along the up axis, or
    its largest extent when the up extent is below a tenth of that (a flat rig lying in the
    ground plane); rig units, 0 without mesh points."""
    pts = rig.bind_points()
    if not len(pts):
        return 0.0
    up = float(np.ptp(pts @ up_vector(rig)))
    size = float(np.ptp(pts, axis=0).max())
    return up if up >= 0.1 * size else size


def _side_key(name: str) -> str:
    """A joint name without a trailing ``_<digits>`` / ``.<digits>`` index."""
    import re

    return re.sub(r"[_.]\d+$", "", name)


def mirrored_joint_pairs(names: list[str]) -> list[tuple[int, int]]:
    """(left, right) joint index pairs whose names differ only in the side.

    Parameters
    ----------
    names : list of str
        Joint names.

    Returns
    -------
    list of (int, int)
    """
    from worker.core.qa.sides import is_left, mirror_name

    by_key: dict[str, int] = {}
    for i, n in enumerate(names):
        by_key.setdefault(_side_key(n), i)
    pairs = []
    for i, n in enumerate(names):
        key = _side_key(n)
        twin = mirror_name(key)
        if twin is None or twin == key or not is_left(key) or twin not in by_key:
            continue
        pairs.append((i, by_key[twin]))
    return pairs


@dataclass
class Plane:
    point: NDArray[np.float64]
    """(3,) a point of the plane, rig space."""
    normal: NDArray[np.float64]
    """(3,) unit normal (towards the character's left where known)."""
    source: str
    """``joints`` (fitted to left/right joint pairs) or ``axis X|Y|Z`` (guessed)."""

    def mirror(self, points: NDArray[np.floating]) -> NDArray[np.float64]:
        """(n, 3) points reflected across the plane."""
        p = np.asarray(points, dtype=np.float64)
        side = (p - self.point) @ self.normal
        return np.asarray(p - 2.0 * side[:, None] * self.normal)


def sagittal_plane(rig: Rig, surface: NDArray[np.float64] | None = None) -> Plane | None:
    """The character's mirror plane (see the module docstring).

    Candidates: the plane fitted to the skeleton's left/right joint pairs (when it has
    any: normal the mean left - right direction, through the pairs' midpoints), the same
    normal through the mesh's vertex centroid, and the planes normal to each horizontal rig
    axis through that centroid. The result is the candidate the mesh is most symmetric about
    (:func:`mesh_asymmetry`), the joint-pair plane on a tie within 5 %: a rig whose side
    names pair the wrong joints (CesiumMan's ``arm_joint_L__2_`` is not the mirror of
    ``arm_joint_R__2_``) still gets its true plane.

    Parameters
    ----------
    rig : Rig
    surface : (s, 3) float, optional
        :func:`surface_samples` of the rig, when already made.

    Returns
    -------
    Plane or None
        ``None`` for a rig without joints or mesh points.
    """
    pos = rig.skeleton.bind_positions()
    if len(pos) == 0 or not len(rig.bind_points()):
        return None
    pairs = mirrored_joint_pairs(list(rig.skeleton.names))
    spans = np.array([pos[a] - pos[b] for a, b in pairs]).reshape(-1, 3)
    lengths = np.linalg.norm(spans, axis=1)
    keep = lengths > 1e-9 * max(float(np.ptp(pos, axis=0).max(initial=0.0)), 1e-300)
    candidates: list[Plane] = []
    if keep.any():
        unit = spans[keep] / lengths[keep, None]
        normal = unit.sum(axis=0)
        if np.linalg.norm(normal) > 0:
            mids = np.array([(pos[a] + pos[b]) / 2 for a, b in pairs])[keep]
            centre = mids.mean(axis=0)
            candidates.append(Plane(centre, normal / np.linalg.norm(normal), "joints"))
    # A symmetric mesh's vertex centroid lies on its mirror plane (a skeleton's joints need
    # not be placed symmetrically about it).
    centroid = rig.bind_points().astype(np.float64).mean(axis=0)
    if candidates:
        candidates.append(Plane(centroid, candidates[0].normal, "joints, mesh centroid"))
    up = {"X": 0, "Y": 1, "Z": 2}[rig.up_axis]
    candidates += [Plane(centroid, np.eye(3)[axis], f"axis {'XYZ'[axis]}")
                   for axis in range(3) if axis != up]
    if surface is None:
        surface = surface_samples(rig, SURFACE_SPACING * max(height_of(rig), 1e-300))
    scored = [(mesh_asymmetry(rig, plane, surface=surface), k, plane)
              for k, plane in enumerate(candidates)]
    scored = [(a if math.isfinite(a) else math.inf, k, p) for a, k, p in scored]
    best = min(scored, key=lambda t: (t[0], t[1]))
    first = scored[0]
    if first[2].source == "joints" and first[0] <= 1.05 * best[0] + 1e-9:
        return first[2]
    return best[2]


def surface_samples(rig: Rig, spacing: float) -> NDArray[np.float64]:
    """(s, 3) points on the bind-pose mesh: its vertices and its triangles sampled at most
    ``spacing`` apart."""
    from worker.core.qa.volume import _triangle_samples
    from worker.core.rig import triangles

    corners = [m.bind_points()[triangles(m)] for m in rig.meshes]
    tris = np.concatenate([c for c in corners if len(c)]) if any(len(c) for c in corners) \
        else np.zeros((0, 3, 3))
    pts = rig.bind_points().astype(np.float64)
    if len(tris) == 0:
        return pts
    samples = _triangle_samples(tris.astype(np.float64), spacing)
    # One sample per half-spacing cell (neighbouring triangles repeat their edges' samples).
    _, first = np.unique(np.floor(samples / (spacing / 2)).astype(np.int64), axis=0,
                         return_index=True)
    return np.concatenate([pts, samples[np.sort(first)]])


def nearest_distances(queries: NDArray[np.floating], points: NDArray[np.floating],
                      cap: float | None = None) -> NDArray[np.float64]:
    """Distance of each query to its nearest point.

    Parameters
    ----------
    queries : (q, 3) float
    points : (n, 3) float
    cap : float, optional
        Only distances up to ``cap`` are wanted: the points are hashed into cells of that
        size and each query looks at its own and the 26 neighbouring cells (exact for every
        distance up to ``cap``; a larger one comes back as ``inf``). Default: brute force.

    Returns
    -------
    (q,) float64
        ``inf`` for every query when ``points`` is empty.
    """
    p = np.asarray(points, dtype=np.float64)
    q = np.asarray(queries, dtype=np.float64)
    out = np.full(len(q), np.inf)
    if len(p) == 0 or len(q) == 0:
        return out
    centre = p.mean(axis=0)  # small coordinates: less cancellation in |q|^2 + |p|^2 - 2 q.p
    p, q = p - centre, q - centre
    if cap is None:
        p_sq = np.einsum("ij,ij->i", p, p)
        step = max(1, (1 << 23) // len(p))
        for lo in range(0, len(q), step):
            block = q[lo:lo + step]
            d2 = (p_sq[None, :] - 2.0 * (block @ p.T)).min(axis=1) \
                + np.einsum("ij,ij->i", block, block)
            out[lo:lo + step] = np.sqrt(np.maximum(d2, 0.0))
        return out
    low = np.minimum(p.min(axis=0), q.min(axis=0)) - cap
    dims = np.floor((np.maximum(p.max(axis=0), q.max(axis=0)) + cap - low) / cap
                    ).astype(np.int64) + 1
    pc = np.floor((p - low) / cap).astype(np.int64)
    ids = (pc[:, 0] * dims[1] + pc[:, 1]) * dims[2] + pc[:, 2]
    order = np.argsort(ids, kind="stable")
    sorted_ids = ids[order]
    qc = np.floor((q - low) / cap).astype(np.int64)
    best = np.full(len(q), np.inf)
    offsets = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)])
    for off in offsets:
        cell = qc + off
        nid = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
        first = np.searchsorted(sorted_ids, nid, "left")
        counts = np.searchsorted(sorted_ids, nid, "right") - first
        todo = np.flatnonzero(counts)
        # Query blocks of at most ~2M candidate pairs.
        bounds = np.searchsorted(np.cumsum(counts[todo]), np.arange(1, 1 << 40, 1 << 21))
        lo = 0
        for hi in [*bounds[bounds < len(todo)].tolist(), len(todo)]:
            part = todo[lo:max(hi, lo + 1)]
            lo = max(hi, lo + 1)
            if len(part) == 0:
                continue
            n = counts[part]
            starts = np.cumsum(n) - n
            within = np.arange(int(n.sum())) - np.repeat(starts, n)
            pi = order[np.repeat(first[part], n) + within]
            qi = np.repeat(part, n)
            d2 = np.einsum("ij,ij->i", q[qi] - p[pi], q[qi] - p[pi])
            best[part] = np.minimum(best[part], np.minimum.reduceat(d2, starts))
            if lo >= len(todo):
                break
    dist = np.sqrt(best)
    return np.where(dist <= cap, dist, np.inf)


def _subset(indices: NDArray[np.int64], limit: int = MAX_QUERIES) -> NDArray[np.int64]:
    if len(indices) <= limit:
        return indices
    return indices[np.linspace(0, len(indices) - 1, limit).round().astype(np.int64)]


class MirrorDistances:
    """Per bind-pose vertex: distance of its mirror image (across ``plane``) to the mesh
    surface, computed on demand and kept."""

    def __init__(self, rig: Rig, plane: Plane, surface: NDArray[np.float64] | None = None
                 ) -> None:
        self.points = rig.bind_points().astype(np.float64)
        self.height = height_of(rig)
        self.plane = plane
        self.surface = surface if surface is not None else \
            surface_samples(rig, SURFACE_SPACING * max(self.height, 1e-300))
        self.known = np.full(len(self.points), np.nan)

    def of(self, vertices: NDArray[np.integer]) -> NDArray[np.float64]:
        """(k,) distances of the given vertices' mirror images, rig units."""
        idx = np.asarray(vertices, dtype=np.int64)
        todo = np.unique(idx[np.isnan(self.known[idx])])
        if len(todo):
            self.known[todo] = nearest_distances(self.plane.mirror(self.points[todo]),
                                                 self.surface, ASYMMETRY_CAP * self.height)
        return np.asarray(self.known[idx])

    def p95(self, vertices: NDArray[np.integer] | None = None) -> float:
        """p95 of the mirrored distances, share of the height (``nan`` without vertices).

        All vertices (default) are measured on an evenly spaced subset of at most
        :data:`MAX_QUERIES`; a set of vertices on its vertices in that subset, or on an
        evenly spaced subset of its own when fewer than :data:`MIN_PAIR_QUERIES` are.
        """
        everyone = _subset(np.arange(len(self.points), dtype=np.int64))
        if vertices is None:
            chosen = everyone
        else:
            mine = np.unique(np.asarray(vertices, dtype=np.int64))
            chosen = np.intersect1d(mine, everyone)
            if len(chosen) < MIN_PAIR_QUERIES:
                chosen = _subset(mine, MAX_QUERIES // 4)
        if len(chosen) == 0 or self.height <= 0:
            return math.nan
        # "higher": an order statistic, so distances past the cap (inf) give inf, not nan.
        return float(np.percentile(self.of(chosen), 95, method="higher")) / self.height


def mesh_asymmetry(rig: Rig, plane: Plane, vertices: NDArray[np.integer] | None = None,
                   surface: NDArray[np.float64] | None = None) -> float:
    """p95 distance of mirrored bind-pose vertices to the mesh surface, share of the height
    (:class:`MirrorDistances`; ``vertices``: indices into the concatenated bind points,
    default all; ``surface``: :func:`surface_samples`, when already made). 0 for a
    mirror-symmetric mesh, ``nan`` without vertices."""
    return MirrorDistances(rig, plane, surface).p95(vertices)


def end_part_indices(rig: Rig, fits: list[CapsuleFit]) -> list[int]:
    """Indices of the fits that are end parts (see the module docstring)."""
    parents = np.asarray(rig.skeleton.parents)
    heads = {f.head for f in fits}

    def descendants(j: int) -> set[int]:
        out, stack = set(), [j]
        while stack:
            k = stack.pop()
            kids = np.flatnonzero(parents == k).tolist()
            out.update(kids)
            stack.extend(kids)
        return out

    ends = []
    for i, f in enumerate(fits):
        if (f.head == f.tail or f.spec.tail_point is not None
                or not (heads & ({f.tail} | descendants(f.tail)))):
            ends.append(i)
    return ends


@dataclass
class EndReach:
    part: str
    uncovered: float
    """Member vertices beyond the capsule's tip, share of the members' own extent along the
    tip direction (0 when covered)."""
    overreach: float
    """Capsule beyond its member vertices along the tip direction, share of that extent."""
    uncovered_of_height: float = 0.0
    """The same lengths as shares of the character's height."""
    overreach_of_height: float = 0.0
    extent_of_height: float = 0.0
    """The members' extent along the tip direction, share of the character's height."""


def end_reach(rig: Rig, fit: CapsuleFit, height: float) -> EndReach | None:
    """How an end part's capsule ends against its own member vertices (``None``: no members,
    or members without extent along the tip direction).

    The tip direction ``u`` is head -> tail of the capsule (its end nearer the head joint to
    the other); for a sphere, from its centre to the member vertices' centroid (the parent
    bone's direction when they coincide). Uncovered = ``max(v . u) - (max(c . u) + r)`` over
    member vertices ``v`` and cap centres ``c``, clipped at 0; overreach the other way; both
    divided by the members' extent ``max(v . u) - min(v . u)`` (the "height of its own
    vertices"), and by the character's height.
    """
    from worker.core.geometry import capsule_endpoints

    if fit.member_vertices is None or len(fit.member_vertices) == 0 or height <= 0:
        return None
    pts = rig.bind_points().astype(np.float64)[np.unique(fit.member_vertices)]
    start, end = (a[0] for a in capsule_endpoints(fit.bind_transform[None],
                                                   np.array([fit.spine_length])))
    head = rig.skeleton.bind_positions()[fit.head]
    if np.linalg.norm(start - head) > np.linalg.norm(end - head):
        start, end = end, start
    axis = end - start
    if np.linalg.norm(axis) <= 1e-9 * height:
        axis = pts.mean(axis=0) - start
        if np.linalg.norm(axis) <= 1e-6 * height:
            parent = int(rig.skeleton.parents[fit.head])
            axis = head - rig.skeleton.bind_positions()[parent] if parent >= 0 else up_vector(rig)
    norm = float(np.linalg.norm(axis))
    if norm <= 0:
        return None
    u = axis / norm
    along = pts @ u
    extent = float(along.max() - along.min())
    if extent <= 1e-9 * height:
        return None
    capsule_tip = max(float(start @ u), float(end @ u)) + fit.radius
    vertex_tip = float(along.max())
    uncovered, over = max(vertex_tip - capsule_tip, 0.0), max(capsule_tip - vertex_tip, 0.0)
    return EndReach(fit.part, uncovered / extent, over / extent, uncovered / height,
                    over / height, extent / height)


def below_ground(rig: Rig, fits: list[CapsuleFit], height: float) -> float:
    """How far the lowest capsule point lies below the mesh's lowest point, share of the
    height (0 when none does)."""
    from worker.core.geometry import capsule_endpoints

    if not fits or height <= 0:
        return 0.0
    up = up_vector(rig)
    start, end = capsule_endpoints(np.stack([f.bind_transform for f in fits]),
                                   np.array([f.spine_length for f in fits]))
    radii = np.array([f.radius for f in fits])
    lowest = float((np.minimum(start @ up, end @ up) - radii).min())
    floor = float((rig.bind_points() @ up).min())
    return max(floor - lowest, 0.0) / height


def refined_outside(rig: Rig, fits: list[CapsuleFit], which: list[int]) -> dict[int, float]:
    """Share of each listed capsule's volume outside the mesh solid, on a grid fine enough
    for it (pitch a sixth of the smallest listed radius, at least 1/600 of the mesh's extent)."""
    from worker.core.geometry import capsule_endpoints
    from worker.core.qa.volume import voxelize
    from worker.core.rig import triangles

    if not which or not rig.meshes:
        return {}
    corners = [m.bind_points()[triangles(m)] for m in rig.meshes]
    tris = np.concatenate([c for c in corners if len(c)]) if any(len(c) for c in corners) \
        else np.zeros((0, 3, 3))
    if len(tris) == 0:
        return {}
    start, end = capsule_endpoints(np.stack([f.bind_transform for f in fits]),
                                      np.array([f.spine_length for f in fits]))
    extent = float(np.ptp(tris.reshape(-1, 3), axis=0).max())
    pitch = max(min(fits[i].radius for i in which) / 6.0, extent / 600.0)
    grid = voxelize(tris, pitch)
    out: dict[int, float] = {}
    for i in which:
        box, cells = grid.capsule_cells(start[i], end[i], float(fits[i].radius))
        count = int(np.count_nonzero(cells))
        if count >= 27:
            out[i] = float(np.count_nonzero(cells & ~grid.solid[box])) / count
    return out


@dataclass
class Enclosure:
    """Whether the bind-pose mesh encloses a volume: without one, a capsule's share outside
    the mesh and the capsule-union / mesh volume are undefined (an open single-sided sheet
    has no inside).

    The mesh encloses a volume when one of its meshes is closed
    (:func:`worker.core.qa.volume.closed_volume`) or when at least :data:`ENCLOSED_MIN` of its voxel
    solid (:func:`worker.core.qa.volume.voxelize` at QA's resolution, the mesh's largest extent over
    ``VOXELS_ALONG_HEIGHT``) lies more than a voxel beyond its surface voxels.
    """

    meshes: int = 0
    closed_meshes: int = 0
    edges: int = 0
    """Distinct edges of all meshes' triangles, coincident positions welded."""
    boundary_edges: int = 0
    """Of them, the edges of a single triangle (an open rim)."""
    surface_voxels: int = 0
    solid_voxels: int = 0
    """Surface voxels and the voxels QA's solid adds to them."""
    interior_voxels: int = 0
    """Solid voxels with no surface voxel among their 26 neighbours."""
    thickness: float = 0.0
    """The mesh's extent across its best-fitting plane (least principal axis of its points),
    share of its largest extent."""

    @property
    def encloses(self) -> bool:
        return self.closed_meshes > 0 or (
            self.solid_voxels > 0 and self.interior_voxels >= ENCLOSED_MIN * self.solid_voxels)

    def reason(self) -> str:
        """Why the volume targets are not applicable ("" when they are)."""
        if self.encloses:
            return ""
        return (f"the mesh encloses no volume: open ({self.boundary_edges} of {self.edges} edges "
                f"on a rim), {self.thickness:.1e} of its extent thick, its voxel solid only its "
                f"{self.surface_voxels} surface voxels ({self.interior_voxels} more than a voxel "
                "beyond them)")


def _dilated(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """``mask`` grown by one voxel into its 26 neighbours (one axis at a time)."""
    out = mask.copy()
    for axis in range(3):
        grown = out.copy()
        ahead = [slice(None)] * 3
        behind = [slice(None)] * 3
        ahead[axis], behind[axis] = slice(1, None), slice(None, -1)
        grown[tuple(ahead)] |= out[tuple(behind)]
        grown[tuple(behind)] |= out[tuple(ahead)]
        out = grown
    return out


def enclosure(rig: Rig) -> Enclosure:
    """:class:`Enclosure` of the rig's bind-pose meshes."""
    from worker.core.qa.volume import VOXELS_ALONG_HEIGHT, closed_volume, voxelize
    from worker.core.rig import triangles

    out = Enclosure(meshes=len(rig.meshes))
    corners, welded_edges = [], []
    for m in rig.meshes:
        pts, tris = m.bind_points().astype(np.float64), triangles(m)
        if not len(tris):
            continue
        out.closed_meshes += closed_volume(pts, tris) is not None
        corners.append(pts[tris])
    if not corners:
        return out
    tri = np.concatenate(corners)
    flat = tri.reshape(-1, 3)
    extent = float(np.ptp(flat, axis=0).max())
    if extent <= 0:
        return out
    # Weld coincident positions (exporters split vertices along seams), as closed_volume does.
    _, ids = np.unique(np.round(flat / (extent * 1e-9)).astype(np.int64), axis=0,
                       return_inverse=True)
    ids = ids.reshape(-1, 3)
    for a, b in ((0, 1), (1, 2), (2, 0)):
        welded_edges.append(np.sort(ids[:, [a, b]], axis=1))
    edges = np.concatenate(welded_edges)
    edges = edges[edges[:, 0] != edges[:, 1]]
    _, uses = np.unique(edges, axis=0, return_counts=True)
    out.edges, out.boundary_edges = len(uses), int(np.count_nonzero(uses == 1))
    grid = voxelize(tri, extent / VOXELS_ALONG_HEIGHT)
    out.surface_voxels = int(np.count_nonzero(grid.surface))
    out.solid_voxels = int(np.count_nonzero(grid.solid))
    # Beyond the voxels next to the surface: a sheet lying on a voxel boundary has its
    # samples in two layers (rounding), and the solid fills the gaps between them.
    out.interior_voxels = int(np.count_nonzero(grid.solid & ~_dilated(grid.surface)))
    centred = flat - flat.mean(axis=0)
    thin = np.linalg.svd(centred, full_matrices=False)[2][-1]
    out.thickness = float(np.ptp(centred @ thin)) / extent
    return out


# --------------------------------------------------------------------------------------------
# Per character
# --------------------------------------------------------------------------------------------


@dataclass
class PairRow:
    left: str
    right: str
    radius_asymmetry: float
    """max / min - 1 of the two radii."""
    mesh_asymmetry: float
    """The two parts' member vertices mirrored (:meth:`MirrorDistances.p95`)."""
    member_asymmetry: float = 0.0
    """max / min - 1 of the two parts' member vertex counts (inf when one has none)."""


@dataclass
class RigQuality:
    rig: str
    skipped: str = ""
    profile: str = ""
    colliders: int = 0
    outside: dict[str, float | None] = field(default_factory=dict)
    """Part -> share of its capsule outside the mesh (None: not measurable)."""
    outside_refined: list[str] = field(default_factory=list)
    """Parts measured on the finer grid."""
    volume_ratio: float | None = None
    mesh_volume_method: str = ""
    plane: str = ""
    mesh_asymmetry: float | None = None
    pairs: list[PairRow] = field(default_factory=list)
    radius_fraction: float | None = None
    largest_part: str = ""
    ends: list[EndReach] = field(default_factory=list)
    below_ground: float = 0.0
    seed: dict[str, Any] | None = None
    height_m: float = 0.0
    no_volume: str = ""
    """Why the outside and volume targets are not applicable (:meth:`Enclosure.reason`), or ""."""

    # -- figures the table prints --------------------------------------------------------
    @property
    def measured(self) -> list[float]:
        return [v for v in self.outside.values() if v is not None]

    @property
    def within(self) -> int:
        return sum(1 for v in self.measured if v <= OUTSIDE_MAX)

    @property
    def within_share(self) -> float | None:
        return self.within / len(self.measured) if self.measured else None

    @property
    def worst_pair(self) -> PairRow | None:
        return max(self.pairs, key=lambda p: p.radius_asymmetry, default=None)

    @property
    def symmetric_mesh(self) -> bool | None:
        if self.mesh_asymmetry is None or math.isnan(self.mesh_asymmetry):
            return None
        return self.mesh_asymmetry <= SYMMETRIC_MESH_P95

    @property
    def worst_uncovered(self) -> EndReach | None:
        return max(self.ends, key=lambda e: e.uncovered_of_height, default=None)

    @property
    def worst_overreach(self) -> EndReach | None:
        return max(self.ends, key=lambda e: e.overreach_of_height, default=None)

    def verdicts(self) -> dict[str, bool | None]:
        """Target -> pass (True), fail (False), not applicable (None)."""
        share = self.within_share
        pair = self.worst_pair
        sym: bool | None = None
        if pair is not None and self.symmetric_mesh:
            sym = pair.radius_asymmetry <= ASYMMETRY_MAX
        unc, over = self.worst_uncovered, self.worst_overreach
        return {
            "outside": None if share is None or self.no_volume else share >= OUTSIDE_PASS_SHARE,
            "volume": None if self.volume_ratio is None or self.no_volume else
            VOLUME_RANGE[0] <= self.volume_ratio <= VOLUME_RANGE[1],
            "symmetry": sym,
            "radius": None if self.radius_fraction is None else
            self.radius_fraction <= RADIUS_FRACTION_MAX,
            "end uncovered": None if unc is None else unc.uncovered_of_height <= END_MAX,
            "end overreach": None if over is None else over.overreach_of_height <= END_MAX,
            "seed": None if not self.seed or self.seed.get("ok") is None
            else bool(self.seed["ok"]),
        }

    def as_json(self) -> dict[str, Any]:
        """The row as strict JSON values (``nan`` -> null, infinities -> "inf" / "-inf")."""
        row = asdict(self)
        row.update(within=self.within, measured=len(self.measured),
                   within_share=self.within_share, symmetric_mesh=self.symmetric_mesh,
                   verdicts=self.verdicts())
        return _finite(row)


def _finite(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def measure_fit(name: str, rig: Rig, fits: list[CapsuleFit], qa_result: QAResult | None,
                profile: str = "") -> RigQuality:
    """Every figure of one fitted character (``qa_result``: the fit's QA, with volumes)."""
    row = RigQuality(name, profile=profile, colliders=len(fits))
    height = height_of(rig)
    row.height_m = height * rig.meters_per_unit
    if qa_result is not None:
        row.outside = {p.part: p.outside_mesh for p in qa_result.parts}
        if qa_result.volume is not None:
            row.volume_ratio = float(qa_result.volume.ratio)
            row.mesh_volume_method = qa_result.volume.mesh.method
    from worker.core.qa.sides import mirror_name

    missing = {i for i, f in enumerate(fits) if row.outside.get(f.part) is None}
    # A mirrored pair is measured on one grid: a capsule QA just measured is re-measured on
    # the finer grid when its twin was not.
    index = {f.part: i for i, f in enumerate(fits)}
    twins = {index[t] for i in missing if (t := mirror_name(fits[i].part)) in index}
    for i, share in refined_outside(rig, fits, sorted(missing | twins)).items():
        row.outside[fits[i].part] = share
        row.outside_refined.append(fits[i].part)
    surface = surface_samples(rig, SURFACE_SPACING * height) if height > 0 else None
    plane = sagittal_plane(rig, surface)
    by_part = {f.part: f for f in fits}
    if plane is not None and height > 0:
        row.plane = plane.source
        mirrored = MirrorDistances(rig, plane, surface)
        row.mesh_asymmetry = mirrored.p95()
        for sym in (qa_result.symmetry if qa_result is not None else []):
            ratio = sym.radius_ratio
            asym = max(ratio, 1 / ratio) - 1 if ratio > 0 and math.isfinite(ratio) else math.inf
            members: list[NDArray[np.int64]] = []
            for p in (sym.left, sym.right):
                kept = by_part[p].member_vertices if p in by_part else None
                if kept is not None and len(kept):
                    members.append(kept)
            local = mirrored.p95(np.concatenate(members)) if members else math.nan
            counts = [by_part[p].vertex_count if p in by_part else 0
                      for p in (sym.left, sym.right)]
            count_asym = (max(counts) / min(counts) - 1 if min(counts) > 0 else math.inf)
            row.pairs.append(PairRow(sym.left, sym.right, asym, local, count_asym))
    size = None
    if qa_result is not None and qa_result.plausibility is not None:
        size = qa_result.plausibility.size
    if size and fits:
        biggest = max(fits, key=lambda f: f.radius)
        row.radius_fraction = biggest.radius * rig.meters_per_unit / size
        row.largest_part = biggest.part
    for i in end_part_indices(rig, fits):
        reach = end_reach(rig, fits[i], height)
        if reach is not None:
            row.ends.append(reach)
    row.below_ground = below_ground(rig, fits, height)
    row.no_volume = enclosure(rig).reason()
    return row


def seed_compatibility() -> dict[str, Any] | None:
    """The seed-compatibility check (``bench/bench_membership.py``'s: the seed's sheet layout
    on mixamo_ybot with ``--membership seed`` against the literal port of the seed's loop,
    ``bench/seed_port.py``), when the measured worker has it: ``{"ok", "radius", "length",
    "detail"}`` (worst relative deviations; ok when both are within 3 %), else ``None``."""
    import re

    sys.path.insert(0, str(BENCH))
    try:
        import bench_membership
    except ImportError:
        return None
    check = getattr(bench_membership, "seed_compatibility", None)
    if check is None:
        return None
    try:
        text = str(check())
    except (TypeError, AttributeError) as err:  # a worker without the seed membership option
        return {"ok": None, "radius": None, "length": None,
                "detail": f"not available in this worker ({type(err).__name__}: {err})"}
    if not text:
        return None
    found = {k: re.search(rf"worst {k} deviation ([0-9.e+-]+)", text)
             for k in ("radius", "length")}
    values = {k: float(m.group(1)) if m else None for k, m in found.items()}
    ok = all(v is not None and v <= 0.03 for v in values.values())
    return {"ok": ok, **values, "detail": text.strip()}


def measure_rig(path: Path) -> RigQuality:
    """Fit one rig file as ``capfit fit`` does (default profile and options) and measure it."""
    from worker.issues import CapfitError
    from worker.pipeline.fit import FitRequest, fit_asset

    with tempfile.TemporaryDirectory() as tmp:
        try:
            result = fit_asset(FitRequest(input_path=path, output_dir=Path(tmp) / "asset",
                                          previews=False))
        except CapfitError as err:
            return RigQuality(path.name, skipped=f"capfit fit fails: {err.code}: {err}")
    if not result.rig.meshes or not len(result.rig.bind_points()):
        return RigQuality(path.name, skipped="no skinned mesh")
    if not result.fits:
        return RigQuality(path.name, skipped="no collider fitted")
    try:
        return measure_fit(path.name, result.rig, result.fits, result.qa,
                           result.report.profile.name if result.report.profile else "")
    except Exception as err:  # noqa: BLE001 - one rig's failure must not cost the other rigs' figures
        traceback.print_exc()
        return RigQuality(path.name, skipped=f"measurement failed: {type(err).__name__}: {err}")


# --------------------------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------------------------


def _pct(x: float | None, digits: int = 0, cap: float | None = None) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    if math.isinf(x):
        return f"> {100 * cap:g} %" if cap is not None else "inf"
    if x > 9.99:  # a share of a near-zero extent (a flat test grid's end part)
        return "> 999 %"
    return f"{100 * x:.{digits}f} %"


def _mark(ok: bool | None) -> str:
    return {True: "PASS", False: "**FAIL**", None: "n/a"}[ok]


def summary_table(rows: list[RigQuality]) -> str:
    from _report import table

    headers = ["rig", "profile", "capsules", "<= 35 % outside", "union / mesh vol",
               "worst L/R radius asym. (pair)", "mesh asym. p95", "max r / size",
               "end uncovered (part)", "end overreach (part)", "below ground"]
    lines = []
    for r in rows:
        if r.skipped:
            continue
        v = r.verdicts()
        pair, unc, over = r.worst_pair, r.worst_uncovered, r.worst_overreach
        refined = f", {len(r.outside_refined)} fine grid" if r.outside_refined else ""
        lines.append([
            r.rig, r.profile, str(r.colliders),
            f"{r.within}/{len(r.measured)} = {_pct(r.within_share)}{refined} {_mark(v['outside'])}"
            + (" (no enclosed volume)" if r.no_volume else ""),
            ("-" if r.volume_ratio is None else f"{r.volume_ratio:.2f}") + f" {_mark(v['volume'])}"
            + (" (no enclosed volume)" if r.no_volume else ""),
            ("-" if pair is None else f"{_pct(pair.radius_asymmetry, 1)} ({pair.left})")
            + f" {_mark(v['symmetry'])}",
            _pct(r.mesh_asymmetry, 2, ASYMMETRY_CAP)
            + ("" if r.plane in ("joints", "") else f" ({r.plane})"),
            ("-" if r.radius_fraction is None else f"{r.radius_fraction:.2f} ({r.largest_part})")
            + f" {_mark(v['radius'])}",
            ("-" if unc is None else f"{_pct(unc.uncovered_of_height, 1)} ({unc.part}; "
             f"{_pct(unc.uncovered, 1)} of its extent)") + f" {_mark(v['end uncovered'])}",
            ("-" if over is None else f"{_pct(over.overreach_of_height, 1)} ({over.part}; "
             f"{_pct(over.overreach, 1)} of its extent)") + f" {_mark(v['end overreach'])}",
            _pct(r.below_ground, 1),
        ])
    return table(headers, lines)


def overall(rows: list[RigQuality]) -> str:
    """Whole-set figures: capsules within the outside limit, rigs passing each target."""
    done = [r for r in rows if not r.skipped]
    volumes = [r for r in done if not r.no_volume]
    shares = [s for r in volumes for s in r.measured]
    within = sum(1 for s in shares if s <= OUTSIDE_MAX)
    empty = [r.rig for r in done if r.no_volume]
    lines = [f"- capsules with <= 35 % of their volume outside the mesh: {within} of "
             f"{len(shares)} ({_pct(within / len(shares) if shares else None)}) over "
             f"{len(volumes)} rigs"
             + (f" (not counted: {', '.join(empty)}, whose mesh encloses no volume)"
                if empty else "")]
    for target in ("outside", "volume", "symmetry", "radius", "end uncovered", "end overreach",
                   "seed"):
        verdicts = [r.verdicts()[target] for r in done]
        judged = [v for v in verdicts if v is not None]
        failing = [r.rig for r, v in zip(done, verdicts, strict=True) if v is False]
        notes = [f"fail: {', '.join(failing)}"] if failing else []
        if target in ("outside", "volume") and empty:
            notes.append(f"n/a: {', '.join(empty)}, the mesh encloses no volume")
        lines.append(f"- {target}: {sum(judged)} of {len(judged)} rigs pass"
                     + (f" ({'; '.join(notes)})" if notes else ""))
    return "\n".join(lines)


def details(rows: list[RigQuality]) -> str:
    """Per rig: every capsule's outside share, every pair, every end part."""
    out = []
    for r in rows:
        if r.skipped:
            continue
        caps = ", ".join(f"{p} {_pct(s)}" + ("*" if p in r.outside_refined else "")
                         for p, s in sorted(r.outside.items(), key=lambda kv: -(kv[1] or 0)))
        pairs = ", ".join(f"{p.left}/{p.right} {_pct(p.radius_asymmetry, 1)} "
                          f"(mesh {_pct(p.mesh_asymmetry, 2, ASYMMETRY_CAP)}, members "
                          f"{_pct(p.member_asymmetry, 1)})" for p in r.pairs) or "-"
        ends = ", ".join(f"{e.part} {_pct(e.uncovered, 1)} / {_pct(e.overreach, 1)} "
                         f"({_pct(e.uncovered_of_height, 1)} / {_pct(e.overreach_of_height, 1)}"
                         " of the height)" for e in r.ends) or "-"
        out.append(f"- **{r.rig}** (height {r.height_m:.2f} m, mesh volume "
                   f"{r.mesh_volume_method or '-'}"
                   + (f"; outside and volume n/a, {r.no_volume}" if r.no_volume else "")
                   + f"): outside mesh: {caps}. "
                   f"Pairs (radius asym.; the mesh's, the member counts'): {pairs}. "
                   f"End parts (uncovered / overreach, of their own extent): {ends}.")
    return "\n".join(out)


def report(rows: list[RigQuality], seed: dict[str, Any] | None, tree: str) -> str:
    from _report import machine

    skipped = [r for r in rows if r.skipped]
    seed_line = ("- seed compatibility: not checked (no check in bench/bench_membership.py "
                 "or mixamo_ybot.fbx absent)" if seed is None else
                 f"- seed compatibility: {_mark(seed.get('ok'))}: {seed.get('detail', '')}")
    return (
        f"## Fit quality\n\n`bench/bench_fit_quality.py` on {machine()}, {tree}: every shared "
        "rig capfit reads, fitted as `capfit fit` does (default profile choice and options), "
        "measured at bind pose (definitions in the script's docstring). Targets: >= 90 % of "
        "the capsules with <= 35 % of their volume outside the mesh; capsule union / mesh "
        "volume 0.8-1.6 (both n/a where the mesh encloses no volume: no closed mesh and "
        f"less than {ENCLOSED_MIN:.0%} of its voxel solid beyond its surface voxels, an open "
        "single-sided sheet without an inside); worst L/R radius asymmetry <= 2 % where the mesh is "
        f"mirror-symmetric (mirrored vertices' p95 distance to the surface <= "
        f"{SYMMETRIC_MESH_P95:.0%} of the height; n/a otherwise); largest radius <= 0.25 of "
        "the body's largest extent; end parts neither leave their own vertices uncovered "
        "beyond the tip nor reach beyond them by more than 3 % of the character's height "
        "(the issue's unit, with its tip at the p95-p99 extent; in brackets the same length "
        "as a share of the part's own vertices' extent along it, a stricter reading that a "
        "round crown fails at the p99 tip). Other percentages of a length are of the "
        "character's height (up-axis extent).\n\n"
        + summary_table(rows) + "\n\n**Overall**\n\n" + overall(rows) + "\n" + seed_line + "\n"
        + ("".join(f"- skipped {r.rig}: {r.skipped}\n" for r in skipped))
        + "\n<details><summary>Per capsule</summary>\n\n" + details(rows)
        + "\n\n(* measured on a finer grid than QA's)\n\n</details>\n")


BASELINE_JSON = ROOT / "docs" / "fit_quality_baseline.json"
"""Figures of the fits before the fit-quality work (``--commit 60f3799 --save-json``)."""
README = ROOT / "README.md"
TARGETS = {
    "outside": ">= 90 % of capsules <= 35 % outside the mesh",
    "volume": "capsule union / mesh volume 0.8-1.6",
    "symmetry": "worst L/R radius asymmetry <= 2 % (mirror-symmetric meshes)",
    "radius": "largest radius <= 0.25 of the body's extent",
    "end uncovered": "end parts leave <= 3 % of the height of their vertices uncovered",
    "end overreach": "end parts reach <= 3 % of the height past their vertices",
}


def _verdict(row: dict[str, Any], target: str) -> bool | None:
    """A saved row's verdict; end parts judged again from their figures, so rows saved with
    an earlier definition (shares of the part's own extent) are judged as today's."""
    if target in ("outside", "volume") and row.get("no_volume"):
        return None
    if target in ("end uncovered", "end overreach") and "ends" in row:
        key = "uncovered_of_height" if target == "end uncovered" else "overreach_of_height"
        values = [e[key] for e in row["ends"]]
        return None if not values else max(values) <= END_MAX
    verdict: bool | None = row["verdicts"][target]
    return verdict


def _passing(rows: list[dict[str, Any]], target: str) -> str:
    judged = [r for r in rows if not r["skipped"] and _verdict(r, target) is not None]
    return f"{sum(1 for r in judged if _verdict(r, target))} of {len(judged)}"


def readme_summary(before: list[dict[str, Any]], after: list[dict[str, Any]], tree: str) -> str:
    """The README's table: per target, the rigs passing before and after.

    Whether a mesh encloses a volume is a property of the file: a rig measured without one
    now is not applicable for the outside and volume targets before either (rows saved
    before :class:`Enclosure` was measured do not say)."""
    from _report import table

    empty = {r["rig"]: r["no_volume"] for r in after if r.get("no_volume")}
    before = [r | {"no_volume": empty[r["rig"]]} if r["rig"] in empty else r for r in before]

    def capsules(rows: list[dict[str, Any]]) -> str:
        done = [r for r in rows if not r["skipped"] and not r.get("no_volume")]
        within = sum(r["within"] for r in done)
        total = sum(r["measured"] for r in done)
        return f"{within} of {total} ({_pct(within / total if total else None)})"

    lines = [["capsules <= 35 % outside the mesh (all rigs whose mesh encloses a volume)",
              capsules(before), capsules(after)]]
    lines += [[f"rigs: {label}", _passing(before, key), _passing(after, key)]
              for key, label in TARGETS.items()]
    def seed_cell(rows: list[dict[str, Any]]) -> str:
        seed = next((r["seed"] for r in rows if r.get("seed")), None)
        if not seed or seed.get("ok") is None:
            return "n/a"

        def dev(x: float | None) -> str:
            return "-" if x is None else f"{x:.1e}" if x else "0"

        return (f"{'PASS' if seed['ok'] else 'FAIL'}: worst radius deviation "
                f"{dev(seed.get('radius'))}, length {dev(seed.get('length'))}")

    lines.append(["seed compatibility (Y Bot, `--membership seed` against the seed's loop, "
                  "<= 3 %)", seed_cell(before), seed_cell(after)])
    return (f"The fit-quality targets on the {sum(1 for r in after if not r['skipped'])} "
            f"shared rigs capfit reads (`python bench/bench_fit_quality.py --readme`; before: "
            f"commit {BEFORE_COMMIT}, [docs/fit_quality_baseline.md]"
            f"(docs/fit_quality_baseline.md), made by `python bench/bench_fit_quality.py "
            f"--commit {BEFORE_COMMIT} --markdown docs/fit_quality_baseline.md --save-json "
            f"docs/fit_quality_baseline.json`; after: {tree}; per rig and per capsule in "
            "[BENCHMARKS.md](BENCHMARKS.md#fit-quality)). The tiny test grids "
            "(quad_skin, tinyusdz, OpenUSD_lbs, the ufbx skin tests) count too"
            + (f"; for the outside and volume targets, rigs whose mesh encloses no volume (an "
               f"open single-sided sheet has no inside: {', '.join(sorted(empty))}) are not "
               "applicable" if empty else "") + ".\n\n"
            + table(["target", "before", "after"], lines) + "\n")


BEFORE_COMMIT = "60f3799"


def update_readme(body: str, name: str = "fit_quality_summary") -> None:
    """Replace the ``<!-- name:begin -->`` ... ``<!-- name:end -->`` block of README.md
    (which must exist: the README decides where it goes)."""
    import re

    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    text = README.read_text()
    pattern = re.compile(re.escape(begin) + ".*?" + re.escape(end), re.S)
    if not pattern.search(text):
        raise SystemExit(f"README.md has no {begin} ... {end} block")
    README.write_text(pattern.sub(lambda _: f"{begin}\n{body.rstrip()}\n{end}", text))


# --------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------


def shared_rigs() -> list[Path]:
    from _report import SHARED_RIGS

    if not SHARED_RIGS.is_dir():
        return []
    suffixes = {".fbx", ".glb", ".gltf", ".usd", ".usda", ".usdc", ".usdz"}
    return sorted(p for p in SHARED_RIGS.iterdir() if p.suffix.lower() in suffixes)


def _run_at_commit(commit: str, argv: list[str]) -> int:
    """Re-run this script with the worker of ``commit`` (a temporary git worktree first on
    PYTHONPATH); the measurements stay this file's."""
    tmp = Path(tempfile.mkdtemp(prefix="capfit-fitq-"))
    tree = tmp / "tree"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(tree),
                    commit], check=True)
    try:
        env = dict(os.environ, PYTHONPATH=str(tree), CAPFIT_BENCH_TREE=f"commit {commit}")
        rest = [a for a in argv if a]
        return subprocess.call([sys.executable, str(Path(__file__).resolve()), *rest], env=env,
                               cwd=str(ROOT))
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)],
                       check=False)
        subprocess.run(["rm", "-rf", str(tmp)], check=False)


def _work_tree_state() -> str:
    """``<short HEAD>``, with `` + uncommitted changes`` when worker/ or profiles/ differ."""
    def git(*args: str) -> str:
        done = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True)
        return done.stdout.strip() if done.returncode == 0 else ""

    head = git("rev-parse", "--short", "HEAD") or "unknown commit"
    dirty = git("status", "--porcelain", "--", "worker", "profiles")
    return head + (" + uncommitted changes" if dirty else "")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    parser.add_argument("--rigs", nargs="+", help="rig file names in ../shared/rigs (default: all)")
    parser.add_argument("--json", action="store_true", help="print one JSON row per rig")
    parser.add_argument("--no-write", action="store_true",
                        help="do not write the BENCHMARKS.md section")
    parser.add_argument("--markdown", type=Path,
                        help="also write the report to this file (e.g. a baseline)")
    parser.add_argument("--save-json", type=Path,
                        help="also write the rows as a JSON list to this file (the baseline's "
                        "figures for --readme)")
    parser.add_argument("--readme", action="store_true",
                        help="update README.md's fit-quality summary (this run against the "
                        f"baseline {BASELINE_JSON.relative_to(ROOT)})")
    parser.add_argument("--commit", help="measure the worker of this commit (a temporary "
                        "git worktree) instead of the work tree's; implies --no-write")
    args = parser.parse_args(argv)
    if args.readme and (args.rigs or args.commit):
        parser.error("--readme compares all rigs of the work tree with the baseline: "
                     "without --rigs and --commit")
    raw = list(sys.argv[1:] if argv is None else argv)
    if args.commit:
        i = raw.index("--commit")
        rest = raw[:i] + raw[i + 2:]
        for flag in ("--markdown", "--save-json"):  # files relative to where it was asked
            if flag in rest and rest.index(flag) + 1 < len(rest):
                k = rest.index(flag) + 1
                rest[k] = str(Path(rest[k]).resolve())
        return _run_at_commit(args.commit, [*rest, "--no-write"])
    sys.path.insert(0, str(BENCH))
    if "PYTHONPATH" not in os.environ:
        sys.path.insert(0, str(ROOT))
    np.seterr(all="ignore")
    import worker

    tree = os.environ.get("CAPFIT_BENCH_TREE") or f"the work tree at {_work_tree_state()}"
    print(f"worker from {Path(worker.__file__).parent.parent.name}/ ({tree})", file=sys.stderr)
    paths = shared_rigs()
    if args.rigs:
        wanted = set(args.rigs)
        paths = [p for p in paths if p.name in wanted]
        unknown = wanted - {p.name for p in paths}
        if unknown:
            parser.error(f"not in ../shared/rigs: {', '.join(sorted(unknown))}")
    if not paths:
        print("no shared rigs found (../shared/rigs)", file=sys.stderr)
        return 1
    rows = []
    for path in paths:
        print(f"  {path.name} ...", file=sys.stderr, flush=True)
        rows.append(measure_rig(path))
    seed = seed_compatibility() if any(r.rig == "mixamo_ybot.fbx" for r in rows) else None
    for r in rows:
        r.seed = seed if r.rig == "mixamo_ybot.fbx" else None
    if args.json:
        for r in rows:
            print(json.dumps(r.as_json(), allow_nan=False))
        return 0
    text = report(rows, seed, tree)
    print(text)
    if args.markdown:
        args.markdown.write_text(text)
    if args.save_json:
        args.save_json.write_text(json.dumps([r.as_json() for r in rows], indent=1,
                                             allow_nan=False) + "\n")
    if args.readme:
        update_readme(readme_summary(json.loads(BASELINE_JSON.read_text()),
                                     [r.as_json() for r in rows], tree))
    if not args.no_write and not args.rigs:
        from _report import update_section

        update_section("fit_quality", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
