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


# Most of these work one matrix entry or quaternion component at a time: numpy runs each as one
# long (strided) loop, where an operation over a trailing axis of 3 or 4 (``m / s[..., None, :]``)
# runs as many 3-long loops, several times slower. The arithmetic (and so every bit) is the
# same as the whole-array form.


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
    rot = np.zeros((*q.shape[:-1], 3, 3))
    _rotation_entries(rot, q)
    return rot


def _rotation_entries(out: Array, quats: Array, scales: Array | None = None) -> None:
    """Write the rotation matrices of ``quats`` (..., 4), times ``scales`` (..., 3) per column
    when given, into ``out`` (..., 3+, 3+)."""
    q = quats
    norm = np.sqrt(_sum_of_squares(q[..., 0], q[..., 1], q[..., 2], q[..., 3]))
    norm = np.where(norm > 0, norm, 1.0)
    x, y, z, w = q[..., 0] / norm, q[..., 1] / norm, q[..., 2] / norm, q[..., 3] / norm
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    xw, yw, zw = x * w, y * w, z * w
    entries = ((1 - 2 * (yy + zz), 2 * (xy - zw), 2 * (xz + yw)),
               (2 * (xy + zw), 1 - 2 * (xx + zz), 2 * (yz - xw)),
               (2 * (xz - yw), 2 * (yz + xw), 1 - 2 * (xx + yy)))
    for i, row in enumerate(entries):
        for j, entry in enumerate(row):
            if scales is None:
                out[..., i, j] = entry
            else:
                np.multiply(entry, scales[..., j], out=out[..., i, j])


def _sum_of_squares(*parts: Array) -> Array:
    """``((a*a + b*b) + c*c) + ...``, the order in which ``np.linalg.norm`` sums a short axis
    (so the same bits), without its short-axis reduction's cost."""
    total = parts[0] * parts[0]
    for part in parts[1:]:
        total += part * part
    return total


def matrix3_to_quat(rot: NDArray[np.floating]) -> Array:
    """Unit quaternions ``(x, y, z, w)`` with ``w >= 0`` from rotation matrices ``(..., 3, 3)``.

    Shepperd's method, branch-free over the batch: the largest of the four candidate
    denominators is used per matrix, so it is stable for every rotation.
    """
    m = np.asarray(rot, dtype=np.float64)
    return _quat_from_entries([[m[..., i, j] for j in range(3)] for i in range(3)])


def _quat_from_entries(m: list[list[Array]]) -> Array:
    """:func:`matrix3_to_quat` of the matrices whose entry ``(i, j)`` is ``m[i][j]`` (...)."""
    m00, m11, m22 = m[0][0], m[1][1], m[2][2]
    trace = m00 + m11 + m22
    # The case per matrix: the largest of trace, m00, m11, m22, the first of equals (argmax).
    best = np.maximum(np.maximum(trace, m00), np.maximum(m11, m22))
    not0 = trace != best
    case1 = not0 & (m00 == best)
    not01 = not0 & (m00 != best)
    case2 = not01 & (m11 == best)
    case3 = not01 & (m11 != best) & (m22 == best)

    def per_case(v0: Array, v1: Array, v2: Array, v3: Array) -> Array:
        return np.where(case3, v3, np.where(case2, v2, np.where(case1, v1, v0)))

    s = np.sqrt(np.maximum(per_case(1.0 + trace, 1.0 + m00 - m11 - m22, 1.0 + m11 - m00 - m22,
                                    1.0 + m22 - m00 - m11), 1e-300)) * 2
    # Each case's own component (w, x, y, z for cases 0-3) is s / 4, the others are these
    # sums and differences over s: each computed once, with the picked case's s only.
    d21 = (m[2][1] - m[1][2]) / s
    d02 = (m[0][2] - m[2][0]) / s
    d10 = (m[1][0] - m[0][1]) / s
    a01 = (m[0][1] + m[1][0]) / s
    a02 = (m[0][2] + m[2][0]) / s
    a12 = (m[1][2] + m[2][1]) / s
    quarter = 0.25 * s
    parts = (per_case(d21, quarter, a01, a02), per_case(d02, a01, quarter, a12),
             per_case(d10, a02, a12, quarter), per_case(quarter, d21, d02, d10))
    norm = np.sqrt(_sum_of_squares(*parts))
    negative_w = parts[3] / norm < 0
    q = np.zeros((*trace.shape, 4))
    for c, part in enumerate(parts):
        q[..., c] = part / norm
        np.negative(q[..., c], out=q[..., c], where=negative_w)
    return q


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
    out = _affine_frame(t)
    _rotation_entries(out, np.asarray(rotations, dtype=np.float64),
                      np.asarray(scales, dtype=np.float64))
    return out


def affine_from_parts(translations: NDArray[np.floating], rotation_matrices: NDArray[np.floating],
                      scales: NDArray[np.floating]) -> Array:
    """``T @ R @ S`` matrices from rotation matrices: :func:`compose_trs` (the same bits) for a
    caller that has the matrices already.

    Parameters
    ----------
    translations : (..., 3) float
    rotation_matrices : (..., 3, 3) float
    scales : (..., 3) float

    Returns
    -------
    matrices : (..., 4, 4) float64
    """
    t = np.asarray(translations, dtype=np.float64)
    rot = np.asarray(rotation_matrices, dtype=np.float64)
    s = np.asarray(scales, dtype=np.float64)
    out = _affine_frame(t)
    for i in range(3):
        for j in range(3):
            np.multiply(rot[..., i, j], s[..., j], out=out[..., i, j])
    return out


def _affine_frame(translations: Array) -> Array:
    """(..., 4, 4) with ``translations`` in the last column and the bottom row ``0 0 0 1``; the
    3x3 block is left zero for the caller to fill."""
    out = np.zeros((*translations.shape[:-1], 4, 4))
    for i in range(3):
        out[..., i, 3] = translations[..., i]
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
    translations = np.zeros((*m.shape[:-2], 3))
    for i in range(3):
        translations[..., i] = m[..., i, 3]
    b = [[m[..., i, j] for j in range(3)] for i in range(3)]
    # Column norms summed in np.linalg.norm's order: the same bits.
    norms = [np.sqrt(_sum_of_squares(b[0][j], b[1][j], b[2][j])) for j in range(3)]
    flip = _negative_determinant(m, b, norms)
    norms[0] = np.where(flip, -norms[0], norms[0])
    scales = np.zeros((*m.shape[:-2], 3))
    safe = []
    for j in range(3):
        scales[..., j] = norms[j]
        safe.append(np.where(np.abs(norms[j]) > 1e-300, norms[j], 1.0))
    rotations = _quat_from_entries([[b[i][j] / safe[j] for j in range(3)] for i in range(3)])
    return translations, rotations, scales


def _negative_determinant(matrices: Array, b: list[list[Array]], column_norms: list[Array]
                          ) -> NDArray[np.bool_]:
    """``np.linalg.det(matrices[..., :3, :3]) < 0``, from the entries ``b`` and column norms.

    The closed form has the sign of LAPACK's LU whenever ``|det|`` is not tiny against its
    bound (the product of the column norms): both are then far from zero compared with their
    rounding errors (a few ulps of the bound). The rest (near-singular, zero, non-finite or
    near underflow) go to LAPACK.
    """
    det = (b[0][0] * (b[1][1] * b[2][2] - b[1][2] * b[2][1])
           - b[0][1] * (b[1][0] * b[2][2] - b[1][2] * b[2][0])
           + b[0][2] * (b[1][0] * b[2][1] - b[1][1] * b[2][0]))
    bound = column_norms[0] * column_norms[1] * column_norms[2]
    # Also LAPACK's where the products may have lost bits to underflow.
    unsure = ~((np.abs(det) > 1e-8 * bound) & (bound > 1e-250))
    negative = np.asarray(det < 0)
    if unsure.any():
        negative[unsure] = np.linalg.det(matrices[..., :3, :3][unsure]) < 0
    return negative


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
    # einsum's summation order depends on the memory layout: kept, for the same bits.
    moved = np.einsum("...ij,...j->...i", inv3, m[..., :3, 3])
    for i in range(3):
        for j in range(3):
            out[..., i, j] = inv3[..., i, j]
        np.negative(moved[..., i], out=out[..., i, 3])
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


def distinct_poses(world: NDArray[np.floating]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """The distinct poses among ``world`` (f, j, 4, 4), bit for bit: the first frame of each,
    in order (p,), and per frame the index of its pose in those (f,)."""
    index: dict[bytes, int] = {}
    firsts: list[int] = []
    pose_of = np.zeros(len(world), dtype=np.int64)
    for frame in range(len(world)):
        key = np.ascontiguousarray(world[frame]).tobytes()
        if key not in index:
            index[key] = len(firsts)
            firsts.append(frame)
        pose_of[frame] = index[key]
    return np.array(firsts, dtype=np.int64), pose_of
