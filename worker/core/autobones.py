"""Automatic parts for any skeleton (``--profile auto-bones``): no hand-made profile needed.

In the manner of Unreal's physics-asset generator (``FPhysAssetCreateParams``: dominant-weight
vertex assignment, small bones merged into their parent, child bones' vertices included), made
unit-aware, mirror-consistent and explained bone by bone:

1. **Assignment.** Each vertex goes to its strongest kept influence (the fitter's K-strongest
   pruning; exact ties to the bone the vertex lies on,
   :func:`worker.core.fitting.tied_by_position`): the bone's *own* vertices.
2. **Skipping.** A bone that no vertex has any weight on deforms nothing: end bones
   (``*_end``, ``*_Nub``), IK / control / pole / roll helpers and plain leaves are skipped
   (reason by name).
3. **Mirrors.** Every joint gets its mirror joint (itself for a joint on the plane of symmetry)
   where one exists: by name (:func:`worker.core.qa.sides.mirror_name`, a side letter glued to a
   word: ``UpperArmL``, also with a trailing serial number dropped: ``b_LeftFoot01_017`` /
   ``b_RightFoot01_021``), else by geometry (the joint's bind position reflected in the
   skeleton's plane of symmetry lands on a child of its parent's mirror). Mirrored joints are
   decided together, so both sides of a character get the same parts.
4. **Digits.** Fingers and toes are found by name (``finger``, ``thumb``, ``toe``, ...) and by
   shape: three or more unbranched chains of at most four bones under one bone, each reaching
   less than ``digit_reach`` times the length of the limb that bone ends (the bone path from
   the nearest joint where the skeleton branches: the chest for a hand) and less than a
   quarter of the rig's height: the fingers of ``HandL_01_01`` ... ``HandL_05_03``. A bone
   named as a digit whose chain reaches 60 % of its limb or a quarter of the height (a
   dragon's wing finger) is not one.
5. **Merging**, leaves first: a deforming bone is merged into its nearest deforming ancestor
   when it is a twist / roll bone, a digit (``merge_digits``), owns no vertex, owns fewer than
   ``min_vertices``, or is *small*: the half-diagonal of its vertices' box in its bind frame
   (its merged children's vertices included) is below ``min_bone_size`` times the rig's height
   (and below ``min_bone_size_m`` metres, when set). A mirrored pair merges only when both
   sides would: where one side is significant, both keep a part. A merged bone's vertices
   count for the part it was merged into (:attr:`PartSpec.extra_joints`).
6. **Root chains.** A deforming bone with no deforming ancestor heads a *root chain* (a
   spider's leg whose coxa is a root bone, or a child of a non-deforming root). When a rig has
   several, a small root bone merges into its chain's main child part (the coxa into the
   femur), so each significant chain keeps its own parts; a root chain that is small as a
   whole merges into the part nearest to its vertices (its mirror into that part's mirror).
   A rig's only root part stays, whatever its size.
7. **Segments.** A part's head is its bone; its tail is its *main* child part: among the child
   parts that are not one of a mirrored pair (left/right legs, arms), the one heading the most
   vertices -- the spine rather than a leg, the neck rather than a shoulder. A part with no
   such child (head, hand, foot, tail tip) is an *end* part: its tail is a virtual point
   (:attr:`PartSpec.tail_point`) along the principal axis of its vertices (or the bone's own
   direction when they are not elongated), at the far extent of its vertices less their
   median distance to that axis, so the capsule's cap ends where the vertices end
   (:func:`worker.core.shaping.end_tip`, the tip the pipeline's shaping step refines).

A profile that names finger bones fits them as parts of their own: merging is auto-bones' way
of generating parts, not a rule of the fitter (``AutoOptions(merge_digits=False)`` keeps them
here too).

Everything is pure numpy; the caller turns :attr:`AutoResult.decisions` into report issues
(:meth:`AutoResult.issues`).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from worker.core.fitting import Membership, PartSpec, dominant_joints, orthonormal_frame, rig_influences
from worker.core.influences import keep_strongest
from worker.core.qa.sides import mirror_name
from worker.core.rig import Rig, Skeleton
from worker.core.shaping import end_tip
from worker.issues import Issue, issue

AUTO_PROFILE_NAME = "auto-bones"

_END = re.compile(r"(?i)(_end$|end$|_nub$|nub$|_tip$|_null$|_leaf$)")
_CONTROL = re.compile(r"(IK|Ik)(?![a-z])|(?i:ctrl|control|pole|target|locator|helper|effector|"
                      r"driver|socket|attach|prop|weapon)")
_TWIST = re.compile(r"(?i)twist|roll")
_DIGIT_STRONG = re.compile(r"(?i)finger|thumb|toe|pinky|digit|phalan|claw")
_DIGIT_WEAK = re.compile(r"(?i)index|middle|ring|little")
_SEPARATORS = re.compile(r"[:/|]")
_SERIAL = re.compile(r"[_.]?\d+$")
_GLUED_SIDE = re.compile(r"(?<=[a-z])[LR](?=$|[_.\d])")
_NAMED_DIGIT_REACH = 0.6
"""A bone named as a digit merges when its chain reaches less than this fraction of its limb."""
_DIGIT_MAX_HEIGHT = 0.25
"""... and less than this fraction of the rig's height (a dragon's wing fingers reach more)."""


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
    """Merge fingers and toes (by name or by shape) into the hand / foot whatever their size."""
    digit_reach: float = 0.45
    """A chain is a digit by shape when it reaches less than this fraction of the length of
    the limb it hangs from (the bone path from where the skeleton branches: the chest for a
    hand) and less than a quarter of the rig's height."""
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
    """The parts :func:`auto_parts` chose for a rig, with a decision for every deforming joint
    (made a part, merged into one, or skipped) to report why."""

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


def _glued_side_mirror(name: str) -> str | None:
    """``UpperArmL`` -> ``UpperArmR``, ``HandL_01_02`` -> ``HandR_01_02``: a capital L or R
    glued to the end of a word (after a lower-case letter, before the end, ``_``, ``.`` or a
    digit), or ``None``."""
    found = list(_GLUED_SIDE.finditer(name))
    if len(found) != 1:
        return None
    m = found[0]
    return name[:m.start()] + ("R" if m.group(0) == "L" else "L") + name[m.end():]


def _name_mirrors(names: list[str]) -> dict[int, int]:
    """Joint -> the joint its name mirrors (``LeftArm`` / ``RightArm``, ``thigh_l`` / ``thigh_r``,
    ``UpperArmL`` / ``UpperArmR``; with a trailing serial number dropped when that makes the
    match unique: ``b_LeftHand_011`` / ``b_RightHand_08``)."""
    index = {n: j for j, n in enumerate(names)}
    stems: dict[str, list[int]] = {}
    for j, n in enumerate(names):
        stems.setdefault(_SERIAL.sub("", n), []).append(j)
    out: dict[int, int] = {}
    for j, n in enumerate(names):
        other = mirror_name(n)
        if other is None:
            other = _glued_side_mirror(n)
        if other is not None and other != n and other in index:
            out[j] = index[other]
            continue
        stem = _SERIAL.sub("", n)
        other_stem = mirror_name(stem)
        if (other_stem is not None and other_stem != stem and len(stems[stem]) == 1
                and len(stems.get(other_stem, ())) == 1):
            out[j] = stems[other_stem][0]
    return out


def _reflect(points: NDArray[np.float64], normal: NDArray[np.float64], centre: float
             ) -> NDArray[np.float64]:
    """``points`` (..., 3) reflected in the plane ``x . normal == centre``."""
    return points - 2 * ((points @ normal) - centre)[..., None] * normal


def mirror_joints(skeleton: Skeleton, up_axis: str = "Y", scale: float = 1.0) -> NDArray[np.int64]:
    """Each joint's mirror joint: ``m[j] == j`` on the plane of symmetry, ``-1`` for none.

    Pairs are mutual and consistent with the hierarchy: the mirror of a joint's parent is the
    parent of its mirror (roots pair with roots). Names decide first (see :func:`_name_mirrors`),
    then, for joints without a name pair the hierarchy accepts, geometry: the bind position
    reflected in the plane of symmetry must land within ``max(2 % of scale, 15 % of the
    bone's length)`` of a child of the parent's mirror. The
    plane's normal comes from the name pairs when there are any (the plane through their
    midpoints), else it is the horizontal rig axis that pairs the most joints (the plane through
    the joints' median).

    Parameters
    ----------
    skeleton : Skeleton
    up_axis : {"X", "Y", "Z"}
    scale : float
        The rig's size (height), rig units: the geometric tolerance is relative to it.

    Returns
    -------
    (j,) int64
    """
    count = skeleton.joint_count
    if count == 0:
        return np.zeros(0, dtype=np.int64)
    names = skeleton.names
    parents = np.asarray(skeleton.parents)
    pos = np.asarray(skeleton.bind_world, dtype=np.float64)[:, :3, 3]
    children = skeleton.children()
    roots = [j for j in range(count) if parents[j] < 0]
    by_name = _name_mirrors(names)
    up = {"X": 0, "Y": 1, "Z": 2}.get(up_axis, 1)
    pairs = [(a, b) for a, b in by_name.items()
             if float(np.linalg.norm(pos[a] - pos[b])) > 1e-6 * scale]
    midpoints = None
    if pairs:
        offsets = np.array([pos[a] - pos[b] for a, b in pairs])
        _, vectors = np.linalg.eigh(offsets.T @ offsets)
        normals = [vectors[:, 2]]
        midpoints = np.array([(pos[a] + pos[b]) / 2 for a, b in pairs])
    else:
        normals = [np.eye(3)[axis] for axis in range(3) if axis != up]

    def pair_up(normal: NDArray[np.float64]) -> NDArray[np.int64]:
        # The plane through the name pairs' midpoints, else through the joints' median (an
        # extra bone on one side moves a median less than a mean).
        if midpoints is not None:
            centre = float(np.median(midpoints @ normal))
        else:
            centre = float(np.median(pos @ normal))
        mirrored = _reflect(pos, normal, centre)
        m = np.full(count, -1, dtype=np.int64)
        for j in range(count):  # parents first: a parent's mirror is known before its children
            if m[j] >= 0:
                continue
            p = int(parents[j])
            if p >= 0 and m[p] < 0:
                continue
            pool = roots if p < 0 else children[int(m[p])]
            free = [k for k in pool if m[k] < 0]
            named = by_name.get(j, -1)
            if named in free and by_name.get(named) == j:
                m[j], m[named] = named, j
                continue
            if not free:  # a name pair the hierarchy refuses falls back to the geometry
                continue
            dist = np.linalg.norm(pos[free] - mirrored[j], axis=1)
            k = free[int(np.argmin(dist))]
            bone = float(np.linalg.norm(pos[j] - pos[p])) if p >= 0 else 0.0
            if float(dist.min()) > max(0.02 * scale, 0.15 * bone):
                continue
            # Mutual: j is also the free joint nearest to k's reflection.
            back = [i for i in (roots if p < 0 else children[p]) if m[i] < 0 or i == j]
            if back[int(np.argmin(np.linalg.norm(pos[back] - mirrored[k], axis=1)))] != j:
                continue
            m[j], m[k] = k, j
        return m

    found = [pair_up(n) for n in normals]
    # The plane that pairs the most joints with another joint (any plane pairs a flat row of
    # joints with themselves), then the most joints at all.
    return max(found, key=lambda m: (int((m >= 0).sum() - (m == np.arange(count)).sum()),
                                     int((m >= 0).sum())))


class _DigitShape:
    """Limb lengths and chain reaches, to tell digits by shape (see the module docstring)."""

    def __init__(self, parents: NDArray[np.integer], children: list[list[int]],
                 deforms: NDArray[np.bool_], pos: NDArray[np.float64],
                 own_points: list[NDArray[np.float64]], scale: float) -> None:
        """``own_points[j]`` (m, 3): the vertices whose strongest influence is ``j``;
        ``scale``: the rig's height."""
        self.parents, self.children, self.deforms, self.pos = parents, children, deforms, pos
        self.own_points, self.scale = own_points, scale
        count = len(parents)
        deforming_below = deforms.copy()
        for j in range(count - 1, -1, -1):  # children first
            p = int(parents[j])
            if p >= 0 and deforming_below[j]:
                deforming_below[p] = True
        branches = np.array([sum(bool(deforming_below[c]) for c in children[j]) >= 2
                             for j in range(count)], dtype=bool)
        self.limb = np.zeros(count)
        """Bone-path length to each joint from the nearest ancestor where the skeleton
        branches (the chest for a hand, the hips for a foot), rig units."""
        for j in range(count):  # parents first
            p = int(parents[j])
            if p >= 0:
                self.limb[j] = (float(np.linalg.norm(pos[j] - pos[p]))
                                + (0.0 if branches[p] else self.limb[p]))

    def chain(self, c: int) -> list[int] | None:
        """The deforming joints of an unbranched chain of at most 4 bones from ``c``
        (non-deforming leaves allowed), or None."""
        out: list[int] = []
        j = c
        while True:
            if not self.deforms[j]:
                return out if out and not self.children[j] else None
            out.append(j)
            nxt = [k for k in self.children[j] if self.deforms[k] or self.children[k]]
            if len(out) > 4 or len(nxt) > 1:
                return None
            if not nxt:
                return out
            j = nxt[0]

    def reach(self, h: int, c: int) -> float:
        """How far the subtree of ``c`` (a child of ``h``) reaches from ``h``: its joints and
        the 95th percentile of its deforming bones' own vertices, rig units."""
        stack, reach = [c], 0.0
        while stack:
            k = stack.pop()
            reach = max(reach, float(np.linalg.norm(self.pos[k] - self.pos[h])))
            if len(self.own_points[k]):
                far = np.linalg.norm(self.own_points[k] - self.pos[h], axis=1)
                reach = max(reach, float(np.percentile(far, 95)))
            stack += self.children[k]
        return reach

    def relative_reach(self, h: int, c: int) -> float:
        """:meth:`reach` over the length of the limb ``h`` ends (inf for a root, and for a
        chain reaching beyond a quarter of the rig's height: no hand's finger does)."""
        reach = self.reach(h, c)
        if self.limb[h] <= 0 or reach >= _DIGIT_MAX_HEIGHT * self.scale:
            return float("inf")
        return reach / self.limb[h]

    def digits(self, names: list[str], reach_fraction: float) -> dict[int, str]:
        """Joints of finger-like chains found by shape, with the reason."""
        found: dict[int, str] = {}
        for h in range(len(names)):
            if self.limb[h] <= 0:
                continue
            chains = []
            for c in self.children[h]:
                bones = self.chain(c)
                if bones is not None and self.relative_reach(h, c) < reach_fraction:
                    chains.append(bones)
            if len(chains) >= 3:
                why = (f"digit: one of {len(chains)} small unbranched chains under "
                       f"{part_name(names[h])} (merge_digits)")
                for bones in chains:
                    for b in bones:
                        found[b] = why
        return found


def _mirrored(a: NDArray[np.float64], b: NDArray[np.float64], up: NDArray[np.float64]) -> bool:
    """Are offsets ``a``, ``b`` (3,) from a common parent a left/right pair?"""
    length = max(float(np.linalg.norm(a)), float(np.linalg.norm(b)))
    if length <= 0:
        return False
    return (abs(float(np.linalg.norm(a) - np.linalg.norm(b))) <= 0.15 * length
            and abs(float((a - b) @ up)) <= 0.15 * length
            and float(np.linalg.norm(a - b)) > 0.2 * length)


def _gap(pts: NDArray[np.float64], member_lists: list[NDArray[np.int64]],
         centre: NDArray[np.float64]) -> float:
    """Distance from ``centre`` (3,) to the nearest of the vertices listed."""
    ids = np.concatenate(member_lists) if member_lists else np.zeros(0, dtype=np.int64)
    if not len(ids):
        return float("inf")
    return float(np.linalg.norm(pts[ids] - centre, axis=1).min())


def _settle_roots(count: int, parents: NDArray[np.integer], children: list[list[int]],
                  action: list[Action | None], reason: list[str],
                  members: list[list[NDArray[np.int64]]], mirror: NDArray[np.int64],
                  pts: NDArray[np.float64], merge: Callable[[int, int, str], None],
                  deforming_ancestor: Callable[[int], int]) -> None:
    """Small root parts (see the module docstring, root chains): into their chain's main child
    part, or, a chain small as a whole, into the nearest part. ``action``, ``reason`` and
    ``members`` are updated in place through ``merge``."""
    roots = [j for j in range(count) if action[j] == "part" and deforming_ancestor(j) < 0]
    small = [j for j in roots if reason[j]]
    if len(roots) < 2 or not small:
        return

    def child_parts(r: int) -> list[int]:
        """Part joints whose nearest part ancestor is ``r``."""
        out = []
        for j in range(r + 1, count):
            if action[j] != "part":
                continue
            a = int(parents[j])
            while a >= 0 and action[a] != "part":
                a = int(parents[a])
            if a == r:
                out.append(j)
        return out

    def subtree_vertices(r: int) -> int:
        total, stack = 0, [r]
        while stack:
            j = stack.pop()
            total += sum(len(m) for m in members[j])
            stack += children[j]
        return total

    isolated = []
    for r in small:
        kids = child_parts(r)
        # The main child: not one of a mirrored pair of children, the most vertices below it.
        single = [c for c in kids if mirror[c] < 0 or mirror[c] == c or mirror[c] not in kids]
        if single:
            main = max(single, key=lambda c: (subtree_vertices(c), -c))
            merge(r, main, f"{reason[r]} (a root: merged into its chain's main child)")
        elif not kids:
            isolated.append(r)
    anchors = [j for j in range(count) if action[j] == "part" and j not in isolated]
    if not anchors and isolated:  # every root chain is small: the biggest stays
        biggest = max(isolated, key=lambda j: (sum(len(m) for m in members[j]), -j))
        isolated.remove(biggest)
        anchors = [biggest]
    chosen: dict[int, int] = {}
    for r in sorted(isolated, key=lambda j: (mirror[j] >= 0 and mirror[j] < j, j)):
        k = int(mirror[r])
        if 0 <= k < r and k in chosen and int(mirror[chosen[k]]) in anchors:
            target = int(mirror[chosen[k]])
        else:
            centre = pts[np.concatenate(members[r])].mean(axis=0)

            target = min(anchors, key=lambda a: (_gap(pts, members[a], centre), a))
        chosen[r] = target
        merge(r, target, f"{reason[r]} (a root chain: merged into the nearest part)")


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
    dom, _ = dominant_joints(kept_i, kept_w, pts, skeleton)
    # Vertex ids per dominant joint, from one stable sort.
    order = np.argsort(dom, kind="stable")
    starts = np.searchsorted(dom[order], np.arange(count + 1))
    own = [order[starts[j]:starts[j + 1]] for j in range(count)]

    members: list[list[NDArray[np.int64]]] = [[own[j]] for j in range(count)]
    member_joints: list[set[int]] = [{j} for j in range(count)]
    action: list[Action | None] = [None] * count
    reason = [""] * count
    merged_into = [-1] * count
    mirror = mirror_joints(skeleton, up_axis, scale)
    shape = _DigitShape(parents, children, deforms, pos, [pts[own[j]] for j in range(count)],
                        scale)
    shaped_digits = shape.digits(names, opts.digit_reach) if opts.merge_digits else {}

    def deforming_ancestor(j: int) -> int:
        a = int(parents[j])
        while a >= 0 and not deforms[a]:
            a = int(parents[a])
        return a

    def size_of(j: int) -> int:
        return sum(len(m) for m in members[j])

    def merge(j: int, target: int, why: str) -> None:
        action[j], reason[j], merged_into[j] = "merged", why, target
        members[target].extend(members[j])
        member_joints[target] |= member_joints[j]
        members[j] = []

    def named_reason(j: int) -> str:
        local = part_name(names[j])
        if _TWIST.search(local):
            return "twist/roll bone"
        if opts.merge_digits and _is_digit(j, names, parents, children):
            # A named digit as long as its limb is a wing's finger, not a hand's: it stays.
            top = j
            while int(parents[top]) >= 0 and _is_digit(int(parents[top]), names, parents,
                                                       children):
                top = int(parents[top])
            hand = int(parents[top])
            if hand < 0 or shape.relative_reach(hand, top) < _NAMED_DIGIT_REACH:
                return "finger/toe bone (merge_digits)"
        return shaped_digits.get(j, "")

    def size_reason(j: int) -> str:
        n_members = size_of(j)
        if n_members == 0:
            return "no vertex has it as strongest influence"
        if n_members < opts.min_vertices:
            return f"only {n_members} vertices (fewer than {opts.min_vertices})"
        size = _half_diagonal(pts[np.concatenate(members[j])], bind[j])
        if size < min_size:
            return f"small: vertex box half-diagonal {size:.4g} < minimum {min_size:.4g}"
        return ""

    # Leaves first, a mirrored pair together: a joint's subtree height orders the groups (the
    # higher of the pair's two), so every child is decided before its parent.
    subtree_height = np.zeros(count, dtype=np.int64)
    for j in range(count - 1, -1, -1):  # parents precede children
        p = int(parents[j])
        if p >= 0:
            subtree_height[p] = max(subtree_height[p], subtree_height[j] + 1)
    groups: dict[int, list[int]] = {}
    for j in range(count):
        k = int(mirror[j])
        if 0 <= k < j:
            continue
        group = [j] if k < 0 or k == j else [j, k]
        groups[j] = group
    decide_order = sorted(groups, key=lambda j: (max(int(subtree_height[g]) for g in groups[j]),
                                                 -j))
    kept_as_mirror: dict[int, str] = {}
    for key in decide_order:
        group = groups[key]
        whys = {}
        for j in group:
            if not deforms[j]:
                action[j], reason[j] = "skipped", _skip_reason(names[j], not children[j])
            else:
                whys[j] = named_reason(j) or size_reason(j)
        if len(whys) == 2:
            a, b = whys
            # The same decision on both sides: a pair keeps two parts when one side is
            # significant and the other only falls short of a size or count threshold.
            if bool(whys[a]) != bool(whys[b]):
                weak = a if whys[a] else b
                strong = b if weak == a else a
                if named_reason(weak) or size_of(weak) == 0:
                    whys[strong] = f"its mirror {part_name(names[weak])} merges: {whys[weak]}"
                else:
                    kept_as_mirror[weak] = (f"kept as the mirror of {part_name(names[strong])} "
                                            f"(alone: {whys[weak]})")
                    whys[weak] = ""
        for j, why in whys.items():
            target = deforming_ancestor(j) if why else -1
            if target >= 0:
                merge(j, target, why)
            elif size_of(j) == 0:
                action[j], reason[j] = "skipped", "no vertex has it as strongest influence (a root)"
            else:
                action[j] = "part"
                reason[j] = why  # a small root keeps a part for now: see the root chains

    _settle_roots(count, parents, children, action, reason, members, mirror, pts, merge,
                  deforming_ancestor)
    for j in range(count):
        if action[j] == "part":
            reason[j] = kept_as_mirror.get(j, "significant deforming bone")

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
                  if a != b and (_mirrored(offsets[a], offsets[b], up) or mirror[a] == b)}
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
            tail_point = end_tip(vertices, pos[j], bone_dir, up, scale,
                                 parent_dir=None if bone_dir is None else -bone_dir)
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
    points, idx, wts = rig_influences(rig, fitting=True)
    return auto_parts(rig.skeleton, points, idx, wts, rig.height(), rig.meters_per_unit,
                      rig.up_axis, options)
