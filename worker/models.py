"""Versioned payloads (pydantic): the single source of every serialized contract.

Each model carries ``schema_version`` (``"<Name>.<n>"``, OpenTimelineIO style); the JSON Schema
files in ``schemas/`` are generated from these models (``capfit schemas``) and a test fails
when the committed files drift from the code.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from worker.issues import Issue

REPORT_SCHEMA = "FitReport.1"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class IssueModel(_Model):
    code: str = Field(description="Stable catalogue code, e.g. PROFILE_UNKNOWN_BONE")
    severity: Literal["error", "warning", "info"]
    message: str
    pointer: str = Field("", description="Where: bone name, prim path, JSON pointer, line")
    file: str = ""

    @classmethod
    def of(cls, item: Issue) -> IssueModel:
        return cls(code=item.code, severity=item.severity.value, message=item.message,
                   pointer=item.pointer, file=item.file)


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
    vertex_count: int = Field(description="Member vertices used for the fit")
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


class StageReport(_Model):
    up_axis: Literal["Y", "Z"]
    meters_per_unit: float
    height: float = Field(description="Rig height at bind pose, stage units")
    joint_count: int
    mesh_count: int
    vertex_count: int
    clips: list[ClipReport] = Field(default_factory=list)


class OutputReport(_Model):
    folder: str
    root_layer: str
    rig_layer: str
    colliders_layer: str
    report: str
    baked_layers: dict[str, str] = Field(default_factory=dict)


class FitOptionsReport(_Model):
    max_influences: int
    min_vertices: int
    bake: bool
    physics: str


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
