"""Vectorized rigid-transform helpers (numpy only).

Conventions used across capfit's core:

- matrices are ``(..., 4, 4)`` float64 in **column-vector** form: ``world = M @ [x, y, z, 1]``,
  translation in ``M[:3, 3]``. USD's ``Gf.Matrix4d`` is the transpose (row vectors); only the USD
  writer/reader transposes.
- quaternions are ``(..., 4)`` in ``(x, y, z, w)`` order (glTF's order and the memory layout of
  ``Gf.Quatf``), unit length.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def quat_to_matrix3(quats: NDArray[np.floating]) -> Array:
    """Rotation matrices from unit quaternions.

    Parameters
    ----------
    quats : (..., 4) float
        ``(x, y, z, w)``; normalized here, so slightly off-unit inputs are fine.

    Returns
    -------
    rot : (..., 3, 3) float64
    """
    q = np.asarray(quats, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    q = q / np.where(norm > 0, norm, 1.0)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rot = np.zeros((*q.shape[:-1], 3, 3))
    rot[..., 0, 0] = 1 - 2 * (y * y + z * z)
    rot[..., 0, 1] = 2 * (x * y - z * w)
    rot[..., 0, 2] = 2 * (x * z + y * w)
    rot[..., 1, 0] = 2 * (x * y + z * w)
    rot[..., 1, 1] = 1 - 2 * (x * x + z * z)
    rot[..., 1, 2] = 2 * (y * z - x * w)
    rot[..., 2, 0] = 2 * (x * z - y * w)
    rot[..., 2, 1] = 2 * (y * z + x * w)
    rot[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return rot


def matrix3_to_quat(rot: NDArray[np.floating]) -> Array:
    """Unit quaternions ``(x, y, z, w)`` with ``w >= 0`` from rotation matrices ``(..., 3, 3)``.

    Shepperd's method, branch-free over the batch: the largest of the four candidate
    denominators is used per matrix, so it is stable for every rotation.
    """
    m = np.asarray(rot, dtype=np.float64)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    candidates = np.stack([trace, m00, m11, m22], axis=-1)
    pick = np.argmax(candidates, axis=-1)
    q = np.zeros((*m.shape[:-2], 4))
    # case 0: w largest
    s = np.sqrt(np.maximum(1.0 + trace, 1e-300)) * 2
    q0 = np.stack(
        [(m[..., 2, 1] - m[..., 1, 2]) / s, (m[..., 0, 2] - m[..., 2, 0]) / s,
         (m[..., 1, 0] - m[..., 0, 1]) / s, 0.25 * s], axis=-1)
    s = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 1e-300)) * 2
    q1 = np.stack(
        [0.25 * s, (m[..., 0, 1] + m[..., 1, 0]) / s, (m[..., 0, 2] + m[..., 2, 0]) / s,
         (m[..., 2, 1] - m[..., 1, 2]) / s], axis=-1)
    s = np.sqrt(np.maximum(1.0 + m11 - m00 - m22, 1e-300)) * 2
    q2 = np.stack(
        [(m[..., 0, 1] + m[..., 1, 0]) / s, 0.25 * s, (m[..., 1, 2] + m[..., 2, 1]) / s,
         (m[..., 0, 2] - m[..., 2, 0]) / s], axis=-1)
    s = np.sqrt(np.maximum(1.0 + m22 - m00 - m11, 1e-300)) * 2
    q3 = np.stack(
        [(m[..., 0, 2] + m[..., 2, 0]) / s, (m[..., 1, 2] + m[..., 2, 1]) / s, 0.25 * s,
         (m[..., 1, 0] - m[..., 0, 1]) / s], axis=-1)
    for case, cand in enumerate((q0, q1, q2, q3)):
        sel = pick == case
        q[sel] = cand[sel]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def compose_trs(
    translations: NDArray[np.floating],
    rotations: NDArray[np.floating],
    scales: NDArray[np.floating],
) -> Array:
    """``T @ R @ S`` matrices.

    Parameters
    ----------
    translations : (..., 3) float
    rotations : (..., 4) float, quaternions ``(x, y, z, w)``
    scales : (..., 3) float

    Returns
    -------
    matrices : (..., 4, 4) float64
    """
    t = np.asarray(translations, dtype=np.float64)
    rs = quat_to_matrix3(rotations) * np.asarray(scales, dtype=np.float64)[..., None, :]
    out = np.zeros((*t.shape[:-1], 4, 4))
    out[..., :3, :3] = rs
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def decompose_trs(matrices: NDArray[np.floating]) -> tuple[Array, Array, Array]:
    """Split affine matrices into translation, rotation and (signed) scale.

    Assumes no shear (true of joint transforms). A negative determinant is carried as a
    negative x scale, so ``compose_trs(*decompose_trs(m)) == m`` for every rigid-with-scale
    matrix, mirrored ones included.

    Returns
    -------
    translations : (..., 3) float64
    rotations : (..., 4) float64, ``(x, y, z, w)``
    scales : (..., 3) float64
    """
    m = np.asarray(matrices, dtype=np.float64)
    translations = m[..., :3, 3].copy()
    basis = m[..., :3, :3]
    scales = np.linalg.norm(basis, axis=-2)
    flip = np.linalg.det(basis) < 0
    scales[..., 0] = np.where(flip, -scales[..., 0], scales[..., 0])
    safe = np.where(np.abs(scales) > 1e-300, scales, 1.0)
    rotations = matrix3_to_quat(basis / safe[..., None, :])
    return translations, rotations, scales


def continuous_quaternions(quats: NDArray[np.floating]) -> Array:
    """Flip quaternion signs along the frame axis so consecutive frames share a hemisphere.

    ``q`` and ``-q`` are the same rotation, but an interpolating reader (glTF LINEAR, USD's
    slerp) takes the long way round between two keys whose dot product is negative.
    Decomposed matrices come back with ``w >= 0``, which flips a turning joint's sign from one
    frame to the next. Frame ``f`` is negated when an odd number of the steps up to it have a
    negative dot product (``dot == 0`` keeps the sign); only signs change, so every value is
    exactly ``+-`` its input.

    Parameters
    ----------
    quats : (frames, joints, 4) float
        ``(x, y, z, w)`` per frame and joint.

    Returns
    -------
    quats : (frames, joints, 4) float64
        A new array with ``dot(q[f], q[f - 1]) >= 0`` for every joint.
    """
    q = np.array(quats, dtype=np.float64)
    if len(q) < 2:
        return q
    signs = np.ones(q.shape[:2])
    signs[1:] = np.where(np.einsum("fjc,fjc->fj", q[1:], q[:-1]) < 0, -1.0, 1.0)
    np.cumprod(signs, axis=0, out=signs)
    q *= signs[..., None]
    return q


def invert_affine(matrices: NDArray[np.floating]) -> Array:
    """Inverse of affine ``(..., 4, 4)`` matrices (general 3x3 part, exact bottom row)."""
    m = np.asarray(matrices, dtype=np.float64)
    inv3 = np.linalg.inv(m[..., :3, :3])
    out = np.zeros_like(m)
    out[..., :3, :3] = inv3
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", inv3, m[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def transform_points(matrix: NDArray[np.floating], points: NDArray[np.floating]) -> Array:
    """Apply one ``(4, 4)`` matrix to ``(n, 3)`` points."""
    m = np.asarray(matrix, dtype=np.float64)
    return np.asarray(points, dtype=np.float64) @ m[:3, :3].T + m[:3, 3]


def world_from_local(local: NDArray[np.floating], parents: NDArray[np.integer]) -> Array:
    """Accumulate local joint transforms down a parents-first hierarchy.

    Parameters
    ----------
    local : (..., j, 4, 4) float
        Local transforms; leading axes (e.g. frames) are batched.
    parents : (j,) int
        Parent index per joint, ``-1`` for roots; every parent precedes its children.

    Returns
    -------
    world : (..., j, 4, 4) float64
    """
    local_arr: Array = np.asarray(local, dtype=np.float64)
    world = local_arr.copy()
    # One matmul per depth level, not per joint: all joints of a level are independent.
    depth = joint_depths(parents)
    for level in range(1, int(depth.max(initial=0)) + 1):
        idx = np.nonzero(depth == level)[0]
        world[..., idx, :, :] = world[..., parents[idx], :, :] @ local_arr[..., idx, :, :]
    return world


def joint_depths(parents: NDArray[np.integer]) -> NDArray[np.int64]:
    """Depth of each joint (roots are 0), for a parents-first ``parents`` array."""
    depth = np.zeros(len(parents), dtype=np.int64)
    for j, p in enumerate(parents):
        if p >= 0:
            depth[j] = depth[p] + 1
    return depth


def uniform_scale_of(matrices: NDArray[np.floating]) -> Array:
    """Cube root of |det| of the 3x3 part: the uniform scale of each ``(..., 4, 4)`` matrix."""
    m = np.asarray(matrices, dtype=np.float64)
    return np.asarray(np.cbrt(np.abs(np.linalg.det(m[..., :3, :3]))), dtype=np.float64)
