"""Pure geometry shared by the fitter, QA, the mass split and the ragdoll: distances of points
and segments, capsules placed by transforms, bounding boxes."""

from __future__ import annotations

from typing import Literal, overload

import numpy as np
from numpy.typing import NDArray


def column_range(values: NDArray[np.floating] | NDArray[np.integer]
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-column minimum and maximum of an (n, c) array (column by column: numpy's
    ``min(axis=0)`` of a tall, narrow array walks it row by row, about 8x slower)."""
    arr = np.asarray(values)
    lo = np.array([arr[:, k].min() for k in range(arr.shape[1])], dtype=np.float64)
    hi = np.array([arr[:, k].max() for k in range(arr.shape[1])], dtype=np.float64)
    return lo, hi


def capsule_volume(radius: float | NDArray[np.floating], length: float | NDArray[np.floating]
                   ) -> NDArray[np.float64]:
    """Volume of capsules: shaft cylinder plus the two caps (one ball)."""
    r = np.asarray(radius, dtype=np.float64)
    return np.asarray(np.pi * r * r * np.asarray(length, dtype=np.float64) + 4.0 / 3.0 * np.pi * r ** 3)


def capsule_endpoints(transforms: NDArray[np.floating], lengths: NDArray[np.floating]
                      ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Cap centres of capsules placed by ``transforms`` (local Z axis, centred).

    Parameters
    ----------
    transforms : (..., p, 4, 4) float
    lengths : (p,) float
        Spine lengths (UsdGeom ``height``).

    Returns
    -------
    start, end : (..., p, 3) float64
        ``T @ (0, 0, -L/2)`` and ``T @ (0, 0, +L/2)``.
    """
    m = np.asarray(transforms, dtype=np.float64)
    half = np.asarray(lengths, dtype=np.float64)[:, None] / 2
    centre, z = m[..., :3, 3], m[..., :3, 2]
    return centre - z * half, centre + z * half


def segment_segment_distance(p0: NDArray[np.floating], p1: NDArray[np.floating],
                             q0: NDArray[np.floating], q1: NDArray[np.floating]
                             ) -> NDArray[np.float64]:
    """Shortest distance between segments ``p0 -> p1`` and ``q0 -> q1`` (broadcast).

    Ericson, *Real-Time Collision Detection*, 5.1.9, branch-free over the batch; zero-length
    segments (points) and parallel segments are handled.

    Parameters
    ----------
    p0, p1, q0, q1 : (..., 3) float

    Returns
    -------
    distance : (...) float64
    """
    p0, p1, q0, q1 = (np.asarray(a, dtype=np.float64) for a in (p0, p1, q0, q1))
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = np.einsum("...i,...i->...", d1, d1)
    e = np.einsum("...i,...i->...", d2, d2)
    f = np.einsum("...i,...i->...", d2, r)
    c = np.einsum("...i,...i->...", d1, r)
    b = np.einsum("...i,...i->...", d1, d2)
    scale = np.maximum(np.maximum(a, e), 1e-300)
    tiny = 1e-24 * scale
    p_point, q_point = a <= tiny, e <= tiny
    safe_a, safe_e = np.where(p_point, 1.0, a), np.where(q_point, 1.0, e)
    denom = a * e - b * b
    # Nearly parallel: any s works; s = 0 then t from it (the clamps below fix the ends).
    parallel = denom <= 1e-12 * a * e
    s = np.where(parallel, 0.0, np.clip((b * f - c * e) / np.where(parallel, 1.0, denom), 0, 1))
    t = (b * s + f) / safe_e
    # t outside [0, 1]: clamp it and recompute s for the clamped t.
    t_clamped = np.clip(t, 0.0, 1.0)
    s = np.where(t != t_clamped, np.clip((t_clamped * b - c) / safe_a, 0.0, 1.0), s)
    t = t_clamped
    # Degenerate cases: a point against a segment, or two points.
    s = np.where(p_point, 0.0, s)
    t = np.where(p_point, np.clip(f / safe_e, 0.0, 1.0), t)
    s = np.where(q_point & ~p_point, np.clip(-c / safe_a, 0.0, 1.0), s)
    t = np.where(q_point, 0.0, t)
    gap = (p0 + s[..., None] * d1) - (q0 + t[..., None] * d2)
    return np.asarray(np.sqrt(np.einsum("...i,...i->...", gap, gap)), dtype=np.float64)


@overload
def point_segment_distances(points: NDArray[np.floating], start: NDArray[np.floating],
                            end: NDArray[np.floating], *, exact: Literal[True] = ...,
                            overwrite_points: bool = ...,
                            out: NDArray[np.float64] | None = ...) -> NDArray[np.float64]: ...


@overload
def point_segment_distances(points: NDArray[np.floating], start: NDArray[np.floating],
                            end: NDArray[np.floating], *, exact: bool,
                            overwrite_points: bool = ...,
                            out: NDArray[np.float64] | None = ...) -> NDArray[np.floating]: ...


def point_segment_distances(points: NDArray[np.floating], start: NDArray[np.floating],
                            end: NDArray[np.floating], *, exact: bool = True,
                            overwrite_points: bool = False,
                            out: NDArray[np.float64] | None = None) -> NDArray[np.floating]:
    """Distance of points to a segment (a point when its ends coincide), or to one segment
    per frame.

    Both ways use the closed form ``|rel|^2 - t (2 s - t L^2)`` with ``rel = p - start``,
    ``s = rel . axis``, ``t = clip(s / L^2, 0, 1)``: no residual ``rel - t axis`` is formed for
    most points. Its subtraction loses about ``|rel|^2 / d^2`` ulps.

    Parameters
    ----------
    points : (m, 3) or (f, m, 3) float
        Against one segment, or frame ``i``'s points against segment ``i``. A view whose
        coordinates are not contiguous (a transposed ``(m, 3, f)`` block of skinned points)
        is read plane by plane, without a transposing copy.
    start, end : (3,) or (f, 3) float
    exact : bool
        ``True`` (the fitter's radii): float64, and the points within ~3 % of the segment
        length of its axis (where the closed form cancels) recomputed from the residual, so
        every distance is within ~5e-13 relative of exact (plus the eps * |p - start| of
        rounding the difference itself). ``False`` (QA's many frames): in the points' float
        type (float32 stays float32), nothing recomputed (a few hundred ulps at most for a
        limb); negative squares clamp to 0.
    overwrite_points : bool
        ``exact`` with one segment only: ``points`` is a fresh float64 (m, 3) array the caller
        no longer needs, used as scratch space (one copy less).
    out : (m,) float64, optional
        ``exact`` with one segment only: written and returned.

    Returns
    -------
    distances : (m,) or (f, m)
        float64 when ``exact``; otherwise float32 for float32 points, else float64.
    """
    if exact:
        a = np.asarray(start, dtype=np.float64)
        if a.ndim == 2:  # one segment per frame
            return np.stack([point_segment_distances(p, s, e) for p, s, e in
                             zip(np.asarray(points), a, np.asarray(end), strict=True)])
        scratch: NDArray[np.float64] = (points if overwrite_points  # type: ignore[assignment]
                                        else np.array(points, dtype=np.float64))
        return _exact_distances(scratch, a, end, np.zeros(len(scratch)) if out is None else out)
    pts = np.asarray(points)
    if pts.ndim == 2:  # one segment: as one frame
        return point_segment_distances(pts[None], np.asarray(start)[None], np.asarray(end)[None],
                                       exact=False)[0]
    dtype: type[np.floating] = np.float32 if pts.dtype == np.float32 else np.float64
    a = np.asarray(start, dtype=np.float64)
    axis64 = np.asarray(end, dtype=np.float64) - a
    length2 = np.einsum("...i,...i->...", axis64, axis64)
    if pts.ndim == 3 and pts.strides[-1] != pts.itemsize:
        return _plane_distances(pts, a, axis64, length2)
    rel: NDArray[np.floating] = pts.astype(dtype, copy=True)
    rel -= a[:, None, :].astype(dtype)
    axis: NDArray[np.floating] = axis64.astype(dtype)
    s2: NDArray[np.floating] = np.einsum("fmi,fi->fm", rel, 2 * axis)
    d2: NDArray[np.floating] = np.einsum("fmi,fmi->fm", rel, rel)
    inv: NDArray[np.floating] = (1.0 / np.where(length2 > 0, length2, 1.0)).astype(dtype)
    t = s2 * (0.5 * inv[:, None])
    np.clip(t, 0.0, 1.0, out=t)
    s2 -= t * length2.astype(dtype)[:, None]
    s2 *= t
    d2 -= s2
    np.maximum(d2, 0, out=d2)
    return np.sqrt(d2, out=d2)


def _exact_distances(rel: NDArray[np.float64], start: NDArray[np.floating],
                     end: NDArray[np.floating], out: NDArray[np.float64]) -> NDArray[np.float64]:
    """:func:`point_segment_distances` with ``exact`` and one segment, into ``out`` (m,),
    overwriting ``rel`` (a fresh (m, 3) float64 array)."""
    a = np.asarray(start, dtype=np.float64)
    axis = np.asarray(end, dtype=np.float64) - a
    rel -= a
    d2 = np.einsum("ij,ij->i", rel, rel, out=out)
    length2 = float(axis @ axis)
    if length2 == 0:
        return np.sqrt(d2, out=d2)
    # (m,) arrays only after two passes over rel, everything in place. The gemv gives 2 s
    # directly.
    s2 = rel @ (2.0 * axis)
    t = s2 * (0.5 / length2)
    np.minimum(np.maximum(t, 0.0, out=t), 1.0, out=t)  # np.clip's wrapper costs more here
    tl = t * length2
    s2 -= tl
    s2 *= t
    d2 -= s2
    # The subtraction's rounding error is a few eps * (L^2 + d^2), i.e. up to ~4 eps L^2 / d^2
    # relative: points with d^2 < 1e-3 L^2 (few: near the axis or an end joint) are
    # recomputed from the residual.
    threshold = 1e-3 * length2
    if float(d2.min(initial=np.inf)) < threshold:
        close = np.flatnonzero(d2 < threshold)
        res = rel[close] - t[close, None] * axis
        d2[close] = np.einsum("ij,ij->i", res, res)
    return np.sqrt(d2, out=d2)


def _plane_distances(points: NDArray[np.floating], a: NDArray[np.float64],
                     axis64: NDArray[np.float64], length2: NDArray[np.float64]
                     ) -> NDArray[np.floating]:
    """The inexact closed form of :func:`point_segment_distances` for (f, m, 3) ``points``
    whose coordinates are not contiguous, one (f, m) coordinate plane at a time (the same
    operations in the same order as the contiguous path's sums of three products), C-ordered
    (f, m) result."""
    dtype = points.dtype
    inv = (0.5 / np.where(length2 > 0, length2, 1.0)).astype(dtype)[:, None]
    rx = points[..., 0] - a[:, 0, None].astype(dtype)
    ry = points[..., 1] - a[:, 1, None].astype(dtype)
    rz = points[..., 2] - a[:, 2, None].astype(dtype)
    ax, ay, az = ((2 * axis64[:, k, None]).astype(dtype) for k in range(3))
    s2 = rx * ax
    s2 += ry * ay
    s2 += rz * az
    d2 = rx * rx
    d2 += ry * ry
    d2 += rz * rz
    t = s2 * inv
    np.clip(t, 0.0, 1.0, out=t)
    s2 -= t * length2.astype(dtype)[:, None]
    s2 *= t
    d2 -= s2
    np.maximum(d2, 0, out=d2)
    np.sqrt(d2, out=d2)
    return np.ascontiguousarray(d2)
