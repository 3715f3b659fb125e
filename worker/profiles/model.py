"""What a bone profile is once read: its part rows, the profile, and a summary of one.

The rows keep bone *names* (possibly ``|``-separated alternatives); :mod:`worker.profiles.matching`
turns them into :class:`~worker.core.fitting.PartSpec` joint indices for one skeleton.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

from worker.issues import Issue

__all__ = ["Origin", "PartRow", "Profile", "ProfileInfo", "with_parts"]

Origin = Literal["profile", "override"]


@dataclass(frozen=True)
class PartRow:
    """One part as written in a profile (bone names not yet resolved).

    Attributes
    ----------
    name : str
    head, tail : str
        Bone cells; may hold ``|``-separated alternatives.
    options : dict
        :class:`PartSpec` keyword arguments set for this part.
    line : int or None
        Line in the profile file (``None`` for parts added by overrides).
    origin : {"profile", "override"}
        ``override`` for a part added by an asset's overrides.
    file : str
        File the row came from, for issue reports.
    bones_from : (Origin, Origin)
        Where the head and the tail cell come from (an override may replace them); bones
        named by overrides that are not found are ``OVERRIDE_UNKNOWN_BONE``.
    """

    name: str
    head: str
    tail: str
    options: dict[str, Any] = field(default_factory=dict)
    line: int | None = None
    origin: Origin = "profile"
    file: str = ""
    bones_from: tuple[Origin, Origin] = ("profile", "profile")

    @property
    def where(self) -> str:
        """Issue pointer: ``LeftHips (line 8)`` or ``Tail (overrides)``."""
        return f"{self.name} (line {self.line})" if self.line else f"{self.name} (overrides)"


@dataclass(frozen=True)
class Profile:
    """A parsed profile.

    Attributes
    ----------
    name : str
        File stem (``mixamo``).
    path : str
    type : str or None
        Character type (``Humanoid``); ``None`` when the file names none (then no part is
        required).
    required : tuple of str
        Required parts of the type (from the types file).
    parts : tuple of PartRow
    issues : tuple of Issue
        Problems found while reading (``PROFILE_SYNTAX`` for a bad row, ``PROFILE_DUPLICATE_PART``,
        ``PROFILE_UNKNOWN_TYPE``); the rows concerned are left out of ``parts``.
    description : str
    exempt : frozenset of str
        Required parts that may be absent (deleted on purpose by an asset's overrides).
    qa : tuple of (str, float)
        Fit-quality thresholds set by ``# qa.<name>: value`` / ``# qa.<Part>.<name>: value``
        comment lines (keys without ``qa.``; :func:`worker.core.qa.settings.parse_qa_setting`).
    """

    name: str
    path: str
    type: str | None
    required: tuple[str, ...]
    parts: tuple[PartRow, ...]
    issues: tuple[Issue, ...] = ()
    description: str = ""
    exempt: frozenset[str] = frozenset()
    qa: tuple[tuple[str, float], ...] = ()

    @property
    def character_type(self) -> str:
        """The type, ``""`` when the profile names none."""
        return self.type or ""

    def part(self, name: str) -> PartRow | None:
        """The row of the part called ``name``, or ``None``."""
        return next((p for p in self.parts if p.name == name), None)

    @property
    def part_names(self) -> list[str]:
        """Part names in profile order."""
        return [p.name for p in self.parts]


@dataclass(frozen=True)
class ProfileInfo:
    """A profile described without its rows: an entry of :func:`~worker.profiles.library.list_profiles`
    (``capfit profiles list``), or the profile a fit used (its report's ``profile``, the QA's
    requested and required parts).

    Built from a :class:`Profile` by :meth:`of`; a listed file that cannot be read has only its
    name, path and ``error``.
    """

    name: str
    path: str = ""
    type: str | None = None
    description: str = ""
    part_count: int = 0
    part_names: list[str] = field(default_factory=list)
    """Parts of the profile (after an asset's overrides, deleted parts left out)."""
    required: list[str] = field(default_factory=list)
    """Required parts of the character type that overrides did not delete."""
    qa_settings: list[tuple[str, float]] = field(default_factory=list)
    """The profile's ``# qa.`` thresholds."""
    reason: str = ""
    """Why a fit used this profile (``requested: mixamo``, the auto choice's summary)."""
    shipped: bool = False
    """Listed from the shipped profile folder."""
    shadowed: bool = False
    """A profile of the same name in an earlier folder hides this one."""
    error: str = ""
    """Why the file could not be read (empty when it could)."""

    @classmethod
    def of(cls, profile: Profile, reason: str = "", shipped: bool = False,
           shadowed: bool = False) -> ProfileInfo:
        """The summary of ``profile``."""
        return cls(name=profile.name, path=profile.path, type=profile.type,
                   description=profile.description, part_count=len(profile.parts),
                   part_names=profile.part_names,
                   required=[p for p in profile.required if p not in profile.exempt],
                   qa_settings=list(profile.qa), reason=reason, shipped=shipped,
                   shadowed=shadowed)

    @property
    def character_type(self) -> str:
        """The type, ``""`` when the profile names none."""
        return self.type or ""


def with_parts(profile: Profile, parts: Sequence[PartRow], exempt: Iterable[str] = ()) -> Profile:
    """A copy of ``profile`` with another part list (used by overrides)."""
    return replace(profile, parts=tuple(parts), exempt=profile.exempt | frozenset(exempt))
