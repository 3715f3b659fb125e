"""One issue as it is serialized: in fit reports, job statuses and problem responses."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from worker.issues import Issue


# An Issue without its arguments (the message has them filled in).
class IssueModel(BaseModel):  # noqa: D101 - a docstring would become the schema's description
    model_config = ConfigDict(extra="forbid")

    code: str = Field(description="Stable catalogue code, e.g. PROFILE_UNKNOWN_BONE")
    severity: Literal["error", "warning", "info"]
    message: str
    pointer: str = Field("", description="Where: bone name, prim path, JSON pointer, line")
    file: str = ""

    @classmethod
    def of(cls, item: Issue) -> IssueModel:
        """The serialized form of ``item``: its severity as the plain string, arguments dropped."""
        return cls(**item.to_dict())
