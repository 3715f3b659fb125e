"""Bone names: namespace-free local names, and looking up a profile's bone cells among joints.

Bone-name matching
------------------
A profile bone ``P`` matches a skeleton joint ``J``, in this order of preference:

1. **exact**: ``P == J``; or ``J`` is a joint path (``Root/Hips/Spine``, as UsdSkel names
   joints) whose last element equals ``P``;
2. **namespace-insensitive**: ``local_name(P) == local_name(J)`` for exactly one joint
   (:func:`local_name` strips FBX/Maya namespaces ``ns:``, path prefixes ``a/`` and ``a|``, and
   the known exporter prefixes ``mixamorig_`` / ``mixamorig<digits>_``). Reported as a
   ``PROFILE_BONE_NAMESPACE`` warning. Two or more joints with the same local name are
   ``PROFILE_AMBIGUOUS_BONE``.

Anything else is ``PROFILE_UNKNOWN_BONE`` with the closest skeleton names (difflib).
"""

from __future__ import annotations

import difflib
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

__all__ = ["BoneIndex", "BoneMatch", "MatchKind", "has_namespace", "local_name", "namespace_of"]

_SEPARATORS = re.compile(r"[:/|]")
# Exporter prefixes joined with "_" that are namespaces in disguise (a ``mixamorig:`` namespace
# after a tool replaced ":" by "_"). Only known ones: "_" is also a word separator inside
# names (thigh_l, spine_01, b_Hip_01, HeadTop_End), so no general "strip before _" rule.
_KNOWN_PREFIX = re.compile(r"^mixamorig\d*_(?=.)", re.IGNORECASE)


def local_name(name: str) -> str:
    """A joint name without namespaces, path prefixes and known exporter prefixes.

    The rule: take the part after the last ``:``, ``/`` or ``|`` (FBX/Maya namespaces, nested
    ones too, UsdSkel joint paths, Maya DAG paths); then drop one leading ``mixamorig_`` or
    ``mixamorig<digits>_`` (case-insensitive). Case is kept. A name that would become empty is
    returned unchanged.

    Examples
    --------
    >>> [local_name(n) for n in ("mixamorig6:Neck", "Model:Hips", "mixamorig_Hips", "a:b:Hips")]
    ['Neck', 'Hips', 'Hips', 'Hips']
    >>> [local_name(n) for n in ("Root/Hips/Spine", "thigh_l", "b_Hip_01", "HeadTop_End")]
    ['Spine', 'thigh_l', 'b_Hip_01', 'HeadTop_End']
    """
    pieces = [p for p in _SEPARATORS.split(name) if p]
    if not pieces:
        return name
    return _KNOWN_PREFIX.sub("", pieces[-1])


def has_namespace(name: str) -> bool:
    """Whether ``name`` (its last path element) carries a namespace or a known prefix."""
    return local_name(name) != name.rsplit("/", 1)[-1]


MatchKind = Literal["exact", "namespace", "ambiguous", "unknown"]


@dataclass(frozen=True)
class BoneMatch:
    """How one bone cell of a part resolved."""

    cell: str
    kind: MatchKind
    joint: int | None = None
    bone: str = ""
    """The alternative that matched (or the first one when none did)."""
    candidates: tuple[str, ...] = ()
    """Joint names for ``ambiguous``; closest names for ``unknown``."""


class BoneIndex:
    """The joint names of a skeleton, indexed for looking up profile bone cells.

    Parameters
    ----------
    names : sequence of str
        Joint names, in joint order (a joint's index is its position).
    """

    def __init__(self, names: Sequence[str]) -> None:
        self.names = list(names)
        self.exact: dict[str, int] = {}
        self.leaf: dict[str, list[int]] = {}
        self.local: dict[str, list[int]] = {}
        for j, n in enumerate(self.names):
            self.exact.setdefault(n, j)
            if "/" in n:
                self.leaf.setdefault(n.rsplit("/", 1)[-1], []).append(j)
            self.local.setdefault(local_name(n), []).append(j)

    def find(self, cell: str, suggestions: bool = True) -> BoneMatch:
        """How ``cell`` (``|``-separated alternatives) resolves, by the rules of the module
        docstring; ``suggestions=False`` skips the closest-name search of an unknown bone."""
        alternatives = [a.strip() for a in cell.split("|") if a.strip()] or [cell]
        for bone in alternatives:
            if bone in self.exact:
                return BoneMatch(cell, "exact", self.exact[bone], bone)
            if len(self.leaf.get(bone, ())) == 1:
                return BoneMatch(cell, "exact", self.leaf[bone][0], bone)
            hits = self.local.get(local_name(bone), [])
            if len(hits) == 1:
                return BoneMatch(cell, "namespace", hits[0], bone)
            if len(hits) > 1:
                return BoneMatch(cell, "ambiguous", None, bone,
                                 tuple(self.names[j] for j in hits))
        return BoneMatch(cell, "unknown", None, alternatives[0],
                         tuple(self.suggest(alternatives[0])) if suggestions else ())

    def suggest(self, bone: str, count: int = 3) -> list[str]:
        """Closest joint names: by full name, then by local name."""
        out = difflib.get_close_matches(bone, self.names, n=count, cutoff=0.6)
        locals_: dict[str, str] = {}
        for n in self.names:
            locals_.setdefault(local_name(n), n)
        for hit in difflib.get_close_matches(local_name(bone), list(locals_), n=count, cutoff=0.5):
            if locals_[hit] not in out:
                out.append(locals_[hit])
        return out[:count]


def namespace_of(name: str) -> str:
    """What :func:`local_name` strips from the last path element of ``name``
    (``"mixamorig:"`` for ``Root/mixamorig:Hips``; ``""`` for none)."""
    leaf = name.rsplit("/", 1)[-1]
    local = local_name(leaf)
    return leaf[: len(leaf) - len(local)] if leaf.endswith(local) else leaf
