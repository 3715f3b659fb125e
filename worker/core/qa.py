"""Fit-quality (QA) metrics of fitted capsules, and the thresholds that turn them into issues.

Pure numpy. The pipeline calls :func:`evaluate` after fitting; the report and the previews read its
:class:`QAResult`.

Definitions
-----------
**Outside distance** of a vertex: ``max(d - r, 0)`` with ``d`` its distance to the capsule's
segment and ``r`` the capsule radius; **relative** figures are divided by ``r``. p50 / p90 are
numpy's linear-interpolation percentiles; a vertex counts as **inside** when
``d <= r * (1 + FitOptions.inside_tolerance)``.

**Member vertices** are the fit's (:attr:`CapsuleFit.member_vertices`, filled when
``FitOptions.keep_members``), distinct. The bind-pose figures are the fitter's own
(``CapsuleFit.inside_fraction``, ``outside_p50/p90/max``), not recomputed. Note that with the
seed's ``any`` membership the tail bone's vertices are members: they lie beyond the segment's
end, so a well fitted limb has a p90 outside distance of several radii; the default
``outside_p90_rel_max`` allows for that.

**Surface-measured parts.** A fit with :attr:`CapsuleFit.surface` (a strip of a flat sheet
whose few vertices are its corners, outside every strip: :mod:`worker.core.shaping`) is
measured over those points on its faces instead of its members, at bind
(:func:`surface_outside`, not the fitter's figures) and on every sampled frame (its faces'
corners skinned in float64, each point the same barycentric combination of them,
:func:`_surface_rows`; such parts are not in ``qa.sampling``'s counts of parts and members).

**Animation.** Each clip as the USD writer stores it (:func:`~worker.core.precision.
stored_animations`), at most ``frames_per_clip`` evenly spaced samples (first and last
included) and at most ``max_frames`` over all clips (spread over the clips in proportion).
Member vertices are skinned with linear blend skinning -- the same result as
:func:`worker.core.skinning.skin_points`, computed for all sampled frames in one matrix
product (:func:`skin_points_batch`); capsules move rigidly with their head joint, as
:func:`worker.usd.colliders.collider_world_transforms` (and UsdSkel) move them. Frames are
reported as the clip's own frame numbers (``start_frame + sample index``).

**Sampling** (:class:`QASampling`, reported as ``qa.sampling``). A part's figures of a clip
are those of its worst sampled frame (largest p90, then max, then the smallest inside
share: a rigid limb's frames tie on the first two). Frames are ranked on at most
``vertices_per_part`` of its member vertices (an even stride through them, which follows the
mesh's own order of rings and patches) skinned on every sampled frame; the
:data:`CANDIDATE_FRAMES` worst are measured again over all its member vertices (float64
:class:`BlendMatrix` skinning of those poses, a part's candidates of every clip in one
product) and the worst of those is reported: every figure is
exact for a real frame, only the short list of frames comes from the sample
(``exact_vertex_frames`` bounds the second pass; beyond it an even share of the members is
used and ``qa.sampling.exact`` is false). Parts with no more members than the bound are
ranked on all of them; the second pass is float64 for every part (the ranking is float32).
When every part is ranked on all its members and that is at most
:data:`FLOAT64_VERTEX_FRAMES` vertex-frames (a normal-size rig such as mixamo_ybot), the
first pass is float64 itself and each part reports its worst frame straight from it
(ranked on every sampled frame, ties within 1e-9 radii; no second pass).
The cost per part is then bounded on the frame axis and linear in its members on a few
frames per clip. ``bench/bench_scale.py --sampling`` compares it with :meth:`QASampling.full`
on the shared rigs.

A member skinned to its capsule's head joint alone (weight 1) moves by the same affine map
as the capsule, so its distances are computed from that map (:func:`_rigid_distances`,
exact) instead of by skinning it, in the float64 passes; it still counts as skinned in
``qa.sampling``. A part's worst clip is its worst clip frame by the same ranking (p90, max,
smallest inside share; ties within 1e-9 radii go to the first clip). QA runs with OpenBLAS
on one thread (:func:`single_thread_blas`).

**Volume.** The mesh solid at bind pose is voxelized (96 cells along the longest side of the
box around meshes and capsules, at most :data:`MAX_VOXELS` cells, :func:`voxelize`; all meshes
together, holes tolerated; a mesh of more than :data:`CLUSTER_TRIANGLES` triangles is
vertex-clustered at a sixteenth of a voxel first, :func:`cluster_vertices`). Its volume is
exact instead (:func:`closed_volume`, after welding coincident vertices) for a single closed,
consistently wound mesh; otherwise a
``QA_VOLUME_ESTIMATED`` note says why the voxel figure is used. Against it: the union of the
capsules on the same grid (the plain sum of capsule volumes, overlaps counted twice, is
reported too), and per capsule the share of its volume outside the mesh solid.

**Plausibility** (:func:`plausibility`). The body is the bind-pose mesh; its extents are
along the rig axes, in metres (``meters_per_unit`` applied). *Size*: its largest extent.
*Spine*: on the tree of deforming joints (those with a skin weight; each hangs under its
nearest deforming ancestor), the *hips* are the first joint with three or more children
(legs and spine, tail for animals), the spine runs from the hips through the child with
the largest subtree down to the next joint with three or more children (the chest:
neck and arms) or a leaf; the other children of the hips are *limbs*, each ending at its
joint farthest from the hips. A skeleton without such a joint (a chain, a grid of roots)
has no spine and its orientation is not judged. The character *lies* when its spine tilts
``spine_tilt_min`` or more from the up axis and no limb runs down (a standing quadruped's
spine is horizontal too, but its legs point down), or when the spine points down.

**Blame.** An overlap issue names both colliders, but counts (for the per-collider severity
and the preview colour) against the larger one -- a capsule swallowing a non-adjacent
neighbour is usually the one that is too fat -- or both when their radii are within 5 %. An
asymmetric pair counts against the side that has other findings, or both.

Thresholds
----------
:class:`QAThresholds` holds the defaults; a profile overrides them with comment lines
``# qa.<name>: <value>`` (the whole profile) or ``# qa.<Part>.<name>: <value>`` (one part; only
the per-part names :data:`PART_THRESHOLDS`). Setting a limit to 0 (``_min`` limits) or to a
huge value (``_max`` limits) switches that check off.
"""

from __future__ import annotations

import ctypes
import math
import re
import sys
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, fields, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from worker.core import transforms as tf
from worker.core.fitting import CapsuleFit
from worker.core.influences import concatenate_influences
from worker.core.rig import Animation, Rig, triangles
from worker.issues import Issue, Severity, issue

SeverityName = Literal["ok", "warning", "error"]

# --------------------------------------------------------------------------------------------
# Thresholds
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class QAThresholds:
    """Limits that turn metrics into ``QA_`` issues (defaults; profiles override them)."""

    inside_fraction_min: float = 0.4
    """QA_LOW_COVERAGE below this share of member vertices inside (a median fit has 0.5)."""
    outside_p90_rel_max: float = 4.5
    """QA_OUTSIDE_FAR above this p90 outside distance, in radii (bind pose). High by default
    because ``any`` membership counts the tail bone's vertices (see the module docstring)."""
    miss_inside_fraction_max: float = 0.05
    """QA_CAPSULE_MISSES_PART (an error) when fewer than this share of the member vertices is
    inside *and* ..."""
    miss_outside_p50_rel_min: float = 2.0
    """... the median member vertex is more than this many radii outside."""
    overlap_rel_max: float = 1.5
    """QA_OVERLAP when non-adjacent capsules overlap deeper than this (in smaller radii) at
    bind pose. Shallower overlaps are common at rest (head and shoulders, belly and thighs)
    and are reported without an issue; 2 means the smaller capsule is swallowed whole."""
    animation_outside_growth_max: float = 1.0
    """QA_ANIMATION_OUTSIDE when a sampled frame's p90 outside distance exceeds the bind
    pose's by more than this many radii."""
    animation_overlap_rel_max: float = 2.0
    """QA_ANIMATION_OVERLAP when non-adjacent capsules overlap deeper than this (in smaller
    radii) on a sampled frame -- one passes through the other -- and the pair is not already
    a bind-pose QA_OVERLAP."""
    capsule_outside_mesh_max: float = 0.6
    """QA_CAPSULE_OUTSIDE_MESH when more than this share of a capsule's volume is outside the
    mesh solid (a capsule far too fat for its part; a median fit is typically 5-40 % out)."""
    symmetry_ratio_max: float = 1.15
    """QA_ASYMMETRIC when the larger / smaller radius or length of mirrored parts exceeds
    this."""
    volume_ratio_min: float = 0.5
    """QA_VOLUME_RATIO when total capsule volume / mesh volume is below this ..."""
    volume_ratio_max: float = 3.0
    """... or above this (the union of the capsules is about 1.2-2.4 times the mesh volume
    on the shared rigs with the seed's median fits)."""
    frames_per_clip: float = 24
    """Animation samples per clip (at most)."""
    max_frames: float = 120
    """Animation samples over all clips (at most)."""
    spine_tilt_min: float = 60
    """QA_ORIENTATION: degrees between the spine and the up axis from which the spine counts
    as horizontal (upright humanoids measure 0-7 degrees, the standing Fox 68: see
    :func:`plausibility`) ..."""
    limb_down_tilt_max: float = 45
    """... unless a limb of the hips runs down: within this many degrees of -up (legs
    measure 7-16 degrees on the shared rigs, the Fox's included)."""
    size_min_m: float = 0.05
    """QA_UNUSUAL_SIZE below this largest extent of the body, in metres ..."""
    size_max_m: float = 20
    """... or above this (a 184 m character: wrong units)."""
    capsule_radius_fraction_max: float = 0.25
    """QA_CAPSULE_OVERSIZE when a capsule's radius exceeds this share of the body's largest
    extent (the shared characters' largest capsules measure 0.08-0.17 of it; Michelle's
    0.47 m thighs, 0.28, are too fat; flat test grids exceed it by nature)."""


THRESHOLD_NAMES: tuple[str, ...] = tuple(f.name for f in fields(QAThresholds))
PART_THRESHOLDS: tuple[str, ...] = (
    "inside_fraction_min", "outside_p90_rel_max", "miss_inside_fraction_max",
    "miss_outside_p50_rel_min", "overlap_rel_max", "animation_outside_growth_max",
    "animation_overlap_rel_max", "capsule_outside_mesh_max", "capsule_radius_fraction_max")
"""Thresholds that may be set per part (``# qa.<Part>.<name>: value``)."""

_QA_KEY = re.compile(r"^(?:(?P<part>[^.\s]+)\.)?(?P<name>[a-z0-9_]+)$")


def parse_qa_setting(key: str, value: str) -> tuple[str | None, str, float]:
    """Validate one ``qa.`` setting of a profile.

    Parameters
    ----------
    key : str
        Without the ``qa.`` prefix: ``inside_fraction_min`` or ``Head.inside_fraction_min``.
    value : str

    Returns
    -------
    part : str or None
    name : str
    number : float

    Raises
    ------
    ValueError
        With a one-line reason: unknown name, a name that is not per-part, not a finite
        non-negative number, a fraction above 1, a frame count below 1.
    """
    m = _QA_KEY.match(key.strip())
    if not m:
        raise ValueError(f"qa.{key}: expected qa.<name> or qa.<Part>.<name>")
    part, name = m.group("part"), m.group("name")
    if name not in THRESHOLD_NAMES:
        raise ValueError(f"qa.{key}: unknown threshold '{name}' (known: {', '.join(THRESHOLD_NAMES)})")
    if part is not None and name not in PART_THRESHOLDS:
        raise ValueError(f"qa.{key}: '{name}' cannot be set per part "
                         f"(per-part: {', '.join(PART_THRESHOLDS)})")
    try:
        number = float(value)
    except ValueError:
        raise ValueError(f"qa.{key}: '{value}' is not a number") from None
    if not math.isfinite(number) or number < 0:
        raise ValueError(f"qa.{key}: {value} is not a finite non-negative number")
    if "fraction" in name and number > 1:
        raise ValueError(f"qa.{key}: {value} is a fraction, it must be in 0..1")
    if name in ("frames_per_clip", "max_frames") and number < 1:
        raise ValueError(f"qa.{key}: at least one frame")
    return part, name, number


@dataclass(frozen=True)
class QASettings:
    """Thresholds for the whole character and per part."""

    base: QAThresholds = field(default_factory=QAThresholds)
    parts: Mapping[str, QAThresholds] = field(default_factory=dict)

    def of(self, part: str) -> QAThresholds:
        return self.parts.get(part, self.base)

    @classmethod
    def from_pairs(cls, pairs: Iterable[tuple[str, str | float]]) -> QASettings:
        """Settings from ``(key, value)`` pairs as :func:`parse_qa_setting` reads them
        (profile-wide keys apply first, so a per-part key wins whatever the order)."""
        parsed = [parse_qa_setting(k, str(v)) for k, v in pairs]
        base = replace(QAThresholds(), **{n: v for p, n, v in parsed if p is None})
        per_part: dict[str, dict[str, float]] = {}
        for p, n, v in parsed:
            if p is not None:
                per_part.setdefault(p, {})[n] = v
        return cls(base, {p: replace(base, **vals) for p, vals in per_part.items()})


# --------------------------------------------------------------------------------------------
# BLAS threads
# --------------------------------------------------------------------------------------------

_BLAS_SETTERS = ("scipy_openblas_set_num_threads64_", "openblas_set_num_threads64_",
                 "openblas_set_num_threads")
_BLAS_GETTERS = ("scipy_openblas_get_num_threads64_", "openblas_get_num_threads64_",
                 "openblas_get_num_threads")
_blas_threads: list[tuple[Callable[[], int], Callable[[int], None]] | None] = []
"""The loaded OpenBLAS's thread-count getter and setter once looked for (``None``: none)."""


def _find_blas_threads() -> tuple[Callable[[], int], Callable[[int], None]] | None:
    """numpy's OpenBLAS thread controls, from the libraries this process has mapped (Linux;
    elsewhere, or with another BLAS, ``None``)."""
    try:
        with open("/proc/self/maps", encoding="utf-8", errors="replace") as fh:
            paths = {line.split(None, 5)[-1].strip() for line in fh if "openblas" in line.lower()}
    except OSError:
        return None
    for path in sorted(p for p in paths if p.startswith("/")):
        try:
            lib = ctypes.CDLL(path)  # already mapped: the same handle numpy uses
        except OSError:
            continue
        getter = next((getattr(lib, n) for n in _BLAS_GETTERS if hasattr(lib, n)), None)
        setter = next((getattr(lib, n) for n in _BLAS_SETTERS if hasattr(lib, n)), None)
        if getter is not None and setter is not None:
            getter.restype, getter.argtypes = ctypes.c_int, []
            setter.restype, setter.argtypes = None, [ctypes.c_int]
            return getter, setter
    return None


@contextmanager
def single_thread_blas() -> Iterator[None]:
    """Run the block with OpenBLAS on one thread, then restore its thread count.

    QA's matrix products are a few milliseconds each: split over threads they gain little
    wall time, and OpenBLAS's idle threads then spin for a while after each product, which
    on the shared rigs cost more CPU than QA itself (Michelle 0.21 s with spinning, 0.11 s
    without; ``bench/bench_qa_speed.py`` counts it). A no-op without OpenBLAS.
    """
    if not _blas_threads:
        _blas_threads.append(_find_blas_threads() if sys.platform.startswith("linux") else None)
    controls = _blas_threads[0]
    if controls is None:
        yield
        return
    get, set_ = controls
    before = int(get())
    if before <= 1:
        yield
        return
    set_(1)
    try:
        yield
    finally:
        set_(before)


# --------------------------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------------------------


def capsule_volume(radius: float | NDArray[np.floating], length: float | NDArray[np.floating]
                   ) -> NDArray[np.float64]:
    """Volume of capsules: shaft cylinder plus the two caps (one ball)."""
    r = np.asarray(radius, dtype=np.float64)
    return np.asarray(np.pi * r * r * np.asarray(length, dtype=np.float64) + 4.0 / 3.0 * np.pi * r ** 3)


def segment_segment_distance(p0: NDArray[np.floating], p1: NDArray[np.floating],
                             q0: NDArray[np.floating], q1: NDArray[np.floating]
                             ) -> NDArray[np.float64]:
    """Shortest distance between segments ``p0 -> p1`` and ``q0 -> q1`` (broadcast).

    Ericson, *Real-Time Collision Detection*, 5.1.9, branch-free over the batch; zero-length
    segments (points) and parallel segments are handled.

    Parameters
    ----------
    p0, p1, q0, q1 : (..., 3) float

    Returns
    -------
    distance : (...) float64
    """
    p0, p1, q0, q1 = (np.asarray(a, dtype=np.float64) for a in (p0, p1, q0, q1))
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = np.einsum("...i,...i->...", d1, d1)
    e = np.einsum("...i,...i->...", d2, d2)
    f = np.einsum("...i,...i->...", d2, r)
    c = np.einsum("...i,...i->...", d1, r)
    b = np.einsum("...i,...i->...", d1, d2)
    scale = np.maximum(np.maximum(a, e), 1e-300)
    tiny = 1e-24 * scale
    p_point, q_point = a <= tiny, e <= tiny
    safe_a, safe_e = np.where(p_point, 1.0, a), np.where(q_point, 1.0, e)
    denom = a * e - b * b
    # Nearly parallel: any s works; s = 0 then t from it (the clamps below fix the ends).
    parallel = denom <= 1e-12 * a * e
    s = np.where(parallel, 0.0, np.clip((b * f - c * e) / np.where(parallel, 1.0, denom), 0, 1))
    t = (b * s + f) / safe_e
    # t outside [0, 1]: clamp it and recompute s for the clamped t.
    t_clamped = np.clip(t, 0.0, 1.0)
    s = np.where(t != t_clamped, np.clip((t_clamped * b - c) / safe_a, 0.0, 1.0), s)
    t = t_clamped
    # Degenerate cases: a point against a segment, or two points.
    s = np.where(p_point, 0.0, s)
    t = np.where(p_point, np.clip(f / safe_e, 0.0, 1.0), t)
    s = np.where(q_point & ~p_point, np.clip(-c / safe_a, 0.0, 1.0), s)
    t = np.where(q_point, 0.0, t)
    gap = (p0 + s[..., None] * d1) - (q0 + t[..., None] * d2)
    return np.asarray(np.sqrt(np.einsum("...i,...i->...", gap, gap)), dtype=np.float64)


def point_segment_distances(points: NDArray[np.floating], start: NDArray[np.floating],
                            end: NDArray[np.floating]) -> NDArray[np.floating]:
    """Distance of points to per-frame segments, in the points' float type.

    ``|rel|^2 - t (2 s - t L^2)`` with ``s = rel . axis``, ``t = clip(s / L^2, 0, 1)``: no
    (f, m, 3) residual is formed. The subtraction loses about ``|rel|^2 / d^2`` ulps, a few
    hundred at most for a limb (harmless for QA; the fitter has the exact version).

    Parameters
    ----------
    points : (f, m, 3) float
    start, end : (f, 3) float

    Returns
    -------
    distances : (f, m), float32 for float32 points, else float64
    """
    pts = np.asarray(points)
    dtype: type[np.floating] = np.float32 if pts.dtype == np.float32 else np.float64
    a = np.asarray(start, dtype=np.float64)
    axis64 = np.asarray(end, dtype=np.float64) - a
    length2 = np.einsum("fi,fi->f", axis64, axis64)
    rel: NDArray[np.floating] = pts.astype(dtype, copy=True)
    rel -= a[:, None, :].astype(dtype)
    axis: NDArray[np.floating] = axis64.astype(dtype)
    s2: NDArray[np.floating] = np.einsum("fmi,fi->fm", rel, 2 * axis)
    d2: NDArray[np.floating] = np.einsum("fmi,fmi->fm", rel, rel)
    inv: NDArray[np.floating] = (1.0 / np.where(length2 > 0, length2, 1.0)).astype(dtype)
    t = s2 * (0.5 * inv[:, None])
    np.clip(t, 0.0, 1.0, out=t)
    s2 -= t * length2.astype(dtype)[:, None]
    s2 *= t
    d2 -= s2
    np.maximum(d2, 0, out=d2)
    return np.sqrt(d2, out=d2)


def _column_distances(block: NDArray[np.floating], start: NDArray[np.floating],
                      end: NDArray[np.floating]) -> NDArray[np.floating]:
    """(f, m) distances of gathered skinned points ``block`` (m, 3, f) to per-frame segments
    (f, 3): the same closed form as :func:`point_segment_distances`, on contiguous (m, f)
    planes of each coordinate."""
    dtype = block.dtype
    a = np.asarray(start, dtype=np.float64)
    axis = np.asarray(end, dtype=np.float64) - a
    length2 = np.einsum("fi,fi->f", axis, axis)
    inv = (0.5 / np.where(length2 > 0, length2, 1.0)).astype(dtype)
    rx = block[:, 0, :] - a[:, 0].astype(dtype)
    ry = block[:, 1, :] - a[:, 1].astype(dtype)
    rz = block[:, 2, :] - a[:, 2].astype(dtype)
    ax, ay, az = ((2 * axis[:, k]).astype(dtype) for k in range(3))
    s2 = rx * ax
    s2 += ry * ay
    s2 += rz * az
    d2 = rx * rx
    d2 += ry * ry
    d2 += rz * rz
    t = s2 * inv
    np.clip(t, 0.0, 1.0, out=t)
    s2 -= t * length2.astype(dtype)
    s2 *= t
    d2 -= s2
    np.maximum(d2, 0, out=d2)
    np.sqrt(d2, out=d2)
    return np.ascontiguousarray(d2.T)


def capsule_endpoints(transforms: NDArray[np.floating], lengths: NDArray[np.floating]
                      ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Cap centres of capsules placed by ``transforms`` (local Z axis, centred).

    Parameters
    ----------
    transforms : (..., p, 4, 4) float
    lengths : (p,) float
        Spine lengths (UsdGeom ``height``).

    Returns
    -------
    start, end : (..., p, 3) float64
        ``T @ (0, 0, -L/2)`` and ``T @ (0, 0, +L/2)``.
    """
    m = np.asarray(transforms, dtype=np.float64)
    half = np.asarray(lengths, dtype=np.float64)[:, None] / 2
    centre, z = m[..., :3, 3], m[..., :3, 2]
    return centre - z * half, centre + z * half


def collider_transforms(rig: Rig, fits: Sequence[CapsuleFit], world: NDArray[np.floating]
                        ) -> NDArray[np.float64]:
    """(f, p, 4, 4) capsule-to-rig transforms for joint poses ``world`` (f, j, 4, 4).

    The formula of :func:`worker.usd.colliders.collider_world_transforms` (kept there for the
    USD writer, which imports pxr; this one is for the pure core).
    """
    heads = np.array([f.head for f in fits], dtype=np.int64)
    placements = np.stack([f.bind_transform for f in fits])
    inv_bind = tf.invert_affine(rig.skeleton.bind_world[heads])
    return np.asarray(np.asarray(world)[:, heads] @ (inv_bind @ placements)[None],
                      dtype=np.float64)


def part_chain(parents: NDArray[np.integer], head: int, tail: int) -> list[int]:
    """Head, the joints strictly between head and tail on their ancestor chain, and tail."""
    if head == tail:
        return [head]
    for low, high in ((tail, head), (head, tail)):
        path = [low]
        j = int(parents[low])
        while j >= 0 and j != high:
            path.append(j)
            j = int(parents[j])
        if j == high:
            return [high, *reversed(path)]
    return [head, tail]


def adjacency(fits: Sequence[CapsuleFit], parents: NDArray[np.integer]) -> NDArray[np.bool_]:
    """(p, p) True where two parts are adjacent (see the module docstring); diagonal True."""
    par = np.asarray(parents)
    near: list[set[int]] = []
    chains: list[set[int]] = []
    for f in fits:
        # Bones merged into a part (auto-bones) belong to its chain too.
        chain = set(part_chain(par, f.head, f.tail)) | set(getattr(f.spec, "extra_joints", ()))
        chains.append(chain)
        near.append(chain | {int(par[j]) for j in chain if par[j] >= 0})
    count = len(fits)
    adj = np.eye(count, dtype=bool)
    for i in range(count):
        for k in range(i + 1, count):
            # b is the parent of a (or equal) <=> b in near[a]; a child of b <=> a's parent is b.
            touching = bool(chains[k] & near[i]) or bool(chains[i] & near[k])
            adj[i, k] = adj[k, i] = touching
    return adj


def non_adjacent_pairs(fits: Sequence[CapsuleFit], parents: NDArray[np.integer]
                       ) -> NDArray[np.int64]:
    """(q, 2) index pairs ``i < k`` of non-adjacent parts."""
    adj = adjacency(fits, parents)
    i, k = np.nonzero(~np.triu(adj))
    keep = i < k
    return np.stack([i[keep], k[keep]], axis=1).astype(np.int64)


def overlap_depths(start: NDArray[np.floating], end: NDArray[np.floating],
                   radii: NDArray[np.floating], pairs: NDArray[np.integer]
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Overlap depth of capsule pairs (negative: a gap), absolute and relative.

    Parameters
    ----------
    start, end : (..., p, 3) float
        Cap centres.
    radii : (p,) float
    pairs : (q, 2) int

    Returns
    -------
    depth : (..., q) float64
        ``r_i + r_k - distance``; rig units.
    relative : (..., q) float64
        ``depth / min(r_i, r_k)``.
    """
    i, k = pairs[:, 0], pairs[:, 1]
    a, b = np.asarray(start), np.asarray(end)
    dist = segment_segment_distance(a[..., i, :], b[..., i, :], a[..., k, :], b[..., k, :])
    r = np.asarray(radii, dtype=np.float64)
    depth = r[i] + r[k] - dist
    return depth, depth / np.minimum(r[i], r[k])


# --------------------------------------------------------------------------------------------
# Skinning many frames
# --------------------------------------------------------------------------------------------

_BLOCK = 8192
"""Vertices per block of :class:`BlendMatrix` (bounds the size of one matrix product)."""


def _present(values: NDArray[np.integer], span: int) -> NDArray[np.int64]:
    """Sorted distinct ``values`` in ``0 .. span - 1`` (``np.unique`` by a mask: no sort)."""
    mask = np.zeros(span, dtype=bool)
    mask[values] = True
    return np.flatnonzero(mask)


class BlendMatrix:
    """Linear blend skinning of fixed bind-pose points, for many poses at once.

    ``p'(f) = sum_k w_k S_f[j_k] (p, 1)`` is linear in the skinning matrices, so it is one
    matrix product ``(n, 4 J) @ (4 J, 3 f)`` per block of vertices, where row ``v`` of the
    left factor holds ``w_k * (p, 1)`` in the four columns of joint ``j_k``. The left factor
    is built once per rig (``n * 4 * J`` floats for the ``J`` joints that have weight) and
    reused for every clip. The result equals :func:`worker.core.skinning.skin_points` per
    frame (checked in the tests), at BLAS speed.

    Parameters
    ----------
    points : (n, 3) float
        Bind-pose points in rig space.
    joint_indices, joint_weights : (n, k)
    dtype : numpy dtype
        Of the products and the result: ``float32`` halves the time and memory (relative
        error ~1e-6 of the coordinates, plenty for QA and pictures); ``float64`` for exactness.
    block : int
        Vertices per block (default :data:`_BLOCK`). Mesh order is spatially coherent, so a
        smaller block uses fewer joints: less of its product multiplies zeros.
    """

    def __init__(self, points: NDArray[np.floating], joint_indices: NDArray[np.integer],
                 joint_weights: NDArray[np.floating], dtype: type = np.float64,
                 block: int = 0) -> None:
        self.dtype = np.dtype(dtype)
        pts = np.asarray(points)
        idx = np.asarray(joint_indices, dtype=np.int64)
        wts = np.asarray(joint_weights)
        self.count = len(pts)
        live = wts > 0
        # Sorted distinct joints by a mask over the joint numbers (no sort), here and per
        # block.
        span = int(idx.max(initial=0)) + 1
        self.joints = _present(idx[live], span)
        column = np.zeros(span, dtype=np.int64)
        column[self.joints] = np.arange(len(self.joints))
        # A joint listed twice in one row: its weights add up, as in LBS (np.add.at below).
        repeated = np.zeros(len(idx), dtype=bool)
        for a in range(idx.shape[1]):
            for b in range(a + 1, idx.shape[1]):
                repeated |= (idx[:, a] == idx[:, b]) & live[:, a] & live[:, b]
        # Per block only the joints its vertices use: a block of a 1,000-joint rig touches a
        # few of them, and the left factor stays (block, 4 * joints of the block).
        self.blocks: list[tuple[int, int, NDArray[np.int64], NDArray[np.floating]]] = []
        size = block if block > 0 else _BLOCK
        for lo in range(0, self.count, size):
            hi = min(lo + size, self.count)
            rows, slots = np.nonzero(live[lo:hi])
            vals = wts[lo:hi][rows, slots].astype(np.float64)
            used = column[idx[lo:hi][rows, slots]]
            cols = _present(used, len(self.joints))
            rank = np.zeros(len(self.joints), dtype=np.int64)
            rank[cols] = np.arange(len(cols))
            width = 4 * len(cols)
            base = rows * width + 4 * rank[used]
            homog = np.concatenate([pts[lo:hi][rows].astype(np.float64),
                                    np.ones((len(rows), 1))], axis=1)
            flat = (base[:, None] + np.arange(4)).ravel()
            contrib = (vals[:, None] * homog).ravel()
            left = np.zeros((hi - lo) * width, dtype=self.dtype)
            if not repeated[lo:hi].any():
                left[flat] = contrib
            else:
                np.add.at(left, flat, contrib)
            right_rows = (4 * cols[:, None] + np.arange(4)).reshape(-1)
            self.blocks.append((lo, hi, right_rows, left.reshape(hi - lo, width)))

    def _right(self, skinning: NDArray[np.floating]) -> NDArray[np.floating]:
        """(4 J, 3 f): row (joint, c), column (i, frame) = S_frame[joint, i, c]."""
        skin = np.asarray(skinning)
        frames = skin.shape[0]
        return np.ascontiguousarray(skin[:, self.joints, :3, :].transpose(1, 3, 2, 0).reshape(
            4 * len(self.joints), 3 * frames), dtype=self.dtype)

    def skin(self, skinning: NDArray[np.floating]) -> NDArray[np.floating]:
        """Skinned points for each pose.

        Parameters
        ----------
        skinning : (f, j, 4, 4) float
            ``joint_world @ inverse(bind_world)`` per frame (:func:`worker.core.skinning.
            skinning_matrices`).

        Returns
        -------
        points : (f, n, 3) of ``dtype``
        """
        frames = np.asarray(skinning).shape[0]
        out = np.zeros((frames, self.count, 3), dtype=self.dtype)
        if frames == 0 or len(self.joints) == 0:
            return out
        right = self._right(skinning)
        for lo, hi, rows, left in self.blocks:
            out[:, lo:hi, :] = (left @ right[rows]).reshape(hi - lo, 3, frames).transpose(2, 0, 1)
        return out

    def skin_columns(self, skinning: NDArray[np.floating]) -> NDArray[np.floating]:
        """Like :meth:`skin`, laid out ``(n, 3, f)`` (the product's own layout, no transpose):
        a vertex's coordinates over all frames are contiguous, for gathering vertices."""
        frames = np.asarray(skinning).shape[0]
        out = np.zeros((self.count, 3, frames), dtype=self.dtype)
        if frames == 0 or len(self.joints) == 0:
            return out
        right = self._right(skinning)
        for lo, hi, rows, left in self.blocks:
            np.matmul(left, right[rows], out=out[lo:hi].reshape(hi - lo, 3 * frames))
        return out


def skin_frame(points: NDArray[np.floating], joint_indices: NDArray[np.integer],
               joint_weights: NDArray[np.floating], skinning: NDArray[np.floating],
               block: int = 1 << 16) -> NDArray[np.float64]:
    """(n, 3) float64 linear blend skinning of ``points`` for one pose ``skinning`` (j, 4, 4).

    Sparse: each vertex blends only its own ``k`` matrices (``sum_k w_k S[j_k]``, then applied
    to the point), in blocks of ``block`` vertices, so the cost and the temporaries grow with
    ``n * k`` whatever the number of joints (the dense :class:`BlendMatrix` pays for every
    joint of its block; it wins for many frames at once).
    """
    pts = np.asarray(points)
    idx = np.asarray(joint_indices)
    wts = np.asarray(joint_weights)
    mats = np.ascontiguousarray(np.asarray(skinning, dtype=np.float64)[:, :3, :])
    out = np.zeros((len(pts), 3), dtype=np.float64)
    for lo in range(0, len(pts), block):
        hi = min(lo + block, len(pts))
        blended = np.zeros((hi - lo, 3, 4))
        for k in range(idx.shape[1]):
            w = wts[lo:hi, k].astype(np.float64)
            blended += w[:, None, None] * mats[idx[lo:hi, k]]
        p = pts[lo:hi].astype(np.float64)
        out[lo:hi] = np.einsum("nij,nj->ni", blended[:, :, :3], p) + blended[:, :, 3]
    return out


def skin_poses(points: NDArray[np.floating], joint_indices: NDArray[np.integer],
               joint_weights: NDArray[np.floating], skinning: NDArray[np.floating]
               ) -> NDArray[np.float64]:
    """(f, n, 3) float64 linear blend skinning of ``points`` (n, 3) for a few poses
    ``skinning`` (f, j, 4, 4): :func:`skin_frame` for all poses at once (``n * f * k``
    blended matrices; for a few thousand points and frames). Laid out vertex-major inside,
    so each influence is one gather of whole (f, 3, 4) rows."""
    pts = np.asarray(points, dtype=np.float64)
    idx = np.asarray(joint_indices)
    wts = np.asarray(joint_weights, dtype=np.float64)
    mats = np.ascontiguousarray(np.asarray(skinning, dtype=np.float64)[:, :, :3, :]
                                .transpose(1, 0, 2, 3))  # (j, f, 3, 4)
    blended = np.zeros((len(pts), mats.shape[1], 3, 4))
    for k in range(idx.shape[1]):
        blended += wts[:, k, None, None, None] * mats[idx[:, k]]
    # (Elementwise: numpy's matmul over thousands of 3 x 3 matrices is the slow part.)
    posed = blended[..., 3] + blended[..., 0] * pts[:, 0, None, None]
    posed += blended[..., 1] * pts[:, 1, None, None]
    posed += blended[..., 2] * pts[:, 2, None, None]
    return np.asarray(posed.transpose(1, 0, 2))


def skin_points_batch(points: NDArray[np.floating], joint_indices: NDArray[np.integer],
                      joint_weights: NDArray[np.floating], skinning: NDArray[np.floating]
                      ) -> NDArray[np.float64]:
    """(f, n, 3) float64 linear blend skinning of ``points`` for poses ``skinning``
    (f, j, 4, 4); see :class:`BlendMatrix`."""
    return np.asarray(BlendMatrix(points, joint_indices, joint_weights).skin(skinning),
                      dtype=np.float64)


def sample_frames(frame_count: int, limit: int) -> NDArray[np.int64]:
    """At most ``limit`` evenly spaced sample indices of a clip, first and last included."""
    if frame_count <= 0 or limit <= 0:
        return np.zeros(0, dtype=np.int64)
    if frame_count <= limit:
        return np.arange(frame_count, dtype=np.int64)
    return np.unique(np.round(np.linspace(0, frame_count - 1, limit)).astype(np.int64))


def frame_budget(frame_counts: Sequence[int], per_clip: int, total: int) -> list[int]:
    """Samples per clip: ``min(frames, per_clip)``, scaled down (at least 1 each) so that the
    sum stays within ``total`` where possible."""
    want = [min(c, per_clip) for c in frame_counts]
    if sum(want) <= total or not want:
        return want
    factor = total / sum(want)
    return [max(1, min(w, math.floor(w * factor))) if w else 0 for w in want]


# --------------------------------------------------------------------------------------------
# Mirrors
# --------------------------------------------------------------------------------------------

_SIDE_WORDS = (("Left", "Right"), ("left", "right"), ("LEFT", "RIGHT"))
_SIDE_TOKEN = re.compile(r"(?<![A-Za-z0-9])([LlRr])(?![A-Za-z0-9])")


def mirror_name(name: str) -> str | None:
    """The name of the mirrored part (``LeftArm`` -> ``RightArm``, ``thigh_l`` -> ``thigh_r``),
    or ``None`` for a name without a side."""
    for left, right in _SIDE_WORDS:
        if left in name or right in name:
            return _swap_words(name, left, right)
    if _SIDE_TOKEN.search(name):
        swap = {"L": "R", "R": "L", "l": "r", "r": "l"}
        return _SIDE_TOKEN.sub(lambda m: swap[m.group(1)], name)
    return None


def _swap_words(name: str, left: str, right: str) -> str:
    table = {left: right, right: left}
    return re.sub(f"{left}|{right}", lambda m: table[m.group(0)], name)


def is_left(name: str) -> bool:
    """Whether a sided name is the left one."""
    for left, right in _SIDE_WORDS:
        if left in name:
            return True
        if right in name:
            return False
    m = _SIDE_TOKEN.search(name)
    return bool(m and m.group(1) in "Ll")


# --------------------------------------------------------------------------------------------
# Volume
# --------------------------------------------------------------------------------------------


ENCLOSED_MIN = 0.01
"""An open mesh encloses a volume when at least this share of its voxel solid lies more than a
voxel beyond its surface voxels (measured: the shared characters without a closed mesh 13 % to
40 %, single-sided sheets 0: a sheet on a voxel boundary leaves two surface layers, whose
gap the solid fills, hence the one-voxel margin)."""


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


def column_range(values: NDArray[np.floating] | NDArray[np.integer]
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-column minimum and maximum of an (n, c) array (column by column: numpy's
    ``min(axis=0)`` of a tall, narrow array walks it row by row, about 8x slower)."""
    arr = np.asarray(values)
    lo = np.array([arr[:, k].min() for k in range(arr.shape[1])], dtype=np.float64)
    hi = np.array([arr[:, k].max() for k in range(arr.shape[1])], dtype=np.float64)
    return lo, hi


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


FLOAT64_VERTEX_FRAMES = 2_000_000
"""QA's first animation pass skins in float64 up to this many vertex-frames (selection x
sampled frames) when no part is sampled, float32 otherwise (:func:`evaluate`, *Sampling*)."""
CANDIDATE_FRAMES = 3
"""A sampled part's worst frame of a clip is the worst, measured on all its member vertices,
of the frames that are worst on its sample (:func:`evaluate`, *Sampling*)."""
CLUSTER_TRIANGLES = 200_000
"""Meshes with more triangles are vertex-clustered (:func:`cluster_vertices`) at a sixteenth of
the voxel pitch before their surface is voxelized (:attr:`QASampling.surface_triangles`)."""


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


VOXELS_ALONG_HEIGHT = 96
"""Voxel grid resolution of the volume figures: the longest side of the box around the
meshes and capsules is this many voxels (the rig height, for a standing character)."""
MAX_VOXELS = 1 << 22
"""A grid never has more cells than this (the pitch grows instead)."""


def _pitch(points: NDArray[np.float64],
           bounds: tuple[NDArray[np.floating], NDArray[np.floating]] | None) -> float:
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
class _Solids:
    mesh: MeshVolume
    union: float
    outside: list[float | None]


def _solids(rig: Rig, start: NDArray[np.float64], end: NDArray[np.float64],
            radii: NDArray[np.float64], surface_triangles: int = 0,
            bind_points: Sequence[NDArray[np.float64]] | None = None) -> _Solids:
    """Mesh volume, the capsules' union volume and each capsule's share outside the mesh
    (``bind_points``: each mesh's, when already at hand)."""
    points = list(bind_points) if bind_points is not None else [m.bind_points() for m in rig.meshes]
    bind = [(m, pts, triangles(m)) for m, pts in zip(rig.meshes, points, strict=True)]
    bounds = (np.minimum(start, end).min(axis=0) - radii.max(initial=0.0),
              np.maximum(start, end).max(axis=0) + radii.max(initial=0.0)) if len(radii) else None
    corner_boxes = []
    for _, pts, tris in bind:
        if len(tris):
            used = np.zeros(len(pts), dtype=bool)
            used[tris.reshape(-1)] = True
            corner_boxes.append(np.stack(column_range(pts if used.all() else pts[used])))
    mesh_box = np.concatenate(corner_boxes) if corner_boxes else np.zeros((0, 3))
    # The pitch is the mesh's alone (capsules change from fit to fit; the mesh does not),
    # unless capsules reaching far beyond it would make that grid too large.
    pitch = _pitch(mesh_box, None if len(mesh_box) else bounds)
    if bounds is not None and len(mesh_box):
        reach = np.ptp(np.concatenate([mesh_box, np.stack(bounds)]), axis=0) / pitch + 3
        if float(np.prod(reach)) > 2 * MAX_VOXELS:
            pitch = _pitch(mesh_box, bounds)
    samples: list[NDArray[np.float64]] = []
    for _, pts, tris in bind:
        if len(tris) == 0:
            continue
        if 0 < surface_triangles < len(tris):
            centres, coarse, _ = cluster_vertices(pts, tris, pitch / 16)
            samples += _surface_columns(centres, coarse, pitch / 2)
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
    return _Solids(mesh, float(np.count_nonzero(union)) * pitch ** 3, outside)


def mesh_volume(rig: Rig) -> MeshVolume:
    """Volume of the rig's mesh solid at bind pose.

    Exact (:func:`closed_volume`) for a single closed, consistently wound mesh. Otherwise -- an open mesh,
    or several meshes, which may overlap (a body inside clothes, joint pieces inside a
    shell: their volumes do not add up) -- the union of all meshes on a voxel grid
    (:data:`VOXELS_ALONG_HEIGHT` cells along the longest side, :func:`voxelize`).
    """
    return _solids(rig, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)).mesh


# --------------------------------------------------------------------------------------------
# Plausibility: size, orientation, capsule size against the body
# --------------------------------------------------------------------------------------------

_AXES = {"X": 0, "Y": 1, "Z": 2}


@dataclass
class Spine:
    """The skeleton's spine and limbs (see the module docstring), bind pose."""

    hips: int
    chest: int
    """Joint indices (``chest`` is a leaf for a spine without a second branching)."""
    tilt: float
    """Degrees between the hips -> chest direction and the up axis (0 upright, 90
    horizontal, 180 upside down)."""
    limb_tilts: list[float]
    """Per limb of the hips, degrees between hips -> its farthest joint and -up (0: it
    runs straight down)."""
    hips_name: str = ""
    chest_name: str = ""


@dataclass
class Plausibility:
    """Whole-character figures of :func:`plausibility` (metres)."""

    extents: tuple[float, float, float]
    """Bind-pose mesh extent along the rig's X, Y, Z."""
    up_axis: str
    spine: Spine | None
    lying: bool

    @property
    def size(self) -> float:
        return max(self.extents)

    @property
    def up_extent(self) -> float:
        return self.extents[_AXES[self.up_axis]]

    @property
    def horizontal_extent(self) -> float:
        return max(e for a, e in enumerate(self.extents) if a != _AXES[self.up_axis])


def deforming_tree(rig: Rig) -> tuple[NDArray[np.bool_], NDArray[np.int64]]:
    """The joints with a skin weight, each under its nearest deforming ancestor.

    Returns
    -------
    deforming : (j,) bool
    parent : (j,) int64
        Nearest deforming ancestor, ``-1`` for none (also for non-deforming joints).
    """
    skel = rig.skeleton
    deforming = np.zeros(skel.joint_count, dtype=bool)
    for mesh in rig.meshes:
        live = mesh.fitting_weights() > 0
        deforming[mesh.joint_indices[live]] = True
    parent = np.full(skel.joint_count, -1, dtype=np.int64)
    for j in range(skel.joint_count):  # parents first: a parent's answer is known
        p = int(skel.parents[j])
        while p >= 0 and not deforming[p]:
            p = int(skel.parents[p])
        parent[j] = p if deforming[j] else -1
    return deforming, parent


def _tilt(direction: NDArray[np.float64], axis: NDArray[np.float64]) -> float:
    """Degrees between ``direction`` and the unit ``axis``."""
    norm = float(np.linalg.norm(direction))
    if norm <= 0:
        return float("nan")
    return math.degrees(math.acos(max(-1.0, min(1.0, float(direction @ axis) / norm))))


def find_spine(rig: Rig) -> Spine | None:
    """Hips, chest and limb directions of the deforming skeleton, or ``None`` when no
    deforming joint has three children (see the module docstring)."""
    skel = rig.skeleton
    deforming, parent = deforming_tree(rig)
    kids: list[list[int]] = [[] for _ in range(skel.joint_count)]
    for child in np.flatnonzero(parent >= 0).tolist():
        kids[int(parent[child])].append(child)
    hips = next((j for j in range(skel.joint_count) if deforming[j] and len(kids[j]) >= 3), None)
    if hips is None:
        return None
    size = np.zeros(skel.joint_count, dtype=np.int64)
    for j in range(skel.joint_count - 1, -1, -1):  # children first
        size[j] = 1 + sum(int(size[c]) for c in kids[j])
    pos = skel.bind_positions()
    up = np.eye(3)[_AXES[rig.up_axis]]
    first = max(kids[hips], key=lambda c: int(size[c]))  # ties: the first child
    chest = first
    while len(kids[chest]) in (1, 2):
        chest = max(kids[chest], key=lambda c: int(size[c]))
    tilt = _tilt(pos[chest] - pos[hips], up)
    limb_tilts = []
    for c in kids[hips]:
        if c == first:
            continue
        stack, members = [c], []
        while stack:
            k = stack.pop()
            members.append(k)
            stack.extend(kids[k])
        far = max(members, key=lambda k: float(np.linalg.norm(pos[k] - pos[hips])))
        limb_tilts.append(_tilt(pos[far] - pos[hips], -up))
    if math.isnan(tilt):
        return None
    return Spine(hips, chest, tilt, [t for t in limb_tilts if not math.isnan(t)],
                 skel.names[hips], skel.names[chest])


def plausibility(rig: Rig, fits: Sequence[CapsuleFit], cfg: QASettings,
                 points: NDArray[np.floating] | None = None
                 ) -> tuple[Plausibility | None, list[tuple[Issue, str | None]]]:
    """Size, orientation and capsule-size checks of a fitted character.

    Returns
    -------
    figures : Plausibility or None
        ``None`` for a rig without mesh points.
    issues : list of (Issue, part or None)
        ``QA_UNUSUAL_SIZE`` (info), ``QA_ORIENTATION`` (warning), ``QA_CAPSULE_OVERSIZE``
        (warning, with the part it counts against).

    ``points``: the rig's bind points, when already at hand.
    """
    base = cfg.base
    pts = rig.bind_points() if points is None else np.asarray(points)
    if len(pts) == 0:
        return None, []
    mpu = rig.meters_per_unit
    box_lo, box_hi = column_range(pts)
    ext = box_hi - box_lo
    extents = (float(ext[0] * mpu), float(ext[1] * mpu), float(ext[2] * mpu))
    spine = find_spine(rig)
    figures = Plausibility(extents, rig.up_axis, spine, False)
    out: list[tuple[Issue, str | None]] = []
    if not base.size_min_m <= figures.size <= base.size_max_m:
        out.append((issue("QA_UNUSUAL_SIZE", "", size=f"{figures.size:.4g}",
                          height=f"{figures.up_extent:.4g}", up=rig.up_axis,
                          minimum=f"{base.size_min_m:g}", maximum=f"{base.size_max_m:g}"), None))
    if spine is not None:
        down = any(t <= base.limb_down_tilt_max for t in spine.limb_tilts)
        # No test on the extents themselves: a T-posed character on its side is as tall as
        # it is long (the arm span upright), and T-posed ones standing are as wide as tall.
        flat = spine.tilt >= base.spine_tilt_min and not down
        upside_down = spine.tilt > 180 - base.spine_tilt_min
        figures.lying = flat or upside_down
        if figures.lying:
            names = rig.skeleton.names
            out.append((issue(
                "QA_ORIENTATION", f"joint {names[spine.hips]}, joint {names[spine.chest]}",
                how="upside down" if upside_down else "on its side or back",
                hips=names[spine.hips], chest=names[spine.chest], tilt=f"{spine.tilt:.0f}",
                up=rig.up_axis, up_extent=f"{figures.up_extent:.3g}",
                horizontal=f"{figures.horizontal_extent:.3g}"), None))
    size = max(float(ext.max()), 1e-300)
    for f in fits:
        limit = cfg.of(f.part).capsule_radius_fraction_max
        if f.radius > limit * size:
            out.append((issue("QA_CAPSULE_OVERSIZE", f"part {f.part}", part=f.part,
                              radius=f"{f.radius * mpu:.3g}", share=f"{f.radius / size:.0%}",
                              extent=f"{size * mpu:.3g}", maximum=f"{limit:.0%}"), f.part))
    return figures, out


# --------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------


@dataclass
class Outside:
    """Coverage of one capsule by its member vertices (rig units; ``rel`` = / radius)."""

    inside_fraction: float
    p50: float
    p90: float
    max: float
    radius: float

    @property
    def p50_rel(self) -> float:
        return self.p50 / self.radius

    @property
    def p90_rel(self) -> float:
        return self.p90 / self.radius

    @property
    def max_rel(self) -> float:
        return self.max / self.radius


@dataclass
class Overlap:
    """Overlap of two non-adjacent capsules (``a``, ``b``: part names)."""

    a: str
    b: str
    depth: float
    """Rig units; positive = overlapping."""
    rel: float
    """``depth`` / the smaller radius."""
    clip: str | None = None
    frame: float | None = None


@dataclass
class ClipPart:
    """A part's worst sampled frame of one clip (by p90, then max outside distance, then the
    smallest inside share)."""

    part: str
    frame: float
    outside: Outside


@dataclass
class ClipQA:
    name: str
    frame_count: int
    sampled_frames: list[float]
    parts: list[ClipPart]
    overlaps: list[Overlap]
    """Non-adjacent pairs that overlap on some sampled frame (each at its deepest frame),
    deepest (relative) first."""

    @property
    def worst_overlap(self) -> Overlap | None:
        return self.overlaps[0] if self.overlaps else None


@dataclass
class Symmetry:
    left: str
    right: str
    radius_ratio: float
    """Left radius / right radius."""
    length_ratio: float | None
    """Left / right segment length; ``None`` when both are spheres."""


@dataclass
class MissingPart:
    part: str
    reason: str
    """The code of the issue that explains it, or a short text."""
    required: bool


@dataclass
class VolumeQA:
    colliders: float
    """Sum of capsule volumes (overlaps counted twice), rig units cubed."""
    union: float
    """Volume of the union of the capsules (voxel cells whose centre is in a capsule)."""
    mesh: MeshVolume

    @property
    def ratio(self) -> float:
        """Union of the capsules / mesh volume: the figure QA_VOLUME_RATIO checks."""
        return self.union / self.mesh.volume if self.mesh.volume > 0 else math.inf


@dataclass
class PartQA:
    part: str
    vertex_count: int
    bind: Outside
    bind_overlap: Overlap | None
    """Deepest overlap with a non-adjacent capsule at bind pose (``None``: none overlaps)."""
    animation: ClipPart | None = None
    animation_clip: str | None = None
    """Worst clip, its frame and figures: the largest p90 over the sampled frames, then the
    largest max outside distance, then the smallest inside share (ties within 1e-9 radii:
    the first clip)."""
    outside_mesh: float | None = None
    """Share of the capsule's volume outside the mesh solid at bind pose (voxel estimate;
    ``None`` when not measured or the capsule covers fewer than 27 voxels)."""
    severity: SeverityName = "ok"
    codes: list[str] = field(default_factory=list)
    surface_samples: int | None = None
    """The coverage figures (bind and animation) are over this many points on the part's own
    faces (:attr:`CapsuleFit.surface`), not over its member vertices; ``None``: over them."""


def surface_outside(fit: CapsuleFit, points: NDArray[np.floating],
                    tolerance: float = 1e-9) -> Outside:
    """Bind-pose coverage of a capsule measured over the points of :attr:`CapsuleFit.surface`
    (which must be set) on the mesh's faces, not over its member vertices.

    Parameters
    ----------
    fit : CapsuleFit
    points : (n, 3) float
        The rig's bind points, concatenated (what the corners index).
    tolerance : float
        As :attr:`FitOptions.inside_tolerance`.
    """
    assert fit.surface is not None
    start, end = capsule_endpoints(fit.bind_transform[None], np.array([fit.spine_length]))
    where = fit.surface.points(points)
    dist = point_segment_distances(where[None], start, end)
    inside, p50, p90, mx = (float(v[0]) for v in _outside_rows(
        np.asarray(dist, dtype=np.float64), fit.radius, tolerance))
    return Outside(inside, p50, p90, mx, fit.radius)


@dataclass(frozen=True)
class QASampling:
    """How much of the animation work QA samples (see the module docstring, *Sampling*).

    The defaults keep QA within a fixed cost per part whatever the mesh size; the figures of
    the shared rigs stay within 1 % of :meth:`full` (``bench/bench_scale.py --sampling``).
    """

    vertices_per_part: int = 2048
    """Member vertices per part skinned on every sampled frame to choose the part's worst
    frame of each clip (an even stride through the part's vertices); 0: all of them."""
    exact_vertex_frames: int = 4_000_000
    """Vertex-frames allowed for measuring each sampled part on its chosen frames over all
    its member vertices; beyond it an even share of them is used; 0: no limit."""
    surface_triangles: int = CLUSTER_TRIANGLES
    """A mesh with more triangles is vertex-clustered at a sixteenth of the voxel pitch
    (:func:`cluster_vertices`) before its surface is voxelized (a 600k-vertex mesh has dozens
    of triangles per voxel); 0: never."""

    @classmethod
    def full(cls) -> QASampling:
        """No sampling: every member vertex on every sampled frame, every triangle's full
        surface lattice (the reference)."""
        return cls(vertices_per_part=0, exact_vertex_frames=0, surface_triangles=0)


@dataclass
class SamplingUsed:
    """What the animation figures were computed from (the report's ``qa.sampling``)."""

    vertices_per_part: int
    """:attr:`QASampling.vertices_per_part` (0: all)."""
    parts: int
    """Parts with member vertices."""
    member_vertices: int
    """Member vertices summed over those parts."""
    selection_vertices: int
    """Of them, skinned on every sampled frame to choose each part's worst frame."""
    frames: int
    """Frames of all clips."""
    sampled_frames: int
    """Frames sampled over all clips (:attr:`QAThresholds.frames_per_clip`, ``max_frames``)."""
    vertex_frames_full: int
    """Member vertices x sampled frames: the skinning of the full computation."""
    vertex_frames_skinned: int = 0
    """Vertex-frames measured (the selection on every frame, then the chosen ones); members
    bound to their capsule's joint alone are measured without skinning (module docstring)."""
    exact_vertices: int = 0
    """Vertex-frames measured again (float64, all members) on each part's candidate frames."""
    exact: bool = True
    """Every reported figure was measured on all member vertices of its frame (only the
    choice of the worst frame was sampled); ``False`` when the budget cut that too."""

    @property
    def sampled(self) -> bool:
        return self.selection_vertices < self.member_vertices


@dataclass
class QAResult:
    settings: QASettings
    parts: list[PartQA]
    overlaps: list[Overlap]
    """Non-adjacent pairs overlapping at bind pose, deepest (relative) first."""
    clips: list[ClipQA]
    symmetry: list[Symmetry]
    missing: list[MissingPart]
    volume: VolumeQA | None
    issues: list[Issue]
    plausibility: Plausibility | None = None
    """Size, orientation and spine of the character (:func:`plausibility`)."""
    sampling: SamplingUsed | None = None
    """What the animation figures were computed from (``None``: no animation figures)."""

    @property
    def severities(self) -> dict[str, SeverityName]:
        return {p.part: p.severity for p in self.parts}

    @property
    def severity(self) -> SeverityName:
        ranks: dict[SeverityName, int] = {"ok": 0, "warning": 1, "error": 2}
        worst: SeverityName = "ok"
        for item in self.issues:
            name: SeverityName = "ok" if item.severity is Severity.INFO else (
                "warning" if item.severity is Severity.WARNING else "error")
            if ranks[name] > ranks[worst]:
                worst = name
        for p in self.parts:
            if ranks[p.severity] > ranks[worst]:
                worst = p.severity
        return worst


# --------------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------------


def _outside_rows(dist: NDArray[np.floating], radius: float, tolerance: float,
                  slack: float | NDArray[np.floating] = 0.0) -> tuple[NDArray[np.float64], ...]:
    """Per row of (f, m) distances: inside fraction, outside p50, p90, max (rig units).

    A distance counts as inside up to ``radius * (1 + tolerance) + slack`` (``slack``: the
    rounding of the skinning, so vertices exactly on the surface stay inside; one value or
    one per row)."""
    m = dist.shape[1]
    # Only five order statistics are read: a partial sort (linear) instead of a full one.
    ranks = sorted({math.floor((m - 1) * 0.5), min(math.floor((m - 1) * 0.5) + 1, m - 1),
                    math.floor((m - 1) * 0.9), min(math.floor((m - 1) * 0.9) + 1, m - 1), m - 1})
    d = np.partition(dist, ranks, axis=1)
    limit = radius * (1.0 + tolerance) + np.asarray(slack, dtype=np.float64).reshape(-1, 1)
    inside = (d <= limit).sum(axis=1) / m  # (float32 distances compare exactly as float64)
    # Only the order statistics in float64 (the values the whole converted array held).
    column = {r: n for n, r in enumerate(ranks)}
    out = np.maximum(d[:, ranks].astype(np.float64) - radius, 0.0)

    def pct(q: float) -> NDArray[np.float64]:
        h = (m - 1) * q
        lo = math.floor(h)
        hi = min(lo + 1, m - 1)
        a, b = out[:, column[lo]], out[:, column[hi]]
        return np.asarray(a + (h - lo) * (b - a), dtype=np.float64)

    return inside, pct(0.5), pct(0.9), out[:, column[m - 1]]


def _outside_rows_with(per_frame: NDArray[np.floating] | None, still: NDArray[np.floating],
                       frames: int, radius: float, tolerance: float,
                       slack: float | NDArray[np.floating]) -> tuple[NDArray[np.float64], ...]:
    """:func:`_outside_rows` of ``frames`` rows of distances: ``per_frame`` (frames, m)
    (``None``: none) and ``still``, (frames, s) or (s,) when the same on every row. Without
    ``per_frame``, with a one-dimensional ``still`` and one slack, one row is measured for
    all."""
    fixed = np.asarray(still, dtype=np.float64)
    dist: NDArray[np.floating]
    if per_frame is None:
        if fixed.ndim == 1 and (np.ndim(slack) == 0 or np.ptp(np.asarray(slack)) == 0):
            one = float(np.max(slack))
            return tuple(np.repeat(row, frames) for row in _outside_rows(
                fixed[None], radius, tolerance, one))
        dist = np.zeros((frames, 0))
    else:
        dist = per_frame
    if fixed.shape[-1]:
        dist = np.concatenate([np.broadcast_to(fixed.astype(dist.dtype), (frames, fixed.shape[-1])),
                               dist], axis=1)
    return _outside_rows(dist, radius, tolerance, slack)


def _worst_key(o: Outside) -> tuple[int, int, float]:
    """Rank of a frame's figures, worst largest: p90, then max outside distance, then the
    smallest inside share, distances equal within 1e-9 radii counting as ties (rounding,
    ~1e-16 of the coordinates, must not choose among frames that tie, such as a rigid
    part's)."""
    quantum = 1e-9 * o.radius if o.radius > 0 else 1e-300
    return round(o.p90 / quantum), round(o.max / quantum), -o.inside_fraction


def _severity_name(sev: Severity | None) -> SeverityName:
    if sev is Severity.ERROR:
        return "error"
    if sev is Severity.WARNING:
        return "warning"
    return "ok"


def evaluate(rig: Rig, fits: Sequence[CapsuleFit], settings: QASettings | None = None, *,
             animations: Sequence[Animation] | None = None,
             requested: Sequence[str] = (), required: Sequence[str] = (),
             missing_reasons: Mapping[str, str] | None = None,
             inside_tolerance: float = 1e-9, volume: bool = True,
             sampling: QASampling | None = None) -> QAResult:
    """Every QA metric of a fitted character, and the ``QA_`` issues its thresholds raise.

    Parameters
    ----------
    rig : Rig
    fits : sequence of CapsuleFit
        With ``member_vertices`` (``FitOptions.keep_members``) for the animation figures; a
        fit without them gets bind figures only.
    settings : QASettings, optional
    animations : sequence of Animation, optional
        The clips as stored (default: :func:`~worker.core.precision.stored_animations`).
    requested : sequence of str
        Parts the profile asked for (after overrides; deleted parts left out).
    required : sequence of str
        Required parts of the character type (not deleted by overrides).
    missing_reasons : mapping, optional
        Part -> the code of the issue that explains why it has no collider.
    inside_tolerance : float
        As :attr:`FitOptions.inside_tolerance`.
    volume : bool
        Measure the mesh volume.
    sampling : QASampling, optional
        How much of the animation work is sampled (default :class:`QASampling`;
        :meth:`QASampling.full` for none).

    Returns
    -------
    QAResult
        Issue pointers are ``part <name>`` (two parts: ``part A, part B``).
    """
    with single_thread_blas():
        return _evaluate(rig, fits, settings, animations=animations, requested=requested,
                         required=required, missing_reasons=missing_reasons,
                         inside_tolerance=inside_tolerance, volume=volume, sampling=sampling)


def _evaluate(rig: Rig, fits: Sequence[CapsuleFit], settings: QASettings | None = None, *,
              animations: Sequence[Animation] | None = None,
              requested: Sequence[str] = (), required: Sequence[str] = (),
              missing_reasons: Mapping[str, str] | None = None,
              inside_tolerance: float = 1e-9, volume: bool = True,
              sampling: QASampling | None = None) -> QAResult:
    """The body of :func:`evaluate`."""
    from worker.core.precision import stored_animations

    cfg = settings or QASettings()
    base = cfg.base
    bind_points = [m.bind_points() for m in rig.meshes]  # once: QA's steps all need them
    all_points = np.concatenate(bind_points) if bind_points else np.zeros((0, 3))
    names = [f.part for f in fits]
    radii = np.array([f.radius for f in fits], dtype=np.float64)
    lengths = np.array([f.spine_length for f in fits], dtype=np.float64)
    parents = np.asarray(rig.skeleton.parents)
    issues: list[Issue] = []
    concerns: dict[str, list[Issue]] = {n: list(f.issues) for n, f in zip(names, fits, strict=True)}

    def add(item: Issue, *parts: str) -> None:
        issues.append(item)
        for p in parts:
            concerns.setdefault(p, []).append(item)

    # --- bind pose: coverage ----------------------------------------------------------------
    parts: list[PartQA] = []
    for f in fits:
        bind = (Outside(f.inside_fraction, f.outside_p50, f.outside_p90, f.outside_max, f.radius)
                if f.surface is None else surface_outside(f, all_points, inside_tolerance))
        parts.append(PartQA(f.part, f.vertex_count, bind, None,
                            surface_samples=None if f.surface is None else len(f.surface)))
        lim = cfg.of(f.part)
        pointer = f"part {f.part}"
        if bind.inside_fraction < lim.miss_inside_fraction_max and \
                bind.p50_rel > lim.miss_outside_p50_rel_min:
            add(issue("QA_CAPSULE_MISSES_PART", pointer, part=f.part,
                      inside=f"{bind.inside_fraction:.0%}", p50_rel=f"{bind.p50_rel:.2f}"), f.part)
            continue
        if bind.inside_fraction < lim.inside_fraction_min:
            add(issue("QA_LOW_COVERAGE", pointer, part=f.part, inside=f"{bind.inside_fraction:.0%}",
                      minimum=f"{lim.inside_fraction_min:.0%}"), f.part)
        if bind.p90_rel > lim.outside_p90_rel_max:
            add(issue("QA_OUTSIDE_FAR", pointer, part=f.part, p90_rel=f"{bind.p90_rel:.2f}",
                      maximum=f"{lim.outside_p90_rel_max:g}"), f.part)

    # --- bind pose: overlaps ----------------------------------------------------------------
    pairs = non_adjacent_pairs(fits, parents) if fits else np.zeros((0, 2), dtype=np.int64)
    overlaps: list[Overlap] = []
    if len(fits) and len(pairs):
        placements = np.stack([f.bind_transform for f in fits])
        start, end = capsule_endpoints(placements, lengths)
        depth, rel = overlap_depths(start, end, radii, pairs)
        for q in np.argsort(-rel, kind="stable"):
            if depth[q] <= 0:
                break
            i, k = (int(x) for x in pairs[q])
            ov = Overlap(names[i], names[k], float(depth[q]), float(rel[q]))
            overlaps.append(ov)
            for me in (i, k):
                if parts[me].bind_overlap is None:
                    other = names[k] if me == i else names[i]
                    parts[me].bind_overlap = Overlap(names[me], other, ov.depth, ov.rel)
            limit = max(cfg.of(names[i]).overlap_rel_max, cfg.of(names[k]).overlap_rel_max)
            if ov.rel > limit:
                add(issue("QA_OVERLAP", f"part {names[i]}, part {names[k]}", part=names[i],
                          other=names[k], depth_rel=f"{ov.rel:.2f}", maximum=f"{limit:g}"),
                    *_blamed(names[i], names[k], radii[i], radii[k]))

    # --- animation ----------------------------------------------------------------------------
    clips: list[ClipQA] = []
    anims = list(stored_animations(rig) if animations is None else animations)
    with_members = [i for i, f in enumerate(fits) if f.member_vertices is not None
                    and len(f.member_vertices)]
    used: SamplingUsed | None = None
    if anims and fits:
        clips, used = _animation_qa(rig, fits, anims, cfg, pairs, with_members, inside_tolerance,
                                    sampling or QASampling(), all_points)
        anim_overlap: dict[tuple[str, str], Overlap] = {}
        for clip in clips:
            for cp in clip.parts:
                pq = parts[names.index(cp.part)]
                if pq.animation is None or _worst_key(cp.outside) > _worst_key(
                        pq.animation.outside):
                    pq.animation, pq.animation_clip = cp, clip.name
        for pq in parts:
            if pq.animation is None:
                continue
            lim = cfg.of(pq.part)
            growth = pq.animation.outside.p90_rel - pq.bind.p90_rel
            if growth > lim.animation_outside_growth_max:
                add(issue("QA_ANIMATION_OUTSIDE", f"part {pq.part}", part=pq.part,
                          clip=pq.animation_clip, frame=f"{pq.animation.frame:g}",
                          p90_rel=f"{pq.animation.outside.p90_rel:.2f}",
                          bind_p90_rel=f"{pq.bind.p90_rel:.2f}",
                          maximum=f"{lim.animation_outside_growth_max:g}"), pq.part)
        for clip in clips:
            for ov in clip.overlaps:
                key = (ov.a, ov.b)
                if key not in anim_overlap or ov.rel > anim_overlap[key].rel:
                    anim_overlap[key] = ov
        at_bind = {(i.args["part"], i.args["other"]) for i in issues if i.code == "QA_OVERLAP"}
        for (a, b), ov in sorted(anim_overlap.items(), key=lambda kv: -kv[1].rel):
            limit = max(cfg.of(a).animation_overlap_rel_max, cfg.of(b).animation_overlap_rel_max)
            if ov.rel > limit and (a, b) not in at_bind:
                add(issue("QA_ANIMATION_OVERLAP", f"part {a}, part {b}", part=a, other=b,
                          clip=ov.clip, frame=f"{ov.frame:g}", depth_rel=f"{ov.rel:.2f}",
                          maximum=f"{limit:g}"),
                    *_blamed(a, b, radii[names.index(a)], radii[names.index(b)]))

    # --- symmetry -----------------------------------------------------------------------------
    symmetry: list[Symmetry] = []
    asymmetric: list[tuple[Issue, str, str]] = []  # blamed at the end (see below)
    by_name = {f.part: f for f in fits}
    for f in fits:
        twin = mirror_name(f.part)
        if twin is None or twin not in by_name or not is_left(f.part):
            continue
        g = by_name[twin]
        length_ratio = (None if f.spine_length == 0 and g.spine_length == 0 else
                        (f.spine_length / g.spine_length if g.spine_length > 0 else math.inf))
        sym = Symmetry(f.part, g.part, f.radius / g.radius, length_ratio)
        symmetry.append(sym)
        worst = max(_spread(sym.radius_ratio), _spread(sym.length_ratio))
        if worst > base.symmetry_ratio_max:
            item = issue("QA_ASYMMETRIC", f"part {f.part}, part {g.part}", part=f.part,
                         other=g.part, radius_ratio=f"{sym.radius_ratio:.3f}",
                         length_ratio="-" if length_ratio is None else f"{length_ratio:.3f}",
                         maximum=f"{base.symmetry_ratio_max:g}")
            add(item)
            asymmetric.append((item, f.part, g.part))

    # --- missing parts ------------------------------------------------------------------------
    missing: list[MissingPart] = []
    reasons = dict(missing_reasons or {})
    fitted = set(names)
    wanted = list(dict.fromkeys([*requested, *required]))
    for part in wanted:
        if part not in fitted:
            why = reasons.get(part) or ("not in the profile" if part not in requested
                                        else "no collider")
            missing.append(MissingPart(part, why, part in required))
    listed = {m.part for m in missing} | fitted | set(wanted)
    for f in fits:
        twin = mirror_name(f.part)
        if twin is not None and twin not in listed:
            listed.add(twin)
            missing.append(MissingPart(twin, f"mirror of {f.part} is not in the profile", False))
    for m in missing:
        add(issue("QA_MISSING_PART", f"part {m.part}", part=m.part, why=m.reason))

    # --- volume -------------------------------------------------------------------------------
    vol: VolumeQA | None = None
    if volume and fits and rig.meshes:
        start, end = capsule_endpoints(np.stack([f.bind_transform for f in fits]), lengths)
        solids = _solids(rig, start, end, radii, (sampling or QASampling()).surface_triangles,
                         bind_points)
        mv = solids.mesh
        vol = VolumeQA(float(capsule_volume(radii, lengths).sum()), solids.union, mv)
        if not mv.encloses:
            add(issue("QA_NO_ENCLOSED_VOLUME", "",
                      share=f"{mv.beyond_surface or 0.0:.1%}", minimum=f"{ENCLOSED_MIN:.0%}"))
        for pq, share in zip(parts, solids.outside, strict=True):
            pq.outside_mesh = share
            lim = cfg.of(pq.part)
            if share is not None and share > lim.capsule_outside_mesh_max and mv.encloses:
                add(issue("QA_CAPSULE_OUTSIDE_MESH", f"part {pq.part}", part=pq.part,
                          share=f"{share:.0%}", maximum=f"{lim.capsule_outside_mesh_max:.0%}"),
                    pq.part)
        if mv.method == "voxel":
            why = (f"{len(rig.meshes)} meshes (their union)" if len(rig.meshes) > 1
                   else f"mesh '{rig.meshes[0].name}' is not closed")
            add(issue("QA_VOLUME_ESTIMATED", "", why=why,
                      pitch=f"{mv.pitch * rig.meters_per_unit:.4g}"))
        if (mv.volume > 0 and mv.encloses
                and not base.volume_ratio_min <= vol.ratio <= base.volume_ratio_max):
            add(issue("QA_VOLUME_RATIO", "", ratio=f"{vol.ratio:.2f}",
                      minimum=f"{base.volume_ratio_min:g}", maximum=f"{base.volume_ratio_max:g}"))

    # --- plausibility: size, orientation, capsules against the body ------------------------
    figures, found = plausibility(rig, fits, cfg, all_points)
    for item, blamed in found:
        add(item, *([blamed] if blamed else []))

    # An asymmetric pair counts against the side that has other findings (its own problem
    # explains the difference), against both when neither or both have.
    for item, left, right in asymmetric:
        flagged = [p for p in (left, right)
                   if any(i.severity is not Severity.INFO for i in concerns.get(p, []))]
        for p in flagged if len(flagged) == 1 else (left, right):
            concerns.setdefault(p, []).append(item)

    for pq in parts:
        worst_sev = max((i.severity for i in concerns.get(pq.part, [])), key=lambda s: s.rank,
                        default=None)
        pq.severity = _severity_name(worst_sev)
        pq.codes = list(dict.fromkeys(i.code for i in concerns.get(pq.part, [])
                                      if i.severity is not Severity.INFO))
    return QAResult(cfg, parts, overlaps, clips, symmetry, missing, vol, issues, figures, used)


def _blamed(a: str, b: str, radius_a: float, radius_b: float) -> tuple[str, ...]:
    """The collider an overlap counts against: the larger one (a capsule swallowing a
    non-adjacent neighbour is usually the one that is too fat); both when the radii are
    within 5 % of each other."""
    if radius_a > 1.05 * radius_b:
        return (a,)
    if radius_b > 1.05 * radius_a:
        return (b,)
    return (a, b)


def _spread(ratio: float | None) -> float:
    """max(ratio, 1/ratio): how far a ratio is from 1, either way."""
    if ratio is None:
        return 1.0
    if ratio <= 0 or not math.isfinite(ratio):
        return math.inf
    return max(ratio, 1.0 / ratio)


def _distinct(vertices: NDArray[np.integer], count: int) -> NDArray[np.int64]:
    """Sorted distinct vertex indices (a mask, not a sort: linear in ``count``)."""
    mask = np.zeros(count, dtype=bool)
    mask[np.asarray(vertices, dtype=np.int64)] = True
    return np.flatnonzero(mask)


def _spread_sample(vertices: NDArray[np.int64], limit: int) -> NDArray[np.int64]:
    """At most ``limit`` of sorted ``vertices``, evenly spaced through them (first and last
    kept). Vertex order follows the mesh (rings, strips, patches), so an even stride through
    it is a spatially stratified sample of the part."""
    if limit <= 0 or len(vertices) <= limit:
        return vertices
    return vertices[np.unique(np.round(np.linspace(0, len(vertices) - 1, limit)).astype(np.int64))]


RIGID_MOTION_TOLERANCE = 1e-12
"""A joint's skinning matrix counts as a rigid motion when its 3 x 3 part is orthonormal
within this (largest entry of ``R^T R - I``): distances then change by at most 1.5 times this
share (float64 rotations from float64 data; float32 data is ~1e-7 off)."""
MAX_BLEND_JOINTS = 24
"""A part's float64 second pass uses :class:`BlendMatrix` (one product for all its frames)
when its vertices use at most this many joints, else :func:`skin_frame` frame by frame."""
FIRST_PASS_BLOCK = 1024
"""Vertices per :class:`BlendMatrix` block of the first pass (a body part's stretch of the
mesh: a few joints, where 8192 vertices span most of a 65-joint rig's)."""
FEW_BOUND_VERTICES = 64
"""Fewer members bound to the capsule's joint alone are skinned with the others (measuring
them apart, :func:`_rigid_distances`, costs more numpy calls than it saves)."""
SMALL_PART_VERTICES = 2048
"""Up to this many vertices the second pass blends each vertex's matrices for all its poses
at once (:func:`skin_poses`)."""


def _sole_joints(joint_indices: NDArray[np.integer], joint_weights: NDArray[np.floating]
                 ) -> NDArray[np.int64]:
    """(n,) per vertex the joint it is skinned to alone with weight exactly 1 (the other
    weights zero), ``-1`` for a blended vertex: LBS moves such a vertex by that joint's
    skinning matrix only."""
    w = np.asarray(joint_weights)
    idx = np.asarray(joint_indices, dtype=np.int64)
    one = w == 1.0
    # Exactly one non-zero weight, and it is 1 (a joint listed twice adds up: not alone).
    alone = one.any(axis=1) & (np.count_nonzero(w, axis=1) == 1)
    return np.asarray(np.where(alone, idx[np.arange(len(idx)), np.argmax(one, axis=1)], -1))


def _is_rigid_motion(skinning: NDArray[np.floating]) -> bool:
    """Whether every (4, 4) matrix of ``skinning`` (f, 4, 4) is a rotation and translation
    (within :data:`RIGID_MOTION_TOLERANCE`; a reflection keeps distances too)."""
    lin = np.asarray(skinning, dtype=np.float64)[:, :3, :3]
    if not np.isfinite(lin).all():
        return False
    gram = np.einsum("fki,fkj->fij", lin, lin) - np.eye(3)
    return bool(np.abs(gram).max(initial=0.0) <= RIGID_MOTION_TOLERANCE)


def _rigid_distances(points: NDArray[np.floating], start: NDArray[np.floating],
                     end: NDArray[np.floating], skinning: NDArray[np.floating]
                     ) -> NDArray[np.float64]:
    """Distances of vertices bound to a capsule's joint alone (weight 1) to the capsule's
    segment on each pose, without skinning them.

    Such a vertex and the segment move by the same affine map, the joint's skinning matrix:
    ``p' - a' = L (p - a)`` with ``L`` its 3 x 3 part, ``a`` the bind segment's start. So
    ``|p' - a'|^2 = q^T G q`` and ``(p' - a') . (b' - a') = q^T G e`` with ``q = p - a``,
    ``e = b - a``, ``G = L^T L``: six and three products per vertex and pose, the closed form
    of :func:`point_segment_distances` on them (exact for any ``L``, uniform or not).
    When every ``L`` is a rotation (:data:`RIGID_MOTION_TOLERANCE`) the bind distances hold
    on every pose and are returned once.

    Parameters
    ----------
    points : (s, 3) float
        Bind-pose points.
    start, end : (3,) float
        The capsule's bind segment.
    skinning : (f, 4, 4) float
        The joint's skinning matrix per pose.

    Returns
    -------
    distances : (s,) float64 when the same on every pose, else (f, s) float64
    """
    pts = np.asarray(points, dtype=np.float64)
    a = np.asarray(start, dtype=np.float64)
    if len(pts) == 0:
        return np.zeros(0)
    if _is_rigid_motion(skinning):
        return np.asarray(point_segment_distances(pts[None], a[None],
                                                  np.asarray(end, dtype=np.float64)[None])[0])
    lin = np.asarray(skinning, dtype=np.float64)[:, :3, :3]
    gram = np.einsum("fki,fkj->fij", lin, lin)  # (f, 3, 3)
    e = np.asarray(end, dtype=np.float64) - a
    ge = gram @ e  # (f, 3)
    length2 = ge @ e  # (f,)
    q = pts - a
    x, y, z = q[:, 0], q[:, 1], q[:, 2]
    quad = np.stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z], axis=1)
    coef = np.stack([gram[:, 0, 0], gram[:, 1, 1], gram[:, 2, 2], gram[:, 0, 1], gram[:, 0, 2],
                     gram[:, 1, 2]], axis=0)  # (6, f)
    d2 = (quad @ coef).T  # (f, s): |p' - a'|^2
    s2 = 2 * (ge @ q.T)  # (f, s): 2 (p' - a') . (b' - a')
    t = s2 * (0.5 / np.where(length2 > 0, length2, 1.0))[:, None]
    np.clip(t, 0.0, 1.0, out=t)
    s2 -= t * length2[:, None]
    s2 *= t
    d2 -= s2
    np.maximum(d2, 0, out=d2)
    return np.asarray(np.sqrt(d2, out=d2))


def _skin_exact(points: NDArray[np.floating], joint_indices: NDArray[np.integer],
                joint_weights: NDArray[np.floating], skinning: NDArray[np.floating]
                ) -> NDArray[np.float64]:
    """(f, n, 3) float64 skinning of a part's vertices for its few candidate poses
    ``skinning`` (f, j, 4, 4).

    A few thousand vertices: each vertex's blended matrix for all poses at once
    (:func:`skin_poses`; a :class:`BlendMatrix` costs more to build than to use here). More:
    one :class:`BlendMatrix` product when they use few joints (:data:`MAX_BLEND_JOINTS`),
    else sparse, frame by frame (cost ``n * k`` whatever the joints).
    """
    frames = len(skinning)
    if len(points) == 0:
        return np.zeros((frames, 0, 3))
    if len(points) <= SMALL_PART_VERTICES:
        return skin_poses(points, joint_indices, joint_weights, skinning)
    wts = np.asarray(joint_weights)
    if len(np.unique(np.asarray(joint_indices)[wts > 0])) <= MAX_BLEND_JOINTS:
        return np.asarray(BlendMatrix(points, joint_indices, joint_weights).skin(skinning),
                          dtype=np.float64)
    return np.stack([skin_frame(points, joint_indices, joint_weights, pose) for pose in skinning])


def _surface_rows(fit: CapsuleFit, points: NDArray[np.float64], idx: NDArray[np.integer],
                  wts: NDArray[np.floating], skinning: NDArray[np.float64],
                  start: NDArray[np.float64], end: NDArray[np.float64], tolerance: float
                  ) -> NDArray[np.float64]:
    """(4, f) inside share, outside p50, p90, max on every pose of a capsule measured over
    the points of :attr:`CapsuleFit.surface`: their faces' corners skinned (float64), each
    point the same barycentric combination of them as at bind, against the capsule's segment
    ``start -> end`` (f, 3) on each pose.

    A part measured so has few vertices (a sheet's corners), so every pose is exact."""
    cover = fit.surface
    assert cover is not None
    corners, where = np.unique(np.asarray(cover.corners), return_inverse=True)
    posed = skin_poses(points[corners], idx[corners], wts[corners], skinning)  # (f, c, 3)
    at = np.einsum("sk,fskc->fsc", cover.barycentric,
                   posed[:, where.reshape(cover.corners.shape)])
    dist = point_segment_distances(at, start, end)
    slack = 1e-12 * np.abs(posed).max(axis=(1, 2), initial=0.0)  # float64 rounding
    return np.stack(_outside_rows(np.asarray(dist, dtype=np.float64), float(fit.radius),
                                  tolerance, slack))


def _animation_qa(rig: Rig, fits: Sequence[CapsuleFit], anims: Sequence[Animation],
                  cfg: QASettings, pairs: NDArray[np.int64], with_members: list[int],
                  tolerance: float, sampling: QASampling, points: NDArray[np.float64]
                  ) -> tuple[list[ClipQA], SamplingUsed]:
    skel = rig.skeleton
    names = [f.part for f in fits]
    radii = np.array([f.radius for f in fits], dtype=np.float64)
    lengths = np.array([f.spine_length for f in fits], dtype=np.float64)
    vertex_count = sum(m.vertex_count for m in rig.meshes)
    # Parts measured over points on their faces have their own (small) pass, after this one.
    on_surface = [i for i in with_members if fits[i].surface is not None]
    all_members, with_members = with_members, [i for i in with_members
                                               if fits[i].surface is None]
    members = {i: _distinct(np.asarray(fits[i].member_vertices), vertex_count)
               for i in with_members}
    limit = int(sampling.vertices_per_part)
    chosen = {i: _spread_sample(m, limit) for i, m in members.items()}
    union = (_distinct(np.concatenate(list(chosen.values())), vertex_count) if chosen
             else np.zeros(0, dtype=np.int64))
    position = {i: np.searchsorted(union, m) for i, m in chosen.items()}
    inv_bind = tf.invert_affine(skel.bind_world)
    budget = frame_budget([a.frame_count for a in anims], int(cfg.base.frames_per_clip),
                          int(cfg.base.max_frames))
    samples = [sample_frames(anim.frame_count, count) for anim, count in zip(anims, budget,
                                                                             strict=True)]
    total = sum(len(sm) for sm in samples)
    used = SamplingUsed(
        vertices_per_part=limit, parts=len(members),
        member_vertices=sum(len(m) for m in members.values()),
        selection_vertices=sum(len(m) for m in chosen.values()),
        frames=sum(a.frame_count for a in anims), sampled_frames=total,
        vertex_frames_full=sum(len(m) for m in members.values()) * total)
    if total == 0:
        return [], used
    idx, wts = concatenate_influences([(m.joint_indices, m.joint_weights) for m in rig.meshes])
    surface_rows: dict[int, NDArray[np.float64]] = {}
    sole = _sole_joints(idx, wts)
    size = float(np.abs(points).max(initial=0.0))  # the rounding scale of bind coordinates
    # A normal-size rig whose parts are all ranked on all their members is skinned in
    # float64 (a few hundred thousand vertex-frames): its figures are then exact on every
    # sampled frame and there is no second pass; otherwise float32 halves the first pass
    # and the second pass makes the figures exact.
    exact_first = len(union) * total <= FLOAT64_VERTEX_FRAMES and all(
        len(chosen[i]) == len(members[i]) for i in with_members)
    complete = {i for i in with_members if exact_first and len(chosen[i]) == len(members[i])}
    clip_of = np.concatenate([np.full(len(sm), c) for c, sm in enumerate(samples)])
    # Poses of every sampled frame of every clip, then the vertex work in a few big batches
    # (fewer, larger numpy calls than clip by clip), at most ~4M skinned floats at a time.
    # (One hierarchy walk for the sampled frames of all clips, not one per clip.)
    world = tf.world_from_local(np.concatenate([
        anim.local_matrices(sm.tolist()) for anim, sm in zip(anims, samples, strict=True)
        if len(sm)]), skel.parents)
    start, end = capsule_endpoints(collider_transforms(rig, fits, world), lengths)
    bind_start, bind_end = capsule_endpoints(np.stack([f.bind_transform for f in fits]), lengths)
    skinning = world @ inv_bind  # once: both passes read it (the second, each part's rows)
    # float64 first pass: a member bound rigidly to its capsule's joint (see the second pass)
    # keeps its bind distance on every frame, only the others are skinned. (The float32
    # pass skins them all: its noise, not the exact distance, is what its ranking tolerates.)
    moving, still = dict(chosen), {i: np.zeros(0) for i in with_members}
    if exact_first:
        for i in with_members:
            head = int(fits[i].head)
            rigid = sole[chosen[i]] == head
            if np.count_nonzero(rigid) < FEW_BOUND_VERTICES:
                rigid[:] = False
            moving[i] = chosen[i][~rigid]
            still[i] = _rigid_distances(points[chosen[i][rigid]], bind_start[i], bind_end[i],
                                        skinning[:, head])
    skin_set = (_distinct(np.concatenate(list(moving.values())), vertex_count) if moving
                else np.zeros(0, dtype=np.int64))
    position = {i: np.searchsorted(skin_set, m) for i, m in moving.items()}
    still_size = size if any(len(still[i]) for i in with_members) else 0.0
    blend = (BlendMatrix(points[skin_set], idx[skin_set], wts[skin_set],
                         dtype=np.float64 if exact_first else np.float32,
                         block=FIRST_PASS_BLOCK)
             if len(skin_set) else None)
    figures = {i: np.zeros((4, total)) for i in with_members}  # inside, p50, p90, max
    if len(union):
        step = max(1, (1 << 22) // max(3 * len(skin_set), 1))
        for lo in range(0, total, step):
            hi = min(lo + step, total)
            skinned = (blend.skin_columns(skinning[lo:hi]) if blend is not None
                       else np.zeros((0, 3, hi - lo)))
            # Rounding of the skinned points: float32 ~1e-7 of their magnitude (16 ulps here),
            # float64 well inside inside_tolerance's reach.
            slack = (1e-12 if exact_first else 1e-6) * max(
                float(np.abs(skinned).max(initial=0.0)), still_size)
            for i in with_members:
                dist = (_column_distances(skinned[position[i]], start[lo:hi, i], end[lo:hi, i])
                        if len(moving[i]) else None)
                fixed = still[i] if still[i].ndim == 1 else still[i][lo:hi]
                figures[i][:, lo:hi] = np.stack(_outside_rows_with(
                    dist, fixed, hi - lo, float(radii[i]), tolerance, slack))
    used.vertex_frames_skinned = len(union) * total
    for i in on_surface:
        surface_rows[i] = _surface_rows(fits[i], points, idx, wts, skinning, start[:, i],
                                        end[:, i], tolerance)
        corners = np.unique(np.asarray(fits[i].surface.corners))  # type: ignore[union-attr]
        used.vertex_frames_skinned += len(corners) * total
    # A part's worst frame of each clip is chosen among the CANDIDATE_FRAMES worst on its
    # sample (float32), each measured again in float64 on every member vertex (or, over the
    # budget, on an even share of them): the reported figures are those of a real frame,
    # exact, and only the short list of frames comes from the sample. (Also for parts not
    # sampled: float32 noise must not pick among tied frames -- a rigid limb's frames tie --
    # nor decide which vertices on the capsule's surface count as inside.) A complete part
    # (float64 on all its members already) is ranked on its own figures, ties at 1e-9 radii.
    worst_rows: dict[tuple[int, int], int] = {}
    candidates: dict[tuple[int, int], list[int]] = {}
    # Worst first: p90, then max, then the smallest inside share; equal within the float32
    # noise of the skinning (1e-4 radii) counts as a tie. All parts of a clip in one lexsort
    # (row by row, stable).
    stacked = np.stack([figures[i] for i in with_members]) if with_members else np.zeros((0, 4, total))
    quanta = np.array([(1e-9 if i in complete else 1e-4) * float(radii[i])
                       for i in with_members])[:, None]
    for c in range(len(anims)):
        rows = np.nonzero(clip_of == c)[0]
        if len(rows) == 0 or not with_members:
            continue
        inside, _, p90, mx = (stacked[:, k][:, rows] for k in range(4))
        order = np.lexsort((inside, -np.round(mx / quanta), -np.round(p90 / quanta)), axis=-1)
        for n, i in enumerate(with_members):
            ranked = order[n]
            worst_rows[c, i] = int(rows[int(ranked[0])])
            if i not in complete:
                candidates[c, i] = [int(rows[int(r)]) for r in ranked[:CANDIDATE_FRAMES]]
    wanted = sum(len(members[i]) * len(rows) for (_, i), rows in candidates.items())
    share = 1.0 if sampling.exact_vertex_frames <= 0 or wanted <= sampling.exact_vertex_frames \
        else sampling.exact_vertex_frames / wanted
    exact_at: dict[tuple[int, int], NDArray[np.float64]] = {}
    # All candidate frames of a part (of every clip) in one float64 skinning product (only
    # the joints its vertices use) and one pass of distances and order statistics.
    for i in with_members:
        keys_of = [(c, rows_of) for (c, k), rows_of in candidates.items() if k == i]
        if not keys_of:
            continue
        rows_all = [row for _, rows_of in keys_of for row in rows_of]
        verts = _spread_sample(members[i], max(len(chosen[i]), int(share * len(members[i]))))
        poses = skinning[rows_all]
        head = int(fits[i].head)
        # A vertex bound to the capsule's own joint alone (weight 1) moves with the capsule:
        # its distances need no skinning (_rigid_distances).
        rigid = sole[verts] == head
        if np.count_nonzero(rigid) < FEW_BOUND_VERTICES:  # not worth the extra numpy calls
            rigid[:] = False
        shifted, bound = verts[~rigid], verts[rigid]
        posed = _skin_exact(points[shifted], idx[shifted], wts[shifted], poses)
        # float64 rounding of the skinned points, well inside inside_tolerance's reach (the
        # rigid vertices' distances: of their bind coordinates).
        slack = 1e-12 * np.maximum(np.abs(posed).max(axis=(1, 2), initial=0.0),
                                   size if len(bound) else 0.0)
        dist = (point_segment_distances(posed, start[rows_all, i], end[rows_all, i])
                if len(shifted) else None)
        got_all = np.stack(_outside_rows_with(
            dist, _rigid_distances(points[bound], bind_start[i], bind_end[i], poses[:, head]),
            len(rows_all), float(radii[i]), tolerance, slack), axis=1)
        used.vertex_frames_skinned += len(verts) * len(rows_all)
        used.exact_vertices += len(verts) * len(rows_all)
        quantum = 1e-9 * float(radii[i])  # float64: ties are ties
        n = 0
        for c, rows_of in keys_of:
            best: tuple[float, float, float] | None = None
            for row in rows_of:
                got = got_all[n]
                n += 1
                key = (round(float(got[2]) / quantum), round(float(got[3]) / quantum),
                       -float(got[0]))
                if best is None or key > best:
                    best = key
                    exact_at[c, i] = got
                    worst_rows[c, i] = row
    used.exact = share >= 1.0
    depth, rel = (overlap_depths(start, end, radii, pairs) if len(pairs)
                  else (np.zeros((total, 0)), np.zeros((total, 0))))
    out: list[ClipQA] = []
    for c, (anim, sm) in enumerate(zip(anims, samples, strict=True)):
        if len(sm) == 0:
            continue
        rows = np.nonzero(clip_of == c)[0]
        frames = [float(anim.start_frame + k) for k in sm]
        clip_parts: list[ClipPart] = []
        for i in all_members:
            if i in surface_rows:  # exact on every sampled frame: its worst one
                got = surface_rows[i][:, rows]
                quantum = 1e-9 * float(radii[i]) if radii[i] > 0 else 1e-300
                order = np.lexsort((got[0], -np.round(got[3] / quantum),
                                    -np.round(got[2] / quantum)))
                row = int(rows[int(order[0])])
                inside, p50, p90, mx = surface_rows[i][:, row]
            else:
                row = worst_rows[c, i]
                inside, p50, p90, mx = exact_at.get((c, i), figures[i][:, row])
            clip_parts.append(ClipPart(names[i], frames[row - int(rows[0])], Outside(
                float(inside), float(p50), float(p90), float(mx), float(radii[i]))))
        clip_pairs: list[Overlap] = []
        if len(pairs):
            best_frame = np.argmax(rel[rows], axis=0)
            span = np.arange(len(pairs))
            deepest, deepest_rel = depth[rows[best_frame], span], rel[rows[best_frame], span]
            for q in np.flatnonzero(deepest > 0).tolist():
                i, k = (int(x) for x in pairs[q])
                clip_pairs.append(Overlap(names[i], names[k], float(deepest[q]),
                                          float(deepest_rel[q]), anim.name,
                                          frames[int(best_frame[q])]))
        clip_pairs.sort(key=lambda o: -o.rel)
        out.append(ClipQA(anim.name, anim.frame_count, frames, clip_parts, clip_pairs))
    return out, used
