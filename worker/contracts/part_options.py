"""The optional fitting settings of one part, as a profile's option columns and an overrides
file's part entries give them.

Apart from :mod:`worker.contracts.overrides` on purpose: every profile read validates its option
columns with :class:`PartOptions`, while the overrides models are built only for an asset that
has an overrides file.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["PartOptions"]


class PartOptions(BaseModel):
    """Optional :class:`PartSpec` settings of one part; ``None`` keeps the current value."""

    model_config = ConfigDict(extra="forbid")

    offset: tuple[float, float, float] | None = Field(
        None, description="Capsule translation in the head joint's bind frame (rig units).")
    fixed_radius: float | None = Field(
        None, gt=0, description="Radius in rig units instead of the fitted one.")
    radius_scale: float | None = Field(None, gt=0, description="Multiplies the radius.")
    membership: Literal["segment", "seed", "any", "dominant"] | None = Field(
        None, description="Which vertices belong to the part (see PartSpec): segment (the "
        "default: the part's own segment), seed (the seed tool's rule and counting), any (the "
        "seed's members, each vertex counted once), "
        "dominant. Set here it wins over the fit's --membership option.")
    min_weight: float | None = Field(
        None, ge=0, le=1, description="Smallest influence weight that counts for membership.")
    radius_mode: Literal["median", "percentile", "cover", "mean", "max"] | None = None
    percentile: float | None = Field(None, ge=0, le=100)
    cover_fraction: float | None = Field(None, gt=0, le=1)
    joint: Literal["auto", "spherical", "revolute", "fixed", "none"] | None = Field(
        None, description="Ragdoll joint to the parent part (--physics ragdoll).")
    cone_limit: float | None = Field(
        None, gt=0, le=180, description="Swing limit of a spherical ragdoll joint, degrees.")
    hinge_lower: float | None = Field(
        None, ge=-360, le=360, description="Lower limit of a revolute ragdoll joint, degrees.")
    hinge_upper: float | None = Field(
        None, ge=-360, le=360, description="Upper limit of a revolute ragdoll joint, degrees.")

    def spec_kwargs(self) -> dict[str, Any]:
        """The options that are set, as :class:`PartSpec` keyword arguments."""
        values = {name: getattr(self, name) for name in PartOptions.model_fields}
        return {k: v for k, v in values.items() if v is not None}
