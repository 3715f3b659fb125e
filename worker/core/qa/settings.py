"""QA thresholds (profile ``# qa.`` lines), per-part settings and how much of the animation
work QA samples."""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields, replace

CLUSTER_TRIANGLES = 200_000
"""Meshes with more triangles are vertex-clustered (:func:`cluster_vertices`) at a sixteenth of
the voxel pitch before their surface is voxelized (:attr:`QASampling.surface_triangles`)."""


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
