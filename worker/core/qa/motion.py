"""QA of the animation: sampled frames, skinned members against moving capsules, each part's
worst frame per clip (see :mod:`worker.core.qa`, *Animation* and *Sampling*)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from worker.core import transforms as tf
from worker.core.fitting import CapsuleFit
from worker.core.geometry import capsule_endpoints, point_segment_distances
from worker.core.influences import concatenate_influences
from worker.core.qa.coverage import outside_rows, outside_rows_with
from worker.core.qa.overlaps import collider_transforms, overlap_depths
from worker.core.qa.results import ClipPart, ClipResult, Outside, Overlap, SamplingUsed
from worker.core.qa.settings import QASampling, QASettings
from worker.core.rig import Animation, Rig
from worker.core.skinning import BlendMatrix, skin_frame, skin_poses


def sample_frames(frame_count: int, limit: int) -> NDArray[np.int64]:
    """At most ``limit`` evenly spaced sample indices of a clip, first and last included."""
    if frame_count <= 0 or limit <= 0:
        return np.zeros(0, dtype=np.int64)
    if frame_count <= limit:
        return np.arange(frame_count, dtype=np.int64)
    return np.unique(np.round(np.linspace(0, frame_count - 1, limit)).astype(np.int64))


def frame_budget(frame_counts: Sequence[int], per_clip: int, total: int) -> list[int]:
    """Samples per clip: ``min(frames, per_clip)``, scaled down (at least 1 each) so that the
    sum stays within ``total`` where possible."""
    want = [min(c, per_clip) for c in frame_counts]
    if sum(want) <= total or not want:
        return want
    factor = total / sum(want)
    return [max(1, min(w, math.floor(w * factor))) if w else 0 for w in want]


FLOAT64_VERTEX_FRAMES = 2_000_000
"""QA's first animation pass skins in float64 up to this many vertex-frames (selection x
sampled frames) when no part is sampled, float32 otherwise (:func:`evaluate`, *Sampling*)."""


CANDIDATE_FRAMES = 3
"""A sampled part's worst frame of a clip is the worst, measured on all its member vertices,
of the frames that are worst on its sample (:func:`evaluate`, *Sampling*)."""


RIGID_MOTION_TOLERANCE = 1e-12
"""A joint's skinning matrix counts as a rigid motion when its 3 x 3 part is orthonormal
within this (largest entry of ``R^T R - I``): distances then change by at most 1.5 times this
share (float64 rotations from float64 data; float32 data is ~1e-7 off)."""


MAX_BLEND_JOINTS = 24
"""A part's float64 second pass uses :class:`BlendMatrix` (one product for all its frames)
when its vertices use at most this many joints, else :func:`skin_frame` frame by frame."""


FIRST_PASS_BLOCK = 1024
"""Vertices per :class:`BlendMatrix` block of the first pass (a body part's stretch of the
mesh: a few joints, where 8192 vertices span most of a 65-joint rig's)."""


FEW_BOUND_VERTICES = 64
"""Fewer members bound to the capsule's joint alone are skinned with the others (measuring
them apart, :func:`_rigid_distances`, costs more numpy calls than it saves)."""


SMALL_PART_VERTICES = 2048
"""Up to this many vertices the second pass blends each vertex's matrices for all its poses
at once (:func:`skin_poses`)."""


def _distinct(vertices: NDArray[np.integer], count: int) -> NDArray[np.int64]:
    """Sorted distinct vertex indices (a mask, not a sort: linear in ``count``)."""
    mask = np.zeros(count, dtype=bool)
    mask[np.asarray(vertices, dtype=np.int64)] = True
    return np.flatnonzero(mask)


def _spread_sample(vertices: NDArray[np.int64], limit: int) -> NDArray[np.int64]:
    """At most ``limit`` of sorted ``vertices``, evenly spaced through them (first and last
    kept). Vertex order follows the mesh (rings, strips, patches), so an even stride through
    it is a spatially stratified sample of the part."""
    if limit <= 0 or len(vertices) <= limit:
        return vertices
    return vertices[np.unique(np.round(np.linspace(0, len(vertices) - 1, limit)).astype(np.int64))]


def _sole_joints(joint_indices: NDArray[np.integer], joint_weights: NDArray[np.floating]
                 ) -> NDArray[np.int64]:
    """(n,) per vertex the joint it is skinned to alone with weight exactly 1 (the other
    weights zero), ``-1`` for a blended vertex: LBS moves such a vertex by that joint's
    skinning matrix only."""
    w = np.asarray(joint_weights)
    idx = np.asarray(joint_indices, dtype=np.int64)
    one = w == 1.0
    # Exactly one non-zero weight, and it is 1 (a joint listed twice adds up: not alone).
    alone = one.any(axis=1) & (np.count_nonzero(w, axis=1) == 1)
    return np.asarray(np.where(alone, idx[np.arange(len(idx)), np.argmax(one, axis=1)], -1))


def _is_rigid_motion(skinning: NDArray[np.floating]) -> bool:
    """Whether every (4, 4) matrix of ``skinning`` (f, 4, 4) is a rotation and translation
    (within :data:`RIGID_MOTION_TOLERANCE`; a reflection keeps distances too)."""
    lin = np.asarray(skinning, dtype=np.float64)[:, :3, :3]
    if not np.isfinite(lin).all():
        return False
    gram = np.einsum("fki,fkj->fij", lin, lin) - np.eye(3)
    return bool(np.abs(gram).max(initial=0.0) <= RIGID_MOTION_TOLERANCE)


def _rigid_distances(points: NDArray[np.floating], start: NDArray[np.floating],
                     end: NDArray[np.floating], skinning: NDArray[np.floating]
                     ) -> NDArray[np.float64]:
    """Distances of vertices bound to a capsule's joint alone (weight 1) to the capsule's
    segment on each pose, without skinning them.

    Such a vertex and the segment move by the same affine map, the joint's skinning matrix:
    ``p' - a' = L (p - a)`` with ``L`` its 3 x 3 part, ``a`` the bind segment's start. So
    ``|p' - a'|^2 = q^T G q`` and ``(p' - a') . (b' - a') = q^T G e`` with ``q = p - a``,
    ``e = b - a``, ``G = L^T L``: six and three products per vertex and pose, the closed form
    of :func:`point_segment_distances` on them (exact for any ``L``, uniform or not).
    When every ``L`` is a rotation (:data:`RIGID_MOTION_TOLERANCE`) the bind distances hold
    on every pose and are returned once.

    Parameters
    ----------
    points : (s, 3) float
        Bind-pose points.
    start, end : (3,) float
        The capsule's bind segment.
    skinning : (f, 4, 4) float
        The joint's skinning matrix per pose.

    Returns
    -------
    distances : (s,) float64 when the same on every pose, else (f, s) float64
    """
    pts = np.asarray(points, dtype=np.float64)
    a = np.asarray(start, dtype=np.float64)
    if len(pts) == 0:
        return np.zeros(0)
    if _is_rigid_motion(skinning):
        return np.asarray(point_segment_distances(pts[None], a[None],
                                                  np.asarray(end, dtype=np.float64)[None],
                                                  exact=False)[0])
    lin = np.asarray(skinning, dtype=np.float64)[:, :3, :3]
    gram = np.einsum("fki,fkj->fij", lin, lin)  # (f, 3, 3)
    e = np.asarray(end, dtype=np.float64) - a
    ge = gram @ e  # (f, 3)
    length2 = ge @ e  # (f,)
    q = pts - a
    x, y, z = q[:, 0], q[:, 1], q[:, 2]
    quad = np.stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z], axis=1)
    coef = np.stack([gram[:, 0, 0], gram[:, 1, 1], gram[:, 2, 2], gram[:, 0, 1], gram[:, 0, 2],
                     gram[:, 1, 2]], axis=0)  # (6, f)
    d2 = (quad @ coef).T  # (f, s): |p' - a'|^2
    s2 = 2 * (ge @ q.T)  # (f, s): 2 (p' - a') . (b' - a')
    t = s2 * (0.5 / np.where(length2 > 0, length2, 1.0))[:, None]
    np.clip(t, 0.0, 1.0, out=t)
    s2 -= t * length2[:, None]
    s2 *= t
    d2 -= s2
    np.maximum(d2, 0, out=d2)
    return np.asarray(np.sqrt(d2, out=d2))


def _skin_exact(points: NDArray[np.floating], joint_indices: NDArray[np.integer],
                joint_weights: NDArray[np.floating], skinning: NDArray[np.floating]
                ) -> NDArray[np.float64]:
    """(f, n, 3) float64 skinning of a part's vertices for its few candidate poses
    ``skinning`` (f, j, 4, 4).

    A few thousand vertices: each vertex's blended matrix for all poses at once
    (:func:`skin_poses`; a :class:`BlendMatrix` costs more to build than to use here). More:
    one :class:`BlendMatrix` product when they use few joints (:data:`MAX_BLEND_JOINTS`),
    else sparse, frame by frame (cost ``n * k`` whatever the joints).
    """
    frames = len(skinning)
    if len(points) == 0:
        return np.zeros((frames, 0, 3))
    if len(points) <= SMALL_PART_VERTICES:
        return skin_poses(points, joint_indices, joint_weights, skinning)
    wts = np.asarray(joint_weights)
    if len(np.unique(np.asarray(joint_indices)[wts > 0])) <= MAX_BLEND_JOINTS:
        return np.asarray(BlendMatrix(points, joint_indices, joint_weights).skin(skinning),
                          dtype=np.float64)
    return np.stack([skin_frame(points, joint_indices, joint_weights, pose) for pose in skinning])


def _surface_rows(fit: CapsuleFit, points: NDArray[np.float64], idx: NDArray[np.integer],
                  wts: NDArray[np.floating], skinning: NDArray[np.float64],
                  start: NDArray[np.float64], end: NDArray[np.float64], tolerance: float
                  ) -> NDArray[np.float64]:
    """(4, f) inside share, outside p50, p90, max on every pose of a capsule measured over
    the points of :attr:`CapsuleFit.surface`: their faces' corners skinned (float64), each
    point the same barycentric combination of them as at bind, against the capsule's segment
    ``start -> end`` (f, 3) on each pose.

    A part measured so has few vertices (a sheet's corners), so every pose is exact."""
    cover = fit.surface
    assert cover is not None
    corners, where = np.unique(np.asarray(cover.corners), return_inverse=True)
    posed = skin_poses(points[corners], idx[corners], wts[corners], skinning)  # (f, c, 3)
    at = np.einsum("sk,fskc->fsc", cover.barycentric,
                   posed[:, where.reshape(cover.corners.shape)])
    dist = point_segment_distances(at, start, end, exact=False)
    slack = 1e-12 * np.abs(posed).max(axis=(1, 2), initial=0.0)  # float64 rounding
    return np.stack(outside_rows(np.asarray(dist, dtype=np.float64), float(fit.radius),
                                  tolerance, slack))


def _first_of_each_pose(rows: list[int], pose_of: NDArray[np.int64]) -> list[int]:
    """``rows`` (frames, in rank order) without the later frames of a pose already listed:
    they measure the same, and of equal figures the first frame is the one reported."""
    seen: set[int] = set()
    kept = []
    for row in rows:
        pose = int(pose_of[row])
        if pose not in seen:
            seen.add(pose)
            kept.append(row)
    return kept


def animation_qa(rig: Rig, fits: Sequence[CapsuleFit], anims: Sequence[Animation],
                  cfg: QASettings, pairs: NDArray[np.int64], with_members: list[int],
                  tolerance: float, sampling: QASampling, points: NDArray[np.float64]
                  ) -> tuple[list[ClipResult], SamplingUsed]:
    """Each part's worst sampled frame of every clip, and the overlaps on the sampled frames.

    Parameters
    ----------
    rig : Rig
        The skeleton and meshes (skin influences) the clips animate.
    fits : sequence of CapsuleFit
        The fitted capsules; each moves with its head joint.
    anims : sequence of Animation
        The clips to sample (:func:`sample_frames`, within :func:`frame_budget`).
    cfg : QASettings
        ``frames_per_clip`` and ``max_frames`` bound the sampled frames.
    pairs : (p, 2) int
        Indices into ``fits`` of the non-adjacent pairs whose overlap is measured.
    with_members : list of int
        Indices into ``fits`` of the parts with member vertices: only they get coverage
        figures.
    tolerance : float
        ``FitOptions.inside_tolerance``, relative to the radius.
    sampling : QASampling
        How many member vertices per part choose its worst frame (see *Sampling*).
    points : (n, 3) float
        Bind-pose vertex positions of all meshes, rig space.

    Returns
    -------
    clips : list of ClipResult
        In the order of ``anims``; empty when no frame is sampled.
    used : SamplingUsed
        What the figures were computed from (the report's ``qa.sampling``).
    """
    skel = rig.skeleton
    names = [f.part for f in fits]
    radii = np.array([f.radius for f in fits], dtype=np.float64)
    lengths = np.array([f.spine_length for f in fits], dtype=np.float64)
    vertex_count = sum(m.vertex_count for m in rig.meshes)
    # Parts measured over points on their faces have their own (small) pass, after this one.
    on_surface = [i for i in with_members if fits[i].surface is not None]
    all_members, with_members = with_members, [i for i in with_members
                                               if fits[i].surface is None]
    members = {i: _distinct(np.asarray(fits[i].member_vertices), vertex_count)
               for i in with_members}
    limit = int(sampling.vertices_per_part)
    chosen = {i: _spread_sample(m, limit) for i, m in members.items()}
    union = (_distinct(np.concatenate(list(chosen.values())), vertex_count) if chosen
             else np.zeros(0, dtype=np.int64))
    position = {i: np.searchsorted(union, m) for i, m in chosen.items()}
    inv_bind = tf.invert_affine(skel.bind_world)
    budget = frame_budget([a.frame_count for a in anims], int(cfg.base.frames_per_clip),
                          int(cfg.base.max_frames))
    samples = [sample_frames(anim.frame_count, count) for anim, count in zip(anims, budget,
                                                                             strict=True)]
    total = sum(len(sm) for sm in samples)
    used = SamplingUsed(
        vertices_per_part=limit, parts=len(members),
        member_vertices=sum(len(m) for m in members.values()),
        selection_vertices=sum(len(m) for m in chosen.values()),
        frames=sum(a.frame_count for a in anims), sampled_frames=total,
        vertex_frames_full=sum(len(m) for m in members.values()) * total)
    if total == 0:
        return [], used
    idx, wts = concatenate_influences([(m.joint_indices, m.joint_weights) for m in rig.meshes])
    surface_rows: dict[int, NDArray[np.float64]] = {}
    sole = _sole_joints(idx, wts)
    size = float(np.abs(points).max(initial=0.0))  # the rounding scale of bind coordinates
    # A normal-size rig whose parts are all ranked on all their members is skinned in
    # float64 (a few hundred thousand vertex-frames): its figures are then exact on every
    # sampled frame and there is no second pass; otherwise float32 halves the first pass
    # and the second pass makes the figures exact.
    exact_first = len(union) * total <= FLOAT64_VERTEX_FRAMES and all(
        len(chosen[i]) == len(members[i]) for i in with_members)
    complete = {i for i in with_members if exact_first and len(chosen[i]) == len(members[i])}
    clip_of = np.concatenate([np.full(len(sm), c) for c, sm in enumerate(samples)])
    # Poses of every sampled frame of every clip, then the vertex work in a few big batches
    # (fewer, larger numpy calls than clip by clip), at most ~4M skinned floats at a time.
    # (One hierarchy walk for the sampled frames of all clips, not one per clip.)
    world = tf.world_from_local(np.concatenate([
        anim.local_matrices(sm.tolist()) for anim, sm in zip(anims, samples, strict=True)
        if len(sm)]), skel.parents)
    start, end = capsule_endpoints(collider_transforms(rig, fits, world), lengths)
    bind_start, bind_end = capsule_endpoints(np.stack([f.bind_transform for f in fits]), lengths)
    skinning = world @ inv_bind  # once: both passes read it (the second, each part's rows)
    # Frames of one pose (a still clip's, a clip that starts at another's pose) are measured
    # once: the first pass and the surface parts skin each distinct pose, their figures are
    # then every frame's; the second pass measures a pose once among a part's candidates.
    distinct, pose_of = tf.distinct_poses(world)
    repeated = len(distinct) < total
    pose_skinning = skinning[distinct] if repeated else skinning
    pose_start, pose_end = (start[distinct], end[distinct]) if repeated else (start, end)
    # float64 first pass: a member bound rigidly to its capsule's joint (see the second pass)
    # keeps its bind distance on every frame, only the others are skinned. (The float32
    # pass skins them all: its noise, not the exact distance, is what its ranking tolerates.)
    moving, still = dict(chosen), {i: np.zeros(0) for i in with_members}
    if exact_first:
        for i in with_members:
            head = int(fits[i].head)
            rigid = sole[chosen[i]] == head
            if np.count_nonzero(rigid) < FEW_BOUND_VERTICES:
                rigid[:] = False
            moving[i] = chosen[i][~rigid]
            still[i] = _rigid_distances(points[chosen[i][rigid]], bind_start[i], bind_end[i],
                                        pose_skinning[:, head])
    skin_set = (_distinct(np.concatenate(list(moving.values())), vertex_count) if moving
                else np.zeros(0, dtype=np.int64))
    position = {i: np.searchsorted(skin_set, m) for i, m in moving.items()}
    still_size = size if any(len(still[i]) for i in with_members) else 0.0
    blend = (BlendMatrix(points[skin_set], idx[skin_set], wts[skin_set],
                         dtype=np.float64 if exact_first else np.float32,
                         block=FIRST_PASS_BLOCK)
             if len(skin_set) else None)
    measured = len(distinct)
    figures = {i: np.zeros((4, measured)) for i in with_members}  # inside, p50, p90, max
    if len(union):
        step = max(1, (1 << 22) // max(3 * len(skin_set), 1))
        for lo in range(0, measured, step):
            hi = min(lo + step, measured)
            skinned = (blend.skin_columns(pose_skinning[lo:hi]) if blend is not None
                       else np.zeros((0, 3, hi - lo)))
            # Rounding of the skinned points: float32 ~1e-7 of their magnitude (16 ulps here),
            # float64 well inside inside_tolerance's reach.
            slack = (1e-12 if exact_first else 1e-6) * max(
                float(np.abs(skinned).max(initial=0.0)), still_size)
            for i in with_members:
                # (m, 3, f) gathered columns, read as (f, m, 3) without a transposing copy.
                dist = (point_segment_distances(skinned[position[i]].transpose(2, 0, 1),
                                                pose_start[lo:hi, i], pose_end[lo:hi, i],
                                                exact=False)
                        if len(moving[i]) else None)
                fixed = still[i] if still[i].ndim == 1 else still[i][lo:hi]
                figures[i][:, lo:hi] = np.stack(outside_rows_with(
                    dist, fixed, hi - lo, float(radii[i]), tolerance, slack))
    if repeated:
        figures = {i: got[:, pose_of] for i, got in figures.items()}
    used.vertex_frames_skinned = len(union) * measured
    for i in on_surface:
        on_poses = _surface_rows(fits[i], points, idx, wts, pose_skinning, pose_start[:, i],
                                 pose_end[:, i], tolerance)
        surface_rows[i] = on_poses[:, pose_of] if repeated else on_poses
        corners = np.unique(np.asarray(fits[i].surface.corners))  # type: ignore[union-attr]
        used.vertex_frames_skinned += len(corners) * measured
    # A part's worst frame of each clip is chosen among the CANDIDATE_FRAMES worst on its
    # sample (float32), each measured again in float64 on every member vertex (or, over the
    # budget, on an even share of them): the reported figures are those of a real frame,
    # exact, and only the short list of frames comes from the sample. (Also for parts not
    # sampled: float32 noise must not pick among tied frames -- a rigid limb's frames tie --
    # nor decide which vertices on the capsule's surface count as inside.) A complete part
    # (float64 on all its members already) is ranked on its own figures, ties at 1e-9 radii.
    worst_rows: dict[tuple[int, int], int] = {}
    candidates: dict[tuple[int, int], list[int]] = {}
    # Worst first: p90, then max, then the smallest inside share; equal within the float32
    # noise of the skinning (1e-4 radii) counts as a tie. All parts of a clip in one lexsort
    # (row by row, stable).
    stacked = np.stack([figures[i] for i in with_members]) if with_members else np.zeros((0, 4, total))
    quanta = np.array([(1e-9 if i in complete else 1e-4) * float(radii[i])
                       for i in with_members])[:, None]
    for c in range(len(anims)):
        rows = np.nonzero(clip_of == c)[0]
        if len(rows) == 0 or not with_members:
            continue
        inside, _, p90, mx = (stacked[:, k][:, rows] for k in range(4))
        order = np.lexsort((inside, -np.round(mx / quanta), -np.round(p90 / quanta)), axis=-1)
        for n, i in enumerate(with_members):
            ranked = order[n]
            worst_rows[c, i] = int(rows[int(ranked[0])])
            if i not in complete:
                candidates[c, i] = _first_of_each_pose(
                    [int(rows[int(r)]) for r in ranked[:CANDIDATE_FRAMES]], pose_of)
    wanted = sum(len(members[i]) * len(rows) for (_, i), rows in candidates.items())
    share = 1.0 if sampling.exact_vertex_frames <= 0 or wanted <= sampling.exact_vertex_frames \
        else sampling.exact_vertex_frames / wanted
    exact_at: dict[tuple[int, int], NDArray[np.float64]] = {}
    # All candidate frames of a part (of every clip) in one float64 skinning product (only
    # the joints its vertices use) and one pass of distances and order statistics.
    for i in with_members:
        keys_of = [(c, rows_of) for (c, k), rows_of in candidates.items() if k == i]
        if not keys_of:
            continue
        rows_all = [row for _, rows_of in keys_of for row in rows_of]
        verts = _spread_sample(members[i], max(len(chosen[i]), int(share * len(members[i]))))
        poses = skinning[rows_all]
        head = int(fits[i].head)
        # A vertex bound to the capsule's own joint alone (weight 1) moves with the capsule:
        # its distances need no skinning (_rigid_distances).
        rigid = sole[verts] == head
        if np.count_nonzero(rigid) < FEW_BOUND_VERTICES:  # not worth the extra numpy calls
            rigid[:] = False
        shifted, bound = verts[~rigid], verts[rigid]
        posed = _skin_exact(points[shifted], idx[shifted], wts[shifted], poses)
        # float64 rounding of the skinned points, well inside inside_tolerance's reach (the
        # rigid vertices' distances: of their bind coordinates).
        slack = 1e-12 * np.maximum(np.abs(posed).max(axis=(1, 2), initial=0.0),
                                   size if len(bound) else 0.0)
        dist = (point_segment_distances(posed, start[rows_all, i], end[rows_all, i], exact=False)
                if len(shifted) else None)
        got_all = np.stack(outside_rows_with(
            dist, _rigid_distances(points[bound], bind_start[i], bind_end[i], poses[:, head]),
            len(rows_all), float(radii[i]), tolerance, slack), axis=1)
        used.vertex_frames_skinned += len(verts) * len(rows_all)
        used.exact_vertices += len(verts) * len(rows_all)
        quantum = 1e-9 * float(radii[i])  # float64: ties are ties
        n = 0
        for c, rows_of in keys_of:
            best: tuple[float, float, float] | None = None
            for row in rows_of:
                got = got_all[n]
                n += 1
                key = (round(float(got[2]) / quantum), round(float(got[3]) / quantum),
                       -float(got[0]))
                if best is None or key > best:
                    best = key
                    exact_at[c, i] = got
                    worst_rows[c, i] = row
    used.exact = share >= 1.0
    depth, rel = (overlap_depths(start, end, radii, pairs) if len(pairs)
                  else (np.zeros((total, 0)), np.zeros((total, 0))))
    out: list[ClipResult] = []
    for c, (anim, sm) in enumerate(zip(anims, samples, strict=True)):
        if len(sm) == 0:
            continue
        rows = np.nonzero(clip_of == c)[0]
        frames = [float(anim.start_frame + k) for k in sm]
        clip_parts: list[ClipPart] = []
        for i in all_members:
            if i in surface_rows:  # exact on every sampled frame: its worst one
                got = surface_rows[i][:, rows]
                quantum = 1e-9 * float(radii[i]) if radii[i] > 0 else 1e-300
                order = np.lexsort((got[0], -np.round(got[3] / quantum),
                                    -np.round(got[2] / quantum)))
                row = int(rows[int(order[0])])
                inside, p50, p90, mx = surface_rows[i][:, row]
            else:
                row = worst_rows[c, i]
                inside, p50, p90, mx = exact_at.get((c, i), figures[i][:, row])
            clip_parts.append(ClipPart(names[i], frames[row - int(rows[0])], Outside(
                float(inside), float(p50), float(p90), float(mx), float(radii[i]))))
        clip_pairs: list[Overlap] = []
        if len(pairs):
            best_frame = np.argmax(rel[rows], axis=0)
            span = np.arange(len(pairs))
            deepest, deepest_rel = depth[rows[best_frame], span], rel[rows[best_frame], span]
            for q in np.flatnonzero(deepest > 0).tolist():
                i, k = (int(x) for x in pairs[q])
                clip_pairs.append(Overlap(names[i], names[k], float(deepest[q]),
                                          float(deepest_rel[q]), anim.name,
                                          frames[int(best_frame[q])]))
        clip_pairs.sort(key=lambda o: -o.rel)
        out.append(ClipResult(anim.name, anim.frame_count, frames, clip_parts, clip_pairs))
    return out, used
