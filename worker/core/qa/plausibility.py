"""Size, orientation (spine and limbs) and capsule size against the body (see
:mod:`worker.core.qa`, *Plausibility*)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from worker.core.fitting import CapsuleFit
from worker.core.geometry import column_range
from worker.core.qa.results import AXIS_INDEX, Plausibility, Spine
from worker.core.qa.settings import QASettings
from worker.core.rig import Rig
from worker.issues import Issue, issue


def deforming_tree(rig: Rig) -> tuple[NDArray[np.bool_], NDArray[np.int64]]:
    """The joints with a skin weight, each under its nearest deforming ancestor.

    Returns
    -------
    deforming : (j,) bool
    parent : (j,) int64
        Nearest deforming ancestor, ``-1`` for none (also for non-deforming joints).
    """
    skel = rig.skeleton
    deforming = np.zeros(skel.joint_count, dtype=bool)
    for mesh in rig.meshes:
        live = mesh.fitting_weights() > 0
        deforming[mesh.joint_indices[live]] = True
    parent = np.full(skel.joint_count, -1, dtype=np.int64)
    for j in range(skel.joint_count):  # parents first: a parent's answer is known
        p = int(skel.parents[j])
        while p >= 0 and not deforming[p]:
            p = int(skel.parents[p])
        parent[j] = p if deforming[j] else -1
    return deforming, parent


def _tilt(direction: NDArray[np.float64], axis: NDArray[np.float64]) -> float:
    """Degrees between ``direction`` and the unit ``axis``."""
    norm = float(np.linalg.norm(direction))
    if norm <= 0:
        return float("nan")
    return math.degrees(math.acos(max(-1.0, min(1.0, float(direction @ axis) / norm))))


def find_spine(rig: Rig) -> Spine | None:
    """Hips, chest and limb directions of the deforming skeleton, or ``None`` when no
    deforming joint has three children (see the module docstring)."""
    skel = rig.skeleton
    deforming, parent = deforming_tree(rig)
    kids: list[list[int]] = [[] for _ in range(skel.joint_count)]
    for child in np.flatnonzero(parent >= 0).tolist():
        kids[int(parent[child])].append(child)
    hips = next((j for j in range(skel.joint_count) if deforming[j] and len(kids[j]) >= 3), None)
    if hips is None:
        return None
    size = np.zeros(skel.joint_count, dtype=np.int64)
    for j in range(skel.joint_count - 1, -1, -1):  # children first
        size[j] = 1 + sum(int(size[c]) for c in kids[j])
    pos = skel.bind_positions()
    up = np.eye(3)[AXIS_INDEX[rig.up_axis]]
    first = max(kids[hips], key=lambda c: int(size[c]))  # ties: the first child
    chest = first
    while len(kids[chest]) in (1, 2):
        chest = max(kids[chest], key=lambda c: int(size[c]))
    tilt = _tilt(pos[chest] - pos[hips], up)
    limb_tilts = []
    for c in kids[hips]:
        if c == first:
            continue
        stack, members = [c], []
        while stack:
            k = stack.pop()
            members.append(k)
            stack.extend(kids[k])
        far = max(members, key=lambda k: float(np.linalg.norm(pos[k] - pos[hips])))
        limb_tilts.append(_tilt(pos[far] - pos[hips], -up))
    if math.isnan(tilt):
        return None
    return Spine(hips, chest, tilt, [t for t in limb_tilts if not math.isnan(t)],
                 skel.names[hips], skel.names[chest])


def plausibility(rig: Rig, fits: Sequence[CapsuleFit], cfg: QASettings,
                 points: NDArray[np.floating] | None = None
                 ) -> tuple[Plausibility | None, list[tuple[Issue, str | None]]]:
    """Size, orientation and capsule-size checks of a fitted character.

    Returns
    -------
    figures : Plausibility or None
        ``None`` for a rig without mesh points.
    issues : list of (Issue, part or None)
        ``QA_UNUSUAL_SIZE`` (info), ``QA_ORIENTATION`` (warning), ``QA_CAPSULE_OVERSIZE``
        (warning, with the part it counts against).

    ``points``: the rig's bind points, when already at hand.
    """
    base = cfg.base
    pts = rig.bind_points() if points is None else np.asarray(points)
    if len(pts) == 0:
        return None, []
    mpu = rig.meters_per_unit
    box_lo, box_hi = column_range(pts)
    ext = box_hi - box_lo
    extents = (float(ext[0] * mpu), float(ext[1] * mpu), float(ext[2] * mpu))
    spine = find_spine(rig)
    figures = Plausibility(extents, rig.up_axis, spine, False)
    out: list[tuple[Issue, str | None]] = []
    if not base.size_min_m <= figures.size <= base.size_max_m:
        out.append((issue("QA_UNUSUAL_SIZE", "", size=f"{figures.size:.4g}",
                          height=f"{figures.up_extent:.4g}", up=rig.up_axis,
                          minimum=f"{base.size_min_m:g}", maximum=f"{base.size_max_m:g}"), None))
    if spine is not None:
        down = any(t <= base.limb_down_tilt_max for t in spine.limb_tilts)
        # No test on the extents themselves: a T-posed character on its side is as tall as
        # it is long (the arm span upright), and T-posed ones standing are as wide as tall.
        flat = spine.tilt >= base.spine_tilt_min and not down
        upside_down = spine.tilt > 180 - base.spine_tilt_min
        figures.lying = flat or upside_down
        if figures.lying:
            names = rig.skeleton.names
            out.append((issue(
                "QA_ORIENTATION", f"joint {names[spine.hips]}, joint {names[spine.chest]}",
                how="upside down" if upside_down else "on its side or back",
                hips=names[spine.hips], chest=names[spine.chest], tilt=f"{spine.tilt:.0f}",
                up=rig.up_axis, up_extent=f"{figures.up_extent:.3g}",
                horizontal=f"{figures.horizontal_extent:.3g}"), None))
    size = max(float(ext.max()), 1e-300)
    for f in fits:
        limit = cfg.of(f.part).capsule_radius_fraction_max
        if f.radius > limit * size:
            out.append((issue("QA_CAPSULE_OVERSIZE", f"part {f.part}", part=f.part,
                              radius=f"{f.radius * mpu:.3g}", share=f"{f.radius / size:.0%}",
                              extent=f"{size * mpu:.3g}", maximum=f"{limit:.0%}"), f.part))
    return figures, out
