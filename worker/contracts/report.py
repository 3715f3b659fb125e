"""The fit report (``report.json``, ``FitReport.1``) and its blocks, as pydantic models.

Each versioned model carries ``schema_version`` (``"<Name>.<n>"``, OpenTimelineIO style); the
JSON Schema files in ``schemas/`` are generated from these models
(:mod:`worker.contracts.export`, ``capfit schemas``) and a test fails when the committed files
drift from the code.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from worker.contracts.issue import IssueModel

REPORT_SCHEMA = "FitReport.1"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


# --------------------------------------------------------------------------------------------
# Fit quality (worker/core/qa.py): all optional, so reports without QA stay valid
# --------------------------------------------------------------------------------------------

QASeverity = Literal["ok", "warning", "error"]


class OutsideQA(_Model):
    """How well member vertices are covered by a capsule. Outside distance of a vertex:
    max(distance to the segment - radius, 0); ``_rel`` figures are divided by the radius."""

    inside_fraction: float = Field(description="Share of member vertices inside the capsule")
    outside_p50_m: float
    outside_p90_m: float
    outside_max_m: float
    outside_p50_rel: float = Field(description="Outside p50 / radius")
    outside_p90_rel: float
    outside_max_rel: float


class FrameOutsideQA(OutsideQA):
    """The worst sampled frame of a clip for one collider (largest p90, then max)."""

    clip: str
    frame: float = Field(description="The clip's own frame number (start frame + sample index)")


class OverlapQA(_Model):
    """Two non-adjacent colliders overlapping: r_a + r_b - distance between their segments.
    Non-adjacent: no joint of one part's chain (head, joints between, tail, merged bones)
    equals, is the parent of or is a child of a joint of the other's."""

    part: str
    other: str
    depth_m: float = Field(description="Positive: overlapping")
    depth_rel: float = Field(description="depth / the smaller radius")
    clip: str | None = Field(None, description="None: bind pose")
    frame: float | None = None


class ColliderQA(_Model):
    """Per-collider QA block (``colliders[].qa``)."""

    severity: QASeverity = Field(description="Worst severity of the issues about this collider")
    codes: list[str] = Field(default_factory=list,
                             description="Codes of the warnings/errors about this collider")
    vertex_count: int = Field(description="Member vertices")
    surface_samples: int | None = Field(
        None, description="The coverage figures (bind and animation) are over this many points "
                          "on the part's own faces, not over its member vertices (a strip of a "
                          "flat sheet, whose vertices are the sheet's corners: FIT_FLAT_SHEET_"
                          "STRIPS); None: over the member vertices")
    bind: OutsideQA = Field(description="At bind pose")
    outside_mesh_fraction: float | None = Field(
        None, description="Share of the capsule's volume outside the mesh solid at bind pose "
                          "(voxel estimate; None when not measured)")
    bind_overlap: OverlapQA | None = Field(
        None, description="Deepest overlap with a non-adjacent collider at bind pose")
    animation: FrameOutsideQA | None = Field(
        None, description="Worst sampled frame over all clips (skinned vertices, moving capsule)")


class ClipColliderQA(FrameOutsideQA):
    part: str


class ClipQA(_Model):
    name: str
    frames: int = Field(description="Frames in the clip")
    sampled_frames: list[float] = Field(description="Frame numbers checked")
    colliders: list[ClipColliderQA] = Field(default_factory=list,
                                            description="Each collider's worst sampled frame")
    overlaps: list[OverlapQA] = Field(
        default_factory=list,
        description="Non-adjacent pairs overlapping on a sampled frame (each at its deepest), "
                    "deepest first")
    worst_overlap: OverlapQA | None = None


class SymmetryQA(_Model):
    left: str
    right: str
    radius_ratio: float = Field(description="Left radius / right radius")
    length_ratio: float | None = Field(None, description="Left / right segment length; "
                                       "None when both are spheres")


class MissingPartQA(_Model):
    part: str
    reason: str = Field(description="Code of the issue that explains it, or a short text")
    required: bool = Field(description="A required part of the character type")


class VolumeQA(_Model):
    colliders_m3: float = Field(description="Sum of capsule volumes (overlaps counted twice)")
    union_m3: float = Field(description="Volume of the union of the capsules (voxel grid)")
    mesh_m3: float = Field(description="Mesh solid volume at bind pose")
    ratio: float = Field(description="union_m3 / mesh_m3 (what QA_VOLUME_RATIO checks)")
    method: Literal["exact", "voxel"] = Field(
        description="exact: every mesh closed (trimesh); voxel: estimated on a voxel grid "
                    "because a mesh is open")
    voxel_pitch_m: float | None = None
    open_meshes: list[str] = Field(default_factory=list)
    encloses_volume: bool = Field(
        True, description="false for an open single-sided sheet (QA_NO_ENCLOSED_VOLUME): "
                          "outside shares and the ratio are not checked")


class SpineQA(_Model):
    hips: str = Field(description="Joint where the spine starts: the first deforming joint "
                                  "with three or more deforming children")
    chest: str = Field(description="Joint where it ends: the next such joint (or a leaf)")
    tilt_deg: float = Field(description="Angle between hips -> chest and the up axis "
                                        "(0 upright, 90 horizontal, 180 upside down)")
    limb_tilts_deg: list[float] = Field(
        default_factory=list, description="Per other child of the hips: angle between hips -> "
                                          "its farthest joint and the downward axis")


class BodyQA(_Model):
    """Plausibility figures of the character (QA_UNUSUAL_SIZE, QA_ORIENTATION)."""

    extents_m: list[float] = Field(description="Bind-pose mesh extent along the rig's X, Y, Z")
    size_m: float = Field(description="The largest extent")
    up_axis: str
    spine: SpineQA | None = Field(None, description="None: no joint with three children "
                                                    "(a chain, a grid): orientation not judged")
    lying: bool = Field(description="QA_ORIENTATION was raised")


class SamplingQA(_Model):
    """What the animation figures of ``qa.clips`` were computed from (worker/core/qa.py,
    QASampling): each part's worst frame of a clip is chosen on an even sample of its member
    vertices skinned on every sampled frame, then measured on all its member vertices."""

    vertices_per_part: int = Field(description="Most member vertices per part skinned on "
                                               "every sampled frame (0: all)")
    parts: int = Field(description="Parts with member vertices")
    member_vertices: int = Field(description="Member vertices summed over those parts")
    selection_vertices: int = Field(description="Of them, skinned on every sampled frame to "
                                                "choose each part's worst frame")
    frames: int = Field(description="Frames of all clips")
    sampled_frames: int = Field(description="Frames sampled over all clips")
    vertex_frames_full: int = Field(description="member_vertices x sampled_frames: the "
                                                "skinning of the full computation")
    vertex_frames_skinned: int = Field(description="Vertex-frames skinned")
    sampled: bool = Field(description="The worst frames were chosen on a sample")
    exact: bool = Field(description="Every reported figure was measured on all member "
                                    "vertices of its frame")


class QAReport(_Model):
    """Top-level QA block (``qa``): per clip, symmetry, missing parts, volume, severities."""

    severity: QASeverity = Field(description="Worst QA severity of the character")
    severities: dict[str, QASeverity] = Field(
        default_factory=dict, description="Part -> worst severity of its collider")
    thresholds: dict[str, float] = Field(default_factory=dict,
                                         description="Limits in force (profile-wide)")
    part_thresholds: dict[str, dict[str, float]] = Field(
        default_factory=dict, description="Per-part limits set by the profile")
    bind_overlaps: list[OverlapQA] = Field(
        default_factory=list, description="Non-adjacent pairs overlapping at bind pose, deepest first")
    clips: list[ClipQA] = Field(default_factory=list)
    symmetry: list[SymmetryQA] = Field(default_factory=list)
    missing_parts: list[MissingPartQA] = Field(default_factory=list)
    volume: VolumeQA | None = None
    body: BodyQA | None = None
    sampling: SamplingQA | None = Field(None, description="How the animation figures were "
                                                          "sampled (None: no animation)")


class ColliderReport(_Model):
    part: str
    head_joint: str = Field(description="Original name of the joint the collider is bound to")
    tail_joint: str
    prim_path: str
    radius: float = Field(description="Stage units")
    height: float = Field(description="UsdGeom Capsule height: the shaft, caps excluded; stage units")
    radius_m: float
    height_m: float
    center: tuple[float, float, float] = Field(description="Bind pose, stage units")
    axis: tuple[float, float, float] = Field(description="Unit vector head -> tail at bind pose")
    vertex_count: int = Field(description="Member vertices used for the fit (a strip of a "
                              "flat sheet: the corners of the faces it covers)")
    surface_samples: int | None = Field(
        None, description="inside_fraction and the outside figures are over this many points "
                          "on the part's own faces, not over its member vertices (a strip of a "
                          "flat sheet: FIT_FLAT_SHEET_STRIPS); None: over the member vertices")
    inside_fraction: float = Field(description="Share of member vertices inside the capsule")
    outside_p50: float = Field(description="Stage units; 0 for vertices inside")
    outside_p90: float
    outside_max: float
    outside_p50_m: float
    outside_p90_m: float
    outside_max_m: float
    membership: str
    radius_mode: str
    adjusted: bool = Field(False, description="An override or profile option changed the fit")
    split_of: str | None = Field(None, description="The part this capsule is one of several "
                                 "of: a flat part split across its width (FIT_FLAT_PART_SPLIT) "
                                 "or a flat sheet into strips (FIT_FLAT_SHEET_STRIPS)")
    qa: ColliderQA | None = Field(None, description="Fit-quality metrics and severity")


class ProfileReport(_Model):
    name: str
    path: str = ""
    character_type: str = ""
    reason: str = Field("", description="Why this profile was used (auto choice explained)")
    parts_requested: int = 0
    parts_fitted: int = 0


class InputReport(_Model):
    path: str
    sha256: str
    size_bytes: int
    format: str
    source_application: str = ""


class ClipReport(_Model):
    name: str
    fps: float
    frames: int
    prim_path: str = ""
    default: bool = Field(False, description="The default clip: the stage's time range, the "
                          "animationClip variant selected, the colliders' time samples")
    static: bool | None = Field(None, description="No joint moves in the clip (CLIP_STATIC)")
    motion: float | None = Field(None, description="Joint motion over the clip, in rig "
                                 "heights (worker/core/clips.py); the most motion is the "
                                 "default unless the file declares an active clip")


class StageReport(_Model):
    up_axis: Literal["Y", "Z"]
    meters_per_unit: float
    height: float = Field(description="Rig height at bind pose, stage units")
    joint_count: int
    mesh_count: int
    vertex_count: int
    clips: list[ClipReport] = Field(default_factory=list)
    default_clip: str | None = Field(None, description="Name of the default clip (listed first)")
    default_clip_reason: str = Field("", description="Why it is the default (CLIP_DEFAULT)")


class OutputReport(_Model):
    folder: str
    root_layer: str
    rig_layer: str
    colliders_layer: str
    report: str
    baked_layers: dict[str, str] = Field(default_factory=dict)
    previews: dict[str, str] = Field(
        default_factory=dict, description="PNG previews: front, side, frames (contact sheet)")


class FitOptionsReport(_Model):
    max_influences: int
    min_vertices: int
    bake: bool
    physics: str
    clip: str | None = Field(None, description="The default clip asked for (--clip / the job "
                             "option clip); None: chosen automatically")
    membership: str | None = Field(
        None, description="The membership rule asked for (--membership / the job option "
        "membership) for parts whose profile row does not set one; None: each part's default "
        "(segment; dominant for auto-bones parts). Each collider's rule is its 'membership'")
    weighting: str = Field(
        "vertex", description="How members weighed in the radius medians (--weighting / the job "
        "option weighting): area or vertex. Reports written before it existed: vertex")


class FitReport(_Model):
    """``report.json``: what was fitted, how well, and every issue."""

    schema_version: Literal["FitReport.1"] = "FitReport.1"
    capfit_version: str
    asset: str
    created_at: str = Field(description="ISO 8601 UTC")
    input: InputReport
    stage: StageReport
    profile: ProfileReport
    options: FitOptionsReport
    colliders: list[ColliderReport]
    issues: list[IssueModel]
    outputs: OutputReport
    timings: dict[str, float] = Field(default_factory=dict, description="Seconds per stage")
    ok: bool = Field(description="No error-severity issue")
    qa: QAReport | None = Field(None, description="Fit-quality metrics (worker/core/qa.py)")
