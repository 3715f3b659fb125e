"""What QA measured: the dataclasses of :class:`QAResult` (rig units)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from worker.core.qa.settings import QASettings
from worker.core.qa.volume import MeshVolume
from worker.issues import Issue, Severity

SeverityName = Literal["ok", "warning", "error"]

AXIS_INDEX = {"X": 0, "Y": 1, "Z": 2}
"""Rig axis name -> coordinate index."""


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
        """Median outside distance / radius."""
        return self.p50 / self.radius

    @property
    def p90_rel(self) -> float:
        """90th-percentile outside distance / radius."""
        return self.p90 / self.radius

    @property
    def max_rel(self) -> float:
        """Largest outside distance / radius."""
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
class ClipResult:
    """QA of one clip: the frames sampled, each part's worst one, the overlaps."""

    name: str
    frame_count: int
    sampled_frames: list[float]
    parts: list[ClipPart]
    overlaps: list[Overlap]
    """Non-adjacent pairs that overlap on some sampled frame (each at its deepest frame),
    deepest (relative) first."""

    @property
    def worst_overlap(self) -> Overlap | None:
        """The deepest overlap of the clip (relative); None when no pair overlaps."""
        return self.overlaps[0] if self.overlaps else None


@dataclass
class Symmetry:
    """How a mirrored pair of capsules compares (``left``, ``right``: part names)."""

    left: str
    right: str
    radius_ratio: float
    """Left radius / right radius."""
    length_ratio: float | None
    """Left / right segment length; ``None`` when both are spheres."""


@dataclass
class MissingPart:
    """A part that got no collider: one the profile asks for or the character type requires,
    or the mirror twin of a fitted part."""

    part: str
    reason: str
    """The code of the issue that explains it, or a short text."""
    required: bool


@dataclass
class VolumeResult:
    """How much of the mesh's volume the capsules fill, rig units cubed."""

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
    """Everything QA measured about one collider, and its verdict (``severity``, the codes of
    the warnings and errors about it)."""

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
    """Vertex-frames measured (the selection on every sampled pose, then the chosen ones;
    frames of one pose, a still clip's, are measured once); members bound to their capsule's
    joint alone are measured without skinning (module docstring)."""
    exact_vertices: int = 0
    """Vertex-frames measured again (float64, all members) on each part's candidate frames."""
    exact: bool = True
    """Every reported figure was measured on all member vertices of its frame (only the
    choice of the worst frame was sampled); ``False`` when the budget cut that too."""

    @property
    def sampled(self) -> bool:
        """Whether the worst frames were chosen on a sample of the member vertices."""
        return self.selection_vertices < self.member_vertices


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
        """The largest extent: the character's size."""
        return max(self.extents)

    @property
    def up_extent(self) -> float:
        """The extent along the up axis: the character's height when it stands."""
        return self.extents[AXIS_INDEX[self.up_axis]]

    @property
    def horizontal_extent(self) -> float:
        """The largest extent across the up axis."""
        return max(e for a, e in enumerate(self.extents) if a != AXIS_INDEX[self.up_axis])


@dataclass
class QAResult:
    """The fit-quality check of one character (:func:`evaluate`): per part, per clip,
    symmetry, missing parts, volume, plausibility, and the issues raised."""

    settings: QASettings
    parts: list[PartQA]
    overlaps: list[Overlap]
    """Non-adjacent pairs overlapping at bind pose, deepest (relative) first."""
    clips: list[ClipResult]
    symmetry: list[Symmetry]
    missing: list[MissingPart]
    volume: VolumeResult | None
    issues: list[Issue]
    plausibility: Plausibility | None = None
    """Size, orientation and spine of the character (:func:`plausibility`)."""
    sampling: SamplingUsed | None = None
    """What the animation figures were computed from (``None``: no animation figures)."""

    @property
    def severities(self) -> dict[str, SeverityName]:
        """Part name -> the worst severity of its collider."""
        return {p.part: p.severity for p in self.parts}

    @property
    def severity(self) -> SeverityName:
        """The worst severity of the character: of its issues (info counts as ok) and of every
        part."""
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
