"""Linear blend skinning (the reference the USD round trip is checked against)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from worker.core import transforms as tf
from worker.core.rig import Mesh, Skeleton


def skinning_matrices(skeleton: Skeleton, joint_world: NDArray[np.floating]) -> NDArray[np.float64]:
    """(j, 4, 4) ``joint_world @ inverse(bind_world)`` per joint."""
    return np.asarray(joint_world, dtype=np.float64) @ tf.invert_affine(skeleton.bind_world)


def skin_points(mesh: Mesh, skeleton: Skeleton, joint_world: NDArray[np.floating]
                ) -> NDArray[np.float64]:
    """Skinned rig-space points of ``mesh`` for one pose.

    Parameters
    ----------
    mesh : Mesh
    skeleton : Skeleton
    joint_world : (j, 4, 4) float
        Joint-to-rig-space transforms of the pose.

    Returns
    -------
    points : (n, 3) float64
    """
    skin = skinning_matrices(skeleton, joint_world)
    bind_pts = mesh.bind_points()
    homog = np.concatenate([bind_pts, np.ones((len(bind_pts), 1))], axis=1)
    # Blend the matrices first (n, 3, 4), then apply: k matmuls of (n,3,4) instead of k full skins.
    blended = np.einsum("nk,nkij->nij", mesh.joint_weights, skin[mesh.joint_indices][:, :, :3, :])
    return np.einsum("nij,nj->ni", blended, homog)


_BLOCK = 8192
"""Vertices per block of :class:`BlendMatrix` (bounds the size of one matrix product)."""


def _present(values: NDArray[np.integer], span: int) -> NDArray[np.int64]:
    """Sorted distinct ``values`` in ``0 .. span - 1`` (``np.unique`` by a mask: no sort)."""
    mask = np.zeros(span, dtype=bool)
    mask[values] = True
    return np.flatnonzero(mask)


class BlendMatrix:
    """Linear blend skinning of fixed bind-pose points, for many poses at once.

    ``p'(f) = sum_k w_k S_f[j_k] (p, 1)`` is linear in the skinning matrices, so it is one
    matrix product ``(n, 4 J) @ (4 J, 3 f)`` per block of vertices, where row ``v`` of the
    left factor holds ``w_k * (p, 1)`` in the four columns of joint ``j_k``. The left factor
    is built once per rig (``n * 4 * J`` floats for the ``J`` joints that have weight) and
    reused for every clip. The result equals :func:`worker.core.skinning.skin_points` per
    frame (checked in the tests), at BLAS speed.

    Parameters
    ----------
    points : (n, 3) float
        Bind-pose points in rig space.
    joint_indices, joint_weights : (n, k)
    dtype : numpy dtype
        Of the products and the result: ``float32`` halves the time and memory (relative
        error ~1e-6 of the coordinates, plenty for QA and pictures); ``float64`` for exactness.
    block : int
        Vertices per block (default :data:`_BLOCK`). Mesh order is spatially coherent, so a
        smaller block uses fewer joints: less of its product multiplies zeros.
    """

    def __init__(self, points: NDArray[np.floating], joint_indices: NDArray[np.integer],
                 joint_weights: NDArray[np.floating], dtype: type = np.float64,
                 block: int = 0) -> None:
        self.dtype = np.dtype(dtype)
        pts = np.asarray(points)
        idx = np.asarray(joint_indices, dtype=np.int64)
        wts = np.asarray(joint_weights)
        self.count = len(pts)
        live = wts > 0
        # Sorted distinct joints by a mask over the joint numbers (no sort), here and per
        # block.
        span = int(idx.max(initial=0)) + 1
        self.joints = _present(idx[live], span)
        column = np.zeros(span, dtype=np.int64)
        column[self.joints] = np.arange(len(self.joints))
        # A joint listed twice in one row: its weights add up, as in LBS (np.add.at below).
        repeated = np.zeros(len(idx), dtype=bool)
        for a in range(idx.shape[1]):
            for b in range(a + 1, idx.shape[1]):
                repeated |= (idx[:, a] == idx[:, b]) & live[:, a] & live[:, b]
        # Per block only the joints its vertices use: a block of a 1,000-joint rig touches a
        # few of them, and the left factor stays (block, 4 * joints of the block).
        self.blocks: list[tuple[int, int, NDArray[np.int64], NDArray[np.floating]]] = []
        size = block if block > 0 else _BLOCK
        for lo in range(0, self.count, size):
            hi = min(lo + size, self.count)
            rows, slots = np.nonzero(live[lo:hi])
            vals = wts[lo:hi][rows, slots].astype(np.float64)
            used = column[idx[lo:hi][rows, slots]]
            cols = _present(used, len(self.joints))
            rank = np.zeros(len(self.joints), dtype=np.int64)
            rank[cols] = np.arange(len(cols))
            width = 4 * len(cols)
            base = rows * width + 4 * rank[used]
            homog = np.concatenate([pts[lo:hi][rows].astype(np.float64),
                                    np.ones((len(rows), 1))], axis=1)
            flat = (base[:, None] + np.arange(4)).ravel()
            contrib = (vals[:, None] * homog).ravel()
            left = np.zeros((hi - lo) * width, dtype=self.dtype)
            if not repeated[lo:hi].any():
                left[flat] = contrib
            else:
                np.add.at(left, flat, contrib)
            right_rows = (4 * cols[:, None] + np.arange(4)).reshape(-1)
            self.blocks.append((lo, hi, right_rows, left.reshape(hi - lo, width)))

    def _right(self, skinning: NDArray[np.floating]) -> NDArray[np.floating]:
        """(4 J, 3 f): row (joint, c), column (i, frame) = S_frame[joint, i, c]."""
        skin = np.asarray(skinning)
        frames = skin.shape[0]
        return np.ascontiguousarray(skin[:, self.joints, :3, :].transpose(1, 3, 2, 0).reshape(
            4 * len(self.joints), 3 * frames), dtype=self.dtype)

    def skin(self, skinning: NDArray[np.floating]) -> NDArray[np.floating]:
        """Skinned points for each pose.

        Parameters
        ----------
        skinning : (f, j, 4, 4) float
            ``joint_world @ inverse(bind_world)`` per frame (:func:`worker.core.skinning.
            skinning_matrices`).

        Returns
        -------
        points : (f, n, 3) of ``dtype``
        """
        frames = np.asarray(skinning).shape[0]
        out = np.zeros((frames, self.count, 3), dtype=self.dtype)
        if frames == 0 or len(self.joints) == 0:
            return out
        right = self._right(skinning)
        for lo, hi, rows, left in self.blocks:
            out[:, lo:hi, :] = (left @ right[rows]).reshape(hi - lo, 3, frames).transpose(2, 0, 1)
        return out

    def skin_columns(self, skinning: NDArray[np.floating]) -> NDArray[np.floating]:
        """Like :meth:`skin`, laid out ``(n, 3, f)`` (the product's own layout, no transpose):
        a vertex's coordinates over all frames are contiguous, for gathering vertices."""
        frames = np.asarray(skinning).shape[0]
        out = np.zeros((self.count, 3, frames), dtype=self.dtype)
        if frames == 0 or len(self.joints) == 0:
            return out
        right = self._right(skinning)
        for lo, hi, rows, left in self.blocks:
            np.matmul(left, right[rows], out=out[lo:hi].reshape(hi - lo, 3 * frames))
        return out


def skin_frame(points: NDArray[np.floating], joint_indices: NDArray[np.integer],
               joint_weights: NDArray[np.floating], skinning: NDArray[np.floating],
               block: int = 1 << 16) -> NDArray[np.float64]:
    """(n, 3) float64 linear blend skinning of ``points`` for one pose ``skinning`` (j, 4, 4).

    Sparse: each vertex blends only its own ``k`` matrices (``sum_k w_k S[j_k]``, then applied
    to the point), in blocks of ``block`` vertices, so the cost and the temporaries grow with
    ``n * k`` whatever the number of joints (the dense :class:`BlendMatrix` pays for every
    joint of its block; it wins for many frames at once).
    """
    pts = np.asarray(points)
    idx = np.asarray(joint_indices)
    wts = np.asarray(joint_weights)
    mats = np.ascontiguousarray(np.asarray(skinning, dtype=np.float64)[:, :3, :])
    out = np.zeros((len(pts), 3), dtype=np.float64)
    for lo in range(0, len(pts), block):
        hi = min(lo + block, len(pts))
        blended = np.zeros((hi - lo, 3, 4))
        for k in range(idx.shape[1]):
            w = wts[lo:hi, k].astype(np.float64)
            blended += w[:, None, None] * mats[idx[lo:hi, k]]
        p = pts[lo:hi].astype(np.float64)
        out[lo:hi] = np.einsum("nij,nj->ni", blended[:, :, :3], p) + blended[:, :, 3]
    return out


def skin_poses(points: NDArray[np.floating], joint_indices: NDArray[np.integer],
               joint_weights: NDArray[np.floating], skinning: NDArray[np.floating]
               ) -> NDArray[np.float64]:
    """(f, n, 3) float64 linear blend skinning of ``points`` (n, 3) for a few poses
    ``skinning`` (f, j, 4, 4): :func:`skin_frame` for all poses at once (``n * f * k``
    blended matrices; for a few thousand points and frames). Laid out vertex-major inside,
    so each influence is one gather of whole (f, 3, 4) rows."""
    pts = np.asarray(points, dtype=np.float64)
    idx = np.asarray(joint_indices)
    wts = np.asarray(joint_weights, dtype=np.float64)
    mats = np.ascontiguousarray(np.asarray(skinning, dtype=np.float64)[:, :, :3, :]
                                .transpose(1, 0, 2, 3))  # (j, f, 3, 4)
    blended = np.zeros((len(pts), mats.shape[1], 3, 4))
    for k in range(idx.shape[1]):
        blended += wts[:, k, None, None, None] * mats[idx[:, k]]
    # (Elementwise: numpy's matmul over thousands of 3 x 3 matrices is the slow part.)
    posed = blended[..., 3] + blended[..., 0] * pts[:, 0, None, None]
    posed += blended[..., 1] * pts[:, 1, None, None]
    posed += blended[..., 2] * pts[:, 2, None, None]
    return np.asarray(posed.transpose(1, 0, 2))


def skin_points_batch(points: NDArray[np.floating], joint_indices: NDArray[np.integer],
                      joint_weights: NDArray[np.floating], skinning: NDArray[np.floating]
                      ) -> NDArray[np.float64]:
    """(f, n, 3) float64 linear blend skinning of ``points`` for poses ``skinning``
    (f, j, 4, 4); see :class:`BlendMatrix`."""
    return np.asarray(BlendMatrix(points, joint_indices, joint_weights).skin(skinning),
                      dtype=np.float64)
