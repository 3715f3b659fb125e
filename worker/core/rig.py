"""The one rig model: plain dataclasses of numpy arrays.

Importers return a :class:`Rig`; the USD writer and the fitter read only a :class:`Rig`.
All spatial data is in one *rig space*: the source scene's world space after the importer's
unit/axis handling (see :attr:`Rig.meters_per_unit`, :attr:`Rig.up_axis`). Matrices follow
:mod:`worker.core.transforms` (column vectors; quaternions ``x, y, z, w``).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from worker.core import transforms as tf
from worker.issues import CapfitError, Issue, issue

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int32]


@dataclass
class Skeleton:
    """Joints ordered parents-first.

    Attributes
    ----------
    names : list of str, length j
        Original joint names from the source file (``mixamorig:Hips``), or stable generated
        names (``joint_12``) where the source has none.
    paths : list of str, length j
        UsdSkel joint paths built from valid identifiers (``mixamorig_Hips/mixamorig_Spine``).
    parents : (j,) int32
        Parent joint index, ``-1`` for a root. ``parents[i] < i``.
    bind_world : (j, 4, 4) float64
        Joint-to-rig-space transforms at bind time (skin cluster bind matrices, inverses of
        glTF inverse bind matrices) -- not the rest pose.
    rest_local : (j, 4, 4) float64
        Joint-to-parent transforms of the rest pose (for roots: joint-to-rig-space).
    """

    names: list[str]
    paths: list[str]
    parents: IntArray
    bind_world: FloatArray
    rest_local: FloatArray

    @property
    def joint_count(self) -> int:
        """Number of joints, ``j``."""
        return len(self.names)

    def index(self, name: str) -> int:
        """Index of the joint with original name ``name``; ``ValueError`` when there is none."""
        return self.names.index(name)

    def rest_world(self) -> FloatArray:
        """(j, 4, 4) rest-pose joint-to-rig-space transforms."""
        return tf.world_from_local(self.rest_local, self.parents)

    def bind_positions(self) -> FloatArray:
        """(j, 3) joint origins at bind pose."""
        return self.bind_world[:, :3, 3].copy()

    def children(self) -> list[list[int]]:
        """Per joint, the indices of its children, ascending (``j`` lists)."""
        kids: list[list[int]] = [[] for _ in self.names]
        for j, p in enumerate(self.parents):
            if p >= 0:
                kids[int(p)].append(j)
        return kids

    def ancestors(self, joint: int) -> list[int]:
        """Indices from ``joint``'s parent up to its root."""
        chain = []
        p = int(self.parents[joint])
        while p >= 0:
            chain.append(p)
            p = int(self.parents[p])
        return chain


@dataclass
class Mesh:
    """One mesh bound to the skeleton.

    Attributes
    ----------
    name : str
    points : (n, 3) float64
        Mesh-space points at bind time.
    face_vertex_counts : (f,) int32
    face_vertex_indices : (sum(counts),) int32
    joint_indices : (n, k) int32
        Skeleton joint indices of every source influence, padded with 0 (weight 0). ``k`` is
        the largest influence count in the source -- nothing is pruned here.
    joint_weights : (n, k) float64
        Matching weights; rows sum to 1 (renormalized by :func:`validate_rig`).
    geom_bind : (4, 4) float64
        Mesh-space to rig-space transform at bind time (UsdSkel ``geomBindTransform``).
    rigid_joint : int or None
        Set for a mesh with no skin that is parented to a joint: it is bound rigidly to that
        joint (``k == 1``, weight 1), as robots and props are built.
    parent_joint : int or None
        The nearest joint above the mesh's node in the source hierarchy (a skinned mesh
        parented under a bone), where the importer knows one. :func:`validate_rig` binds the
        vertices that have no skin weight to it.
    unweighted : (n,) bool or None
        Set by :func:`validate_rig`: vertices the source left without any skin weight. They are
        bound rigidly (weight 1 on ``parent_joint`` or on their nearest joint at bind) so the
        stage deforms them, but they are no evidence of the artist's intent: the fitter
        leaves them out (:func:`fitting_weights`). ``None`` when every vertex is weighted.
    """

    name: str
    points: FloatArray
    face_vertex_counts: IntArray
    face_vertex_indices: IntArray
    joint_indices: IntArray
    joint_weights: FloatArray
    geom_bind: FloatArray = field(default_factory=lambda: np.eye(4))
    rigid_joint: int | None = None
    parent_joint: int | None = None
    unweighted: NDArray[np.bool_] | None = None
    _bind_cache: tuple[FloatArray, FloatArray, FloatArray] | None = field(
        default=None, init=False, repr=False, compare=False)
    _derived: dict[str, tuple[tuple[object, ...], NDArray[np.generic]]] = field(
        default_factory=dict, init=False, repr=False, compare=False)
    """Arrays derived from this mesh's arrays (:func:`triangles`, :func:`vertex_areas`), each
    with the source arrays it came from: kept while those are the same objects."""

    def __getstate__(self) -> dict[str, object]:
        # A loader child's pickle carries the source arrays only, not a derived copy.
        state = self.__dict__.copy()
        state["_bind_cache"] = None
        state["_derived"] = {}
        return state

    def _remembered(self, name: str, sources: tuple[object, ...]) -> NDArray[np.generic] | None:
        found = self._derived.get(name)
        if found is None or len(found[0]) != len(sources) or any(
                a is not b for a, b in zip(found[0], sources, strict=True)):
            return None
        return found[1]

    def _remember(self, name: str, sources: tuple[object, ...], value: NDArray[np.generic]
                  ) -> NDArray[np.generic]:
        value.flags.writeable = False  # shared by every caller
        self._derived[name] = (sources, value)
        return value

    @property
    def vertex_count(self) -> int:
        """Number of points, ``n``."""
        return len(self.points)

    @property
    def influences_per_vertex(self) -> int:
        """Influence slots per vertex, ``k`` (padding included)."""
        return int(self.joint_indices.shape[1])

    def bind_points(self) -> FloatArray:
        """(n, 3) points in rig space at bind pose (a new array on every call).

        One fit asks several times (height, fitting, shaping, QA); on a 600k-vertex mesh each
        transform costs tens of milliseconds, so the result is kept while ``points`` and
        ``geom_bind`` are the same arrays (the pipeline replaces arrays, it never writes into
        a loaded mesh's) and handed out as a copy.
        """
        cached = self._bind_cache
        if cached is None or cached[0] is not self.points or cached[1] is not self.geom_bind:
            cached = (self.points, self.geom_bind,
                      tf.transform_points(self.geom_bind, self.points))
            self._bind_cache = cached
        return cached[2].copy()

    def fitting_weights(self) -> FloatArray:
        """(n, k) :attr:`joint_weights` with the :attr:`unweighted` rows zeroed.

        The fitter, auto-bones and QA pick members by ``weight > 0``: a zero row belongs to no
        part, while skinning (the stage, previews) keeps the rigid binding.
        """
        if self.unweighted is None or not self.unweighted.any():
            return self.joint_weights
        return np.where(self.unweighted[:, None], 0.0, self.joint_weights)


@dataclass
class Animation:
    """One clip: per-frame local TRS of every joint (non-animated joints hold their rest pose).

    Attributes
    ----------
    name : str
    fps : float
    start_frame : float
        Frame number of the first sample; sample ``i`` is at frame ``start_frame + i``.
    translations : (frames, j, 3) float64
    rotations : (frames, j, 4) float64, quaternions ``(x, y, z, w)``
    scales : (frames, j, 3) float64
    """

    name: str
    fps: float
    start_frame: float
    translations: FloatArray
    rotations: FloatArray
    scales: FloatArray

    @property
    def frame_count(self) -> int:
        """Number of samples, ``frames``."""
        return int(self.translations.shape[0])

    @property
    def duration(self) -> float:
        """Seconds from the first to the last sample."""
        return max(self.frame_count - 1, 0) / self.fps

    def local_matrices(self, frames: slice | Sequence[int] | None = None) -> FloatArray:
        """(frames, j, 4, 4) local transforms."""
        sel = slice(None) if frames is None else frames
        return tf.compose_trs(self.translations[sel], self.rotations[sel], self.scales[sel])

    def world_matrices(self, parents: NDArray[np.integer], frames: slice | Sequence[int] | None = None
                       ) -> FloatArray:
        """(frames, j, 4, 4) joint-to-rig-space transforms."""
        return tf.world_from_local(self.local_matrices(frames), parents)


@dataclass
class Rig:
    """Everything capfit knows about one character file."""

    skeleton: Skeleton
    meshes: list[Mesh]
    animations: list[Animation] = field(default_factory=list)
    up_axis: str = "Y"
    meters_per_unit: float = 1.0
    source_path: str = ""
    source_format: str = ""
    source_app: str = ""
    active_clip: str | None = None
    """Name of the clip the file declares active (FBX ``ActiveAnimStackName``, USD's bound
    ``skel:animationSource``); None when the format has no such notion or the file names none.
    :func:`worker.core.clips.choose_default_clip` prefers it unless nothing moves in it."""
    notes: list[Issue] = field(default_factory=list)
    """Non-fatal findings of the importer (coded issues)."""

    def bind_points(self) -> FloatArray:
        """(N, 3) all mesh points at bind pose in rig space, meshes concatenated."""
        if not self.meshes:
            return np.zeros((0, 3))
        return np.concatenate([m.bind_points() for m in self.meshes])

    def height(self) -> float:
        """Extent of the bind-pose mesh along the up axis, in rig units (joints if no mesh)."""
        pts = self.bind_points()
        if len(pts) == 0:
            pts = self.skeleton.bind_positions()
        if len(pts) == 0:
            return 0.0
        axis = {"X": 0, "Y": 1, "Z": 2}[self.up_axis]
        # Per column: numpy's ptp over axis 0 of an (n, 3) array is ~15x slower (same values).
        spans = np.array([np.ptp(pts[:, c]) for c in range(3)])
        extent = float(spans[axis])
        diagonal = float(np.linalg.norm(spans))
        # A flat rig (a grid lying in the ground plane): use the bounding-box diagonal.
        return extent if extent > 1e-3 * diagonal else diagonal


# --------------------------------------------------------------------------------------------
# Building a skeleton from unordered source joints
# --------------------------------------------------------------------------------------------

_INVALID = re.compile(r"[^A-Za-z0-9_]")


def valid_identifier(name: str) -> str:
    """The same result as ``pxr.Tf.MakeValidIdentifier`` (checked in the tests), without pxr."""
    if not name:
        return "_"
    encoded = name.encode("utf-8").decode("latin-1")  # one char per UTF-8 byte, as Tf does
    out = _INVALID.sub("_", encoded)
    return "_" + out[1:] if out[0].isdigit() else out


def parents_first_order(parents: Sequence[int]) -> list[int]:
    """A permutation (new position -> old index) that puts every parent before its children.

    Siblings keep their source order, so the result is stable. Raises
    ``SKIN_SKELETON_CYCLE`` for a cyclic hierarchy.
    """
    count = len(parents)
    children: list[list[int]] = [[] for _ in range(count)]
    roots = []
    for j, p in enumerate(parents):
        if p < 0:
            roots.append(j)
        elif p >= count:
            raise CapfitError("SKIN_JOINT_INDEX_OUT_OF_RANGE", f"joint {j}", index=p, count=count)
        else:
            children[p].append(j)
    order: list[int] = []
    stack = list(reversed(roots))
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(children[j]))
    if len(order) != count:
        raise CapfitError("SKIN_SKELETON_CYCLE", "joints " + ", ".join(
            str(j) for j in sorted(set(range(count)) - set(order))[:5]))
    return order


def joint_paths(names: Sequence[str], parents: Sequence[int]) -> list[str]:
    """UsdSkel joint paths (``Hips/Spine``) of parents-first joints, unique among siblings."""
    paths: list[str] = []
    taken: dict[int, set[str]] = {}
    for j, (name, parent) in enumerate(zip(names, parents, strict=True)):
        base = valid_identifier(name or f"joint_{j}")
        siblings = taken.setdefault(int(parent), set())
        token, n = base, 1
        while token in siblings:
            token = f"{base}_{n}"
            n += 1
        siblings.add(token)
        paths.append(token if parent < 0 else f"{paths[parent]}/{token}")
    return paths


def build_skeleton(
    names: Sequence[str],
    parents: Sequence[int],
    rest_local: NDArray[np.floating],
    bind_world: NDArray[np.floating] | None = None,
    has_bind: NDArray[np.bool_] | None = None,
) -> tuple[Skeleton, NDArray[np.int64], list[Issue]]:
    """Order source joints parents-first and fill in missing bind transforms.

    Parameters
    ----------
    names : length j sequence of str
    parents : length j sequence of int, source indices, -1 for roots
    rest_local : (j, 4, 4) float
    bind_world : (j, 4, 4) float, optional
        Bind transforms where the source has them.
    has_bind : (j,) bool, optional
        Which rows of ``bind_world`` are real; the others are derived from the nearest bound
        ancestor and the rest pose (a joint with no skin cluster, e.g. an end bone).

    Returns
    -------
    skeleton : Skeleton
    new_index : (j,) int64
        ``new_index[source_index]`` is the joint's index in ``skeleton``.
    notes : list of Issue
    """
    count = len(names)
    order = parents_first_order(list(parents))
    new_index = np.zeros(count, dtype=np.int64)
    new_index[order] = np.arange(count)
    new_parents = np.array(
        [new_index[parents[j]] if parents[j] >= 0 else -1 for j in order], dtype=np.int32)
    rest = np.asarray(rest_local, dtype=np.float64)[order]
    if bind_world is None:
        bind = tf.world_from_local(rest, new_parents)
        known = np.zeros(count, dtype=bool)
    else:
        bind = np.asarray(bind_world, dtype=np.float64)[order].copy()
        known = (np.ones(count, dtype=bool) if has_bind is None
                 else np.asarray(has_bind, dtype=bool)[order])
    notes: list[Issue] = []
    missing = int(count - known.sum())
    if bind_world is not None and missing:
        # Derive from the parent's bind: bind(j) = bind(parent) @ rest_local(j).
        for j in range(count):
            if not known[j]:
                p = new_parents[j]
                bind[j] = rest[j] if p < 0 else bind[p] @ rest[j]
        if missing and has_bind is not None and missing < count:
            notes.append(issue("SKIN_MISSING_BIND_TRANSFORM", count=missing))
    ordered_names = [names[j] or f"joint_{j}" for j in order]
    skeleton = Skeleton(
        names=ordered_names,
        paths=joint_paths(ordered_names, new_parents.tolist()),
        parents=new_parents,
        bind_world=bind,
        rest_local=rest,
    )
    return skeleton, new_index, notes


# --------------------------------------------------------------------------------------------
# Validation and normalization
# --------------------------------------------------------------------------------------------


NEGATIVE_WEIGHT_TOLERANCE = 1e-3
"""Negative skin weights down to ``-NEGATIVE_WEIGHT_TOLERANCE`` are float noise of an exporter
(-5.6e-5 is typical) and are clamped to 0 with one ``SKIN_NEGATIVE_WEIGHT_CLAMPED`` warning;
a weight below it is ``SKIN_NEGATIVE_WEIGHT``."""

UNWEIGHTED_MAX_SHARE = 0.5
"""A mesh with more than this share of its vertices without any skin weight is
``SKIN_ZERO_WEIGHTS``; fewer are bound rigidly (``SKIN_UNWEIGHTED_VERTICES``)."""


def check_negative_weights(weights: NDArray[np.floating], pointer: str, file: str = "",
                           vertex_offset: int = 0) -> None:
    """Raise ``SKIN_NEGATIVE_WEIGHT`` for the first weight below the clamping tolerance.

    The one rule every importer shares (an importer calls it where it can point at the source
    data, e.g. a glTF accessor); tolerated values are left for :func:`validate_rig` to clamp.

    Parameters
    ----------
    weights : (n, k) float
    pointer : str
        Where the weights are; the vertex is added as the ``vertex`` argument.
    vertex_offset : int
        Added to the row number (weights read in blocks).
    """
    bad = weights < -NEGATIVE_WEIGHT_TOLERANCE
    if bad.any():
        v, c = (int(a[0]) for a in np.nonzero(bad))
        raise CapfitError("SKIN_NEGATIVE_WEIGHT", pointer, file, value=float(weights[v, c]),
                          tolerance=NEGATIVE_WEIGHT_TOLERANCE, vertex=v + vertex_offset)


def nearest_joints(points: NDArray[np.floating], joint_positions: NDArray[np.floating],
                   candidates: NDArray[np.integer], block: int = 4096) -> IntArray:
    """(n,) for every point the candidate joint whose origin is nearest (ties: first).

    Parameters
    ----------
    points : (n, 3) float
    joint_positions : (j, 3) float
    candidates : (c,) int, c >= 1
        Joint indices to choose from.
    block : int
        Points per distance block (keeps the (block, c) matrix small on big meshes).
    """
    cand = np.asarray(candidates, dtype=np.int64)
    pos = np.asarray(joint_positions, dtype=np.float64)[cand]
    out = np.zeros(len(points), dtype=np.int32)
    for lo in range(0, len(points), block):
        chunk = np.asarray(points[lo:lo + block], dtype=np.float64)
        d2 = ((chunk[:, None, :] - pos[None, :, :]) ** 2).sum(axis=2)
        out[lo:lo + len(chunk)] = cand[np.argmin(d2, axis=1)]
    return out


def _bind_unweighted(mesh: Mesh, idx: IntArray, wts: FloatArray, zero: NDArray[np.bool_],
                     skel: Skeleton) -> tuple[IntArray, FloatArray, NDArray[np.int32]]:
    """Weight 1 on the mesh's parent joint (or each vertex's nearest joint) for ``zero`` rows.

    The nearest joint is looked for among the joints that deform this mesh (so an IK target or
    a control bone sitting on the skin does not capture it), all joints when none does.

    Returns
    -------
    indices, weights : (n, k)
        ``k >= 1``: a mesh without influence columns has no weighted vertex, which
        :func:`validate_rig` rejects before.
    chosen : (z,) int32
        The joint of every ``zero`` row.
    """
    if mesh.parent_joint is not None and 0 <= mesh.parent_joint < skel.joint_count:
        chosen = np.full(int(zero.sum()), mesh.parent_joint, dtype=np.int32)
    else:
        live = wts > 0
        deforming = np.unique(idx[live]) if live.any() else np.arange(skel.joint_count)
        chosen = nearest_joints(mesh.bind_points()[zero], skel.bind_positions(), deforming)
    idx, wts = idx.copy(), wts.copy()
    idx[zero] = 0
    wts[zero] = 0.0
    idx[zero, 0] = chosen
    wts[zero, 0] = 1.0
    return idx, wts, chosen


def validate_rig(rig: Rig) -> Rig:
    """Check a freshly imported rig; raise coded errors, renormalize weights.

    Raises ``SKIN_NO_SKELETON``, ``SKIN_NO_SKINNED_MESH``, ``IMPORT_NON_FINITE``,
    ``SKIN_JOINT_INDEX_OUT_OF_RANGE``, ``SKIN_NEGATIVE_WEIGHT`` (below
    ``-NEGATIVE_WEIGHT_TOLERANCE``), ``SKIN_ZERO_WEIGHTS`` (more than ``UNWEIGHTED_MAX_SHARE``
    of a mesh's vertices without weight), ``SKIN_BAD_BIND_TRANSFORM``. Returns the rig with
    weights renormalized (a note says how many rows needed it), tiny negative weights clamped
    to 0 (one ``SKIN_NEGATIVE_WEIGHT_CLAMPED`` warning) and vertices without any weight bound
    rigidly and marked in :attr:`Mesh.unweighted` (one ``SKIN_UNWEIGHTED_VERTICES`` warning),
    as Blender keeps such files and Unity drops tiny weights and renormalizes.
    """
    skel = rig.skeleton
    file = rig.source_path
    if skel.joint_count == 0:
        raise CapfitError("SKIN_NO_SKELETON", file=file)
    if not rig.meshes:
        raise CapfitError("SKIN_NO_SKINNED_MESH", file=file)
    for what, arr in (("bind transforms", skel.bind_world), ("rest transforms", skel.rest_local)):
        if not np.isfinite(arr).all():
            bad = int(np.nonzero(~np.isfinite(arr).reshape(len(arr), -1).all(axis=1))[0][0])
            raise CapfitError("IMPORT_NON_FINITE", f"joint {skel.names[bad]}", file, what=what)
    dets = np.linalg.det(skel.bind_world[:, :3, :3])
    if (np.abs(dets) < 1e-18).any():
        bad = int(np.nonzero(np.abs(dets) < 1e-18)[0][0])
        raise CapfitError("SKIN_BAD_BIND_TRANSFORM", f"joint {skel.names[bad]}", file)
    for anim in rig.animations:
        for what, arr in (("translations", anim.translations), ("rotations", anim.rotations),
                          ("scales", anim.scales)):
            if not np.isfinite(arr).all():
                raise CapfitError("IMPORT_NON_FINITE", f"animation {anim.name}", file,
                                  what=f"animation {what}")
    meshes = []
    renormalized = 0
    clamped, worst, worst_where = 0, 0.0, ""
    unweighted: list[tuple[str, int, int, NDArray[np.int32]]] = []  # mesh, count, first, joints
    for mesh in rig.meshes:
        where = f"mesh {mesh.name}"
        if not np.isfinite(mesh.points).all():
            row = int(np.nonzero(~np.isfinite(mesh.points).all(axis=1))[0][0])
            raise CapfitError("IMPORT_NON_FINITE", f"{where} point {row}", file, what="points")
        if not np.isfinite(mesh.geom_bind).all():
            raise CapfitError("IMPORT_NON_FINITE", where, file, what="mesh transform")
        idx, wts = mesh.joint_indices, mesh.joint_weights
        if idx.ndim != 2 or wts.shape != idx.shape or len(idx) != len(mesh.points):
            raise CapfitError("SKIN_INFLUENCE_SHAPE", where, file, shape=f"{idx.shape}/{wts.shape}",
                              expected=f"({len(mesh.points)}, k) for both")
        if not np.isfinite(wts).all():
            raise CapfitError("IMPORT_NON_FINITE", where, file, what="skin weights")
        used = wts != 0
        out_of_range = used & ((idx < 0) | (idx >= skel.joint_count))
        if out_of_range.any():
            v, c = (int(a[0]) for a in np.nonzero(out_of_range))
            raise CapfitError("SKIN_JOINT_INDEX_OUT_OF_RANGE", f"{where} vertex {v}", file,
                              index=int(idx[v, c]), count=skel.joint_count)
        negative = wts < 0
        if negative.any():
            beyond = wts < -NEGATIVE_WEIGHT_TOLERANCE
            if beyond.any():
                v, c = (int(a[0]) for a in np.nonzero(beyond))
                raise CapfitError("SKIN_NEGATIVE_WEIGHT", f"{where} vertex {v}", file,
                                  value=float(wts[v, c]), tolerance=NEGATIVE_WEIGHT_TOLERANCE)
            clamped += int(negative.sum())
            low = int(np.argmin(wts))
            if float(wts.flat[low]) < worst:
                worst = float(wts.flat[low])
                worst_where = f"{where} vertex {low // wts.shape[1]}"
            wts = np.where(negative, 0.0, wts)
            used = wts != 0
        sums = wts.sum(axis=1)
        zero = sums <= 0
        clean_idx = np.where(used, idx, 0).astype(np.int32)
        lonely = mesh.unweighted
        if zero.any():
            first = int(np.nonzero(zero)[0][0])
            count = int(zero.sum())
            if count > UNWEIGHTED_MAX_SHARE * len(zero):
                raise CapfitError("SKIN_ZERO_WEIGHTS", f"{where} vertex {first}", file,
                                  count=count, total=len(zero))
            clean_idx, wts, chosen = _bind_unweighted(mesh, clean_idx, wts, zero, skel)
            sums = np.where(zero, 1.0, sums)
            unweighted.append((mesh.name, count, first, chosen))
            lonely = zero if lonely is None else lonely | zero
        off = np.abs(sums - 1.0) > 1e-6
        renormalized += int(off.sum())
        meshes.append(replace(mesh, joint_indices=clean_idx, unweighted=lonely,
                              joint_weights=(wts / sums[:, None]).astype(np.float64)))
    notes = list(rig.notes)
    if clamped:
        notes.append(issue("SKIN_NEGATIVE_WEIGHT_CLAMPED", worst_where, file, count=clamped,
                           worst=f"{worst:.3g}", tolerance=NEGATIVE_WEIGHT_TOLERANCE))
    if unweighted:
        notes.append(_unweighted_note(unweighted, skel, file))
    if renormalized:
        notes.append(issue("SKIN_WEIGHTS_NOT_NORMALIZED", count=renormalized, file=file))
    return replace(rig, meshes=meshes, notes=notes)


def _unweighted_note(found: list[tuple[str, int, int, NDArray[np.int32]]], skel: Skeleton,
                     file: str) -> Issue:
    """The one ``SKIN_UNWEIGHTED_VERTICES`` warning of a rig: count, meshes, chosen joints."""
    count = sum(n for _, n, _, _ in found)
    meshes = ", ".join(f"'{name}' ({n})" for name, n, _, _ in found[:5])
    if len(found) > 5:
        meshes += f" and {len(found) - 5} more"
    joints, times = np.unique(np.concatenate([c for *_, c in found]), return_counts=True)
    ranked = [skel.names[int(j)] for j in joints[np.argsort(-times, kind="stable")]]
    shown = ", ".join(f"'{n}'" for n in ranked[:5]) + (
        f" and {len(ranked) - 5} more" if len(ranked) > 5 else "")
    name, _, first, _ = found[0]
    return issue("SKIN_UNWEIGHTED_VERTICES", f"mesh {name} vertex {first}", file, count=count,
                 meshes=meshes, joints=shown)


SHARED_SCALE_RTOL = 1e-4
"""How far joints' uniform scales may differ and still count as one shared scale: float32
files carry the armature's scale with noise (quaternius_AnimatedHuman.fbx: 69.1797 to 69.1827
over its joints, 4.4e-5 apart); left in the root joint, Blender's USD importer plays such a
scaled root wrong (it divides the root's animated translation by the scale)."""


def normalize_unit_scale(rig: Rig, tolerance: float = 1e-6) -> Rig:
    """Move a uniform scale shared by every joint out of the joints and into the stage units.

    Files often put the unit scale on a non-joint ancestor (Blender's ``Armature`` at 0.01):
    folded into the root joints it would land in SkelAnimation ``scales``, which USD stores at
    half precision (0.01 -> 0.0100021, a 2e-4 relative error). When every bind transform has
    the same uniform scale ``s``, rig space is rescaled by ``1/s`` (so joints carry unit
    scale) and ``meters_per_unit`` is multiplied by ``s``. Otherwise the rig is returned as is.
    """
    skel = rig.skeleton
    scale = tf.uniform_scale_of(skel.bind_world)
    s = float(np.median(scale))
    if abs(s - 1.0) < tolerance or not np.allclose(scale, s, rtol=SHARED_SCALE_RTOL):
        return rig
    roots = skel.parents < 0
    root_rest_scale = tf.uniform_scale_of(skel.rest_local[roots])
    if not np.allclose(root_rest_scale, s, rtol=SHARED_SCALE_RTOL):
        return rig
    for anim in rig.animations:
        if not np.allclose(np.abs(anim.scales[:, roots]), s, rtol=SHARED_SCALE_RTOL):
            return rig
    inv = np.diag([1 / s, 1 / s, 1 / s, 1.0])
    rest = skel.rest_local.copy()
    rest[roots] = inv @ rest[roots]
    new_skel = replace(skel, bind_world=inv @ skel.bind_world, rest_local=rest)
    meshes = [replace(m, geom_bind=inv @ m.geom_bind) for m in rig.meshes]
    anims = []
    for anim in rig.animations:
        t, sc = anim.translations.copy(), anim.scales.copy()
        t[:, roots] /= s
        sc[:, roots] /= s
        anims.append(replace(anim, translations=t, scales=sc))
    return replace(rig, skeleton=new_skel, meshes=meshes, animations=anims,
                   meters_per_unit=rig.meters_per_unit * s)


def triangles(mesh: Mesh) -> NDArray[np.int64]:
    """(t, 3) fan triangulation of a mesh's polygons (degenerate polygons dropped): every
    polygon's first triangle, then every polygon's second, and so on.

    Remembered on the mesh while its face arrays are the same objects (fitting, QA and the
    previews each ask); the array is read-only.
    """
    sources = (mesh.face_vertex_counts, mesh.face_vertex_indices)
    found = mesh._remembered("triangles", sources)
    if found is not None:
        return found  # type: ignore[return-value]
    counts = np.asarray(mesh.face_vertex_counts)
    if len(counts) == 0:
        out = np.zeros((0, 3), dtype=np.int64)
    elif int(counts.min()) == int(counts.max()) and int(counts[0]) >= 3:
        # One polygon size (all triangles, all quads): the reshaped corners' columns written
        # into the result (the same triangles in the same order, no index arithmetic and no
        # int64 copy of the whole index array first).
        size = int(counts[0])
        corners = np.asarray(mesh.face_vertex_indices).reshape(-1, size)
        polygons = len(corners)
        if size == 3:  # the corners are the triangles
            return mesh._remember("triangles", sources,  # type: ignore[return-value]
                                  corners.astype(np.int64))
        out = np.zeros((polygons * (size - 2), 3), dtype=np.int64)
        for k in range(2, size):
            block = out[(k - 2) * polygons:(k - 1) * polygons]
            block[:, 0] = corners[:, 0]
            block[:, 1] = corners[:, k - 1]
            block[:, 2] = corners[:, k]
    else:
        counts = counts.astype(np.int64)
        flat = np.asarray(mesh.face_vertex_indices, dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        pieces = []
        for k in range(3, int(counts.max()) + 1):
            s = starts[counts >= k]
            pieces.append(np.stack([flat[s], flat[s + k - 2], flat[s + k - 1]], axis=1))
        out = np.concatenate(pieces) if pieces else np.zeros((0, 3), dtype=np.int64)
    return mesh._remember("triangles", sources, out)  # type: ignore[return-value]


_AREA_BLOCK = 1 << 14
"""Triangles per block in :func:`vertex_areas`."""


def vertex_areas(mesh: Mesh) -> FloatArray:
    """(n,) surface area around each bind point: a third of every triangle's area at each of
    its corners (:func:`triangles`); points on no face get 0. Remembered on the mesh while its
    points, bind transform and faces are the same objects (read-only)."""
    sources = (mesh.points, mesh.geom_bind, mesh.face_vertex_counts, mesh.face_vertex_indices)
    found = mesh._remembered("vertex_areas", sources)
    if found is not None:
        return found  # type: ignore[return-value]
    pts = mesh.bind_points()
    tris = triangles(mesh)
    areas = np.zeros(len(pts))
    third = np.zeros(len(tris))
    # Blocks of triangles: the temporaries stay small enough to be reused from the heap
    # instead of being mapped (and page-faulted in) afresh for each of the dozen steps.
    # Each corner taken on its own: contiguous (b, 3) rows to subtract, not strided slices of
    # a (b, 3, 3) gather (the same differences, a third less time).
    for lo in range(0, len(tris), _AREA_BLOCK):
        block = tris[lo:lo + _AREA_BLOCK]
        first = np.take(pts, block[:, 0], axis=0)
        u = np.take(pts, block[:, 1], axis=0)
        u -= first
        v = np.take(pts, block[:, 2], axis=0)
        v -= first
        cross = np.cross(u, v)
        np.sqrt(np.einsum("ij,ij->i", cross, cross), out=third[lo:lo + _AREA_BLOCK])
    third /= 6.0  # |u x v| / 2 per triangle, a third of it to each corner
    for c in range(3):
        areas += np.bincount(tris[:, c], weights=third, minlength=len(pts))
    return mesh._remember("vertex_areas", sources, areas)  # type: ignore[return-value]
