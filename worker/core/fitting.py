"""Capsule fitting from skin weights (pure numpy).

Data contract shared by the profile resolver (which produces :class:`PartSpec`), the fitter
(:func:`fit_parts`, which produces :class:`CapsuleFit`) and the USD writer (which reads
:class:`CapsuleFit`). Capsules are described in UsdGeom terms: the axis is local ``Z`` of
``bind_transform``; ``spine_length`` is UsdGeom ``height`` (the shaft, caps excluded).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from worker.issues import Issue

Membership = Literal["any", "dominant"]
RadiusMode = Literal["median", "percentile", "cover", "mean", "max"]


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
    membership : {"any", "dominant"}
        ``any`` (the seed's rule): vertices whose kept influences include head or tail.
        ``dominant``: vertices whose strongest kept influence is the head (or the tail).
    min_weight : float
        A kept influence counts for membership only if its weight is at least this.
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
        Translation of the capsule in the head joint's bind frame (rig units).
    """

    name: str
    head: int
    tail: int
    membership: Membership = "any"
    min_weight: float = 0.0
    radius_mode: RadiusMode = "median"
    percentile: float = 50.0
    cover_fraction: float = 0.95
    radius_scale: float = 1.0
    fixed_radius: float | None = None
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class FitOptions:
    max_influences: int = 4
    """K: each vertex keeps its K strongest influences (the seed keeps 4)."""
    min_vertices: int = 8
    """Fewer member vertices than this gives ``FIT_TOO_FEW_VERTICES`` (a warning)."""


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
        Share of member vertices within ``radius`` of the segment.
    outside_p50, outside_p90, outside_max : float
        How far member vertices stick out of the capsule (0 for those inside), rig units.
    spec : PartSpec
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
