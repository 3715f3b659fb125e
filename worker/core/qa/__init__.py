"""Fit-quality (QA) metrics of fitted capsules, and the thresholds that turn them into issues.

Pure numpy. The pipeline calls :func:`worker.core.qa.evaluate.evaluate` after fitting; the
report and the previews read its :class:`~worker.core.qa.results.QAResult`. Import from the
module that defines a name (this package re-exports nothing):

- :mod:`~worker.core.qa.settings`: thresholds, per-part settings, :class:`QASampling`;
- :mod:`~worker.core.qa.evaluate`: :func:`evaluate`, the entry point;
- :mod:`~worker.core.qa.results`: the result dataclasses;
- :mod:`~worker.core.qa.coverage`: inside share and outside percentiles;
- :mod:`~worker.core.qa.motion`: the animation passes and frame sampling;
- :mod:`~worker.core.qa.overlaps`: adjacency and capsule overlaps;
- :mod:`~worker.core.qa.volume`: closed-mesh volume, voxel solids;
- :mod:`~worker.core.qa.plausibility`: size, spine, orientation;
- :mod:`~worker.core.qa.sides`: left / right names;
- :mod:`~worker.core.qa.blas`: OpenBLAS on one thread.

Distances and capsule geometry are :mod:`worker.core.geometry`'s, many-pose skinning
:mod:`worker.core.skinning`'s.

Definitions
-----------
**Outside distance** of a vertex: ``max(d - r, 0)`` with ``d`` its distance to the capsule's
segment and ``r`` the capsule radius; **relative** figures are divided by ``r``. p50 / p90 are
numpy's linear-interpolation percentiles; a vertex counts as **inside** when
``d <= r * (1 + FitOptions.inside_tolerance)``.

**Member vertices** are the fit's (:attr:`CapsuleFit.member_vertices`, filled when
``FitOptions.keep_members``), distinct. The bind-pose figures are the fitter's own
(``CapsuleFit.inside_fraction``, ``outside_p50/p90/max``), not recomputed. Note that with the
seed's ``any`` membership the tail bone's vertices are members: they lie beyond the segment's
end, so a well fitted limb has a p90 outside distance of several radii; the default
``outside_p90_rel_max`` allows for that.

**Surface-measured parts.** A fit with :attr:`CapsuleFit.surface` (a strip of a flat sheet
whose few vertices are its corners, outside every strip: :mod:`worker.core.shaping`) is
measured over those points on its faces instead of its members, at bind
(:func:`surface_outside`, not the fitter's figures) and on every sampled frame (its faces'
corners skinned in float64, each point the same barycentric combination of them,
:func:`_surface_rows`; such parts are not in ``qa.sampling``'s counts of parts and members).

**Animation.** Each clip as the USD writer stores it (:func:`~worker.core.precision.
stored_animations`), at most ``frames_per_clip`` evenly spaced samples (first and last
included) and at most ``max_frames`` over all clips (spread over the clips in proportion).
Member vertices are skinned with linear blend skinning -- the same result as
:func:`worker.core.skinning.skin_points`, computed for all sampled frames in one matrix
product (:func:`skin_points_batch`); capsules move rigidly with their head joint, as
:func:`worker.usd.colliders.collider_world_transforms` (and UsdSkel) move them. Frames are
reported as the clip's own frame numbers (``start_frame + sample index``).

**Sampling** (:class:`QASampling`, reported as ``qa.sampling``). A part's figures of a clip
are those of its worst sampled frame (largest p90, then max, then the smallest inside
share: a rigid limb's frames tie on the first two). Frames are ranked on at most
``vertices_per_part`` of its member vertices (an even stride through them, which follows the
mesh's own order of rings and patches) skinned on every sampled frame; the
:data:`CANDIDATE_FRAMES` worst are measured again over all its member vertices (float64
:class:`BlendMatrix` skinning of those poses, a part's candidates of every clip in one
product) and the worst of those is reported: every figure is
exact for a real frame, only the short list of frames comes from the sample
(``exact_vertex_frames`` bounds the second pass; beyond it an even share of the members is
used and ``qa.sampling.exact`` is false). Parts with no more members than the bound are
ranked on all of them; the second pass is float64 for every part (the ranking is float32).
When every part is ranked on all its members and that is at most
:data:`FLOAT64_VERTEX_FRAMES` vertex-frames (a normal-size rig such as mixamo_ybot), the
first pass is float64 itself and each part reports its worst frame straight from it
(ranked on every sampled frame, ties within 1e-9 radii; no second pass).
The cost per part is then bounded on the frame axis and linear in its members on a few
frames per clip. ``bench/bench_scale.py --sampling`` compares it with :meth:`QASampling.full`
on the shared rigs.

A member skinned to its capsule's head joint alone (weight 1) moves by the same affine map
as the capsule, so its distances are computed from that map (:func:`_rigid_distances`,
exact) instead of by skinning it, in the float64 passes; it still counts as skinned in
``qa.sampling``. A part's worst clip is its worst clip frame by the same ranking (p90, max,
smallest inside share; ties within 1e-9 radii go to the first clip). QA runs with OpenBLAS
on one thread (:func:`single_thread_blas`).

**Volume.** The mesh solid at bind pose is voxelized (96 cells along the longest side of the
box around meshes and capsules, at most :data:`MAX_VOXELS` cells, :func:`voxelize`; all meshes
together, holes tolerated; a mesh of more than :data:`CLUSTER_TRIANGLES` triangles is
vertex-clustered at a sixteenth of a voxel first, :func:`cluster_vertices`). Its volume is
exact instead (:func:`closed_volume`, after welding coincident vertices) for a single closed,
consistently wound mesh; otherwise a
``QA_VOLUME_ESTIMATED`` note says why the voxel figure is used. Against it: the union of the
capsules on the same grid (the plain sum of capsule volumes, overlaps counted twice, is
reported too), and per capsule the share of its volume outside the mesh solid.

**Plausibility** (:func:`plausibility`). The body is the bind-pose mesh; its extents are
along the rig axes, in metres (``meters_per_unit`` applied). *Size*: its largest extent.
*Spine*: on the tree of deforming joints (those with a skin weight; each hangs under its
nearest deforming ancestor), the *hips* are the first joint with three or more children
(legs and spine, tail for animals), the spine runs from the hips through the child with
the largest subtree down to the next joint with three or more children (the chest:
neck and arms) or a leaf; the other children of the hips are *limbs*, each ending at its
joint farthest from the hips. A skeleton without such a joint (a chain, a grid of roots)
has no spine and its orientation is not judged. The character *lies* when its spine tilts
``spine_tilt_min`` or more from the up axis and no limb runs down (a standing quadruped's
spine is horizontal too, but its legs point down), or when the spine points down.

**Blame.** An overlap issue names both colliders, but counts (for the per-collider severity
and the preview colour) against the larger one -- a capsule swallowing a non-adjacent
neighbour is usually the one that is too fat -- or both when their radii are within 5 %. An
asymmetric pair counts against the side that has other findings, or both.

Thresholds
----------
:class:`QAThresholds` holds the defaults; a profile overrides them with comment lines
``# qa.<name>: <value>`` (the whole profile) or ``# qa.<Part>.<name>: <value>`` (one part; only
the per-part names :data:`PART_THRESHOLDS`). Setting a limit to 0 (``_min`` limits) or to a
huge value (``_max`` limits) switches that check off.
"""
