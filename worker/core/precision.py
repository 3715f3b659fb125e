"""Fit animation samples to what UsdSkel can store without letting rounding accumulate.

UsdSkel's SkelAnimation stores ``scales`` as ``half3[]`` (11-bit mantissa: a scale of 1.0295
becomes 1.0293). Rounded independently, each joint's scale error moves every descendant, so
errors add up along a chain (2.8e-4 x height on a squash-and-stretch rig). Instead, joints are
re-expressed level by level against their parents' *rounded* transforms: each joint's local
transform is recomputed from its exact world transform relative to the rounded parent, then
its scale is rounded. A joint's world position is then exact up to float32, and the only
remaining error is its own scale rounding, seen by its own vertices. That error is
``R (s - s_rounded) * (v - c)`` for a vertex ``v`` in joint space when the translation is
shifted by ``R (s - s_rounded) * c``: zero at a pivot ``c``, which :func:`scale_pivots` puts at
the centre of the joint's vertices, halving the largest error.
"""

from __future__ import annotations

import threading
import weakref

import numpy as np
from numpy.typing import NDArray

from worker.core import transforms as tf
from worker.core.rig import Animation, Rig


def half_exact(scales: NDArray[np.floating]) -> bool:
    """True when every scale survives the round trip through float16 unchanged."""
    s = np.asarray(scales, dtype=np.float64)
    return bool(np.array_equal(s.astype(np.float16).astype(np.float64), s))


def scale_pivots(rig: Rig, min_weight: float = 0.25) -> NDArray[np.float64]:
    """(j, 3) per joint, the bounding-box centre (joint bind space) of the vertices it moves
    with at least ``min_weight``; the origin for joints that move none."""
    count = rig.skeleton.joint_count
    lo = np.full((count, 3), np.inf)
    hi = np.full((count, 3), -np.inf)
    inv_bind = tf.invert_affine(rig.skeleton.bind_world)
    for mesh in rig.meshes:
        points = mesh.bind_points()
        rows, cols = np.nonzero(mesh.joint_weights >= min_weight)
        joints = mesh.joint_indices[rows, cols]
        local = np.einsum("nij,nj->ni", inv_bind[joints, :3, :3], points[rows]) \
            + inv_bind[joints, :3, 3]
        _extremes_by_joint(lo, hi, joints, local)
    moved = np.isfinite(lo).all(axis=1)
    centre = np.zeros((count, 3))
    centre[moved] = (lo[moved] + hi[moved]) / 2
    return centre


def _extremes_by_joint(lo: NDArray[np.float64], hi: NDArray[np.float64],
                       joints: NDArray[np.integer], points: NDArray[np.float64]) -> None:
    """``np.minimum.at(lo, joints, points)`` and ``np.maximum.at(hi, ...)``, the same bits.

    Grouped by a stable sort and reduced per group in the points' order, as ``.at`` does (min and
    max are exact); the order only shows in the sign of a zero (``min(-0.0, 0.0)`` is its second
    operand), so joints with a zero extreme are done again with ``.at``.
    """
    if len(joints) == 0:
        return
    by_joint = np.argsort(joints, kind="stable")
    grouped = joints[by_joint]
    starts = np.flatnonzero(np.r_[True, grouped[1:] != grouped[:-1]])
    owners = grouped[starts]
    sorted_points = points[by_joint]
    lo_before, hi_before = lo[owners], hi[owners]
    lo[owners] = np.minimum(lo_before, np.minimum.reduceat(sorted_points, starts, axis=0))
    hi[owners] = np.maximum(hi_before, np.maximum.reduceat(sorted_points, starts, axis=0))
    redo = ((lo[owners] == 0) | (hi[owners] == 0)).any(axis=1)
    if redo.any():
        zero = owners[redo]
        lo[zero], hi[zero] = lo_before[redo], hi_before[redo]
        again = np.isin(joints, zero)
        np.minimum.at(lo, joints[again], points[again])
        np.maximum.at(hi, joints[again], points[again])


def fit_to_half_scales(anim: Animation, parents: NDArray[np.integer],
                       pivots: NDArray[np.floating] | None = None) -> Animation:
    """An equivalent clip whose scales are float16-exact, with error feedback (see module).

    Parameters
    ----------
    anim : Animation
    parents : (j,) int
        Parents-first hierarchy.
    pivots : (j, 3) float, optional
        Joint-space points where each joint's rounding error is made zero
        (:func:`scale_pivots`); the joint origins by default.

    Returns
    -------
    Animation
        ``anim`` itself when its scales are already float16-exact (the usual case).
    """
    if half_exact(anim.scales):
        return anim
    pivots_arr = None if pivots is None else np.asarray(pivots, dtype=np.float64)
    depth = tf.joint_depths(parents)
    levels = int(depth.max(initial=0)) + 1
    has_children = np.zeros(len(depth), dtype=bool)
    has_children[parents[parents >= 0]] = True
    # Joint-major, level after level: a level's joints are one contiguous block of every array.
    order = np.argsort(depth, kind="stable")
    bounds = np.searchsorted(depth[order], np.arange(levels + 1))
    source_t, source_r, source_s = (
        np.ascontiguousarray(np.swapaxes(a, 0, 1)[order], dtype=np.float64)
        for a in (anim.translations, anim.rotations, anim.scales))
    out_t, out_r, out_s = (np.zeros(s.shape, dtype=a.dtype) for s, a in
                           ((source_t, anim.translations), (source_r, anim.rotations),
                            (source_s, anim.scales)))
    # Every parent is one level up: only the previous level's joints with children are kept,
    # with their exact world transform, their rounded one and its inverse (inverted once, when
    # made, not once per child). ``slot``: a joint's index in those.
    slot = np.zeros(len(depth), dtype=np.intp)
    world = rounded_world = rounded_inverse = np.zeros((0, anim.frame_count, 4, 4))
    # The exact world transforms are made here level by level too (Animation.world_matrices'
    # arithmetic, the same bits), so that every array of a level stays small.
    for level in range(levels):
        block = slice(bounds[level], bounds[level + 1])
        joints = order[block]
        exact = tf.compose_trs(source_t[block], source_r[block], source_s[block])
        if level == 0:
            relative = exact
        else:
            above = slot[parents[joints]]
            if not np.array_equal(above, np.arange(len(world))):  # else: one child each, in order
                world, rounded_inverse = world[above], rounded_inverse[above]
            exact = world @ exact
            relative = rounded_inverse @ exact
        t, r, s = tf.decompose_trs(relative)
        rounded = s.astype(np.float16).astype(np.float64)
        # The rotation as a matrix, for the pivot shift and the rounded transform (the sign
        # flip of the quaternion below gives the same matrix, bit for bit).
        rotation_matrices = None
        if pivots_arr is not None:
            rotation_matrices = tf.quat_to_matrix3(r)
            shift = (s - rounded) * pivots_arr[joints][:, None, :]
            t = t + np.einsum("...ij,...j->...i", rotation_matrices, shift)
        # Keep rotations sign-continuous with the source so interpolation takes the short way.
        source = source_r[block]
        dot = r[..., 0] * source[..., 0]
        for c in (1, 2, 3):  # summed in np.sum's order: the same sign, bit for bit
            dot += r[..., c] * source[..., c]
        r = np.where((dot < 0)[..., None], -r, r)
        out_t[block], out_r[block], out_s[block] = t, r, rounded
        parent_of = has_children[joints]
        if not parent_of.any():
            continue
        if not parent_of.all():
            t, r, rounded, exact = t[parent_of], r[parent_of], rounded[parent_of], \
                exact[parent_of]
            if rotation_matrices is not None:
                rotation_matrices = rotation_matrices[parent_of]
        if rotation_matrices is None:
            rotation_matrices = tf.quat_to_matrix3(r)
        local = tf.affine_from_parts(t, rotation_matrices, rounded)
        inner = joints[parent_of]
        if level > 0:
            above = slot[parents[inner]]
            if not np.array_equal(above, np.arange(len(rounded_world))):
                rounded_world = rounded_world[above]
            local = rounded_world @ local
        rounded_world = local
        rounded_inverse = tf.invert_affine(rounded_world)
        world = exact
        slot[inner] = np.arange(len(inner))
    position = np.zeros_like(order)
    position[order] = np.arange(len(order))
    translations, rotations, scales = (np.ascontiguousarray(np.swapaxes(a[position], 0, 1))
                                       for a in (out_t, out_r, out_s))
    return Animation(anim.name, anim.fps, anim.start_frame, translations, rotations, scales)


_stored_lock = threading.Lock()
_stored: dict[tuple[int, ...], tuple[list[weakref.ref[object]], list[Animation]]] = {}
"""The last results of :func:`stored_animations`, by the identity of what they depend on (the
skeleton, the meshes, the clips); an entry goes when any of those objects does."""


def stored_animations(rig: Rig) -> list[Animation]:
    """Every clip exactly as the USD writer stores it: scales fitted to float16 with error
    feedback, translations and rotations rounded to float32 (SkelAnimation's value types).

    Anything derived from the written stage's animation (baked collider transforms, QA over
    animation, previews) uses these, so it matches what UsdSkel computes from the file.

    One fit asks for them several times (the rig writer, the baked collider transforms, QA,
    previews): the result is remembered for as long as the rig's skeleton, meshes and clips
    live, and computed once. Rig arrays are values (the pipeline makes new rigs with
    ``dataclasses.replace``, it never writes into a loaded rig's arrays), so the objects'
    identity is their content. The returned list is new; its clips are shared, read-only.
    """
    owners = _owners(rig)
    key = tuple(id(o) for o in owners)
    with _stored_lock:
        hit = _stored.get(key)
    if hit is not None and all(ref() is o for ref, o in zip(hit[0], owners, strict=True)):
        return list(hit[1])
    out = _stored_animations(rig)
    _remember(owners, out)
    return list(out)


def keep_stored(rig: Rig, stored: list[Animation]) -> None:
    """Remember ``stored`` as ``rig``'s :func:`stored_animations`: they were computed from an
    equal rig elsewhere (the process that handed this one ``rig`` by pickle)."""
    if len(stored) != len(rig.animations):
        raise ValueError(f"{len(stored)} stored clips for {len(rig.animations)} clips")
    _remember(_owners(rig), list(stored))


def _owners(rig: Rig) -> list[object]:
    """What a rig's stored clips depend on (the cache's key is their identity)."""
    return [rig.skeleton, *rig.meshes, *rig.animations]


def _remember(owners: list[object], out: list[Animation]) -> None:
    for anim in out:
        for array in (anim.translations, anim.rotations, anim.scales):
            array.flags.writeable = False
    key = tuple(id(o) for o in owners)

    def forget(_: object, key: tuple[int, ...] = key) -> None:
        with _stored_lock:
            _stored.pop(key, None)

    refs: list[weakref.ref[object]] = [weakref.ref(o, forget) for o in owners]
    with _stored_lock:
        _stored[key] = (refs, out)


def _stored_animations(rig: Rig) -> list[Animation]:
    anims = rig.animations
    inexact = [i for i, a in enumerate(anims) if not half_exact(a.scales)]
    pivots = scale_pivots(rig) if inexact else None
    fitted = list(anims)
    if len(inexact) > 1:
        # One pass over all the clips that need it, joined along the frame axis: every step
        # is per frame, so the result is the same as clip by clip, without paying the
        # per-level work once per clip (a rig with 9 slightly-off clips: 3x faster).
        joined = Animation("", 1.0, 0.0,
                           *(np.concatenate([getattr(anims[i], key) for i in inexact])
                             for key in ("translations", "rotations", "scales")))
        together = fit_to_half_scales(joined, rig.skeleton.parents, pivots)
        ends = np.cumsum([anims[i].frame_count for i in inexact])
        for i, end in zip(inexact, ends, strict=True):
            a, start = anims[i], int(end) - anims[i].frame_count
            part = slice(start, int(end))
            fitted[i] = Animation(a.name, a.fps, a.start_frame, together.translations[part],
                                  together.rotations[part], together.scales[part])
    elif inexact:
        fitted[inexact[0]] = fit_to_half_scales(anims[inexact[0]], rig.skeleton.parents, pivots)
    return [Animation(f.name, f.fps, f.start_frame,
                      f.translations.astype(np.float32).astype(np.float64),
                      f.rotations.astype(np.float32).astype(np.float64),
                      f.scales.astype(np.float16).astype(np.float64))
            for f in fitted]
