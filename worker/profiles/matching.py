"""Resolving a profile against a skeleton, and ranking profiles for one (``--profile auto``).

Bone cells are looked up by the rules of :mod:`worker.profiles.names`; a part resolves when
both of its bones are found and lie on one ancestor chain.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field

from worker.core.fitting import PartSpec
from worker.core.rig import Skeleton
from worker.issues import CapfitError, Issue, issue
from worker.profiles.library import load_profile, load_profile_file, profile_files
from worker.profiles.model import Profile
from worker.profiles.names import BoneIndex, has_namespace, namespace_of

__all__ = ["Match", "check_profile", "choose_profile", "match_profile", "resolve",
           "select_profile"]


def _on_one_chain(skeleton: Skeleton, a: int, b: int) -> bool:
    """Whether one of the joints is the other or an ancestor of it."""
    return a == b or a in skeleton.ancestors(b) or b in skeleton.ancestors(a)


@dataclass
class Match:
    """The result of resolving one profile against one skeleton, with match statistics.

    Attributes
    ----------
    profile : Profile
    parts : list of PartSpec
        Parts that resolved (both bones found, on one chain).
    issues : list of Issue
        Reading problems of the profile, then resolution problems, in part order.
    bones_total, bones_exact, bones_namespace : int
        Bone cells (two per part); found exactly; found ignoring namespaces.
    namespace_swaps : int
        Cells matched ignoring namespaces where both names had a (different) namespace
        (``mixamorig:Hips`` vs ``Model:Hips``); a profile without namespaces matching a
        namespaced skeleton is a closer fit than one with the wrong namespace.
    required_total, required_ok : int
    namespaces : set of (str, str)
        (profile namespace, skeleton namespace) pairs of the cells matched ignoring namespaces
        (``("mixamorig:", "Model:")``; ``""`` for none).
    """

    profile: Profile
    parts: list[PartSpec] = field(default_factory=list)
    issues: list[Issue] = field(default_factory=list)
    bones_total: int = 0
    bones_exact: int = 0
    bones_namespace: int = 0
    namespace_swaps: int = 0
    required_total: int = 0
    required_ok: int = 0
    namespaces: set[tuple[str, str]] = field(default_factory=set)

    @property
    def bones_found(self) -> int:
        return self.bones_exact + self.bones_namespace

    @property
    def part_count(self) -> int:
        return len(self.profile.parts)

    @property
    def acceptable(self) -> bool:
        """Every required part resolved, at least 80 % of the bones found, one part fitted."""
        return (self.required_ok == self.required_total and bool(self.parts)
                and self.bones_found >= 0.8 * self.bones_total)

    def score(self) -> tuple[float, ...]:
        """Sort key, higher is better: acceptable, required-part share, found share,
        exact share, fewer namespace swaps, more resolved parts."""
        total = max(self.bones_total, 1)
        return (float(self.acceptable),
                self.required_ok / self.required_total if self.required_total else 1.0,
                self.bones_found / total, self.bones_exact / total,
                -float(self.namespace_swaps), float(len(self.parts)))

    def summary(self) -> str:
        """``30/30 bones found (30 exact), 15/15 required parts, 21/21 parts``."""
        text = f"{self.bones_found}/{self.bones_total} bones found ({self.bones_exact} exact"
        if self.bones_namespace:
            pairs = ", ".join(f"{_show_ns(p)} -> {_show_ns(s)}" for p, s in sorted(self.namespaces))
            text += f", {self.bones_namespace} ignoring namespaces {pairs}"
        text += ")"
        if self.profile.type:
            text += f", {self.required_ok}/{self.required_total} required {self.profile.type} parts"
        return text + f", {len(self.parts)}/{self.part_count} parts resolved"


def _show_ns(namespace: str) -> str:
    return f"'{namespace}'" if namespace else "none"


def match_profile(profile: Profile, skeleton: Skeleton, suggestions: bool = True) -> Match:
    """Resolve ``profile`` against ``skeleton``, keeping the match statistics.

    Never raises for per-part problems: each becomes an issue and the other parts resolve.
    ``suggestions=False`` leaves the closest-name suggestions of unknown bones out of the
    issues (the statistics are the same; ranking needs only those, and fuzzy matching every
    unknown bone of every candidate profile was most of the time ``--profile auto`` took).
    """
    index = BoneIndex(skeleton.names)
    result = Match(profile, issues=list(profile.issues))
    warned: set[tuple[str, int]] = set()
    resolved: set[str] = set()
    for row in profile.parts:
        ok = True
        joints: list[int] = []
        for cell, origin in zip((row.head, row.tail), row.bones_from, strict=True):
            found = index.find(cell, suggestions)
            result.bones_total += 1
            code_family = "OVERRIDE" if origin == "override" else "PROFILE"
            if found.kind in ("exact", "namespace") and found.joint is not None:
                joints.append(found.joint)
                joint_name = skeleton.names[found.joint]
                if found.kind == "exact":
                    result.bones_exact += 1
                else:
                    result.bones_namespace += 1
                    result.namespaces.add((namespace_of(found.bone), namespace_of(joint_name)))
                    if has_namespace(found.bone) and has_namespace(joint_name):
                        result.namespace_swaps += 1
                    if (found.bone, found.joint) not in warned:
                        warned.add((found.bone, found.joint))
                        result.issues.append(issue("PROFILE_BONE_NAMESPACE", row.where, row.file,
                                                   bone=found.bone, joint=joint_name,
                                                   part=row.name))
                continue
            ok = False
            if found.kind == "ambiguous":
                result.issues.append(issue("PROFILE_AMBIGUOUS_BONE", row.where, row.file,
                                           bone=found.bone, part=row.name,
                                           candidates=", ".join(found.candidates)))
            else:
                result.issues.append(issue(
                    f"{code_family}_UNKNOWN_BONE", row.where, row.file, bone=found.bone,
                    part=row.name, suggestions=", ".join(found.candidates) or "(none)",
                    choices=list(found.candidates)))
        if not ok:
            continue
        head, tail = joints
        if not _on_one_chain(skeleton, head, tail):
            result.issues.append(issue("PROFILE_NOT_A_CHAIN", row.where, row.file,
                                       head=skeleton.names[head], tail=skeleton.names[tail],
                                       part=row.name))
            continue
        result.parts.append(PartSpec(row.name, head, tail, **row.options))
        resolved.add(row.name)
    in_profile = set(profile.part_names)
    for part in profile.required:
        if part in profile.exempt:
            continue
        result.required_total += 1
        if part in resolved:
            result.required_ok += 1
            continue
        why = "unresolvable" if part in in_profile else "not in the profile"
        req_row = profile.part(part)
        result.issues.append(issue("PROFILE_MISSING_REQUIRED_PART",
                                   req_row.where if req_row else part, profile.path, part=part,
                                   type=profile.type, why=why))
    return result


def resolve(profile: Profile, skeleton: Skeleton) -> tuple[list[PartSpec], list[Issue]]:
    """Resolve a profile's parts to joint indices.

    Returns
    -------
    parts : list of PartSpec
        The parts whose bones were found and lie on one ancestor chain, in profile order.
    issues : list of Issue
        ``PROFILE_SYNTAX`` / ``PROFILE_DUPLICATE_PART`` / ``PROFILE_UNKNOWN_TYPE`` from reading,
        ``PROFILE_BONE_NAMESPACE`` (warning), ``PROFILE_UNKNOWN_BONE``,
        ``PROFILE_AMBIGUOUS_BONE``, ``PROFILE_NOT_A_CHAIN``, ``PROFILE_MISSING_REQUIRED_PART``,
        and ``OVERRIDE_UNKNOWN_BONE`` for bones named by overrides. Pointers name the part
        and its line (``LeftHips (line 8)``).
    """
    m = match_profile(profile, skeleton)
    return m.parts, m.issues


def check_profile(profile: Profile, skeleton: Skeleton) -> list[Issue]:
    """The issues :func:`resolve` would report (for ``capfit profiles check``)."""
    return match_profile(profile, skeleton).issues


def _candidates(profiles: Iterable[Profile] | None) -> list[Profile]:
    if profiles is not None:
        return list(profiles)
    out: list[Profile] = []
    taken: set[str] = set()
    for path, _ in profile_files():
        if path.stem in taken:
            continue
        taken.add(path.stem)
        try:
            out.append(load_profile_file(path))
        except CapfitError:
            continue  # an unreadable user profile must not break auto choice (list_profiles says)
    return out


def choose_profile(skeleton: Skeleton, profiles: Iterable[Profile] | None = None
                   ) -> tuple[Profile, Issue]:
    """The profile that fits ``skeleton`` best (``--profile auto``).

    Candidates are every profile in :func:`~worker.profiles.library.profile_dirs` (or
    ``profiles``), ranked by
    :meth:`Match.score`; ties go to the earlier profile (folder order, then name).

    Returns
    -------
    profile : Profile
    choice : Issue
        ``PROFILE_AUTO_CHOICE`` (info) naming the profile and why, e.g.
        ``"42/42 bones found (42 exact), 15/15 required Humanoid parts, 21/21 parts resolved"``.

    Raises
    ------
    CapfitError
        ``PROFILE_NO_MATCH`` when no candidate is :attr:`Match.acceptable`; the detail
        describes the best candidate.
    """
    matches = [match_profile(p, skeleton, suggestions=False) for p in _candidates(profiles)]
    if not matches:
        raise CapfitError("PROFILE_NO_MATCH", detail="there are no profiles")
    best = max(matches, key=lambda m: m.score())  # max keeps the first of equal scores
    if best.bones_found == 0:
        sample = ", ".join(skeleton.names[:6]) + (", ..." if skeleton.joint_count > 6 else "")
        raise CapfitError("PROFILE_NO_MATCH", detail=f"none of the {len(matches)} profiles "
                          f"({', '.join(m.profile.name for m in matches)}) names any of its "
                          f"{skeleton.joint_count} joints ({sample})")
    if not best.acceptable:
        raise CapfitError("PROFILE_NO_MATCH", detail=f"closest is '{best.profile.name}' with "
                          + best.summary())
    runner_up = [m for m in matches if m is not best and m.acceptable]
    reason = best.summary()
    if runner_up:
        second = max(runner_up, key=lambda m: m.score())
        reason += f"; next best '{second.profile.name}': {second.summary()}"
    return best.profile, issue("PROFILE_AUTO_CHOICE", profile=best.profile.name, reason=reason,
                               summary=best.summary())


def select_profile(name_or_path: str | os.PathLike[str] | None, skeleton: Skeleton
                   ) -> tuple[Profile, list[Issue]]:
    """``--profile`` handling: ``None``/``"auto"`` -> :func:`choose_profile`, else
    :func:`~worker.profiles.library.load_profile`. Returns the profile and the issues to report
    (the choice)."""
    if name_or_path is None or os.fspath(name_or_path) == "auto":
        profile, choice = choose_profile(skeleton)
        return profile, [choice]
    return load_profile(name_or_path), []
