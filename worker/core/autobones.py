"""Automatic parts for any skeleton (``--profile auto-bones``): no hand-made profile needed.

In the manner of Unreal's physics-asset generator (``FPhysAssetCreateParams``: dominant-weight
vertex assignment, small bones merged into their parent, child bones' vertices included), made
unit-aware and explained bone by bone:

1. **Assignment.** Each vertex goes to its strongest kept influence (the fitter's K-strongest
   pruning, ties to the lower joint index): the bone's *own* vertices.
2. **Skipping.** A bone that no vertex has any weight on deforms nothing: end bones
   (``*_end``, ``*_Nub``), IK / control / pole / roll helpers and plain leaves are skipped
   (reason by name).
3. **Merging**, leaves first: a deforming bone is merged into its nearest deforming ancestor
   when it is a twist / roll bone, a finger or toe (``merge_digits``), owns no vertex, owns
   fewer than ``min_vertices``, or is *small*: the half-diagonal of its vertices' box in its
   bind frame (its merged children's vertices included) is below ``min_bone_size`` times the
   rig's height (and below ``min_bone_size_m`` metres, when set). A merged bone's vertices
   count for the part it was merged into (:attr:`PartSpec.extra_joints`). A small root that
   has no ancestor to merge into is merged into the largest root part.
4. **Segments.** A part's head is its bone; its tail is its *main* child part: among the child
   parts that are not one of a mirrored pair (left/right legs, arms), the one heading the most
   vertices -- the spine rather than a leg, the neck rather than a shoulder. A part with no
   such child (head, hand, foot, tail tip) is an *end* part: its tail is a virtual point
   (:attr:`PartSpec.tail_point`) along the principal axis of its vertices (or the bone's own
   direction when they are not elongated), at the far extent of its vertices less their
   median distance to that axis, so the capsule's cap ends where the vertices end.

Everything is pure numpy; the caller turns :attr:`AutoResult.decisions` into report issues
(:meth:`AutoResult.issues`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from worker.core.fitting import Membership, PartSpec, dominant_joints, orthonormal_frame
from worker.core.influences import keep_strongest
from worker.core.rig import Rig, Skeleton
from worker.issues import Issue, issue

AUTO_PROFILE_NAME = "auto-bones"

_END = re.compile(r"(?i)(_end$|end$|_nub$|nub$|_tip$|_null$|_leaf$)")
_CONTROL = re.compile(r"(IK|Ik)(?![a-z])|(?i:ctrl|control|pole|target|locator|helper|effector|"
                      r"driver|socket|attach|prop|weapon)")
_TWIST = re.compile(r"(?i)twist|roll")
_DIGIT_STRONG = re.compile(r"(?i)finger|thumb|toe|pinky|digit|phalan|claw")
_DIGIT_WEAK = re.compile(r"(?i)index|middle|ring|little")
_SEPARATORS = re.compile(r"[:/|]")


@dataclass(frozen=True)
class AutoOptions:
    """Settings of :func:`auto_parts` (the defaults work on every rig in the shared set)."""

    min_bone_size: float = 0.03
    """Bones whose vertex box half-diagonal is below this fraction of the rig height merge."""
    min_bone_size_m: float = 0.0
    """An absolute floor in metres (0: none); the larger of the two thresholds applies."""
    min_vertices: int = 8
    """Bones owning fewer vertices than this merge into their parent."""
    merge_digits: bool = True
    """Merge fingers and toes into the hand / foot whatever their size."""
    max_influences: int = 4
    """K strongest influences kept per vertex (as the fitter's ``FitOptions.max_influences``)."""
    membership: Membership = "dominant"
    """Membership of the generated parts (their vertices are assigned by dominant weight)."""


Action = Literal["part", "merged", "skipped"]


@dataclass(frozen=True)
class AutoDecision:
    """What :func:`auto_parts` did with one joint, and why."""

    joint: int
    action: Action
    reason: str
    part: str = ""
    """The part the joint heads (``part``) or whose capsule covers its vertices (``merged``)."""


@dataclass
class AutoResult:
    parts: list[PartSpec]
    decisions: list[AutoDecision]
    skeleton: Skeleton
    min_size: float = 0.0
    """The merge threshold used, rig units."""
    parents: dict[str, str | None] = field(default_factory=dict)
    """Part name -> the part it hangs from (``None`` for a root part)."""

    def issues(self, file: str = "") -> list[Issue]:
        """``FIT_AUTO_PARTS`` (summary), then ``FIT_AUTO_MERGED`` / ``FIT_AUTO_SKIPPED`` per
        bone (info), pointer = the bone's name."""
        names = self.skeleton.names
        merged = [d for d in self.decisions if d.action == "merged"]
        skipped = [d for d in self.decisions if d.action == "skipped"]
        out = [issue("FIT_AUTO_PARTS", file=file, count=len(self.parts),
                     joints=len(self.decisions), merged=len(merged), skipped=len(skipped),
                     min_size=f"{self.min_size:.4g}")]
        for d in merged:
            out.append(issue("FIT_AUTO_MERGED", names[d.joint], file, bone=names[d.joint],
                             part=d.part, reason=d.reason))
        for d in skipped:
            out.append(issue("FIT_AUTO_SKIPPED", names[d.joint], file, bone=names[d.joint],
                             reason=d.reason))
        return out


def part_name(joint_name: str) -> str:
    """A part name from a joint name: namespaces / path prefixes dropped (``mixamorig:Hips``
    -> ``Hips``)."""
    pieces = [p for p in _SEPARATORS.split(joint_name) if p]
    return pieces[-1] if pieces else joint_name


def _skip_reason(name: str, is_leaf: bool) -> str:
    local = part_name(name)
    if _CONTROL.search(local):
        return "IK/control bone, deforms no vertex"
    if _TWIST.search(local):
        return "twist/roll bone, deforms no vertex"
    if _END.search(local):
        return "end bone, deforms no vertex"
    if is_leaf:
        return "leaf bone, deforms no vertex"
    return "deforms no vertex"


def _half_diagonal(points: NDArray[np.float64], bind: NDArray[np.float64]) -> float:
    """Half-diagonal of the box of ``points`` (m, 3) in the (scale-free) frame ``bind`` (4, 4)."""
    if len(points) == 0:
        return 0.0
    local = (points - bind[:3, 3]) @ orthonormal_frame(bind)
    return float(np.linalg.norm(np.ptp(local, axis=0)) / 2)


def _is_digit(j: int, names: list[str], parents: NDArray[np.integer],
              children: list[list[int]]) -> bool:
    local = part_name(names[j])
    if _DIGIT_STRONG.search(local):
        return True
    if not _DIGIT_WEAK.search(local):
        return False
    # "Middle" alone is also a bone of a three-bone tube: a weak digit word counts only on a
    # hand, i.e. the name says so, or the first non-digit ancestor has several child chains.
    if re.search(r"(?i)hand|paw", local):
        return True
    a = int(parents[j])
    while a >= 0 and _DIGIT_WEAK.search(part_name(names[a])):
        a = int(parents[a])
    return a >= 0 and len(children[a]) >= 3


def _mirrored(a: NDArray[np.float64], b: NDArray[np.float64], up: NDArray[np.float64]) -> bool:
    """Are offsets ``a``, ``b`` (3,) from a common parent a left/right pair?"""
    length = max(float(np.linalg.norm(a)), float(np.linalg.norm(b)))
    if length <= 0:
        return False
    return (abs(float(np.linalg.norm(a) - np.linalg.norm(b))) <= 0.15 * length
            and abs(float((a - b) @ up)) <= 0.15 * length
            and float(np.linalg.norm(a - b)) > 0.2 * length)


def _end_tail(points: NDArray[np.float64], head: NDArray[np.float64],
              bone_dir: NDArray[np.float64] | None, up: NDArray[np.float64], scale: float
              ) -> tuple[float, float, float] | None:
    """The virtual tail of an end part, or ``None`` for a sphere (see the module docstring)."""
    if len(points) < 2:
        return None
    centred = points - points.mean(axis=0)
    values, vectors = np.linalg.eigh(centred.T @ centred / len(points))
    principal = vectors[:, 2]
    towards = points.mean(axis=0) - head
    if values[2] > 2.0 * values[1]:  # elongated: the vertices say which way the part runs
        direction = principal if float(principal @ towards) >= 0 else -principal
    elif bone_dir is not None:
        direction = bone_dir
    elif float(np.linalg.norm(towards)) > 1e-9 * scale:
        direction = towards / np.linalg.norm(towards)
    else:
        direction = up
    rel = points - head
    along = rel @ direction
    perp = np.linalg.norm(rel - along[:, None] * direction, axis=1)
    length = float(np.percentile(along, 98)) - float(np.median(perp))
    if length <= 1e-6 * scale:
        return None
    tip = head + length * direction
    return (float(tip[0]), float(tip[1]), float(tip[2]))


def auto_parts(
    skeleton: Skeleton,
    points: NDArray[np.floating],
    joint_indices: NDArray[np.integer],
    joint_weights: NDArray[np.floating],
    height: float,
    meters_per_unit: float = 1.0,
    up_axis: str = "Y",
    options: AutoOptions | None = None,
) -> AutoResult:
    """One part per significant deforming bone (see the module docstring).

    Parameters
    ----------
    skeleton : Skeleton
        ``bind_world`` and ``parents`` are used.
    points : (n, 3) float
        Bind-pose vertex positions, rig space.
    joint_indices, joint_weights : (n, k)
    height : float
        The rig's height, rig units (:meth:`Rig.height`): the size threshold is relative to it.
    meters_per_unit : float
        For ``AutoOptions.min_bone_size_m``.
    up_axis : {"X", "Y", "Z"}
        Used to tell mirrored sibling pairs, and as the direction of a lone sphere-like root.
    options : AutoOptions, optional

    Returns
    -------
    AutoResult
        Parts in skeleton (parents-first) order; a decision for every joint.
    """
    opts = options or AutoOptions()
    pts = np.asarray(points, dtype=np.float64)
    count = skeleton.joint_count
    names = skeleton.names
    parents = np.asarray(skeleton.parents)
    bind = np.asarray(skeleton.bind_world, dtype=np.float64)
    pos = bind[:, :3, 3]
    children = skeleton.children()
    up = np.zeros(3)
    up[{"X": 0, "Y": 1, "Z": 2}.get(up_axis, 1)] = 1.0
    scale = max(float(height), 1e-12)
    min_size = max(opts.min_bone_size * scale, opts.min_bone_size_m / max(meters_per_unit, 1e-300))

    idx = np.asarray(joint_indices)
    wts = np.asarray(joint_weights, dtype=np.float64)
    if idx.ndim == 1:
        idx, wts = idx[:, None], wts[:, None]
    live = wts > 0
    deforms = np.bincount(idx[live].astype(np.int64), minlength=count)[:count] > 0
    kept_i, kept_w = keep_strongest(idx, wts, opts.max_influences, renormalize=False)
    dom, _ = dominant_joints(kept_i, kept_w)
    # Vertex ids per dominant joint, from one stable sort.
    order = np.argsort(dom, kind="stable")
    starts = np.searchsorted(dom[order], np.arange(count + 1))
    own = [order[starts[j]:starts[j + 1]] for j in range(count)]

    members: list[list[NDArray[np.int64]]] = [[own[j]] for j in range(count)]
    member_joints: list[set[int]] = [{j} for j in range(count)]
    action: list[Action | None] = [None] * count
    reason = [""] * count
    merged_into = [-1] * count

    def deforming_ancestor(j: int) -> int:
        a = int(parents[j])
        while a >= 0 and not deforms[a]:
            a = int(parents[a])
        return a

    # Leaves first: parents precede children, so a reverse scan sees every child first.
    for j in range(count - 1, -1, -1):
        n_members = sum(len(m) for m in members[j])
        if not deforms[j]:
            action[j], reason[j] = "skipped", _skip_reason(names[j], not children[j])
            continue
        why = ""
        local = part_name(names[j])
        if _TWIST.search(local):
            why = "twist/roll bone"
        elif opts.merge_digits and _is_digit(j, names, parents, children):
            why = "finger/toe bone (merge_digits)"
        elif n_members == 0:
            why = "no vertex has it as strongest influence"
        elif n_members < opts.min_vertices:
            why = f"only {n_members} vertices (fewer than {opts.min_vertices})"
        else:
            size = _half_diagonal(pts[np.concatenate(members[j])], bind[j])
            if size < min_size:
                why = f"small: vertex box half-diagonal {size:.4g} < minimum {min_size:.4g}"
        target = deforming_ancestor(j) if why else -1
        if target >= 0:
            action[j], reason[j], merged_into[j] = "merged", why, target
            members[target].extend(members[j])
            member_joints[target] |= member_joints[j]
        elif n_members == 0:
            action[j], reason[j] = "skipped", "no vertex has it as strongest influence (a root)"
        else:
            action[j] = "part"
            reason[j] = why  # a small root keeps a part; it may merge into the largest root

    # Small roots (nothing to merge into) go to the largest root part, as Unreal forces one
    # root body; a root big enough stays (the Stegosaurus's feet are root bones).
    roots = [j for j in range(count) if action[j] == "part" and deforming_ancestor(j) < 0]
    if len(roots) > 1:
        sizes = {j: sum(len(m) for m in members[j]) for j in roots}
        biggest = max(roots, key=lambda j: (sizes[j], -j))
        for j in roots:
            if j != biggest and reason[j]:
                action[j], merged_into[j] = "merged", biggest
                reason[j] += " (a root: merged into the largest root part)"
                members[biggest].extend(members[j])
                member_joints[biggest] |= member_joints[j]
    for j in range(count):
        if action[j] == "part":
            reason[j] = "significant deforming bone"

    part_joints = [j for j in range(count) if action[j] == "part"]
    part_set = set(part_joints)

    def part_parent(j: int) -> int:
        a = int(parents[j])
        while a >= 0 and a not in part_set:
            a = int(parents[a])
        return a

    def owner(j: int) -> int:
        while action[j] == "merged":
            j = merged_into[j]
        return j

    kids: dict[int, list[int]] = {j: [] for j in part_joints}
    for j in part_joints:
        p = part_parent(j)
        if p >= 0:
            kids[p].append(j)
    subtree = {j: sum(len(m) for m in members[j]) for j in part_joints}
    for j in reversed(part_joints):  # children after parents: accumulate upwards
        p = part_parent(j)
        if p >= 0:
            subtree[p] += subtree[j]

    taken: set[str] = set()
    labels: dict[int, str] = {}
    for j in part_joints:
        label, n = part_name(names[j]) or f"joint_{j}", 1
        base = label
        while label in taken:
            label, n = f"{base}_{n}", n + 1
        taken.add(label)
        labels[j] = label

    parts: list[PartSpec] = []
    part_parents: dict[str, str | None] = {}
    for j in part_joints:
        offsets = {c: pos[c] - pos[j] for c in kids[j]}
        paired = {a for a in kids[j] for b in kids[j]
                  if a != b and _mirrored(offsets[a], offsets[b], up)}
        candidates = [c for c in kids[j] if c not in paired
                      and float(np.linalg.norm(offsets[c])) > 1e-6 * scale]
        tail, tail_point = j, None
        if candidates:
            tail = max(candidates, key=lambda c: (subtree[c], -c))
        else:
            p = int(parents[j])
            bone = pos[j] - pos[p] if p >= 0 else np.zeros(3)
            bone_len = float(np.linalg.norm(bone))
            bone_dir = bone / bone_len if bone_len > 1e-6 * scale else None
            vertices = pts[np.concatenate(members[j])]
            tail_point = _end_tail(vertices, pos[j], bone_dir, up, scale)
        extra = tuple(sorted(member_joints[j] - {j}))
        parts.append(PartSpec(labels[j], j, tail, membership=opts.membership,
                              extra_joints=extra, tail_point=tail_point))
        pp = part_parent(j)
        part_parents[labels[j]] = labels[pp] if pp >= 0 else None

    decisions = []
    for j in range(count):
        act = action[j]
        assert act is not None
        label = labels.get(owner(j), "") if act != "skipped" else ""
        decisions.append(AutoDecision(j, act, reason[j], label))
    return AutoResult(parts, decisions, skeleton, min_size, part_parents)


def auto_parts_for_rig(rig: Rig, options: AutoOptions | None = None) -> AutoResult:
    """:func:`auto_parts` on a whole rig (all meshes' bind points and influences)."""
    from worker.core.fitting import rig_influences

    points, idx, wts = rig_influences(rig, fitting=True)
    return auto_parts(rig.skeleton, points, idx, wts, rig.height(), rig.meters_per_unit,
                      rig.up_axis, options)
