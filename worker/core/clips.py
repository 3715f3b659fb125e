"""Which clip of a rig is the default one: ranked by joint motion, pure numpy.

Files often carry clips nobody wants to see first: every Mixamo FBX download holds a static
"Take 001" beside the real motion, Blender exports put a 2-frame rest action first. The default
clip is what the stage's time range, the skeleton's bound animation (the ``animationClip``
variant selection), the collider time samples, the preview contact sheet's first row and the
baked default layer all use, so it is chosen here, once:

1. a clip the user asked for by name (``capfit fit --clip NAME``, the job option ``clip``);
   an unknown name is ``CLIP_UNKNOWN``, listing the clips;
2. else the clip the file declares active (:attr:`worker.core.rig.Rig.active_clip`: FBX's
   ``ActiveAnimStackName`` or legacy ``Takes: Current``, USD's bound
   ``skel:animationSource``), unless nothing moves in it;
3. else the clip with the most joint motion (:func:`clip_motion`);
4. when no clip moves at all: the declared active clip, else the first clip in file order.

A clip in which no joint moves is reported (``CLIP_STATIC``, info) and is never chosen by
rules 2 and 3; asked for by name (rule 1), it is used all the same.

Joint motion is measured on the deforming joints (those carrying skin weight; all joints when
none does), so a clip that only moves IK or control bones counts as static: the character
stands still in it.
"""

from __future__ import annotations

import threading
import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

from worker.core.rig import Animation, Rig
from worker.issues import CapfitError, Issue, issue

T = TypeVar("T")

STATIC_TOLERANCE = 1e-5
"""A clip is static when no probe point of any deforming joint travels more than this share of
the rig's height (1.8e-5 m on a 1.8 m character; exporter float noise is around 1e-7)."""

PROBE_REACH = 0.1
"""Probe points sit at the joint and at this share of the rig's height along each of its local
axes, so a joint that only rotates in place (a spinning bone) moves them too: with the static
tolerance this detects rotations from about 1e-4 rad (0.006 degrees)."""

FRAMES_PER_CHUNK = 256
"""Frames evaluated at once (bounds memory on long clips: 256 x joints x 4 x 4 floats)."""

DECLARED_BY = {
    "fbx": "the FBX file's active animation stack",
    "usd": "the skeleton's bound skel:animationSource",
}
"""How each format declares its active clip, for the report's reason (``usd`` stands for every
USD suffix)."""


@dataclass(frozen=True)
class ClipMotion:
    """How much one clip moves.

    Attributes
    ----------
    name : str
    motion : float
        Sum over the deforming joints of their probe points' mean travel (the diagonal of
        each point's bounding box over the clip), as a multiple of the rig's height.
    largest : float
        The largest travel of one probe point, as a share of the rig's height.
    static : bool
        ``largest <= STATIC_TOLERANCE``: no joint moves.
    """

    name: str
    motion: float
    largest: float
    static: bool


@dataclass(frozen=True)
class ClipChoice:
    """The default clip and why.

    Attributes
    ----------
    index : int or None
        Position of the default clip in ``rig.animations`` (None: the rig has no clip).
    name : str or None
    reason : str
        One sentence for the report (``CLIP_DEFAULT``).
    rule : str
        ``requested``, ``declared``, ``most_motion``, ``all_static_declared``,
        ``all_static_first`` or ``none``.
    clips : tuple of ClipMotion
        Every clip in file order.
    """

    index: int | None
    name: str | None
    reason: str
    rule: str
    clips: tuple[ClipMotion, ...] = ()

    def issues(self, file: str = "") -> list[Issue]:
        """``CLIP_STATIC`` per static clip, then ``CLIP_DEFAULT`` (both info)."""
        found = [issue("CLIP_STATIC", c.name, file, clip=c.name) for c in self.clips if c.static]
        if self.name is not None:
            found.append(issue("CLIP_DEFAULT", self.name, file, clip=self.name,
                               reason=self.reason))
        return found


def deforming_joints(rig: Rig) -> NDArray[np.int64]:
    """Joints that carry skin weight in any mesh (all joints when none does).

    Returns
    -------
    joints : (d,) int64, sorted
    """
    used: set[int] = set()
    for mesh in rig.meshes:
        if mesh.rigid_joint is not None:
            used.add(int(mesh.rigid_joint))
        weighted = mesh.joint_weights > 0
        used.update(int(j) for j in np.unique(mesh.joint_indices[weighted]))
    count = rig.skeleton.joint_count
    joints = sorted(j for j in used if 0 <= j < count)
    return np.array(joints if joints else range(count), dtype=np.int64)


def clip_motion(rig: Rig, anim: Animation, joints: NDArray[np.int64] | None = None
                ) -> ClipMotion:
    """Measure how far the deforming joints of ``rig`` move over ``anim``.

    Each joint carries four probe points: its origin and one point at ``PROBE_REACH`` x height
    along each local axis. A point's travel is the diagonal of its bounding box over the clip.

    Parameters
    ----------
    rig : Rig
    anim : Animation
        ``(frames, j, ...)`` samples of the rig's ``j`` joints.
    joints : (d,) int64, optional
        Joints to measure (default :func:`deforming_joints`).
    """
    if joints is None:
        joints = deforming_joints(rig)
    height = rig.height()
    scale = height if np.isfinite(height) and height > 0 else 1.0
    reach = PROBE_REACH * scale
    if anim.frame_count == 0 or len(joints) == 0:
        return ClipMotion(anim.name, 0.0, 0.0, True)
    # (4, 4) homogeneous probe points in joint space, one per column: origin, +x, +y, +z.
    probes = np.zeros((4, 4))
    probes[3, :] = 1.0
    probes[0, 1] = probes[1, 2] = probes[2, 3] = reach
    low = np.full((len(joints), 3, 4), np.inf)
    high = np.full((len(joints), 3, 4), -np.inf)
    parents = rig.skeleton.parents
    for start in range(0, anim.frame_count, FRAMES_PER_CHUNK):
        frames = list(range(start, min(start + FRAMES_PER_CHUNK, anim.frame_count)))
        world = anim.world_matrices(parents, frames)[:, joints]  # (f, d, 4, 4)
        points = (world @ probes)[:, :, :3, :]  # (f, d, 3, 4)
        low = np.minimum(low, points.min(axis=0))
        high = np.maximum(high, points.max(axis=0))
    travel = np.linalg.norm(high - low, axis=1)  # (d, 4)
    largest = float(travel.max()) / scale
    motion = float(travel.mean(axis=1).sum()) / scale
    return ClipMotion(anim.name, motion, largest, largest <= STATIC_TOLERANCE)


_motions_lock = threading.Lock()
_motions_kept: dict[tuple[int, ...], tuple[list[weakref.ref[object]], tuple[ClipMotion, ...]]] = {}
"""Clip motions by the identity of what they are measured on (skeleton, meshes, clips); an
entry goes when any of those objects does."""


def _motions(rig: Rig) -> tuple[ClipMotion, ...]:
    """:func:`clip_motion` of every clip on the deforming joints, measured once for as long as
    the rig's skeleton, meshes and clips live: rig arrays are values (the pipeline builds new
    rigs, it never writes into a loaded rig's arrays), so a queue worker that kept a loaded rig
    (:mod:`worker.exchange.rig_cache`) does not measure it again for the next job."""
    owners: list[object] = [rig.skeleton, *rig.meshes, *rig.animations]
    key = (hash(rig.up_axis), *(id(o) for o in owners))  # the height is along the up axis
    with _motions_lock:
        hit = _motions_kept.get(key)
    if hit is not None and all(ref() is o for ref, o in zip(hit[0], owners, strict=True)):
        return hit[1]
    joints = deforming_joints(rig)
    clips = tuple(clip_motion(rig, a, joints) for a in rig.animations)

    def forget(_: object, key: tuple[int, ...] = key) -> None:
        with _motions_lock:
            _motions_kept.pop(key, None)

    refs: list[weakref.ref[object]] = [weakref.ref(o, forget) for o in owners]
    with _motions_lock:
        _motions_kept[key] = (refs, clips)
    return clips


def choose_default_clip(rig: Rig, requested: str | None = None) -> ClipChoice:
    """The default clip of ``rig`` (see the module docstring for the rules).

    Parameters
    ----------
    rig : Rig
        ``rig.active_clip`` is the clip the file declares active, if any.
    requested : str, optional
        A clip name asked for by the user; matched exactly.

    Raises
    ------
    CapfitError
        ``CLIP_UNKNOWN`` when ``requested`` names no clip of the rig.
    """
    anims = rig.animations
    names = [a.name for a in anims]
    if requested is not None and requested not in names:
        raise CapfitError("CLIP_UNKNOWN", requested, rig.source_path, clip=requested,
                          clips=_listing(names))
    if not anims:
        return ClipChoice(None, None, "the file has no clip", "none")
    clips = _motions(rig)
    declared = names.index(rig.active_clip) if rig.active_clip in names else None
    kind = "usd" if rig.source_format.startswith("usd") else rig.source_format
    by = DECLARED_BY.get(kind, "the file's active clip")
    if requested is not None:
        index = names.index(requested)
        still = " (no joint moves in it)" if clips[index].static else ""
        return ClipChoice(index, requested, f"requested{still}", "requested", clips)
    if declared is not None and not clips[declared].static:
        return ClipChoice(declared, names[declared], f"declared active: {by}", "declared",
                          clips)
    moving = [i for i, c in enumerate(clips) if not c.static]
    if moving:
        index = max(moving, key=lambda i: (clips[i].motion, -i))
        runner = sorted((i for i in moving if i != index), key=lambda i: -clips[i].motion)
        reason = f"the most joint motion, {clips[index].motion:.3g} x height"
        if runner:
            reason += f" (next: '{names[runner[0]]}', {clips[runner[0]].motion:.3g})"
        if declared is not None:
            reason += f"; {by} '{names[declared]}' is static"
        return ClipChoice(index, names[index], reason, "most_motion", clips)
    if declared is not None:
        return ClipChoice(declared, names[declared],
                          f"no clip moves; declared active: {by}", "all_static_declared", clips)
    return ClipChoice(0, names[0], "no clip moves; the first clip in the file",
                      "all_static_first", clips)


def default_first(items: Sequence[T], index: int | None) -> list[T]:
    """``items`` (clips, or anything listed per clip) with item ``index`` moved to the front,
    the others in file order.

    The writer, the previews and the GLB export take the first clip as the default one.
    """
    clips = list(items)
    if index is None or index == 0:
        return clips
    return [clips[index], *clips[:index], *clips[index + 1:]]


def _listing(names: Sequence[str], limit: int = 20) -> str:
    if not names:
        return "the file has none"
    shown = ", ".join(f"'{n}'" for n in names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")
